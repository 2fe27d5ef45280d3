"""Experiment II: Table-2 time constants, Kp = 60, Kd = 1.2.

    python experiments/exp2.py [--repetitions N] [--logdir DIR]

The same as `felnn run exp2`; outputs go to <logdir>/exp2 (TensorBoard, figures,
results.json, checkpoint.pt).
"""

import argparse
import json

import felnn

ap = argparse.ArgumentParser()
ap.add_argument("--repetitions", type=int, default=300)
ap.add_argument("--logdir", default="runs")
args = ap.parse_args()

config = felnn.ExperimentConfig.preset("exp2", repetitions=args.repetitions, logdir=args.logdir)
results = felnn.run_experiment(config, progress=True)
print(json.dumps({k: results[k] for k in ("mse_first", "mse_last", "mse_ratio")}, indent=1))
