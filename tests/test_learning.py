import json

import pytest
import torch

import felnn
from felnn import BasisInverseDynamics, ExperimentConfig, FELOptimizer, PDController, PumaPlant
from felnn.cli import main as cli_main


def _weight_error(model, truth):
    return sum(((w.detach() - t).norm() / t.norm()).item() for w, t in zip(model.weights, truth)) / 3


def test_pd_only_run_is_periodic_and_deterministic(plant):
    tr = felnn.training_pattern()
    h1 = felnn.run(plant, None, PDController(60, 1.2), tr, 3)
    h2 = felnn.run(plant, None, PDController(60, 1.2), tr, 3)
    assert h1.mse.shape == (3, 3) and torch.equal(h1.mse, h2.mse)
    assert (h1.ms_ff == 0).all() and torch.allclose(h1.ms_total, h1.ms_fb)


def test_learning_moves_weights_toward_truth_and_cuts_mse():
    """A short run with a fast time constant on the persistently exciting pattern."""
    plant = PumaPlant()
    model = BasisInverseDynamics()
    opt = FELOptimizer(model.parameters(), tau=20.0)
    truth = plant.true_weights()
    e0 = _weight_error(model, truth)
    h = felnn.run(plant, model, PDController(60, 1.2), felnn.training_pattern(), 12, opt)
    assert h.stopped is None
    assert _weight_error(model, truth) < 0.8 * e0
    assert h.mse[-1, 1] < 0.5 * h.mse[0, 1]
    assert h.ms_fb[-1, 1] < h.ms_fb[0, 1] and h.ms_ff[-1, 1] > h.ms_ff[0, 1]
    plant.close()


def test_run_validates_inputs(plant):
    tr = felnn.training_pattern()
    two_joint = felnn.Trajectory.from_arrays(tr.q[:, :2], tr.qd[:, :2], tr.qdd[:, :2], tr.dt)
    with pytest.raises(ValueError, match="2 joints"):
        felnn.run(plant, None, PDController(1, 1), two_joint, 1)
    with pytest.raises(ValueError, match="repetitions"):
        felnn.run(plant, None, PDController(1, 1), tr, 0)


def test_divergence_stops_cleanly_without_nans():
    plant = PumaPlant()
    model = BasisInverseDynamics()
    opt = FELOptimizer(model.parameters(), tau=1e-4)  # far too fast: unstable
    h = felnn.run(plant, model, PDController(60, 1.2), felnn.training_pattern(), 20, opt)
    assert h.stopped is not None and ("diverged" in h.stopped or "non-finite" in h.stopped)
    assert torch.isfinite(h.mse).all()
    plant.close()


def test_mlp_general_path_runs(plant):
    torch.manual_seed(0)
    model = felnn.MLPInverseDynamics(hidden=8)
    opt = FELOptimizer(model.parameters(), tau=10.0)
    h = felnn.run(plant, model, PDController(60, 1.2), felnn.training_pattern(), 1, opt)
    assert h.mse.shape == (1, 3) and (h.ms_ff[0] > 0).all()


def test_fast_and_general_paths_agree_on_the_plant():
    tr = felnn.training_pattern()
    out = []
    for fast in (True, False):
        plant = PumaPlant()
        m = BasisInverseDynamics()
        felnn.run(plant, m, PDController(60, 1.2), tr, 2, FELOptimizer(m.parameters(), tau=100.0), fast=fast)
        out.append([w.detach().clone() for w in m.weights])
        plant.close()
    assert all(torch.equal(a, b) for a, b in zip(*out))


def test_config_rejects_unknown_keys_and_bad_values():
    with pytest.raises(ValueError, match="unknown config key.*'gain'"):
        ExperimentConfig.from_dict({"gain": 3})
    with pytest.raises(ValueError, match="unknown preset 'exp9'"):
        ExperimentConfig.preset("exp9")
    with pytest.raises(ValueError, match="tau must be positive, got -3"):
        ExperimentConfig.preset("exp1", tau=-3.0)
    assert ExperimentConfig.preset("exp4").payload_at == 150
    assert ExperimentConfig.preset("exp3").kp == 20.0
    assert ExperimentConfig.preset("exp2", name="mine").name == "mine"


def test_cli_rejects_negative_tau(capsys):
    with pytest.raises(SystemExit):
        cli_main(["run", "exp1", "--tau", "-5"])
    assert "-5" in capsys.readouterr().err


