"""The ablation: every learner and baseline, under Exp II and Exp III gains, over seeds.

One job is one (learner, condition, seed). All the jobs of one learner run together,
as one batch of arms on :class:`felnn.BatchedPlant` (:func:`run_jobs_batched`; each arm
on its own seed's patterns, with its condition's gains), one batch per process; each
job writes ``<logdir>/cache/<learner>-<condition>-seed<seed>.json`` when its batch
finishes, so an interrupted ablation resumes where it stopped. :func:`run_job` runs
one job alone on the PyBullet plant, the reference the batches are tested against. A
job:

1. perturbs the training and test patterns by a seeded constant offset of the joint
   angles, and seeds the model initialization (MLP);
2. measures PD alone on every trajectory it uses (the reference of every ratio);
3. trains for ``repetitions`` repetitions, then evaluates the frozen model on the test
   pattern and on a family of unseen random trajectories at 1x, 2x and 3x the
   training speed;
4. attaches the payload and trains ``payload_repetitions`` more, to measure recovery.

:func:`felnn.ablation_report.summarize` turns the jobs into ``table.md``, ``rules.md``,
``generalization.md``, ``results.json`` and the plots.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import torch

from felnn.ablation_report import summarize
from felnn.baselines import ComputedTorque, direct_inverse_learning
from felnn.builders import make_learning_rule, make_model_for
from felnn.config import PRESETS, ExperimentConfig
from felnn.control import PDController
from felnn.experiments import evaluate
from felnn.learning import run
from felnn.models import BasisInverseDynamics, BatchedMLP
from felnn.optim import make_optimizer
from felnn.plant.puma import PAPER_PAYLOAD
from felnn.reports import RECOVERY_FACTOR, first_at_or_below, relative_weight_error
from felnn.storage import RunLock, atomic_write_json, finite_json, source_digest
from felnn.trajectory import Trajectory, random_multisine, seeded_offset, test_pattern, training_pattern

__all__ = [
    "CONDITIONS",
    "LEARNERS",
    "AblationConfig",
    "run_ablation",
    "run_job",
    "run_jobs_batched",
    "summarize",
]

#: Feedback gains of the paper's Exp II and Exp III (V/rad, V s/rad): their presets'.
CONDITIONS = {name: (PRESETS[name]["kp"], PRESETS[name]["kd"]) for name in ("exp2", "exp3")}

#: Learner name -> ExperimentConfig overrides (``None``: a baseline with its own loop).
LEARNERS: dict[str, dict | None] = {
    "pd": None,
    "computed_torque": None,
    "direct_inverse": None,
    "basis": {"model": "basis", "rule": "paper", "tau": "table2"},
    "basis_normalized": {"model": "basis", "rule": "normalized"},
    "basis_nlms": {"model": "basis", "rule": "nlms"},
    "basis_rls": {"model": "basis", "rule": "rls"},
    "mlp": {"model": "mlp", "rule": "paper"},
    "mlp_adam": {"model": "mlp", "rule": "adam"},
}


@dataclass
class AblationConfig:
    """What to run. ``quick()`` gives the few-minute version the tests use.

    Attributes:
        learners: Names from :data:`LEARNERS`.
        conditions: Names from :data:`CONDITIONS`.
        seeds: Number of seeds (0 .. seeds-1).
        repetitions: Training repetitions of the 6 s pattern (300 = the paper's 30 min).
        payload_repetitions: Repetitions after the payload is attached.
        payload_mass: Payload (kg).
        perturbation: Size (rad) of the seeded offset of the training and test patterns.
        generalization_trajectories: Unseen random trajectories per speed.
        speeds: Speed factors of the unseen trajectories (1 = the training speed).
        direct_inverse_learning_fraction: Share of the repetitions that direct inverse
            modelling spends in learning mode before switching to control mode.
        workers: Processes; None: all cores.
        logdir: Output folder.
    """

    learners: tuple[str, ...] = tuple(LEARNERS)
    conditions: tuple[str, ...] = tuple(CONDITIONS)
    seeds: int = 5
    repetitions: int = 300
    payload_repetitions: int = 50
    payload_mass: float = PAPER_PAYLOAD
    perturbation: float = 0.05
    generalization_trajectories: int = 4
    speeds: tuple[float, ...] = (1.0, 2.0, 3.0)
    direct_inverse_learning_fraction: float = 0.5
    workers: int | None = None
    logdir: str = "runs/ablation"

    def __post_init__(self) -> None:
        self.learners, self.conditions, self.speeds = tuple(self.learners), tuple(self.conditions), tuple(self.speeds)
        for name in ("learners", "conditions", "speeds"):
            if not getattr(self, name):
                raise ValueError(f"{name} must name at least one, got {getattr(self, name)!r}")
        for name in self.learners:
            if name not in LEARNERS:
                raise ValueError(f"unknown learner {name!r}; choose from {list(LEARNERS)}")
        for name in self.conditions:
            if name not in CONDITIONS:
                raise ValueError(f"unknown condition {name!r}; choose from {list(CONDITIONS)}")
        for name in ("seeds", "repetitions", "payload_repetitions", "generalization_trajectories"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v > 0):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.repetitions < 2:
            raise ValueError(f"repetitions must be at least 2, got {self.repetitions!r}")
        if not (0 < self.direct_inverse_learning_fraction < 1):
            raise ValueError(
                f"direct_inverse_learning_fraction must be in (0, 1), got {self.direct_inverse_learning_fraction!r}"
            )
        if any(not (math.isfinite(s) and s > 0) for s in self.speeds):
            raise ValueError(f"speeds must be positive, got {list(self.speeds)!r}")
        if not (math.isfinite(self.perturbation) and self.perturbation >= 0):
            raise ValueError(f"perturbation must be non-negative, got {self.perturbation!r}")
        if self.workers is not None and not (isinstance(self.workers, int) and self.workers > 0):
            raise ValueError(f"workers must be a positive integer or None, got {self.workers!r}")

    @classmethod
    def quick(cls, **overrides) -> AblationConfig:
        """A few minutes on 2 cores: 2 seeds, 6 + 3 repetitions, 1 unseen trajectory per speed."""
        values = {"seeds": 2, "repetitions": 6, "payload_repetitions": 3, "generalization_trajectories": 1}
        return cls(**{**values, **overrides})

    def job_key(self) -> str:
        """Hash of everything a job's numbers depend on: the job-defining settings (not
        learners, seeds, workers or logdir) and felnn's source code."""
        keep = {
            k: v for k, v in asdict(self).items() if k not in ("learners", "conditions", "seeds", "workers", "logdir")
        }
        return hashlib.sha256(json.dumps({**keep, "source": source_digest()}, sort_keys=True).encode()).hexdigest()[:16]


