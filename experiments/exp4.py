"""Experiment IV: as II, with a 315 g payload attached at 15 minutes.

    python experiments/exp4.py [--repetitions N] [--logdir DIR]

The same as `felnn run exp4`; outputs go to <logdir>/exp4 (TensorBoard, figures,
results.json, checkpoint.pt).
"""

import argparse
import json

import felnn

ap = argparse.ArgumentParser()
ap.add_argument("--repetitions", type=int, default=300)
ap.add_argument("--logdir", default="runs")
args = ap.parse_args()

config = felnn.ExperimentConfig.preset("exp4", repetitions=args.repetitions, logdir=args.logdir)
results = felnn.run_experiment(config, progress=True)
print(json.dumps({k: results[k] for k in ("mse_first", "mse_last", "mse_ratio")}, indent=1))
