"""Experiments I-IV of the paper as configurable, resumable runs.

Each run writes to ``<logdir>/<name>/``: TensorBoard events, ``results.json``, the
figures as PNG, and ``checkpoint.pt`` (model and optimizer ``state_dict``, plant and
controller state, history; loadable with ``torch.load(weights_only=True)``).
"""

from __future__ import annotations

import copy
import json
import math
import random
import signal
import threading
import time
import warnings
from pathlib import Path

import torch

from felnn import storage
from felnn.config import CONFIG_RULES, TABLE2_TAU, ConfigMismatchError, ExperimentConfig
from felnn.control import FELController, PDController
from felnn.learning import History, RunCallback, run
from felnn.models import BasisInverseDynamics, make_model
from felnn.optim import make_optimizer
from felnn.storage import CorruptFileError, RunLock
from felnn.trajectory import Trajectory, exciting_pattern, test_pattern, training_pattern

__all__ = [
    "CONFIG_RULES",
    "TABLE2_TAU",
    "ExperimentConfig",
    "RunInterrupted",
    "evaluate",
    "make_learning_rule",
    "run_experiment",
    "weight_report",
]

_TRAJECTORIES = {"training": training_pattern, "test": test_pattern, "exciting": exciting_pattern}


def make_learning_rule(config: ExperimentConfig, model, train: Trajectory) -> torch.optim.Optimizer:
    """The optimizer that ``config.rule`` names, with that rule's options, for ``model``
    trained on ``train``. The normalizing scales come from the desired training
    trajectory only."""
    if config.rule == "adam":
        return torch.optim.Adam(model.parameters(), **config.adam)
    if config.rule == "paper":
        return make_optimizer("paper", model.parameters(), tau=config.tau_for(model), dt=config.control_dt)
    scales = list(model.subsystem_scales(train.q, train.qd, train.qdd))
    options = dict(getattr(config, config.rule))
    if config.rule == "normalized":
        options["dt"] = config.control_dt
    return make_optimizer(config.rule, model.parameters(), scales=scales, **options)


def _seed(seed: int) -> None:
    torch.manual_seed(seed)
    random.seed(seed)


def _make_plant(config: ExperimentConfig):
    # Imported here: only the experiment harness (not the learner) touches the plant.
    from felnn.plant import ROBOTS, ArmPlant, PumaPlant

    if config.robot == "puma":
        return PumaPlant(physics_dt=config.physics_dt, control_dt=config.control_dt)
    if config.robot in ROBOTS:
        return ArmPlant.preset(config.robot, physics_dt=config.physics_dt, control_dt=config.control_dt)
    return ArmPlant(config.robot, physics_dt=config.physics_dt, control_dt=config.control_dt)


def make_model_for(config: ExperimentConfig, plant=None):
    """The (fresh, untrained) model that ``config.model`` names; on another robot than
    the PUMA the basis is ``plant.basis()`` (the arm's regressor, from its kinematics)."""
    n = 3 if plant is None else plant.dof
    if config.model == "mlp":
        return make_model("mlp", hidden=config.mlp_hidden, n_joints=n)
    if config.robot != "puma":
        return make_model("basis", basis=plant.basis())
    return make_model("basis")


def _trajectory(name: str, config: ExperimentConfig, plant) -> Trajectory:
    """A named pattern: the paper's on the PUMA; on another arm, designed for it
    (``"training"`` and ``"exciting"`` are then both :func:`felnn.exciting_pattern`)."""
    if config.robot == "puma":
        return _TRAJECTORIES[name](config.control_dt)
    return test_pattern(plant) if name == "test" else exciting_pattern(plant)


def _feedback(config: ExperimentConfig, plant) -> PDController:
    """The PD loop of ``config``; a gain of ``"auto"`` comes from :meth:`PDController.for_plant`."""
    kp, kd = config.kp, config.kd
    if "auto" in (kp, kd):
        auto = PDController.for_plant(plant, velocity=config.velocity)
        kp = auto.kp if kp == "auto" else kp
        kd = auto.kd if kd == "auto" else kd
    return PDController(kp, kd, config.control_dt, n_joints=plant.dof, velocity=config.velocity)


