"""Command line: ``felnn run exp1|exp2|exp3|exp4 [options]``, ``felnn sweep exp2 --grid
tau=1,3,10 --seeds 10`` and ``felnn ablate [--quick]``.

Each prints a readable summary table when it is done (``--json``: the same as JSON, for
scripts); PyBullet's own prints never reach stdout.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

# Only light modules here: torch, PyBullet and the rest load inside main(), where a
# Ctrl-C during start-up is caught like any other.
from felnn.storage import CorruptFileError, RunLockedError, finite_json

_PRESETS = ("exp1", "exp2", "exp3", "exp4")


def _tau(text: str):
    if text == "table2":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"tau must be a positive number or 'table2', got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"tau must be positive, got {text!r}")
    return value


def _setting(text: str) -> tuple[str, str]:
    """``key=value``; the value is parsed later against the field's type."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set takes key=value, got {text!r}")
    key, value = text.split("=", 1)
    if not key.strip():
        raise argparse.ArgumentTypeError(f"--set takes key=value, got {text!r}")
    return key.strip(), value


def _parser() -> argparse.ArgumentParser:
    from felnn.ablation import CONDITIONS, LEARNERS
    from felnn.config import CONFIG_RULES

    p = argparse.ArgumentParser(
        prog="felnn",
        description="Feedback-error-learning experiments (Miyamoto et al. 1988)",
        epilog="exit codes: 0 done, 1 stopped (divergence, an unusable file, a busy folder), 2 bad input, 130 Ctrl-C",
    )
    from felnn import __version__

    p.add_argument("--version", action="version", version=f"felnn {__version__}")
    p.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    debug = argparse.ArgumentParser(add_help=False)
    debug.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show the full traceback")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run one of the paper's experiments", parents=[debug])
    r.add_argument("preset", choices=_PRESETS, help="the paper's experiment: gains, time constants and payload")
    r.add_argument("--repetitions", type=int, help="repetitions of the 6 s pattern (default 300)")
    r.add_argument("--logdir", help="output root (default runs)")
    r.add_argument("--name", help="run name (default: the preset)")
    r.add_argument("--model", choices=("basis", "mlp"), help="Table-1 basis (default) or the three-layer MLP")
    r.add_argument("--tau", type=_tau, help="time constant (s) or 'table2'")
    r.add_argument(
        "--robot", help="puma (default), iiwa, panda, or the path of a serial URDF; other arms use PD gains from "
        "PDController.for_plant and patterns designed for them"
    )  # fmt: skip
    r.add_argument("--rule", choices=CONFIG_RULES, help="learning rule (default paper)")
    r.add_argument("--train", choices=("training", "exciting", "test"), help="training trajectory")
    r.add_argument(
        "--set", type=_setting, action="append", default=[], metavar="KEY=VALUE",
        help="any ExperimentConfig field or rule option, parsed by its type, e.g. --set rls.forgetting=0.999 or "
        "--set payload_mass=0.5 (repeatable)",
    )  # fmt: skip
    r.add_argument("--seed", type=int, help="seed of torch and random (the MLP's initialization; default 0)")
    r.add_argument("--payload-at", type=int, dest="payload_at",
                   help="attach the payload before this repetition (Exp IV: 150)")  # fmt: skip
    r.add_argument("--checkpoint-every", type=int, dest="checkpoint_every",
                   help="repetitions between checkpoints (default 50)")  # fmt: skip
    r.add_argument("--no-resume", action="store_true", help="ignore an existing checkpoint and start over")
    r.add_argument("--no-figures", action="store_true", help="do not draw the PNG figures")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--json", action="store_true", help="print the summary as JSON instead of a table")

    a = sub.add_parser("ablate", help="every learner and baseline under Exp II/III gains, over seeds", parents=[debug])
    a.add_argument("--quick", action="store_true", help="the few-minute version (2 seeds, 6 + 3 repetitions)")
    a.add_argument("--learners", type=_names, help="comma-separated subset of " + ",".join(LEARNERS))
    a.add_argument("--conditions", type=_names, help="comma-separated subset of " + ",".join(CONDITIONS))
    a.add_argument("--seeds", type=int, help="seeds per (learner, condition) (default 5)")
    a.add_argument("--repetitions", type=int, help="training repetitions of the 6 s pattern (default 300)")
    a.add_argument("--payload-repetitions", type=int, dest="payload_repetitions",
                   help="repetitions after the payload is attached (default 50)")  # fmt: skip
    a.add_argument("--workers", type=int, help="processes (default: all cores)")
    a.add_argument("--logdir", help="output folder (default runs/ablation)")
    a.add_argument("--no-cache", action="store_true", help="rerun every job")
    a.add_argument("--quiet", action="store_true", help="no progress bar")
    a.add_argument("--json", action="store_true", help="print the summary as JSON instead of a table")

    s = sub.add_parser("sweep", help="a grid of config fields times seeds, run batched", parents=[debug])
    s.add_argument("preset", nargs="?", choices=_PRESETS, help="the experiment every point starts from (or --file)")
    s.add_argument("--grid", action="append", default=[], metavar="FIELD=V1,V2,...",
                   help="values of any ExperimentConfig field or rule option, e.g. --grid tau=1,3,10 --grid "
                   "rls.forgetting=0.999,0.9995 (repeatable; the points are the product)")  # fmt: skip
    s.add_argument("--seeds", type=int, help="seeds per grid cell (default 1)")
    s.add_argument(
        "--set",
        type=_setting,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a fixed setting of every point, e.g. --set rule=rls --set repetitions=50 (repeatable)",
    )
    s.add_argument("--file", help="a sweep file (JSON: experiment, grid, seeds, settings, perturbation, ...)")
    s.add_argument("--perturbation", type=float,
                   help="size (rad) of each seed's constant offset of the patterns (default 0: seeds differ only "
                   "where the config uses them, e.g. the MLP's initialization)")  # fmt: skip
    s.add_argument("--out", help="output folder (default runs/sweep-<preset>)")
    s.add_argument("--batch-size", type=int, dest="batch_size", help="at most this many arms per batch (default 1024)")
    s.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local process pool (default) or Ray tasks (pip install 'felnn[ray]')")  # fmt: skip
    s.add_argument("--address", help="Ray cluster address (default: a running local instance, or a new one)")
    s.add_argument("--workers", type=int, help="local processes (default: all cores)")
    s.add_argument("--no-cache", action="store_true", help="rerun every point")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--json", action="store_true", help="print the cells as JSON instead of a table")
    return p