def _rms_speed(traj: Trajectory) -> list[float]:
    return traj.qd.square().mean(0).sqrt().tolist()


def _generalization_family(config: AblationConfig, seed: int, rms: list[float], limits) -> dict[float, list]:
    """The same unseen paths at every speed: seeded per (seed, index), not on training."""
    family = {}
    for speed in config.speeds:
        family[speed] = []
        for i in range(config.generalization_trajectories):
            gen = torch.Generator().manual_seed(20_000 + 100 * seed + i)
            family[speed].append(random_multisine(gen, rms, speed=speed, limits=limits))
    return family


def _reps_until(values: list[float], threshold: float) -> int | None:
    """1-based count of repetitions until the value first reaches the threshold."""
    i = first_at_or_below(values, threshold)
    return None if i is None else i + 1


def _mean_joints(row) -> float:
    return float(sum(row) / len(row))


def run_job(config: AblationConfig, learner: str, condition: str, seed: int, key: str | None = None) -> dict:
    """One (learner, condition, seed): see the module docstring. Returns plain data.

    ``key`` (default ``config.job_key()``) is stored with the result for the cache.
    """
    from felnn.plant import PumaPlant  # the harness, not the learner, owns the plant

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    kp, kd = CONDITIONS[condition]
    base = ExperimentConfig.preset(condition, figures=False, test=None)
    overrides = LEARNERS[learner] or {}
    exp = dataclasses.replace(base, **overrides) if overrides else base
    plant = PumaPlant()
    limits = plant.params.joint_limits
    offset = seeded_offset(seed, config.perturbation, plant.dof)
    train = training_pattern().perturbed(offset)
    test = test_pattern().perturbed(offset)
    train.check_limits(limits)
    family = _generalization_family(config, seed, _rms_speed(training_pattern()), limits)

    def pd_mse(traj: Trajectory) -> list[float]:
        return evaluate(None, traj, exp).mse[0].tolist()

    pd_train, pd_test = pd_mse(train), pd_mse(test)
    pd_family = {s: [pd_mse(t)[1] for t in ts] for s, ts in family.items()}

    torch.manual_seed(seed)
    pd = PDController(kp, kd, exp.control_dt)
    model, history, mode_switch = None, None, None
    if learner == "pd":
        history = run(plant, None, pd, train, 1, keep_traces=())
    elif learner == "computed_torque":
        model = ComputedTorque.from_plant(plant)  # the nominal arm, frozen
        history = run(plant, model, pd, train, 2, keep_traces=())
    elif learner == "direct_inverse":
        model = BasisInverseDynamics()
        opt = make_learning_rule(dataclasses.replace(exp, rule="normalized"), model, train)
        mode_switch = max(1, round(config.direct_inverse_learning_fraction * config.repetitions))
        history = direct_inverse_learning(plant, model, pd, train, mode_switch, opt)
        history.extend(
            run(plant, model, pd, train, config.repetitions - mode_switch, None, keep_traces=(),
                start_repetition=mode_switch, reset=False)
        )  # fmt: skip
    else:
        model = make_model_for(exp)
        opt = make_learning_rule(exp, model, train)
        history = run(plant, model, pd, train, config.repetitions, opt, keep_traces=(), snapshot_every=10**9)

    learns = learner not in ("pd", "computed_torque", "direct_inverse")
    curve = (history.mse[:, 1] / pd_train[1]).tolist()
    result = {
        "learner": learner, "condition": condition, "seed": seed, "key": key or config.job_key(),
        "stopped": history.stopped, "mode_switch": mode_switch,
        "pd_train_mse": pd_train, "pd_test_mse": pd_test,
        "curve": curve,
        "train_rel": curve[-1],
        "reps_to_10x": _reps_until(curve, 0.1) if learner != "pd" else None,
        "reps_to_100x": _reps_until(curve, 0.01) if learner != "pd" else None,
        "ms_ff": _mean_joints(history.ms_ff[-1]), "ms_fb": _mean_joints(history.ms_fb[-1]),
        "ms_total": _mean_joints(history.ms_total[-1]),
    }  # fmt: skip
    if history.stopped is None:
        result["test_rel"] = evaluate(model, test, exp).mse[0, 1].item() / pd_test[1]
        result["generalization"] = {
            str(s): [evaluate(model, t, exp).mse[0, 1].item() / ref for t, ref in zip(ts, pd_family[s], strict=True)]
            for s, ts in family.items()
        }
        if isinstance(model, BasisInverseDynamics):
            truth = plant.true_weights()
            result["weight_rel_error"] = relative_weight_error(model, truth)
        # The payload: learners keep learning; the baselines keep what they have.
        before = history.mse[-1, 1].item()
        plant.attach_payload(config.payload_mass)
        n_after = config.payload_repetitions if (learns or learner == "direct_inverse") else 1
        after = run(plant, model, pd, train, n_after, opt if learns else None, keep_traces=(), reset=False,
                    start_repetition=len(history), snapshot_every=10**9)  # fmt: skip
        post = after.mse[:, 1].tolist()
        result["payload_curve"] = [v / pd_train[1] for v in post]
        result["payload_spike"] = post[0] / before
        # PD and computed torque run one repetition with the payload: they cannot adapt.
        result["payload_recovery"] = _reps_until(post, RECOVERY_FACTOR * before) if n_after > 1 else None
        result["payload_recovery_2x"] = _reps_until(post, 2.0 * before) if n_after > 1 else None
        result["adapts"] = n_after > 1
        result["stopped"] = after.stopped
    plant.close()
    result["wall_s"] = time.perf_counter() - t0
    return result


