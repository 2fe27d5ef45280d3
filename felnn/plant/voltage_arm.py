"""What every simulated arm of felnn shares: a PyBullet world driven by motor voltage.

:class:`VoltageArm` holds the state handling, measurement, stepping contract and
lifecycle of :class:`felnn.ArmPlant` (and so of :class:`felnn.PumaPlant`, a
configuration of it); a subclass gives its ``dof``, ``limits``, rest pose,
``step_list`` (the physics step) and ``attach_payload``.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "MAX_CONTROL_DT",
    "MAX_JOINT_SPEED",
    "MAX_PAYLOAD",
    "MAX_SUBSTEPS",
    "VoltageArm",
    "physics_substeps",
    "positive_number",
]

#: The largest payload the plant accepts (kg): twice the PUMA 260's rated 1 kg. More
#: is not a load this arm can carry, and is refused rather than simulated.
MAX_PAYLOAD = 2.0

#: At most this many physics steps per control period, and control periods of at most
#: MAX_CONTROL_DT seconds: beyond them a run would take hours per simulated second.
MAX_SUBSTEPS = 1000
MAX_CONTROL_DT = 1.0

#: The largest joint speed a state may have (rad/s): about three times the no-load
#: speed of the fastest joint (12 V over the back-EMF constant, through the gear).
MAX_JOINT_SPEED = 50.0


def positive_number(name: str, value) -> float:
    """``value`` as a float, if it is a finite positive number; else an error naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a number, got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be positive and finite, got {value!r}")
    return float(value)


def physics_substeps(physics_dt: float, control_dt: float) -> int:
    """Physics steps per control period, checked: ``control_dt`` must be a whole
    multiple of ``physics_dt``, with at most :data:`MAX_SUBSTEPS` steps and
    ``control_dt`` at most :data:`MAX_CONTROL_DT` (both positive numbers already).

    Raises:
        ValueError: Naming both values.
    """
    n_sub = round(control_dt / physics_dt)
    if n_sub < 1 or abs(n_sub * physics_dt - control_dt) > 1e-9 * control_dt:
        raise ValueError(f"control_dt={control_dt!r} must be an integer multiple of physics_dt={physics_dt!r}")
    if n_sub > MAX_SUBSTEPS or control_dt > MAX_CONTROL_DT:
        raise ValueError(
            f"control_dt={control_dt!r} / physics_dt={physics_dt!r} gives {n_sub} physics steps per control "
            f"period; at most {MAX_SUBSTEPS}, with control_dt <= {MAX_CONTROL_DT} s"
        )
    return n_sub


def _as_vector(name: str, value, n: int) -> list[float]:
    """Validate a length-n finite vector and return it as Python floats."""
    if isinstance(value, torch.Tensor):
        if value.shape != (n,):
            raise ValueError(f"{name} must have shape ({n},), got {tuple(value.shape)}")
        out = value.tolist()
    else:
        if isinstance(value, (str, bytes)):
            raise ValueError(f"{name} must be a length-{n} vector of numbers, got {value!r}")
        try:
            out = [float(v) for v in value]
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a length-{n} vector of numbers, got {value!r}") from None
        if len(out) != n:
            raise ValueError(f"{name} must have shape ({n},), got length {len(out)}")
    for v in out:
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {out!r}")
    return out


