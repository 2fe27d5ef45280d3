"""The PUMA 260 plant: :class:`felnn.ArmPlant` configured as the paper's arm.

One physics step carries the motor model exactly (docs/reference.md, section 3):

1. read q, qd;
2. u = C V - B qd - Fc sig(qd);
3. M = PyBullet mass matrix, h = PyBullet bias torques (gravity, Coriolis);
4. qdd* = (M + A)^-1 (u - h);
5. apply tau = u - A qdd* and step: PyBullet then realizes qdd = M^-1 (tau - h) = qdd*.

PyBullet has no rotor inertia, so step 5 is how the armature A enters without leaking
into other joints (pitfall 5). The voltage is a zero-order hold over ``control_dt``.

What makes it the PUMA: the arm and motors of :class:`Puma260Params`, the payload at
the hand, and a truth of its own, independent of the general arm's: the Newton-Euler
model of :mod:`felnn.plant.rne` and the Table-1 (or generated 6-DOF) weights.
"""

from __future__ import annotations

import torch

from felnn.plant.arm import arm_from_chain
from felnn.plant.arm_plant import ArmPlant, JointMotor
from felnn.plant.basis_weights import symbolic_true_weights
from felnn.plant.bullet import BulletSim
from felnn.plant.chain import puma260_chain
from felnn.plant.ground_truth import forward_dynamics as _forward_dynamics
from felnn.plant.ground_truth import inverse_dynamics as _inverse_dynamics
from felnn.plant.params import Puma260Params
from felnn.plant.table1_weights import table1_true_weights
from felnn.plant.urdf import chain_to_urdf
from felnn.plant.voltage_arm import MAX_CONTROL_DT, MAX_JOINT_SPEED, MAX_PAYLOAD, MAX_SUBSTEPS

__all__ = ["MAX_CONTROL_DT", "MAX_JOINT_SPEED", "MAX_PAYLOAD", "MAX_SUBSTEPS", "PAPER_PAYLOAD", "PumaPlant"]

#: The payload of the paper's Experiment IV (kg).
PAPER_PAYLOAD = 0.315


