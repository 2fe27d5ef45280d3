"""Any fixed-base serial arm from a URDF: joints, bodies and their ground truth.

:func:`load_urdf` reads a URDF with ``yourdfpy`` (a maintained parser; meshes are never
loaded, so a URDF whose mesh files are missing still loads) and reduces its tree to the
serial chain of revolute joints from the root to an end link:

- every link attached to a chain link by a fixed joint is merged into that link's body;
- a movable branch off the chain (a gripper's fingers) is locked at joint value 0 and
  merged the same way, as pinocchio's ``buildReducedModel`` does;
- each inertial is moved into its joint's frame, its own ``rpy`` included.

The result, :class:`ArmModel`, holds each joint's frame at q = 0 relative to its parent
joint's frame, its unit axis, its limits, and the rigid body it moves: mass, centre of
mass and inertia about the centre of mass, all in the joint's frame. Its
:meth:`ArmModel.kinematics` is the part a learner may see (:mod:`felnn.kinematics`);
the masses and inertias are ground truth.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

__all__ = ["ArmBody", "ArmJoint", "ArmModel", "URDFError", "arm_from_chain", "load_urdf"]


class URDFError(ValueError):
    """A URDF that felnn cannot turn into a fixed-base serial arm; names the joint or link."""


@dataclass(frozen=True)
class ArmJoint:
    """One revolute joint.

    Attributes:
        name: The URDF joint name.
        origin: 4x4 transform from the parent joint's frame (the base for the first
            joint) to this joint's frame at q = 0, as nested tuples.
        axis: Unit rotation axis in this joint's frame.
        lower: Lower position limit (rad); -inf for a continuous joint.
        upper: Upper position limit (rad); +inf for a continuous joint.
        velocity: Velocity limit (rad/s); inf if the URDF gives none.
        effort: Effort limit (N m); inf if the URDF gives none.
    """

    name: str
    origin: tuple
    axis: tuple[float, float, float]
    lower: float
    upper: float
    velocity: float
    effort: float


@dataclass(frozen=True)
class ArmBody:
    """The rigid body a joint moves, in that joint's frame.

    Attributes:
        mass: kg.
        com: Centre of mass (m).
        inertia: 3x3 inertia about the centre of mass (kg m^2), nested tuples.
        links: The URDF links merged into it.
    """

    mass: float
    com: tuple[float, float, float]
    inertia: tuple
    links: tuple[str, ...]

    def dynamic_parameters(self) -> np.ndarray:
        """[m, m cx, m cy, m cz, Ixx, Ixy, Iyy, Ixz, Iyz, Izz] with the inertia about the
        joint frame's origin: the column order of pinocchio's regressor."""
        m, c, ic = self.mass, np.array(self.com), np.array(self.inertia)
        io = ic + m * (c @ c * np.eye(3) - np.outer(c, c))
        return np.array([m, *(m * c), io[0, 0], io[0, 1], io[1, 1], io[0, 2], io[1, 2], io[2, 2]])


@dataclass(frozen=True)
class ArmModel:
    """A fixed-base serial arm of revolute joints (see the module docstring).

    Attributes:
        name: The robot's name.
        joints: One :class:`ArmJoint` per degree of freedom, base to tip.
        bodies: The body each joint moves, same order.
        base_link: The URDF root link (fixed to the world).
        end_link: The URDF link the chain ends at.
        gravity: Gravitational acceleration along -z of the base (m/s^2).
    """

    name: str
    joints: tuple[ArmJoint, ...]
    bodies: tuple[ArmBody, ...]
    base_link: str
    end_link: str
    gravity: float = 9.81

    @property
    def dof(self) -> int:
        return len(self.joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def limits(self) -> tuple[tuple[float, float], ...]:
        """(lower, upper) per joint (rad)."""
        return tuple((j.lower, j.upper) for j in self.joints)

    def kinematics(self):
        """What a learner may know of the arm: frames, axes and gravity, no inertia."""
        from felnn.kinematics import Kinematics

        return Kinematics(
            origins=tuple(j.origin for j in self.joints), axes=tuple(j.axis for j in self.joints),
            gravity=self.gravity, names=self.joint_names,
        )  # fmt: skip

    def dynamic_parameters(self) -> np.ndarray:
        """(dof, 10): :meth:`ArmBody.dynamic_parameters` of every body."""
        return np.stack([b.dynamic_parameters() for b in self.bodies])

    def with_payload(self, mass: float) -> ArmModel:
        """The arm with a point mass (kg) at the origin of the last joint's frame added."""
        last = self.bodies[-1]
        merged = _combine([(last.mass, np.array(last.com), np.array(last.inertia)),
                           (float(mass), np.zeros(3), np.zeros((3, 3)))])  # fmt: skip
        bodies = (*self.bodies[:-1], _body(*merged, (*last.links, "payload")))
        return replace(self, bodies=bodies)

    def to_urdf(self, limits: bool = True) -> str:
        """A URDF of just this serial chain (one link per body, inertia in principal axes):
        what the simulator loads, so that it and the ground truth describe one arm.

        Args:
            limits: Write the joint limits. The plant writes none (lower > upper, which
                PyBullet reads as unlimited): a joint stop is not in the dynamics model.
        """
        # The base is fixed: its inertial only keeps PyBullet from inventing one.
        base = (
            '  <link name="base">\n    <inertial>\n      <mass value="1.0"/>\n'
            '      <inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/>\n    </inertial>\n  </link>\n'
        )
        parts = [f'<?xml version="1.0"?>\n<robot name="{self.name}">\n{base}']
        parent = "base"
        for i, (j, b) in enumerate(zip(self.joints, self.bodies, strict=True)):
            link = f"body{i + 1}"
            xyz, rpy = _xyz_rpy(np.array(j.origin))
            lo, hi = (j.lower, j.upper) if math.isfinite(j.lower) and math.isfinite(j.upper) else (-1e9, 1e9)
            if not limits:
                lo, hi = 1.0, -1.0
            kind = "revolute" if math.isfinite(j.lower) else "continuous"
            vel = j.velocity if math.isfinite(j.velocity) else 1e9
            eff = j.effort if math.isfinite(j.effort) else 1e9
            parts.append(
                f'  <joint name="{j.name}" type="{kind}">\n    <parent link="{parent}"/>\n    <child link="{link}"/>\n'
                f'    <origin xyz="{_f3(xyz)}" rpy="{_f3(rpy)}"/>\n    <axis xyz="{_f3(j.axis)}"/>\n'
                f'    <limit lower="{lo!r}" upper="{hi!r}" velocity="{vel!r}" effort="{eff!r}"/>\n  </joint>\n'
            )
            principal, rot = np.linalg.eigh(np.array(b.inertia))
            if np.linalg.det(rot) < 0:
                rot[:, 0] = -rot[:, 0]
            _, irpy = _xyz_rpy(np.block([[rot, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]))
            ixx, iyy, izz = (max(float(v), 0.0) for v in principal)
            parts.append(
                f'  <link name="{link}">\n    <inertial>\n      <origin xyz="{_f3(b.com)}" rpy="{_f3(irpy)}"/>\n'
                f'      <mass value="{b.mass!r}"/>\n'
                f'      <inertia ixx="{ixx!r}" ixy="0" ixz="0" iyy="{iyy!r}" iyz="0" izz="{izz!r}"/>\n'
                "    </inertial>\n  </link>\n"
            )
            parent = link
        parts.append("</robot>\n")
        return "".join(parts)


def arm_from_chain(chain, limits, *, effort, velocity, gravity: float = 9.81, name: str = "arm") -> ArmModel:
    """The :class:`ArmModel` of a :class:`felnn.plant.chain.Chain` (frames parallel to
    the world at q = 0), each link's bodies merged into one.

    Args:
        chain: The chain.
        limits: (lower, upper) per joint (rad).
        effort: Effort limit per joint (N m).
        velocity: Velocity limit per joint (rad/s).
        gravity: Gravitational acceleration along -z (m/s^2).
        name: Robot name.
    """
    joints, bodies = [], []
    for i in range(chain.dof):
        origin = np.eye(4)
        origin[:3, 3] = chain.origins[i]
        lo, hi = limits[i]
        joints.append(ArmJoint(f"joint{i + 1}", _as_tuple4(origin), tuple(float(a) for a in chain.axes[i]),
                               float(lo), float(hi), float(velocity[i]), float(effort[i])))  # fmt: skip
        parts = [
            (b.mass, np.array(b.com, dtype=float), np.diag(np.array(b.inertia, dtype=float))) for b in chain.bodies[i]
        ]
        bodies.append(_body(*_combine(parts), tuple(b.name for b in chain.bodies[i])))
    return ArmModel(name, tuple(joints), tuple(bodies), "base", chain.bodies[-1][0].name, float(gravity))


def _f3(v) -> str:
    return " ".join(repr(float(x)) for x in v)


def _xyz_rpy(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation and URDF roll-pitch-yaw (R = Rz(y) Ry(p) Rx(r)) of a 4x4 transform.

    Roll first, then pitch and yaw from R Rx(roll)^T = Rz(y) Ry(p): exact to rounding
    everywhere, the gimbal-locked pitch of +-pi/2 included.
    """
    r = t[:3, :3]
    roll = math.atan2(r[2, 1], r[2, 2])
    c, s = math.cos(roll), math.sin(roll)
    m = r @ np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    pitch = math.atan2(-m[2, 0], m[2, 2])
    yaw = math.atan2(-m[0, 1], m[1, 1])
    return t[:3, 3].copy(), np.array([roll, pitch, yaw])


def _combine(parts) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, centre of mass and inertia about it of rigidly joined (m, c, I_c) parts."""
    mass = sum(m for m, _, _ in parts)
    if mass <= 0:
        return 0.0, np.zeros(3), sum((i for _, _, i in parts), np.zeros((3, 3)))
    com = sum(m * c for m, c, _ in parts) / mass
    inertia = np.zeros((3, 3))
    for m, c, i in parts:
        d = c - com
        inertia += i + m * (d @ d * np.eye(3) - np.outer(d, d))
    return mass, com, inertia


def _body(mass, com, inertia, links) -> ArmBody:
    return ArmBody(float(mass), tuple(float(x) for x in com), tuple(tuple(float(x) for x in row) for row in inertia),
                   tuple(links))  # fmt: skip


def _as_tuple4(t: np.ndarray) -> tuple:
    return tuple(tuple(float(x) for x in row) for row in t)


def _positive_semidefinite(inertia: np.ndarray) -> bool:
    eig = np.linalg.eigvalsh(inertia)
    return bool(eig.min() >= -1e-12 * max(abs(eig.max()), 1e-30))


def _check_inertial(link, where: str) -> tuple[float, np.ndarray, np.ndarray]:
    """(mass, com, inertia about com) of a URDF link in its own frame; zeros if none."""
    inertial = link.inertial
    if inertial is None:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    mass = float(inertial.mass if inertial.mass is not None else 0.0)
    t = np.eye(4) if inertial.origin is None else np.array(inertial.origin, dtype=float)
    i = np.zeros((3, 3)) if inertial.inertia is None else np.array(inertial.inertia, dtype=float)
    if not (math.isfinite(mass) and mass >= 0):
        raise URDFError(f"link {link.name!r}{where} has mass {mass!r}; it must be finite and non-negative")
    if not np.all(np.isfinite(i)) or not np.allclose(i, i.T):
        raise URDFError(f"link {link.name!r}{where} has a non-symmetric or non-finite inertia {i.tolist()}")
    if not _positive_semidefinite(i):
        raise URDFError(f"link {link.name!r}{where} has an inertia that is not positive semi-definite: {i.tolist()}")
    r = t[:3, :3]
    return mass, t[:3, 3].copy(), r @ i @ r.T


def load_urdf(path: str | Path, end_link: str | None = None, *, gravity: float = 9.81) -> ArmModel:
    """Read a fixed-base serial arm from a URDF file (see the module docstring).

    Args:
        path: The URDF file.
        end_link: The link the chain ends at; needed only when the revolute joints
            branch. Default: the one leaf whose path holds the most revolute joints.
        gravity: Gravitational acceleration along -z of the root link (m/s^2).

    Raises:
        URDFError: A prismatic, planar or floating joint on the chain, a mimic joint on
            it, a floating base, an end link that does not exist, a body with no mass or
            an inertia that is not positive definite, a loop, an empty chain.
        FileNotFoundError: No such file.
    """
    import yourdfpy

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no URDF file at {path}")
    try:
        urdf = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=False,
                                  load_collision_meshes=False, build_collision_scene_graph=False)  # fmt: skip
    except Exception as e:  # the parser raises many kinds: report one
        raise URDFError(f"{path} is not a readable URDF ({type(e).__name__}: {e})") from e
    robot = urdf.robot
    links = {link.name: link for link in robot.links}
    children: dict[str, list] = {}
    parent_of: dict[str, object] = {}
    for j in robot.joints:
        for name, role in ((j.parent, "parent"), (j.child, "child")):
            if name not in links:
                raise URDFError(f"joint {j.name!r} names a {role} link {name!r} that the URDF does not define")
        if j.child in parent_of:
            raise URDFError(f"link {j.child!r} has two parent joints ({parent_of[j.child].name!r}, {j.name!r})")
        children.setdefault(j.parent, []).append(j)
        parent_of[j.child] = j
    roots = [name for name in links if name not in parent_of]
    if len(roots) != 1:
        raise URDFError(f"a URDF arm has one root link, found {roots}")
    root = roots[0]
    reached, todo = {root}, [root]
    while todo:
        for j in children.get(todo.pop(), []):
            if j.child not in reached:
                reached.add(j.child)
                todo.append(j.child)
    if reached != set(links):
        raise URDFError(f"links {sorted(set(links) - reached)} are not reachable from the root {root!r} (a loop?)")

    def path_to(link_name: str) -> list:
        out = []
        while link_name in parent_of:
            j = parent_of[link_name]
            out.append(j)
            link_name = j.parent
        return out[::-1]

    if end_link is None:
        leaves = [name for name in links if name not in children]
        scored = []
        for leaf in leaves:
            chain = path_to(leaf)
            if all(j.type in ("revolute", "continuous", "fixed") for j in chain):
                scored.append((sum(j.type != "fixed" for j in chain), leaf, chain))
        if not scored:
            bad = sorted({f"{j.name!r} ({j.type})" for leaf in leaves for j in path_to(leaf)
                          if j.type not in ("revolute", "continuous", "fixed")})  # fmt: skip
            raise URDFError(
                f"{path}: every path from {root!r} to a leaf holds a joint felnn cannot simulate: {', '.join(bad)}; "
                "felnn arms are revolute (give end_link= to stop before it)"
            )
        best = max(s[0] for s in scored)
        tops = {tuple(j.name for j in c if j.type != "fixed") for n, _, c in scored if n == best}
        if len(tops) > 1:
            raise URDFError(f"{path}: the revolute joints branch; choose end_link= among "
                            f"{sorted(leaf for n, leaf, _ in scored if n == best)}")  # fmt: skip
        end_link = next(leaf for n, leaf, _ in scored if n == best)
    elif end_link not in links:
        raise URDFError(f"end_link {end_link!r} is not a link of {path}; links are {sorted(links)}")
    chain = path_to(end_link)
    for j in chain:
        if j.type == "floating":
            raise URDFError(f"joint {j.name!r} on the chain is floating: felnn simulates fixed-base arms only")
        if j.type in ("prismatic", "planar"):
            raise URDFError(f"joint {j.name!r} on the chain to {end_link!r} is {j.type}: felnn arms are revolute")
        if j.mimic is not None:
            raise URDFError(f"joint {j.name!r} on the chain to {end_link!r} mimics {j.mimic.joint!r}: not supported")
    movable = [j for j in chain if j.type in ("revolute", "continuous")]
    if not movable:
        raise URDFError(f"{path}: the chain from {root!r} to {end_link!r} has no revolute joint")
    chain_links = {j.child for j in chain} | {root}

    def subtree(link_name: str, transform: np.ndarray, out: list) -> None:
        """Collect (link, transform into the body frame) of everything rigidly merged."""
        out.append((links[link_name], transform))
        for j in children.get(link_name, []):
            if j.child in chain_links:
                continue
            t = transform @ (np.eye(4) if j.origin is None else np.array(j.origin, dtype=float))
            subtree(j.child, t, out)

    # Each chain link's rigid set: itself, what hangs off it, and the fixed chain links
    # up to the next revolute joint.
    bodies, joints = [], []
    for k, j in enumerate(movable):
        start = chain.index(j)
        stop = chain.index(movable[k + 1]) if k + 1 < len(movable) else len(chain)
        members = []
        transform = np.eye(4)
        subtree(j.child, transform, members)
        for fixed in chain[start + 1 : stop]:
            transform = transform @ (np.eye(4) if fixed.origin is None else np.array(fixed.origin, dtype=float))
            subtree(fixed.child, transform, members)
        parts = []
        for link, t in members:
            m, c, i = _check_inertial(link, f" (merged into the body of joint {j.name!r})")
            r = t[:3, :3]
            parts.append((m, r @ c + t[:3, 3], r @ i @ r.T))
        mass, com, inertia = _combine(parts)
        names = [lk.name for lk, _ in members]
        if mass <= 0:
            raise URDFError(f"the body moved by joint {j.name!r} (links {names}) has no mass")
        if not _positive_semidefinite(inertia):
            raise URDFError(
                f"the body moved by joint {j.name!r} (links {names}) has an inertia that is not positive "
                f"semi-definite: {inertia.tolist()}"
            )
        bodies.append(_body(mass, com, inertia, [lk.name for lk, _ in members]))
        # The joint's frame relative to the previous joint's frame (through fixed joints).
        prev = chain.index(movable[k - 1]) + 1 if k else 0
        origin = np.eye(4)
        for fixed in chain[prev:start]:
            origin = origin @ (np.eye(4) if fixed.origin is None else np.array(fixed.origin, dtype=float))
        origin = origin @ (np.eye(4) if j.origin is None else np.array(j.origin, dtype=float))
        axis = np.array(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=float)
        norm = float(np.linalg.norm(axis))
        if not (norm > 0 and math.isfinite(norm)):
            raise URDFError(f"joint {j.name!r} has axis {axis.tolist()}, which has no direction")
        lim = j.limit
        continuous = j.type == "continuous"
        if not continuous and (lim is None or lim.lower is None or lim.upper is None):
            warnings.warn(f"revolute joint {j.name!r} gives no lower and upper limit: treated as unlimited",
                          stacklevel=2)  # fmt: skip
        lower = -math.inf if continuous or lim is None or lim.lower is None else float(lim.lower)
        upper = math.inf if continuous or lim is None or lim.upper is None else float(lim.upper)
        if lower > upper:
            raise URDFError(f"joint {j.name!r} has lower limit {lower} above its upper limit {upper}")
        velocity = math.inf if lim is None or not lim.velocity else float(lim.velocity)
        effort = math.inf if lim is None or not lim.effort else float(lim.effort)
        joints.append(ArmJoint(j.name, _as_tuple4(origin), tuple(float(x) for x in axis / norm), lower, upper,
                               velocity, effort))  # fmt: skip
    return ArmModel(robot.name, tuple(joints), tuple(bodies), root, end_link, float(gravity))
