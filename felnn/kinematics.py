"""The kinematics of a serial arm, batched in torch: what a learner may know of an arm.

:class:`Kinematics` holds each joint's frame at q = 0 relative to its parent's and its
unit axis, and the gravity; no mass or inertia. :func:`forward_pass` propagates the
joint frames' angular velocities, angular accelerations and linear accelerations (with
gravity as an upward acceleration of the base) from the base to the tip, the first half
of the Newton-Euler recursion, for any batch of states on any device.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

__all__ = ["Kinematics", "cross", "forward_pass", "skew"]


@dataclass(frozen=True)
class Kinematics:
    """Frames and axes of a serial arm of revolute joints.

    Attributes:
        origins: Per joint, the 4x4 transform from the parent joint's frame to this
            joint's frame at q = 0 (nested sequences).
        axes: Per joint, the unit rotation axis in its own frame.
        gravity: Gravitational acceleration along -z of the base (m/s^2).
        names: Joint names.
    """

    origins: tuple
    axes: tuple
    gravity: float = 9.81
    names: tuple = ()
    _tables: dict = field(default_factory=dict, compare=False, repr=False, hash=False)

    def __post_init__(self) -> None:
        if len(self.origins) != len(self.axes) or not self.axes:
            raise ValueError(
                f"origins and axes must give one entry per joint, got {len(self.origins)} and {len(self.axes)}"
            )

    @property
    def dof(self) -> int:
        return len(self.axes)

    def tables(self, device, dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(R0 (n, 3, 3), p (n, 3), z (n, 3)): rotation and translation of each origin and
        the axes, as tensors on ``device``, made once per device and dtype."""
        key = (torch.device(device), dtype)
        if key not in self._tables:
            t = torch.tensor([list(map(list, o)) for o in self.origins], dtype=dtype, device=device)
            z = torch.tensor([list(a) for a in self.axes], dtype=dtype, device=device)
            self._tables[key] = (t[:, :3, :3].contiguous(), t[:, :3, 3].contiguous(), z)
        return self._tables[key]


def skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) with skew(a) @ b = a x b."""
    x, y, zc = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([torch.stack([o, -zc, y], -1), torch.stack([zc, o, -x], -1), torch.stack([-y, x, o], -1)], -2)


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a x b over the last dimension, broadcasting the others."""
    a, b = torch.broadcast_tensors(a, b)
    return torch.linalg.cross(a, b, dim=-1)


def _rotation(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotation by ``angle`` (...,) about the unit ``axis`` (3,): Rodrigues' formula."""
    k = skew(axis)
    s, c = torch.sin(angle)[..., None, None], torch.cos(angle)[..., None, None]
    eye = torch.eye(3, dtype=angle.dtype, device=angle.device)
    return eye + s * k + (1 - c) * (k @ k)


def forward_pass(kin: Kinematics, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, gravity: float | None = None):
    """Frame motion of every joint, base to tip, for a batch of states.

    Args:
        kin: The arm's kinematics.
        q, qd, qdd: Joint angles (rad), rates (rad/s), accelerations (rad/s^2), (B, n).
        gravity: Overrides ``kin.gravity`` (0 for the mass matrix).

    Returns:
        Lists over joints of, each in joint i's own frame: ``R`` (B, 3, 3), the rotation
        from frame i to its parent's; ``p`` (3,), frame i's origin in its parent's;
        ``z`` (3,), the axis; ``w`` (B, 3) angular velocity (rad/s); ``dw`` (B, 3)
        angular acceleration (rad/s^2); ``a`` (B, 3) linear acceleration of the origin,
        gravity included as an upward acceleration of the base (m/s^2).
    """
    r0, p, z = kin.tables(q.device, q.dtype)
    batch = q.shape[0]
    w = torch.zeros(batch, 3, dtype=q.dtype, device=q.device)
    dw = torch.zeros_like(w)
    a = torch.zeros_like(w)
    a[:, 2] = kin.gravity if gravity is None else gravity
    out = {"R": [], "p": [], "z": [], "w": [], "dw": [], "a": []}
    for i in range(kin.dof):
        rot = r0[i] @ _rotation(z[i], q[:, i])
        rt = rot.transpose(-1, -2)
        a = (rt @ (a + cross(dw, p[i]) + cross(w, cross(w, p[i])))[..., None])[..., 0]
        w_in = (rt @ w[..., None])[..., 0]
        zq = z[i] * qd[:, i, None]
        w = w_in + zq
        dw = (rt @ dw[..., None])[..., 0] + z[i] * qdd[:, i, None] + cross(w_in, zq)
        for key, val in (("R", rot), ("p", p[i]), ("z", z[i]), ("w", w), ("dw", dw), ("a", a)):
            out[key].append(val)
    return out
