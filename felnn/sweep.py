"""Sweeps: a grid of :class:`felnn.ExperimentConfig` fields times seeds, run batched.

A sweep is a preset (``exp2``), fixed settings, a grid (field -> values) and a number
of seeds. Every combination is a *point*; points that differ only in fields a batch
can vary per arm (:data:`BATCHABLE`: gains, time constants, rule options, payload) run
together as one :class:`felnn.BatchedPlant` with one batched learner per point, and
each point's result is cached as ``<out>/points/<key>.json`` the moment its batch ends
(sealed with a checksum, written atomically), so an interrupted sweep resumes where it
stopped and the cache can be shared by every worker that sees ``<out>``.

A point's numbers depend only on its own config: learner b sees only arm b's signals,
so a point gives the same bits alone as in any batch (tested). Seeds matter where a
config uses them: the MLP's initialization, and, with ``perturbation`` > 0, a seeded
constant offset of the training and test patterns (as in the ablation) so that seeds
sample nearby movements. MLP points run as a :class:`felnn.BatchedMLP`, each network
initialized under its own point's seed.

Backends: ``"local"`` (the default: a process pool on this machine) and ``"ray"``
(:class:`felnn.sweep_ray.RaySession`; tasks that die are retried). Both run the same
:func:`run_batch`, and a point's numbers do not depend on its batch, so their results
are identical on the same kind of CPU.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

import torch

from felnn.config import PRESETS, RULE_OPTIONS, ExperimentConfig, InvalidConfigError
from felnn.learning import RunCallback
from felnn.storage import RunLock, atomic_write_json, read_sealed_json, source_digest, write_sealed_json
from felnn.trajectory import seeded_offset

__all__ = ["BATCHABLE", "SWEEP_SCHEMA", "SweepConfig", "parse_grid", "run_batch", "run_sweep"]

#: Version of the sweep's ``results.json`` and point files.
SWEEP_SCHEMA = 1

#: Fields that may differ between the arms of one batch (everything else splits batches).
BATCHABLE = frozenset(
    {"kp", "kd", "tau", "payload_mass", "normalized.tau", "nlms.mu", "nlms.eps", "rls.forgetting", "rls.delta"}
)

#: A point "learned stably" when it did not stop and its final mean square error (mean
#: over joints) is at most this fraction of its first repetition's.
STABLE_RATIO = 1.0

_EXCLUDED = ("name", "logdir", "figures", "checkpoint_every")


def _known_fields() -> list[str]:
    flat = [f.name for f in dataclasses.fields(ExperimentConfig) if f.name not in _EXCLUDED]
    rules = [f"{rule}.{option}" for rule, options in RULE_OPTIONS.items() for option in options]
    return [f for f in flat if f not in RULE_OPTIONS] + rules


def parse_grid(items: Iterable[str]) -> dict[str, list]:
    """``["tau=1,3,10", "kp=20,60"]`` -> ``{"tau": [1.0, 3.0, 10.0], "kp": [20.0, 60.0]}``,
    each value parsed by the field's type (:meth:`ExperimentConfig.parse_value`)."""
    grid: dict[str, list] = {}
    for item in items:
        key, sep, text = str(item).partition("=")
        key = ExperimentConfig.canonical_key(key.strip())
        if not sep or not key:
            raise InvalidConfigError(f"a grid is field=v1,v2,..., got {item!r}")
        values = [v for v in (t.strip() for t in text.split(",")) if v]
        if not values:
            raise InvalidConfigError(f"grid field {key!r} has no values (got {item!r})")
        if key in grid:
            raise InvalidConfigError(f"grid field {key!r} is given twice")
        grid[key] = [ExperimentConfig.parse_value(key, v) for v in values]
    return grid