def evaluate(model, trajectory: Trajectory, config: ExperimentConfig, payload: float = 0.0) -> History:
    """One repetition of ``trajectory`` on a fresh plant, no learning, traces kept."""
    plant = _make_plant(config)
    try:
        if payload:
            plant.attach_payload(payload)
        pd = _feedback(config, plant)
        ctrl = FELController(model, pd, config.feedback_delay)
        return run(plant, model, pd, trajectory, 1, None, controller=ctrl, keep_traces=(0,))
    finally:
        plant.close()


def weight_report(model, true_weights) -> list[dict]:
    """Each learned weight beside the true one (Table 1 order), with relative error."""
    rows = []
    names = model.basis.names
    for j, (w, t) in enumerate(zip(model.weights, true_weights, strict=True)):
        for k, (a, b) in enumerate(zip(w.tolist(), t.tolist(), strict=True)):
            rows.append({
                "joint": j + 1, "k": k + 1, "name": names[j][k], "learned": a, "true": b,
                "rel_error": abs(a - b) / abs(b) if b != 0 else None,
            })  # fmt: skip
    return rows


def _weights_markdown(rows: list[dict]) -> str:
    """The learned weights beside the true ones, as a Markdown table."""
    lines = ["| joint | k | subsystem | learned | true | rel. error |", "|---|---|---|---|---|---|"]
    for r in rows:
        err = "-" if r["rel_error"] is None else f"{r['rel_error']:.3f}"
        lines.append(f"| {r['joint']} | {r['k']} | `{r['name']}` | {r['learned']:.5g} | {r['true']:.5g} | {err} |")
    return "\n".join(lines) + "\n"


def _relative_weight_error(model, true_weights) -> list[float]:
    return [((w.detach() - t).norm() / t.norm()).item() for w, t in zip(model.weights, true_weights, strict=True)]


