"""Reliability: bad input, interrupts, kills, corrupt files, concurrent runs, divergence.

The fault-injection trials themselves live in ``tests/fault_injection.py`` (a script
as well); here a short version of each runs in the default suite, and the full one
(50 SIGINT, 50 SIGKILL, 16 damaged checkpoints, 2 and 4 concurrent runs, every rule
diverging at four points) as a ``slow`` test.
"""

import json
import math
import os
import random
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch

import felnn
import felnn.builders as builders
import felnn.checkpointing as checkpointing
import felnn.experiments as ex
import felnn.learning as learning
from felnn import (
    BasisInverseDynamics,
    ExperimentConfig,
    FELController,
    FELOptimizer,
    MLPInverseDynamics,
    NLMSOptimizer,
    PDController,
    PumaPlant,
    RLSOptimizer,
    Trajectory,
    storage,
)
from felnn.ablation import AblationConfig, run_ablation
from felnn.cli import main as cli_main
from felnn.config import ConfigMismatchError
from felnn.experiments import RunInterrupted

sys.path.insert(0, str(Path(__file__).parent))
import fault_injection as fi

#: A short run: 4 repetitions, a checkpoint every 2, no test pattern, no figures.
SHORT = {"repetitions": 4, "checkpoint_every": 2, "test": None, "figures": False}


def _short(tmp_path, **overrides):
    return ExperimentConfig.preset("exp2", logdir=str(tmp_path), **{**SHORT, **overrides})


# ---------------------------------------------------------------------- bad input
def _config(**kw):
    return lambda: ExperimentConfig(**kw)


_CONFIG_CASES = [
    ("name", ""), ("name", "../../x"), ("name", "a/b"), ("name", "."), ("name", ".."), ("name", 3),
    ("kp", -1.0), ("kp", True), ("kp", "60"), ("kp", float("nan")), ("kd", -0.1), ("kd", float("inf")),
    ("tau", "fast"), ("tau", 0.0), ("tau", -3.0), ("tau", [[1.0, -2.0]]), ("tau", []), ("tau", True),
    ("repetitions", 0), ("repetitions", 2.5), ("repetitions", True), ("repetitions", "10"),
    ("payload_at", 0.5), ("payload_at", -1), ("payload_at", 400),
    ("payload_mass", -0.1), ("payload_mass", 1e6), ("payload_mass", "heavy"),
    ("model", "cnn"), ("mlp_hidden", 0), ("mlp_hidden", 3.5), ("mlp_tau", 0.0),
    ("rule", "sgd"), ("normalized", {"tau": -1.0}, "-1.0"), ("nlms", {"mu": 0.0}, "nlms.mu"),
    ("nlms", {"eps": -1.0}, "-1.0"), ("rls", {"forgetting": 0.0}, "rls.forgetting"), ("rls", {"forgetting": 1.5}, "1.5"),
    ("rls", {"delta": 0.0}, "rls.delta"), ("rls", {"regularized": "no"}, "'no'"), ("rls", {"forget": 0.9}, "'forget'"),
    ("rls", 0.9, "0.9"), ("adam", {"lr": 0}, "adam.lr"), ("seed", 1.5), ("seed", -1), ("seed", True),
    ("logdir", ""), ("train", "circle"), ("test", "circle"), ("checkpoint_every", 0), ("checkpoint_every", 2.0),
    ("physics_dt", 0.0), ("physics_dt", "0.001"), ("control_dt", -0.01), ("control_dt", 0.0015),
    ("feedback_delay", -1), ("feedback_delay", 1.5), ("velocity", "fast"), ("velocity", True),
    ("figures", "no"), ("figures", 1),
    ("physics_dt", 1e-12), ("control_dt", 5.0), ("control_dt", 0.007), ("kp", 1e200), ("kd", 1e9),
    ("tau", (1.0, 2.0)), ("tau", [[1.0]]),
]  # fmt: skip

_plant = {}


def _shared_plant():
    if "p" not in _plant:
        _plant["p"] = PumaPlant()
    return _plant["p"]


def _run_with(**kw):
    def call():
        plant = _shared_plant()
        args = {"model": None, "feedback": PDController(60, 1.2), "trajectory": felnn.training_pattern(),
                "repetitions": 1, **kw}  # fmt: skip
        positional = [args.pop(k) for k in ("model", "feedback", "trajectory", "repetitions")]
        return felnn.run(plant, *positional, **args)  # the rest as keywords

    return call


def _params():
    return list(BasisInverseDynamics().parameters())


def _traj_fn(t):
    return torch.stack([t, t, t], 1)


