"""felnn: feedback-error-learning control of robot manipulators in PyTorch.

Reproduces Miyamoto, Kawato, Setoyama & Suzuki (1988) on a simulated PUMA 260.
"""

from felnn.ablation import AblationConfig, run_ablation
from felnn.baselines import ComputedTorque, direct_inverse_learning
from felnn.control import FELController, PDController
from felnn.experiments import ExperimentConfig, make_learning_rule, run_experiment
from felnn.features import table1_features
from felnn.learning import History, run
from felnn.models import MODELS, BasisInverseDynamics, MLPInverseDynamics, Table1Basis, make_model
from felnn.optim import RULES, FELOptimizer, NLMSOptimizer, RLSOptimizer, fel_backward, make_optimizer
from felnn.plant import LinkParams, MotorParams, Puma260Params, PumaPlant
from felnn.symbolic import SymbolicBasis, symbolic_basis
from felnn.trajectory import Trajectory, exciting_pattern, multisine, random_multisine, test_pattern, training_pattern

__version__ = "0.1.0"

__all__ = [
    "MODELS",
    "RULES",
    "AblationConfig",
    "BasisInverseDynamics",
    "ComputedTorque",
    "ExperimentConfig",
    "FELController",
    "FELOptimizer",
    "History",
    "LinkParams",
    "MLPInverseDynamics",
    "MotorParams",
    "NLMSOptimizer",
    "PDController",
    "Puma260Params",
    "PumaPlant",
    "RLSOptimizer",
    "SymbolicBasis",
    "Table1Basis",
    "Trajectory",
    "direct_inverse_learning",
    "exciting_pattern",
    "fel_backward",
    "make_learning_rule",
    "make_model",
    "make_optimizer",
    "multisine",
    "random_multisine",
    "run",
    "run_ablation",
    "run_experiment",
    "symbolic_basis",
    "table1_features",
    "test_pattern",
    "training_pattern",
]
