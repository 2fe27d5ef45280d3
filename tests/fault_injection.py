"""Fault injection: interrupts, kills, corrupt files, concurrent runs and divergence.

Every trial runs the real command line (``python -m felnn.cli run ...``) in a
subprocess, or the library in-process where a fault is forced by a wrapped plant,
and checks three things against an uninterrupted reference run of the same config:

- the trial *held*: the failure was detected and reported clearly (an exit code and a
  one-line message, never a traceback), and a rerun recovered;
- the resumed run is bitwise equal to the reference (``results.json`` without its
  wall time, and every tensor of the final checkpoint);
- no earlier output was *lost*: the good files that were there before the fault
  (``results.json``, a loadable checkpoint) are still there and still good after it.

Usage::

    python tests/fault_injection.py                  # 50 SIGINT + 50 SIGKILL + the rest
    python tests/fault_injection.py --sigint 5 --sigkill 5 --out runs/faults.json

``tests/test_reliability.py`` runs a short version in the default suite and the full
one as a ``slow`` test.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from felnn import storage

#: The run every trial uses: short, with a checkpoint every 2 repetitions and the test
#: pattern on, so that interrupts land in training, in evaluation and in file writes.
RUN_ARGS = ("run", "exp2", "--rule", "rls", "--repetitions", "6", "--checkpoint-every", "2", "--quiet")

#: Files a kill is aimed at while they are being written.
WRITE_TARGETS = ("checkpoint.pt", "results.json", "weights.md", "mse.png", "fig8_training.png")


def felnn_cli(args, *, env=None, timeout: float = 300.0) -> subprocess.CompletedProcess:
    """Run ``python -m felnn.cli ARGS`` to completion."""
    return subprocess.run(
        [sys.executable, "-m", "felnn.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


def comparable(results: dict) -> dict:
    """``results.json`` without what legitimately differs between equal runs: the wall
    time, and the run's name and folder."""
    out = {k: v for k, v in results.items() if k != "wall_time_s"}
    out["config"] = {k: v for k, v in results["config"].items() if k not in ("name", "logdir")}
    return out


def read_results(folder: Path) -> dict | None:
    """Strict JSON (no NaN), or None if missing or unreadable."""
    try:
        return json.loads((folder / "results.json").read_text(), parse_constant=_no_constant)
    except (OSError, ValueError):
        return None


def _no_constant(name):
    raise ValueError(f"non-finite number {name} in results.json")


def checkpoint_tensors(folder: Path) -> dict:
    """The verified final checkpoint, flattened to name -> value."""
    data, _ = storage.load_checkpoint(folder / "checkpoint.pt")
    flat = {}

    def walk(prefix, v):
        if isinstance(v, dict):
            for k in v:
                walk(f"{prefix}/{k}", v[k])
        elif isinstance(v, (list, tuple)):
            for i, x in enumerate(v):
                walk(f"{prefix}/{i}", x)
        else:
            flat[prefix] = v

    walk("", {k: v for k, v in data.items() if k != "config"})
    return flat


def same_checkpoint(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, torch.Tensor):
            if not (isinstance(y, torch.Tensor) and x.dtype == y.dtype and torch.equal(x, y)):
                return False
        elif x != y:
            return False
    return True


def no_traceback(proc: subprocess.CompletedProcess) -> bool:
    return "Traceback" not in proc.stderr and "Traceback" not in proc.stdout


class Tally:
    """Counts per kind of trial: tried, held, outputs lost."""

    def __init__(self) -> None:
        self.rows: dict[str, dict] = {}
        self.failures: list[str] = []

    def add(self, kind: str, held: bool, lost: bool, note: str = "") -> None:
        row = self.rows.setdefault(kind, {"tried": 0, "held": 0, "lost": 0})
        row["tried"] += 1
        row["held"] += bool(held)
        row["lost"] += bool(lost)
        if not held or lost:
            self.failures.append(f"{kind}: {note}")

    def totals(self) -> dict:
        return {k: sum(r[k] for r in self.rows.values()) for k in ("tried", "held", "lost")}

    def table(self) -> str:
        lines = ["| faults | cases tried | cases held | outputs lost |", "|---|---|---|---|"]
        for kind, r in self.rows.items():
            lines.append(f"| {kind} | {r['tried']} | {r['held']} | {r['lost']} |")
        t = self.totals()
        lines.append(f"| all | {t['tried']} | {t['held']} | {t['lost']} |")
        return "\n".join(lines)


