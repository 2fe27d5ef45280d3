"""Any serial arm from a URDF as a voltage-driven plant, with its exact inverse model.

:class:`ArmPlant` is :class:`felnn.PumaPlant`'s motor model and physics step for any
fixed-base serial URDF (:func:`felnn.plant.arm.load_urdf`): each joint has a DC motor
(:class:`JointMotor`), every physics step solves (M + A) qdd = C V - B qd - Fc sig(qd) - h
with PyBullet's M and h and applies tau = u - A qdd, so that PyBullet realizes exactly

    (A + M(q)) qdd + h(q, qd) + B qd + Fc tanh(qd / w) = C V,  |V| <= V_max,

under a zero-order hold of ``control_dt``. Its truth (:meth:`ArmPlant.inverse_dynamics`,
:meth:`ArmPlant.true_weights`) is an independent Newton-Euler model of the same
URDF (:mod:`felnn.plant.arm_dynamics`), checked against pinocchio in the tests.

URDFs carry no motor data, so :meth:`JointMotor.sized_for` gives each joint a motor
sized from its limits (documented there); ``motors="ideal"`` gives torque actuators.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.linalg.lapack import dposv as _dposv

from felnn.features import DEFAULT_SIGN_WIDTH
from felnn.plant.arm import ArmModel, load_urdf
from felnn.plant.arm_dynamics import mass_matrix, rnea
from felnn.plant.bullet import BulletSim
from felnn.plant.voltage_arm import MAX_PAYLOAD, VoltageArm, physics_substeps, positive_number

__all__ = ["ROBOTS", "ArmPlant", "JointMotor", "pybullet_data_path"]

#: Coulomb friction of a sized motor, as a share of the joint's effort limit.
COULOMB_SHARE = 0.02
#: A sized motor's no-load speed, as a multiple of the joint's velocity limit.
NO_LOAD_SPEED = 2.0
#: A sized motor's mechanical time constant J_rotor R / (kt ke) (s): reflected through
#: any gear, armature / viscous = this. DC servo motors: 10-100 ms; the PUMA model's
#: motor: 0.11 s. It also keeps the explicit viscous term stable at a 1 ms physics step.
MECHANICAL_TIME_CONSTANT = 0.05


@dataclass(frozen=True)
class JointMotor:
    """A joint's actuator, in joint-side units.

    Attributes:
        gain: C, joint torque per volt at stall (N m / V).
        armature: A, reflected rotor inertia (kg m^2).
        viscous: B, viscous friction plus back-EMF (N m s / rad).
        coulomb: Fc, Coulomb friction (N m).
        voltage_limit: |V| <= voltage_limit (V).
    """

    gain: float
    armature: float
    viscous: float
    coulomb: float
    voltage_limit: float = 10.0

    def __post_init__(self) -> None:
        for name in ("gain", "voltage_limit"):
            positive_number(name, getattr(self, name))
        for name in ("armature", "viscous", "coulomb"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite non-negative number, got {v!r}")

    @classmethod
    def from_params(cls, motor) -> JointMotor:
        """From a :class:`felnn.MotorParams` (gear, kt, ke, R, ...)."""
        return cls(motor.gain, motor.armature, motor.viscous, motor.coulomb, motor.voltage_limit)

    @classmethod
    def sized_for(cls, effort: float, velocity: float, voltage_limit: float = 10.0) -> JointMotor:
        """A geared DC motor sized to a joint's limits.

        - ``voltage_limit`` at stall gives the effort limit: C = effort / V_max.
        - Its no-load speed is :data:`NO_LOAD_SPEED` x the velocity limit, so the
          back-EMF damping is B = C V_max / that speed.
        - Its armature is A = B x :data:`MECHANICAL_TIME_CONSTANT`.
        - Its Coulomb friction is :data:`COULOMB_SHARE` of the effort limit.

        Args:
            effort: The joint's effort limit (N m), finite.
            velocity: The joint's velocity limit (rad/s), finite.
        """
        for name, v in (("effort", effort), ("velocity", velocity)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"sizing a motor needs a finite positive {name} limit, got {v!r}")
        gain = effort / voltage_limit
        viscous = gain * voltage_limit / (NO_LOAD_SPEED * velocity)
        return cls(gain, MECHANICAL_TIME_CONSTANT * viscous, viscous, COULOMB_SHARE * effort, voltage_limit)

    @classmethod
    def ideal(cls, effort: float = math.inf) -> JointMotor:
        """A torque actuator: C = 1 N m per 'volt', no armature, no friction; it
        saturates at the effort limit (none if infinite)."""
        return cls(1.0, 0.0, 0.0, 0.0, effort if math.isfinite(effort) else 1e12)


def pybullet_data_path(name: str) -> str:
    """The path of a file inside PyBullet's bundled ``pybullet_data``."""
    import pybullet_data

    return str(Path(pybullet_data.getDataPath()) / name)