_API_CASES = [
    ("PumaPlant dof=3.0", lambda: PumaPlant(dof=3.0), "3.0"),
    ("PumaPlant dof=4", lambda: PumaPlant(dof=4), "dof=4"),
    ("PumaPlant physics_dt str", lambda: PumaPlant(physics_dt="0.001"), "'0.001'"),
    ("PumaPlant physics_dt<0", lambda: PumaPlant(physics_dt=-1e-3), "-0.001"),
    ("PumaPlant control_dt not multiple", lambda: PumaPlant(control_dt=0.0025), "0.0025"),
    ("PumaPlant encoder 0", lambda: PumaPlant(encoder_resolution=0.0), "encoder_resolution"),
    ("PumaPlant params", lambda: PumaPlant(params={"gear": 3}), "Puma260Params"),
    ("reset outside limits", lambda: _shared_plant().reset([0.0, 10.0, 0.0]), "10.0"),
    ("reset absurd speed", lambda: _shared_plant().reset(None, [1e30, 0.0, 0.0]), "1e+30"),
    ("reset shape", lambda: _shared_plant().reset([0.0, 0.0]), "shape (3,)"),
    ("reset nan", lambda: _shared_plant().reset([float("nan"), 0.0, 0.0]), "nan"),
    ("payload huge", lambda: _shared_plant().attach_payload(1e6), "1000000.0"),
    ("payload negative", lambda: _shared_plant().attach_payload(-1.0), "-1.0"),
    ("payload str", lambda: _shared_plant().attach_payload("1"), "'1'"),
    ("step shape", lambda: _shared_plant().step([1.0, 2.0]), "shape (3,)"),
    ("step nan", lambda: _shared_plant().step([float("nan"), 0.0, 0.0]), "nan"),
    ("PD kp<0", lambda: PDController(-1, 1), "-1"),
    ("PD kd length", lambda: PDController(1, [1, 2]), "[1, 2]"),
    ("PD dt=0", lambda: PDController(1, 1, dt=0), "dt"),
    ("PD velocity", lambda: PDController(1, 1, velocity="fast"), "'fast'"),
    ("run PD dt mismatch", _run_with(feedback=PDController(60, 1.2, dt=0.02)), "0.02"),
    ("run repetitions 0", _run_with(repetitions=0), "0"),
    ("run repetitions float", _run_with(repetitions=1.5), "1.5"),
    ("run trajectory dt", _run_with(trajectory=felnn.training_pattern(0.02)), "0.02"),
    ("run PD joints", _run_with(feedback=PDController(60, 1.2, n_joints=6)), "n_joints=6"),
    ("FELController delay", lambda: FELController(None, PDController(1, 1), -1), "-1"),
    ("trajectory cut", lambda: Trajectory.from_function(_traj_fn, duration=0.025, dt=0.01), "0.025"),
    ("trajectory duration str", lambda: Trajectory.from_function(_traj_fn, duration="1", dt=0.01), "'1'"),
    ("trajectory dt 0", lambda: Trajectory.from_function(_traj_fn, duration=1.0, dt=0.0), "dt"),
    ("MLP float32 weights, float64 input",
     lambda: MLPInverseDynamics(dtype=torch.float32)(*(torch.zeros(3, dtype=torch.float64),) * 3), "float64"),
    ("basis float32 weights, float64 input",
     lambda: BasisInverseDynamics(dtype=torch.float32)(*(torch.zeros(3, dtype=torch.float64),) * 3), "float64"),
    ("basis input shape", lambda: BasisInverseDynamics()(*(torch.zeros(2, dtype=torch.float64),) * 3), "(2,)"),
    ("basis integer input", lambda: BasisInverseDynamics()(*(torch.zeros(3, dtype=torch.int64),) * 3), "int64"),
    ("MLP hidden 0", lambda: MLPInverseDynamics(hidden=0), "0"),
    ("FEL tau str", lambda: FELOptimizer(_params(), tau="table2"), "'table2'"),
    ("FEL tau<0", lambda: FELOptimizer(_params(), tau=-1.0), "-1.0"),
    ("FEL dt=0", lambda: FELOptimizer(_params(), dt=0.0), "0.0"),
    ("FEL tau count", lambda: FELOptimizer(_params(), tau=[torch.ones(17)]), "1 entries"),
    ("FEL tau bool", lambda: FELOptimizer(_params(), tau=True), "True"),
    ("NLMS mu 0", lambda: NLMSOptimizer(_params(), mu=0.0), "0.0"),
    ("NLMS eps<0", lambda: NLMSOptimizer(_params(), eps=-1.0), "-1.0"),
    ("RLS regularized str", lambda: RLSOptimizer(_params(), regularized="no"), "'no'"),
    ("RLS forgetting", lambda: RLSOptimizer(_params(), forgetting=1.5), "1.5"),
    ("RLS delta 0", lambda: RLSOptimizer(_params(), delta=0.0), "0.0"),
    ("make_optimizer unknown", lambda: felnn.make_optimizer("sgd", _params()), "'sgd'"),
    ("make_model unknown", lambda: felnn.make_model("cnn"), "'cnn'"),
    ("symbolic sign_width", lambda: felnn.symbolic_basis(_shared_plant(), sign_width=0.0), "0.0"),
    ("ablation seeds", lambda: AblationConfig(seeds=0), "0"),
    ("ablation learner", lambda: AblationConfig(learners=("nope",)), "'nope'"),
    ("ablation speeds", lambda: AblationConfig(speeds=(0.0,)), "0.0"),
    ("config unknown key", lambda: ExperimentConfig.from_dict({"gain": 3}), "'gain'"),
    ("config rule/model", lambda: ExperimentConfig(rule="rls", model="mlp"), "'mlp'"),
    ("preset unknown", lambda: ExperimentConfig.preset("exp9"), "'exp9'"),
    ("parse bool", lambda: ExperimentConfig.parse_value("figures", "maybe"), "'maybe'"),
    ("parse int", lambda: ExperimentConfig.parse_value("seed", "1.5"), "'1.5'"),
    ("checkpoint of an object", lambda: storage.save_checkpoint(Path("/tmp/x.pt"), {"a": object()}), "object"),
    ("PumaPlant tiny physics_dt", lambda: PumaPlant(physics_dt=1e-300), "1e-300"),
    ("reset str", lambda: _shared_plant().reset("abc"), "'abc'"),
    ("set_state absurd speed",
     lambda: _shared_plant().set_state({**_shared_plant().get_state(), "qd": [0.0, 1e9, 0.0]}), "1000000000.0"),
    ("PD kp bool", lambda: PDController(True, 1.0), "True"),
    ("PD kp str", lambda: PDController("abc", 1.0), "'abc'"),
    ("PD kp huge", lambda: PDController(1e200, 1.0), "1e+200"),
    ("PD dt bool", lambda: PDController(1.0, 1.0, dt=True), "True"),
    ("PD dt str", lambda: PDController(1.0, 1.0, dt="0.01"), "'0.01'"),
    ("PD n_joints 0", lambda: PDController(1.0, 1.0, n_joints=0), "0"),
    ("PD n_joints float", lambda: PDController(1.0, 1.0, n_joints=2.5), "2.5"),
    ("FELController feedback None", lambda: FELController(None, None), "None"),
    ("run start_repetition<0", _run_with(start_repetition=-5), "-5"),
    ("run start_repetition str", _run_with(start_repetition="a"), "'a'"),
    ("run keep_traces", _run_with(keep_traces=(7,)), "[7]"),
    ("run fast str", _run_with(fast="no"), "'no'"),
    ("run reset str", _run_with(reset="no"), "'no'"),
    ("run optimizer str", _run_with(optimizer="x"), "'x'"),
    ("run model str", _run_with(model="x"), "'x'"),
    ("run events", _run_with(events={0: 5}), "5"),
    ("run_experiment dict", lambda: ex.run_experiment({"name": "x"}), "dict"),
    ("trajectory from_arrays dt str",
     lambda: Trajectory.from_arrays(torch.zeros(3, 3), torch.zeros(3, 3), torch.zeros(3, 3), dt="0.01"), "'0.01'"),
    ("trajectory from_arrays dt bool",
     lambda: Trajectory.from_arrays(torch.zeros(3, 3), torch.zeros(3, 3), torch.zeros(3, 3), dt=True), "True"),
    ("parse int underscores", lambda: ExperimentConfig.parse_value("seed", "1_0"), "'1_0'"),
    ("parse int unicode digit", lambda: ExperimentConfig.parse_value("seed", "\u0663"), "'\u0663'"),
    ("ablation no learners", lambda: AblationConfig(learners=()), "()"),
]  # fmt: skip