class PumaPlant(ArmPlant):
    """The basal three joints of a PUMA 260, simulated in PyBullet and driven by voltage.

    Args:
        params: Physical parameters (defaults: :class:`Puma260Params`).
        physics_dt: Physics step (s). 1 ms by default.
        control_dt: Control period, the zero-order-hold interval of the voltage (s).
            Must be an integer multiple of ``physics_dt``. 10 ms by default, as in the paper.
        encoder_resolution: If given, measured angles are rounded to this many rad.
        dof: 3 (the basal joints, the paper's arm) or 6 (with the spherical wrist of
            ``Puma260Params.wrist_links``; true weights from :mod:`felnn.symbolic`).

    Attributes:
        params: The parameters.
        arm: The arm as an :class:`~felnn.plant.arm.ArmModel` (each link's bodies merged;
            effort and velocity limits are the motors' stall torque and no-load speed).
        motors: One :class:`~felnn.plant.arm_plant.JointMotor` per joint.
        control_dt: Control period (s).
        physics_dt: Physics step (s).
        payload: Mass of the point payload at the hand now (kg).
    """

    # The published 6-DOF results were made with the array step.
    _step_kind = "arrays"

    def __init__(
        self,
        params: Puma260Params | None = None,
        *,
        physics_dt: float = 1e-3,
        control_dt: float = 1e-2,
        encoder_resolution: float | None = None,
        dof: int = 3,
    ) -> None:
        if isinstance(dof, bool) or not isinstance(dof, int) or dof not in (3, 6):
            raise ValueError(f"dof must be the integer 3 or 6, got dof={dof!r}")
        if params is not None and not isinstance(params, Puma260Params):
            raise TypeError(f"params must be a Puma260Params, got {type(params).__name__}")
        self.params = params if params is not None else Puma260Params()
        self._dof = dof
        self._chain = puma260_chain(self.params, dof=dof)
        self._limits = self.params.limits_for(dof)
        self._puma_motors = self.params.motors_for(dof)
        super().__init__(
            self._arm_of(self._chain),
            motors=[JointMotor.from_params(m) for m in self._puma_motors],
            physics_dt=physics_dt,
            control_dt=control_dt,
            encoder_resolution=encoder_resolution,
            coulomb_width=self.params.coulomb_width,
        )

    @classmethod
    def preset(cls, name: str, **kwargs):
        """Not for the PUMA, which is one robot: the named URDF robots are
        :meth:`felnn.ArmPlant.preset`."""
        raise TypeError(f"PumaPlant is the PUMA 260 itself; use felnn.ArmPlant.preset({name!r}) for a named robot")

    def _arm_of(self, chain):
        m = self._puma_motors
        return arm_from_chain(chain, self._limits, effort=[x.gain * x.voltage_limit for x in m],
                              velocity=[x.gain * x.voltage_limit / x.viscous for x in m],
                              gravity=self.params.gravity, name="puma260")  # fmt: skip

    def _new_sim(self) -> BulletSim:
        return BulletSim(chain_to_urdf(self._chain, limits=self._limits), self.physics_dt, self.params.gravity)

    def _rest_pose(self) -> list[float]:
        return [0.0] * self._dof

    def _joint_label(self, j: int) -> str:
        return f"joint {j + 1}"

    @property
    def max_payload(self) -> float:
        """:data:`MAX_PAYLOAD` (kg): twice the PUMA 260's rated load."""
        return MAX_PAYLOAD

    def _with_payload(self, mass: float):
        self._chain = self.description_with_payload(mass)
        return self._arm_of(self._chain)

    def description_with_payload(self, mass: float):
        """The chain (:attr:`chain`) carrying a payload of ``mass`` kg, without changing
        the plant: at the hand (3 DOF) or the flange (6 DOF), as in the paper."""
        return puma260_chain(self.params, float(mass), self._dof)

    def attach_payload(self, mass: float = PAPER_PAYLOAD) -> None:
        """Attach a point mass (kg) at the hand, while running. Replaces any payload."""
        super().attach_payload(mass)

    # ------------------------------------------------------------------ description
    @property
    def dof(self) -> int:
        return self._dof

    @property
    def limits(self) -> tuple[tuple[float, float], ...]:
        """(lower, upper) per joint (rad)."""
        return tuple(self._limits)

    @property
    def chain(self):
        """The arm's description (:class:`felnn.plant.chain.Chain`), with the current
        payload: ground truth, for :func:`felnn.symbolic_basis`, tests and reports."""
        return self._chain

    # ------------------------------------------------------------------ truth
    def inverse_dynamics(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        """Voltage (V) that realizes (q, qd, qdd) now, by the independent Newton-Euler
        model of the chain plus the motor model; shapes (..., dof). Ignores the voltage limit."""
        return _inverse_dynamics(self.params, self._chain, *self._puma_tensors(q, qd, qdd), motors=self._puma_motors)

    def inverse_dynamics_with_payload(self, mass: float, q, qd, qdd) -> torch.Tensor:
        """:meth:`inverse_dynamics` of the chain carrying a payload of ``mass`` kg,
        without changing the plant."""
        return _inverse_dynamics(self.params, self.description_with_payload(mass), *self._puma_tensors(q, qd, qdd),
                                 motors=self._puma_motors)  # fmt: skip

    def frozen_inverse_dynamics(self):
        """:meth:`inverse_dynamics` of the arm as it is now, as a callable that a later
        payload change does not affect (the computed-torque baseline's model)."""
        params, chain, motors, tensors = self.params, self._chain, self._puma_motors, self._puma_tensors

        def inverse_dynamics(q, qd, qdd):
            return _inverse_dynamics(params, chain, *tensors(q, qd, qdd), motors=motors)

        return inverse_dynamics

    def forward_dynamics(self, q: torch.Tensor, qd: torch.Tensor, voltage: torch.Tensor) -> torch.Tensor:
        """Joint accelerations (rad/s^2) under voltage (no saturation), by the
        independent model; shapes (..., dof)."""
        return _forward_dynamics(
            self.params, self._chain, *self._puma_tensors(q, qd, voltage), motors=self._puma_motors
        )

    def _puma_tensors(self, *xs):
        out = []
        for x in xs:
            t = torch.as_tensor(x, dtype=torch.float64) if not isinstance(x, torch.Tensor) else x
            if t.shape[-1:] != (self._dof,):
                raise ValueError(f"expected shape (..., {self._dof}), got {tuple(t.shape)}")
            out.append(t)
        return out

    def true_weights(self, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, ...]:
        """The exact weights for the current payload, with V = Phi . W.

        3 DOF: the Table-1 coefficients, (17,), (16,), (10,). 6 DOF: the coefficients
        of the generated symbolic basis. Either way ``basis()(q, qd, qdd)[j] @ W[j]``
        is joint j's voltage.
        """
        if self._dof == 3:
            return table1_true_weights(self.params, self._chain, dtype)
        return symbolic_true_weights(self.basis(), self._chain, self._puma_motors, dtype)

    def basis(self):
        """The subsystem basis that :meth:`true_weights` is the weight vector of.

        3 DOF: Table 1 (:class:`felnn.Table1Basis`); the generator's compact form gives
        the same 43 functions (tested). 6 DOF: the symbolic basis of this arm's
        structure (:mod:`felnn.symbolic`, proportional terms merged within each kind:
        160 subsystems, the exact basis FEL learns fastest with), derived from the
        nominal description and cached on disk. Neither depends on the payload, which
        changes the weights only; a learner may use the basis, as the paper's learner
        used Table 1. The general arm's :class:`felnn.regressor.RegressorBasis` is
        :func:`felnn.regressor_basis` ``(plant)``.
        """
        if self._basis is None:
            if self._dof == 3:
                from felnn.models import Table1Basis

                self._basis = Table1Basis(sign_width=self.params.coulomb_width)
            else:
                from felnn.symbolic import symbolic_basis

                self._basis = symbolic_basis(puma260_chain(self.params, dof=self._dof), gravity=self.params.gravity,
                                             merge="kind", sign_width=self.params.coulomb_width)  # fmt: skip
        return self._basis