class VoltageArm:
    """The shared part of a voltage-driven simulated arm (see the module docstring).

    A subclass sets ``_sim`` (a :class:`felnn.plant.bullet.BulletSim`), ``physics_dt``,
    ``control_dt``, ``encoder_resolution`` and ``payload``, and provides ``dof``,
    ``limits``, ``step_list`` and ``attach_payload``.
    """

    _states = None
    _steps = 0
    _last_list: tuple[float, ...] = ()

    def _rest_pose(self) -> list[float]:
        return [0.0] * self.dof

    @property
    def rest_pose(self) -> list[float]:
        """The joint angles (rad) :meth:`reset` puts the arm at by default."""
        return self._rest_pose()

    def _joint_label(self, j: int) -> str:
        return f"joint {j + 1}"

    def detach_payload(self) -> None:
        """Remove the payload."""
        self.attach_payload(0.0)

    @property
    def simulator(self):
        """The PyBullet world (:class:`felnn.plant.bullet.BulletSim`) this plant steps: for
        benchmarks and tests that time or query PyBullet itself. Stepping it directly
        bypasses the motor model."""
        return self._sim

    @property
    def time(self) -> float:
        """Simulated time since the last reset (s)."""
        return self._steps * self.physics_dt

    def reset(self, q=None, qd=None) -> torch.Tensor:
        """Put the arm at (q, qd) and the clock at 0; returns the measured angles.

        Args:
            q: Joint angles (rad), shape (dof,). Default: the rest pose (the PUMA's
                zeros, upright; another arm's zeros clipped into its limits).
            qd: Joint velocities (rad/s), shape (dof,). Default: zeros.
        """
        n = self.dof
        qv = self._rest_pose() if q is None else _as_vector("q", q, n)
        qdv = [0.0] * n if qd is None else _as_vector("qd", qd, n)
        self._check_state(qv, qdv)
        self._sim.reset_joints(qv, qdv)
        self._states = None
        self._steps = 0
        self._last_list = [0.0] * n
        return torch.tensor(self._quantize(qv), dtype=torch.float64)

    def _check_state(self, q: list[float], qd: list[float]) -> None:
        # The simulation has no joint stops, so a state past a limit would be simulated
        # as if the arm could go there: refused, as is a speed no motor can reach.
        for j, (a, (lo, hi)) in enumerate(zip(q, self.limits, strict=True)):
            if not lo <= a <= hi:
                raise ValueError(
                    f"q[{j}]={a!r} rad is outside {self._joint_label(j)}'s limits [{lo:.4g}, {hi:.4g}] rad"
                )
        for j, w in enumerate(qd):
            if abs(w) > MAX_JOINT_SPEED:
                raise ValueError(f"qd[{j}]={w!r} rad/s exceeds the maximum joint speed {MAX_JOINT_SPEED} rad/s")

    def _read_states(self):
        # The read that ended the last control period is still current.
        return self._states if self._states is not None else self._sim.get_states()

    def state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The true joint angles (rad) and velocities (rad/s), each float64 of shape (dof,)."""
        states = self._read_states()
        return (
            torch.tensor([s[0] for s in states], dtype=torch.float64),
            torch.tensor([s[1] for s in states], dtype=torch.float64),
        )

    def measure_velocity(self) -> torch.Tensor:
        """The measured joint velocities now (rad/s), shape (dof,): the simulator's own,
        as a tachometer gives them (for ``PDController(velocity="true")``)."""
        return torch.tensor([s[1] for s in self._read_states()], dtype=torch.float64)

    def measure(self) -> torch.Tensor:
        """The measured joint angles now (rad), after encoder quantization, shape (dof,)."""
        return torch.tensor(self._quantize([s[0] for s in self._read_states()]), dtype=torch.float64)

    def _quantize(self, q: list[float]) -> list[float]:
        res = self.encoder_resolution
        return q if res is None else [round(a / res) * res for a in q]

    def get_state(self) -> dict:
        """Everything needed to continue the simulation exactly: plain data only."""
        states = self._read_states()
        return {
            "q": [s[0] for s in states],
            "qd": [s[1] for s in states],
            "steps": self._steps,
            "payload": self.payload,
            "last_voltage": list(self._last_list),
        }

    def set_state(self, state: dict) -> None:
        """Restore :meth:`get_state`'s output."""
        if self.payload != state["payload"]:
            self.attach_payload(state["payload"])
        q = _as_vector("state['q']", state["q"], self.dof)
        qd = _as_vector("state['qd']", state["qd"], self.dof)
        # A saved state may lie past a limit (the arm has no stops): only its speed is checked.
        self._check_state([min(max(a, lo), hi) for a, (lo, hi) in zip(q, self.limits, strict=True)], qd)
        self._sim.reset_joints(q, qd)
        self._states = None
        self._steps = int(state["steps"])
        self._last_list = list(state["last_voltage"])

    def step(self, voltage) -> torch.Tensor:
        """Hold ``voltage`` (V, shape (dof,)) for one control period; return measured angles.

        The voltage saturates at each motor's limit. Physics runs ``control_dt /
        physics_dt`` steps of semi-implicit Euler.
        """
        return torch.tensor(self.step_list(_as_vector("voltage", voltage, self.dof)), dtype=torch.float64)

    @property
    def last_voltage(self) -> torch.Tensor:
        """The saturated voltage applied by the latest step (V), float64 of shape (dof,)."""
        return torch.tensor(self._last_list, dtype=torch.float64)

    def close(self) -> None:
        """Disconnect the physics client."""
        self._sim.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        sim = getattr(self, "_sim", None)
        if sim is not None:
            sim.close()
