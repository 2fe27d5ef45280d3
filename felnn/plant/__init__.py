"""The simulated arms: the PUMA 260 and any serial URDF; parameters, the PyBullet wrapper
and independent ground truth.

Learners (models, optimizers, controllers) never import from here; only tests, the
computed-torque baseline and reports read ``inverse_dynamics`` or ``true_weights``.
"""

from felnn.plant.arm import ArmBody, ArmJoint, ArmModel, URDFError, load_urdf
from felnn.plant.arm_plant import ROBOTS, ArmPlant, JointMotor
from felnn.plant.basis_weights import symbolic_true_weights
from felnn.plant.batched import BatchedPlant
from felnn.plant.params import LinkParams, MotorParams, Puma260Params
from felnn.plant.puma import MAX_JOINT_SPEED, MAX_PAYLOAD, PAPER_PAYLOAD, PumaPlant

__all__ = [
    "MAX_JOINT_SPEED",
    "MAX_PAYLOAD",
    "PAPER_PAYLOAD",
    "ROBOTS",
    "ArmBody",
    "ArmJoint",
    "ArmModel",
    "ArmPlant",
    "BatchedPlant",
    "JointMotor",
    "LinkParams",
    "MotorParams",
    "Puma260Params",
    "PumaPlant",
    "URDFError",
    "load_urdf",
    "symbolic_true_weights",
]
