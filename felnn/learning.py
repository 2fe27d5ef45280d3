"""The learning loop: the plant repeats a desired trajectory while the model learns.

:func:`run` drives any :class:`felnn.interfaces.Plant` under any
:class:`felnn.interfaces.FeedbackController` for all its repetitions. It uses only the
desired trajectory, the measured angles and the feedback voltage. Whatever a caller
does between repetitions (attach a payload, checkpoint, log, show progress) comes in as
a :class:`RunCallback`; the source of the feedforward (the exact fast path of a basis
model, a fixed model evaluated once, or an autograd model) is chosen once, before the
loop.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import torch
from torch import nn

from felnn.control import FELController, PDController
from felnn.models import BasisInverseDynamics, BatchedMLP
from felnn.optim import FeedbackErrorRule, fel_backward
from felnn.tensorboard import log_repetition, weight_tags
from felnn.trajectory import Trajectory

__all__ = ["History", "RunCallback", "batch_trajectories", "run"]

#: A tracking error beyond this (rad) on any joint counts as divergence.
DIVERGENCE_ERROR = 3.0

_SERIES = ("mse", "ms_ff", "ms_fb", "ms_total")


@dataclass
class History:
    """Per-repetition learning record of an n-joint arm.

    A batched run (a :class:`felnn.BatchedPlant` of B arms) records every arm: the
    per-joint tensors have shape (R, B, n), an arm's rows after it stopped are NaN, and
    ``stopped_arms`` says why each arm that stopped did.

    Attributes:
        n_joints: Number of joints n.
        batch: None, or the number of arms B of a batched run.
        repetitions: Global repetition index of each row.
        mse: Mean square of q_d - q per joint (rad^2), shape (R, n) or (R, B, n).
        ms_ff: Mean square of V_i (V^2), shape (R, n).
        ms_fb: Mean square of V_f (V^2), shape (R, n).
        ms_total: Mean square of V = V_i + V_f, before saturation (V^2), shape (R, n).
        weights: Snapshots taken at the end of repetitions: repetition -> list of
            parameter tensors (the model's ``parameters()`` order).
        traces: Full time traces of chosen repetitions: repetition -> dict of
            tensors ``t`` (N,), ``q_desired``, ``q``, ``v_ff``, ``v_fb``, ``v`` (N, n).
        stopped: Why the run stopped early (divergence; in a batched run, of every
            arm), or None.
        stopped_arms: Batched runs: arm -> why it stopped (diverged or non-finite).
    """

    n_joints: int
    batch: int | None = None
    repetitions: list[int] = field(default_factory=list)
    mse: torch.Tensor | None = None
    ms_ff: torch.Tensor | None = None
    ms_fb: torch.Tensor | None = None
    ms_total: torch.Tensor | None = None
    weights: dict[int, list[torch.Tensor]] = field(default_factory=dict)
    traces: dict[int, dict[str, torch.Tensor]] = field(default_factory=dict)
    stopped: str | None = None
    stopped_arms: dict[int, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.n_joints, bool) or not (isinstance(self.n_joints, int) and self.n_joints > 0):
            raise ValueError(f"n_joints must be a positive integer, got {self.n_joints!r}")
        if self.batch is not None and (
            isinstance(self.batch, bool) or not isinstance(self.batch, int) or self.batch < 1
        ):
            raise ValueError(f"batch must be a positive integer or None, got {self.batch!r}")
        row = (self.n_joints,) if self.batch is None else (self.batch, self.n_joints)
        for name in _SERIES:
            value = getattr(self, name)
            if value is None:
                setattr(self, name, torch.zeros(0, *row, dtype=torch.float64))
            elif value.shape[1:] != row:
                raise ValueError(f"{name} must have shape (R, {', '.join(map(str, row))}), got {tuple(value.shape)}")

    @classmethod
    def for_joints(cls, n: int) -> History:
        """An empty history whose per-joint tensors have shape (0, n): ``History(n)``."""
        return cls(n)

    def __len__(self) -> int:
        return len(self.repetitions)

    def append(self, rep: int, mse, ms_ff, ms_fb, ms_total) -> None:
        """Add the row of repetition ``rep``: four sequences of n mean squares ((B, n)
        tensors in a batched history)."""
        self.repetitions.append(rep)
        for name, row in zip(_SERIES, (mse, ms_ff, ms_fb, ms_total), strict=True):
            row = torch.as_tensor(row, dtype=torch.float64).cpu()
            setattr(self, name, torch.cat([getattr(self, name), row[None]]))

    def extend(self, other: History) -> History:
        """Append another history (a later part of the same run) in place."""
        if other.n_joints != self.n_joints or other.batch != self.batch:
            raise ValueError(
                f"cannot extend a {self.n_joints}-joint history (batch {self.batch}) with a {other.n_joints}-joint "
                f"one (batch {other.batch})"
            )
        self.repetitions += other.repetitions
        for name in _SERIES:
            setattr(self, name, torch.cat([getattr(self, name), getattr(other, name)]))
        self.weights.update(other.weights)
        self.traces.update(other.traces)
        self.stopped = other.stopped
        self.stopped_arms.update(other.stopped_arms)
        return self

    def state_dict(self) -> dict:
        """Tensors and plain data only, for ``torch.save`` / ``torch.load(weights_only=True)``."""
        return {
            "repetitions": list(self.repetitions),
            **{name: getattr(self, name) for name in _SERIES},
            "weights": {int(k): list(v) for k, v in self.weights.items()},
            "traces": {int(k): dict(v) for k, v in self.traces.items()},
            "stopped": self.stopped,
            "batch": self.batch,
            "stopped_arms": {int(k): str(v) for k, v in self.stopped_arms.items()},
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> History:
        return cls(
            n_joints=int(state["mse"].shape[-1]),
            batch=state.get("batch"),
            stopped_arms={int(k): v for k, v in state.get("stopped_arms", {}).items()},
            repetitions=list(state["repetitions"]),
            **{name: state[name] for name in _SERIES},
            weights={int(k): list(v) for k, v in state["weights"].items()},
            traces={int(k): dict(v) for k, v in state["traces"].items()},
            stopped=state["stopped"],
        )


class RunCallback:
    """Hooks that :func:`run` calls between repetitions; override what you need.

    A hook may raise to end the run (``KeyboardInterrupt`` for a requested stop); pass
    ``run(history=...)`` to keep, in that history, every repetition that finished.
    """

    def on_repetition_start(self, repetition: int, plant) -> None:
        """Before repetition ``repetition`` (global index) begins."""

    def on_repetition_end(self, repetition: int, history: History) -> None:
        """After ``repetition`` finished and was recorded in ``history`` (the whole run's,
        earlier parts included when ``run(history=...)`` continues one)."""


class _Events(RunCallback):
    """``events``: global repetition -> fn(plant), run before that repetition."""

    def __init__(self, events: dict[int, Callable]) -> None:
        self.events = events

    def on_repetition_start(self, repetition: int, plant) -> None:
        if repetition in self.events:
            self.events[repetition](plant)


class _Progress(RunCallback):
    def __init__(self, progress: Callable[[int], object]) -> None:
        self.progress = progress

    def on_repetition_end(self, repetition: int, history: History) -> None:
        self.progress(1)


class _TensorBoard(RunCallback):
    def __init__(self, writer, model) -> None:
        self.writer, self.model = writer, model
        basis = getattr(model, "basis", None)
        self.tags = weight_tags(basis.names) if isinstance(model, BasisInverseDynamics) else None

    def on_repetition_end(self, repetition: int, history: History) -> None:
        row = [getattr(history, name)[-1].tolist() for name in _SERIES]
        log_repetition(self.writer, repetition, self.model, *row, tags=self.tags)


def start_measurement(plant, trajectory: Trajectory, controller, reset: bool) -> list[float]:
    """Measured angles at the start of a run: at the trajectory's start, at rest in its
    state with the controller reset, or (``reset=False``) wherever the arm is now."""
    if not reset:
        return plant.measure().tolist()
    q = plant.reset(trajectory.q[0], trajectory.qd[0]).tolist()
    controller.reset(q)
    return q


# ------------------------------------------------------------------ feedforward sources
class _NoFeedforward:
    """Feedback alone: V_i = 0."""

    def __init__(self, n: int) -> None:
        self.zeros = [0.0] * n

    def voltage(self, k: int, v_fb: list[float]) -> list[float]:
        return self.zeros


class _FastBasis:
    """A basis model: its subsystem outputs along the trajectory computed once, V_i a
    dot product per joint, and the rule's kernel applied directly (no autograd)."""

    def __init__(self, model: BasisInverseDynamics, inputs, optimizer) -> None:
        with torch.no_grad():
            feats = model.features(*inputs)
        self.rows = [tuple(f[k] for f in feats) for k in range(inputs[0].shape[0])]
        self.weights = [w.detach() for w in model.weights]  # views: they see every update
        self.update = optimizer.basis_updater(list(model.weights)) if optimizer is not None else None

    def voltage(self, k: int, v_fb: list[float]) -> list[float]:
        fk = self.rows[k]
        v_ff = [torch.dot(f, w).item() for f, w in zip(fk, self.weights, strict=True)]
        if self.update is not None:
            self.update(fk, v_fb)
        return v_ff


class _FixedModel:
    """A model that does not learn is a fixed function of the desired trajectory:
    evaluated once, batched."""

    def __init__(self, model: nn.Module, inputs) -> None:
        with torch.no_grad():
            self.v_ff = model(*inputs).to(torch.float64).tolist()

    def voltage(self, k: int, v_fb: list[float]) -> list[float]:
        return self.v_ff[k]


class _AutogradModel:
    """Any model and optimizer: V_f backpropagated as the output error each sample."""

    def __init__(self, model: nn.Module, inputs, optimizer: torch.optim.Optimizer) -> None:
        self.model, self.optimizer = model, optimizer
        self.samples = [tuple(x[k] for x in inputs) for k in range(inputs[0].shape[0])]

    def voltage(self, k: int, v_fb: list[float]) -> list[float]:
        v_ff_t = self.model(*self.samples[k])
        # Read before the step: an output that shares storage with a parameter would
        # otherwise report the updated value, not the one applied.
        v_ff = v_ff_t.detach().to(torch.float64).tolist()
        self.optimizer.zero_grad(set_to_none=True)
        fel_backward(v_ff_t, torch.tensor(v_fb, dtype=v_ff_t.dtype))
        self.optimizer.step()
        return v_ff


def _feedforward(model, optimizer, trajectory: Trajectory, n: int, fast: bool):
    """The feedforward source for this run, chosen once."""
    if model is None:
        return _NoFeedforward(n)
    learning = optimizer is not None
    use_fast = (
        fast and isinstance(model, BasisInverseDynamics) and (not learning or isinstance(optimizer, FeedbackErrorRule))
    )
    if learning and getattr(optimizer, "needs_features", False) and not use_fast:
        raise ValueError(
            f"{type(optimizer).__name__} needs the regressor of a linear-in-weights model "
            f"(BasisInverseDynamics) and fast=True, got {type(model).__name__}"
        )
    # The model runs in its own precision: the desired trajectory (float64) is
    # converted here, explicitly, once.
    p0 = next(iter(model.parameters()), None)
    inputs = [x.to(p0.dtype) if p0 is not None else x for x in (trajectory.q, trajectory.qd, trajectory.qdd)]
    if use_fast:
        return _FastBasis(model, inputs, optimizer if learning else None)
    if not learning:
        return _FixedModel(model, inputs)
    return _AutogradModel(model, inputs, optimizer)


def _check_run_arguments(model, optimizer, trajectory, repetitions, keep_traces, start_repetition, reset, events,
                         fast, progress, callbacks, history) -> None:  # fmt: skip
    if isinstance(repetitions, bool) or not (isinstance(repetitions, int) and repetitions > 0):
        raise ValueError(f"repetitions must be a positive integer, got {repetitions!r}")
    if model is not None and not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module or None, got {model!r}")
    if optimizer is not None and not isinstance(optimizer, torch.optim.Optimizer):
        raise TypeError(f"optimizer must be a torch.optim.Optimizer or None, got {optimizer!r}")
    if not isinstance(trajectory, Trajectory):
        raise TypeError(f"trajectory must be a felnn.Trajectory, got {type(trajectory).__name__}")
    if isinstance(start_repetition, bool) or not (isinstance(start_repetition, int) and start_repetition >= 0):
        raise ValueError(f"start_repetition must be a non-negative integer, got {start_repetition!r}")
    for name, flag in (("reset", reset), ("fast", fast)):
        if not isinstance(flag, bool):
            raise ValueError(f"{name} must be True or False, got {flag!r}")
    keep = list(keep_traces)
    if any(isinstance(r, bool) or not isinstance(r, int) or not -repetitions <= r < repetitions for r in keep):
        raise ValueError(f"keep_traces must hold repetitions in [-{repetitions}, {repetitions}), got {keep!r}")
    for rep, fn in (events or {}).items():
        if not (isinstance(rep, int) and callable(fn)):
            raise ValueError(f"events must map repetition numbers to callables fn(plant), got {rep!r}: {fn!r}")
    if progress is not None and not callable(progress):
        raise ValueError(f"progress must be a callable or None, got {progress!r}")
    for cb in callbacks:
        if not isinstance(cb, RunCallback):
            raise TypeError(f"callbacks must be RunCallback instances, got {cb!r}")
    if history is not None and not isinstance(history, History):
        raise TypeError(f"history must be a felnn.History or None, got {history!r}")
    if history is not None and history.n_joints != trajectory.n_joints:
        raise ValueError(
            f"history has {history.n_joints} joints, the trajectory {trajectory.n_joints}: it belongs to another run"
        )


def _check_parts(plant, ctrl: FELController, trajectory: Trajectory, n: int, snapshot_every) -> None:
    if trajectory.n_joints != n:
        raise ValueError(f"trajectory has {trajectory.n_joints} joints, plant has {n}")
    if abs(trajectory.dt - plant.control_dt) > 1e-12:
        raise ValueError(f"trajectory dt={trajectory.dt} differs from plant control_dt={plant.control_dt}")
    if not (isinstance(snapshot_every, int) and snapshot_every >= 1):
        raise ValueError(f"snapshot_every must be an integer >= 1, got {snapshot_every!r}")
    fb_dt = getattr(ctrl.feedback, "dt", None)
    if fb_dt is not None and abs(fb_dt - plant.control_dt) > 1e-12 * plant.control_dt:
        raise ValueError(
            f"the feedback controller's dt={fb_dt!r} differs from the plant's control_dt={plant.control_dt!r}"
        )
    fb_joints = getattr(ctrl.feedback, "n_joints", n)
    if fb_joints != n:
        raise ValueError(f"the feedback controller has n_joints={fb_joints!r}, the plant has {n} joints")


@dataclass
class _Repetition:
    """The sums and traces of one repetition, and why it stopped, if it did."""

    sums: tuple[list[float], list[float], list[float], list[float]]
    trace: dict | None
    stopped: str | None = None


class _Loop:
    """The per-sample loop of one repetition, with everything it reads bound once."""

    def __init__(self, plant, ctrl: FELController, source, trajectory: Trajectory, n: int) -> None:
        self.plant, self.ctrl, self.source, self.n = plant, ctrl, source, n
        self.q_des, self.qd_des = trajectory.q.tolist(), trajectory.qd.tolist()
        step_list = getattr(plant, "step_list", None)
        self.step = step_list if step_list is not None else (lambda v: plant.step(torch.tensor(v)).tolist())
        # The measured joint velocity, for a feedback loop that uses it instead of the
        # difference of the measured angles.
        self.measure_velocity = plant.measure_velocity if ctrl.needs_velocity else None

    def repetition(self, rep: int, q: list[float], qd_m, tracing: bool) -> tuple[_Repetition, list[float], object]:
        n, ctrl, source, step, q_des, qd_des = self.n, self.ctrl, self.source, self.step, self.q_des, self.qd_des
        n_samples = len(q_des)
        se, sff, sfb, stot = [0.0] * n, [0.0] * n, [0.0] * n, [0.0] * n
        trace = {"q": [], "v_ff": [], "v_fb": [], "v": []} if tracing else None
        for k in range(n_samples):
            qdk = q_des[k]
            v_fb = ctrl.feedback_voltage(qdk, qd_des[k], q, qd_m)
            v_ff = source.voltage(k, v_fb)
            v = [a + b for a, b in zip(v_ff, v_fb, strict=True)]
            for j in range(n):
                e = qdk[j] - q[j]
                se[j] += e * e
                sff[j] += v_ff[j] * v_ff[j]
                sfb[j] += v_fb[j] * v_fb[j]
                stot[j] += v[j] * v[j]
            if tracing:
                for key, val in (("q", q), ("v_ff", v_ff), ("v_fb", v_fb), ("v", v)):
                    trace[key].append(val)
            if not all(math.isfinite(x) for x in v):
                return (
                    _Repetition((se, sff, sfb, stot), trace, f"non-finite voltage at repetition {rep}, step {k}: {v}"),
                    q,
                    qd_m,
                )
            q = step(v)
            if self.measure_velocity is not None:
                qd_m = self.measure_velocity().tolist()
            if not all(
                math.isfinite(a) and abs(a - b) < DIVERGENCE_ERROR
                for a, b in zip(q, q_des[(k + 1) % n_samples], strict=True)
            ):
                return (
                    _Repetition((se, sff, sfb, stot), trace, f"diverged at repetition {rep}, step {k}: q = {q}"),
                    q,
                    qd_m,
                )
        return _Repetition((se, sff, sfb, stot), trace), q, qd_m


def _trace_tensors(trajectory: Trajectory, trace: dict) -> dict[str, torch.Tensor]:
    return {
        "t": trajectory.t.clone(),
        "q_desired": trajectory.q.clone(),
        **{key: torch.tensor(val, dtype=torch.float64) for key, val in trace.items()},
    }


def _mean_squares(rep: int, done: _Repetition, n_samples: int, params) -> tuple[tuple | None, str | None]:
    """The repetition's row of mean squares, or why it may not be recorded."""
    if done.stopped is not None:
        return None, done.stopped
    if params and not all(torch.isfinite(p).all() for p in params):
        # Not recorded: the history ends with the last repetition whose weights are good.
        return None, f"non-finite weights after repetition {rep}"
    inv_n = 1.0 / n_samples
    row = tuple([x * inv_n for x in part] for part in done.sums)
    if not all(math.isfinite(x) for part in row for x in part):
        # Finite voltages whose squares overflow (absurd gains): a divergence too.
        return None, f"non-finite mean squares at repetition {rep}: {row}"
    return row, None


# ------------------------------------------------------------------ batched runs
class _BatchedNoFeedforward:
    def __init__(self, batch: int, n: int, device) -> None:
        self.zeros = torch.zeros(batch, n, dtype=torch.float64, device=device)

    def voltage(self, k: int, v_fb: torch.Tensor) -> torch.Tensor:
        return self.zeros


class _BatchedFastBasis:
    """B basis models: the subsystem outputs along each distinct trajectory computed
    once, V_i = W_j f_jk per joint for all learners, and the rule's batched kernel.

    ``inputs`` are (N, U, n) for U distinct trajectories and ``index`` (B,) maps each
    arm to its own (None: one trajectory for all)."""

    def __init__(self, model: BasisInverseDynamics, inputs, index, optimizer, device) -> None:
        with torch.no_grad():
            feats = [f.to(device) for f in model.features(*inputs)]  # (N, U, m) per joint
        self.feats, self.index = feats, None if index is None else index.to(device)
        self.weights = [w.detach() for w in model.weights]  # views: they see every update
        self.update = optimizer.batch_updater(list(model.weights)) if optimizer is not None else None

    def voltage(self, k: int, v_fb: torch.Tensor) -> torch.Tensor:
        if self.index is None:
            fk = [f[k, 0] for f in self.feats]
        else:
            fk = [f[k].index_select(0, self.index) for f in self.feats]
        # An elementwise product and a row sum, not a matrix-vector product: each
        # learner's sum is then the same whatever the batch (BLAS blocks by size).
        v_ff = torch.stack([(w * f).sum(-1) for f, w in zip(fk, self.weights, strict=True)], -1).to(torch.float64)
        if self.update is not None:
            self.update(fk, v_fb.to(self.weights[0].dtype))
        return v_ff


class _BatchedFixedVoltages:
    def __init__(self, v_ff: torch.Tensor) -> None:
        self.v_ff = v_ff  # (N, B, n)

    def voltage(self, k: int, v_fb: torch.Tensor) -> torch.Tensor:
        return self.v_ff[k]


class _BatchedFixed:
    def __init__(self, model, inputs, index, device) -> None:
        pick = torch.zeros(model.batch, dtype=torch.long) if index is None else index
        with torch.no_grad():
            # Each arm's own trajectory's subsystems times its weights, as in _BatchedFastBasis.
            v = [(f.index_select(1, pick) * w).sum(-1) for f, w in zip(model.features(*inputs), model.weights,
                                                                         strict=True)]  # fmt: skip
        self.v_ff = torch.stack(v, -1).to(device=device, dtype=torch.float64)  # (N, B, n)

    def voltage(self, k: int, v_fb: torch.Tensor) -> torch.Tensor:
        return self.v_ff[k]


class _BatchedAutograd:
    """B learners of any batched model (e.g. :class:`felnn.models.BatchedMLP`): each
    arm's V_f backpropagated as its learner's output error, every sample."""

    def __init__(self, model, inputs, index, optimizer, device) -> None:
        self.model, self.optimizer = model, optimizer
        self.inputs = [x.to(device) for x in inputs]  # (N, U, n)
        self.index = None if index is None else index.to(device)

    def voltage(self, k: int, v_fb: torch.Tensor) -> torch.Tensor:
        x = [a[k, 0] if self.index is None else a[k].index_select(0, self.index) for a in self.inputs]
        v_ff_t = self.model(*x)  # (B, n)
        v_ff = v_ff_t.detach().to(torch.float64).clone()
        self.optimizer.zero_grad(set_to_none=True)
        fel_backward(v_ff_t, v_fb.to(v_ff_t.dtype))
        self.optimizer.step()
        return v_ff


def _distinct(trajectories: list[Trajectory]):
    """(q, qd, qdd) of the distinct trajectories, each (N, U, n), and the arm -> index
    map (None when all arms share one)."""
    unique, index = {}, []
    for t in trajectories:
        index.append(unique.setdefault(id(t), len(unique)))
    ordered = list({id(t): t for t in trajectories}.values())
    inputs = [torch.stack([getattr(t, a) for t in ordered], 1) for a in ("q", "qd", "qdd")]
    return inputs, (None if len(ordered) == 1 else torch.tensor(index))


def _batched_feedforward(model, optimizer, trajectories: list[Trajectory], batch: int, n: int, device):
    if model is None:
        return _BatchedNoFeedforward(batch, n, device)
    if isinstance(model, BatchedMLP):
        if model.batch != batch:
            raise ValueError(f"a batched plant of {batch} arms needs a batched model of {batch}, got {model.batch}")
        p0 = next(iter(model.parameters()))
        inputs, index = _distinct(trajectories)
        inputs = [x.to(p0.dtype) for x in inputs]
        if optimizer is None:
            with torch.no_grad():
                pick = torch.zeros(batch, dtype=torch.long) if index is None else index
                v = model(*[x.index_select(1, pick) for x in inputs])  # (N, B, n)
            return _BatchedFixedVoltages(v.to(device=device, dtype=torch.float64))
        return _BatchedAutograd(model, inputs, index, optimizer, device)
    if not isinstance(model, BasisInverseDynamics) or model.batch != batch:
        raise ValueError(
            f"a batched plant of {batch} arms needs BasisInverseDynamics(batch={batch}), a BatchedMLP of {batch} (or "
            f"None), got "
            f"{type(model).__name__}"
            + (f" with batch={model.batch}" if isinstance(model, BasisInverseDynamics) else "")
        )
    dtype = model.weights[0].dtype
    if device is not None and model.weights[0].device != torch.device(device):
        raise ValueError(f"the model's weights are on {model.weights[0].device}, the plant on {device}: "
                         f"move the model there (model.to(plant.device))")  # fmt: skip
    inputs, index = _distinct(trajectories)
    inputs = [x.to(dtype) for x in inputs]
    if optimizer is None:
        return _BatchedFixed(model, inputs, index, device)
    if not isinstance(optimizer, FeedbackErrorRule):  # Adam and the like: through autograd
        return _BatchedAutograd(model, inputs, index, optimizer, device)
    return _BatchedFastBasis(model, inputs, index, optimizer, device)


class _BatchedLoop:
    """One repetition of B arms in lockstep; an arm that diverges stops alone (it is put
    back at the desired state, at rest, and gets V = 0 from then on; its rows are NaN),
    the others go on."""

    def __init__(self, plant, ctrl: FELController, source, trajectories: list[Trajectory]) -> None:
        self.plant, self.ctrl, self.source = plant, ctrl, source
        dev = getattr(plant, "device", torch.device("cpu"))
        if len({id(t) for t in trajectories}) == 1:
            self.q_des, self.qd_des = trajectories[0].q.to(dev), trajectories[0].qd.to(dev)  # (N, n)
        else:  # each arm its own: (N, B, n)
            self.q_des = torch.stack([t.q for t in trajectories], 1).to(dev)
            self.qd_des = torch.stack([t.qd for t in trajectories], 1).to(dev)
        self.measure_velocity = plant.measure_velocity if ctrl.needs_velocity else None
        self.alive = torch.ones(plant.batch, dtype=torch.bool, device=dev)
        self.delay = [torch.zeros(plant.batch, plant.dof, dtype=torch.float64, device=dev)
                      for _ in range(ctrl.delay_steps)]  # fmt: skip

    def _stop(self, mask: torch.Tensor, why: str, stopped: dict, k_next: int) -> None:
        for b in mask.nonzero().flatten().tolist():
            stopped[b] = why
        self.alive &= ~mask
        # Held at the next desired state, at rest: a diverged arm never feeds the
        # kernel a non-finite state, and its V is 0 from now on.
        self.plant.reset_arms(mask, self.q_des[k_next], None)

    def repetition(self, rep: int, q: torch.Tensor, qd_m, tracing: bool, stopped: dict):
        source, plant, pd = self.source, self.plant, self.ctrl.feedback
        q_des, qd_des, n_samples = self.q_des, self.qd_des, self.q_des.shape[0]
        zero = torch.zeros_like(q)
        se, sff, sfb, stot = (torch.zeros_like(q) for _ in range(4))
        trace = {"q": [], "v_ff": [], "v_fb": [], "v": []} if tracing else None
        alive_col = self.alive[:, None]
        everyone = bool(self.alive.all())  # while true, no masking is needed
        for k in range(n_samples):
            v_fb = pd.compute(q_des[k], qd_des[k], q, qd_m)
            if self.delay:
                self.delay.append(v_fb)
                v_fb = self.delay.pop(0)
            if not everyone:
                v_fb = torch.where(alive_col, v_fb, zero)
            v_ff = source.voltage(k, v_fb)
            v = v_ff + v_fb
            e = q_des[k] - q
            se.addcmul_(e, e)
            sff.addcmul_(v_ff, v_ff)
            sfb.addcmul_(v_fb, v_fb)
            stot.addcmul_(v, v)
            if tracing:
                for key, val in (("q", q), ("v_ff", v_ff), ("v_fb", v_fb), ("v", v)):
                    trace[key].append(val.cpu())
            if not everyone:
                v = torch.where(alive_col, v, zero)
            k_next = (k + 1) % n_samples
            if not torch.isfinite(v).all():
                bad = ~torch.isfinite(v).all(1)
                self._stop(bad, f"non-finite voltage at repetition {rep}, step {k}", stopped, k_next)
                alive_col, everyone = self.alive[:, None], False
                v = torch.where(alive_col, v, zero)
            q = plant.step(v)
            if self.measure_velocity is not None:
                qd_m = self.measure_velocity()
            # A NaN compares false: non-finite angles count as diverged. Stopped arms
            # are held at the desired state, so one comparison covers the batch.
            within = (q - q_des[k_next]).abs() < DIVERGENCE_ERROR
            if not within.all():
                diverged = self.alive & ~within.all(1)
                self._stop(diverged, f"diverged at repetition {rep}, step {k}", stopped, k_next)
                alive_col, everyone = self.alive[:, None], False
                q = plant.measure()
                if self.measure_velocity is not None:
                    qd_m = self.measure_velocity()
        return (se, sff, sfb, stot), trace, q, qd_m


def _run_batched(plant, model, optimizer, trajectories, repetitions, ctrl, hooks, keep, snapshot_every,
                 start_repetition, reset, history) -> History:  # fmt: skip
    batch, n = plant.batch, plant.dof
    if getattr(ctrl.feedback, "batch", None) != batch:
        raise ValueError(
            f"a batched plant of {batch} arms needs a batched feedback controller of {batch} "
            f"(felnn.BatchedPDController(..., batch={batch})), got {ctrl.feedback!r}"
        )
    trajectory = trajectories[0]
    source = _batched_feedforward(model, optimizer, trajectories, batch, n, getattr(plant, "device", None))
    loop = _BatchedLoop(plant, ctrl, source, trajectories)
    params = list(model.parameters()) if model is not None else []
    hist = history if history is not None else History(n, batch=batch)
    if hist.batch != batch:
        raise ValueError(f"history has batch={hist.batch}, the plant {batch}: it belongs to another run")
    for b in hist.stopped_arms:
        loop.alive[b] = False
    if reset:
        q = plant.reset(torch.stack([t.q[0] for t in trajectories]), torch.stack([t.qd[0] for t in trajectories]))
        ctrl.feedback.reset(q)
    else:
        q = plant.measure()
    qd_m = loop.measure_velocity() if loop.measure_velocity is not None else None
    inv_n = 1.0 / len(trajectory)
    for r in range(repetitions):
        rep = start_repetition + r
        for hook in hooks:
            hook.on_repetition_start(rep, plant)
        sums, trace, q, qd_m = loop.repetition(rep, q, qd_m, r in keep, hist.stopped_arms)
        if params:
            finite = torch.stack([torch.isfinite(p.detach()).reshape(batch, -1).all(1) for p in params]).all(0)
            bad = loop.alive & ~finite.to(loop.alive.device)
            if bad.any():
                loop._stop(bad, f"non-finite weights after repetition {rep}", hist.stopped_arms, 0)
        rows = [x * inv_n for x in sums]
        overflow = loop.alive & ~torch.stack([torch.isfinite(x).all(1) for x in rows]).all(0)
        if overflow.any():
            loop._stop(overflow, f"non-finite mean squares at repetition {rep}", hist.stopped_arms, 0)
        dead = ~loop.alive[:, None]
        hist.append(rep, *(torch.where(dead, math.nan, x) for x in rows))
        if params and ((r + 1) % snapshot_every == 0 or r == repetitions - 1 or r == 0):
            hist.weights[rep] = [p.detach().cpu().clone() for p in params]
        if trace is not None:
            hist.traces[rep] = {"t": trajectory.t.clone(), "q_desired": loop.q_des.cpu().clone(),
                                **{key: torch.stack(val) for key, val in trace.items()}}  # fmt: skip
        for hook in hooks:
            hook.on_repetition_end(rep, hist)
        if not loop.alive.any():
            hist.stopped = f"every arm stopped by repetition {rep}"
            break
    return hist


def batch_trajectories(trajectory, batch: int) -> list[Trajectory]:
    """A batched run's trajectory: one for every arm, or a sequence of ``batch`` (each
    arm its own; the same object may repeat), all of one length, period and size."""
    if isinstance(trajectory, Trajectory):
        return [trajectory] * batch
    if not isinstance(trajectory, (list, tuple)) or len(trajectory) != batch:
        raise ValueError(
            f"trajectory must be a felnn.Trajectory or a sequence of {batch} (one per arm), got "
            f"{type(trajectory).__name__}" + (f" of length {len(trajectory)}" if isinstance(trajectory, (list, tuple))
                                              else "")
        )  # fmt: skip
    first = trajectory[0]
    for b, t in enumerate(trajectory):
        if not isinstance(t, Trajectory):
            raise TypeError(f"trajectory[{b}] must be a felnn.Trajectory, got {type(t).__name__}")
        if t.q.shape != first.q.shape or abs(t.dt - first.dt) > 1e-12:
            raise ValueError(
                f"trajectory[{b}] has {len(t)} samples of {t.n_joints} joints at dt={t.dt}; trajectory[0] "
                f"{len(first)} of {first.n_joints} at dt={first.dt}: a batch's trajectories must match"
            )
    return list(trajectory)


def run(
    plant,
    model: nn.Module | None,
    feedback: PDController,
    trajectory: Trajectory,
    repetitions: int,
    optimizer: torch.optim.Optimizer | None = None,
    writer=None,
    *,
    controller: FELController | None = None,
    keep_traces: Iterable[int] | None = None,
    snapshot_every: int | None = None,
    start_repetition: int = 0,
    reset: bool = True,
    events: dict[int, Callable] | None = None,
    fast: bool = True,
    progress=None,
    callbacks: Sequence[RunCallback] = (),
    history: History | None = None,
) -> History:
    """Repeat ``trajectory`` ``repetitions`` times back to back under V = V_i + V_f.

    Args:
        plant: The arm (:class:`felnn.interfaces.Plant`), e.g. :class:`felnn.PumaPlant`.
        model: Inverse-dynamics model evaluated on the desired trajectory, or None.
        feedback: Feedback controller giving V_f (V)
            (:class:`felnn.interfaces.FeedbackController`).
        trajectory: The desired movement, sampled at ``plant.control_dt``; for a
            batched plant, also a sequence of B of them (one per arm).
        repetitions: How many times to repeat it (> 0).
        optimizer: Learning rule fed with V_f as the output error; None: no learning
            (evaluation).
        writer: Optional TensorBoard ``SummaryWriter``; scalars per repetition
            (:mod:`felnn.tensorboard`).
        controller: Reuse a :class:`FELController` (its delay line and PD state); by
            default one is made from ``model`` and ``feedback``.
        keep_traces: Repetitions (relative to this call; negative counts from the end)
            whose full time traces are kept. Default: the first and last (none for a
            batched plant).
        snapshot_every: Keep a weight snapshot every this many repetitions (and the
            first and last). Default: every repetition (a batched plant: first and
            last only).
        start_repetition: Global index of this call's first repetition (for resuming).
        reset: Put the plant at the trajectory's start, at rest in the trajectory's
            state, and reset the controller; False continues from the current state.
        events: Global repetition -> ``fn(plant)`` run before that repetition, e.g.
            attaching a payload.
        fast: Use the exact fast path for a basis model with a rule of the FEL family.
        progress: Optional callable ``progress(n)`` called once per repetition.
        callbacks: :class:`RunCallback` hooks, called in order after ``events``,
            ``writer`` and ``progress``.
        history: Continue this history (rows are appended to it and it is returned);
            by default a new one.

    A :class:`felnn.BatchedPlant` of B arms runs B learners in lockstep: ``model`` is
    then ``BasisInverseDynamics(batch=B)`` (or None), ``feedback`` a
    :class:`felnn.BatchedPDController` and ``optimizer`` a rule of the FEL family
    stepping all B at once, each learner seeing only its own arm's signals.

    Returns:
        A :class:`History`. If the arm diverges (a non-finite angle, or an error above
        ``DIVERGENCE_ERROR`` rad) the run stops at the end of that step and
        ``History.stopped`` says why. A batched run stops only the arm that diverged
        (``History.stopped_arms``); its per-joint tensors are (R, B, n).
    """
    batched = getattr(plant, "batch", None) is not None
    if not batched:
        for name, part in (("model", model), ("feedback", feedback)):
            if getattr(part, "batch", None) is not None:
                raise ValueError(
                    f"{name} is batched (batch={part.batch}) but the plant is a single arm: use "
                    f"felnn.BatchedPlant(plant, batch={part.batch})"
                )
    trajectories = None
    if batched:
        trajectories = batch_trajectories(trajectory, plant.batch)
        trajectory = trajectories[0]
    if keep_traces is None:
        keep_traces = () if batched else (0, -1)
    if snapshot_every is None:
        snapshot_every = repetitions if batched and isinstance(repetitions, int) and repetitions > 0 else 1
    keep_traces = tuple(keep_traces)  # read twice below: an iterator must not be used up by the check
    _check_run_arguments(model, optimizer, trajectory, repetitions, keep_traces, start_repetition, reset, events,
                         fast, progress, callbacks, history)  # fmt: skip
    n = getattr(plant, "dof", trajectory.n_joints)
    ctrl = controller if controller is not None else FELController(model, feedback)
    _check_parts(plant, ctrl, trajectory, n, snapshot_every)
    if batched and writer is not None:
        raise ValueError("writer: a batched run has no TensorBoard logging; log from its History, or use felnn sweep")
    hooks = [*([_Events(events)] if events else []), *([_TensorBoard(writer, model)] if writer is not None else []),
             *([_Progress(progress)] if progress is not None else []), *callbacks]  # fmt: skip
    keep = {(r if r >= 0 else repetitions + r) for r in keep_traces}
    if batched:
        return _run_batched(plant, model, optimizer, trajectories, repetitions, ctrl, hooks, keep, snapshot_every,
                            start_repetition, reset, history)  # fmt: skip
    loop = _Loop(plant, ctrl, _feedforward(model, optimizer, trajectory, n, fast), trajectory, n)
    params = list(model.parameters()) if model is not None else []
    hist = history if history is not None else History(n)
    q = start_measurement(plant, trajectory, ctrl, reset)
    qd_m = loop.measure_velocity().tolist() if loop.measure_velocity is not None else None
    for r in range(repetitions):
        rep = start_repetition + r
        for hook in hooks:
            hook.on_repetition_start(rep, plant)
        done, q, qd_m = loop.repetition(rep, q, qd_m, r in keep)
        row, hist.stopped = _mean_squares(rep, done, len(trajectory), params)
        if row is None:
            break
        hist.append(rep, *row)
        if params and ((r + 1) % snapshot_every == 0 or r == repetitions - 1 or r == 0):
            hist.weights[rep] = [p.detach().clone() for p in params]
        if done.trace is not None:
            hist.traces[rep] = _trace_tensors(trajectory, done.trace)
        for hook in hooks:
            hook.on_repetition_end(rep, hist)
    return hist