def _batched_evaluation(model, trajectories: list[Trajectory], kp, kd, dt: float) -> torch.Tensor:
    """:func:`felnn.experiments.evaluate` for B arms: one repetition of each arm's own
    trajectory on fresh arms, no learning; the mean squares (B, n)."""
    from felnn.control import BatchedPDController
    from felnn.plant import BatchedPlant, PumaPlant

    plant = PumaPlant()
    arms = BatchedPlant(plant, batch=len(trajectories))
    pd = BatchedPDController(kp, kd, dt, plant.dof, len(trajectories))
    hist = run(arms, model, pd, trajectories, 1, None)
    plant.close()
    return hist.mse[0]


def _batched_rule(exp: ExperimentConfig, model: BasisInverseDynamics, trains: list[Trajectory]):
    """``make_learning_rule`` for a batched model whose arms train on their own
    patterns: each learner's scales from its own pattern, as a job alone has them."""

    if exp.rule == "paper":
        return make_optimizer("paper", model.parameters(), tau=exp.tau_for(model), dt=exp.control_dt)
    single = BasisInverseDynamics(model.basis)
    per_arm = [single.subsystem_scales(t.q, t.qd, t.qdd) for t in trains]
    scales = [torch.stack([s[j] for s in per_arm]) for j in range(len(model.sizes))]  # (B, m) per joint
    options = dict(getattr(exp, exp.rule))
    if exp.rule == "normalized":
        options["dt"] = exp.control_dt
    return make_optimizer(exp.rule, model.parameters(), scales=scales, **options)


