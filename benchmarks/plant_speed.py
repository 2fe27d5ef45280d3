"""Wall time per 10 ms control step (10 physics steps of 1 ms) and the real-time factor.

    python benchmarks/plant_speed.py [--steps N]

Also prints PyBullet's own stepSimulation cost, measured in the same run, as the floor.
"""

import argparse
import time

import felnn


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=6000, help="control steps to time")
    args = ap.parse_args()
    plant = felnn.PumaPlant()
    traj = felnn.training_pattern()
    pd = felnn.PDController(60.0, 1.2)
    q = plant.reset(traj.q[0], traj.qd[0]).tolist()
    pd.reset(q)
    qs, vs = traj.q.tolist(), traj.qd.tolist()
    n = len(traj)
    for k in range(200):  # warm-up
        q = plant.step_list(pd.compute(qs[k % n], vs[k % n], q))
    t0 = time.perf_counter()
    for k in range(args.steps):
        q = plant.step_list(pd.compute(qs[k % n], vs[k % n], q))
    per_step = (time.perf_counter() - t0) / args.steps
    sim = plant.simulator
    t0 = time.perf_counter()
    for _ in range(args.steps):
        sim.step()
    floor = (time.perf_counter() - t0) / args.steps * 10
    plant.close()
    print(f"control step (10 physics steps, PD included): {per_step * 1e6:7.1f} us")
    print(f"real-time factor:                              {plant.control_dt / per_step:7.1f} x")
    print(f"PyBullet stepSimulation alone, x10:            {floor * 1e6:7.1f} us  (ratio {per_step / floor:.1f}x)")


if __name__ == "__main__":
    main()
