"""Experiments I-IV of the paper as configurable, resumable runs.

Each run writes to ``<logdir>/<name>/``: TensorBoard events, ``results.json``, the
figures as PNG, and ``checkpoint.pt`` (model and optimizer ``state_dict``, plant and
controller state, history; loadable with ``torch.load(weights_only=True)``).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import random
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from felnn.control import FELController, PDController
from felnn.learning import History, run
from felnn.models import BasisInverseDynamics, make_model
from felnn.optim import RULES, make_optimizer
from felnn.trajectory import Trajectory, exciting_pattern, test_pattern, training_pattern

__all__ = ["TABLE2_TAU", "ExperimentConfig", "evaluate", "make_learning_rule", "run_experiment", "weight_report"]

#: Table 2 of the paper: time constants (s) per subsystem, joints 1-3.
TABLE2_TAU = (
    (1000.0,) * 3 + (3000.0,) * 4 + (700.0,) * 4 + (1000.0,) + (2000.0,) * 3 + (700.0,) * 2,
    (1000.0,) * 12 + (700.0,) + (100.0,) * 3,
    (1000.0,) * 2 + (2000.0,) + (1000.0,) * 4 + (700.0,) + (500.0,) * 2,
)

_TRAJECTORIES = {"training": training_pattern, "test": test_pattern, "exciting": exciting_pattern}

#: Learning rules a config can name: the FEL family, plus Adam fed with the same
#: feedback-voltage gradient (a documented variant, not the paper's rule).
CONFIG_RULES = (*RULES, "adam")


@dataclass
class ExperimentConfig:
    """One run. Presets: :meth:`preset` ``("exp1" ... "exp4")``.

    Attributes:
        name: Run name; outputs go to ``<logdir>/<name>``.
        kp: Proportional gain (V/rad).
        kd: Derivative gain (V s/rad).
        tau: Learning time constant (s): a number, ``"table2"``, or per-joint lists.
        repetitions: Repetitions of the 6 s training pattern (300 = 30 minutes).
        payload_at: Repetition before which the payload is attached, or None.
        payload_mass: Payload mass (kg); 0.315 in the paper.
        model: ``"basis"`` or ``"mlp"``.
        mlp_hidden: Hidden width of the MLP.
        mlp_tau: Time constant for the MLP's parameters (s); tau applies to the basis.
        rule: Learning rule: ``"paper"`` (Eq. 2 with ``tau``), ``"normalized"`` (one
            common ``rule_tau`` over RMS-normalized subsystems), ``"nlms"``, ``"rls"``
            (both over normalized subsystems), or ``"adam"`` (Adam on the feedback-voltage
            gradient). The scales are the RMS sizes over the desired training trajectory.
        rule_tau: Common time constant (s) of the ``"normalized"`` rule.
        nlms_mu: NLMS step size per control period.
        nlms_eps: NLMS regularizer (units of ||f / s||^2).
        rls_forgetting: RLS forgetting factor per control period.
        rls_delta: RLS initial covariance (V^2 per scaled weight^2).
        rls_regularized: RLS forgets towards its prior (bounded covariance) or plainly.
        adam_lr: Adam learning rate.
        seed: Seed for torch and random (MLP initialization).
        logdir: Root of the outputs.
        train: Training trajectory name (``"training"`` or ``"test"``).
        test: Test trajectory name, evaluated before and after learning; None skips it.
        checkpoint_every: Repetitions between checkpoints.
        physics_dt: Physics step (s).
        control_dt: Control period (s).
        feedback_delay: Feedback delay in control periods.
        velocity: PD velocity source, ``"difference"`` or ``"true"``.
        figures: Write the PNG figures.
    """

    name: str = "exp1"
    kp: float = 60.0
    kd: float = 1.2
    tau: float | str | list = 1000.0
    repetitions: int = 300
    payload_at: int | None = None
    payload_mass: float = 0.315
    model: str = "basis"
    mlp_hidden: int = 64
    mlp_tau: float = 10.0
    rule: str = "paper"
    rule_tau: float = 3.0
    nlms_mu: float = 0.03
    nlms_eps: float = 1.0
    rls_forgetting: float = 0.9995
    rls_delta: float = 0.03
    rls_regularized: bool = True
    adam_lr: float = 1e-3
    seed: int = 0
    logdir: str = "runs"
    train: str = "training"
    test: str | None = "test"
    checkpoint_every: int = 50
    physics_dt: float = 1e-3
    control_dt: float = 1e-2
    feedback_delay: int = 0
    velocity: str = "difference"
    figures: bool = True

    def __post_init__(self) -> None:
        for name in ("kp", "kd"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {v!r}")
        if not (isinstance(self.repetitions, int) and self.repetitions > 0):
            raise ValueError(f"repetitions must be a positive integer, got {self.repetitions!r}")
        if self.model not in ("basis", "mlp"):
            raise ValueError(f"model must be 'basis' or 'mlp', got {self.model!r}")
        if isinstance(self.tau, str):
            if self.tau != "table2":
                raise ValueError(f"tau must be a number, 'table2' or per-joint lists, got {self.tau!r}")
        elif isinstance(self.tau, (int, float)):
            if not (math.isfinite(self.tau) and self.tau > 0):
                raise ValueError(f"tau must be positive, got {self.tau!r}")
        else:
            for j, row in enumerate(self.tau):
                if any(not (math.isfinite(float(t)) and float(t) > 0) for t in row):
                    raise ValueError(f"tau for joint {j + 1} must be positive, got {list(row)!r}")
        for name in ("mlp_tau", "rule_tau", "nlms_mu", "rls_delta", "adam_lr"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if self.rule not in CONFIG_RULES:
            raise ValueError(f"rule must be one of {list(CONFIG_RULES)}, got {self.rule!r}")
        if self.rule in ("nlms", "rls", "normalized") and self.model != "basis":
            raise ValueError(f"rule {self.rule!r} needs the basis model (linear in its weights), got {self.model!r}")
        if not (isinstance(self.rls_forgetting, (int, float)) and 0 < self.rls_forgetting <= 1):
            raise ValueError(f"rls_forgetting must be in (0, 1], got {self.rls_forgetting!r}")
        if not (isinstance(self.nlms_eps, (int, float)) and self.nlms_eps >= 0):
            raise ValueError(f"nlms_eps must be non-negative, got {self.nlms_eps!r}")
        if not isinstance(self.rls_regularized, bool):
            raise ValueError(f"rls_regularized must be true or false, got {self.rls_regularized!r}")
        if self.payload_at is not None and not (0 <= self.payload_at):
            raise ValueError(f"payload_at must be a non-negative repetition index, got {self.payload_at!r}")
        if not (self.payload_mass >= 0 and math.isfinite(self.payload_mass)):
            raise ValueError(f"payload_mass must be non-negative, got {self.payload_mass!r}")
        for name in ("train", "test"):
            v = getattr(self, name)
            if v is not None and v not in _TRAJECTORIES:
                raise ValueError(f"{name} trajectory must be one of {sorted(_TRAJECTORIES)}, got {v!r}")
        if not (isinstance(self.checkpoint_every, int) and self.checkpoint_every > 0):
            raise ValueError(f"checkpoint_every must be a positive integer, got {self.checkpoint_every!r}")

    @classmethod
    def preset(cls, preset: str, /, **overrides) -> ExperimentConfig:
        """The paper's experiments (REFERENCE section 1), with optional overrides
        (including ``name``, the run's output folder)."""
        presets = {
            "exp1": {"name": "exp1", "kp": 60.0, "kd": 1.2, "tau": 1000.0},
            "exp2": {"name": "exp2", "kp": 60.0, "kd": 1.2, "tau": "table2"},
            "exp3": {"name": "exp3", "kp": 20.0, "kd": 0.4, "tau": "table2"},
            "exp4": {"name": "exp4", "kp": 60.0, "kd": 1.2, "tau": "table2", "payload_at": 150},
        }
        if preset not in presets:
            raise ValueError(f"unknown preset {preset!r}; choose from {sorted(presets)}")
        return cls.from_dict({**presets[preset], **overrides})

    @classmethod
    def from_dict(cls, values: dict) -> ExperimentConfig:
        """Build from a dict; an unknown key is a ``ValueError`` naming it."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown config key(s) {unknown}; known keys are {sorted(known)}")
        return cls(**values)

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def out_dir(self) -> Path:
        return Path(self.logdir) / self.name

    def tau_for(self, model) -> float | list[torch.Tensor]:
        """The optimizer's tau argument for this model."""
        if not isinstance(model, BasisInverseDynamics):
            return float(self.mlp_tau)
        if isinstance(self.tau, (int, float)):
            return float(self.tau)
        rows = TABLE2_TAU if self.tau == "table2" else self.tau
        if [len(r) for r in rows] != list(model.sizes):
            raise ValueError(f"tau has {[len(r) for r in rows]} entries per joint, model has {list(model.sizes)}")
        return [torch.tensor([float(t) for t in r], dtype=torch.float64) for r in rows]


def make_learning_rule(config: ExperimentConfig, model, train: Trajectory) -> torch.optim.Optimizer:
    """The optimizer that ``config.rule`` names, for ``model`` trained on ``train``.

    The normalizing scales come from the desired training trajectory only.
    """
    dt = config.control_dt
    if config.rule == "adam":
        return torch.optim.Adam(model.parameters(), lr=config.adam_lr)
    if config.rule == "paper":
        return make_optimizer("paper", model.parameters(), tau=config.tau_for(model), dt=dt)
    scales = list(model.subsystem_scales(train.q, train.qd, train.qdd))
    kwargs = {
        "normalized": {"tau": config.rule_tau},
        "nlms": {"mu": config.nlms_mu, "eps": config.nlms_eps},
        "rls": {"forgetting": config.rls_forgetting, "delta": config.rls_delta, "regularized": config.rls_regularized},
    }[config.rule]
    return make_optimizer(config.rule, model.parameters(), dt=dt, scales=scales, **kwargs)


def _seed(seed: int) -> None:
    torch.manual_seed(seed)
    random.seed(seed)


def _make_plant(config: ExperimentConfig):
    # Imported here: only the experiment harness (not the learner) touches the plant.
    from felnn.plant import PumaPlant

    return PumaPlant(physics_dt=config.physics_dt, control_dt=config.control_dt)


def make_model_for(config: ExperimentConfig):
    """The (fresh, untrained) model that ``config.model`` names."""
    if config.model == "mlp":
        return make_model("mlp", hidden=config.mlp_hidden)
    return make_model("basis")


def evaluate(model, trajectory: Trajectory, config: ExperimentConfig, payload: float = 0.0) -> History:
    """One repetition of ``trajectory`` on a fresh plant, no learning, traces kept."""
    plant = _make_plant(config)
    try:
        if payload:
            plant.attach_payload(payload)
        pd = PDController(config.kp, config.kd, config.control_dt, velocity=config.velocity)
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


def _checkpoint(path: Path, snapshot: dict, history: History, extra: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({**snapshot, "history": history.state_dict(), **extra}, tmp)
    tmp.replace(path)


def _snapshot(rep, model, optimizer, plant, ctrl) -> dict:
    return {
        "next_repetition": rep,
        "model": copy.deepcopy(model.state_dict()),
        "optimizer": copy.deepcopy(optimizer.state_dict()),
        "plant": plant.get_state(),
        "controller": ctrl.state_dict(),
        "rng": torch.get_rng_state(),
    }


def run_experiment(config: ExperimentConfig, *, resume: bool = True, progress: bool = False) -> dict:
    """Run (or resume) one experiment and write its outputs; returns the results dict.

    Args:
        config: The experiment.
        resume: Continue from ``checkpoint.pt`` in the output folder if it exists.
        progress: Show a progress bar.
    """
    from torch.utils.tensorboard import SummaryWriter

    from felnn import figures

    out = config.out_dir
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    _seed(config.seed)
    train = _TRAJECTORIES[config.train](config.control_dt)
    test = _TRAJECTORIES[config.test](config.control_dt) if config.test else None
    plant = _make_plant(config)
    model = make_model_for(config)
    optimizer = make_learning_rule(config, model, train)
    pd = PDController(config.kp, config.kd, config.control_dt, velocity=config.velocity)
    ctrl = FELController(model, pd, config.feedback_delay)
    history = History.for_joints(train.n_joints)
    start, extra = 0, {}
    if resume and ckpt_path.exists():
        ck = torch.load(ckpt_path, weights_only=True)
        if ck.get("config") != config.to_dict():
            raise ValueError(f"{ckpt_path} was written by a different config; remove it or use resume=False")
        model.load_state_dict(ck["model"])
        optimizer.load_state_dict(ck["optimizer"])
        plant.set_state(ck["plant"])
        ctrl.load_state_dict(ck["controller"])
        torch.set_rng_state(ck["rng"])
        history = History.from_state_dict(ck["history"])
        start = ck["next_repetition"]
        extra = {"before_test": ck.get("before_test")}
    if test is not None and extra.get("before_test") is None:
        extra["before_test"] = evaluate(model, test, config).state_dict()

    # purge_step drops events logged after the checkpoint by an interrupted run.
    writer = SummaryWriter(str(out), purge_step=start if start > 0 else None)
    if start == 0:
        writer.add_text("config", "```\n" + json.dumps(config.to_dict(), indent=1) + "\n```")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.repetitions, initial=start, desc=config.name, unit="rep")
    t0 = time.perf_counter()
    keep = {0, config.repetitions - 1}
    if config.payload_at is not None:
        keep |= {config.payload_at - 1, config.payload_at}
    interrupted = False
    snapshot = _snapshot(start, model, optimizer, plant, ctrl)
    rep = start
    try:
        while rep < config.repetitions:
            if config.payload_at is not None and rep == config.payload_at:
                plant.attach_payload(config.payload_mass)
            chunk = run(
                plant, model, pd, train, 1, optimizer, writer,
                controller=ctrl, start_repetition=rep, reset=(rep == 0),
                keep_traces=(0,) if rep in keep else (), progress=bar.update if bar else None,
            )  # fmt: skip
            history.extend(chunk)
            rep += 1
            if chunk.stopped is not None:
                # Keep the last good state (the start of the diverging repetition).
                _checkpoint(ckpt_path, snapshot, history, {"config": config.to_dict(), **extra})
                break
            snapshot = _snapshot(rep, model, optimizer, plant, ctrl)
            if rep % config.checkpoint_every == 0 or rep == config.repetitions:
                _checkpoint(ckpt_path, snapshot, history, {"config": config.to_dict(), **extra})
                writer.flush()
    except KeyboardInterrupt:
        interrupted = True
        # The snapshot is from the start of the interrupted repetition, so a resume
        # repeats exactly that repetition.
        _checkpoint(ckpt_path, snapshot, history, {"config": config.to_dict(), **extra})
        writer.flush()
        writer.close()
        if bar:
            bar.close()
        raise
    finally:
        if bar and not interrupted:
            bar.close()
    wall = time.perf_counter() - t0

    results = _results(config, model, plant, history, extra, train, test, wall)
    test_traces = results.pop("_test_traces", None)
    if config.figures and len(history) > 0:
        paths = figures.experiment_figures(config, history, results, test_traces)
        for p in paths:
            figures.add_to_writer(writer, p)
        results["figures"] = [p.name for p in paths]
    nan = float("nan")
    metrics = {
        "hparam/mse_joint2_last": results["mse_last"][1] if results["mse_last"] else nan,
        "hparam/mse_ratio_joint2": results["mse_ratio"][1] if results["mse_ratio"] else nan,
    }
    hparams = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in config.to_dict().items()}
    writer.add_hparams(hparams, metrics, run_name=".")
    writer.close()
    (out / "results.json").write_text(json.dumps(results, indent=1))
    if "weights" in results:
        (out / "weights.md").write_text(_weights_markdown(results["weights"]))
    plant.close()
    return results