def run_jobs_batched(config: AblationConfig, learner: str, jobs: list[tuple[str, int]], key: str | None = None) -> list:
    """Every (condition, seed) of ``jobs`` for one learner of :data:`LEARNERS`,
    as one batch of arms: the same steps and results as :func:`run_job` for each (each
    arm with its own seed's patterns and its condition's gains; learner b sees only arm
    b's signals), in one pass of the batched engine."""
    from felnn.control import BatchedPDController
    from felnn.plant import BatchedPlant, PumaPlant

    if learner not in LEARNERS:
        raise ValueError(f"unknown learner {learner!r}; choose from {list(LEARNERS)}")
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    batch = len(jobs)
    plant = PumaPlant()
    limits = plant.params.joint_limits
    base = ExperimentConfig.preset(jobs[0][0], figures=False, test=None)
    overrides = LEARNERS[learner] or {}
    exp = dataclasses.replace(base, **overrides) if overrides else base
    kp = torch.tensor([[CONDITIONS[c][0]] for c, _ in jobs], dtype=torch.float64)
    kd = torch.tensor([[CONDITIONS[c][1]] for c, _ in jobs], dtype=torch.float64)
    dt = exp.control_dt
    patterns = {}
    for _, seed in jobs:
        if seed not in patterns:
            offset = seeded_offset(seed, config.perturbation, plant.dof)
            train, test = training_pattern().perturbed(offset), test_pattern().perturbed(offset)
            train.check_limits(limits)
            patterns[seed] = (train, test, _generalization_family(config, seed, _rms_speed(training_pattern()),
                                                                    limits))  # fmt: skip
    trains = [patterns[s][0] for _, s in jobs]
    tests = [patterns[s][1] for _, s in jobs]
    families = [patterns[s][2] for _, s in jobs]
    cells = [(sp, i) for sp in config.speeds for i in range(config.generalization_trajectories)]

    def evaluation(model, trajs):
        return _batched_evaluation(model, trajs, kp, kd, dt)

    pd_train, pd_test = evaluation(None, trains), evaluation(None, tests)
    pd_family = {c: evaluation(None, [f[c[0]][c[1]] for f in families])[:, 1] for c in cells}

    arms = BatchedPlant(plant, batch=batch)
    pd = BatchedPDController(kp, kd, dt, plant.dof, batch)
    model, opt, mode_switch = None, None, None
    quiet = {"keep_traces": (), "snapshot_every": 10**9}
    if learner == "pd":
        history = run(arms, None, pd, trains, 1, **quiet)
    elif learner == "computed_torque":
        # The exact inverse model of the nominal arm: the basis with its true weights.
        model = BasisInverseDynamics(batch=batch)
        with torch.no_grad():
            for w, t in zip(model.weights, plant.true_weights(), strict=True):
                w.copy_(t.expand_as(w))
        history = run(arms, model, pd, trains, 2, **quiet)
    elif learner in ("mlp", "mlp_adam"):
        # Each network initialized under its own job's seed, as run_job does.
        nets = []
        for _, seed in jobs:
            torch.manual_seed(seed)
            nets.append(make_model_for(exp))
        model = BatchedMLP.stack(nets)
        if exp.rule == "adam":
            opt = torch.optim.Adam(model.parameters(), **exp.adam)
        else:
            opt = make_optimizer("paper", model.parameters(), tau=exp.tau_for(nets[0]), dt=dt)
        history = run(arms, model, pd, trains, config.repetitions, opt, **quiet)
    elif learner == "direct_inverse":
        model = BasisInverseDynamics(batch=batch)
        opt = _batched_rule(dataclasses.replace(exp, rule="normalized"), model, trains)
        mode_switch = max(1, round(config.direct_inverse_learning_fraction * config.repetitions))
        history = direct_inverse_learning(arms, model, pd, trains, mode_switch, opt)
        history.extend(run(arms, model, pd, trains, config.repetitions - mode_switch, None, reset=False,
                           start_repetition=mode_switch, **quiet))  # fmt: skip
    else:
        model = BasisInverseDynamics(batch=batch)
        opt = _batched_rule(exp, model, trains)
        history = run(arms, model, pd, trains, config.repetitions, opt, **quiet)

    learns = learner not in ("pd", "computed_torque", "direct_inverse")
    results = []
    for b, (condition, seed) in enumerate(jobs):
        ref = pd_train[b, 1].item()
        curve = (history.mse[:, b, 1] / ref).tolist()
        stopped = history.stopped_arms.get(b)
        if stopped is not None:  # the rows after it stopped are NaN: the curve ends there
            curve = [c for c in curve if math.isfinite(c)]
        results.append({
            "learner": learner, "condition": condition, "seed": seed, "key": key or config.job_key(),
            "stopped": stopped, "mode_switch": mode_switch,
            "pd_train_mse": pd_train[b].tolist(), "pd_test_mse": pd_test[b].tolist(),
            "curve": curve, "train_rel": curve[-1] if curve else math.nan,
            "reps_to_10x": _reps_until(curve, 0.1) if learner != "pd" else None,
            "reps_to_100x": _reps_until(curve, 0.01) if learner != "pd" else None,
            "ms_ff": _mean_joints(history.ms_ff[-1, b].tolist()), "ms_fb": _mean_joints(history.ms_fb[-1, b].tolist()),
            "ms_total": _mean_joints(history.ms_total[-1, b].tolist()),
        })  # fmt: skip
    alive = [b for b in range(batch) if results[b]["stopped"] is None]
    if alive:
        test_mse = evaluation(model, tests)[:, 1]
        gen = {c: evaluation(model, [f[c[0]][c[1]] for f in families])[:, 1] for c in cells}
        # Weight errors of what was learned, before the payload: computed torque's
        # weights are the truth itself, so it has none (as in run_job).
        truth = (
            plant.true_weights() if learner != "computed_torque" and isinstance(model, BasisInverseDynamics) else None
        )
        weight_error = (
            None
            if truth is None
            else [
                [((w.detach()[b] - t).norm() / t.norm()).item() for w, t in zip(model.weights, truth, strict=True)]
                for b in range(batch)
            ]
        )
        before = history.mse[-1, :, 1].clone()
        arms.attach_payload(config.payload_mass)
        n_after = config.payload_repetitions if (learns or learner == "direct_inverse") else 1
        after = run(arms, model, pd, trains, n_after, opt if learns else None, reset=False,
                    start_repetition=len(history), **quiet)  # fmt: skip
        for b in alive:
            r = results[b]
            r["test_rel"] = test_mse[b].item() / pd_test[b, 1].item()
            r["generalization"] = {str(sp): [gen[(sp, i)][b].item() / pd_family[(sp, i)][b].item()
                                             for i in range(config.generalization_trajectories)]
                                   for sp in config.speeds}  # fmt: skip
            if weight_error is not None:
                r["weight_rel_error"] = weight_error[b]
            post = [v for v in after.mse[:, b, 1].tolist() if math.isfinite(v)]
            ref = r["pd_train_mse"][1]
            r["payload_curve"] = [v / ref for v in post]
            r["payload_spike"] = post[0] / before[b].item() if post else math.nan
            r["payload_recovery"] = _reps_until(post, RECOVERY_FACTOR * before[b].item()) if n_after > 1 else None
            r["payload_recovery_2x"] = _reps_until(post, 2.0 * before[b].item()) if n_after > 1 else None
            r["adapts"] = n_after > 1
            r["stopped"] = after.stopped_arms.get(b)
    plant.close()
    wall = (time.perf_counter() - t0) / batch
    for r in results:
        r["wall_s"] = wall
    return results


