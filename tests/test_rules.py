"""The FEL rule family: normalized subsystems, NLMS and RLS against textbook updates,
and on the plant against the paper's rule."""

import json

import numpy as np
import pytest
import torch
from conftest import random_states

import felnn
from felnn import BasisInverseDynamics, FELOptimizer, NLMSOptimizer, PDController, PumaPlant, RLSOptimizer
from felnn.experiments import TABLE2_TAU, ExperimentConfig, run_experiment
from felnn.optim import make_optimizer


def _vector_problem(gen, m=5, steps=40):
    """A linear neuron y = f . w_true; the 'feedback' is the a-priori error."""
    w_true = torch.randn(m, generator=gen, dtype=torch.float64)
    fs = torch.randn(steps, m, generator=gen, dtype=torch.float64) * torch.tensor([3.0, 1.0, 0.1, 2.0, 0.5])[:m]
    return w_true, fs


def _drive(opt, w, w_true, fs):
    for f in fs:
        e = (f @ w_true - f @ w.detach()).item()
        w.grad = f * (-e)  # the FEL gradient: -f V_f
        opt.step(features=[f])


def test_nlms_matches_the_textbook_update(rng):
    w_true, fs = _vector_problem(rng)
    s = torch.tensor([2.0, 1.0, 0.2, 1.5, 0.4], dtype=torch.float64)
    w = torch.nn.Parameter(torch.zeros(5, dtype=torch.float64))
    _drive(NLMSOptimizer([w], mu=0.3, eps=0.1, scales=[s]), w, w_true, fs)
    # textbook NLMS on z = f / s, u = s * w, written in numpy
    u = np.zeros(5)
    sn, wt = s.numpy(), w_true.numpy()
    for f in fs.numpy():
        z = f / sn
        e = f @ wt - z @ u
        u = u + 0.3 * z * e / (0.1 + z @ z)
    np.testing.assert_allclose(w.detach().numpy(), u / sn, rtol=1e-12)


def test_rls_matches_the_textbook_update_and_identifies(rng):
    """Plain exponentially weighted RLS, in covariance form, written in numpy."""
    w_true, fs = _vector_problem(rng, steps=60)
    w = torch.nn.Parameter(torch.zeros(5, dtype=torch.float64))
    lam, delta = 0.98, 1e6
    _drive(RLSOptimizer([w], forgetting=lam, delta=delta, regularized=False), w, w_true, fs)
    wn, P = np.zeros(5), delta * np.eye(5)
    for f in fs.numpy():
        k = P @ f / (lam + f @ P @ f)
        wn = wn + k * (f @ w_true.numpy() - f @ wn)
        P = (P - np.outer(k, f @ P)) / lam
    np.testing.assert_allclose(w.detach().numpy(), wn, rtol=1e-8)
    assert torch.allclose(w.detach(), w_true, rtol=1e-4)  # exact data, weak prior: RLS identifies


def test_regularized_rls_matches_its_information_form_by_hand(rng):
    w_true, fs = _vector_problem(rng, steps=60)
    s = torch.tensor([2.0, 1.0, 0.2, 1.5, 0.4], dtype=torch.float64)
    w = torch.nn.Parameter(torch.zeros(5, dtype=torch.float64))
    lam, delta = 0.95, 0.5
    _drive(RLSOptimizer([w], forgetting=lam, delta=delta, scales=[s]), w, w_true, fs)
    u, R, sn = np.zeros(5), np.eye(5) / delta, s.numpy()
    for f in fs.numpy():
        z = f / sn
        e = f @ w_true.numpy() - z @ u
        R = lam * R + (1 - lam) / delta * np.eye(5) + np.outer(z, z)
        u = u + np.linalg.solve(R, z * e)
    np.testing.assert_allclose(w.detach().numpy(), u / sn, rtol=1e-9)


