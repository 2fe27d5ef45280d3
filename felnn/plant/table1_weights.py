"""Closed-form Table-1 coefficients of the PUMA chain: the plant's true weights.

Derived by hand from the Lagrangian of the chain of ``chain.py`` (link frames with
zero products of inertia, centres of mass in the link / joint-axis plane) and the motor
model of Eq. 3. It is checked against the independent Newton-Euler model in the tests.

Lagrangian coefficients, summed over the bodies of link 2 (c along the arm, e along
the axis) and link 3 (c along the forearm, e the body's offset along the axis in the
link-1 frame, i.e. shoulder offset plus its own):

    M11 = a0 + a1 S2^2 + a2 S23^2 + a3 S2 S23     M12 = b1 C2 + b2 C23   M13 = b2 C23
    M22 = g0 + 2 g C3                             M23 = d + g C3         M33 = d
    G2  = -k2 S2 - k23 S23                        G3  = -k23 S23
"""

from __future__ import annotations

import torch

from felnn.plant.chain import Chain
from felnn.plant.params import Puma260Params

__all__ = ["table1_true_weights"]


def table1_true_weights(
    params: Puma260Params, chain: Chain, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The 43 coefficients W with V = Phi(q, qd, qdd) . W exactly (V in volts).

    Args:
        params: Motor and geometry parameters.
        chain: The chain, with any payload already on link 3.
        dtype: Output dtype.

    Returns:
        Tensors of shapes (17,), (16,), (10,) in Table 1 order.
    """
    a_up = chain.origins[2][2]  # upper-arm length to joint 3
    off = chain.origins[2][1]  # joint 3 along the joint-2 axis
    g = params.gravity
    a0 = sum(b.inertia[2] + b.mass * (b.com[0] ** 2 + b.com[1] ** 2) for b in chain.bodies[0])
    a1 = a2 = a3 = b1 = b2 = g0 = gc = d = k2 = k23 = 0.0
    for b in chain.bodies[1]:
        ixx, iyy, izz = b.inertia
        m, e, c = b.mass, b.com[1], b.com[2]
        a0 += izz + m * e * e
        a1 += ixx - izz + m * c * c
        b1 += -m * c * e
        g0 += iyy + m * c * c
        k2 += g * m * c
    for b in chain.bodies[2]:
        ixx, iyy, izz = b.inertia
        m, e, c = b.mass, off + b.com[1], b.com[2]
        a0 += izz + m * e * e
        a1 += m * a_up * a_up
        a2 += ixx - izz + m * c * c
        a3 += 2.0 * m * a_up * c
        b1 += -m * e * a_up
        b2 += -m * e * c
        g0 += iyy + m * (a_up * a_up + c * c)
        gc += m * a_up * c
        d += iyy + m * c * c
        k2 += g * m * a_up
        k23 += g * m * c
    m1, m2, m3 = params.motors
    w1 = [a0 + m1.armature, a3, a1, a2, b1, b2, b2, 2 * a1, a3, a3, a3, 2 * a2, 2 * a2, b1, b2, m1.viscous, m1.coulomb]
    w2 = [b1, b2, g0 + m2.armature, 2 * gc, gc, d, a1, a2, a3 / 2, a3 / 2, 2 * gc, gc, m2.viscous, m2.coulomb, k2, k23]
    w3 = [b2, d, gc, d + m3.armature, a2, a3 / 2, gc, m3.viscous, m3.coulomb, k23]
    return tuple(torch.tensor(w, dtype=dtype) / m.gain for w, m in zip((w1, w2, w3), params.motors, strict=True))