def _cache_path(config: AblationConfig, learner: str, condition: str, seed: int) -> Path:
    return Path(config.logdir) / "cache" / f"{learner}-{condition}-seed{seed}.json"


#: Fields every cached job holds, with their types (None allowed where listed).
_JOB_FIELDS = {
    "learner": (str,), "condition": (str,), "seed": (int,), "key": (str,), "stopped": (str, type(None)),
    "mode_switch": (int, type(None)), "pd_train_mse": (list,), "pd_test_mse": (list,), "curve": (list,),
    "train_rel": (float, int), "reps_to_10x": (int, type(None)), "reps_to_100x": (int, type(None)),
    "ms_ff": (float, int), "ms_fb": (float, int), "ms_total": (float, int), "wall_s": (float, int),
}  # fmt: skip


def _reject_constant(name: str):
    raise ValueError(f"non-finite number {name}")


def _cache_problem(data, config: AblationConfig, job: tuple) -> str | None:
    """Why a parsed cache entry cannot be used for ``job``, or None if it can."""
    if not isinstance(data, dict):
        return f"expected a JSON object, found {type(data).__name__}"
    for name, kinds in _JOB_FIELDS.items():
        if name not in data:
            return f"field {name!r} is missing"
        if not isinstance(data[name], kinds) or isinstance(data[name], bool):
            return f"field {name!r} is {data[name]!r}"
    if (data["learner"], data["condition"], data["seed"]) != job:
        return f"it holds job {(data['learner'], data['condition'], data['seed'])}, not {job}"
    if not data["curve"] or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in data["curve"]):
        return "field 'curve' is not a list of numbers"
    if "test_rel" in data:
        gen = data.get("generalization")
        if not isinstance(gen, dict) or any(
            not isinstance(gen.get(str(s)), list) or not gen[str(s)] for s in config.speeds
        ):
            return "field 'generalization' does not hold every speed"
    return None