# ---------------------------------------------------------------------- reference
def make_reference(root: Path, figures: bool) -> tuple[Path, dict, dict]:
    name = "ref_fig" if figures else "ref"
    args = [*RUN_ARGS, "--logdir", str(root), "--name", name] + ([] if figures else ["--no-figures"])
    proc = felnn_cli(args)
    if proc.returncode != 0:
        raise RuntimeError(f"the reference run failed: {proc.stderr}")
    folder = root / name
    return folder, comparable(read_results(folder)), checkpoint_tensors(folder)


def _trial_folder(root: Path, reference: Path, name: str) -> Path:
    """A run folder holding a finished earlier run: its outputs must survive the fault."""
    folder = root / name
    shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(reference, folder, ignore=shutil.ignore_patterns(".lock", "events.*"))
    return folder


def _earlier_outputs_intact(folder: Path, ref_results: dict) -> bool:
    res = read_results(folder)
    if res is None or comparable(res) != ref_results:
        return False
    try:
        return storage.load_checkpoint(folder / "checkpoint.pt") is not None
    except storage.CorruptFileError:
        return False


# ---------------------------------------------------------------------- interrupts
def interrupt_trial(root: Path, ref, name: str, sig: int, delay: float | None, fault: str | None, figures: bool):
    """Start a run over an earlier finished one (``--no-resume``), hit it with ``sig``
    after ``delay`` s (or inside a file write, ``fault``), then resume it."""
    reference, ref_results, ref_ck = ref
    folder = _trial_folder(root, reference, name)
    args = [*RUN_ARGS, "--logdir", str(root), "--name", name] + ([] if figures else ["--no-figures"])
    env = {**os.environ, storage.FAULT_ENV: fault} if fault else dict(os.environ)
    proc = subprocess.Popen(
        [sys.executable, "-m", "felnn.cli", *args, "--no-resume"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    if delay is not None:
        time.sleep(delay)
        if proc.poll() is None:
            proc.send_signal(sig)
    out, err = proc.communicate(timeout=300)
    finished_anyway = proc.returncode == 0
    clean_exit = proc.returncode in (0, 130, -signal.SIGKILL) and "Traceback" not in err
    if proc.returncode == -signal.SIGINT:
        # Ctrl-C in the first milliseconds, before felnn's code runs: Python ends the
        # process itself. Held if nothing was touched (checked below).
        clean_exit = "Traceback" not in err or "KeyboardInterrupt" in err.splitlines()[-1]
    if sig == signal.SIGINT and proc.returncode == 130:
        # The message may only claim a checkpoint that exists.
        claims = "checkpoint written to" in err
        clean_exit &= (not claims) or (folder / "checkpoint.pt").exists()
    intact = _earlier_outputs_intact(folder, ref_results) if not finished_anyway else True
    resumed = felnn_cli(args)
    res = read_results(folder)
    exact = (
        resumed.returncode == 0
        and res is not None
        and comparable(res) == ref_results
        and same_checkpoint(checkpoint_tensors(folder), ref_ck)
    )
    note = f"rc={proc.returncode} delay={delay} fault={fault} resumed rc={resumed.returncode} {resumed.stderr[-300:]}"
    return clean_exit and exact, not intact, note


# ---------------------------------------------------------------------- corruption
def _flip_bit(path: Path, rng: random.Random) -> None:
    data = bytearray(path.read_bytes())
    i = rng.randrange(len(data))
    data[i] ^= 1 << rng.randrange(8)
    path.write_bytes(bytes(data))


def _damage(path: Path, how: str, rng: random.Random) -> None:
    if how == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: rng.randrange(1, len(data))])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "garbage":
        path.write_bytes(bytes(rng.randrange(256) for _ in range(4096)))
    elif how == "bit flip":
        _flip_bit(path, rng)
    else:
        raise ValueError(how)


