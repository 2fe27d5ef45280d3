"""Desired trajectories: the task, kept apart from the robot and the simulator."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

__all__ = [
    "Trajectory",
    "exciting_pattern",
    "multisine",
    "random_multisine",
    "rms_scaled_amplitudes",
    "seeded_offset",
    "test_pattern",
    "training_pattern",
]


def _check_samples(name: str, x: torch.Tensor, n: int | None = None) -> None:
    if x.ndim != 2:
        raise ValueError(f"{name} must have shape (samples, joints), got {tuple(x.shape)}")
    if n is not None and x.shape[0] != n:
        raise ValueError(f"{name} has {x.shape[0]} samples, expected {n}")
    if not torch.isfinite(x).all():
        bad = (~torch.isfinite(x)).nonzero()[0].tolist()
        raise ValueError(f"{name} must be finite; sample {bad[0]}, joint {bad[1]} is {x[bad[0], bad[1]].item()!r}")


@dataclass(frozen=True)
class Trajectory:
    """A desired joint trajectory sampled at the control period.

    Attributes:
        t: Sample times (s), shape (N,), t[k] = k * dt.
        q: Angles (rad), shape (N, n).
        qd: Velocities (rad/s), shape (N, n).
        qdd: Accelerations (rad/s^2), shape (N, n).
        dt: Sample period (s).
    """

    t: torch.Tensor
    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor
    dt: float

    def __post_init__(self) -> None:
        if isinstance(self.dt, bool) or not isinstance(self.dt, (int, float)):
            raise TypeError(f"dt must be a number (s), got {self.dt!r}")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be positive, got {self.dt!r}")
        if self.t.ndim != 1 or self.t.numel() < 2:
            raise ValueError(f"t must have shape (N,) with N >= 2, got {tuple(self.t.shape)}")
        n = self.t.shape[0]
        _check_samples("q", self.q, n)
        _check_samples("qd", self.qd, n)
        _check_samples("qdd", self.qdd, n)
        if not (self.q.shape == self.qd.shape == self.qdd.shape):
            raise ValueError(
                f"q, qd, qdd must share a shape, got {tuple(self.q.shape)}, {tuple(self.qd.shape)}, {tuple(self.qdd.shape)}"
            )
        if not torch.isfinite(self.t).all():
            raise ValueError("t must be finite")
        steps = self.t.diff()
        if not torch.allclose(steps, torch.full_like(steps, self.dt), rtol=1e-6, atol=1e-9):
            raise ValueError(f"t must be evenly spaced by dt={self.dt!r}")

    @property
    def n_joints(self) -> int:
        return self.q.shape[1]

    def __len__(self) -> int:
        return self.t.shape[0]

    @property
    def duration(self) -> float:
        """Length of one repetition (s): samples times dt."""
        return len(self) * self.dt

    @classmethod
    def from_arrays(cls, q, qd, qdd, dt: float, t=None) -> Trajectory:
        """Build from sampled arrays of shape (N, n) (tensors, arrays or nested lists)."""

        if isinstance(dt, bool) or not isinstance(dt, (int, float)):
            raise TypeError(f"dt must be a number (s), got {dt!r}")

        def as_t(name, x):
            try:
                return torch.as_tensor(x, dtype=torch.float64).clone()
            except (TypeError, ValueError, RuntimeError):
                raise ValueError(f"{name} must be numbers of shape (N, n), got {type(x).__name__}") from None

        q, qd, qdd = as_t("q", q), as_t("qd", qd), as_t("qdd", qdd)
        if t is None:
            t = torch.arange(q.shape[0], dtype=torch.float64) * dt
        return cls(as_t("t", t), q, qd, qdd, float(dt))

    @classmethod
    def from_function(cls, fn: Callable[[torch.Tensor], torch.Tensor], duration: float, dt: float) -> Trajectory:
        """Sample q = fn(t) on t = 0, dt, ..., duration - dt with exact derivatives.

        Args:
            fn: Maps times (N,) to angles (N, n). It must be written in torch so that
                autograd differentiates it; each row may depend only on its own time.
                It may instead return a tuple (q, qd, qdd) of analytic derivatives.
            duration: Length (s); the sample at ``duration`` is the next repetition's first.
            dt: Sample period (s).
        """
        for name, v in (("duration", duration), ("dt", dt)):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise TypeError(f"{name} must be a number (s), got {v!r}")
        if not (math.isfinite(duration) and duration > 0):
            raise ValueError(f"duration must be positive, got {duration!r}")
        if not (math.isfinite(dt) and 0 < dt <= duration):
            raise ValueError(f"dt must be in (0, duration], got {dt!r}")
        n = round(duration / dt)
        if abs(n * dt - duration) > 1e-6 * dt:
            raise ValueError(
                f"duration={duration!r} s must be a whole number of samples dt={dt!r} s "
                f"(nearest: {n * dt!r} or {(n + 1) * dt!r} s)"
            )
        t = (torch.arange(n, dtype=torch.float64) * dt).requires_grad_(True)
        out = fn(t)
        if isinstance(out, tuple):
            q, qd, qdd = (torch.as_tensor(x, dtype=torch.float64).detach() for x in out)
            return cls(t.detach(), q, qd, qdd, float(dt))
        q = out
        if q.ndim != 2 or q.shape[0] != n:
            raise ValueError(f"fn must return shape ({n}, joints), got {tuple(q.shape)}")
        qd_cols, qdd_cols = [], []
        for j in range(q.shape[1]):
            (v,) = torch.autograd.grad(q[:, j].sum(), t, create_graph=True, allow_unused=True)
            if v is None:
                v = torch.zeros_like(t, requires_grad=True)
            (a,) = torch.autograd.grad(v.sum(), t, retain_graph=True, allow_unused=True) if v.requires_grad else (None,)
            qd_cols.append(v.detach())
            qdd_cols.append(torch.zeros_like(t) if a is None else a.detach())
        return cls(t.detach(), q.detach(), torch.stack(qd_cols, 1), torch.stack(qdd_cols, 1), float(dt))

    def check_limits(self, limits: Sequence[tuple[float, float]]) -> None:
        """Raise ``ValueError`` naming the first joint that leaves its (lower, upper) range."""
        if len(limits) != self.n_joints:
            raise ValueError(f"{len(limits)} limits for a {self.n_joints}-joint trajectory")
        for j, (lo, hi) in enumerate(limits):
            qmin, qmax = self.q[:, j].min().item(), self.q[:, j].max().item()
            if qmin < lo or qmax > hi:
                raise ValueError(f"joint {j + 1} spans [{qmin:.3f}, {qmax:.3f}] rad, outside [{lo:.3f}, {hi:.3f}]")

    def perturbed(self, offset: torch.Tensor) -> Trajectory:
        """The trajectory shifted by constant joint offsets (rad), shape (n,)."""
        offset = torch.as_tensor(offset, dtype=torch.float64)
        return Trajectory(self.t, self.q + offset, self.qd, self.qdd, self.dt)


def seeded_offset(seed: int, size: float, n: int) -> torch.Tensor:
    """A constant joint offset (rad), shape (n,), uniform in [-size, size], the same for
    the same seed: how a seed shifts a pattern (``trajectory.perturbed(offset)``) in the
    ablation and in sweeps."""
    gen = torch.Generator().manual_seed(10_000 + seed)
    return (torch.rand(n, generator=gen, dtype=torch.float64) * 2 - 1) * size


def multisine(
    centre: Sequence[float],
    amplitudes: Sequence[Sequence[float]],
    phases: Sequence[Sequence[float]],
    period: float,
    duration: float,
    dt: float,
) -> Trajectory:
    """q_j(t) = centre_j + sum_h a_jh sin(2 pi (h+1) t / period + phi_jh), exact derivatives.

    Periodic in ``period``; if ``duration`` is a multiple of it, a repetition ends where
    the next starts, with position, velocity and acceleration continuous.
    """
    n = len(centre)
    if len(amplitudes) != n or len(phases) != n:
        raise ValueError("centre, amplitudes and phases must have one entry per joint")
    if not (math.isfinite(period) and period > 0):
        raise ValueError(f"period must be positive, got {period!r}")

    def fn(t):
        t = t.detach()
        q, qd, qdd = [], [], []
        for j in range(n):
            qj = torch.full_like(t, float(centre[j]))
            vj, aj = torch.zeros_like(t), torch.zeros_like(t)
            for h, (a, ph) in enumerate(zip(amplitudes[j], phases[j], strict=True)):
                w = 2.0 * math.pi * (h + 1) / period
                qj = qj + a * torch.sin(w * t + ph)
                vj = vj + a * w * torch.cos(w * t + ph)
                aj = aj - a * w * w * torch.sin(w * t + ph)
            q.append(qj)
            qd.append(vj)
            qdd.append(aj)
        return torch.stack(q, 1), torch.stack(qd, 1), torch.stack(qdd, 1)

    return Trajectory.from_function(fn, duration, dt)


def training_pattern(dt: float = 0.01) -> Trajectory:
    """The default 6 s training movement: all three joints, three or four harmonics each.

    Several harmonics per joint keep the Table-1 regressor well conditioned
    (docs/reference.md, section 3b); a pure sinusoid would leave some weights unexcited.
    Joint 2 swings about 0.6 rad from the vertical so that gravity loads it.
    """
    return multisine(
        centre=(0.0, 0.6, 0.9),
        amplitudes=((0.6, 0.3, 0.15), (0.5, 0.25, 0.12, 0.06), (0.5, 0.25, 0.1)),
        phases=((0.0, 1.3, 2.1), (0.4, 2.0, 0.7, 1.9), (1.1, 0.2, 2.8)),
        period=6.0,
        duration=6.0,
        dt=dt,
    )


def test_pattern(dt=0.01) -> Trajectory:
    """The test movement: a different shape, about twice as fast as the training one.

    ``test_pattern()`` (or a dt) is the paper's 3-joint one: a 3 s period shown twice in
    6 s, RMS joint speeds 1.8-1.9 times the training pattern's. ``test_pattern(plant)``
    for any other arm (anything with ``dof``, ``limits``, ``control_dt`` and ``basis``)
    is another :func:`design_pattern` movement with half the period and twice the RMS
    joint speeds of :func:`exciting_pattern` ``(plant)``.
    """
    if _is_plant(dt):
        plant = dt
        if plant.dof == 3 and hasattr(plant, "params"):
            return test_pattern(plant.control_dt)
        return _arm_patterns(plant)[1]
    return multisine(
        centre=(0.3, 0.5, 1.0),
        amplitudes=((0.7, 0.25), (0.5, 0.25, 0.1), (0.5, 0.25)),
        phases=((2.0, 0.5), (1.5, 0.3, 2.5), (0.3, 1.7)),
        period=3.0,
        duration=6.0,
        dt=dt,
    )


def exciting_pattern(dt=0.01, dof: int = 3) -> Trajectory:
    """A persistently exciting movement for identifying the weights.

    ``dof=3``: 6 s, four harmonics per joint with larger swings of joints 2 and 3 than
    :func:`training_pattern`. Found by a random search (``experiments/design_exciting.py``)
    that minimized the condition number of the RMS-normalized Table-1 regressor Gram
    matrix: about 450 / 410 / 80 for joints 1-3, against 5e4 / 1e4 / 120 for the
    training pattern, with peak feedforward under 5 V and speeds about 1 rad/s RMS.

    ``dof=6``: 12 s, five harmonics per joint, from the same search over the 160 merged
    generated subsystems of ``PumaPlant(dof=6).basis()`` (``--dof 6``; see docs/results.md
    for its condition numbers), within the joint limits and 8 V.

    ``exciting_pattern(plant)``: the PUMA's own pattern for a :class:`felnn.PumaPlant`,
    else :func:`design_pattern` ``(plant)`` for any arm.
    """
    if _is_plant(dt):
        plant = dt
        if hasattr(plant, "params") and plant.dof in _EXCITING:
            return exciting_pattern(plant.control_dt, plant.dof)
        return _arm_patterns(plant)[0]
    if dof not in _EXCITING:
        raise ValueError(f"dof must be 3 or 6, got {dof!r}")
    p = _EXCITING[dof]
    return multisine(p["centre"], p["amplitudes"], p["phases"], period=p["period"], duration=p["period"], dt=dt)


def _is_plant(x) -> bool:
    return all(hasattr(x, k) for k in ("dof", "limits", "control_dt", "basis"))


def condition_numbers(basis, trajectory: Trajectory) -> list[float]:
    """Per joint, the condition number of the RMS-normalized regressor Gram matrix of
    ``basis`` over ``trajectory``: how well the movement excites every subsystem."""
    out = []
    for f in basis(trajectory.q, trajectory.qd, trajectory.qdd):
        rms = f.square().mean(0).sqrt()
        z = f / torch.where(rms > 0, rms, torch.ones_like(rms))
        eig = torch.linalg.eigvalsh(z.T @ z / len(z))
        out.append((eig[-1] / eig[0].clamp_min(1e-300)).item())
    return out


#: Design targets of :func:`design_pattern`.
PATTERN_PERIOD = 12.0
PATTERN_HARMONICS = 8
PATTERN_RMS_SPEED = 1.0  # rad/s, at most; and at most this share of the velocity limit:
PATTERN_SPEED_SHARE = 0.2
PATTERN_RANGE_SHARE = 0.8  # of each joint's half range, at most, from its centre
PATTERN_PEAK_SHARE = 0.9  # of the velocity limit, at most, at any instant


def design_pattern(
    plant,
    *,
    seed: int = 0,
    candidates: int = 24,
    period: float = PATTERN_PERIOD,
    rms_speed=None,
    dt: float | None = None,
) -> Trajectory:
    """A persistently exciting multisine for any arm, inside its joint and speed limits.

    Each candidate is a ``period`` s multisine of ``PATTERN_HARMONICS`` harmonics per
    joint with random phases and amplitudes falling as 1/h, centred mid-range, scaled
    to an RMS speed of ``rms_speed`` (default min(PATTERN_RMS_SPEED,
    PATTERN_SPEED_SHARE x the velocity limit) rad/s per joint), and shrunk, if need be,
    to stay within PATTERN_RANGE_SHARE of each joint's half range and below
    PATTERN_PEAK_SHARE of its velocity limit at every instant. The candidate whose
    worst joint has the smallest :func:`condition_numbers` of ``plant.basis()`` wins.
    It reads only the limits and the basis (kinematics), never the dynamics. The
    result lasts ``PATTERN_PERIOD`` s (a shorter period repeats within it).

    Args:
        plant: Anything with ``dof``, ``limits``, ``control_dt`` and ``basis()``
            (``velocity_limits`` too, if it has them).
        seed: Seed of the search (the same seed gives the same movement).
        candidates: How many multisines to try (1: no search, the basis is not used).
        period: Base period (s); PATTERN_PERIOD must be a whole number of periods.
        rms_speed: Target RMS speed per joint (rad/s), or None for the default.
        dt: Sample period (default ``plant.control_dt``).
    """
    if not (isinstance(candidates, int) and candidates > 0):
        raise ValueError(f"candidates must be a positive integer, got {candidates!r}")
    repeats = PATTERN_PERIOD / period if isinstance(period, (int, float)) and period > 0 else 0.0
    if not (repeats >= 1 and abs(repeats - round(repeats)) < 1e-9):
        raise ValueError(f"period must divide {PATTERN_PERIOD} s, got {period!r}")
    n = plant.dof
    dt = plant.control_dt if dt is None else dt
    vel = list(getattr(plant, "velocity_limits", [math.inf] * n))
    lo = [a if math.isfinite(a) else -math.pi for a, _ in plant.limits]
    hi = [b if math.isfinite(b) else math.pi for _, b in plant.limits]
    centre = [(a + b) / 2 for a, b in zip(lo, hi, strict=True)]
    reach = [PATTERN_RANGE_SHARE * (b - a) / 2 for a, b in zip(lo, hi, strict=True)]
    speeds = [min(PATTERN_RMS_SPEED, PATTERN_SPEED_SHARE * v) for v in vel] if rms_speed is None else list(rms_speed)
    if len(speeds) != n or not all(math.isfinite(v) and v > 0 for v in speeds):
        raise ValueError(f"rms_speed must be {n} positive numbers, got {rms_speed!r}")
    gen = torch.Generator().manual_seed(seed)
    basis = plant.basis() if candidates > 1 else None
    best = None
    for _ in range(candidates):
        u = torch.rand(n, 2 * PATTERN_HARMONICS, generator=gen, dtype=torch.float64).tolist()
        amps, phases = [], []
        for j in range(n):
            raw = [(0.5 + u[j][h]) / (h + 1) for h in range(PATTERN_HARMONICS)]
            a = rms_scaled_amplitudes(raw, speeds[j], period)
            shrink = min(1.0, reach[j] / sum(a))
            amps.append([x * shrink for x in a])
            phases.append([2 * math.pi * u[j][PATTERN_HARMONICS + h] for h in range(PATTERN_HARMONICS)])
        traj = multisine(centre, amps, phases, period, PATTERN_PERIOD, dt)
        peak = traj.qd.abs().amax(0).tolist()
        slow = [min(1.0, PATTERN_PEAK_SHARE * v / p) if p > 0 else 1.0 for v, p in zip(vel, peak, strict=True)]
        if min(slow) < 1.0:  # the peak speed, not only the RMS, stays inside the limit
            amps = [[x * k for x in row] for row, k in zip(amps, slow, strict=True)]
            traj = multisine(centre, amps, phases, period, PATTERN_PERIOD, dt)
        score = max(condition_numbers(basis, traj)) if basis is not None else 0.0
        if best is None or score < best[0]:
            best = (score, traj)
    return best[1]


def _arm_patterns(plant) -> tuple[Trajectory, Trajectory]:
    """(exciting, test) of an arm, designed once per arm description."""
    key = (repr(plant.kinematics()) if hasattr(plant, "kinematics") else id(plant), tuple(plant.limits),
           tuple(getattr(plant, "velocity_limits", ())), plant.control_dt, getattr(plant, "coulomb_width", None))  # fmt: skip
    if key not in _DESIGNS:
        exciting = design_pattern(plant)
        # Another movement (seed) at twice the exciting one's speed: half the period,
        # twice the RMS speed of each joint, so the same reach.
        target = 2 * exciting.qd.square().mean(0).sqrt()
        best = None
        for seed in range(101, 201):  # the first shape that fits the reach at full speed
            test = design_pattern(plant, seed=seed, candidates=1, period=PATTERN_PERIOD / 2, rms_speed=target.tolist())
            ratio = (test.qd.square().mean(0).sqrt() / target).min().item()
            if best is None or ratio > best[0]:
                best = (ratio, test)
            if ratio > 0.97:
                break
        _DESIGNS[key] = (exciting, best[1])
    exciting, test = _DESIGNS[key]
    # Copies: a caller that edits its tensors must not change the next caller's pattern.
    return (_copy(exciting), _copy(test))


def _copy(t: Trajectory) -> Trajectory:
    return Trajectory(t.t.clone(), t.q.clone(), t.qd.clone(), t.qdd.clone(), t.dt)


_DESIGNS: dict = {}


def rms_scaled_amplitudes(raw: Sequence[float], rms_speed: float, period: float) -> list[float]:
    """Harmonic amplitudes ``raw`` (harmonic h has frequency h / ``period``) scaled so
    that the joint's RMS speed over a period is ``rms_speed`` (rad/s)."""
    w = [2.0 * math.pi * (h + 1) / period for h in range(len(raw))]
    # RMS of sum a_h w_h cos(...) over a period is sqrt(sum (a_h w_h)^2 / 2).
    rms = math.sqrt(sum((a * wh) ** 2 for a, wh in zip(raw, w, strict=True)) / 2)
    return [a * rms_speed / rms for a in raw]


