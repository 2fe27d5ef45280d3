"""Experiment II: Table-2 time constants, Kp = 60, Kd = 1.2.

    python experiments/exp2.py [--repetitions N] [--logdir DIR] [--model basis|mlp] [--tau T]

The same as `felnn run exp2` (the preset is `felnn.ExperimentConfig.preset("exp2")`,
and the same options apply); outputs go to <logdir>/exp2 (TensorBoard, figures,
results.json, checkpoint.pt).
"""

import sys

from felnn.cli import main

sys.exit(main(["run", "exp2", *sys.argv[1:]]))
