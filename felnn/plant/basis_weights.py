"""Ground truth for a symbolic basis: the weights that make it an arm's exact inverse
model, from the arm's inertial parameters and its motors."""

from __future__ import annotations

from fractions import Fraction

import torch

from felnn.symbolic.derivation import lumped_parameters

__all__ = ["symbolic_true_weights"]


def _link_parameters(arm) -> list[dict[str, float]]:
    """:func:`~felnn.symbolic.derivation.lumped_parameters` of a Chain, or the same of
    an ArmModel's bodies."""
    if not hasattr(arm, "dynamic_parameters"):
        return lumped_parameters(arm)
    # ArmModel rows are pinocchio's order: m, m c, Ixx, Ixy, Iyy, Ixz, Iyz, Izz.
    order = ("m", "hx", "hy", "hz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")
    return [dict(zip(order, map(float, row), strict=True)) for row in arm.dynamic_parameters()]


def symbolic_true_weights(basis, arm, motors, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, ...]:
    """Weights (V per unit subsystem) of a :class:`felnn.SymbolicBasis` for an arm and
    its motors: ``basis(q, qd, qdd)[j] @ w[j]`` is then joint j's voltage.

    Args:
        basis: The generated basis (its ``weight_forms``: each weight as a linear form
            in the physical parameters).
        arm: The arm's inertial description: a :class:`felnn.plant.chain.Chain` or an
            :class:`~felnn.plant.arm.ArmModel` (``plant.chain`` either way).
        motors: Per joint, anything with ``armature``, ``viscous``, ``coulomb`` and
            ``gain`` (:class:`felnn.MotorParams`, ``JointMotor``).
        dtype: Of the result.
    """
    values = {}
    for i, p in enumerate(_link_parameters(arm)):
        values.update({f"{k}{i + 1}": v for k, v in p.items()})
    for i, m in enumerate(motors):
        values.update({f"A{i + 1}": m.armature, f"B{i + 1}": m.viscous, f"Fc{i + 1}": m.coulomb})
    out = []
    for j, forms in enumerate(basis.weight_forms):
        gain = motors[j].gain
        out.append(
            torch.tensor(
                [sum(float(Fraction(c)) * values[k] for k, c in form.items()) / gain for form in forms], dtype=dtype
            )
        )
    return tuple(out)
