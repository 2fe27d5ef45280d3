"""What a config builds: the plant, the patterns, the feedback loop, the model and
the learning rule. Harness side: only here (and in tests, baselines and reports) is the
plant made; the learner gets what these functions hand it.
"""

from __future__ import annotations

import torch

from felnn.config import ExperimentConfig
from felnn.control import PDController
from felnn.models import make_model
from felnn.optim import make_optimizer
from felnn.trajectory import Trajectory, exciting_pattern, test_pattern, training_pattern

__all__ = ["PATTERNS", "make_feedback", "make_learning_rule", "make_model_for", "make_plant", "make_trajectory"]

#: The named patterns of the PUMA, by the names a config uses.
PATTERNS = {"training": training_pattern, "test": test_pattern, "exciting": exciting_pattern}


def make_plant(config: ExperimentConfig):
    """The arm that ``config.robot`` names, at the config's time steps."""
    # Imported here: only the experiment harness (not the learner) touches the plant.
    from felnn.plant import ROBOTS, ArmPlant, PumaPlant

    if config.robot == "puma":
        return PumaPlant(physics_dt=config.physics_dt, control_dt=config.control_dt)
    if config.robot in ROBOTS:
        return ArmPlant.preset(config.robot, physics_dt=config.physics_dt, control_dt=config.control_dt)
    return ArmPlant(config.robot, physics_dt=config.physics_dt, control_dt=config.control_dt)


def make_model_for(config: ExperimentConfig, plant=None):
    """The (fresh, untrained) model that ``config.model`` names; on another robot than
    the PUMA the basis is ``plant.basis()`` (the arm's regressor, from its kinematics)."""
    n = 3 if plant is None else plant.dof
    if config.model == "mlp":
        return make_model("mlp", hidden=config.mlp_hidden, n_joints=n)
    if config.robot != "puma":
        return make_model("basis", basis=plant.basis())
    return make_model("basis")


def make_trajectory(name: str, config: ExperimentConfig, plant) -> Trajectory:
    """A named pattern: the paper's on the PUMA; on another arm, designed for it
    (``"training"`` and ``"exciting"`` are then both :func:`felnn.exciting_pattern`)."""
    if config.robot == "puma":
        return PATTERNS[name](config.control_dt)
    return test_pattern(plant) if name == "test" else exciting_pattern(plant)


def make_feedback(config: ExperimentConfig, plant) -> PDController:
    """The PD loop of ``config``; a gain of ``"auto"`` comes from :meth:`PDController.for_plant`."""
    kp, kd = config.kp, config.kd
    if "auto" in (kp, kd):
        auto = PDController.for_plant(plant, velocity=config.velocity)
        kp = auto.kp if kp == "auto" else kp
        kd = auto.kd if kd == "auto" else kd
    return PDController(kp, kd, config.control_dt, n_joints=plant.dof, velocity=config.velocity)


def make_learning_rule(config: ExperimentConfig, model, train: Trajectory) -> torch.optim.Optimizer:
    """The optimizer that ``config.rule`` names, with that rule's options, for ``model``
    trained on ``train``. The normalizing scales come from the desired training
    trajectory only."""
    if config.rule == "adam":
        return torch.optim.Adam(model.parameters(), **config.adam)
    if config.rule == "paper":
        return make_optimizer("paper", model.parameters(), tau=config.tau_for(model), dt=config.control_dt)
    scales = list(model.subsystem_scales(train.q, train.qd, train.qdd))
    options = dict(getattr(config, config.rule))
    if config.rule == "normalized":
        options["dt"] = config.control_dt
    return make_optimizer(config.rule, model.parameters(), scales=scales, **options)
