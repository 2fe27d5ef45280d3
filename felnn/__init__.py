"""felnn: feedback-error-learning control of robot manipulators in PyTorch.

Reproduces Miyamoto, Kawato, Setoyama & Suzuki (1988) on a simulated PUMA 260.

The names below load on first use (PEP 562), so that ``import felnn`` and the command
line start at once and a Ctrl-C during start-up is handled like any other.
"""

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

#: Public name -> the module that defines it.
_EXPORTS = {
    "condition_numbers": "felnn.trajectory",
    "design_pattern": "felnn.trajectory",
    "Kinematics": "felnn.kinematics",
    "regressor_basis": "felnn.regressor",
    "RegressorBasis": "felnn.regressor",
    "ROBOTS": "felnn.plant",
    "URDFError": "felnn.plant",
    "load_urdf": "felnn.plant",
    "JointMotor": "felnn.plant",
    "ArmPlant": "felnn.plant",
    "BatchedPlant": "felnn.plant",
    "BatchedPDController": "felnn.control",
    "SweepConfig": "felnn.sweep",
    "run_sweep": "felnn.sweep",
    "AblationConfig": "felnn.ablation",
    "BasisInverseDynamics": "felnn.models",
    "BatchedMLP": "felnn.models",
    "ComputedTorque": "felnn.baselines",
    "ExperimentConfig": "felnn.experiments",
    "FELController": "felnn.control",
    "FELOptimizer": "felnn.optim",
    "FeedbackErrorRule": "felnn.optim",
    "History": "felnn.learning",
    "RunCallback": "felnn.learning",
    "LinkParams": "felnn.plant",
    "MLPInverseDynamics": "felnn.models",
    "MODELS": "felnn.models",
    "MotorParams": "felnn.plant",
    "NLMSOptimizer": "felnn.optim",
    "PDController": "felnn.control",
    "Puma260Params": "felnn.plant",
    "PumaPlant": "felnn.plant",
    "RLSOptimizer": "felnn.optim",
    "RULES": "felnn.optim",
    "SymbolicBasis": "felnn.symbolic",
    "Table1Basis": "felnn.models",
    "Trajectory": "felnn.trajectory",
    "direct_inverse_learning": "felnn.baselines",
    "exciting_pattern": "felnn.trajectory",
    "fel_backward": "felnn.optim",
    "make_learning_rule": "felnn.experiments",
    "make_model": "felnn.models",
    "make_optimizer": "felnn.optim",
    "multisine": "felnn.trajectory",
    "random_multisine": "felnn.trajectory",
    "run": "felnn.learning",
    "run_ablation": "felnn.ablation",
    "run_experiment": "felnn.experiments",
    "symbolic_basis": "felnn.symbolic",
    "table1_features": "felnn.features",
    "test_pattern": "felnn.trajectory",
    "training_pattern": "felnn.trajectory",
}

__all__ = [
    "MODELS",
    "ROBOTS",
    "RULES",
    "AblationConfig",
    "ArmPlant",
    "BasisInverseDynamics",
    "BatchedMLP",
    "BatchedPDController",
    "BatchedPlant",
    "ComputedTorque",
    "ExperimentConfig",
    "FELController",
    "FELOptimizer",
    "FeedbackErrorRule",
    "History",
    "JointMotor",
    "Kinematics",
    "LinkParams",
    "MLPInverseDynamics",
    "MotorParams",
    "NLMSOptimizer",
    "PDController",
    "Puma260Params",
    "PumaPlant",
    "RLSOptimizer",
    "RegressorBasis",
    "RunCallback",
    "SweepConfig",
    "SymbolicBasis",
    "Table1Basis",
    "Trajectory",
    "URDFError",
    "condition_numbers",
    "design_pattern",
    "direct_inverse_learning",
    "exciting_pattern",
    "fel_backward",
    "load_urdf",
    "make_learning_rule",
    "make_model",
    "make_optimizer",
    "multisine",
    "random_multisine",
    "regressor_basis",
    "run",
    "run_ablation",
    "run_experiment",
    "run_sweep",
    "symbolic_basis",
    "table1_features",
    "test_pattern",
    "training_pattern",
]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    try:
        return importlib.import_module(f"{__name__}.{name}")
    except ModuleNotFoundError as e:
        if e.name != f"{__name__}.{name}":
            raise
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])


if TYPE_CHECKING:  # static tools see the real imports
    from felnn.ablation import AblationConfig, run_ablation
    from felnn.baselines import ComputedTorque, direct_inverse_learning
    from felnn.control import BatchedPDController, FELController, PDController
    from felnn.experiments import ExperimentConfig, make_learning_rule, run_experiment
    from felnn.features import table1_features
    from felnn.kinematics import Kinematics
    from felnn.learning import History, RunCallback, run
    from felnn.models import MODELS, BasisInverseDynamics, BatchedMLP, MLPInverseDynamics, Table1Basis, make_model
    from felnn.optim import (
        RULES,
        FeedbackErrorRule,
        FELOptimizer,
        NLMSOptimizer,
        RLSOptimizer,
        fel_backward,
        make_optimizer,
    )
    from felnn.plant import (
        ROBOTS,
        ArmPlant,
        BatchedPlant,
        JointMotor,
        LinkParams,
        MotorParams,
        Puma260Params,
        PumaPlant,
        URDFError,
        load_urdf,
    )
    from felnn.regressor import RegressorBasis, regressor_basis
    from felnn.sweep import SweepConfig, run_sweep
    from felnn.symbolic import SymbolicBasis, symbolic_basis
    from felnn.trajectory import (
        Trajectory,
        condition_numbers,
        design_pattern,
        exciting_pattern,
        multisine,
        random_multisine,
        test_pattern,
        training_pattern,
    )