def _entry_digest(entry: dict) -> str:
    """SHA-256 of a cache entry's canonical JSON (without its own digest)."""
    body = {k: v for k, v in entry.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, allow_nan=False).encode()).hexdigest()


def _load_cached(path: Path, key: str, config: AblationConfig | None = None, job: tuple | None = None) -> dict | None:
    """A finished job from the cache, or None. An entry of other settings (another
    key) is simply stale; an unreadable, malformed or altered one (its digest no longer
    matches, as after one flipped bit) is reported and recomputed."""
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_bytes().decode("utf-8"), parse_constant=_reject_constant)
    except (OSError, UnicodeDecodeError, ValueError) as e:
        warnings.warn(f"ablation cache entry {path} is unreadable ({e}); recomputing it", stacklevel=2)
        return None
    if isinstance(data, dict) and data.get("key") != key:
        return None
    if isinstance(data, dict) and data.get("sha256") != _entry_digest(data):
        warnings.warn(f"ablation cache entry {path} fails its checksum (damaged); recomputing it", stacklevel=2)
        return None
    problem = _cache_problem(data, config, job) if config is not None and job is not None else None
    if problem is not None:
        warnings.warn(f"ablation cache entry {path} is invalid ({problem}); recomputing it", stacklevel=2)
        return None
    data.pop("sha256")
    return data


