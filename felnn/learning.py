"""The learning loop: the plant repeats a desired trajectory while the model learns.

``run`` is plant-agnostic: it drives anything with ``reset``, ``step`` (or the faster
``step_list``), ``measure`` (to continue without a reset) and ``control_dt``. It uses only the desired trajectory, the measured
angles and the feedback voltage.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import torch
from torch import nn

from felnn.control import FELController, PDController
from felnn.models import BasisInverseDynamics
from felnn.optim import FeedbackErrorRule, fel_backward
from felnn.trajectory import Trajectory

__all__ = ["History", "run"]

#: A tracking error beyond this (rad) on any joint counts as divergence.
DIVERGENCE_ERROR = 3.0


@dataclass
class History:
    """Per-repetition learning record.

    Attributes:
        repetitions: Global repetition index of each row.
        mse: Mean square of q_d - q per joint (rad^2), shape (R, n).
        ms_ff: Mean square of V_i (V^2), shape (R, n).
        ms_fb: Mean square of V_f (V^2), shape (R, n).
        ms_total: Mean square of V = V_i + V_f, before saturation (V^2), shape (R, n).
        weights: Snapshots taken at the end of repetitions: repetition -> list of
            parameter tensors (the model's ``parameters()`` order).
        traces: Full time traces of chosen repetitions: repetition -> dict of
            tensors ``t`` (N,), ``q_desired``, ``q``, ``v_ff``, ``v_fb``, ``v`` (N, n).
        stopped: Why the run stopped early (divergence), or None.
    """

    repetitions: list[int] = field(default_factory=list)
    mse: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 3, dtype=torch.float64))
    ms_ff: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 3, dtype=torch.float64))
    ms_fb: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 3, dtype=torch.float64))
    ms_total: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 3, dtype=torch.float64))
    weights: dict[int, list[torch.Tensor]] = field(default_factory=dict)
    traces: dict[int, dict[str, torch.Tensor]] = field(default_factory=dict)
    stopped: str | None = None

    @classmethod
    def for_joints(cls, n: int) -> History:
        """An empty history whose per-joint tensors have shape (0, n)."""
        return cls(**{name: torch.zeros(0, n, dtype=torch.float64) for name in ("mse", "ms_ff", "ms_fb", "ms_total")})

    def __len__(self) -> int:
        return len(self.repetitions)

    def _append(self, rep: int, mse, ms_ff, ms_fb, ms_total) -> None:
        self.repetitions.append(rep)
        for name, row in (("mse", mse), ("ms_ff", ms_ff), ("ms_fb", ms_fb), ("ms_total", ms_total)):
            old = getattr(self, name)
            new = torch.tensor([row], dtype=torch.float64)
            if old.shape[1] != new.shape[1]:
                old = old.reshape(0, new.shape[1])
            setattr(self, name, torch.cat([old, new]))

    def extend(self, other: History) -> History:
        """Append another history (a later chunk of the same run) in place."""
        self.repetitions += other.repetitions
        for name in ("mse", "ms_ff", "ms_fb", "ms_total"):
            mine, theirs = getattr(self, name), getattr(other, name)
            if len(mine) == 0:
                mine = mine.reshape(0, theirs.shape[1])
            setattr(self, name, torch.cat([mine, theirs]))
        self.weights.update(other.weights)
        self.traces.update(other.traces)
        self.stopped = other.stopped
        return self

    def state_dict(self) -> dict:
        """Tensors and plain data only, for ``torch.save`` / ``torch.load(weights_only=True)``."""
        return {
            "repetitions": list(self.repetitions),
            "mse": self.mse,
            "ms_ff": self.ms_ff,
            "ms_fb": self.ms_fb,
            "ms_total": self.ms_total,
            "weights": {int(k): list(v) for k, v in self.weights.items()},
            "traces": {int(k): dict(v) for k, v in self.traces.items()},
            "stopped": self.stopped,
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> History:
        return cls(
            repetitions=list(state["repetitions"]),
            mse=state["mse"],
            ms_ff=state["ms_ff"],
            ms_fb=state["ms_fb"],
            ms_total=state["ms_total"],
            weights={int(k): list(v) for k, v in state["weights"].items()},
            traces={int(k): dict(v) for k, v in state["traces"].items()},
            stopped=state["stopped"],
        )


def _log(writer, rep: int, model, mse, ms_ff, ms_fb, ms_total) -> None:
    n = len(mse)
    for j in range(n):
        writer.add_scalar(f"tracking/mse_joint{j + 1}", mse[j], rep)
        writer.add_scalar(f"voltage/ms_ff_joint{j + 1}", ms_ff[j], rep)
        writer.add_scalar(f"voltage/ms_fb_joint{j + 1}", ms_fb[j], rep)
        writer.add_scalar(f"voltage/ms_total_joint{j + 1}", ms_total[j], rep)
    writer.add_scalar("voltage/ms_ff", sum(ms_ff) / n, rep)
    writer.add_scalar("voltage/ms_fb", sum(ms_fb) / n, rep)
    writer.add_scalar("voltage/ms_total", sum(ms_total) / n, rep)
    if model is None:
        return
    if isinstance(model, BasisInverseDynamics):
        for j, w in enumerate(model.weights):
            for k, v in enumerate(w.tolist()):
                writer.add_scalar(f"weights/joint{j + 1}/{k + 1}", v, rep)
    else:
        for name, p in model.named_parameters():
            writer.add_scalar(f"weights/{name}/norm", p.detach().norm().item(), rep)


def _start(plant, trajectory: Trajectory, controller, reset: bool) -> list[float]:
    """Measured angles at the start of a run: at the trajectory's start, at rest in its
    state with the controller reset, or (``reset=False``) wherever the arm is now."""
    if not reset:
        return plant.measure().tolist()
    q = plant.reset(trajectory.q[0], trajectory.qd[0]).tolist()
    controller.reset(q)
    return q


def _check_run_arguments(model, optimizer, trajectory, repetitions, keep_traces, start_repetition, reset, events,
                         fast, progress) -> None:  # fmt: skip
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
    keep_traces: Iterable[int] = (0, -1),
    snapshot_every: int = 1,
    start_repetition: int = 0,
    reset: bool = True,
    events: dict[int, Callable] | None = None,
    fast: bool = True,
    progress=None,
) -> History:
    """Repeat ``trajectory`` ``repetitions`` times back to back under V = V_i + V_f.

    Args:
        plant: The arm, e.g. :class:`felnn.PumaPlant`.
        model: Inverse-dynamics model evaluated on the desired trajectory, or None.
        feedback: Feedback controller giving V_f (V).
        trajectory: The desired movement, sampled at ``plant.control_dt``.
        repetitions: How many times to repeat it (> 0).
        optimizer: Learning rule fed with V_f as the output error; None: no learning
            (evaluation).
        writer: Optional TensorBoard ``SummaryWriter``; scalars per repetition.
        controller: Reuse a :class:`FELController` (its delay line and PD state); by
            default one is made from ``model`` and ``feedback``.
        keep_traces: Repetitions (relative to this call; negative counts from the end)
            whose full time traces are kept.
        snapshot_every: Keep a weight snapshot every this many repetitions (and the last).
        start_repetition: Global index of this call's first repetition (for resuming).
        reset: Put the plant at the trajectory's start, at rest in the trajectory's
            state, and reset the controller; False continues from the current state.
        events: Global repetition -> ``fn(plant)`` run before that repetition, e.g.
            attaching a payload.
        fast: Use the exact fast path for a basis model with a rule of the FEL family.
        progress: Optional callable ``progress(n)`` called once per repetition.

    Returns:
        A :class:`History`. If the arm diverges (a non-finite angle, or an error above
        ``DIVERGENCE_ERROR`` rad) the run stops at the end of that step and
        ``History.stopped`` says why.
    """
    keep_traces = tuple(keep_traces)  # read twice below: an iterator must not be used up by the check
    _check_run_arguments(model, optimizer, trajectory, repetitions, keep_traces, start_repetition, reset, events,
                         fast, progress)  # fmt: skip
    n = getattr(plant, "dof", trajectory.n_joints)
    if trajectory.n_joints != n:
        raise ValueError(f"trajectory has {trajectory.n_joints} joints, plant has {n}")
    if abs(trajectory.dt - plant.control_dt) > 1e-12:
        raise ValueError(f"trajectory dt={trajectory.dt} differs from plant control_dt={plant.control_dt}")
    if not (isinstance(snapshot_every, int) and snapshot_every >= 1):
        raise ValueError(f"snapshot_every must be an integer >= 1, got {snapshot_every!r}")
    ctrl = controller if controller is not None else FELController(model, feedback)
    fb_dt = getattr(ctrl.feedback, "dt", None)
    if fb_dt is not None and abs(fb_dt - plant.control_dt) > 1e-12 * plant.control_dt:
        raise ValueError(
            f"the feedback controller's dt={fb_dt!r} differs from the plant's control_dt={plant.control_dt!r}"
        )
    fb_joints = getattr(ctrl.feedback, "n_joints", n)
    if fb_joints != n:
        raise ValueError(f"the feedback controller has n_joints={fb_joints!r}, the plant has {n} joints")
    # The measured joint velocity, for a feedback loop that uses it instead of the
    # difference of the measured angles.
    measure_velocity = plant.measure_velocity if ctrl.needs_velocity else None
    events = events or {}
    n_samples = len(trajectory)
    keep = {(r if r >= 0 else repetitions + r) for r in keep_traces}
    qd_list, vd_list = trajectory.q.tolist(), trajectory.qd.tolist()
    step_list = getattr(plant, "step_list", None)

    learning = optimizer is not None and model is not None
    use_fast = (
        fast
        and isinstance(model, BasisInverseDynamics)
        and (optimizer is None or isinstance(optimizer, FeedbackErrorRule))
    )
    if learning and getattr(optimizer, "needs_features", False) and not use_fast:
        raise ValueError(
            f"{type(optimizer).__name__} needs the regressor of a linear-in-weights model "
            f"(BasisInverseDynamics) and fast=True, got {type(model).__name__}"
        )
    if model is not None:
        # The model runs in its own precision: the desired trajectory (float64) is
        # converted here, explicitly, once.
        p0 = next(iter(model.parameters()), None)
        inputs = [x.to(p0.dtype) if p0 is not None else x for x in (trajectory.q, trajectory.qd, trajectory.qdd)]
        if use_fast:
            with torch.no_grad():
                feats = model.features(*inputs)
            rows = [tuple(f[k] for f in feats) for k in range(n_samples)]
            weights = [w.detach() for w in model.weights]
            dot = torch.dot
            update = optimizer.basis_updater(list(model.weights)) if learning else None
        elif not learning:
            # A fixed model is a fixed function of the desired trajectory: evaluate it
            # once, batched.
            with torch.no_grad():
                v_ff_all = model(*inputs).to(torch.float64).tolist()
        else:
            samples = [tuple(x[k] for x in inputs) for k in range(n_samples)]
    params = list(model.parameters()) if model is not None else []

    q = _start(plant, trajectory, ctrl, reset)
    qd_m = measure_velocity().tolist() if measure_velocity is not None else None

    hist = History.for_joints(n)
    inv_n = 1.0 / n_samples
    zeros = [0.0] * n
    for r in range(repetitions):
        rep = start_repetition + r
        if rep in events:
            events[rep](plant)
        se, sff, sfb, stot = [0.0] * n, [0.0] * n, [0.0] * n, [0.0] * n
        tracing = r in keep
        if tracing:
            tr_q, tr_ff, tr_fb, tr_v = [], [], [], []
        for k in range(n_samples):
            qdk = qd_list[k]
            v_fb = ctrl.feedback_voltage(qdk, vd_list[k], q, qd_m)
            if model is None:
                v_ff = zeros
            elif use_fast:
                fk = rows[k]
                v_ff = [dot(f, w).item() for f, w in zip(fk, weights, strict=True)]
                if learning:
                    update(fk, v_fb)
            elif not learning:
                v_ff = v_ff_all[k]
            else:
                v_ff_t = model(*samples[k])
                v_ff = v_ff_t.detach().to(torch.float64).tolist()
                optimizer.zero_grad(set_to_none=True)
                fel_backward(v_ff_t, torch.tensor(v_fb, dtype=v_ff_t.dtype))
                optimizer.step()
            v = [a + b for a, b in zip(v_ff, v_fb, strict=True)]
            for j in range(n):
                e = qdk[j] - q[j]
                se[j] += e * e
                sff[j] += v_ff[j] * v_ff[j]
                sfb[j] += v_fb[j] * v_fb[j]
                stot[j] += v[j] * v[j]
            if tracing:
                tr_q.append(q)
                tr_ff.append(v_ff)
                tr_fb.append(v_fb)
                tr_v.append(v)
            if not all(math.isfinite(x) for x in v):
                hist.stopped = f"non-finite voltage at repetition {rep}, step {k}: {v}"
                break
            q = step_list(v) if step_list is not None else plant.step(torch.tensor(v)).tolist()
            if measure_velocity is not None:
                qd_m = measure_velocity().tolist()
            if not all(
                math.isfinite(a) and abs(a - b) < DIVERGENCE_ERROR
                for a, b in zip(q, qd_list[(k + 1) % n_samples], strict=True)
            ):
                hist.stopped = f"diverged at repetition {rep}, step {k}: q = {q}"
                break
        if hist.stopped is not None:
            break
        if params and not all(torch.isfinite(p).all() for p in params):
            # Not recorded: the history ends with the last repetition whose weights are good.
            hist.stopped = f"non-finite weights after repetition {rep}"
            break
        mse = [x * inv_n for x in se]
        row = (mse, [x * inv_n for x in sff], [x * inv_n for x in sfb], [x * inv_n for x in stot])
        if not all(math.isfinite(x) for part in row for x in part):
            # Finite voltages whose squares overflow (absurd gains): a divergence too.
            hist.stopped = f"non-finite mean squares at repetition {rep}: {row}"
            break
        hist._append(rep, *row)
        if params and ((r + 1) % snapshot_every == 0 or r == repetitions - 1 or r == 0):
            hist.weights[rep] = [p.detach().clone() for p in params]
        if tracing:
            hist.traces[rep] = {
                "t": trajectory.t.clone(),
                "q_desired": trajectory.q.clone(),
                "q": torch.tensor(tr_q, dtype=torch.float64),
                "v_ff": torch.tensor(tr_ff, dtype=torch.float64),
                "v_fb": torch.tensor(tr_fb, dtype=torch.float64),
                "v": torch.tensor(tr_v, dtype=torch.float64),
            }
        if writer is not None:
            _log(writer, rep, model, *row)
        if progress is not None:
            progress(1)
    return hist
