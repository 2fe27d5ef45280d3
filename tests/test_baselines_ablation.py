"""Baselines in the FEL harness, the ablation command and its notebook."""

import json
import os
from pathlib import Path

import pytest
import torch

import felnn
from felnn import BasisInverseDynamics, FELOptimizer, PDController, PumaPlant
from felnn.ablation import AblationConfig, run_ablation, run_job
from felnn.baselines import ComputedTorque, direct_inverse_learning
from felnn.cli import main as cli_main
from felnn.trajectory import random_multisine

ROOT = Path(__file__).resolve().parents[1]


def test_computed_torque_tracks_to_the_plants_discretization():
    """The exact model leaves only the plant's own discretization (1 ms Euler steps under
    a 10 ms zero-order hold): 1e-5 of PD's error, and almost no feedback."""
    tr = felnn.training_pattern()
    with PumaPlant() as plant:
        pd = felnn.run(plant, None, PDController(60, 1.2), tr, 1)
        ct = ComputedTorque.from_plant(plant)
        h = felnn.run(plant, ct, PDController(60, 1.2), tr, 3)
    assert (h.mse[-1] < 1e-4 * pd.mse[0]).all()
    assert (h.ms_fb[-1] < 1e-3 * h.ms_ff[-1]).all()  # V_f near 0: the model does the work
    assert h.stopped is None


def test_computed_torque_model_is_frozen_at_construction():
    with PumaPlant() as plant:
        ct = ComputedTorque.from_plant(plant)
        q, qd, qdd = (torch.full((3,), 0.3, dtype=torch.float64) for _ in range(3))
        before = plant.inverse_dynamics(q, qd, qdd)
        plant.attach_payload(0.315)
        assert torch.equal(ct(q, qd, qdd), before)
        assert not torch.allclose(plant.inverse_dynamics(q, qd, qdd), before)


def test_pd_job_equals_the_pd_baseline_of_the_plant():
    """The ablation's PD row is the PD-only run of the plant, to the bit."""
    config = AblationConfig.quick(perturbation=0.0)
    job = run_job(config, "pd", "exp2", 0)
    with PumaPlant() as plant:
        ref = felnn.run(plant, None, PDController(60, 1.2), felnn.training_pattern(), 1).mse[0].tolist()
    assert job["pd_train_mse"] == ref
    assert job["train_rel"] == 1.0


def test_direct_inverse_learns_its_own_inverse_model_then_needs_a_mode_switch():
    tr = felnn.training_pattern()
    pd = PDController(60, 1.2)
    with PumaPlant() as plant:
        truth_v = plant.inverse_dynamics(tr.q, tr.qd, tr.qdd)
        model = BasisInverseDynamics()
        scales = model.subsystem_scales(tr.q, tr.qd, tr.qdd)
        opt = FELOptimizer(model.parameters(), tau=3.0, scales=list(scales))
        start_error = truth_v.norm(dim=0)
        learning = direct_inverse_learning(plant, model, pd, tr, 8, opt)
        pd_only = felnn.run(plant, None, pd, tr, 1).mse[0, 1]
        control = felnn.run(plant, model, pd, tr, 2)
    # Learning mode: the model is out of the loop, so tracking stays at PD's level.
    assert torch.allclose(learning.mse[:, 1], pd_only.expand(8), rtol=0.05)
    assert (learning.ms_ff == 0).all()
    # What it learned is the plant's inverse dynamics, measured on the desired movement.
    model_error = (model(tr.q, tr.qd, tr.qdd).detach() - truth_v).norm(dim=0) / start_error
    assert (model_error < 0.1).all(), model_error
    # Control mode: switched to the desired trajectory, it tracks.
    assert control.mse[-1, 1] < 0.1 * pd_only