def test_regularized_rls_covariance_stays_bounded_without_excitation():
    w = torch.nn.Parameter(torch.zeros(4, dtype=torch.float64))
    plain = torch.nn.Parameter(torch.zeros(4, dtype=torch.float64))
    opt = RLSOptimizer([w], forgetting=0.9, delta=1.0)
    opt_plain = RLSOptimizer([plain], forgetting=0.9, delta=1.0, regularized=False)
    f = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)  # excites one direction only
    for _ in range(100):
        for p, o in ((w, opt), (plain, opt_plain)):
            p.grad = f * 0.0
            o.step(features=[f])
    eig = torch.linalg.eigvalsh(opt.covariance(w))
    assert eig.max().item() <= 1.0 + 1e-12 and torch.isfinite(eig).all()
    # Plain forgetting winds up: 0.9^-100 = 3.8e4 in the unexcited directions.
    assert torch.linalg.eigvalsh(opt_plain.covariance(plain)).max().item() > 1e4


@pytest.mark.parametrize("tau", [700.0, "table2"])
def test_normalized_with_unit_scales_equals_the_plain_rule_exactly(rng, tau):
    tau_arg = tau if tau != "table2" else [torch.tensor(t, dtype=torch.float64) for t in TABLE2_TAU]
    plain_m, norm_m, fast_m = BasisInverseDynamics(), BasisInverseDynamics(), BasisInverseDynamics()
    plain = FELOptimizer(plain_m.parameters(), tau=tau_arg)
    ones = [torch.ones(s, dtype=torch.float64) for s in plain_m.sizes]
    normed = FELOptimizer(norm_m.parameters(), tau=tau_arg, scales=ones)
    fast = FELOptimizer(fast_m.parameters(), tau=tau_arg, scales=ones).basis_updater(list(fast_m.weights))
    q, qd, qdd = random_states(rng, 25)
    feats = plain_m.features(q, qd, qdd)
    for k in range(25):
        fk = tuple(f[k] for f in feats)
        v = torch.randn(3, generator=rng, dtype=torch.float64)
        for m, opt in ((plain_m, plain), (norm_m, normed)):
            m.fel_gradients_(fk, v)
            opt.step()
        fast(fk, v.tolist())
    for a, b, c in zip(plain_m.weights, norm_m.weights, fast_m.weights):
        assert torch.equal(a, b) and torch.equal(a, c) and (a != 0).any()


def test_normalized_step_is_plain_step_over_scale_squared(rng):
    m = BasisInverseDynamics()
    q, qd, qdd = random_states(rng, 200)
    scales = m.subsystem_scales(q, qd, qdd)
    feats = m.features(q, qd, qdd)
    assert all(torch.allclose(s, f.square().mean(0).sqrt()) for s, f in zip(scales, feats))
    opt = FELOptimizer(m.parameters(), tau=3.0, scales=list(scales))
    fk = tuple(f[0] for f in feats)
    v = [0.5, -0.2, 0.1]
    m.fel_gradients_(fk, v)
    opt.step()
    for w, f, s, vj in zip(m.weights, fk, scales, v):
        assert torch.allclose(w.detach(), 0.01 / 3.0 * f * vj / s**2, rtol=1e-14)


@pytest.mark.parametrize("rule", ["nlms", "rls"])
def test_step_with_features_equals_the_fast_path(rng, rule):
    a, b = BasisInverseDynamics(), BasisInverseDynamics()
    q, qd, qdd = random_states(rng, 30)
    scales = list(a.subsystem_scales(q, qd, qdd))
    opt_a = make_optimizer(rule, a.parameters(), scales=scales)
    update = make_optimizer(rule, b.parameters(), scales=scales).basis_updater(list(b.weights))
    feats = a.features(q, qd, qdd)
    for k in range(30):
        fk = tuple(f[k] for f in feats)
        v = torch.randn(3, generator=rng, dtype=torch.float64)
        opt_a.zero_grad()
        felnn.fel_backward(a.forward_features(fk), v)
        opt_a.step(features=list(fk))
        update(fk, v.tolist())
    assert all(torch.equal(x, y) for x, y in zip(a.weights, b.weights))


