"""The simulated PUMA 260: parameters, URDF, PyBullet wrapper and independent ground truth.

Learners (models, optimizers, controllers) never import from here; only tests, the
computed-torque baseline and reports read ``inverse_dynamics`` or ``true_weights``.
"""

from felnn.plant.params import LinkParams, MotorParams, Puma260Params
from felnn.plant.puma import MAX_JOINT_SPEED, MAX_PAYLOAD, PAPER_PAYLOAD, PumaPlant

__all__ = ["MAX_JOINT_SPEED", "MAX_PAYLOAD", "PAPER_PAYLOAD", "LinkParams", "MotorParams", "Puma260Params", "PumaPlant"]
