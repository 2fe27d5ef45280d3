"""Experiment III: weaker feedback (Kp = 20, Kd = 0.4), Table-2 tau, test on a 2x faster movement.

    python experiments/exp3.py [--repetitions N] [--logdir DIR] [--model basis|mlp] [--tau T]

The same as `felnn run exp3` (the preset is `felnn.ExperimentConfig.preset("exp3")`,
and the same options apply); outputs go to <logdir>/exp3 (TensorBoard, figures,
results.json, checkpoint.pt).
"""

import sys

from felnn.cli import main

sys.exit(main(["run", "exp3", *sys.argv[1:]]))