@dataclass
class SweepConfig:
    """What a sweep runs.

    Attributes:
        experiment: The preset (``"exp1"`` ... ``"exp4"``) every point starts from.
        grid: Field -> values (any :class:`ExperimentConfig` field but the output ones,
            or a rule option as ``rls.forgetting``); the points are their product.
        seeds: Seeds per grid cell, 0 .. seeds-1 (the config's ``seed``).
        settings: Fixed overrides of the preset, applied to every point.
        perturbation: Size (rad) of the seeded constant offset of the training and
            test patterns (0: every seed runs the preset's patterns).
        out: Output folder.
        batch_size: At most this many arms per batch.
    """

    experiment: str = "exp2"
    grid: dict = field(default_factory=dict)
    seeds: int = 1
    settings: dict = field(default_factory=dict)
    perturbation: float = 0.0
    out: str = "runs/sweep"
    batch_size: int = 1024

    def __post_init__(self) -> None:
        if self.experiment not in PRESETS:
            raise InvalidConfigError(f"unknown experiment {self.experiment!r}; choose from {sorted(PRESETS)}")
        if not isinstance(self.grid, dict) or not self.grid:
            raise InvalidConfigError(f"grid must name at least one field with values, got {self.grid!r}")
        known = _known_fields()
        self.grid = {ExperimentConfig.canonical_key(str(k)): v for k, v in self.grid.items()}
        for key, values in self.grid.items():
            if key not in known:
                raise InvalidConfigError(f"unknown grid field {key!r}; a grid takes any of {known}")
            if not isinstance(values, (list, tuple)) or not values:
                raise InvalidConfigError(f"grid field {key!r} must have a non-empty list of values, got {values!r}")
            self.grid[key] = list(values)
        if "seed" in self.grid:
            raise InvalidConfigError("seed is not a grid field: give seeds=N (seeds 0 .. N-1)")
        for name in ("seeds", "batch_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InvalidConfigError(f"{name} must be a positive integer, got {name}={v!r}")
        p = self.perturbation
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not (math.isfinite(p) and 0 <= p <= 0.5):
            raise InvalidConfigError(f"perturbation must be a number of radians in [0, 0.5], got {p!r}")
        if not isinstance(self.settings, dict):
            raise InvalidConfigError(f"settings must be a mapping of config fields, got {self.settings!r}")
        self.settings = {ExperimentConfig.canonical_key(str(k)): v for k, v in self.settings.items()}
        for name in ("seed", "name", "logdir"):
            if name in self.settings:
                raise InvalidConfigError(
                    f"{name} is not a sweep setting ("
                    + ("the seeds are 0 .. seeds-1" if name == "seed" else "the outputs go to out")
                    + ")"
                )
        clash = sorted(set(self.settings) & set(self.grid))
        if clash:
            raise InvalidConfigError(f"fields {clash} are both fixed settings and grid fields")
        # Every point must be a valid config: checked now, before anything runs.
        for point in self.points():
            self.config(point)

    @classmethod
    def from_file(cls, path: str | Path, **overrides) -> SweepConfig:
        """A sweep file: JSON with the attributes above (unknown keys are an error)."""
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, ValueError) as e:
            raise InvalidConfigError(f"cannot read the sweep file {path}: {e}") from None
        if not isinstance(data, dict):
            raise InvalidConfigError(f"the sweep file {path} must hold a JSON object, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InvalidConfigError(f"the sweep file {path} has unknown key(s) {unknown}; known: {sorted(known)}")
        return cls(**{**data, **{k: v for k, v in overrides.items() if v is not None}})

    def points(self) -> list[dict]:
        """Every point's overrides (grid values and ``seed``), seeds innermost."""
        keys = list(self.grid)
        return [
            {**dict(zip(keys, combo, strict=True)), "seed": seed}
            for combo in itertools.product(*(self.grid[k] for k in keys))
            for seed in range(self.seeds)
        ]

    def config(self, point: dict) -> ExperimentConfig:
        """The :class:`ExperimentConfig` of one point."""
        try:
            return ExperimentConfig.preset(self.experiment, **{**self.settings, **point, "figures": False})
        except (InvalidConfigError, ValueError, TypeError) as e:
            shown = {k: v for k, v in point.items()}
            raise InvalidConfigError(f"sweep point {shown}: {e}") from None

    def key(self, point: dict) -> str:
        """Hash of everything a point's numbers depend on: its config, the perturbation
        and felnn's source code."""
        identity = self.config(point).identity()
        text = json.dumps({"config": identity, "perturbation": self.perturbation, "source": source_digest()},
                          sort_keys=True, default=str)  # fmt: skip
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    def batches(self, points: list[dict], parts: int = 1) -> list[list[dict]]:
        """Points grouped so that a batch's arms differ only in :data:`BATCHABLE` fields
        and their seed, at most ``batch_size`` each, and each group cut into at least
        ``parts`` batches (one per worker) where it has the points."""
        groups: dict[str, list[dict]] = {}
        for point in points:
            cfg = self.config(point)
            fixed = _flat(cfg.identity())
            for name in BATCHABLE:
                fixed.pop(name, None)
            fixed.pop("seed", None)  # a batch's arms may follow their own seed's patterns
            if not _batchable_tau(cfg):
                fixed["tau"] = cfg.tau  # "table2" or per-weight lists: one for the whole batch
            groups.setdefault(json.dumps(fixed, sort_keys=True, default=str), []).append(point)
        out = []
        for members in groups.values():
            size = max(1, min(self.batch_size, math.ceil(len(members) / parts)))
            out += [members[i : i + size] for i in range(0, len(members), size)]
        return out


def _batchable_tau(cfg: ExperimentConfig) -> bool:
    return isinstance(cfg.tau, (int, float)) and not isinstance(cfg.tau, bool)


def _flat(identity: dict) -> dict:
    out = {}
    for k, v in identity.items():
        if isinstance(v, dict):
            out.update({f"{k}.{o}": x for o, x in v.items()})
        else:
            out[k] = v
    return out


# ------------------------------------------------------------------ one batch
def _patterns(cfg: ExperimentConfig, plant, perturbation: float, seed: int):
    from felnn.builders import make_trajectory

    train = make_trajectory(cfg.train, cfg, plant)
    test = make_trajectory(cfg.test, cfg, plant) if cfg.test is not None else None
    if perturbation:
        offset = seeded_offset(seed, perturbation, plant.dof)
        train = train.perturbed(offset)
        test = test.perturbed(offset) if test is not None else None
        train.check_limits(plant.limits)
    return train, test


def _per_arm(configs, get) -> torch.Tensor:
    return torch.tensor([float(get(c)) for c in configs], dtype=torch.float64)


def _batched_rule(configs: list[ExperimentConfig], model, train):
    """The configs' (one) rule over the batched model, its options one per learner."""
    from felnn.optim import make_optimizer

    c0 = configs[0]
    if c0.rule == "adam":  # Adam on the feedback-voltage gradient, through autograd
        return torch.optim.Adam(model.parameters(), **c0.adam)
    if c0.rule == "paper":
        tau = _per_arm(configs, lambda c: c.tau) if _batchable_tau(c0) else c0.tau_for(model)
        return make_optimizer("paper", model.parameters(), tau=tau, dt=c0.control_dt)
    scales = list(model.subsystem_scales(train.q, train.qd, train.qdd))
    options = {k: (v if isinstance(v, bool) else _per_arm(configs, lambda c, k=k: getattr(c, c0.rule)[k]))
               for k, v in getattr(c0, c0.rule).items()}  # fmt: skip
    if c0.rule == "normalized":
        options["dt"] = c0.control_dt
    return make_optimizer(c0.rule, model.parameters(), scales=scales, **options)


def _gains(configs, plant, name: str):
    if any(getattr(c, name) == "auto" for c in configs):
        from felnn.control import PDController

        auto = PDController.for_plant(plant, velocity=configs[0].velocity)
        return torch.tensor([getattr(auto, name) if getattr(c, name) == "auto" else [float(getattr(c, name))] *
                             plant.dof for c in configs], dtype=torch.float64)  # fmt: skip
    return _per_arm(configs, lambda c: getattr(c, name))[:, None]  # (B, 1): one gain per arm


def _summary(point: dict, key: str, mse: torch.Tensor, stopped: str | None, test_pd, test_mse, weight_error) -> dict:
    """A point's plain-data result from its (R, n) curve (the repetitions it finished:
    none if it stopped in the first)."""
    first = mse[0].tolist() if len(mse) else None
    last = mse[-1].tolist() if len(mse) else None
    ratio = None
    if stopped is None and first is not None and sum(first) > 0:
        ratio = (sum(last) / len(last)) / (sum(first) / len(first))
    return {
        "schema": SWEEP_SCHEMA, "key": key, "point": point, "stopped": stopped,
        "mse_first": first, "mse_final": last, "final_over_first": ratio,
        "stable": bool(stopped is None and ratio is not None and ratio <= STABLE_RATIO),
        "curve": mse.tolist(), "test_pd_mse": test_pd, "test_mse": test_mse, "weight_rel_error": weight_error,
    }  # fmt: skip


class _Report(RunCallback):
    """Reports each repetition's share of the batch's points to ``report(points)``."""

    def __init__(self, report: Callable[[float], object] | None, points: int, repetitions: int) -> None:
        self.report, self.share = report, points / repetitions

    def on_repetition_end(self, repetition: int, history) -> None:
        if self.report is not None:
            self.report(self.share)


def run_batch(spec: dict, report: Callable[[float], object] | None = None) -> list[dict]:
    """Run one batch of points; a pure function of ``spec`` (plain data: the
    :class:`SweepConfig` fields and the batch's points and keys), so that a local
    process and a Ray task give the same bits. Returns one result per point.

    ``report(points)``, if given, is called after every training repetition with the
    share of the batch's points that repetition stands for (for a progress bar). The
    caller's torch thread count and random state are as they were afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.random.fork_rng(devices=[]):
            return _run_spec(spec, report)
    finally:
        torch.set_num_threads(threads)


def _run_spec(spec: dict, report) -> list[dict]:
    sweep = SweepConfig(**spec["sweep"])
    points, keys = spec["points"], spec["keys"]
    configs = [sweep.config(p) for p in points]
    c0 = configs[0]
    t0 = time.perf_counter()
    results = _run_batched(sweep, points, keys, configs, _Report(report, len(points), c0.repetitions))
    wall = time.perf_counter() - t0
    for r in results:
        r["batch_size"], r["batch_wall_s"] = len(points), wall
    return results


def _run_batched(sweep: SweepConfig, points, keys, configs, progress: RunCallback) -> list[dict]:
    from felnn.builders import make_model_for, make_plant
    from felnn.control import BatchedPDController, FELController
    from felnn.learning import run
    from felnn.models import BasisInverseDynamics, BatchedMLP
    from felnn.optim import make_optimizer
    from felnn.plant import BatchedPlant

    c0, batch = configs[0], len(configs)
    plant = make_plant(c0)
    # Each arm follows its own seed's patterns (one pair per distinct seed).
    patterns = {}
    for p in points:
        seed = p["seed"] if sweep.perturbation else 0
        if seed not in patterns:
            patterns[seed] = _patterns(c0, plant, sweep.perturbation, seed)
    seeds = [p["seed"] if sweep.perturbation else 0 for p in points]
    train = [patterns[s][0] for s in seeds]
    test = [patterns[s][1] for s in seeds] if c0.test is not None else None
    if c0.model == "mlp":
        # Each network initialized under its own point's seed, as a run alone would be.
        nets = []
        for c in configs:
            torch.manual_seed(c.seed)
            nets.append(make_model_for(c, plant))
        model = BatchedMLP.stack(nets)
        if c0.rule == "adam":
            rule = torch.optim.Adam(model.parameters(), **c0.adam)
        else:
            rule = make_optimizer("paper", model.parameters(), tau=float(c0.mlp_tau), dt=c0.control_dt)
    else:
        model = BasisInverseDynamics(make_model_for(c0, plant).basis, batch=batch)
        # The normalizing scales come from the preset's own training pattern, the same
        # for every arm (a seed's offset must not change its learner's step sizes).
        rule = _batched_rule(configs, model, _patterns(c0, plant, 0.0, 0)[0])
    kp, kd = _gains(configs, plant, "kp"), _gains(configs, plant, "kd")

    def feedback():
        return BatchedPDController(kp, kd, c0.control_dt, plant.dof, batch, c0.velocity)

    arms = BatchedPlant(plant, batch=batch, payload=0.0)
    events = {}
    if c0.payload_at is not None:
        masses = _per_arm(configs, lambda c: c.payload_mass)
        events[c0.payload_at] = lambda p: p.attach_payload(masses)
    pd = feedback()
    history = run(arms, model, pd, train, c0.repetitions, rule, controller=FELController(model, pd, c0.feedback_delay),
                  events=events, callbacks=[progress])  # fmt: skip
    test_pd = test_mse = None
    if test is not None:
        test_pd = _evaluate(arms, None, feedback(), test, c0)
        test_mse = _evaluate(arms, model, feedback(), test, c0)
    truth = plant.true_weights() if c0.payload_at is None and c0.model == "basis" else None
    results = []
    for b, (point, key) in enumerate(zip(points, keys, strict=True)):
        weight_error = None
        if truth is not None and b not in history.stopped_arms:
            weight_error = [((w.detach()[b] - t).norm() / t.norm()).item() for w, t in zip(model.weights, truth,
                                                                                           strict=True)]  # fmt: skip
        mse = history.mse[:, b]
        stopped = history.stopped_arms.get(b)
        rows = mse if stopped is None else mse[torch.isfinite(mse).all(1)]
        results.append(_summary(point, key, rows, stopped,
                                None if test_pd is None else test_pd[b], None if test_mse is None else test_mse[b],
                                weight_error))  # fmt: skip
    plant.close()
    return results


def _evaluate(arms, model, pd, trajectory, cfg) -> list:
    """One repetition of ``trajectory`` from its start, no learning, payload removed:
    per arm, the mean square error per joint (None where the arm stopped)."""
    from felnn.control import FELController
    from felnn.learning import run

    arms.detach_payload()
    hist = run(arms, model, pd, trajectory, 1, None, controller=FELController(model, pd, cfg.feedback_delay))
    return [None if b in hist.stopped_arms else hist.mse[0, b].tolist() for b in range(arms.batch)]


# ------------------------------------------------------------------ the sweep
def _local_map(specs: list[dict], workers: int, report) -> Iterable[list[dict]]:
    """Each batch in this process (one worker) or in a pool of processes, whose
    repetition reports come back through a queue."""
    if workers == 1 or len(specs) == 1:
        for spec in specs:
            yield run_batch(spec, report)
        return
    ctx = get_context("spawn")
    with ctx.Manager() as manager, ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        queue = manager.Queue() if report is not None else None
        pending = {pool.submit(run_batch, s, None if queue is None else queue.put) for s in specs}
        try:
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                while queue is not None and not queue.empty():
                    report(queue.get())
                for fut in done:
                    yield fut.result()
        except BaseException:
            # A batch failed (or Ctrl-C): the queued ones are not started; what finished
            # is already cached.
            pool.shutdown(wait=True, cancel_futures=True)
            raise


def run_sweep(
    sweep: SweepConfig,
    *,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    use_cache: bool = True,
    progress: bool = False,
    retries: int = 3,
) -> dict:
    """Run every point not yet in the cache, then write the table, ``results.json`` and
    the plots; returns the summary.

    Args:
        sweep: What to run.
        backend: ``"local"`` (a process pool here) or ``"ray"`` (Ray tasks; needs
            ``pip install felnn[ray]``).
        workers: Local processes (default: all cores, at most one per batch).
        address: The Ray cluster (``"auto"``, ``"ray://host:10001"``); None starts or
            joins a local Ray instance.
        use_cache: Reuse points cached in ``<out>/points`` by the same code and config.
        progress: One progress bar over all points, with a count and an ETA.
        retries: Ray: how many times a task that died (worker or node lost) is retried.

    Raises:
        felnn.storage.RunLockedError: Another process runs a sweep in ``sweep.out``.
    """
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be a positive integer or None, got {workers!r}")
    out = Path(sweep.out)
    (out / "points").mkdir(parents=True, exist_ok=True)
    with RunLock(out):
        return _run_sweep(sweep, backend, workers, address, use_cache, progress, retries)


def _point_path(out: Path, key: str) -> Path:
    return out / "points" / f"{key}.json"


def _run_sweep(sweep, backend, workers, address, use_cache, progress, retries) -> dict:
    from felnn.sweep_report import summarize

    out = Path(sweep.out)
    points = sweep.points()
    keys = [sweep.key(p) for p in points]
    results: dict[str, dict] = {}
    todo = []
    for point, key in zip(points, keys, strict=True):
        cached = read_sealed_json(_point_path(out, key), "sweep point") if use_cache else None
        if cached is not None and cached.get("key") == key and cached.get("schema") == SWEEP_SCHEMA:
            results[key] = cached
        else:
            todo.append(point)
    reused = len(results)
    key_of = {json.dumps(p, sort_keys=True, default=str): k for p, k in zip(points, keys, strict=True)}
    fields = dataclasses.asdict(sweep)
    session = None
    if backend == "ray" and todo:
        from felnn.sweep_ray import RaySession

        session = RaySession(address)  # joined first: its CPUs decide how the groups are cut
    parts = session.cpus if session is not None else (workers or os.cpu_count() or 1)
    specs = [{"sweep": fields, "points": b, "keys": [key_of[json.dumps(p, sort_keys=True, default=str)] for p in b]}
             for b in sweep.batches(todo, parts)]  # fmt: skip
    bar = None
    if progress:
        from tqdm import tqdm

        # Over all points, the cached ones counted as done; running batches report each
        # repetition as its share of their points, so the ETA moves from the start.
        bar = tqdm(total=len(points), initial=reused, unit="point", desc="sweep", dynamic_ncols=True,
                   bar_format="{l_bar}{bar}| {n:.0f}/{total} [{elapsed}<{remaining}]")  # fmt: skip

    def report(share: float) -> None:
        bar.update(share)

    t0 = time.perf_counter()
    try:
        if session is not None:
            batches = session.map(run_batch, specs, retries=retries)
        else:
            batches = _local_map(specs, min(workers or os.cpu_count() or 1, max(len(specs), 1)),
                                 report if bar is not None else None)  # fmt: skip
        done = reused
        for batch_results in batches:
            for r in batch_results:
                write_sealed_json(_point_path(out, r["key"]), r)
                results[r["key"]] = r
            done += len(batch_results)
            if bar is not None:
                # A finished batch's points count in full (its evaluation, too).
                bar.update(max(0.0, done - bar.n))
    finally:
        if bar is not None:
            bar.close()
        if session is not None:
            session.close()
    summary = summarize(sweep, [results[k] for k in keys])
    summary.update(points_run=len(todo), points_reused=reused, batches=len(specs), wall_s=time.perf_counter() - t0,
                   backend=backend)  # fmt: skip
    atomic_write_json(out / "results.json", summary)
    return summary
