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

__all__ = ["Kinematics", "cross", "forward_pass", "skew", "to_child"]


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

    def child_maps(self, device, dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(maps (n, 3, 9), [p]x (n, 3, 3), [z]x (n, 3, 3)) for :func:`to_child`:
        ``maps[i] = [R0 | R0 [z]x | R0 z z^T]``, made once per device and dtype."""
        key = ("child", torch.device(device), dtype)
        if key not in self._tables:
            r0, p, z = self.tables(device, dtype)
            kz = skew(z)
            maps = torch.cat([r0, r0 @ kz, r0 @ (z[:, :, None] * z[:, None, :])], 2)
            self._tables[key] = (maps, skew(p), kz)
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


def to_child(maps: torch.Tensor, u: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """R^T u for row vectors u (..., 3): a parent-frame vector in joint i's frame.

    R = R0 Rot(z, q), so R^T u = Rot(z, -q) R0^T u = c v + s (v x z) + (1 - c) (v . z) z
    with v = R0^T u (Rodrigues'); all three come from one product with ``maps``
    (``Kinematics.child_maps()[0][i]``, (3, 9)), which costs far less than forming R.
    ``c``, ``s``: cos q and sin q, broadcastable against u[..., :1].
    """
    v = u @ maps
    return v[..., 6:] + c * (v[..., :3] - v[..., 6:]) + s * v[..., 3:6]


def forward_pass(
    kin: Kinematics,
    q: torch.Tensor,
    qd: torch.Tensor,
    qdd: torch.Tensor,
    gravity: float | None = None,
    rotations: bool = True,
):
    """Frame motion of every joint, base to tip, for a batch of states.

    Args:
        kin: The arm's kinematics.
        q, qd, qdd: Joint angles (rad), rates (rad/s), accelerations (rad/s^2), (B, n).
        gravity: Overrides ``kin.gravity`` (0 for the mass matrix).
        rotations: Also form each joint's rotation matrix ``R``.

    Returns:
        Lists over joints of, each in joint i's own frame: ``R`` (B, 3, 3), the rotation
        from frame i to its parent's (None without ``rotations``); ``c``, ``s`` (B, 1, 1),
        cos q_i and sin q_i for :func:`to_child`; ``p`` (3,), frame i's origin in its
        parent's; ``z`` (3,), the axis; ``w`` (B, 3) angular velocity (rad/s); ``dw``
        (B, 3) angular acceleration (rad/s^2); ``a`` (B, 3) linear acceleration of the
        origin, gravity included as an upward acceleration of the base (m/s^2).
    """
    r0, p, z = kin.tables(q.device, q.dtype)
    maps, kp, kz = kin.child_maps(q.device, q.dtype)
    batch = q.shape[0]
    w = torch.zeros(batch, 3, dtype=q.dtype, device=q.device)
    dw = torch.zeros_like(w)
    a = torch.zeros_like(w)
    a[:, 2] = kin.gravity if gravity is None else gravity
    cos_q, sin_q = torch.cos(q), torch.sin(q)
    out = {"R": [], "c": [], "s": [], "p": [], "z": [], "w": [], "dw": [], "a": []}
    for i in range(kin.dof):
        c, s = cos_q[:, i, None, None], sin_q[:, i, None, None]
        # Row vectors: x @ [p]x = x cross p.
        dwp, wp = (torch.stack([dw, w]) @ kp[i]).unbind(0)
        a, w_in, dw_in = to_child(maps[i], torch.stack([a + dwp + cross(w, wp), w, dw], 1), c, s).unbind(1)
        qd_i = qd[:, i, None]
        w = w_in + z[i] * qd_i
        dw = dw_in + z[i] * qdd[:, i, None] + (w_in @ kz[i]) * qd_i
        rot = r0[i] @ _rotation(z[i], q[:, i]) if rotations else None
        for key, val in (("R", rot), ("c", c), ("s", s), ("p", p[i]), ("z", z[i]), ("w", w), ("dw", dw), ("a", a)):
            out[key].append(val)
    return out