def _accumulator(logdir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return acc


def _tags(logdir):
    acc = _accumulator(logdir)
    return set(acc.Tags()["scalars"]), set(acc.Tags()["images"])


@pytest.mark.parametrize("preset", ["exp1", "exp2", "exp3", "exp4"])
def test_smoke_every_preset_through_the_cli(tmp_path, preset, capsys):
    args = ["run", preset, "--repetitions", "3", "--logdir", str(tmp_path), "--quiet"]
    if preset == "exp4":
        args += ["--payload-at", "2"]
    assert cli_main(args) == 0
    out = tmp_path / preset
    res = json.loads((out / "results.json").read_text())
    assert res["repetitions_done"] == 3 and len(res["weights"]) == 43
    scalars, images = _tags(out)
    expected = {f"tracking/rms_error_mrad/joint{j}" for j in (1, 2, 3)} | {"tracking/rms_error_mrad/mean"}
    expected |= {f"voltage/{v}_rms_V/{j}" for v in ("feedforward", "feedback", "total") for j in ("joint1", "mean")}
    # Weights by subsystem: joint 2's fifth Table-1 term is C23 qdd2 ... in a readable tag.
    expected |= {"weights/joint1/01_dd1", "weights/joint1/03_S2pow2_dd1", "weights/joint3/09_sig_d3"}
    assert expected <= scalars, sorted(scalars)[:20]
    assert sum(t.startswith("weights/") for t in scalars) == 43
    # The RMS error reads in mrad: joint 2's first repetition of Exp I is a few mrad, not 1e-5.
    acc = _accumulator(out)
    first = acc.Scalars("tracking/rms_error_mrad/joint2")[0].value
    assert first == pytest.approx(1e3 * res["mse"][0][1] ** 0.5, rel=1e-6) and 1 < first < 1000
    for name in ("mse", "fig8_training", "fig9_voltages", "fig10_test", "fig12_mean_squares"):
        assert (out / f"{name}.png").exists()
        assert f"figures/{name}" in images
    if preset == "exp4":
        assert (out / "fig11_payload.png").exists() and "payload" in res
    assert (out / "weights.md").read_text().count("\n") == 2 + 43
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ck["next_repetition"] == 3


def test_checkpoint_resume_equals_uninterrupted_run(tmp_path, monkeypatch):
    import felnn.experiments as ex

    cfg = dict(repetitions=5, checkpoint_every=2, figures=False, tau=100.0)
    full = ex.run_experiment(ExperimentConfig.preset("exp4", logdir=str(tmp_path / "a"), payload_at=3, **cfg))

    import felnn.learning as learning

    real_repetition = learning._Loop.repetition

    def interrupted_repetition(self, rep, *a, **k):
        if rep == 2:  # a Ctrl-C in the middle of repetition 2
            raise KeyboardInterrupt
        return real_repetition(self, rep, *a, **k)

    config_b = ExperimentConfig.preset("exp4", logdir=str(tmp_path / "b"), payload_at=3, **cfg)
    monkeypatch.setattr(learning._Loop, "repetition", interrupted_repetition)
    with pytest.raises(KeyboardInterrupt):
        ex.run_experiment(config_b)
    ck = torch.load(tmp_path / "b" / "exp4" / "checkpoint.pt", weights_only=True)
    assert ck["next_repetition"] == 2
    monkeypatch.setattr(learning._Loop, "repetition", real_repetition)
    resumed = ex.run_experiment(config_b)
    assert resumed["mse_joint2"] == full["mse_joint2"]
    assert resumed["ms_fb"] == full["ms_fb"]
    assert [w["learned"] for w in resumed["weights"]] == [w["learned"] for w in full["weights"]]
    assert resumed["test_mse_after"] == full["test_mse_after"]


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["exp1", "exp2", "exp3", "exp4"])
def test_full_length_experiment(tmp_path, preset):
    res = felnn.run_experiment(ExperimentConfig.preset(preset, logdir=str(tmp_path)))
    assert res["repetitions_done"] == 300 and res["stopped"] is None
    assert res["mse_last"][1] < res["mse_first"][1]


