"""Experiment I: tau = 1000 s for every weight, Kp = 60, Kd = 1.2.

    python experiments/exp1.py [--repetitions N] [--logdir DIR] [--model basis|mlp] [--tau T]

The same as `felnn run exp1` (the preset is `felnn.ExperimentConfig.preset("exp1")`,
and the same options apply); outputs go to <logdir>/exp1 (TensorBoard, figures,
results.json, checkpoint.pt).
"""

import sys

from felnn.cli import main

sys.exit(main(["run", "exp1", *sys.argv[1:]]))
