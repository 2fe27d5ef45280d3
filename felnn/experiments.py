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
import time
import warnings
from pathlib import Path

import torch

from felnn import __version__, storage
from felnn.builders import (
    make_feedback,
    make_learning_rule,
    make_model_for,
    make_plant,
    make_trajectory,
)
from felnn.checkpointing import Checkpoints, Interrupts, RunInterrupted, resume_from
from felnn.config import CONFIG_RULES, TABLE2_TAU, ExperimentConfig
from felnn.control import FELController
from felnn.learning import History, run
from felnn.models import BasisInverseDynamics
from felnn.reports import recovery, relative_weight_error, weight_report, weights_markdown
from felnn.storage import RunLock
from felnn.trajectory import Trajectory

#: Version of the layout of ``results.json``: 2 added ``schema``, ``felnn_version`` and
#: the per-repetition ``mse``, ``ms_ff``, ``ms_fb`` and ``ms_total`` of every joint.
RESULTS_SCHEMA = 2

__all__ = [
    "CONFIG_RULES",
    "RESULTS_SCHEMA",
    "TABLE2_TAU",
    "ExperimentConfig",
    "RunInterrupted",
    "evaluate",
    "make_learning_rule",
    "make_model_for",
    "run_experiment",
    "weight_report",
]


def _seed(seed: int) -> None:
    torch.manual_seed(seed)
    random.seed(seed)


def evaluate(model, trajectory: Trajectory, config: ExperimentConfig, payload: float = 0.0) -> History:
    """One repetition of ``trajectory`` on a fresh plant, no learning, traces kept."""
    plant = make_plant(config)
    try:
        if payload:
            plant.attach_payload(payload)
        pd = make_feedback(config, plant)
        ctrl = FELController(model, pd, config.feedback_delay)
        return run(plant, model, pd, trajectory, 1, None, controller=ctrl, keep_traces=(0,))
    finally:
        plant.close()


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
    with RunLock(out), Interrupts() as interrupts:
        return _run_locked(config, out, resume, progress, interrupts)


def _run_locked(config: ExperimentConfig, out: Path, resume: bool, progress: bool, interrupts: Interrupts) -> dict:
    from torch.utils.tensorboard import SummaryWriter

    ckpt_path = out / "checkpoint.pt"
    ck = resume_from(ckpt_path, config) if resume else None
    _seed(config.seed)
    plant = make_plant(config)
    try:
        train = make_trajectory(config.train, config, plant)
        test = make_trajectory(config.test, config, plant) if config.test else None
        model = make_model_for(config, plant)
        optimizer = make_learning_rule(config, model, train)
        pd = make_feedback(config, plant)
        ctrl = FELController(model, pd, config.feedback_delay)
        history = History(train.n_joints)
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


def _train(config, plant, model, optimizer, pd, ctrl, train, history, start, fixed, writer, ckpt_path, progress,
           interrupts) -> History:  # fmt: skip
    """The repetitions from ``start`` on, in one :func:`felnn.run`, with checkpoints;
    returns the history of the good repetitions (its ``stopped`` says why the run ended
    early, if it did)."""
    saver = Checkpoints(config, (model, optimizer, plant, ctrl), fixed, ckpt_path, writer, interrupts, start, history)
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
        # In the tracking group, which TensorBoard lists first (groups sort by name).
        metrics = {
            "tracking/final/rms_error_mrad_joint2": 1e3 * math.sqrt(results["mse_last"][1]),
            "tracking/final/improvement_joint2": results["mse_ratio"][1],
        }
    metrics = {k: v for k, v in metrics.items() if math.isfinite(v)}
    writer.add_hparams(config.hparams(), metrics, run_name=".")
    storage.atomic_write_json(out / "results.json", results)
    if "weights" in results:
        storage.atomic_write_text(out / "weights.md", weights_markdown(results["weights"]))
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
        "schema": RESULTS_SCHEMA,
        "felnn_version": __version__,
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
        res["payload"] = recovery(res["mse_joint2"], config.payload_at)
    if isinstance(model, BasisInverseDynamics):
        truth = plant.true_weights()
        res["weight_rel_error"] = relative_weight_error(model, truth)
        res["weights"] = weight_report(model, truth)
        res["contributions_joint1"] = model.contributions(train.q, train.qd, train.qdd)[0].tolist()
    return res
