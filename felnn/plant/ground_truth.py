"""Independent inverse and forward dynamics of the motorized chain (Eq. 3 and 4).

Eq. 3: (A + M(q)) qdd + h(q, qd) + B qd + Fc sig(qd) = C V, with M and h from the
Newton-Euler model of ``rne.py``. Nothing here goes through PyBullet or Table 1.
"""

from __future__ import annotations

import torch

from felnn.plant.chain import Chain
from felnn.plant.params import Puma260Params
from felnn.plant.rne import mass_matrix, rne

__all__ = ["forward_dynamics", "inverse_dynamics", "motor_vectors"]


def motor_vectors(params: Puma260Params, dtype=torch.float64, device=None, motors=None):
    """(A, B, Fc, C) as tensors of shape (n,): armature, viscous, Coulomb, gain.

    ``motors``: the motors to use (default ``params.motors``, the 3-DOF arm's)."""
    motors = params.motors if motors is None else motors

    def t(attr):
        return torch.tensor([getattr(m, attr) for m in motors], dtype=dtype, device=device)

    return t("armature"), t("viscous"), t("coulomb"), t("gain")


def _sig(qd: torch.Tensor, width: float) -> torch.Tensor:
    return torch.tanh(qd / width)


def inverse_dynamics(
    params: Puma260Params, chain: Chain, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, motors=None
) -> torch.Tensor:
    """Motor voltage (V) that realizes (q, qd, qdd); shapes (..., n) in and out.

    The result ignores the voltage limit: it is what an ideal amplifier would need.
    """
    a, b, fc, c = motor_vectors(params, q.dtype, q.device, motors)
    tau = rne(chain, q, qd, qdd, params.gravity)
    return (tau + a * qdd + b * qd + fc * _sig(qd, params.coulomb_width)) / c


def forward_dynamics(
    params: Puma260Params, chain: Chain, q: torch.Tensor, qd: torch.Tensor, voltage: torch.Tensor, motors=None
) -> torch.Tensor:
    """Joint accelerations (rad/s^2) under motor voltage V; shapes (..., n).

    qdd = (A + M)^-1 (C V - h - B qd - Fc sig(qd)), with h = RNE(q, qd, 0).
    """
    a, b, fc, c = motor_vectors(params, q.dtype, q.device, motors)
    h = rne(chain, q, qd, torch.zeros_like(q), params.gravity)
    m = mass_matrix(chain, q) + torch.diag_embed(a.expand_as(q))
    rhs = c * voltage - h - b * qd - fc * _sig(qd, params.coulomb_width)
    return torch.linalg.solve(m, rhs.unsqueeze(-1)).squeeze(-1)
