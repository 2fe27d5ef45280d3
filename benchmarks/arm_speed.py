"""Any-arm speed, side by side in one run: the plant's control step and the regressor basis.

1. Wall time per 10 ms control step (10 physics steps of 1 ms, PD included) of
   ``PumaPlant`` (3 and 6 DOF) and ``ArmPlant`` (iiwa, Panda), with the real-time factor.
2. The regressor basis ``plant.basis()`` evaluated batched in torch, and the full joint
   torque regressor, per state, against pinocchio's ``computeJointTorqueRegressor`` in a
   loop over the same states (ratio = felnn / pinocchio; the goal is at most 2).

    python benchmarks/arm_speed.py [--steps 3000] [--threads 1]
"""

import argparse
import time

import torch

import felnn
from felnn.plant import ArmPlant
from felnn.regressor import joint_torque_regressor


def control_step_us(plant, steps: int) -> float:
    traj = felnn.exciting_pattern(plant)
    pd = felnn.PDController.for_plant(plant)
    q = plant.reset(traj.q[0], traj.qd[0]).tolist()
    pd.reset(q)
    qs, vs, n = traj.q.tolist(), traj.qd.tolist(), len(traj)
    for k in range(100):
        q = plant.step_list(pd.compute(qs[k % n], vs[k % n], q))
    t0 = time.perf_counter()
    for k in range(steps):
        q = plant.step_list(pd.compute(qs[k % n], vs[k % n], q))
    return (time.perf_counter() - t0) / steps * 1e6


def best_of(fn, repeat: int = 5) -> float:
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000, help="control steps to time per plant")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"device: cpu, torch threads: {args.threads}")
    print("| plant | dof | us per control step | x real time |")
    print("|---|---|---|---|")
    plants = [("PumaPlant", felnn.PumaPlant()), ("PumaPlant(dof=6)", felnn.PumaPlant(dof=6)),
              ("ArmPlant iiwa", ArmPlant.preset("iiwa")), ("ArmPlant panda", ArmPlant.preset("panda"))]  # fmt: skip
    for name, plant in plants:
        us = control_step_us(plant, args.steps)
        print(f"| {name} | {plant.dof} | {us:.0f} | {plant.control_dt * 1e6 / us:.0f} |")
    try:
        import pinocchio as pin
    except ImportError:
        print("pinocchio not installed (pip install pin): regressor rows skipped")
        return
    import tempfile

    print()
    print("| arm | states | felnn basis (us/state) | felnn full regressor (us/state) | pinocchio (us/state) "
          "| basis / pinocchio | full / pinocchio |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for name, plant in plants[2:]:
        with tempfile.NamedTemporaryFile("w", suffix=".urdf", delete=False) as f:
            f.write(plant.arm.to_urdf())
        model = pin.buildModelFromUrdf(f.name)
        data = model.createData()
        basis, kin = plant.basis(), plant.kinematics()
        for states in (1, 100, 1000, 10000):
            g = torch.Generator().manual_seed(0)
            q, qd, qdd = (torch.rand(states, plant.dof, generator=g, dtype=torch.float64) for _ in range(3))
            t_basis = best_of(lambda: basis(q, qd, qdd)) / states * 1e6
            t_full = best_of(lambda: joint_torque_regressor(kin, q, qd, qdd)) / states * 1e6
            qs, qds, qdds = q.numpy(), qd.numpy(), qdd.numpy()
            t_pin = best_of(lambda: [pin.computeJointTorqueRegressor(model, data, a, b, c)
                                     for a, b, c in zip(qs, qds, qdds)]) / states * 1e6  # fmt: skip
            print(
                f"| {name} | {states} | {t_basis:.3g} | {t_full:.3g} | {t_pin:.3g} | {t_basis / t_pin:.2g} "
                f"| {t_full / t_pin:.2g} |"
            )
    for _, plant in plants:
        plant.close()


if __name__ == "__main__":
    main()
