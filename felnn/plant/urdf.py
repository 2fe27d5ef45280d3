"""URDF text generated from a :class:`Chain`; never hand-edited."""

from __future__ import annotations

import hashlib
from pathlib import Path

from felnn.plant.chain import Chain
from felnn.storage import atomic_write_bytes

__all__ = ["chain_to_urdf", "write_urdf"]


def _f(v: float) -> str:
    return repr(float(v))


def _xyz(v) -> str:
    return " ".join(_f(x) for x in v)


def _link(body) -> str:
    ixx, iyy, izz = body.inertia
    return (
        f'  <link name="{body.name}">\n'
        f"    <inertial>\n"
        f'      <origin xyz="{_xyz(body.com)}" rpy="0 0 0"/>\n'
        f'      <mass value="{_f(body.mass)}"/>\n'
        f'      <inertia ixx="{_f(ixx)}" ixy="0" ixz="0" iyy="{_f(iyy)}" iyz="0" izz="{_f(izz)}"/>\n'
        f"    </inertial>\n"
        f"  </link>\n"
    )


def chain_to_urdf(chain: Chain, name: str = "puma260", limits=None) -> str:
    """URDF for the chain: a fixed base, one revolute joint per DOF, fixed extra bodies.

    Args:
        chain: The chain description.
        name: Robot name.
        limits: Optional (lower, upper) per joint (rad). PyBullet turns them into
            hard stops that act only outside the range.

    Returns:
        URDF XML text. Values are written with ``repr`` so no digit is lost.
    """
    parts = [f'<?xml version="1.0"?>\n<robot name="{name}">\n']
    # A massless base would make PyBullet treat the robot as static; its mass never
    # matters because the base is fixed.
    parts.append(
        '  <link name="base">\n    <inertial>\n      <origin xyz="0 0 0"/>\n'
        '      <mass value="1.0"/>\n      <inertia ixx="1e-3" ixy="0" ixz="0" iyy="1e-3" iyz="0" izz="1e-3"/>\n'
        "    </inertial>\n  </link>\n"
    )
    parent = "base"
    for i in range(chain.dof):
        main, *extras = chain.bodies[i]
        parts.append(_link(main))
        lim = ""
        if limits is not None:
            lo, hi = limits[i]
            lim = f'    <limit lower="{_f(lo)}" upper="{_f(hi)}" effort="1000" velocity="100"/>\n'
        parts.append(
            f'  <joint name="joint{i + 1}" type="revolute">\n'
            f'    <parent link="{parent}"/>\n    <child link="{main.name}"/>\n'
            f'    <origin xyz="{_xyz(chain.origins[i])}" rpy="0 0 0"/>\n'
            f'    <axis xyz="{_xyz(chain.axes[i])}"/>\n{lim}'
            f'    <dynamics damping="0" friction="0"/>\n'
            f"  </joint>\n"
        )
        for extra in extras:
            # Each extra body gets its own frame at its centre of mass, so a point mass
            # (the hand, a payload) stays a point mass at that place.
            parts.append(_link(type(extra)(extra.name, extra.mass, (0.0, 0.0, 0.0), extra.inertia)))
            parts.append(
                f'  <joint name="{extra.name}_fixed" type="fixed">\n'
                f'    <parent link="{main.name}"/>\n    <child link="{extra.name}"/>\n'
                f'    <origin xyz="{_xyz(extra.com)}" rpy="0 0 0"/>\n'
                f"  </joint>\n"
            )
        parent = main.name
    parts.append("</robot>\n")
    return "".join(parts)


def write_urdf(text: str, directory: Path) -> Path:
    """Write URDF text under a name derived from its content.

    PyBullet caches files by name (docs/reference.md, section 2, item 10), so equal text means an equal
    file and different text can never hit a stale cache entry.
    """
    data = text.encode()
    digest = hashlib.sha256(data).hexdigest()
    path = Path(directory) / f"puma_{digest[:16]}.urdf"
    # A file is used only if its bytes are the expected ones: a damaged or altered
    # file is rewritten, never loaded.
    if not (path.exists() and hashlib.sha256(path.read_bytes()).hexdigest() == digest):
        directory.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, data)
    return path
