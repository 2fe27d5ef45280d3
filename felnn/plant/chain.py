"""A serial chain of revolute joints and rigid bodies: the one description from which
both the URDF (``urdf.py``) and the independent Newton-Euler model (``rne.py``) are built.

All link frames are parallel to the world frame at q = 0 (no fixed rotations), which is
enough for the PUMA and keeps both consumers simple.
"""

from __future__ import annotations

from dataclasses import dataclass

from felnn.plant.params import Puma260Params

__all__ = ["Body", "Chain", "puma260_chain"]

# The hand is a point mass; PyBullet needs a non-degenerate inertia, so it gets a tiny
# sphere's (2/5 m r^2 with r = 1 cm), and the independent model carries the same number.
_HAND_INERTIA = 1e-6


@dataclass(frozen=True)
class Body:
    """A rigid body fixed to a link.

    Attributes:
        name: Link name in the URDF.
        mass: Mass (kg).
        com: Centre of mass in the link frame (m), shape (3,).
        inertia: Principal moments about the centre of mass, in the link frame axes
            (kg m^2), shape (3,).
    """

    name: str
    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float]


@dataclass(frozen=True)
class Chain:
    """Revolute serial chain.

    Attributes:
        origins: Joint i's position in link i-1's frame (m), one (3,) tuple per joint.
        axes: Joint i's unit axis in its own frame, one (3,) tuple per joint.
        bodies: The rigid bodies on each moving link; the first is the link itself, the
            rest are fixed to it (in the URDF they become fixed-joint child links).
    """

    origins: tuple[tuple[float, float, float], ...]
    axes: tuple[tuple[float, float, float], ...]
    bodies: tuple[tuple[Body, ...], ...]

    @property
    def dof(self) -> int:
        return len(self.axes)


def puma260_chain(params: Puma260Params, payload: float = 0.0, dof: int = 3) -> Chain:
    """The PUMA 260 chain, with an optional point-mass payload (kg).

    ``dof=3``: the basal three joints, the wrist lumped as a point mass at the hand,
    where the payload goes. ``dof=6``: with the spherical wrist (joints 4-6 at the wrist
    centre); the payload sits at the flange.
    """
    if not payload >= 0.0:
        raise ValueError(f"payload mass must be non-negative, got {payload!r}")
    if dof not in (3, 6):
        raise ValueError(f"dof must be 3 or 6, got {dof!r}")
    p = params
    turret = Body("turret", p.turret_mass, (0.0, 0.0, 0.5 * p.shoulder_height), (p.turret_inertia,) * 3)
    ua, fa = p.upper_arm_link, p.forearm_link
    upper = Body("upper_arm", ua.mass, (0.0, ua.com_axis, ua.com_along), ua.inertia)
    fore = Body("forearm", fa.mass, (0.0, fa.com_axis, fa.com_along), fa.inertia)
    origins = ((0.0, 0.0, 0.0), (0.0, 0.0, p.shoulder_height), (0.0, p.shoulder_offset, p.upper_arm))
    axes = ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0))
    if dof == 3:
        hand = Body("hand", p.hand_mass + payload, (0.0, 0.0, p.forearm), (_HAND_INERTIA,) * 3)
        return Chain(origins=origins, axes=axes, bodies=((turret,), (upper,), (fore, hand)))
    wrist = [
        Body(name, w.mass, (0.0, w.com_axis, w.com_along), w.inertia)
        for name, w in zip(("wrist_roll", "wrist_pitch", "flange"), p.wrist_links, strict=True)
    ]
    last = (wrist[2],)
    if payload > 0.0:
        last += (Body("payload", payload, (0.0, 0.0, p.flange), (_HAND_INERTIA,) * 3),)
    return Chain(
        origins=(*origins, (0.0, 0.0, p.forearm), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        axes=(*axes, (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
        bodies=((turret,), (upper,), (fore,), (wrist[0],), (wrist[1],), last),
    )