def _recovery(mse2: list[float], at: int) -> dict:
    """Spike and repetitions to recover after a change before repetition ``at``."""
    if at <= 0 or at >= len(mse2):
        return {}
    before = mse2[at - 1]
    after = mse2[at:]
    recovered = next((i for i, v in enumerate(after) if v <= 1.1 * before), None)
    return {
        "mse_before_payload": before,
        "mse_at_payload": after[0],
        "spike_ratio": after[0] / before,
        "repetitions_to_recover": recovered,
        "recovery_threshold": "joint-2 MSE back within 10% of the repetition before the payload",
    }


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) ended a run.

    Attributes:
        checkpoint: The checkpoint the run resumes from, or None if nothing was written.
        next_repetition: The repetition a resumed run starts with.
    """

    def __init__(self, checkpoint: Path | None, next_repetition: int) -> None:
        super().__init__()
        self.checkpoint = checkpoint
        self.next_repetition = next_repetition


class _Interrupts:
    """SIGINT during a run, made safe.

    The first SIGINT asks the loop to stop at the end of the current repetition; a
    second one stops at once. Neither ever lands inside a checkpoint write
    (:meth:`critical`). Only the main thread can own signals; elsewhere nothing changes.
    """

    def __init__(self) -> None:
        self.requested = 0
        self._critical = 0
        self._installed = False
        self._old = None

    def __enter__(self) -> _Interrupts:
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handle)
            self._installed = True
        return self

    def _handle(self, signum, frame) -> None:
        self.requested += 1
        if self.requested >= 2 and not self._critical:
            raise KeyboardInterrupt

    def begin(self) -> None:
        """Enter a section that no SIGINT may interrupt (a checkpoint write)."""
        self._critical += 1

    def end(self) -> None:
        self._critical -= 1

    def __exit__(self, *exc) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._old)
            self._installed = False


def _snapshot(rep: int, model, optimizer, plant, ctrl, history: History, fixed: dict) -> dict:
    """Everything a checkpoint holds, taken in one step at a repetition boundary.

    The history is part of it, so that the history and the state always belong to the
    same repetition; ``fixed`` carries what does not change (config, test baseline).
    """
    return {
        "next_repetition": rep,
        "model": copy.deepcopy(model.state_dict()),
        "optimizer": copy.deepcopy(optimizer.state_dict()),
        "plant": plant.get_state(),
        "controller": ctrl.state_dict(),
        "rng": torch.get_rng_state(),
        "history": history.state_dict(),
        **fixed,
    }


def _resume(ckpt_path: Path, config: ExperimentConfig) -> dict | None:
    try:
        found = storage.load_checkpoint(ckpt_path)
    except CorruptFileError as e:
        raise CorruptFileError(f"{e}; start over with --no-resume (resume=False in Python)") from e
    if found is None:
        return None
    ck, _ = found
    if not isinstance(ck.get("config"), dict):
        raise CorruptFileError(f"{ckpt_path} holds no config")
    differences = config.differences(ck["config"])
    if differences:
        raise ConfigMismatchError(ckpt_path, differences)
    return ck


def _prepare_out_dir(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise NotADirectoryError(f"cannot create the run folder {out}: a file is in the way") from None


def run_experiment(config: ExperimentConfig, *, resume: bool = True, progress: bool = False) -> dict:
    """Run (or resume) one experiment and write its outputs; returns the results dict.

    The run holds ``<out_dir>/.lock`` while it works (a second run in the same folder
    raises :class:`felnn.storage.RunLockedError`). It checkpoints every
    ``config.checkpoint_every`` repetitions, at the end, on divergence and on Ctrl-C;
    rerunning resumes bitwise exactly. If the arm or the weights diverge, the run
    stops, and the checkpoint and ``results.json`` hold the last good repetition, with
    the reason under ``"stopped"``.

    Args:
        config: The experiment.
        resume: Continue from ``checkpoint.pt`` in the output folder if it exists.
        progress: Show a progress bar.

    Raises:
        RunInterrupted: On Ctrl-C, after the checkpoint is written.
        ConfigMismatchError: The checkpoint was written by another config.
        felnn.storage.CorruptFileError: Every checkpoint in the folder is damaged.
        felnn.storage.RunLockedError: Another process runs in the folder.
    """
    if not isinstance(config, ExperimentConfig):
        raise TypeError(f"config must be an ExperimentConfig, got {type(config).__name__}")
    config = ExperimentConfig.from_dict(config.to_dict())  # validated again: fields may have been set since
    out = config.out_dir
    _prepare_out_dir(out)
    with RunLock(out), _Interrupts() as interrupts:
        return _run_locked(config, out, resume, progress, interrupts)


def _run_locked(config: ExperimentConfig, out: Path, resume: bool, progress: bool, interrupts: _Interrupts) -> dict:
    from torch.utils.tensorboard import SummaryWriter

    ckpt_path = out / "checkpoint.pt"
    ck = _resume(ckpt_path, config) if resume else None
    _seed(config.seed)
    plant = _make_plant(config)
    try:
        train = _trajectory(config.train, config, plant)
        test = _trajectory(config.test, config, plant) if config.test else None
        model = make_model_for(config, plant)
        optimizer = make_learning_rule(config, model, train)
        pd = _feedback(config, plant)
        ctrl = FELController(model, pd, config.feedback_delay)
        history = History.for_joints(train.n_joints)
        start, fixed = 0, {"config": config.to_dict(), "before_test": None}
        if ck is not None:
            model.load_state_dict(ck["model"])
            optimizer.load_state_dict(ck["optimizer"])
            plant.set_state(ck["plant"])
            ctrl.load_state_dict(ck["controller"])
            torch.set_rng_state(ck["rng"])
            history = History.from_state_dict(ck["history"])
            start = ck["next_repetition"]
            fixed["before_test"] = ck.get("before_test")
        if test is not None and fixed["before_test"] is None:
            fixed["before_test"] = evaluate(model, test, config).state_dict()
        # purge_step hides the events an interrupted run logged after its checkpoint, and
        # on a fresh start (--no-resume) those of the earlier run in this folder.
        writer = SummaryWriter(str(out), purge_step=start)
        try:
            if start == 0:
                writer.add_text("config", "```\n" + json.dumps(config.to_dict(), indent=1) + "\n```")
            t0 = time.perf_counter()
            history = _train(config, plant, model, optimizer, pd, ctrl, train, history, start, fixed, writer,
                             ckpt_path, progress, interrupts)  # fmt: skip
            wall = time.perf_counter() - t0
            return _write_outputs(config, out, model, plant, history, fixed, train, test, wall, writer)
        finally:
            writer.close()
    finally:
        plant.close()


class _Checkpoints(RunCallback):
    """Snapshot at every repetition boundary, written every ``checkpoint_every``
    repetitions and at the end; a requested stop (the first Ctrl-C) ends the run at
    the boundary, after the snapshot."""

    def __init__(self, config, parts: tuple, fixed: dict, path: Path, writer, interrupts: _Interrupts, start: int,
                 history: History) -> None:  # fmt: skip
        self.config, self.parts, self.fixed, self.path = config, parts, fixed, path
        self.writer, self.interrupts = writer, interrupts
        self.snapshot = _snapshot(start, *parts, history, fixed)

    def write(self, snapshot: dict) -> None:
        self.interrupts.begin()
        try:
            storage.save_checkpoint(self.path, snapshot)
            self.writer.flush()
        finally:
            self.interrupts.end()

    def on_repetition_end(self, repetition: int, history: History) -> None:
        done = repetition + 1
        self.snapshot = _snapshot(done, *self.parts, history, self.fixed)
        if done % self.config.checkpoint_every == 0 or done == self.config.repetitions:
            self.write(self.snapshot)
        if self.interrupts.requested:
            raise KeyboardInterrupt


def _train(config, plant, model, optimizer, pd, ctrl, train, history, start, fixed, writer, ckpt_path, progress,
           interrupts) -> History:  # fmt: skip
    """The repetitions from ``start`` on, in one :func:`felnn.run`, with checkpoints;
    returns the history of the good repetitions (its ``stopped`` says why the run ended
    early, if it did)."""
    saver = _Checkpoints(config, (model, optimizer, plant, ctrl), fixed, ckpt_path, writer, interrupts, start, history)
    if start >= config.repetitions or history.stopped is not None:
        return history
    keep = {0, config.repetitions - 1}
    events = {}
    if config.payload_at is not None:
        keep |= {config.payload_at - 1, config.payload_at}
        events[config.payload_at] = lambda arm: arm.attach_payload(config.payload_mass)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.repetitions, initial=start, desc=config.name, unit="rep")
    try:
        if interrupts.requested:
            raise KeyboardInterrupt
        run(plant, model, pd, train, config.repetitions - start, optimizer, writer, controller=ctrl,
            start_repetition=start, reset=(start == 0), keep_traces=sorted(r - start for r in keep if r >= start),
            events=events, progress=bar.update if bar else None, callbacks=[saver], history=history)  # fmt: skip
        if history.stopped is not None:
            # Back to the last good state: the checkpoint, results.json and the
            # weights in memory all describe the repetition before the divergence.
            model.load_state_dict(saver.snapshot["model"])
            optimizer.load_state_dict(copy.deepcopy(saver.snapshot["optimizer"]))
            saver.write({**saver.snapshot, "history": history.state_dict()})
    except KeyboardInterrupt:
        # The snapshot is the end of the last finished repetition: a resume goes on
        # from exactly there.
        saver.write(saver.snapshot)
        raise RunInterrupted(ckpt_path, saver.snapshot["next_repetition"]) from None
    finally:
        if bar:
            bar.close()
    return history


def _write_outputs(config, out: Path, model, plant, history, fixed, train, test, wall, writer) -> dict:
    from felnn import figures

    results = _results(config, model, plant, history, fixed, train, test, wall)
    test_traces = results.pop("_test_traces", None)
    # results.json is written once, last: until then the previous one stays whole; a
    # figure that fails to draw is reported in it rather than costing it.
    if config.figures and len(history) > 0:
        try:
            paths = figures.experiment_figures(config, history, results, test_traces)
        except Exception as e:  # a plotting failure is reported, never fatal
            warnings.warn(f"the figures of {out} were not drawn: {type(e).__name__}: {e}", stacklevel=2)
            results["figures_error"] = f"{type(e).__name__}: {e}"
        else:
            for p in paths:
                figures.add_to_writer(writer, p)
            results["figures"] = [p.name for p in paths]
    metrics = {}
    if results["mse_last"]:
        metrics = {"hparam/mse_joint2_last": results["mse_last"][1], "hparam/mse_ratio_joint2": results["mse_ratio"][1]}
    metrics = {k: v for k, v in metrics.items() if math.isfinite(v)}
    hparams = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in config.to_dict().items()}
    writer.add_hparams(hparams, metrics, run_name=".")
    storage.atomic_write_json(out / "results.json", results)
    if "weights" in results:
        storage.atomic_write_text(out / "weights.md", _weights_markdown(results["weights"]))
    return results


def _evaluation(history: History) -> tuple[list | None, str | None]:
    """MSE per joint of a one-repetition evaluation, or None and why it failed."""
    if len(history) == 0:
        return None, history.stopped or "no repetition finished"
    return history.mse[0].tolist(), None


def _results(config, model, plant, history: History, fixed, train, test, wall) -> dict:
    mse, ff, fb = history.mse, history.ms_ff, history.ms_fb
    done = len(history) > 0
    res = {
        "config": config.to_dict(),
        "repetitions_done": len(history),
        "stopped": history.stopped,
        "wall_time_s": wall,
        "mse_first": mse[0].tolist() if done else None,
        "mse_last": mse[-1].tolist() if done else None,
        "mse_ratio": (mse[0] / mse[-1]).tolist() if done else None,
        "ms_ff_first": ff[0].tolist() if done else None,
        "ms_ff_last": ff[-1].tolist() if done else None,
        "ms_fb_first": fb[0].tolist() if done else None,
        "ms_fb_last": fb[-1].tolist() if done else None,
        "ms_total_last": history.ms_total[-1].tolist() if done else None,
        "mse_joint2": mse[:, 1].tolist() if done else [],
        "mse": mse.tolist(),
        "ms_ff": ff.tolist(),
        "ms_fb": fb.tolist(),
        "ms_total": history.ms_total.tolist(),
    }
    if test is not None:
        before = History.from_state_dict(fixed["before_test"])
        after = evaluate(model, test, config, payload=0.0)
        res["test_mse_before"], why_before = _evaluation(before)
        res["test_mse_after"], why_after = _evaluation(after)
        for when, why in (("before", why_before), ("after", why_after)):
            if why is not None:
                res[f"test_stopped_{when}"] = why
                if res["stopped"] is None:
                    res["stopped"] = f"test evaluation {when} learning: {why}"
        if why_before is None and why_after is None:
            res["_test_traces"] = {"before": before.traces[0], "after": after.traces[0]}
    if config.payload_at is not None:
        res["payload"] = _recovery(res["mse_joint2"], config.payload_at)
    if isinstance(model, BasisInverseDynamics):
        truth = plant.true_weights()
        res["weight_rel_error"] = _relative_weight_error(model, truth)
        res["weights"] = weight_report(model, truth)
        res["contributions_joint1"] = model.contributions(train.q, train.qd, train.qdd)[0].tolist()
    return res
