"""Feedback controllers in volts. They see only the desired trajectory and measurements."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

__all__ = ["BatchedPDController", "FELController", "PDController"]

_VELOCITY_SOURCES = ("difference", "true")


#: The largest gain accepted (V/rad, V s/rad): past it the +-10 V motors saturate at
#: micro-radian errors and the mean squares of V_f overflow.
MAX_GAIN = 1e6


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _gains(name: str, value, n: int) -> list[float]:
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    if _is_number(value):
        vals = [float(value)] * n
    elif isinstance(value, (list, tuple)) and all(_is_number(v) for v in value):
        vals = [float(v) for v in value]
    else:
        raise ValueError(f"{name} must be a number or {n} numbers, got {value!r}")
    if len(vals) != n:
        raise ValueError(f"{name} must be a number or {n} numbers, got {value!r}")
    for v in vals:
        if not (math.isfinite(v) and 0.0 <= v <= MAX_GAIN):
            raise ValueError(f"{name} must be finite, non-negative and at most {MAX_GAIN:g}, got {value!r}")
    return vals


def _sampled_radius(j: float, b: float, kp: float, kd: float, dt: float, substeps: int) -> float:
    """Spectral radius of one joint's closed loop J qdd + B qd = C V (per unit C), with
    V held over ``dt`` and integrated by ``substeps`` semi-implicit Euler steps."""
    h = dt / substeps
    phi = torch.eye(2, dtype=torch.float64)
    gam = torch.zeros(2, dtype=torch.float64)
    step = torch.tensor([[1.0, h], [0.0, 1.0]], dtype=torch.float64) @ torch.tensor(
        [[1.0, 0.0], [0.0, 1.0 - h * b / j]], dtype=torch.float64
    )
    push = torch.tensor([[h * h / j], [h / j]], dtype=torch.float64)[:, 0]
    for _ in range(substeps):
        phi, gam = step @ phi, step @ gam + push
    # State (q_k, qd_k, q_{k-1}); V_k = -kp q_k - kd (q_k - q_{k-1}) / dt.
    k = torch.tensor([-kp - kd / dt, 0.0, kd / dt], dtype=torch.float64)
    top = torch.cat([phi, torch.zeros(2, 1, dtype=torch.float64)], 1) + gam[:, None] * k[None, :]
    a = torch.cat([top, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)], 0)
    return torch.linalg.eigvals(a).abs().max().item()


class PDController:
    """Eq. 5: V_f = Kp (q_d - q) + Kd (qd_d - qd), in volts.

    Like the paper, the joint velocity is by default the backward difference of the
    measured angles over the control period; ``velocity="true"`` uses the velocity
    passed in instead (for example the simulator's).

    Args:
        kp: Proportional gain (V/rad), one number or one per joint.
        kd: Derivative gain (V s/rad), one number or one per joint.
        dt: Control period (s), for the backward difference.
        n_joints: Number of joints.
        velocity: ``"difference"`` or ``"true"``.
    """

    def __init__(
        self,
        kp: float | Sequence[float],
        kd: float | Sequence[float],
        dt: float = 0.01,
        n_joints: int = 3,
        velocity: str = "difference",
    ) -> None:
        if velocity not in _VELOCITY_SOURCES:
            raise ValueError(f"velocity must be one of {_VELOCITY_SOURCES}, got {velocity!r}")
        if not (_is_number(dt) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive number (s), got {dt!r}")
        if isinstance(n_joints, bool) or not isinstance(n_joints, int) or n_joints < 1:
            raise ValueError(f"n_joints must be a positive integer, got {n_joints!r}")
        self.kp = _gains("kp", kp, n_joints)
        self.kd = _gains("kd", kd, n_joints)
        self.dt = float(dt)
        self.n_joints = n_joints
        self.velocity = velocity
        self._prev: list[float] | None = None

    def __repr__(self) -> str:
        return f"PDController(kp={self.kp}, kd={self.kd}, dt={self.dt}, velocity={self.velocity!r})"

    @classmethod
    def for_plant(
        cls,
        plant,
        *,
        bandwidth: float = 2.0,
        damping: float = 0.7,
        max_sag: float = 0.05,
        velocity: str = "difference",
        poses: int = 64,
    ) -> PDController:
        """Gains for any plant, designed once from its nominal inertia and motors.

        Each joint is treated as J qdd + B qd = C V with V = kp e + kd de/dt: natural
        frequency 2 pi ``bandwidth`` (Hz) and damping ratio ``damping`` give
        kp = J w^2 / C and kd = (2 zeta w J - B) / C (at least 5 % of 2 zeta w J / C);
        kp is raised where gravity would bend the joint more than ``max_sag`` rad, and
        both are halved until the sampled loop's poles lie within radius 0.95 at
        ``control_dt``.
        J / C is the largest diagonal of (A + M(q)) / C over ``poses`` poses within the
        joint limits, and B / C the viscous term, both read once from
        ``plant.inverse_dynamics`` as an engineer reads a data sheet; the controller then
        sees only measurements. 2 Hz leaves a visible tracking error to learn at the
        paper's 10 ms period; on the PUMA it gives gains close to Exp II's.
        """
        for name, v in (("bandwidth", bandwidth), ("damping", damping)):
            if not (_is_number(v) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        n = plant.dof
        gen = torch.Generator().manual_seed(0)
        lo = torch.tensor([a if math.isfinite(a) else -math.pi for a, _ in plant.limits], dtype=torch.float64)
        hi = torch.tensor([b if math.isfinite(b) else math.pi for _, b in plant.limits], dtype=torch.float64)
        q = lo + (hi - lo) * (0.1 + 0.8 * torch.rand(poses, n, generator=gen, dtype=torch.float64))
        zero = torch.zeros_like(q)
        bias = plant.inverse_dynamics(q, zero, zero)
        j_over_c = torch.zeros(n, dtype=torch.float64)
        b_over_c = torch.zeros(n, dtype=torch.float64)
        for j in range(n):
            e = torch.zeros(n, dtype=torch.float64)
            e[j] = 1.0
            j_over_c[j] = (plant.inverse_dynamics(q, zero, zero + e) - bias)[:, j].max()
            # Odd in qd: Coulomb saturates by 1 and 2 rad/s, Coriolis is even and cancels.
            q0 = q[:1]
            odd = [(plant.inverse_dynamics(q0, s * e[None], zero[:1]) - plant.inverse_dynamics(q0, -s * e[None],
                    zero[:1]))[0, j] / 2 for s in (1.0, 2.0)]  # fmt: skip
            b_over_c[j] = odd[1] - odd[0]
        w = 2 * math.pi * bandwidth
        # Stiff enough that gravity alone bends no joint more than max_sag rad.
        kp = torch.maximum(j_over_c * w * w, bias.abs().amax(0) / max_sag)
        kd = torch.maximum(2 * damping * w * j_over_c - b_over_c, 0.05 * 2 * damping * w * j_over_c)
        sub = max(1, round(plant.control_dt / getattr(plant, "physics_dt", plant.control_dt)))
        for j in range(n):
            # Halve both gains until the sampled loop (zero-order hold over control_dt,
            # semi-implicit Euler substeps, backward-difference velocity) is stable
            # with margin: its poles inside radius 0.95, or, for small gains where the
            # position pole nears 1, strictly inside the unit circle.
            for _ in range(40):
                radius = _sampled_radius(float(j_over_c[j]), float(b_over_c[j]), float(kp[j]), float(kd[j]),
                                         plant.control_dt, sub)  # fmt: skip
                if radius <= 0.95:
                    break
                kp[j], kd[j] = kp[j] / 2, kd[j] / 2
        return cls(kp.tolist(), kd.tolist(), plant.control_dt, n_joints=n, velocity=velocity)

    def reset(self, q_measured=None) -> None:
        """Forget the previous measurement; the first difference then uses ``q_measured``."""
        self._prev = None if q_measured is None else torch.as_tensor(q_measured, dtype=torch.float64).tolist()

    def __call__(
        self,
        q_desired: torch.Tensor,
        qd_desired: torch.Tensor,
        q_measured: torch.Tensor,
        qd_measured: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Feedback voltage (V), float64 of shape (n,); all inputs have shape (n,)."""
        return torch.tensor(
            self.compute(q_desired.tolist(), qd_desired.tolist(), q_measured.tolist(),
                         None if qd_measured is None else qd_measured.tolist()),
            dtype=torch.float64,
        )  # fmt: skip

    def compute(self, q_des: list[float], qd_des: list[float], q_meas: list[float], qd_meas=None) -> list[float]:
        """The same as calling the controller, on Python floats (the fast path of the loop)."""
        n = self.n_joints
        if len(q_meas) != n or len(q_des) != n or len(qd_des) != n:
            raise ValueError(f"PDController expects {n} joints, got {len(q_des)}, {len(qd_des)}, {len(q_meas)}")
        if self.velocity == "true":
            if qd_meas is None:
                raise ValueError('velocity="true" needs qd_measured')
            vel = qd_meas
        else:
            prev = self._prev if self._prev is not None else q_meas
            inv = 1.0 / self.dt
            vel = [(a - b) * inv for a, b in zip(q_meas, prev, strict=True)]
        self._prev = list(q_meas)
        kp, kd = self.kp, self.kd
        return [kp[j] * (q_des[j] - q_meas[j]) + kd[j] * (qd_des[j] - vel[j]) for j in range(n)]

    def state_dict(self) -> dict:
        return {"prev": None if self._prev is None else list(self._prev)}

    def load_state_dict(self, state: dict) -> None:
        self._prev = None if state["prev"] is None else list(state["prev"])


def _batched_gains(name: str, value, batch: int, n: int) -> torch.Tensor:
    """A gain as a (B, n) float64 tensor: one number, n numbers (per joint), or a tensor
    of shape (B, 1) (per arm) or (B, n). A (B,) tensor is refused: with B = n it would
    read as one gain per joint."""
    if _is_number(value) or (isinstance(value, (list, tuple)) and len(value) == n and all(map(_is_number, value))):
        t = torch.tensor(value, dtype=torch.float64).expand(batch, n)
    elif isinstance(value, torch.Tensor) and value.shape in ((n,), (batch, 1), (batch, n)):
        t = value.to(torch.float64).expand(batch, n)
    else:
        shape = tuple(value.shape) if isinstance(value, torch.Tensor) else value
        raise ValueError(
            f"{name} must be a number, {n} numbers (one per joint), or a tensor of shape ({batch}, 1) (one per arm) "
            f"or ({batch}, {n}); got {shape!r}"
        )
    bad = ~(torch.isfinite(t) & (t >= 0) & (t <= MAX_GAIN))
    if bad.any():
        b, j = (int(x) for x in bad.nonzero()[0])
        raise ValueError(
            f"{name} must be finite, non-negative and at most {MAX_GAIN:g}, got {t[b, j].item()!r} "
            f"(arm {b}, joint {j + 1})"
        )
    return t.contiguous()


class BatchedPDController:
    """Eq. 5 for B arms at once: V_f = Kp (q_d - q) + Kd (qd_d - qd), each arm with its
    own gains and its own previous measurement (for :class:`felnn.BatchedPlant`).

    Args:
        kp: Proportional gain (V/rad): a number, one per joint ((n,)), or a tensor of
            shape (B, 1) (one per arm) or (B, n).
        kd: Derivative gain (V s/rad), the same forms.
        dt: Control period (s), for the backward difference.
        n_joints: Number of joints n.
        batch: Number of arms B.
        velocity: ``"difference"`` (of the measured angles) or ``"true"``.
    """

    def __init__(self, kp, kd, dt: float = 0.01, n_joints: int = 3, batch: int = 1, velocity: str = "difference"):
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch must be a positive integer, got batch={batch!r}")
        single = PDController(0.0, 0.0, dt, n_joints, velocity)  # validates dt, n_joints, velocity
        self.dt, self.n_joints, self.velocity, self.batch = single.dt, n_joints, velocity, batch
        self.kp = _batched_gains("kp", kp, batch, n_joints)
        self.kd = _batched_gains("kd", kd, batch, n_joints)
        self._prev: torch.Tensor | None = None

    @classmethod
    def from_controller(cls, pd: PDController, batch: int) -> BatchedPDController:
        """B copies of a :class:`PDController` (same gains on every arm)."""
        return cls(pd.kp, pd.kd, pd.dt, pd.n_joints, batch, pd.velocity)

    def __repr__(self) -> str:
        return f"BatchedPDController(batch={self.batch}, n_joints={self.n_joints}, dt={self.dt}, velocity={self.velocity!r})"

    def reset(self, q_measured=None) -> None:
        """Forget the previous measurements ((B, n) or None)."""
        self._prev = None if q_measured is None else torch.as_tensor(q_measured, dtype=torch.float64).clone()

    def compute(self, q_des: torch.Tensor, qd_des: torch.Tensor, q_meas: torch.Tensor, qd_meas=None) -> torch.Tensor:
        """Feedback voltage (V), (B, n); desired (n,) or (B, n), measured (B, n)."""
        if q_meas.shape != (self.batch, self.n_joints):
            raise ValueError(f"q_measured must have shape ({self.batch}, {self.n_joints}), got {tuple(q_meas.shape)}")
        if self.kp.device != q_meas.device:  # the gains follow the plant's device
            self.kp, self.kd = self.kp.to(q_meas.device), self.kd.to(q_meas.device)
        if self.velocity == "true":
            if qd_meas is None:
                raise ValueError('velocity="true" needs qd_measured')
            vel = qd_meas
        else:
            prev = self._prev if self._prev is not None else q_meas
            vel = (q_meas - prev) * (1.0 / self.dt)
        self._prev = q_meas
        return self.kp * (q_des - q_meas) + self.kd * (qd_des - vel)

    __call__ = compute

    def state_dict(self) -> dict:
        return {"prev": None if self._prev is None else self._prev.clone()}

    def load_state_dict(self, state: dict) -> None:
        self._prev = None if state["prev"] is None else torch.as_tensor(state["prev"], dtype=torch.float64).clone()


class FELController:
    """V = V_i + V_f: the inverse-dynamics model's feedforward on the desired trajectory
    plus the feedback voltage (paper Fig. 4b).

    Args:
        model: Maps (q_d, qd_d, qdd_d) to V_i; ``None`` for feedback alone.
        feedback: The feedback controller, e.g. :class:`PDController`.
        delay_steps: Transport delay of the feedback loop in control periods (the
            transcortical loop, 40-60 ms = 4-6 steps at 10 ms). 0 (off) by default.
            The delayed V_f is both applied and used as the learning signal.
    """

    def __init__(self, model, feedback: PDController, delay_steps: int = 0) -> None:
        if isinstance(delay_steps, bool) or not (isinstance(delay_steps, int) and delay_steps >= 0):
            raise ValueError(f"delay_steps must be a non-negative integer, got {delay_steps!r}")
        if not callable(getattr(feedback, "compute", None)):
            raise TypeError(f"feedback must be a feedback controller such as PDController, got {feedback!r}")
        if model is not None and not callable(model):
            raise TypeError(f"model must be an inverse-dynamics model (callable) or None, got {model!r}")
        self.model = model
        self.feedback = feedback
        self.delay_steps = delay_steps
        self._queue: list[list[float]] = []

    def reset(self, q_measured=None) -> None:
        self.feedback.reset(q_measured)
        self._queue = [[0.0] * self.feedback.n_joints for _ in range(self.delay_steps)]

    def delayed(self, v_fb: list[float]) -> list[float]:
        """Push this period's V_f and return the one that reaches the motor now."""
        if not self.delay_steps:
            return v_fb
        self._queue.append(v_fb)
        return self._queue.pop(0)

    @property
    def needs_velocity(self) -> bool:
        """Whether the feedback uses the measured joint velocity (``velocity="true"``)."""
        return getattr(self.feedback, "velocity", "difference") == "true"

    def feedback_voltage(
        self, q_d: list[float], qd_d: list[float], q_measured: list[float], qd_measured: list[float] | None = None
    ) -> list[float]:
        """V_f that reaches the motor this period (after the delay), on Python floats.

        ``qd_measured`` (rad/s) is needed when the feedback uses the measured velocity.
        """
        return self.delayed(self.feedback.compute(q_d, qd_d, q_measured, qd_measured))

    def state_dict(self) -> dict:
        return {"feedback": self.feedback.state_dict(), "queue": [list(v) for v in self._queue]}

    def load_state_dict(self, state: dict) -> None:
        self.feedback.load_state_dict(state["feedback"])
        self._queue = [list(v) for v in state["queue"]]
