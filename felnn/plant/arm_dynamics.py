"""Ground truth of an :class:`~felnn.plant.arm.ArmModel`: Newton-Euler inverse dynamics,
the mass matrix and the motor model, batched in torch (float64 for physics checks).

This is the plant's truth; the tests check it against pinocchio's RNEA and CRBA.
"""

from __future__ import annotations

import torch

from felnn.kinematics import Kinematics, cross, forward_pass

__all__ = ["inertia_matrices", "mass_matrix", "rnea"]


def inertia_matrices(params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(m (n,), h = m c (n, 3), I about the frame origin (n, 3, 3)) from dynamic
    parameters (n, 10) in pinocchio's order [m, hx, hy, hz, Ixx, Ixy, Iyy, Ixz, Iyz, Izz]."""
    m, h = params[:, 0], params[:, 1:4]
    ixx, ixy, iyy, ixz, iyz, izz = params[:, 4:].unbind(-1)
    inertia = torch.stack(
        [torch.stack([ixx, ixy, ixz], -1), torch.stack([ixy, iyy, iyz], -1), torch.stack([ixz, iyz, izz], -1)], -2
    )
    return m, h, inertia


def rnea(kin: Kinematics, params: torch.Tensor, q, qd, qdd, gravity: float | None = None) -> torch.Tensor:
    """Joint torques (N m), (B, n), of the rigid arm in states (B, n), by Newton-Euler."""
    m, h, inertia = inertia_matrices(params.to(q.dtype))
    fw = forward_pass(kin, q, qd, qdd, gravity)
    n = kin.dof
    force = torch.zeros_like(q[:, :3])
    moment = torch.zeros_like(force)
    tau = []
    for i in range(n - 1, -1, -1):
        w, dw, a = fw["w"][i], fw["dw"][i], fw["a"][i]
        f = m[i] * a + cross(dw, h[i].expand_as(a)) + cross(w, cross(w, h[i].expand_as(a)))
        iw = (inertia[i] @ w[..., None])[..., 0]
        nn = (inertia[i] @ dw[..., None])[..., 0] + cross(w, iw) + cross(h[i].expand_as(a), a)
        if i + 1 < n:
            rot, p = fw["R"][i + 1], fw["p"][i + 1]
            rf = (rot @ force[..., None])[..., 0]
            moment = nn + (rot @ moment[..., None])[..., 0] + cross(p.expand_as(rf), rf)
            force = f + rf
        else:
            force, moment = f, nn
        tau.append(moment @ fw["z"][i])
    return torch.stack(tau[::-1], -1)


def mass_matrix(kin: Kinematics, params: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """M(q) (B, n, n) of the rigid arm: Newton-Euler with unit accelerations, no gravity."""
    batch, n = q.shape
    eye = torch.eye(n, dtype=q.dtype, device=q.device)
    qq = q[:, None, :].expand(batch, n, n).reshape(-1, n)
    cols = rnea(kin, params, qq, torch.zeros_like(qq), eye.expand(batch, n, n).reshape(-1, n), gravity=0.0)
    return cols.reshape(batch, n, n).transpose(-1, -2)