def test_cli_version_help_and_readable_or_json_summary(tmp_path, capsys):
    from felnn.cli import _parser

    with pytest.raises(SystemExit) as info:
        cli_main(["--version"])
    assert info.value.code == 0 and capsys.readouterr().out.strip() == f"felnn {felnn.__version__}"
    parser = _parser()
    subparsers = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, sub in subparsers.choices.items():
        for action in sub._actions:
            assert action.help, f"felnn {name} {action.option_strings or action.dest} has no help text"
    base = ["run", "exp1", "--repetitions", "2", "--logdir", str(tmp_path), "--quiet", "--no-figures"]
    assert cli_main(base) == 0
    out = capsys.readouterr().out
    assert "| training MSE, last repetition (rad²) |" in out and "argv[0]" not in out
    assert cli_main([*base, "--json", "--no-resume"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(summary["mse_last"]) == 3 and summary["outputs"] == str(tmp_path / "exp1")
    res = json.loads((tmp_path / "exp1" / "results.json").read_text())
    assert res["schema"] == felnn.experiments.RESULTS_SCHEMA and res["felnn_version"] == felnn.__version__
    assert len(res["mse"]) == 2 and len(res["mse"][0]) == 3


def test_ablate_shows_one_progress_bar_over_all_jobs(tmp_path, capsys):
    args = ["ablate", "--quick", "--learners", "pd", "--conditions", "exp2", "--seeds", "2", "--workers", "1",
            "--logdir", str(tmp_path)]  # fmt: skip
    assert cli_main(args) == 0
    err = capsys.readouterr().err
    assert "ablation" in err and "2/2" in err and "job" in err
    assert cli_main([*args, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["jobs_reused"] == 2 and summary["rows"][0]["learner"] == "pd"


def test_run_calls_its_callbacks_and_continues_a_history(plant):
    """Hooks see every repetition in order; run(history=) appends to the given history,
    and a hook that raises leaves the finished repetitions in it."""

    class Recorder(felnn.RunCallback):
        def __init__(self):
            self.calls = []

        def on_repetition_start(self, repetition, plant):
            self.calls.append(("start", repetition))

        def on_repetition_end(self, repetition, history):
            self.calls.append(("end", repetition, len(history)))
            if repetition == 3:
                raise KeyboardInterrupt

    tr = felnn.training_pattern()
    whole = felnn.run(plant, None, PDController(60, 1.2), tr, 4)
    history, pd = felnn.History(3), PDController(60, 1.2)  # one controller: its state carries over
    first = felnn.run(plant, None, pd, tr, 2, history=history)
    assert first is history and history.repetitions == [0, 1]
    rec = Recorder()
    with pytest.raises(KeyboardInterrupt):
        felnn.run(plant, None, pd, tr, 3, start_repetition=2, reset=False, history=history, callbacks=[rec])
    assert rec.calls == [("start", 2), ("end", 2, 3), ("start", 3), ("end", 3, 4)]
    assert history.repetitions == [0, 1, 2, 3] and torch.equal(history.mse, whole.mse)
    with pytest.raises(ValueError, match="history has 7 joints"):
        felnn.run(plant, None, PDController(60, 1.2), tr, 1, history=felnn.History(7))
    with pytest.raises(TypeError, match="RunCallback"):
        felnn.run(plant, None, PDController(60, 1.2), tr, 1, callbacks=[print])


def test_a_ctrl_c_in_the_last_repetition_still_writes_the_outputs(tmp_path, monkeypatch):
    """The first Ctrl-C asks to stop at the next repetition boundary: after the last
    repetition that is the end of the run, which writes its results as usual."""
    import felnn.experiments as ex
    import felnn.learning as learning

    config = ExperimentConfig.preset("exp2", repetitions=2, logdir=str(tmp_path), figures=False, test=None)
    real = learning._Loop.repetition

    def request_stop(self, rep, *a, **k):
        if rep == 1:
            import os
            import signal

            os.kill(os.getpid(), signal.SIGINT)
        return real(self, rep, *a, **k)

    monkeypatch.setattr(learning._Loop, "repetition", request_stop)
    res = ex.run_experiment(config)
    assert res["repetitions_done"] == 2 and (tmp_path / "exp2" / "results.json").exists()


def test_hparams_give_each_field_one_type_across_runs():
    """TensorBoard's parallel coordinates break on a field that is a number in one run and
    text in another: tau, payload_at and the gains are always text, options flattened."""
    configs = [ExperimentConfig.preset("exp1"), ExperimentConfig.preset("exp4"),
               ExperimentConfig.preset("exp2", rule="rls", robot="iiwa")]  # fmt: skip
    rows = [c.hparams() for c in configs]
    assert all(set(r) == set(rows[0]) for r in rows) and "name" not in rows[0] and "logdir" not in rows[0]
    for key in rows[0]:
        assert len({type(r[key]) for r in rows}) == 1, (key, [r[key] for r in rows])
    assert rows[2]["rls.forgetting"] == 0.9995 and rows[1]["payload_at"] == "150" and rows[0]["tau"] == "1000.0"