def random_multisine(
    generator: torch.Generator,
    rms_speed: Sequence[float],
    *,
    centre: Sequence[float] = (0.0, 0.6, 0.9),
    centre_spread: float = 0.2,
    harmonics: int = 3,
    base_period: float = 6.0,
    speed: float = 1.0,
    duration: float = 6.0,
    dt: float = 0.01,
    limits: Sequence[tuple[float, float]] | None = None,
) -> Trajectory:
    """A random smooth periodic movement with given RMS joint speeds, time-scaled.

    The path is a multisine with ``harmonics`` harmonics per joint, random phases and
    amplitudes falling as 1/h, centred at ``centre`` plus a uniform offset of up to
    ``centre_spread`` rad. Amplitudes are scaled so that at ``speed`` = 1 the RMS speed
    of joint j is ``rms_speed[j]`` (rad/s). ``speed`` = k traverses the same path k
    times faster (period ``base_period / k``): velocities scale by k, accelerations by k^2.

    Args:
        generator: Source of randomness (the same generator state gives the same path).
        rms_speed: Target RMS speed per joint at ``speed`` = 1 (rad/s), shape (n,).
        limits: Optional (low, high) joint limits (rad); the path is checked against them.
    """
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be positive, got {speed!r}")
    if not (isinstance(harmonics, int) and harmonics > 0):
        raise ValueError(f"harmonics must be a positive integer, got {harmonics!r}")
    n = len(centre)
    if len(rms_speed) != n:
        raise ValueError(f"rms_speed has {len(rms_speed)} entries for {n} joints")
    if any(not (math.isfinite(v) and v > 0) for v in rms_speed):
        raise ValueError(f"rms_speed must be positive, got {list(rms_speed)!r}")
    u = torch.rand(n, 2 * harmonics + 1, generator=generator, dtype=torch.float64).tolist()
    centres, amps, phases = [], [], []
    for j in range(n):
        raw = [(0.5 + u[j][h]) / (h + 1) for h in range(harmonics)]
        amps.append(rms_scaled_amplitudes(raw, rms_speed[j], base_period))
        phases.append([2.0 * math.pi * u[j][harmonics + h] for h in range(harmonics)])
        centres.append(centre[j] + centre_spread * (2.0 * u[j][-1] - 1.0))
    traj = multisine(centres, amps, phases, base_period / speed, duration, dt)
    if limits is not None:
        traj.check_limits(limits)
    return traj


