"""Experiment III: weaker feedback (Kp = 20, Kd = 0.4), Table-2 tau, test on a 2x faster movement.

    python experiments/exp3.py [--repetitions N] [--logdir DIR]

The same as `felnn run exp3`; outputs go to <logdir>/exp3 (TensorBoard, figures,
results.json, checkpoint.pt).
"""

import argparse
import json

import felnn

ap = argparse.ArgumentParser()
ap.add_argument("--repetitions", type=int, default=300)
ap.add_argument("--logdir", default="runs")
args = ap.parse_args()

config = felnn.ExperimentConfig.preset("exp3", repetitions=args.repetitions, logdir=args.logdir)
results = felnn.run_experiment(config, progress=True)
print(json.dumps({k: results[k] for k in ("mse_first", "mse_last", "mse_ratio")}, indent=1))
