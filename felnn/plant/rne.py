"""Recursive Newton-Euler inverse dynamics of a revolute chain, batched in torch.

This is the independent ground truth: it reads only the :class:`Chain` description and
never goes through PyBullet or the Table-1 basis. Everything is expressed in the world
frame, moments about each joint's origin (Luh, Walker & Paul 1980, world-frame form).
"""

from __future__ import annotations

import torch

from felnn.plant.chain import Chain

__all__ = ["mass_matrix", "rne"]


def _rotation(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues rotation about a unit axis (3,) by angles (...,) -> (..., 3, 3)."""
    x, y, z = axis.unbind()
    c, s = torch.cos(angle), torch.sin(angle)
    t = 1.0 - c
    rows = [
        [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
        [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
        [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
    ]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def _lumped(bodies, dtype, device):
    """Mass, first moment and inertia about the link origin of a link's bodies."""
    mass = sum(b.mass for b in bodies)
    first = torch.zeros(3, dtype=dtype, device=device)
    inertia = torch.zeros(3, 3, dtype=dtype, device=device)
    eye = torch.eye(3, dtype=dtype, device=device)
    for b in bodies:
        c = torch.tensor(b.com, dtype=dtype, device=device)
        first = first + b.mass * c
        # Parallel-axis theorem: about the link origin.
        inertia = inertia + torch.diag(torch.tensor(b.inertia, dtype=dtype, device=device))
        inertia = inertia + b.mass * (torch.dot(c, c) * eye - torch.outer(c, c))
    return mass, first, inertia


def rne(chain: Chain, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, gravity: float = 9.81) -> torch.Tensor:
    """Joint torques that realize (q, qd, qdd) for the rigid chain alone.

    Args:
        chain: The chain description.
        q: Joint angles (rad), shape (..., n).
        qd: Joint velocities (rad/s), shape (..., n).
        qdd: Joint accelerations (rad/s^2), shape (..., n).
        gravity: Gravitational acceleration along -z (m/s^2).

    Returns:
        Joint torques (N m), shape (..., n). Motors and friction are not included.
    """
    n = chain.dof
    if q.shape[-1] != n or qd.shape != q.shape or qdd.shape != q.shape:
        raise ValueError(
            f"q, qd, qdd must all have shape (..., {n}); got {tuple(q.shape)}, {tuple(qd.shape)}, {tuple(qdd.shape)}"
        )
    dtype, device = q.dtype, q.device
    batch = q.shape[:-1]

    def vec(v):
        return torch.tensor(v, dtype=dtype, device=device).expand(*batch, 3)

    rot = torch.eye(3, dtype=dtype, device=device).expand(*batch, 3, 3)
    pos = torch.zeros(*batch, 3, dtype=dtype, device=device)
    omega = torch.zeros(*batch, 3, dtype=dtype, device=device)
    alpha = torch.zeros_like(omega)
    acc = vec((0.0, 0.0, gravity))  # base accelerates upward: gravity for free
    frames = []
    for i in range(n):
        r = torch.einsum("...ij,...j->...i", rot, vec(chain.origins[i]))
        # The origin's acceleration uses the parent's rates, before joint i adds its own.
        acc = acc + torch.cross(alpha, r, dim=-1) + torch.cross(omega, torch.cross(omega, r, dim=-1), dim=-1)
        pos = pos + r
        axis_local = torch.tensor(chain.axes[i], dtype=dtype, device=device)
        z = torch.einsum("...ij,j->...i", rot, axis_local)
        rot = rot @ _rotation(axis_local, q[..., i])
        w_new = omega + z * qd[..., i : i + 1]
        alpha = alpha + z * qdd[..., i : i + 1] + torch.cross(omega, z * qd[..., i : i + 1], dim=-1)
        omega = w_new
        frames.append((rot, pos, z, omega, alpha, acc))

    tau = []
    f_next = torch.zeros(*batch, 3, dtype=dtype, device=device)
    n_next = torch.zeros_like(f_next)
    p_next = None
    for i in reversed(range(n)):
        rot, pos, z, omega, alpha, acc = frames[i]
        mass, first_local, inertia_local = _lumped(chain.bodies[i], dtype, device)
        mc = torch.einsum("...ij,j->...i", rot, first_local)  # m * (c - p), world
        inertia = rot @ inertia_local @ rot.transpose(-1, -2)  # about the joint origin
        # Newton-Euler about the (accelerating) joint origin:
        # f = m a + alpha x mc + omega x (omega x mc)
        # n = I alpha + omega x I omega + mc x a
        force = mass * acc + torch.cross(alpha, mc, dim=-1) + torch.cross(omega, torch.cross(omega, mc, dim=-1), dim=-1)
        i_alpha = torch.einsum("...ij,...j->...i", inertia, alpha)
        i_omega = torch.einsum("...ij,...j->...i", inertia, omega)
        moment = i_alpha + torch.cross(omega, i_omega, dim=-1) + torch.cross(mc, acc, dim=-1)
        f_tot = force + f_next
        n_tot = moment + n_next
        if p_next is not None:
            n_tot = n_tot + torch.cross(p_next - pos, f_next, dim=-1)
        tau.append((n_tot * z).sum(-1))
        f_next, n_next, p_next = f_tot, n_tot, pos
    return torch.stack(tau[::-1], dim=-1)


def mass_matrix(chain: Chain, q: torch.Tensor) -> torch.Tensor:
    """Joint-space inertia matrix of the rigid chain, shape (..., n, n), by n RNE calls."""
    n = chain.dof
    eye = torch.eye(n, dtype=q.dtype, device=q.device)
    qs = q.unsqueeze(-2).expand(*q.shape[:-1], n, n)
    cols = rne(chain, qs, torch.zeros_like(qs), eye.expand_as(qs), gravity=0.0)
    return cols.transpose(-1, -2)