BAD_INPUT = [
    (f"config {c[0]}={c[1]!r}", _config(**{c[0]: c[1]}), c[2] if len(c) > 2 else repr(c[1])) for c in _CONFIG_CASES
] + _API_CASES


@pytest.mark.parametrize("case, call, needle", BAD_INPUT, ids=[c[0] for c in BAD_INPUT])
def test_bad_input_gives_a_clear_error_naming_the_value(case, call, needle):
    with pytest.raises((ValueError, TypeError)) as info:
        call()
    message = str(info.value)
    assert needle in message, f"{case}: {message!r} does not name {needle!r}"


def test_there_are_at_least_80_bad_input_cases():
    assert len(BAD_INPUT) >= 80


def test_a_run_validates_its_config_again(tmp_path):
    config = _short(tmp_path)
    config.repetitions = 0  # set after construction
    with pytest.raises(ValueError, match="repetitions must be an integer >= 1, got 0"):
        ex.run_experiment(config)


def test_the_pattern_periods_the_config_checks_are_the_patterns(tmp_path):
    from felnn.config import PATTERN_PERIODS

    for name, period in PATTERN_PERIODS.items():
        assert builders.PATTERNS[name]().duration == pytest.approx(period)


class _Shouting(PDController):
    """Finite but absurd feedback voltages, whose squares overflow."""

    def compute(self, *a, **k):
        return [1e200 * v for v in super().compute(*a, **k)]


def test_mean_squares_that_overflow_stop_the_run(plant):
    h = felnn.run(plant, None, _Shouting(60.0, 1.2), felnn.training_pattern(), 2)
    assert h.stopped is not None and "non-finite mean squares" in h.stopped and len(h) == 0