def test_random_multisine_speeds_and_limits():
    rms = [0.7, 0.6, 0.5]
    limits = [(-2.6, 2.6)] * 3
    trajs = []
    for speed in (1.0, 2.0, 3.0):
        gen = torch.Generator().manual_seed(7)
        trajs.append(random_multisine(gen, rms, speed=speed, limits=limits))
    measured = trajs[0].qd.square().mean(0).sqrt()
    assert torch.allclose(measured, torch.tensor(rms, dtype=torch.float64), rtol=1e-3)
    for k, t in zip((2.0, 3.0), trajs[1:]):
        assert torch.allclose(t.qd.square().mean(0).sqrt(), k * measured, rtol=1e-3)
        # the same path: same range of angles
        assert torch.allclose(t.q.min(0).values, trajs[0].q.min(0).values, atol=1e-3)
    with pytest.raises(ValueError, match="speed must be positive, got -1"):
        random_multisine(torch.Generator(), rms, speed=-1.0)
    with pytest.raises(ValueError, match="outside"):
        random_multisine(torch.Generator().manual_seed(7), [5.0, 5.0, 5.0], limits=limits)


def test_ablation_config_rejects_bad_names():
    with pytest.raises(ValueError, match="unknown learner 'svm'"):
        AblationConfig(learners=("svm",))
    with pytest.raises(ValueError, match="unknown condition 'exp9'"):
        AblationConfig(conditions=("exp9",))
    with pytest.raises(ValueError, match="seeds must be a positive integer, got 0"):
        AblationConfig(seeds=0)


@pytest.fixture(scope="module")
def quick_ablation(tmp_path_factory):
    out = tmp_path_factory.mktemp("ablation")
    rc = cli_main(["ablate", "--quick", "--logdir", str(out), "--quiet"])
    assert rc == 0
    return out


def test_ablate_quick_writes_table_plots_and_cache(quick_ablation, capsys):
    out = quick_ablation
    for name in ("table.md", "rules.md", "generalization.md", "results.json", "learning_curves.png",
                 "generalization.png"):  # fmt: skip
        assert (out / name).exists(), name
    summary = json.loads((out / "results.json").read_text())
    config = AblationConfig.quick()
    n_jobs = len(config.learners) * len(config.conditions) * config.seeds
    assert len(list((out / "cache").glob("*.json"))) == n_jobs
    assert summary["jobs_run"] == n_jobs
    rows = {(r["learner"], r["condition"]): r for r in summary["rows"]}
    assert rows[("pd", "exp2")]["train_rel"]["mean"] == 1.0
    assert rows[("computed_torque", "exp2")]["train_rel"]["mean"] < 1e-3
    # A second run reuses every job.
    capsys.readouterr()
    assert cli_main(["ablate", "--quick", "--logdir", str(out), "--quiet"]) == 0
    assert "0 jobs run, 36 reused" in capsys.readouterr().out
    # A job whose settings changed is rerun, not reused.
    stale = out / "cache" / "pd-exp2-seed0.json"
    data = json.loads(stale.read_text())
    data["key"] = "something-else"
    stale.write_text(json.dumps(data))
    summary = run_ablation(AblationConfig.quick(logdir=str(out)))
    assert summary["jobs_run"] == 1


def test_ablation_notebook_executes(quick_ablation):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(ROOT / "notebooks" / "ablation.ipynb", as_version=4)
    os.environ["FELNN_ABLATION_DIR"] = str(quick_ablation)
    try:
        nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                resources={"metadata": {"path": str(ROOT / "notebooks")}}).execute()  # fmt: skip
    finally:
        del os.environ["FELNN_ABLATION_DIR"]
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors


@pytest.mark.slow
def test_full_length_rule_ablation(tmp_path):
    """The paper's rule against RLS at full length, 5 seeds (about 15 minutes)."""
    config = AblationConfig(learners=("basis", "basis_rls"), conditions=("exp2",), logdir=str(tmp_path))
    rows = {r["learner"]: r for r in run_ablation(config)["rows"]}
    assert rows["basis_rls"]["reps_to_10x"]["mean"] <= 2 and rows["basis"]["reps_to_10x"]["mean"] >= 20
    assert rows["basis_rls"]["stopped"] == []