def test_rules_validate_their_hyperparameters():
    m = BasisInverseDynamics()
    with pytest.raises(ValueError, match="mu: -0.1"):
        NLMSOptimizer(m.parameters(), mu=-0.1)
    with pytest.raises(ValueError, match="eps: -1"):
        NLMSOptimizer(m.parameters(), eps=-1)
    with pytest.raises(ValueError, match="forgetting factor: 1.5"):
        RLSOptimizer(m.parameters(), forgetting=1.5)
    with pytest.raises(ValueError, match="delta: 0"):
        RLSOptimizer(m.parameters(), delta=0)
    with pytest.raises(ValueError, match=r"scales\[2\]"):
        FELOptimizer(m.parameters(), scales=[torch.ones(17), torch.ones(16), -torch.ones(10)])
    with pytest.raises(ValueError, match="unknown rule 'lbfgs'"):
        make_optimizer("lbfgs", m.parameters())
    with pytest.raises(ValueError, match="needs scales"):
        make_optimizer("normalized", m.parameters(), tau=1.0)
    opt = NLMSOptimizer(m.parameters())
    for w in m.weights:
        w.grad = torch.zeros_like(w)
    with pytest.raises(ValueError, match="needs features"):
        opt.step()
    with pytest.raises(ValueError, match="rule 'rls' needs the basis model"):
        ExperimentConfig(rule="rls", model="mlp")
    with pytest.raises(ValueError, match=r"rls.forgetting must be in"):
        ExperimentConfig(rule="rls", rls={"forgetting": 0.0})


def test_rls_needs_a_linear_model_in_run(plant):
    torch.manual_seed(0)
    mlp = felnn.MLPInverseDynamics(hidden=4)
    opt = RLSOptimizer([p for p in mlp.parameters() if p.ndim == 1])
    with pytest.raises(ValueError, match="linear-in-weights"):
        felnn.run(plant, mlp, PDController(60, 1.2), felnn.training_pattern(), 1, opt)


def _reps_to(history, pd_mse, factor):
    hit = (history.mse[:, 1] <= pd_mse / factor).nonzero()
    return int(hit[0]) + 1 if len(hit) else None


def test_fast_rules_beat_the_papers_rule_on_the_plant():
    """Exp II gains on the training pattern: repetitions to a 10x cut of joint-2 MSE."""
    tr = felnn.training_pattern()
    pd = PDController(60, 1.2)
    with PumaPlant() as plant:
        pd_mse = felnn.run(plant, None, pd, tr, 1).mse[0, 1].item()
    reps = {}
    for rule, n in (("paper", 40), ("normalized", 6), ("nlms", 6), ("rls", 6)):
        config = ExperimentConfig.preset("exp2", rule=rule)
        model = BasisInverseDynamics()
        opt = felnn.make_learning_rule(config, model, tr)
        with PumaPlant() as plant:
            h = felnn.run(plant, model, pd, tr, n, opt, keep_traces=())
        assert h.stopped is None
        reps[rule] = _reps_to(h, pd_mse, 10)
    assert reps["paper"] is not None and reps["paper"] >= 20
    for rule in ("normalized", "nlms", "rls"):
        assert reps[rule] is not None and reps[rule] * 5 <= reps["paper"], reps


@pytest.mark.parametrize(
    "rule, settings",
    [
        ("normalized", {"normalized": {"tau": 0.2}}),
        ("nlms", {"nlms": {"mu": 2.0}}),
        ("rls", {"rls": {"forgetting": 0.9, "delta": 10.0}}),
    ],
)
def test_unstable_settings_stop_cleanly_with_outputs_kept(tmp_path, rule, settings):
    config = ExperimentConfig.preset(
        "exp2", rule=rule, repetitions=20, logdir=str(tmp_path), figures=False, test=None, **settings
    )
    res = run_experiment(config)
    assert res["stopped"] is not None and ("diverged" in res["stopped"] or "non-finite" in res["stopped"])
    assert res["repetitions_done"] < 20
    assert all(np.isfinite(res["mse_joint2"]))
    assert (tmp_path / "exp2" / "results.json").exists()
    ck = torch.load(tmp_path / "exp2" / "checkpoint.pt", weights_only=True)
    assert all(torch.isfinite(t).all() for t in ck["model"].values())


