"""Exp I at full length (300 x 6 s, 1 kHz physics) against PD alone, in one process.

    python benchmarks/exp1_speed.py [--repetitions N]

Prints the wall time of each, the real-time factor and the learning overhead ratio.
"""

import argparse
import time

import felnn


def _time(model, optimizer, reps):
    plant = felnn.PumaPlant()
    t0 = time.perf_counter()
    felnn.run(plant, model, felnn.PDController(60.0, 1.2), felnn.training_pattern(), reps, optimizer, keep_traces=())
    wall = time.perf_counter() - t0
    plant.close()
    return wall


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repetitions", type=int, default=300)
    args = ap.parse_args()
    reps = args.repetitions
    pd_wall = _time(None, None, reps)
    model = felnn.BasisInverseDynamics()
    fel_wall = _time(model, felnn.FELOptimizer(model.parameters(), tau=1000.0), reps)
    sim = reps * 6.0
    print(f"simulated time:        {sim:8.0f} s ({reps} repetitions)")
    print(f"PD only:               {pd_wall:8.1f} s wall, {sim / pd_wall:6.1f}x real time")
    print(f"Exp I (FEL, basis):    {fel_wall:8.1f} s wall, {sim / fel_wall:6.1f}x real time")
    print(f"learning overhead:     {fel_wall / pd_wall:8.3f}x PD alone")


if __name__ == "__main__":
    main()