def checkpoint_corruption_trial(root: Path, ref, name: str, how: str, both: bool, rng: random.Random):
    """Interrupt a run (so that it must resume), damage its checkpoint (and with
    ``both`` the previous one too), and rerun: it resumes exactly from the previous
    checkpoint, or stops with exit 1 and one clear line; --no-resume then recovers."""
    reference, ref_results, ref_ck = ref
    folder = root / name
    shutil.rmtree(folder, ignore_errors=True)
    args = [*RUN_ARGS, "--logdir", str(root), "--name", name, "--no-figures"]
    # Killed while writing its third checkpoint: checkpoint.pt holds repetition 4 and
    # checkpoint.prev.pt repetition 2.
    felnn_cli([*args, "--repetitions", "6"], env={storage.FAULT_ENV: "checkpoint.pt#3:replace:SIGKILL"})
    if not (folder / "checkpoint.pt").exists():
        return False, False, "no checkpoint to damage"
    _damage(folder / "checkpoint.pt", how, rng)
    if both and storage.previous_checkpoint(folder / "checkpoint.pt").exists():
        _damage(storage.previous_checkpoint(folder / "checkpoint.pt"), how, rng)
    rerun = felnn_cli(args)
    ok_message = no_traceback(rerun)
    if rerun.returncode == 0:
        held = ok_message and comparable(read_results(folder)) == ref_results
        held &= same_checkpoint(checkpoint_tensors(folder), ref_ck)
    else:
        held = ok_message and rerun.returncode == 1 and "checkpoint" in rerun.stderr
        again = felnn_cli([*args, "--no-resume"])
        held &= again.returncode == 0 and comparable(read_results(folder)) == ref_results
    return held, False, f"{how} both={both}: rc={rerun.returncode} {rerun.stderr[-300:]}"


