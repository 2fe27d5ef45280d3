"""The PUMA 260 plant: a PyBullet arm driven by motor voltage (Eq. 3).

One physics step carries the motor model exactly (docs/reference.md, section 3):

1. read q, qd;
2. u = C V - B qd - Fc sig(qd);
3. M = PyBullet mass matrix, h = PyBullet bias torques (gravity, Coriolis);
4. qdd* = (M + A)^-1 (u - h);
5. apply tau = u - A qdd* and step: PyBullet then realizes qdd = M^-1 (tau - h) = qdd*.

PyBullet has no rotor inertia, so step 5 is how the armature A enters without leaking
into other joints (pitfall 5). The voltage is a zero-order hold over ``control_dt``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from felnn.plant.bullet import BulletSim
from felnn.plant.chain import puma260_chain
from felnn.plant.ground_truth import forward_dynamics as _forward_dynamics
from felnn.plant.ground_truth import inverse_dynamics as _inverse_dynamics
from felnn.plant.params import Puma260Params
from felnn.plant.table1_weights import table1_true_weights
from felnn.plant.urdf import chain_to_urdf
from felnn.plant.voltage_arm import (
    MAX_CONTROL_DT,
    MAX_JOINT_SPEED,
    MAX_PAYLOAD,
    MAX_SUBSTEPS,
    VoltageArm,
    _positive_number,
    physics_substeps,
)

__all__ = ["MAX_CONTROL_DT", "MAX_JOINT_SPEED", "MAX_PAYLOAD", "MAX_SUBSTEPS", "PAPER_PAYLOAD", "PumaPlant"]

#: The payload of the paper's Experiment IV (kg).
PAPER_PAYLOAD = 0.315


class PumaPlant(VoltageArm):
    """The basal three joints of a PUMA 260, simulated in PyBullet and driven by voltage.

    Args:
        params: Physical parameters (defaults: :class:`Puma260Params`).
        physics_dt: Physics step (s). 1 ms by default.
        control_dt: Control period, the zero-order-hold interval of the voltage (s).
            Must be an integer multiple of ``physics_dt``. 10 ms by default, as in the paper.
        encoder_resolution: If given, measured angles are rounded to this many rad.
        dof: 3 (the basal joints, the paper's arm) or 6 (with the spherical wrist of
            ``Puma260Params.wrist_links``; true weights from :mod:`felnn.symbolic`).

    Attributes:
        params: The parameters.
        control_dt: Control period (s).
        physics_dt: Physics step (s).
        payload: Mass of the point payload at the hand now (kg).
    """

    def __init__(
        self,
        params: Puma260Params | None = None,
        *,
        physics_dt: float = 1e-3,
        control_dt: float = 1e-2,
        encoder_resolution: float | None = None,
        dof: int = 3,
    ) -> None:
        if isinstance(dof, bool) or not isinstance(dof, int) or dof not in (3, 6):
            raise ValueError(f"dof must be the integer 3 or 6, got dof={dof!r}")
        if params is not None and not isinstance(params, Puma260Params):
            raise TypeError(f"params must be a Puma260Params, got {type(params).__name__}")
        self.params = params if params is not None else Puma260Params()
        self._dof = dof
        physics_dt = _positive_number("physics_dt", physics_dt)
        control_dt = _positive_number("control_dt", control_dt)
        n_sub = physics_substeps(physics_dt, control_dt)
        if encoder_resolution is not None:
            encoder_resolution = _positive_number("encoder_resolution", encoder_resolution)
        self.physics_dt = float(physics_dt)
        self.control_dt = float(control_dt)
        self.encoder_resolution = encoder_resolution
        self._n_sub = n_sub
        self.payload = 0.0
        self._chain = puma260_chain(self.params, dof=dof)
        self._limits = self.params.limits_for(dof)
        self._motors = self.params.motors_for(dof)
        self._sim = BulletSim(chain_to_urdf(self._chain, limits=self._limits), physics_dt, self.params.gravity)
        self._basis = None
        m = self._motors
        self._vmax = [mm.voltage_limit for mm in m]
        self._arm = [mm.armature for mm in m]
        self._visc = [mm.viscous for mm in m]
        self._coul = [mm.coulomb for mm in m]
        self._gain = [mm.gain for mm in m]
        self._inv_width = 1.0 / self.params.coulomb_width
        # The n-joint step works on arrays; the 3-joint one (_advance) on the lists above.
        self._motor_arrays = tuple(np.array(x) for x in (self._arm, self._gain, self._visc, self._coul))
        self._steps = 0
        self._states = None
        self._last_list = [0.0] * dof
        self.reset()

    def _new_sim(self) -> BulletSim:
        urdf = chain_to_urdf(self._chain, limits=self._limits)
        return BulletSim(urdf, self.physics_dt, self.params.gravity)

    # ------------------------------------------------------------------ state
    @property
    def dof(self) -> int:
        return self._dof

    @property
    def limits(self) -> tuple[tuple[float, float], ...]:
        """(lower, upper) per joint (rad)."""
        return tuple(self._limits)

    @property
    def chain(self):
        """The arm's description (:class:`felnn.plant.chain.Chain`), with the current
        payload: ground truth, for :func:`felnn.symbolic_basis`, tests and reports."""
        return self._chain

    # ------------------------------------------------------------------ stepping
    def step_list(self, voltage: list[float]) -> list[float]:
        """:meth:`step` on Python floats in and out: the fast path of the learning loop."""
        if len(voltage) != self._dof:
            raise ValueError(f"voltage must have {self._dof} entries, got {voltage!r}")
        if not all(math.isfinite(x) for x in voltage):
            raise ValueError(f"voltage must be finite, got {voltage!r}")
        if self._dof != 3:
            v = [min(max(x, -lim), lim) for x, lim in zip(voltage, self._vmax, strict=True)]
            self._last_list = v
            return self._quantize(self._advance_n(v, self._n_sub))
        v0, v1, v2 = (min(max(x, -lim), lim) for x, lim in zip(voltage, self._vmax, strict=True))
        self._last_list = [v0, v1, v2]
        return self._quantize(self._advance(v0, v1, v2, self._n_sub))

    def _advance_n(self, v: list[float], n_steps: int) -> list[float]:
        # The same physics step as _advance, for any number of joints, with numpy's solve.
        sim = self._sim
        get_states, mass_matrix, bias = sim.get_states, sim.mass_matrix, sim.bias
        set_torques, step = sim.set_torques, sim.step
        arm, gain, visc, coul = self._motor_arrays
        cv = gain * np.array(v)
        iw = self._inv_width
        zero = [0.0] * self._dof
        states = self._states if self._states is not None else get_states()
        for _ in range(n_steps):
            q = [st[0] for st in states]
            w = np.array([st[1] for st in states])
            u = cv - visc * w - coul * np.tanh(w * iw)
            m = np.array(mass_matrix(q))
            m[np.diag_indices_from(m)] += arm
            x = np.linalg.solve(m, u - np.array(bias(q, w.tolist(), zero)))
            set_torques(forces=(u - arm * x).tolist())
            step()
            states = get_states()
        self._steps += n_steps
        self._states = states
        return [st[0] for st in states]

    def _advance(self, v0: float, v1: float, v2: float, n: int) -> list[float]:
        # Everything here is Python floats: for 3x3 work that beats any array call.
        sim = self._sim
        get_states, mass_matrix, bias = sim.get_states, sim.mass_matrix, sim.bias
        set_torques, step = sim.set_torques, sim.step
        a0, a1, a2 = self._arm
        b0, b1, b2 = self._visc
        f0, f1, f2 = self._coul
        g0, g1, g2 = self._gain
        cv0, cv1, cv2 = g0 * v0, g1 * v1, g2 * v2
        iw = self._inv_width
        tanh = math.tanh
        zero = [0.0, 0.0, 0.0]
        s0, s1, s2 = self._states if self._states is not None else get_states()
        for _ in range(n):
            q = [s0[0], s1[0], s2[0]]
            w0, w1, w2 = s0[1], s1[1], s2[1]
            u0 = cv0 - b0 * w0 - f0 * tanh(w0 * iw)
            u1 = cv1 - b1 * w1 - f1 * tanh(w1 * iw)
            u2 = cv2 - b2 * w2 - f2 * tanh(w2 * iw)
            (m00, m01, m02), (_, m11, m12), (_, _, m22) = mass_matrix(q)
            h0, h1, h2 = bias(q, [w0, w1, w2], zero)
            m00 += a0
            m11 += a1
            m22 += a2
            r0, r1, r2 = u0 - h0, u1 - h1, u2 - h2
            # Symmetric 3x3 solve by cofactors.
            c00 = m11 * m22 - m12 * m12
            c01 = m02 * m12 - m01 * m22
            c02 = m01 * m12 - m02 * m11
            c11 = m00 * m22 - m02 * m02
            c12 = m01 * m02 - m00 * m12
            c22 = m00 * m11 - m01 * m01
            inv_det = 1.0 / (m00 * c00 + m01 * c01 + m02 * c02)
            x0 = (c00 * r0 + c01 * r1 + c02 * r2) * inv_det
            x1 = (c01 * r0 + c11 * r1 + c12 * r2) * inv_det
            x2 = (c02 * r0 + c12 * r1 + c22 * r2) * inv_det
            set_torques(forces=[u0 - a0 * x0, u1 - a1 * x1, u2 - a2 * x2])
            step()
            s0, s1, s2 = get_states()
        self._steps += n
        # The read that ends this period starts the next one.
        self._states = (s0, s1, s2)
        return [s0[0], s1[0], s2[0]]

    # ------------------------------------------------------------------ payload
    def attach_payload(self, mass: float = PAPER_PAYLOAD) -> None:
        """Attach a point mass (kg) at the hand, while running. Replaces any payload."""
        if isinstance(mass, bool) or not isinstance(mass, (int, float)):
            raise TypeError(f"payload mass must be a number (kg), got {mass!r}")
        if not (math.isfinite(mass) and 0.0 <= mass <= MAX_PAYLOAD):
            raise ValueError(f"payload mass must be between 0 and MAX_PAYLOAD={MAX_PAYLOAD} kg, got {mass!r}")
        q, qd = self.state()
        self.payload = float(mass)
        self._chain = puma260_chain(self.params, self.payload, self._dof)
        # A fresh client, not changeDynamics in place: PyBullet's mass-matrix and
        # inverse-dynamics calls keep a cached model that changeDynamics does not
        # update (pitfall 11; the tests caught it). The new client is made before the
        # old one closes, so no freed address can be reused.
        old = self._sim
        self._sim = self._new_sim()
        self._sim.reset_joints(q.tolist(), qd.tolist())
        self._states = None
        old.close()

    # ------------------------------------------------------------------ truth
    def inverse_dynamics(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        """Voltage (V) that realizes (q, qd, qdd) now, by the independent Newton-Euler
        model plus the motor model; shapes (..., dof). Ignores the voltage limit."""
        return _inverse_dynamics(self.params, self._chain, *self._tensors(q, qd, qdd), motors=self._motors)

    def frozen_inverse_dynamics(self):
        """:meth:`inverse_dynamics` of the arm as it is now, as a callable that a later
        payload change does not affect (the computed-torque baseline's model)."""
        params, chain, motors, tensors = self.params, self._chain, self._motors, self._tensors

        def inverse_dynamics(q, qd, qdd):
            return _inverse_dynamics(params, chain, *tensors(q, qd, qdd), motors=motors)

        return inverse_dynamics

    def forward_dynamics(self, q: torch.Tensor, qd: torch.Tensor, voltage: torch.Tensor) -> torch.Tensor:
        """Joint accelerations (rad/s^2) under voltage (no saturation), by the
        independent model; shapes (..., dof)."""
        return _forward_dynamics(self.params, self._chain, *self._tensors(q, qd, voltage), motors=self._motors)

    def _tensors(self, *xs):
        return _as_tensors(*xs, n=self._dof)

    def true_weights(self, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, ...]:
        """The exact weights for the current payload, with V = Phi . W.

        3 DOF: the Table-1 coefficients, (17,), (16,), (10,). 6 DOF: the coefficients
        of the generated symbolic basis. Either way ``basis()(q, qd, qdd)[j] @ W[j]``
        is joint j's voltage.
        """
        if self._dof == 3:
            return table1_true_weights(self.params, self._chain, dtype)
        return self.basis().true_weights(self._chain, self._motors, dtype)

    def basis(self):
        """The subsystem basis that :meth:`true_weights` is the weight vector of.

        3 DOF: Table 1 (:class:`felnn.Table1Basis`); the generator's compact form gives
        the same 43 functions (tested). 6 DOF: the symbolic basis of this arm's
        structure (:mod:`felnn.symbolic`, proportional terms merged within each kind:
        160 subsystems, the exact basis FEL learns fastest with), derived from the
        nominal description and cached on disk. Neither depends on the payload, which
        changes the weights only; a learner may use the basis, as the paper's learner
        used Table 1.
        """
        if self._basis is None:
            if self._dof == 3:
                from felnn.models import Table1Basis

                self._basis = Table1Basis(sign_width=self.params.coulomb_width)
            else:
                from felnn.symbolic import symbolic_basis

                self._basis = symbolic_basis(puma260_chain(self.params, dof=self._dof), gravity=self.params.gravity,
                                             merge="kind", sign_width=self.params.coulomb_width)  # fmt: skip
        return self._basis


def _as_tensors(*xs, n: int = 3):
    out = []
    for x in xs:
        t = torch.as_tensor(x, dtype=torch.float64) if not isinstance(x, torch.Tensor) else x
        if t.shape[-1:] != (n,):
            raise ValueError(f"expected shape (..., {n}), got {tuple(t.shape)}")
        out.append(t)
    return out
