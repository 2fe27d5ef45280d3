"""Experiment I: tau = 1000 s for every weight, Kp = 60, Kd = 1.2.

    python experiments/exp1.py [--repetitions N] [--logdir DIR]

The same as `felnn run exp1`; outputs go to <logdir>/exp1 (TensorBoard, figures,
results.json, checkpoint.pt).
"""

import argparse
import json

import felnn

ap = argparse.ArgumentParser()
ap.add_argument("--repetitions", type=int, default=300)
ap.add_argument("--logdir", default="runs")
args = ap.parse_args()

config = felnn.ExperimentConfig.preset("exp1", repetitions=args.repetitions, logdir=args.logdir)
results = felnn.run_experiment(config, progress=True)
print(json.dumps({k: results[k] for k in ("mse_first", "mse_last", "mse_ratio")}, indent=1))