# ---------------------------------------------------------------------- concurrency
def concurrency_trial(root: Path, n: int, name: str):
    """``n`` identical runs started at once on one folder: one runs, the rest refuse."""
    folder = root / name
    shutil.rmtree(folder, ignore_errors=True)
    args = [*RUN_ARGS, "--logdir", str(root), "--name", name, "--no-figures"]
    procs = [
        subprocess.Popen([sys.executable, "-m", "felnn.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
        for _ in range(n)
    ]  # fmt: skip
    outs = [(p, *p.communicate(timeout=300)) for p in procs]
    codes = sorted(p.returncode for p, _, _ in outs)
    refused = [err for p, _, err in outs if p.returncode != 0]
    clear = all("in use by another felnn run" in e and "PID" in e and "Traceback" not in e for e in refused)
    events = list(folder.glob("events.out.tfevents.*"))
    torn = read_results(folder) is None
    try:
        storage.load_checkpoint(folder / "checkpoint.pt")
    except storage.CorruptFileError:
        torn = True
    held = codes == [0] + [1] * (n - 1) and clear and len(events) <= 2 and not torn
    return held, torn, f"codes={codes} events={len(events)} refused={refused[:1]}"


# ---------------------------------------------------------------------- divergence
def divergence_trials(root: Path, tally: Tally, rules=("paper", "normalized", "nlms", "rls", "adam")) -> None:
    """For every rule, force a divergence at the first, a middle and the last
    repetition and in the test evaluation (an arm whose angle becomes NaN); each run
    must exit 1 with results.json consistent with the checkpoint and no NaN on disk."""
    import felnn.experiments as ex
    from felnn.cli import main as cli_main

    reps = 3
    steps = len(felnn_training_pattern())
    for rule in rules:
        for where, (plant_index, at_step) in {
            "first repetition": (0, steps // 2),
            "middle repetition": (0, steps + steps // 2),
            "last repetition": (0, (reps - 1) * steps + steps // 2),
            "test evaluation": (2, 100),
        }.items():
            made = {"n": 0}
            real = ex.make_plant

            def faulty(config, _at=at_step, _index=plant_index, _made=made, _real=real):
                plant = _real(config)
                index = _made["n"]
                _made["n"] += 1
                return _NanAfter(plant, _at) if index == _index else plant

            name = f"div_{rule}_{where.split()[0]}"
            folder = root / name
            shutil.rmtree(folder, ignore_errors=True)
            model = "mlp" if rule == "adam" else "basis"
            args = ["run", "exp2", "--rule", rule, "--model", model, "--repetitions", str(reps), "--logdir",
                    str(root), "--name", name, "--quiet"]  # fmt: skip
            ex.make_plant = faulty
            try:
                code = cli_main(args)
            finally:
                ex.make_plant = real
            held, note = _consistent_after_divergence(folder, code, where)
            tally.add("divergence", held, False, f"{rule} {where}: {note}")


def felnn_training_pattern():
    from felnn.trajectory import training_pattern

    return training_pattern()


class _NanAfter:
    """A plant whose measured angles become NaN after ``at`` control steps."""

    def __init__(self, plant, at: int) -> None:
        self._plant, self._at, self._n = plant, at, 0

    def __getattr__(self, name):
        return getattr(self._plant, name)

    def step_list(self, voltage):
        q = self._plant.step_list(voltage)
        self._n += 1
        return [float("nan")] * len(q) if self._n >= self._at else q

    def step(self, voltage):
        return torch.tensor(self.step_list(torch.as_tensor(voltage).tolist()), dtype=torch.float64)


def _consistent_after_divergence(folder: Path, code: int, where: str) -> tuple[bool, str]:
    res = read_results(folder)
    if res is None:
        return False, "no strict results.json"
    if code != 1 or not res.get("stopped"):
        return False, f"exit {code}, stopped={res.get('stopped')!r}"
    ck, _ = storage.load_checkpoint(folder / "checkpoint.pt")
    if ck["next_repetition"] != res["repetitions_done"] or len(ck["history"]["repetitions"]) != res["repetitions_done"]:
        return False, f"checkpoint at {ck['next_repetition']}, results at {res['repetitions_done']}"
    if res["mse_joint2"] != ck["history"]["mse"][:, 1].tolist():
        return False, "MSE curve differs from the checkpoint's"
    if "weights" in res:
        learned = [r["learned"] for r in res["weights"]]
        stored = [x for k in sorted(ck["model"]) for x in ck["model"][k].tolist()]
        if learned != stored:
            return False, "weights differ from the checkpoint's"
    tensors = [t for t in _tensors(ck) if t.is_floating_point()]
    if not all(torch.isfinite(t).all() for t in tensors):
        return False, "non-finite tensor in the checkpoint"
    if "nan" in (folder / "weights.md").read_text().lower() if (folder / "weights.md").exists() else False:
        return False, "NaN in weights.md"
    return True, "ok"


def _tensors(value):
    if isinstance(value, torch.Tensor):
        yield value
    elif isinstance(value, dict):
        for v in value.values():
            yield from _tensors(v)
    elif isinstance(value, (list, tuple)):
        for v in value:
            yield from _tensors(v)


# ---------------------------------------------------------------------- main
def run_all(sigint: int, sigkill: int, corruption: int, seed: int, root: Path | None = None) -> Tally:
    rng = random.Random(seed)
    root = Path(root or tempfile.mkdtemp(prefix="felnn-faults-"))
    tally = Tally()
    plain = make_reference(root, figures=False)
    with_figures = make_reference(root, figures=True)
    t0 = time.perf_counter()
    felnn_cli([*RUN_ARGS, "--logdir", str(root), "--name", "timing", "--no-figures"])
    span = time.perf_counter() - t0
    for i in range(sigint):
        ok, lost, note = interrupt_trial(root, plain, f"int{i}", signal.SIGINT, rng.uniform(0.2, span), None, False)
        tally.add("SIGINT at a random time", ok, lost, note)
    for i in range(sigkill):
        if i % 2 == 0:
            ok, lost, note = interrupt_trial(
                root, plain, f"kill{i}", signal.SIGKILL, rng.uniform(0.2, span), None, False
            )
            tally.add("SIGKILL at a random time", ok, lost, note)
        else:
            target = rng.choice(WRITE_TARGETS)
            fault = f"{target}:{rng.choice(('mid', 'replace'))}:SIGKILL"
            ok, lost, note = interrupt_trial(root, with_figures, f"kill{i}", signal.SIGKILL, None, fault, True)
            tally.add("SIGKILL inside a file write", ok, lost, note)
    hows = ("truncated", "empty", "garbage", "bit flip")
    for i in range(corruption):
        how = hows[i % len(hows)]
        ok, lost, note = checkpoint_corruption_trial(root, plain, f"cor{i}", how, both=(i // len(hows)) % 2 == 1,
                                                     rng=rng)  # fmt: skip
        tally.add("corrupt checkpoint", ok, lost, note)
    for n in (2, 4):
        ok, torn, note = concurrency_trial(root, n, f"conc{n}")
        tally.add(f"{n} concurrent runs", ok, torn, note)
    divergence_trials(root, tally)
    return tally


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sigint", type=int, default=50, help="SIGINT trials at random times")
    p.add_argument("--sigkill", type=int, default=50, help="SIGKILL trials (half at random times, half in writes)")
    p.add_argument("--corruption", type=int, default=16, help="damaged-checkpoint trials")
    p.add_argument("--seed", type=int, default=0, help="seed of the random fault points")
    p.add_argument("--out", help="write the counts as JSON here")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    tally = run_all(args.sigint, args.sigkill, args.corruption, args.seed)
    print(tally.table())
    print(f"{time.perf_counter() - t0:.0f} s")
    for f in tally.failures:
        print("FAILED", f)
    if args.out:
        storage.atomic_write_json(args.out, {"rows": tally.rows, "totals": tally.totals(), "failures": tally.failures})
    return 0 if not tally.failures else 1


if __name__ == "__main__":
    sys.exit(main())
