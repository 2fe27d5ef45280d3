"""Where the symbolic generator stays tractable: derivation time against joints.

For prefixes of the iiwa and the Panda (coordinate axes; the Panda's frames turned by
+-pi/2) and for arms with general frames (every joint origin turned by a random rpy,
every axis oblique), derives the ``merge="kind"`` basis with ``structural=False`` (all
10 parameters per link) and prints seconds and subsystems per joint. Each case runs in
its own process, stopped after ``--timeout`` s.

    python benchmarks/symbolic_derivation.py [--timeout 300] [--max-dof 7]
"""

from __future__ import annotations

import argparse
import json
import math
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROBOT_LINKS = {"iiwa": "lbr_iiwa_link_{}", "panda": "panda_link{}"}


def general_urdf(dof: int, seed: int = 0) -> str:
    """A serial arm whose every joint frame is turned by a random rpy, every axis oblique."""
    rnd = random.Random(seed)
    parts = ['<robot name="general"><link name="base"><inertial><mass value="1"/>'
             '<inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>']  # fmt: skip
    for i in range(1, dof + 1):
        rpy = " ".join(f"{rnd.uniform(-math.pi, math.pi):.6f}" for _ in range(3))
        axis = [rnd.gauss(0, 1) for _ in range(3)]
        norm = math.sqrt(sum(a * a for a in axis))
        axis_text = " ".join(f"{a / norm:.6f}" for a in axis)
        parts.append(f'<link name="l{i}"><inertial><origin xyz="0.02 0.01 0.1"/><mass value="1"/>'
                     '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>'
                     f'<joint name="j{i}" type="revolute"><parent link="{"base" if i == 1 else f"l{i - 1}"}"/>'
                     f'<child link="l{i}"/><origin xyz="0.05 0.02 0.2" rpy="{rpy}"/><axis xyz="{axis_text}"/>'
                     '<limit lower="-2" upper="2" effort="10" velocity="2"/></joint>')  # fmt: skip
    return "".join(parts) + "</robot>"


def _one(robot: str, dof: int) -> dict:
    from felnn.plant.arm import load_urdf
    from felnn.symbolic import derive

    if robot == "general":
        path = Path(tempfile.mkdtemp()) / "general.urdf"
        path.write_text(general_urdf(dof))
        arm = load_urdf(path)
    else:
        from felnn.plant.arm_plant import ROBOTS, pybullet_data_path

        arm = load_urdf(pybullet_data_path(ROBOTS[robot][0]), ROBOT_LINKS[robot].format(dof))
    t0 = time.perf_counter()
    d = derive(arm, merge="kind")
    return {"seconds": time.perf_counter() - t0, "sizes": [len(s) for s in d.subsystems]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds per case before it is stopped")
    parser.add_argument("--max-dof", type=int, default=7, help="largest number of joints tried")
    parser.add_argument("--one", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(_one(args.one[0], int(args.one[1]))))
        return
    print(f"{'arm':8} {'dof':>3} {'derive (s)':>10}  subsystems per joint")
    for robot in ("iiwa", "panda", "general"):
        for dof in range(3, args.max_dof + 1):
            try:
                out = subprocess.run([sys.executable, __file__, "--one", robot, str(dof)], capture_output=True,
                                     text=True, timeout=args.timeout, check=True)  # fmt: skip
                row = json.loads(out.stdout.strip().splitlines()[-1])
                print(f"{robot:8} {dof:>3} {row['seconds']:>10.1f}  {row['sizes']}", flush=True)
            except subprocess.TimeoutExpired:
                print(f"{robot:8} {dof:>3} {'> ' + str(int(args.timeout)):>10}  (stopped)", flush=True)
                break


if __name__ == "__main__":
    main()