def _results(config, model, plant, history: History, extra, train, test, wall) -> dict:
    mse, ff, fb = history.mse, history.ms_ff, history.ms_fb
    if len(history) == 0:  # diverged in the first repetition: nothing to summarize
        return {
            "config": config.to_dict(), "repetitions_done": 0, "stopped": history.stopped, "wall_time_s": wall,
            "mse_joint2": [], "mse_first": None, "mse_last": None, "mse_ratio": None,
        }  # fmt: skip
    res = {
        "config": config.to_dict(),
        "repetitions_done": len(history),
        "stopped": history.stopped,
        "wall_time_s": wall,
        "mse_first": mse[0].tolist(),
        "mse_last": mse[-1].tolist(),
        "mse_ratio": (mse[0] / mse[-1]).tolist(),
        "ms_ff_first": ff[0].tolist(),
        "ms_ff_last": ff[-1].tolist(),
        "ms_fb_first": fb[0].tolist(),
        "ms_fb_last": fb[-1].tolist(),
        "ms_total_last": history.ms_total[-1].tolist(),
        "mse_joint2": mse[:, 1].tolist(),
        "ms_ff": ff.tolist(),
        "ms_fb": fb.tolist(),
        "ms_total": history.ms_total.tolist(),
    }
    if test is not None:
        before = History.from_state_dict(extra["before_test"])
        after = evaluate(model, test, config, payload=0.0)
        res["test_mse_before"] = before.mse[0].tolist()
        res["test_mse_after"] = after.mse[0].tolist()
        res["_test_traces"] = {"before": before.traces[0], "after": after.traces[0]}
    if config.payload_at is not None:
        res["payload"] = _recovery(res["mse_joint2"], config.payload_at)
    if isinstance(model, BasisInverseDynamics):
        truth = plant.true_weights()
        res["weight_rel_error"] = _relative_weight_error(model, truth)
        res["weights"] = weight_report(model, truth)
        res["contributions_joint1"] = model.contributions(train.q, train.qd, train.qdd)[0].tolist()
    return res