#: Named robots: URDF inside ``pybullet_data`` and end link.
ROBOTS = {
    "iiwa": ("kuka_iiwa/model.urdf", None),
    "panda": ("franka_panda/panda.urdf", "panda_link8"),
}


class ArmPlant(VoltageArm):
    """A fixed-base serial arm from a URDF, simulated in PyBullet and driven by voltage.

    Args:
        urdf: A URDF file, or an :class:`~felnn.plant.arm.ArmModel` (which brings its own
            gravity; ``gravity`` then is not used).
        end_link: The chain's last link, for a URDF whose revolute joints branch.
        motors: ``"sized"`` (default, :meth:`JointMotor.sized_for` each joint), ``"ideal"``
            (torque actuators), or one :class:`JointMotor` per joint.
        physics_dt: Physics step (s).
        control_dt: Control period (s), an integer multiple of ``physics_dt``.
        encoder_resolution: If given, measured angles are rounded to this many rad.
        gravity: Gravitational acceleration along -z of the base (m/s^2).
        coulomb_width: Width of the smooth Coulomb sign tanh(qd / w) (rad/s).

    Attributes:
        arm: The arm's description (ground truth: masses and inertias included).
        motors: One :class:`JointMotor` per joint.
        payload: Mass of the point payload at the last joint's frame origin (kg).
    """

    def __init__(
        self,
        urdf,
        *,
        end_link: str | None = None,
        motors="sized",
        physics_dt: float = 1e-3,
        control_dt: float = 1e-2,
        encoder_resolution: float | None = None,
        gravity: float = 9.81,
        coulomb_width: float = DEFAULT_SIGN_WIDTH,
    ) -> None:
        nominal = urdf if isinstance(urdf, ArmModel) else load_urdf(urdf, end_link, gravity=gravity)
        physics_dt = positive_number("physics_dt", physics_dt)
        control_dt = positive_number("control_dt", control_dt)
        self.coulomb_width = positive_number("coulomb_width", coulomb_width)
        n_sub = physics_substeps(physics_dt, control_dt)
        if encoder_resolution is not None:
            encoder_resolution = positive_number("encoder_resolution", encoder_resolution)
        self.physics_dt, self.control_dt, self._n_sub = physics_dt, control_dt, n_sub
        self.encoder_resolution = encoder_resolution
        self._nominal = self.arm = nominal
        self.motors = self._make_motors(motors)
        m = self.motors
        self._vmax = [x.voltage_limit for x in m]
        # Per joint armature, gain, viscous and Coulomb terms, as floats for the step.
        self._motor_lists = tuple([getattr(x, k) for x in m] for k in ("armature", "gain", "viscous", "coulomb"))
        # The same as arrays, made once, for the numpy step and the mass-matrix diagonal.
        self._motor_arrays = tuple(np.array(x) for x in self._motor_lists)
        self.payload = 0.0
        self._sim = self._new_sim()
        if len(self._sim.movable) != self.dof:
            raise RuntimeError(f"PyBullet found {len(self._sim.movable)} revolute joints, the arm has {self.dof}")
        self._basis = None
        self._states = None
        self._steps = 0
        self._last_list = [0.0] * self.dof
        self.reset(self._rest_pose())

    #: The n-joint step: ``"floats"`` (Python floats and LAPACK's Cholesky solve, the
    #: faster) or ``"arrays"`` (numpy arrays and its LU solve). Both are exact to
    #: rounding; they differ in the last bits (numpy's tanh is not math.tanh).
    _step_kind = "floats"

    def _new_sim(self) -> BulletSim:
        """A fresh PyBullet world of the arm as it is now (payload included)."""
        return BulletSim(self.arm.to_urdf(limits=False), self.physics_dt, self.arm.gravity)

    @property
    def max_payload(self) -> float:
        """The largest payload :meth:`attach_payload` accepts (kg): :data:`MAX_PAYLOAD`
        or a fifth of the arm's mass, whichever is more."""
        return max(MAX_PAYLOAD, 0.2 * sum(b.mass for b in self._nominal.bodies))

    def _with_payload(self, mass: float) -> ArmModel:
        """The arm description carrying ``mass`` (kg) at the last joint's frame origin."""
        return self._nominal.with_payload(mass) if mass else self._nominal

    def description_with_payload(self, mass: float):
        """The arm's inertial description (what :attr:`chain` would be) carrying a
        payload of ``mass`` kg, without changing the plant: ground truth, for
        :class:`felnn.BatchedPlant` and reports."""
        return self._with_payload(float(mass))

    @property
    def gravity(self) -> float:
        """Gravitational acceleration along -z of the base (m/s^2)."""
        return self._nominal.gravity

    @classmethod
    def preset(cls, name: str, **kwargs) -> ArmPlant:
        """A named robot of :data:`ROBOTS` (``"iiwa"``, ``"panda"``), URDF from pybullet_data."""
        if name not in ROBOTS:
            raise ValueError(f"unknown robot {name!r}; choose from {sorted(ROBOTS)} or give a URDF path")
        path, end = ROBOTS[name]
        return cls(pybullet_data_path(path), end_link=kwargs.pop("end_link", end), **kwargs)

    def _make_motors(self, motors) -> tuple[JointMotor, ...]:
        if motors == "ideal":
            return tuple(JointMotor.ideal(j.effort) for j in self.arm.joints)
        if motors == "sized":
            missing = [j.name for j in self.arm.joints if not (math.isfinite(j.effort) and math.isfinite(j.velocity))]
            if missing:
                raise ValueError(
                    f"joints {missing} have no effort or velocity limit to size a motor from; "
                    "give motors=[JointMotor(...), ...] or motors='ideal'"
                )
            return tuple(JointMotor.sized_for(j.effort, j.velocity) for j in self.arm.joints)
        motors = tuple(motors)
        if len(motors) != self.dof or not all(isinstance(m, JointMotor) for m in motors):
            raise ValueError(f"motors must be 'sized', 'ideal' or {self.dof} JointMotor, got {motors!r}")
        return motors

    def _rest_pose(self) -> list[float]:
        """q = 0 clipped into the joint limits."""
        return [min(max(0.0, j.lower), j.upper) for j in self.arm.joints]

    def _joint_label(self, j: int) -> str:
        return f"joint {self.arm.joints[j].name!r}"

    # ------------------------------------------------------------------ description
    @property
    def dof(self) -> int:
        return self.arm.dof

    @property
    def limits(self) -> tuple[tuple[float, float], ...]:
        """(lower, upper) per joint (rad)."""
        return self.arm.limits

    @property
    def velocity_limits(self) -> tuple[float, ...]:
        """Per joint (rad/s)."""
        return tuple(j.velocity for j in self.arm.joints)

    @property
    def chain(self) -> ArmModel:
        """The arm's description with the current payload (ground truth)."""
        return self.arm

    def kinematics(self):
        """Frames, axes and gravity: all a learner may know of the arm."""
        return self._nominal.kinematics()

    # ------------------------------------------------------------------ stepping
    def step_list(self, voltage: list[float]) -> list[float]:
        """:meth:`step` on Python floats: the fast path of the learning loop."""
        if len(voltage) != self.dof or not all(math.isfinite(x) for x in voltage):
            raise ValueError(f"voltage must be {self.dof} finite numbers, got {voltage!r}")
        v = [min(max(x, -lim), lim) for x, lim in zip(voltage, self._vmax, strict=True)]
        self._last_list = v
        return self._quantize(self._advance(v, self._n_sub))

    def _advance(self, v: list[float], n_steps: int) -> list[float]:
        if self.dof == 3:
            return self._advance3(*v, n_steps)
        if self._step_kind == "arrays":
            return self._advance_arrays(v, n_steps)
        # Python floats for the vectors and LAPACK's Cholesky solve (A + M is symmetric
        # positive definite) for the one matrix: at 7 joints this beats numpy's general
        # solve and array arithmetic by about 2x.
        sim = self._sim
        get_states, mass, bias, set_torques, step = sim.get_states, sim.mass_matrix, sim.bias, sim.set_torques, sim.step
        arm, gain, visc, coul = self._motor_lists
        n = self.dof
        idx = range(n)
        cv = [gain[i] * v[i] for i in idx]
        iw = 1.0 / self.coulomb_width
        tanh = math.tanh
        zero = [0.0] * n
        diagonal = np.arange(n) * (n + 1)
        states = self._read_states()
        for _ in range(n_steps):
            q = [st[0] for st in states]
            w = [st[1] for st in states]
            u = [cv[i] - visc[i] * w[i] - coul[i] * tanh(w[i] * iw) for i in idx]
            m = np.array(mass(q))
            m.flat[diagonal] += self._motor_arrays[0]
            r = np.subtract(u, bias(q, w, zero))
            _, x, info = _dposv(m, r)
            if info != 0:  # not positive definite to working precision: the general solve
                x = np.linalg.solve(m, r)
            x = x.tolist()
            set_torques(forces=[u[i] - arm[i] * x[i] for i in idx])
            step()
            states = get_states()
        self._steps += n_steps
        self._states = states
        return [st[0] for st in states]

    def _advance_arrays(self, v: list[float], n_steps: int) -> list[float]:
        sim = self._sim
        get_states, mass_matrix, bias = sim.get_states, sim.mass_matrix, sim.bias
        set_torques, step = sim.set_torques, sim.step
        arm, gain, visc, coul = self._motor_arrays
        cv = gain * np.array(v)
        iw = 1.0 / self.coulomb_width
        zero = [0.0] * self.dof
        states = self._read_states()
        for _ in range(n_steps):
            q = [st[0] for st in states]
            w = np.array([st[1] for st in states])
            u = cv - visc * w - coul * np.tanh(w * iw)
            m = np.array(mass_matrix(q))
            m[np.diag_indices_from(m)] += arm
            x = np.linalg.solve(m, u - np.array(bias(q, w.tolist(), zero)))
            set_torques(forces=(u - arm * x).tolist())
            step()
            states = get_states()
        self._steps += n_steps
        self._states = states
        return [st[0] for st in states]

    def _advance3(self, v0: float, v1: float, v2: float, n: int) -> list[float]:
        # Everything here is Python floats: for 3x3 work that beats any array call.
        sim = self._sim
        get_states, mass_matrix, bias = sim.get_states, sim.mass_matrix, sim.bias
        set_torques, step = sim.set_torques, sim.step
        (a0, a1, a2), (g0, g1, g2), (b0, b1, b2), (f0, f1, f2) = self._motor_lists
        cv0, cv1, cv2 = g0 * v0, g1 * v1, g2 * v2
        iw = 1.0 / self.coulomb_width
        tanh = math.tanh
        zero = [0.0, 0.0, 0.0]
        s0, s1, s2 = self._read_states()
        for _ in range(n):
            q = [s0[0], s1[0], s2[0]]
            w0, w1, w2 = s0[1], s1[1], s2[1]
            u0 = cv0 - b0 * w0 - f0 * tanh(w0 * iw)
            u1 = cv1 - b1 * w1 - f1 * tanh(w1 * iw)
            u2 = cv2 - b2 * w2 - f2 * tanh(w2 * iw)
            (m00, m01, m02), (_, m11, m12), (_, _, m22) = mass_matrix(q)
            h0, h1, h2 = bias(q, [w0, w1, w2], zero)
            m00 += a0
            m11 += a1
            m22 += a2
            r0, r1, r2 = u0 - h0, u1 - h1, u2 - h2
            # Symmetric 3x3 solve by cofactors.
            c00 = m11 * m22 - m12 * m12
            c01 = m02 * m12 - m01 * m22
            c02 = m01 * m12 - m02 * m11
            c11 = m00 * m22 - m02 * m02
            c12 = m01 * m02 - m00 * m12
            c22 = m00 * m11 - m01 * m01
            inv_det = 1.0 / (m00 * c00 + m01 * c01 + m02 * c02)
            x0 = (c00 * r0 + c01 * r1 + c02 * r2) * inv_det
            x1 = (c01 * r0 + c11 * r1 + c12 * r2) * inv_det
            x2 = (c02 * r0 + c12 * r1 + c22 * r2) * inv_det
            set_torques(forces=[u0 - a0 * x0, u1 - a1 * x1, u2 - a2 * x2])
            step()
            s0, s1, s2 = get_states()
        self._steps += n
        # The read that ends this period starts the next one.
        self._states = (s0, s1, s2)
        return [s0[0], s1[0], s2[0]]

    # ------------------------------------------------------------------ payload
    def attach_payload(self, mass: float) -> None:
        """A point mass (kg) on the last link, while running; replaces any (see
        :meth:`_with_payload` for where it sits)."""
        if isinstance(mass, bool) or not isinstance(mass, (int, float)):
            raise TypeError(f"payload mass must be a number (kg), got {mass!r}")
        top = self.max_payload
        if not (math.isfinite(mass) and 0.0 <= mass <= top):
            raise ValueError(f"payload mass must be between 0 and {top:.3g} kg for this arm, got {mass!r}")
        q, qd = self.state()
        self.payload = float(mass)
        self.arm = self._with_payload(self.payload)
        # A fresh client, not changeDynamics in place: PyBullet's mass-matrix and
        # inverse-dynamics calls keep a cached model that changeDynamics does not
        # update (docs/reference.md, section 2). The new client is made before the old
        # one closes, so no freed address can be reused.
        old = self._sim
        self._sim = self._new_sim()
        self._sim.reset_joints(q.tolist(), qd.tolist())
        self._states = None
        old.close()

    # ------------------------------------------------------------------ truth
    def _tensors(self, *xs):
        out = []
        for x in xs:
            t = torch.as_tensor(x, dtype=torch.float64)
            if t.shape[-1:] != (self.dof,):
                raise ValueError(f"expected shape (..., {self.dof}), got {tuple(t.shape)}")
            out.append(t)
        return torch.broadcast_tensors(*out)

    def _motor_tensors(self):
        return [torch.tensor([getattr(m, k) for m in self.motors], dtype=torch.float64)
                for k in ("armature", "viscous", "coulomb", "gain")]  # fmt: skip

    def inverse_dynamics(self, q, qd, qdd) -> torch.Tensor:
        """Voltage (V) that realizes (q, qd, qdd) now (payload included), shapes (..., dof),
        by Newton-Euler plus the motor model; ignores the voltage limit."""
        return _motor_voltage(self.arm, self._motor_tensors(), self.coulomb_width, *self._tensors(q, qd, qdd))

    def inverse_dynamics_with_payload(self, mass: float, q, qd, qdd) -> torch.Tensor:
        """:meth:`inverse_dynamics` of the arm carrying a payload of ``mass`` kg (what
        :meth:`description_with_payload` describes), without changing the plant."""
        return _motor_voltage(self.description_with_payload(mass), self._motor_tensors(), self.coulomb_width,
                              *self._tensors(q, qd, qdd))  # fmt: skip

    def frozen_inverse_dynamics(self):
        """:meth:`inverse_dynamics` of the arm as it is now, as a callable that a later
        payload change does not affect (the computed-torque baseline's model)."""
        arm, motors, width = self.arm, self._motor_tensors(), self.coulomb_width
        tensors = self._tensors

        def inverse_dynamics(q, qd, qdd):
            return _motor_voltage(arm, motors, width, *tensors(q, qd, qdd))

        return inverse_dynamics

    def forward_dynamics(self, q, qd, voltage) -> torch.Tensor:
        """Joint accelerations (rad/s^2) under ``voltage`` (V, no saturation), by the
        independent model; shapes (..., dof)."""
        q, qd, voltage = self._tensors(q, qd, voltage)
        bias = self.inverse_dynamics(q, qd, torch.zeros_like(q))
        gain = self._motor_tensors()[3]
        rhs = (voltage - bias) * gain
        return torch.linalg.solve(self.mass_matrix(q), rhs.unsqueeze(-1)).squeeze(-1)

    def mass_matrix(self, q) -> torch.Tensor:
        """(A + M(q)) (..., dof, dof): the arm's mass matrix plus the armature (kg m^2)."""
        (q,) = self._tensors(q)
        batch = q.shape[:-1]
        m = mass_matrix(self.arm.kinematics(), torch.tensor(self.arm.dynamic_parameters()), q.reshape(-1, self.dof))
        m = m + torch.diag(self._motor_tensors()[0])
        return m.reshape(*batch, self.dof, self.dof)

    def basis(self):
        """The subsystem basis of this arm: :class:`felnn.regressor.RegressorBasis` reduced
        to base parameters per joint, built from the kinematics only."""
        if self._basis is None:
            from felnn.regressor import RegressorBasis

            self._basis = RegressorBasis(self.kinematics(), reduce=True, sign_width=self.coulomb_width,
                                         limits=self.limits)  # fmt: skip
        return self._basis

    def true_weights(self, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, ...]:
        """The exact weights of :meth:`basis` for the current payload."""
        a, b, fc, c = self._motor_tensors()
        w = self.basis().weights_for(torch.tensor(self.arm.dynamic_parameters()), a, b, fc, c)
        return tuple(x.to(dtype) for x in w)


def _motor_voltage(arm: ArmModel, motors, coulomb_width: float, q, qd, qdd) -> torch.Tensor:
    """Newton-Euler torque of ``arm`` plus the motor model, over the gains: V (..., dof)."""
    batch, n = q.shape[:-1], q.shape[-1]
    q, qd, qdd = (x.reshape(-1, n) for x in (q, qd, qdd))
    tau = rnea(arm.kinematics(), torch.tensor(arm.dynamic_parameters()), q, qd, qdd)
    a, b, fc, c = motors
    v = (tau + a * qdd + b * qd + fc * torch.tanh(qd / coulomb_width)) / c
    return v.reshape(*batch, n)