def _sweep(args) -> int:
    from felnn.config import ExperimentConfig
    from felnn.sweep import SweepConfig, parse_grid, run_sweep

    try:
        settings = {ExperimentConfig.canonical_key(k): ExperimentConfig.parse_value(k, v) for k, v in args.set}
        grid = parse_grid(args.grid)
        given = {"seeds": args.seeds, "perturbation": args.perturbation, "out": args.out,
                 "batch_size": args.batch_size}  # fmt: skip
        if args.file:
            extra = {**({"experiment": args.preset} if args.preset else {}), **({"grid": grid} if grid else {})}
            sweep = SweepConfig.from_file(args.file, **given, **extra)
            if settings:
                sweep = SweepConfig(**{**sweep.__dict__, "settings": {**sweep.settings, **settings}})
        else:
            if args.preset is None:
                raise _BadInput("felnn sweep needs a preset (exp1 ... exp4) or --file")
            if not grid:
                raise _BadInput("felnn sweep needs at least one --grid FIELD=V1,V2,... (or a --file with a grid)")
            given["out"] = args.out or f"runs/sweep-{args.preset}"
            sweep = SweepConfig(
                args.preset, grid, settings=settings, **{k: v for k, v in given.items() if v is not None}
            )
    except (ValueError, TypeError) as e:
        raise _BadInput(str(e)) from e
    try:
        summary = run_sweep(sweep, backend=args.backend, workers=args.workers, address=args.address,
                            use_cache=not args.no_cache, progress=not args.quiet)  # fmt: skip
    except KeyboardInterrupt:
        return _interrupted_with_cache(Path(sweep.out) / "points", "points")
    footer = (f"{summary['points_run']} points run in {summary['batches']} batches ({summary['backend']}), "
              f"{summary['points_reused']} reused from the cache, {summary['wall_s']:.1f} s")  # fmt: skip
    return _report(args, Path(sweep.out), {k: summary[k] for k in ("cells", "points_run", "points_reused")}, footer)