@pytest.mark.parametrize("rule", ["paper", "normalized", "nlms", "rls", "adam"])
def test_cli_runs_each_rule_and_checkpoints_its_state(tmp_path, rule):
    from felnn.cli import main as cli_main

    args = ["run", "exp2", "--rule", rule, "--repetitions", "2", "--logdir", str(tmp_path), "--name", f"r_{rule}",
            "--quiet", "--no-figures", "--set", "nlms.mu=0.02", "--train", "exciting"]  # fmt: skip
    assert cli_main(args) == 0
    res = json.loads((tmp_path / f"r_{rule}" / "results.json").read_text())
    assert (
        res["config"]["rule"] == rule and res["config"]["nlms"]["mu"] == 0.02 and res["config"]["train"] == "exciting"
    )
    ck = torch.load(tmp_path / f"r_{rule}" / "checkpoint.pt", weights_only=True)
    if rule == "rls":
        assert all(s["R"].shape == (n, n) for s, n in zip(ck["optimizer"]["state"].values(), (17, 16, 10)))


def test_cli_rejects_a_bad_setting(capsys):
    from felnn.cli import main as cli_main

    assert cli_main(["run", "exp2", "--set", "rls.forgetting=1.5", "--repetitions", "1"]) == 2
    assert "rls.forgetting must be in (0, 1], got 1.5" in capsys.readouterr().err


def test_the_flat_option_names_still_work_with_a_warning(tmp_path, capsys):
    from felnn.cli import main as cli_main

    with pytest.warns(FutureWarning, match="'rls_forgetting' is now rls.forgetting"):
        config = ExperimentConfig.from_dict({"rule": "rls", "rls_forgetting": 0.99, "nlms_mu": 0.1})
    assert config.rls["forgetting"] == 0.99 and config.rls["delta"] == 0.03 and config.nlms["mu"] == 0.1
    # A checkpoint written with the flat names is the same run as the grouped config.
    saved = {k: v for k, v in config.to_dict().items() if k not in ("rls", "nlms")}
    saved.update(rls_forgetting=0.99, rls_delta=0.03, rls_regularized=True, nlms_mu=0.1, nlms_eps=1.0)
    assert config.differences(saved) == {}
    assert config.differences({**saved, "rls_delta": 0.3}) == {
        "rls": ({"forgetting": 0.99, "delta": 0.3, "regularized": True}, config.rls)
    }
    with pytest.warns(FutureWarning):
        assert cli_main(["run", "exp2", "--set", "rls_forgetting=1.5", "--repetitions", "1"]) == 2
    assert "rls.forgetting must be in (0, 1], got 1.5" in capsys.readouterr().err


def test_regularization_is_what_keeps_low_forgetting_rls_stable():
    """Forgetting 0.98 (a 0.5 s memory): plain RLS winds up in the weakly excited
    directions and the arm diverges; forgetting towards the prior, it learns."""
    tr = felnn.training_pattern()
    with PumaPlant() as plant:
        pd_mse = felnn.run(plant, None, PDController(60, 1.2), tr, 1).mse[0, 1]
    out = {}
    for regularized in (True, False):
        config = ExperimentConfig.preset("exp2", rule="rls", rls={"forgetting": 0.98, "regularized": regularized})
        model = BasisInverseDynamics()
        with PumaPlant() as plant:
            out[regularized] = felnn.run(plant, model, PDController(60, 1.2), tr, 3,
                                         felnn.make_learning_rule(config, model, tr), keep_traces=())  # fmt: skip
    assert out[True].stopped is None and out[True].mse[-1, 1] < 0.01 * pd_mse
    assert out[False].stopped is not None and "diverged" in out[False].stopped