# Found by ``python experiments/design_exciting.py [--dof 6]``: 400 candidates, seed 1
# (3 DOF); 1000 candidates, seed 1 (6 DOF).
_EXCITING = {
    3: {
        "centre": (0.0, 0.6, 0.9),
        "amplitudes": (
            (0.530, 0.177, 0.189, 0.303),
            (0.760, 0.203, 0.209, 0.068),
            (0.860, 0.282, 0.134, 0.228),
        ),
        "phases": ((3.493, 1.300, 5.410, 5.685), (0.598, 1.753, 3.464, 1.146), (3.353, 2.803, 1.931, 2.207)),
        "period": 6.0,
    },
    6: {
        "centre": (-0.052, 0.51, 0.98, 0.043, 0.379, -0.009),
        "amplitudes": (
            (0.703, 0.381, 0.266, 0.211, 0.215),
            (0.68, 0.489, 0.165, 0.265, 0.177),
            (0.883, 0.292, 0.222, 0.199, 0.235),
            (0.881, 0.435, 0.369, 0.429, 0.252),
            (1.046, 0.546, 0.316, 0.346, 0.296),
            (0.86, 0.77, 0.598, 0.25, 0.357),
        ),
        "phases": (
            (0.645, 2.492, 0.83, 5.36, 0.266),
            (4.26, 3.834, 6.278, 3.144, 1.525),
            (0.543, 1.453, 3.837, 3.444, 3.274),
            (1.523, 1.75, 1.54, 3.197, 3.574),
            (5.47, 4.483, 1.439, 3.115, 5.686),
            (3.835, 0.418, 4.311, 0.104, 1.871),
        ),
        "period": 12.0,
    },
}
