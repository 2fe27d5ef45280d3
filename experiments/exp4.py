"""Experiment IV: as II, with a 315 g payload attached at 15 minutes.

    python experiments/exp4.py [--repetitions N] [--logdir DIR] [--model basis|mlp] [--tau T]

The same as `felnn run exp4` (the preset is `felnn.ExperimentConfig.preset("exp4")`,
and the same options apply); outputs go to <logdir>/exp4 (TensorBoard, figures,
results.json, checkpoint.pt).
"""

import sys

from felnn.cli import main

sys.exit(main(["run", "exp4", *sys.argv[1:]]))