def _interrupted_with_cache(cache: Path, what: str) -> int:
    print(f"\nfelnn: interrupted; finished {what} are cached in {cache}", file=sys.stderr)
    return 130


def _report(args, out: Path, fields: dict, footer: str) -> int:
    """Print ``<out>/table.md`` and ``footer``, or (``--json``) ``fields`` as JSON."""
    if args.json:
        print(json.dumps(finite_json({**fields, "outputs": str(out)}), indent=1))
        return 0
    print((out / "table.md").read_text())
    print(f"{footer}; outputs in {out}")
    return 0


def _names(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def _given(args, keys: tuple[str, ...]) -> dict:
    """The options among ``keys`` that were given on the command line."""
    return {k: getattr(args, k) for k in keys if getattr(args, k) is not None}


def _ablate(args) -> int:
    from felnn.ablation import AblationConfig, run_ablation

    overrides = _given(
        args, ("learners", "conditions", "seeds", "repetitions", "payload_repetitions", "workers", "logdir")
    )
    try:
        config = AblationConfig.quick(**overrides) if args.quick else AblationConfig(**overrides)
    except (ValueError, TypeError) as e:
        raise _BadInput(str(e)) from e
    try:
        summary = run_ablation(config, use_cache=not args.no_cache, progress=not args.quiet)
    except KeyboardInterrupt:
        return _interrupted_with_cache(Path(config.logdir) / "cache", "jobs")
    footer = f"{summary['jobs_run']} jobs run, {summary['jobs_reused']} reused from the cache"
    return _report(args, Path(config.logdir), {k: summary[k] for k in ("rows", "jobs_run", "jobs_reused")}, footer)


def _run(args) -> int:
    from felnn.config import ExperimentConfig
    from felnn.experiments import RunInterrupted, run_experiment

    overrides = _given(args, ("repetitions", "logdir", "name", "model", "tau", "rule", "train", "seed",
                              "payload_at", "checkpoint_every", "robot"))  # fmt: skip
    try:
        for key, text in args.set:
            value = ExperimentConfig.parse_value(key, text)
            overrides[ExperimentConfig.canonical_key(key)] = value
        if args.no_figures:
            overrides["figures"] = False
        config = ExperimentConfig.preset(args.preset, **overrides)
    except (ValueError, TypeError) as e:
        raise _BadInput(str(e)) from e
    try:
        res = run_experiment(config, resume=not args.no_resume, progress=not args.quiet)
    except RunInterrupted as e:
        if e.checkpoint is not None:
            print(
                f"\nfelnn: interrupted; checkpoint written to {e.checkpoint} (next repetition {e.next_repetition}); "
                "run the same command again to resume",
                file=sys.stderr,
            )
        else:
            print("\nfelnn: interrupted before anything was written", file=sys.stderr)
        return 130
    summary = {k: res[k] for k in ("mse_first", "mse_last", "mse_ratio", "stopped") if k in res}
    for k in ("test_mse_before", "test_mse_after", "payload", "weight_rel_error"):
        if k in res:
            summary[k] = res[k]
    if args.json:
        print(json.dumps(finite_json({**summary, "outputs": str(config.out_dir)}), indent=1))
    else:
        print(_summary_table(res))
        print(f"outputs in {config.out_dir}")
    if res.get("stopped") is not None:
        print(
            f"felnn: run stopped: {res['stopped']}; results.json and the checkpoint hold the last good repetition",
            file=sys.stderr,
        )
        return 1
    return 0


def _summary_table(res: dict) -> str:
    """The run's result as a readable table: tracking MSE per joint, before and after."""

    def cells(values, fmt="{:.3g}"):
        return " | ".join(fmt.format(v) for v in values) if values else "-"

    n = len(res.get("mse_first") or res.get("test_mse_before") or [0, 0, 0])
    head = "| | " + " | ".join(f"joint {j + 1}" for j in range(n)) + " |"
    lines = [head, "|---" * (n + 1) + "|"]
    rows = [("training MSE, first repetition (rad²)", res.get("mse_first")),
            ("training MSE, last repetition (rad²)", res.get("mse_last")),
            ("improvement (first / last)", res.get("mse_ratio")),
            ("test MSE, before learning (rad²)", res.get("test_mse_before")),
            ("test MSE, after learning (rad²)", res.get("test_mse_after")),
            ("weight error (norm of w - w_true over norm of w_true)", res.get("weight_rel_error"))]  # fmt: skip
    for label, values in rows:
        if values is not None:
            lines.append(f"| {label} | {cells(values)} |")
    done = res.get("repetitions_done")
    lines.append("")
    lines.append(f"{done} repetitions in {res.get('wall_time_s', 0.0):.1f} s" + (
        f"; stopped: {res['stopped']}" if res.get("stopped") else ""))  # fmt: skip
    payload = res.get("payload")
    if payload:
        from felnn.reports import RECOVERY_FACTOR

        back = payload["repetitions_to_recover"]
        tail = f"back within {RECOVERY_FACTOR:g}x after {back} repetitions" if back is not None else (
            "not back within the run")  # fmt: skip
        lines.append(f"payload: joint-2 MSE {payload['spike_ratio']:.2f}x when attached, {tail}")
    return "\n".join(lines)


class _BadInput(ValueError):
    """A command-line value that no config accepts."""


def _exit_codes() -> tuple:
    """Expected failures -> exit code: bad input 2; an unusable file or folder, or a
    busy one, 1. Anything else is unexpected (exit 1, reported as such)."""
    from felnn.config import ConfigMismatchError, InvalidConfigError

    return (
        (_BadInput, 2), (InvalidConfigError, 2), (ConfigMismatchError, 2),
        (CorruptFileError, 1), (RunLockedError, 1), (OSError, 1),
    )  # fmt: skip


def _load_parser() -> argparse.ArgumentParser | None:
    """The parser, whose construction imports torch and PyBullet: None if a Ctrl-C came
    meanwhile. Some of their import code catches KeyboardInterrupt and goes on, so a
    Ctrl-C here is recorded, not raised."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return _parser()
    pending = []
    old = signal.signal(signal.SIGINT, lambda signum, frame: pending.append(signum))
    try:
        parser = _parser()
    finally:
        signal.signal(signal.SIGINT, old)
    return None if pending else parser


def _interrupted(e: BaseException) -> bool:
    """Whether ``e`` is, or was raised while handling, a Ctrl-C."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def main(argv=None) -> int:
    """The ``felnn`` command; returns its exit code."""
    try:
        parser = _load_parser()
    except BaseException as e:
        if not _interrupted(e):
            raise
        parser = None
    if parser is None:
        print("\nfelnn: interrupted before anything was written", file=sys.stderr)
        return 130
    args = parser.parse_args(argv)
    handler = {"run": _run, "ablate": _ablate, "sweep": _sweep}[args.command]
    if getattr(args, "debug", False):
        return handler(args)
    try:
        return handler(args)
    except KeyboardInterrupt:
        print("\nfelnn: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # one clear line instead of a traceback; --debug shows it
        if _interrupted(e):
            print("\nfelnn: interrupted", file=sys.stderr)
            return 130
        code = next((c for kind, c in _exit_codes() if isinstance(e, kind)), None)
        kind = "error" if code is not None else f"unexpected {type(e).__name__}"
        text = " ".join(str(e).split()) or type(e).__name__
        print(f"felnn: {kind}: {text} (--debug shows the traceback)", file=sys.stderr)
        return 1 if code is None else code


def console_main() -> None:
    """Entry point of the ``felnn`` script and ``python -m felnn.cli``."""
    try:
        code = main()
    except KeyboardInterrupt:
        print("\nfelnn: interrupted", file=sys.stderr)
        code = 130
    # The work is done and reported: a Ctrl-C while Python shuts down changes nothing.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.exit(code)


if __name__ == "__main__":
    console_main()