def test_cli_ablate_with_no_learners_is_bad_input(tmp_path, capsys):
    assert cli_main(["ablate", "--quick", "--learners", ",", "--logdir", str(tmp_path)]) == 2
    assert capsys.readouterr().err.startswith("felnn: error: learners must name at least one")


def test_a_damaged_sibling_run_costs_no_results(tmp_path):
    """Fig. 7 reads exp1's results.json beside exp2's: a damaged one is skipped."""
    (tmp_path / "exp1").mkdir()
    (tmp_path / "exp1" / "results.json").write_text('{"mse_joint2": 5}')
    res = ex.run_experiment(ExperimentConfig.preset("exp2", repetitions=1, test=None, logdir=str(tmp_path)))
    assert "fig7_exp1_vs_exp2.png" not in res["figures"]
    assert json.loads((tmp_path / "exp2" / "results.json").read_text())["figures"] == res["figures"]


_CLI_CASES = [
    (["--set", "kp=abc"], 2, "'abc'"),
    (["--set", "gain=1"], 2, "'gain'"),
    (["--set", "velocity=fast"], 2, "'fast'"),
    (["--set", "payload_at=0.5"], 2, "'0.5'"),
    (["--set", "name=../../x"], 2, "'../../x'"),
    (["--set", "name="], 2, "''"),
    (["--repetitions", "0"], 2, "0"),
    (["--set", "seed=1.5"], 2, "'1.5'"),
    (["--set", "rls.regularized=maybe"], 2, "'maybe'"),
    (["--set", "rls.forget=0.9"], 2, "'forget'"),
    (["--set", "sgd.lr=0.9"], 2, "'sgd'"),
    (["--set", "tau=[[1, 2]]"], 2, "[2]"),
    (["--set", "control_dt=0.0015"], 2, "0.0015"),
    (["--set", "payload_mass=-1"], 2, "-1.0"),
    (["--logdir", "/proc/felnn-not-here"], 1, "/proc/felnn-not-here"),
]


@pytest.mark.parametrize("extra, code, needle", _CLI_CASES, ids=[" ".join(c[0]) for c in _CLI_CASES])
def test_cli_bad_input_is_one_clear_line(tmp_path, capsys, extra, code, needle):
    args = ["run", "exp2", "--repetitions", "1", "--logdir", str(tmp_path), "--quiet", "--no-figures", *extra]
    assert cli_main(args) == code
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("felnn: error:") and needle in lines[0], err
    assert "Traceback" not in err


