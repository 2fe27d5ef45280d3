"""Physical parameters of the simulated PUMA 260 (basal three joints), in SI units.

Every number below says where it comes from. "Scaled PUMA 560" means the Corke &
Armstrong-Helouvry (1994) PUMA 560 value scaled by the length ratio s = 0.47: masses by
s^3 and inertias by s^5. 0.47 is the forearms' ratio (0.203 m against 0.433 m); the
upper arms' is 0.198 / 0.432 = 0.458, which would make every scaled mass 7 % and every
scaled inertia 12 % smaller. Either is an assumption about an arm with no published
dynamics; 0.47 stands, because every PUMA result of felnn was made with it.

Two more departures from the scaled source stand for the same reason, and are stated
here so that nobody takes this arm for a scaled PUMA 560:

- The centres of mass (``com_along``, ``com_axis``) are assumptions, about twice the
  scaled source's offsets, so that gravity and the Coriolis terms load the joints
  clearly.
- The motors (:func:`_motor`) reflect more inertia than the PUMA 560's: the armature
  is 0.8-3.5 x the link inertia M_ii of joint 1 over the joint ranges, 1.6-3.2 x for
  joint 2 and 6.5 x for joint 3 (the command is in docs/reference.md, section 4),
  more than the PUMA 560's. A small geared arm is like that; it also
  makes the motor terms (A, B, Fc) a large part of the voltage. No public dynamic parameter set of the PUMA 260 exists, so every
mass, inertia and motor constant is an assumption, chosen once to be plausible and
documented here; it is not tuned afterwards to make results look good.

Frames (see ``felnn/plant/urdf.py``): joint 1 is vertical (z). Joints 2 and 3 are
parallel and horizontal (y). At q = 0 the upper arm and the forearm point straight up,
so theta_2 is measured from the vertical, as in the paper (gravity terms -sin q2).
Every link frame has its z' axis along the link and y' along the joint axis.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from felnn.features import DEFAULT_SIGN_WIDTH

__all__ = ["LinkParams", "MotorParams", "Puma260Params"]

_IN = 0.0254  # m per inch
_S = 0.47  # PUMA 260 / PUMA 560 length ratio
_S3 = _S**3
_S5 = _S**5


def _check_finite(name: str, value: float, *, positive: bool = False, nonneg: bool = False) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and value <= 0.0:
        raise ValueError(f"{name} must be positive, got {value!r}")
    if nonneg and value < 0.0:
        raise ValueError(f"{name} must be non-negative, got {value!r}")


@dataclass(frozen=True)
class LinkParams:
    """Inertial parameters of one rigid link, in its own frame.

    Attributes:
        mass: Mass (kg).
        com_along: Centre of mass along the link, the link frame's z' axis (m).
        com_axis: Centre of mass along the joint axis, the link frame's y' axis (m).
        inertia: Principal moments (Ixx', Iyy', Izz') about the centre of mass (kg m^2).
            Products of inertia are zero by construction, which keeps the inverse
            dynamics exactly in the span of Table 1 (docs/reference.md, section 3).
    """

    mass: float
    com_along: float
    com_axis: float
    inertia: tuple[float, float, float]

    def __post_init__(self) -> None:
        _check_finite("mass", self.mass, positive=True)
        _check_finite("com_along", self.com_along)
        _check_finite("com_axis", self.com_axis)
        if len(self.inertia) != 3:
            raise ValueError(f"inertia must have 3 principal moments, got {self.inertia!r}")
        for k, v in enumerate(self.inertia):
            _check_finite(f"inertia[{k}]", v, nonneg=True)
        a, b, c = self.inertia
        if a + b < c - 1e-15 or b + c < a - 1e-15 or a + c < b - 1e-15:
            raise ValueError(f"inertia {self.inertia!r} violates the triangle inequality")


@dataclass(frozen=True)
class MotorParams:
    """A permanent-magnet DC motor behind a gear of ratio N (joint side = motor side x N).

    The reflected joint-side quantities follow docs/reference.md, section 3:
    tau = N kt / R * V - N^2 kt ke / R * qd, so back-EMF is part of the viscous term.

    Attributes:
        gear_ratio: N, motor turns per joint turn (the paper says 30-100).
        torque_constant: kt (N m / A).
        back_emf_constant: ke (V s / rad); equal to kt in SI for an ideal motor.
        resistance: Winding resistance R (ohm).
        rotor_inertia: Rotor plus first gear stage J (kg m^2), motor side.
        viscous_friction: Bearing viscous friction b (N m s / rad), motor side.
        coulomb_friction: Brush and gear Coulomb friction (N m), motor side.
        voltage_limit: Amplifier saturation |V| <= voltage_limit (V).
    """

    gear_ratio: float
    torque_constant: float
    back_emf_constant: float
    resistance: float
    rotor_inertia: float
    viscous_friction: float
    coulomb_friction: float
    voltage_limit: float

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            _check_finite(f.name, v, positive=f.name not in ("viscous_friction", "coulomb_friction"), nonneg=True)

    @property
    def armature(self) -> float:
        """A = N^2 J, the reflected rotor inertia (kg m^2)."""
        return self.gear_ratio**2 * self.rotor_inertia

    @property
    def viscous(self) -> float:
        """B = N^2 (b + kt ke / R), viscous friction plus back-EMF (N m s / rad)."""
        return self.gear_ratio**2 * (
            self.viscous_friction + self.torque_constant * self.back_emf_constant / self.resistance
        )

    @property
    def coulomb(self) -> float:
        """Fc = N tau_c, joint-side Coulomb friction (N m)."""
        return self.gear_ratio * self.coulomb_friction

    @property
    def gain(self) -> float:
        """C = N kt / R, joint torque per volt at stall (N m / V)."""
        return self.gear_ratio * self.torque_constant / self.resistance


# A small 12 V servo motor: no-load speed about 12 / 0.012 = 1000 rad/s (9500 rpm),
# stall torque 0.012 * 12 / 0.8 = 0.18 N m. Typical of the size class that drives a
# PUMA 260 (assumption; no datasheet is public).
def _motor(gear_ratio: float) -> MotorParams:
    return MotorParams(
        gear_ratio=gear_ratio,
        torque_constant=0.012,  # assumption, N m / A
        back_emf_constant=0.012,  # = kt in SI
        resistance=0.8,  # assumption, ohm
        rotor_inertia=2.0e-5,  # assumption; PUMA 560's 200e-6 for a motor about 1/10 the size
        viscous_friction=2.0e-5,  # assumption, N m s / rad
        coulomb_friction=0.006,  # assumption, about 3 % of stall torque
        voltage_limit=10.0,  # assumption: +-10 V analog servo command
    )


@dataclass(frozen=True)
class Puma260Params:
    """The basal three degrees of freedom of a PUMA 260, SI units throughout.

    Attributes:
        shoulder_height: Joint 2 above joint 1's base (m). PUMA 260, 13 in.
        upper_arm: Joint 2 to joint 3 along the upper arm (m). PUMA 260, 7.8 in.
        forearm: Joint 3 to the wrist centre (hand) (m). PUMA 260, 8.0 in.
        shoulder_offset: Joint 3 offset along the joint-2 axis (m). PUMA 260, -4.9 in.
            PUMA 260's extra 0.75 in offset perpendicular to the upper arm is dropped:
            it would only shift the zero of theta_3 and would break Table 1's exact form.
        turret_inertia: Link 1 moment of inertia about the vertical axis (kg m^2).
            Scaled PUMA 560 (0.35 kg m^2).
        turret_mass: Link 1 mass (kg); it has no effect on the dynamics because its
            centre of mass is on the joint-1 axis. Assumption.
        upper_arm_link: Link 2. Scaled PUMA 560 mass (17.4 kg) and inertias
            (0.13, 0.524, 0.539 kg m^2); centre of mass positions are assumptions.
        forearm_link: Link 3. Scaled PUMA 560 mass (4.8 kg) and inertias. The source
            lists (0.066, 0.086, 0.0125) kg m^2 in its own link frame; here, in this
            model's frame (x' across the link, y' the joint axis, z' along the link),
            they are (Ixx', Iyy', Izz') = (0.086, 0.076, 0.0125) x s^5: the small moment
            about the long axis stays the long axis', the mapping of the other two is an
            assumption, and 0.066 is raised to 0.076 because the published set violates
            the triangle inequality of a rigid body (PyBullet would accept it; no body
            has it). Centre of mass positions are assumptions.
        hand_mass: Wrist and flange, lumped as a point mass at the hand (kg), in the
            3-DOF arm. Assumption.
        wrist_links: Links 4-6 of the 6-DOF arm (``PumaPlant(dof=6)``), which replace the
            hand point mass: masses 0.34, 0.35 and 0.09 kg scaled by s^3, and scaled
            PUMA 560 inertias. The source's link masses are 0.82, 0.34 and 0.09 kg:
            link 4 took link 5's 0.34 kg, a slip that makes it 0.05 kg lighter after
            scaling. It stands (the 6-DOF results were made with it); the arm is still
            an assumption, not a scaled PUMA 560. Centres of mass are assumptions (link
            4's is off its roll axis by 5 mm so that gravity loads joint 4). Joint 4
            rolls about the forearm (z'), joint 5 pitches (y'), joint 6 rolls (z'), all
            at the wrist centre.
        flange: Wrist centre to the flange, where the 6-DOF payload sits (m). Assumption.
        wrist_motors: Motors of joints 4-6; gear ratios of the PUMA 560 wrist (76, 72, 76).
        wrist_limits: Joint limits of joints 4-6 (rad). Assumption.
        motors: One motor per joint. Gear ratios 62, 75 and 50 lie inside the
            paper's 30-100 range. Assumption.
        coulomb_width: Width v_s of the smooth Coulomb sign tanh(qd / v_s) (rad/s).
            Assumption; 0.05 rad/s is below 5 % of the typical joint speed.
        gravity: Gravitational acceleration (m/s^2).
        joint_limits: (lower, upper) per joint in this model's convention (rad).
            The PUMA 260 ranges (-5..313, -256..76, -214..34 deg) re-centred about the
            upright pose and clipped to +-150 deg, which is what an upright-referenced
            learner can use without self-collision. Assumption.
    """

    shoulder_height: float = 13.0 * _IN
    upper_arm: float = 7.8 * _IN
    forearm: float = 8.0 * _IN
    shoulder_offset: float = -4.9 * _IN
    turret_inertia: float = 0.35 * _S5
    turret_mass: float = 2.0
    upper_arm_link: LinkParams = field(
        default_factory=lambda: LinkParams(
            mass=17.4 * _S3,
            com_along=0.070,
            com_axis=-0.030,
            inertia=(0.539 * _S5, 0.524 * _S5, 0.13 * _S5),
        )
    )
    forearm_link: LinkParams = field(
        default_factory=lambda: LinkParams(
            mass=4.8 * _S3,
            com_along=0.060,
            com_axis=0.0,
            inertia=(0.086 * _S5, 0.076 * _S5, 0.0125 * _S5),
        )
    )
    hand_mass: float = 0.10
    motors: tuple[MotorParams, MotorParams, MotorParams] = field(
        default_factory=lambda: (_motor(62.0), _motor(75.0), _motor(50.0))
    )
    wrist_links: tuple[LinkParams, LinkParams, LinkParams] = field(
        default_factory=lambda: (
            LinkParams(
                mass=0.34 * _S3, com_along=-0.010, com_axis=0.005, inertia=(1.8e-3 * _S5, 1.3e-3 * _S5, 1.8e-3 * _S5)
            ),
            LinkParams(
                mass=0.35 * _S3, com_along=0.010, com_axis=0.0, inertia=(0.3e-3 * _S5, 0.4e-3 * _S5, 0.3e-3 * _S5)
            ),
            LinkParams(
                mass=0.09 * _S3, com_along=0.030, com_axis=0.0, inertia=(0.15e-3 * _S5, 0.15e-3 * _S5, 0.04e-3 * _S5)
            ),
        )
    )
    flange: float = 0.040
    wrist_motors: tuple[MotorParams, MotorParams, MotorParams] = field(
        default_factory=lambda: (_motor(76.0), _motor(72.0), _motor(76.0))
    )
    wrist_limits: tuple[tuple[float, float], ...] = (
        (-math.radians(150.0), math.radians(150.0)),
        (-math.radians(120.0), math.radians(120.0)),
        (-math.radians(150.0), math.radians(150.0)),
    )
    coulomb_width: float = DEFAULT_SIGN_WIDTH
    gravity: float = 9.81
    joint_limits: tuple[tuple[float, float], ...] = (
        (-math.radians(150.0), math.radians(150.0)),
        (-math.radians(150.0), math.radians(150.0)),
        (-math.radians(150.0), math.radians(150.0)),
    )

    def __post_init__(self) -> None:
        for name in ("shoulder_height", "upper_arm", "forearm", "turret_inertia", "turret_mass", "hand_mass"):
            _check_finite(name, getattr(self, name), positive=True)
        _check_finite("shoulder_offset", self.shoulder_offset)
        _check_finite("coulomb_width", self.coulomb_width, positive=True)
        _check_finite("flange", self.flange, nonneg=True)
        if len(self.wrist_links) != 3 or len(self.wrist_motors) != 3 or len(self.wrist_limits) != 3:
            raise ValueError("wrist_links, wrist_motors and wrist_limits must each hold 3 entries")
        _check_finite("gravity", self.gravity, nonneg=True)
        if len(self.motors) != 3:
            raise ValueError(f"motors must hold 3 MotorParams, got {len(self.motors)}")
        if len(self.joint_limits) != 3 or any(lo >= hi for lo, hi in self.joint_limits):
            raise ValueError(f"joint_limits must be 3 (lower, upper) pairs, got {self.joint_limits!r}")

    def motors_for(self, dof: int) -> tuple[MotorParams, ...]:
        """The motors of the 3- or 6-DOF arm."""
        return self.motors if dof == 3 else (*self.motors, *self.wrist_motors)

    def limits_for(self, dof: int) -> tuple[tuple[float, float], ...]:
        """The joint limits of the 3- or 6-DOF arm (rad)."""
        return self.joint_limits if dof == 3 else (*self.joint_limits, *self.wrist_limits)

    def replace(self, **changes) -> Puma260Params:
        """A copy with some fields changed (``dataclasses.replace``), validated again."""
        return dataclasses.replace(self, **changes)