#: Learners by the cost of their batch, slowest first.
_COST_RANK = {name: i for i, name in enumerate(("mlp", "mlp_adam", "basis_rls", "basis_nlms", "basis_normalized",
                                                 "basis", "direct_inverse", "computed_torque", "pd"))}  # fmt: skip


def _to_cache(config: AblationConfig, result: dict) -> dict:
    result = finite_json(result)
    path = _cache_path(config, result["learner"], result["condition"], result["seed"])
    atomic_write_json(path, {**result, "sha256": _entry_digest(result)}, indent=None)
    return result


def _work_to_cache(config: AblationConfig, key: str, learner: str, jobs: list[tuple[str, int]]) -> list[dict]:
    """One unit of work: a batch of one learner's jobs."""
    return [_to_cache(config, r) for r in run_jobs_batched(config, learner, jobs, key)]


def run_ablation(config: AblationConfig, *, use_cache: bool = True, progress: bool = False) -> dict:
    """Run every missing job (in parallel), then summarize; returns the summary.

    Args:
        config: What to run.
        use_cache: Reuse finished jobs from ``<logdir>/cache`` written by the same
            job-defining settings.
        progress: Show a progress bar over all jobs, with a count and an ETA.

    Raises:
        felnn.storage.RunLockedError: Another process runs an ablation in ``config.logdir``.
    """
    (Path(config.logdir) / "cache").mkdir(parents=True, exist_ok=True)
    with RunLock(config.logdir):
        return _run_ablation(config, use_cache, progress)


def _run_ablation(config: AblationConfig, use_cache: bool, progress: bool) -> dict:
    key = config.job_key()
    jobs = [(lr, c, s) for c in config.conditions for lr in config.learners for s in range(config.seeds)]
    results, todo = {}, []
    for job in jobs:
        cached = _load_cached(_cache_path(config, *job), key, config, job) if use_cache else None
        if cached is not None:
            results[job] = cached
        else:
            todo.append(job)
    reused = len(results)
    workers = min(config.workers or os.cpu_count() or 1, max(len(todo), 1))
    bar = None
    if progress:
        from tqdm import tqdm

        # Over all jobs, the cached ones counted as done: the count and the ETA are the ablation's.
        bar = tqdm(total=len(jobs), initial=reused, unit="job", desc="ablation", dynamic_ncols=True)

    def finished(done: list[dict]) -> None:
        for result in done:
            results[(result["learner"], result["condition"], result["seed"])] = result
        if bar is not None:
            last = done[-1]
            bar.set_postfix_str(f"{last['learner']}: {len(done)} job(s), {sum(r['wall_s'] for r in done):.0f} s",
                                refresh=False)  # fmt: skip
            bar.update(len(done))

    # Each learner's jobs as one batch.
    work = {}
    for learner, condition, seed in todo:
        work.setdefault(learner, (learner, []))[1].append((condition, seed))
    # Slow work first, so that the pool does not end waiting on one piece of it.
    units = sorted(work.values(), key=lambda u: (_COST_RANK.get(u[0], len(_COST_RANK)), u[0], u[1]))
    workers = min(workers, max(len(units), 1))
    try:
        if units and workers == 1:
            for learner, jobs_of in units:
                finished(_work_to_cache(config, key, learner, jobs_of))
        elif units:
            with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
                futures = [pool.submit(_work_to_cache, config, key, learner, jobs_of) for learner, jobs_of in units]
                for fut in as_completed(futures):
                    finished(fut.result())
    finally:
        if bar is not None:
            bar.close()
    summary = summarize(config, [results[j] for j in jobs])
    summary["jobs_run"], summary["jobs_reused"] = len(todo), reused
    atomic_write_json(Path(config.logdir) / "results.json", summary)
    return summary