def test_cli_logdir_inside_a_file_is_one_clear_line(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert cli_main(["run", "exp1", "--repetitions", "1", "--logdir", str(tmp_path / "f"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("felnn: error:") and str(tmp_path / "f") in err and "Traceback" not in err


def test_cli_debug_shows_the_traceback(tmp_path):
    with pytest.raises(ValueError, match="'abc'"):
        cli_main(["run", "exp2", "--debug", "--set", "kp=abc", "--logdir", str(tmp_path)])


def test_set_values_are_parsed_by_the_field_type():
    assert ExperimentConfig.parse_value("velocity", "true") == "true"
    assert ExperimentConfig.parse_value("rls.regularized", "false") is False
    assert ExperimentConfig.parse_value("rls.forgetting", "0.999") == 0.999
    assert ExperimentConfig.parse_value("payload_at", "none") is None
    assert ExperimentConfig.parse_value("payload_at", "150") == 150
    assert ExperimentConfig.parse_value("tau", "table2") == "table2"
    assert ExperimentConfig.parse_value("tau", "100") == 100.0
    assert ExperimentConfig.parse_value("tau", "[[1, 2]]") == [[1, 2]]
    assert ExperimentConfig.parse_value("test", "null") is None
    assert ExperimentConfig.parse_value("name", "true") == "true"
    assert ExperimentConfig.parse_value("kp", "auto") == "auto" and ExperimentConfig.parse_value("kp", "20") == 20.0


# ---------------------------------------------------------------------- velocity
class _StillTachometer:
    """A plant whose tachometer reads zero: V_f must then be kp e + kd qd_d exactly."""

    def __init__(self, plant):
        self._plant = plant

    def __getattr__(self, name):
        return getattr(self._plant, name)

    def measure_velocity(self):
        return torch.zeros(self._plant.dof, dtype=torch.float64)


def test_true_velocity_uses_the_plants_measured_velocity(plant):
    traj = felnn.training_pattern()
    pd = PDController(60.0, 1.2, velocity="true")
    h = felnn.run(_StillTachometer(plant), None, pd, traj, 1, keep_traces=(0,))
    tr = h.traces[0]
    k = 7
    expect = 60.0 * (traj.q[k] - tr["q"][k]) + 1.2 * (traj.qd[k] - 0.0)
    assert torch.allclose(tr["v_fb"][k], expect, rtol=0, atol=1e-12)
    # With the real tachometer it tracks, and differs from the angle difference.
    real = felnn.run(plant, None, PDController(60.0, 1.2, velocity="true"), traj, 1)
    diff = felnn.run(plant, None, PDController(60.0, 1.2), traj, 1)
    assert real.stopped is None and not torch.equal(real.mse, diff.mse)
    assert real.mse[0, 1] < 0.01


def test_cli_velocity_true_runs(tmp_path):
    args = ["run", "exp2", "--repetitions", "1", "--logdir", str(tmp_path), "--quiet", "--no-figures",
            "--set", "velocity=true", "--set", "test=none"]  # fmt: skip
    assert cli_main(args) == 0
    assert json.loads((tmp_path / "exp2" / "results.json").read_text())["config"]["velocity"] == "true"


# ---------------------------------------------------------------------- identity and resume
def test_config_mismatch_lists_the_fields_and_names_no_resume(tmp_path, capsys):
    base = ["run", "exp2", "--repetitions", "2", "--logdir", str(tmp_path), "--quiet", "--no-figures",
            "--set", "test=none"]  # fmt: skip
    assert cli_main([*base, "--checkpoint-every", "1"]) == 0
    capsys.readouterr()
    assert cli_main([*base, "--set", "kp=20", "--set", "seed=3"]) == 2
    err = capsys.readouterr().err
    assert "kp: 60.0 in the checkpoint, 20.0 now" in err and "seed: 0" in err and "--no-resume" in err
    with pytest.raises(ConfigMismatchError) as info:
        ex.run_experiment(ExperimentConfig.preset("exp2", kp=20.0, repetitions=2, logdir=str(tmp_path), test=None))
    assert set(info.value.differences) == {"kp"}


def test_a_moved_run_folder_resumes_paths_and_switches_are_not_identity(tmp_path, monkeypatch):
    ref = ex.run_experiment(_short(tmp_path / "ref"))
    _interrupted_at(tmp_path / "a", 3)  # checkpoint at repetition 2
    (tmp_path / "b").mkdir()
    (tmp_path / "a" / "exp2").rename(tmp_path / "b" / "moved")
    calls = {"n": 0}
    _interrupting_repetition(monkeypatch, 0, lambda: None)
    counted = learning._Loop.repetition

    def counting(*a, **k):
        calls["n"] += 1
        return counted(*a, **k)

    monkeypatch.setattr(learning._Loop, "repetition", counting)
    moved = _short(tmp_path / "b", name="moved", figures=True, checkpoint_every=3)
    res = ex.run_experiment(moved)
    assert calls["n"] == 2  # repetitions 2 and 3 only: it resumed
    assert res["mse_joint2"] == ref["mse_joint2"] and res["repetitions_done"] == 4


# ---------------------------------------------------------------------- interrupts
def _interrupting_repetition(monkeypatch, at_call: int, action):
    """Run ``action`` as repetition number ``at_call`` (counting every repetition the
    process runs, a one-repetition test evaluation included) starts."""
    return _interrupting(monkeypatch, "repetition", at_call, action, module=learning._Loop)


def _interrupting(monkeypatch, name: str, at_call: int, action, module=ex):
    real = getattr(module, name)
    calls = {"n": 0}

    def wrapped(*a, **k):
        calls["n"] += 1
        if calls["n"] == at_call:
            action()
        return real(*a, **k)

    monkeypatch.setattr(module, name, wrapped)
    return real


def _raise_interrupt():
    raise KeyboardInterrupt


def test_interrupt_between_history_and_snapshot_resumes_exactly(tmp_path, monkeypatch):
    """A Ctrl-C after a repetition is added to the history but before the state is
    snapshotted used to leave a checkpoint one history row ahead of its state."""
    cfg = dict(repetitions=6, checkpoint_every=2, figures=False, payload_at=3)
    full = ex.run_experiment(ExperimentConfig.preset("exp4", logdir=str(tmp_path / "a"), **cfg))
    config_b = ExperimentConfig.preset("exp4", logdir=str(tmp_path / "b"), **cfg)
    # _snapshot call 1 is the start; call 4 comes right after repetition 2 joined the history.
    real = _interrupting(monkeypatch, "snapshot", 4, _raise_interrupt, module=checkpointing)
    with pytest.raises(RunInterrupted) as info:
        ex.run_experiment(config_b)
    ck, _ = storage.load_checkpoint(tmp_path / "b" / "exp4" / "checkpoint.pt")
    assert ck["next_repetition"] == len(ck["history"]["repetitions"]) == info.value.next_repetition
    monkeypatch.setattr(checkpointing, "snapshot", real)
    resumed = ex.run_experiment(config_b)
    assert resumed["mse_joint2"] == full["mse_joint2"] and len(resumed["mse_joint2"]) == 6
    assert resumed["payload"] == full["payload"]
    assert resumed["test_mse_after"] == full["test_mse_after"]


def test_one_sigint_finishes_the_repetition_and_checkpoints_it(tmp_path, monkeypatch):
    full = ex.run_experiment(_short(tmp_path / "a"))
    # Repetition call 2 is repetition 1: the signal arrives as it starts.
    real = _interrupting_repetition(monkeypatch, 2, lambda: os.kill(os.getpid(), signal.SIGINT))
    with pytest.raises(RunInterrupted) as info:
        ex.run_experiment(_short(tmp_path / "b"))
    assert info.value.next_repetition == 2  # repetition 1 was finished, not thrown away
    monkeypatch.setattr(learning._Loop, "repetition", real)
    assert ex.run_experiment(_short(tmp_path / "b"))["mse_joint2"] == full["mse_joint2"]


def test_double_sigint_stops_at_once_with_a_valid_checkpoint(tmp_path, monkeypatch):
    full = ex.run_experiment(_short(tmp_path / "a"))

    def twice():
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGINT)

    real = _interrupting_repetition(monkeypatch, 3, twice)
    with pytest.raises(RunInterrupted) as info:
        ex.run_experiment(_short(tmp_path / "b"))
    folder = tmp_path / "b" / "exp2"
    assert info.value.next_repetition == 2
    assert storage.load_checkpoint(folder / "checkpoint.pt")[0]["next_repetition"] == 2
    assert not list(folder.glob("*.tmp")) and not list(folder.glob(".*.tmp"))
    monkeypatch.setattr(learning._Loop, "repetition", real)
    assert ex.run_experiment(_short(tmp_path / "b"))["mse_joint2"] == full["mse_joint2"]


def test_sigint_during_start_up_says_only_what_is_true(tmp_path, monkeypatch, capsys):
    # The before-learning test evaluation is the first thing a run does.
    _interrupting(monkeypatch, "evaluate", 1, lambda: os.kill(os.getpid(), signal.SIGINT))
    args = ["run", "exp2", "--repetitions", "3", "--logdir", str(tmp_path), "--quiet", "--no-figures"]
    assert cli_main(args) == 130
    err = capsys.readouterr().err
    ckpt = tmp_path / "exp2" / "checkpoint.pt"
    assert "checkpoint written to" in err and ckpt.exists()
    assert storage.load_checkpoint(ckpt)[0]["next_repetition"] == 0


# ---------------------------------------------------------------------- subprocess faults
@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    return root, fi.make_reference(root, figures=False), fi.make_reference(root, figures=True)


def test_sigint_at_a_random_point_resumes_exactly(reference):
    root, plain, _ = reference
    held, lost, note = fi.interrupt_trial(root, plain, "int", signal.SIGINT, random.Random(3).uniform(2.5, 4.0),
                                          None, False)  # fmt: skip
    assert held and not lost, note


@pytest.mark.parametrize("fault", ["results.json:mid:SIGKILL", "checkpoint.pt#2:replace:SIGKILL"])
def test_sigkill_inside_a_file_write_loses_nothing(reference, fault):
    root, _, with_figures = reference
    held, lost, note = fi.interrupt_trial(root, with_figures, "kill", signal.SIGKILL, None, fault, True)
    assert held and not lost, note


@pytest.mark.parametrize("n", [2, 4])
def test_concurrent_runs_on_one_folder_one_runs_the_others_refuse(reference, n):
    root, _, _ = reference
    held, torn, note = fi.concurrency_trial(root, n, f"conc{n}")
    assert held and not torn, note


@pytest.mark.slow
def test_full_fault_injection(tmp_path):
    tally = fi.run_all(sigint=50, sigkill=50, corruption=16, seed=0, root=tmp_path)
    assert not tally.failures, tally.failures[:5]
    assert tally.totals()["lost"] == 0


# ---------------------------------------------------------------------- locks
def test_run_lock_refuses_a_second_holder_and_takes_over_a_stale_one(tmp_path):
    with storage.RunLock(tmp_path):
        with pytest.raises(storage.RunLockedError, match=f"PID {os.getpid()}"):
            storage.RunLock(tmp_path).acquire()
    (tmp_path / ".lock").write_text("999999999\n")  # a dead process
    with storage.RunLock(tmp_path):
        assert (tmp_path / ".lock").read_text().strip() == str(os.getpid())


# ---------------------------------------------------------------------- corruption
def _flip_a_bit_in_the_largest_tensor(path: Path) -> None:
    with zipfile.ZipFile(path) as z:
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    data = bytearray(path.read_bytes())
    header = info.header_offset
    name_len = int.from_bytes(data[header + 26 : header + 28], "little")
    extra_len = int.from_bytes(data[header + 28 : header + 30], "little")
    start = header + 30 + name_len + extra_len
    data[start + info.file_size // 2] ^= 0x10
    path.write_bytes(bytes(data))


_DAMAGE = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]),
    "empty": lambda p: p.write_bytes(b""),
    "garbage": lambda p: p.write_bytes(bytes(random.Random(0).randrange(256) for _ in range(2048))),
    "bit flip in a tensor": _flip_a_bit_in_the_largest_tensor,
}


def _interrupted_at(tmp_path, rep_calls: int):
    """A run stopped by Ctrl-C in repetition call ``rep_calls``: its checkpoints are there."""
    config = _short(tmp_path, checkpoint_every=1)
    real = learning._Loop.repetition
    calls = {"n": 0}

    def stop(*a, **k):
        calls["n"] += 1
        if calls["n"] == rep_calls:
            raise KeyboardInterrupt
        return real(*a, **k)

    learning._Loop.repetition = stop
    try:
        with pytest.raises(RunInterrupted):
            ex.run_experiment(config)
    finally:
        learning._Loop.repetition = real
    return config


@pytest.mark.parametrize("how", list(_DAMAGE))
def test_a_damaged_checkpoint_falls_back_to_the_previous_one(tmp_path, how):
    full = ex.run_experiment(_short(tmp_path / "ref", checkpoint_every=1))
    config = _interrupted_at(tmp_path, 4)
    path = config.out_dir / "checkpoint.pt"
    _DAMAGE[how](path)
    with pytest.warns(UserWarning, match="previous checkpoint"):
        res = ex.run_experiment(config)
    assert res["mse_joint2"] == full["mse_joint2"]
    assert [w["learned"] for w in res["weights"]] == [w["learned"] for w in full["weights"]]


@pytest.mark.parametrize("how", list(_DAMAGE))
def test_damaged_checkpoints_without_a_good_one_stop_clearly(tmp_path, capsys, how):
    config = _interrupted_at(tmp_path, 3)
    for p in (config.out_dir / "checkpoint.pt", config.out_dir / "checkpoint.prev.pt"):
        _DAMAGE[how](p)
    with pytest.raises(storage.CorruptFileError, match="--no-resume") as info:
        ex.run_experiment(config)
    assert "weights_only" not in str(info.value) and "checkpoint.pt" in str(info.value)
    args = ["run", "exp2", "--repetitions", "4", "--checkpoint-every", "1", "--logdir", config.logdir, "--quiet",
            "--no-figures", "--set", "test=none"]  # fmt: skip
    assert cli_main(args) == 1
    err = capsys.readouterr().err
    assert err.startswith("felnn: error:") and "Traceback" not in err
    assert cli_main([*args, "--no-resume"]) == 0


def test_a_damaged_latest_checkpoint_never_replaces_a_good_previous_one(tmp_path):
    path = tmp_path / "checkpoint.pt"
    storage.save_checkpoint(path, {"step": 1, "w": torch.ones(3)})
    storage.save_checkpoint(path, {"step": 2, "w": torch.ones(3) * 2})
    _flip_a_bit_in_the_largest_tensor(path)
    with pytest.warns(UserWarning, match="previous checkpoint"):
        assert storage.load_checkpoint(path)[0]["step"] == 1
    storage.save_checkpoint(path, {"step": 3, "w": torch.ones(3) * 3})
    assert storage.load_checkpoint(storage.previous_checkpoint(path))[0]["step"] == 1
    # The same contents again (a Ctrl-C right after a periodic checkpoint) keep the previous one.
    storage.save_checkpoint(path, {"step": 3, "w": torch.ones(3) * 3})
    assert storage.load_checkpoint(storage.previous_checkpoint(path))[0]["step"] == 1
    storage.save_checkpoint(path, {"step": 4, "w": torch.ones(3) * 4})
    assert storage.load_checkpoint(storage.previous_checkpoint(path))[0]["step"] == 3


def test_checkpoints_load_with_weights_only_and_hold_their_digest(tmp_path):
    ex.run_experiment(_short(tmp_path))
    raw = torch.load(tmp_path / "exp2" / "checkpoint.pt", weights_only=True)
    assert raw["format"] == storage.CHECKPOINT_FORMAT and len(raw["sha256"]) == 64
    assert raw["next_repetition"] == 4


_ABLATION = {"learners": ("pd",), "conditions": ("exp2",), "seeds": 1, "workers": 1}


_BAD_CACHE = {
    "empty list": lambda good: b"[]",
    "missing fields": lambda good: json.dumps({"key": json.loads(good)["key"]}).encode(),
    "bad utf-8": lambda good: b"\xff\xfe\x00garbage",
    "NaN": lambda good: good.replace('"train_rel": 1.0', '"train_rel": NaN').encode(),
    "truncated": lambda good: good[: len(good) // 2].encode(),
    "empty file": lambda good: b"",
    # One flipped bit that still parses: a digit of a number becomes another digit.
    "bit flip": lambda good: good.replace('"train_rel": 1.0', '"train_rel": 1.1').encode(),
}


@pytest.mark.parametrize("how", list(_BAD_CACHE))
def test_a_bad_ablation_cache_entry_is_recomputed_with_a_warning(tmp_path, how):
    config = AblationConfig.quick(logdir=str(tmp_path), **_ABLATION)
    first = run_ablation(config)
    path = next((tmp_path / "cache").glob("*.json"))
    good = path.read_text()
    assert '"train_rel": 1.0' in good
    path.write_bytes(_BAD_CACHE[how](good))
    with pytest.warns(UserWarning, match=str(path.name)):
        again = run_ablation(config)
    assert again["jobs_run"] == 1
    redone = json.loads(path.read_text())
    assert {k: v for k, v in redone.items() if k not in ("wall_s", "sha256")} == {
        k: v for k, v in json.loads(good).items() if k not in ("wall_s", "sha256")
    }
    assert again["rows"][0]["train_rel"] == first["rows"][0]["train_rel"]


def test_a_tampered_generated_module_is_never_imported(tmp_path):
    plant = _shared_plant()
    basis = felnn.symbolic_basis(plant, cache_dir=tmp_path)
    path = basis.path
    assert path.name.split(".")[-2] == storage.sha256_file(path)
    path.write_text(path.read_text() + "\nraise SystemExit('tampered code ran')\n")
    with pytest.warns(UserWarning, match="content hash"):
        again = felnn.symbolic_basis(plant, cache_dir=tmp_path)
    assert again.sizes == basis.sizes and storage.sha256_file(again.path) == again.path.name.split(".")[-2]


def test_the_cache_is_per_user_and_private(tmp_path, monkeypatch):
    monkeypatch.delenv(storage.CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    folder = storage.cache_dir("basis")
    assert folder == tmp_path / "xdg" / "felnn" / "basis"
    assert (folder.stat().st_mode & 0o777) == 0o700 and ((folder.parent.stat().st_mode & 0o777) == 0o700)
    shared = tmp_path / "shared"
    shared.mkdir(mode=0o777)
    os.chmod(shared, 0o777)
    (shared / "urdf").mkdir(mode=0o777)
    os.chmod(shared / "urdf", 0o777)
    monkeypatch.setenv(storage.CACHE_ENV, str(shared))
    storage.cache_dir("urdf")
    # A root the user chose keeps its mode; felnn's own subfolder is made private.
    assert (shared.stat().st_mode & 0o777) == 0o777 and (shared / "urdf").stat().st_mode & 0o777 == 0o700
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        other = tmp_path / "other"
        other.mkdir(mode=0o700)
        os.chown(other, 12345, -1)
        monkeypatch.setenv(storage.CACHE_ENV, str(other))
        with pytest.raises(PermissionError, match="another user"):
            storage.cache_dir()


def test_a_damaged_urdf_in_the_cache_is_rewritten_not_loaded(tmp_path, monkeypatch):
    monkeypatch.setenv(storage.CACHE_ENV, str(tmp_path))
    PumaPlant().close()
    (urdf,) = (tmp_path / "urdf").glob("*.urdf")
    good = urdf.read_bytes()
    urdf.write_text("<robot name='broken'>")
    plant = PumaPlant()
    plant.close()
    assert urdf.read_bytes() == good


# ---------------------------------------------------------------------- divergence
def test_the_run_that_crashed_with_index_error_writes_consistent_results(tmp_path, capsys):
    """A fast normalized rule that diverges used to crash writing its results."""
    args = ["run", "exp2", "--rule", "normalized", "--set", "normalized.tau=0.01", "--repetitions", "5", "--logdir",
            str(tmp_path), "--quiet"]  # fmt: skip
    assert cli_main(args) == 1
    held, note = fi._consistent_after_divergence(tmp_path / "exp2", 1, "first")
    assert held, note
    res = json.loads((tmp_path / "exp2" / "results.json").read_text())
    assert res["stopped"] and res["repetitions_done"] < 5
    assert "run stopped" in capsys.readouterr().err


@pytest.mark.parametrize("rule", ["paper", "normalized", "nlms", "rls", "adam"])
def test_forced_divergence_leaves_results_consistent_with_the_checkpoint(tmp_path, rule):
    tally = fi.Tally()
    fi.divergence_trials(tmp_path, tally, rules=(rule,))
    assert tally.rows["divergence"]["tried"] == 4 and not tally.failures, tally.failures


def test_weights_that_blow_up_leave_no_nan_on_disk(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    config = ExperimentConfig.preset("exp2", rule="nlms", nlms={"mu": 2.0}, repetitions=20, logdir=str(tmp_path))
    res = ex.run_experiment(config)
    assert res["stopped"] is not None
    held, note = fi._consistent_after_divergence(config.out_dir, 1, "weights")
    assert held, note
    acc = EventAccumulator(str(config.out_dir))
    acc.Reload()
    for tag in acc.Tags()["scalars"]:
        assert all(math.isfinite(e.value) for e in acc.Scalars(tag)), tag


def test_the_fault_script_runs_as_a_script(tmp_path):
    proc = subprocess.run([sys.executable, str(Path(fi.__file__)), "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "--sigkill" in proc.stdout


def test_the_command_line_starts_without_torch_so_ctrl_c_is_caught_early():
    """Everything heavy loads inside main(), under its Ctrl-C handler."""
    code = "import sys, felnn.cli; print('torch' in sys.modules, 'pybullet' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout
    assert out.split() == ["False", "False"]
