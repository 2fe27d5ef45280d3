"""The batched engine: BatchedPlant against PyBullet and an independent integrator,
batched learners against the per-arm rules, batch independence, sweeps and their
backends, and bad input."""

import json
import math

import pytest
import torch
from conftest import rel_err

import felnn
from felnn import BasisInverseDynamics, BatchedPDController, BatchedPlant, PDController, PumaPlant
from felnn.builders import make_learning_rule, make_trajectory
from felnn.config import ExperimentConfig, InvalidConfigError
from felnn.optim import NLMSOptimizer, RLSOptimizer, make_optimizer
from felnn.plant.chain import puma260_chain
from felnn.plant.urdf import chain_to_urdf
from felnn.sweep import SweepConfig, run_batch, run_sweep

#: One control period, batched against PyBullet, relative to the state's size. The
#: 6-DOF PUMA's wrist makes PyBullet's own step lose digits (its mass matrix without
#: the armature is ill-conditioned): there PyBullet itself is this far from the exact
#: solution, which the independent integrator shows (PERIOD_EXACT).
PERIOD_RTOL = {3: 1e-12, 6: 1e-11}
#: One control period against an independent Newton-Euler integration.
PERIOD_EXACT = 1e-13
#: A short learning run (mean squares per repetition) against the same run on PyBullet.
RUN_RTOL = 1e-9


def _random_start(plant, batch, gen):
    lo = torch.tensor([max(a, -2.5) for a, _ in plant.limits], dtype=torch.float64)
    hi = torch.tensor([min(b, 2.5) for _, b in plant.limits], dtype=torch.float64)
    q = lo + (hi - lo) * torch.rand(batch, plant.dof, generator=gen, dtype=torch.float64)
    qd = torch.randn(batch, plant.dof, generator=gen, dtype=torch.float64)
    v = 16 * torch.rand(batch, plant.dof, generator=gen, dtype=torch.float64) - 8
    return q, qd, v


def _puma_as_urdf_arm(tmp_path):
    params = felnn.Puma260Params()
    path = tmp_path / "puma3.urdf"
    path.write_text(chain_to_urdf(puma260_chain(params, 0.0, 3), limits=params.limits_for(3)))
    return felnn.ArmPlant(str(path))


#: The C kernel, where this machine can compile it (the library falls back to torch).
NATIVE = [pytest.param(True, id="C", marks=pytest.mark.skipif(not felnn.native.available(), reason="no C compiler")),
          pytest.param(False, id="torch")]  # fmt: skip


@pytest.mark.parametrize("native", NATIVE)
@pytest.mark.parametrize("dof", [3, 6])
def test_one_control_period_matches_pybullet_with_payloads(dof, native, rng):
    plant = PumaPlant(dof=dof)
    payloads = torch.tensor([0.0, 0.315, 1.0, 2.0], dtype=torch.float64)
    arms = BatchedPlant(plant, batch=4, payload=payloads, native=native)
    assert arms.native is native
    q0, qd0, v = _random_start(plant, 4, rng)
    arms.reset(q0, qd0)
    measured = arms.step(v)
    q_b, qd_b = arms.state()
    assert torch.equal(measured, q_b)  # no encoder: measured = true
    for b in range(4):
        plant.attach_payload(payloads[b].item())
        plant.reset(q0[b], qd0[b])
        plant.step(v[b])
        q, qd = plant.state()
        assert rel_err(q_b[b], q) < PERIOD_RTOL[dof]
        assert rel_err(qd_b[b], qd) < PERIOD_RTOL[dof]
        # The independent model: Newton-Euler forward dynamics, semi-implicit Euler.
        vs = torch.maximum(torch.minimum(v[b], arms._vmax[b]), -arms._vmax[b])
        qe, qde = q0[b].clone(), qd0[b].clone()
        for _ in range(round(plant.control_dt / plant.physics_dt)):
            qde = qde + plant.physics_dt * plant.forward_dynamics(qe, qde, vs)
            qe = qe + plant.physics_dt * qde
        assert rel_err(qd_b[b], qde) < PERIOD_EXACT
        assert rel_err(q_b[b], qe) < PERIOD_EXACT
    plant.close()


def test_any_urdf_arm_is_batched_exactly(tmp_path, rng):
    plant = _puma_as_urdf_arm(tmp_path)
    arms = BatchedPlant(plant, batch=3, payload=[0.0, 0.5, 1.5])
    q0, qd0, v = _random_start(plant, 3, rng)
    arms.reset(q0, qd0)
    arms.step(v)
    q_b, qd_b = arms.state()
    for b, mass in enumerate([0.0, 0.5, 1.5]):
        plant.attach_payload(mass)
        plant.reset(q0[b], qd0[b])
        plant.step(v[b])
        q, qd = plant.state()
        assert rel_err(qd_b[b], qd) < PERIOD_RTOL[3]
        assert rel_err(q_b[b], q) < PERIOD_RTOL[3]
    plant.close()


def test_each_arm_has_its_own_parameters(rng):
    import dataclasses

    base = felnn.Puma260Params()
    heavier = dataclasses.replace(base, hand_mass=0.3, forearm_link=dataclasses.replace(base.forearm_link,
                                  mass=base.forearm_link.mass * 1.3))  # fmt: skip
    plants = [PumaPlant(base), PumaPlant(heavier)]
    arms = BatchedPlant(plants)
    q0, qd0, v = _random_start(plants[0], 1, rng)
    arms.reset(q0[0], qd0[0])
    arms.step(v.expand(2, 3))
    q_b, _ = arms.state()
    for b, p in enumerate(plants):
        p.reset(q0[0], qd0[0])
        p.step(v[0])
        assert rel_err(q_b[b], p.state()[0]) < PERIOD_RTOL[3]
        p.close()
    assert not torch.equal(q_b[0], q_b[1])


@pytest.mark.skipif(not felnn.native.available(), reason="no C compiler")
def test_the_c_kernel_and_the_torch_path_agree(rng):
    plant = PumaPlant()
    a = BatchedPlant(plant, batch=5, native=True)
    b = BatchedPlant(plant, batch=5, native=False)
    q0, qd0, v = _random_start(plant, 5, rng)
    for arms in (a, b):
        arms.reset(q0, qd0)
        for _ in range(20):
            arms.step(v)
    assert rel_err(a.state()[1], b.state()[1]) < 1e-12
    plant.close()


def _exp_config(rule: str, **kw) -> ExperimentConfig:
    tau = "table2" if rule == "paper" else 1000.0
    return ExperimentConfig.preset("exp2", rule=rule, tau=tau, **kw)


def _single_run(cfg, plant, train, reps, events=None):
    model = BasisInverseDynamics()
    opt = make_learning_rule(cfg, model, train)
    pd = PDController(cfg.kp, cfg.kd, cfg.control_dt)
    return felnn.run(plant, model, pd, train, reps, opt, events=events or {}), model


def _batched_run(cfg, plant, train, reps, batch, events=None, kp=None):
    arms = BatchedPlant(plant, batch=batch, payload=0.0)
    model = BasisInverseDynamics(batch=batch)
    opt = make_learning_rule(cfg, model, train)
    pd = BatchedPDController(cfg.kp if kp is None else kp, cfg.kd, cfg.control_dt, 3, batch)
    return felnn.run(arms, model, pd, train, reps, opt, events=events or {}), model


@pytest.mark.parametrize("rule", ["paper", "normalized", "nlms", "rls"])
def test_a_short_batched_run_matches_pybullet_with_a_payload(rule):
    cfg = _exp_config(rule)
    plant = PumaPlant()
    train = make_trajectory("training", cfg, plant)
    single, model = _single_run(cfg, plant, train, 3, {2: lambda p: p.attach_payload(0.315)})
    plant.detach_payload()
    batched, bmodel = _batched_run(cfg, plant, train, 3, 2, {2: lambda p: p.attach_payload(0.315)})
    assert batched.mse.shape == (3, 2, 3)
    for b in range(2):
        assert rel_err(batched.mse[:, b], single.mse) < RUN_RTOL
        assert rel_err(batched.ms_fb[:, b], single.ms_fb) < RUN_RTOL
        for w, ws in zip(bmodel.weights, model.weights, strict=True):
            assert rel_err(w.detach()[b], ws.detach()) < RUN_RTOL
    plant.close()


@pytest.mark.parametrize("native", ["1", "0"])
def test_an_arm_does_not_depend_on_the_other_arms(native, monkeypatch):
    from felnn import native as nat

    monkeypatch.setenv("FELNN_NATIVE", native)
    nat.load.cache_clear()
    nat.function.cache_clear()
    cfg = _exp_config("rls")
    plant = PumaPlant()
    train = make_trajectory("training", cfg, plant)
    a, _ = _batched_run(cfg, plant, train, 2, 3, kp=torch.tensor([[60.0], [20.0], [5.0]]))
    b, _ = _batched_run(cfg, plant, train, 2, 3, kp=torch.tensor([[60.0], [200.0], [1.0]]))
    alone, _ = _batched_run(cfg, plant, train, 2, 1, kp=torch.tensor([[60.0]]))
    assert torch.equal(a.mse[:, 0], b.mse[:, 0])
    assert torch.equal(a.mse[:, 0], alone.mse[:, 0])
    assert not torch.equal(a.mse[:, 1], b.mse[:, 1])
    plant.close()
    nat.load.cache_clear()
    nat.function.cache_clear()


def test_an_arm_that_diverges_stops_alone():
    cfg = _exp_config("paper")
    plant = PumaPlant()
    train = make_trajectory("training", cfg, plant)
    arms = BatchedPlant(plant, batch=2)
    model = BasisInverseDynamics(batch=2)
    # Learner 1 learns a thousand times too fast: it diverges; learner 0 is the paper's.
    opt = make_optimizer("paper", model.parameters(), tau=torch.tensor([1000.0, 0.01]), dt=cfg.control_dt)
    pd = BatchedPDController(cfg.kp, cfg.kd, cfg.control_dt, 3, 2)
    hist = felnn.run(arms, model, pd, train, 3, opt)
    assert 1 in hist.stopped_arms and 0 not in hist.stopped_arms
    assert torch.isnan(hist.mse[-1, 1]).all() and torch.isfinite(hist.mse[:, 0]).all()
    alone = felnn.run(BatchedPlant(plant, batch=1), m1 := BasisInverseDynamics(batch=1),
                      BatchedPDController(cfg.kp, cfg.kd, cfg.control_dt, 3, 1), train, 3,
                      make_optimizer("paper", m1.parameters(), tau=1000.0, dt=cfg.control_dt))  # fmt: skip
    assert torch.equal(hist.mse[:, 0], alone.mse[:, 0])
    plant.close()


# ------------------------------------------------------------------ batched rules
def _rows_reference(rule_cls, kwargs_of, batch, m, gen, steps=30):
    """Each learner of a batched optimizer against its own unbatched one."""
    feats = [torch.randn(m, generator=gen, dtype=torch.float64) for _ in range(steps)]
    volts = torch.randn(steps, batch, generator=gen, dtype=torch.float64)
    scales = torch.rand(m, generator=gen, dtype=torch.float64) + 0.5
    w = torch.nn.Parameter(torch.zeros(batch, m, dtype=torch.float64))
    per_learner = {k: torch.tensor([kwargs_of(b)[k] for b in range(batch)], dtype=torch.float64) for k in kwargs_of(0)}
    opt = rule_cls([w], scales=[scales], **per_learner)
    update = opt.batch_updater([w])
    singles = [torch.nn.Parameter(torch.zeros(m, dtype=torch.float64)) for _ in range(batch)]
    updaters = [rule_cls([s], scales=[scales], **kwargs_of(b)).basis_updater([s]) for b, s in enumerate(singles)]
    for f, v in zip(feats, volts, strict=True):
        update([f], v[:, None])
        for b in range(batch):
            updaters[b]([f], [v[b].item()])
    return w.detach(), torch.stack([s.detach() for s in singles])


@pytest.mark.parametrize(
    "rule_cls, kwargs_of",
    [
        (RLSOptimizer, lambda b: {"forgetting": [0.99, 0.999, 1.0][b], "delta": [0.03, 1.0, 0.1][b]}),
        (NLMSOptimizer, lambda b: {"mu": [0.02, 0.5, 0.1][b], "eps": [1.0, 0.0, 0.3][b]}),
        (felnn.FELOptimizer, lambda b: {"tau": [1.0, 3.0, 100.0][b], "dt": 0.01}),
    ],
    ids=["rls", "nlms", "normalized"],
)
def test_batched_rules_step_each_learner_as_its_own_rule(rule_cls, kwargs_of, rng):
    if rule_cls is felnn.FELOptimizer:

        def make(params, scales, tau, dt):
            return felnn.FELOptimizer(params, tau=tau, dt=float(dt if not isinstance(dt, torch.Tensor) else dt[0]),
                                      scales=scales)  # fmt: skip

        rule_cls = make
    batched, singles = _rows_reference(rule_cls, kwargs_of, 3, 7, rng)
    assert rel_err(batched, singles) < 1e-12


def test_hyperparameters_per_learner_are_checked():
    w = torch.nn.Parameter(torch.zeros(3, 4, dtype=torch.float64))
    with pytest.raises(ValueError, match="forgetting factor: 1.5"):
        RLSOptimizer([w], forgetting=torch.tensor([0.9, 1.5, 0.99]))
    with pytest.raises(ValueError, match="one value per learner"):
        NLMSOptimizer([w], mu=torch.tensor([0.1, 0.2]))
    with pytest.raises(ValueError, match="time constant tau"):
        felnn.FELOptimizer([w], tau=torch.tensor([1.0, -1.0, 2.0]))


# ------------------------------------------------------------------ bad input
def test_bad_batched_input_is_named():
    plant = PumaPlant()
    with pytest.raises(ValueError, match="batch=0"):
        BatchedPlant(plant, batch=0)
    with pytest.raises(ValueError, match="payload must be one number or 3"):
        BatchedPlant(plant, batch=3, payload=[0.0, 0.1])
    with pytest.raises(ValueError, match=r"payload\[1\]=-0.1"):
        BatchedPlant(plant, batch=2, payload=[0.0, -0.1])
    with pytest.raises(ValueError, match="control_dt differs"):
        BatchedPlant([plant, PumaPlant(control_dt=0.02)])
    with pytest.raises(ValueError, match="got 2 plants for batch=3"):
        BatchedPlant([plant, plant], batch=3)
    arms = BatchedPlant(plant, batch=2)
    with pytest.raises(ValueError, match=r"voltage must have shape \(2, 3\)"):
        arms.step(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="voltage must be finite.*arm 1"):
        arms.step(torch.tensor([[0.0, 0, 0], [math.nan, 0, 0]]))
    with pytest.raises(ValueError, match=r"q\[1, 1\]"):
        arms.reset(torch.tensor([[0.0, 0, 0], [0.0, 9.0, 0]]))
    with pytest.raises(ValueError, match="batch=0"):
        BasisInverseDynamics(batch=0)
    with pytest.raises(ValueError, match="kp must be a number"):
        BatchedPDController(torch.ones(5), 1.0, 0.01, 3, 2)
    with pytest.raises(ValueError, match=r"kd must be finite.*arm 1"):
        BatchedPDController(1.0, torch.tensor([[1.0], [-1.0]]), 0.01, 3, 2)
    with pytest.raises(ValueError, match=r"shape \(2, 1\) \(one per arm\)"):
        BatchedPDController(torch.ones(2), 1.0, 0.01, 3, 2)
    cfg = _exp_config("paper")
    train = make_trajectory("training", cfg, plant)
    with pytest.raises(ValueError, match="BasisInverseDynamics\\(batch=2\\)"):
        felnn.run(arms, BasisInverseDynamics(batch=3), BatchedPDController(60.0, 1.2, 0.01, 3, 2), train, 1)
    with pytest.raises(ValueError, match="needs BasisInverseDynamics"):
        felnn.run(arms, felnn.MLPInverseDynamics(), BatchedPDController(60.0, 1.2, 0.01, 3, 2), train, 1)
    plant.close()


def test_bad_sweeps_are_named(tmp_path):
    with pytest.raises(InvalidConfigError, match="unknown grid field 'bogus'"):
        SweepConfig("exp2", grid={"bogus": [1, 2]}, out=str(tmp_path))
    with pytest.raises(InvalidConfigError, match="grid must name at least one field"):
        SweepConfig("exp2", grid={}, out=str(tmp_path))
    with pytest.raises(InvalidConfigError, match="grid field 'kp' must have a non-empty list"):
        SweepConfig("exp2", grid={"kp": []}, out=str(tmp_path))
    with pytest.raises(InvalidConfigError, match="sweep point .*tau"):
        SweepConfig("exp2", grid={"tau": [1.0, -3.0]}, out=str(tmp_path))
    with pytest.raises(InvalidConfigError, match="seeds must be a positive integer"):
        SweepConfig("exp2", grid={"kp": [1.0]}, seeds=0, out=str(tmp_path))
    from felnn.sweep import parse_grid

    with pytest.raises(InvalidConfigError, match="has no values"):
        parse_grid(["tau="])
    bad = tmp_path / "sweep.json"
    bad.write_text(json.dumps({"experiment": "exp2", "grid": {"kp": [1.0]}, "colour": "red"}))
    with pytest.raises(InvalidConfigError, match="unknown key.*colour"):
        SweepConfig.from_file(bad)


# ------------------------------------------------------------------ sweeps
def _small_sweep(out, **kw) -> SweepConfig:
    values = {"experiment": "exp2", "grid": {"tau": [3.0, 30.0], "kp": [20.0, 60.0]}, "seeds": 2,
              "settings": {"repetitions": 2}, "perturbation": 0.05, "out": str(out)}  # fmt: skip
    return SweepConfig(**{**values, **kw})


def test_a_sweep_point_equals_the_same_point_run_alone(tmp_path):
    sweep = _small_sweep(tmp_path / "all")
    summary = run_sweep(sweep, workers=1)
    point = {"tau": 30.0, "kp": 20.0, "seed": 1}
    alone = _small_sweep(tmp_path / "one", grid={"tau": [30.0], "kp": [20.0]})
    spec = {"sweep": alone.__dict__, "points": [point], "keys": [alone.key(point)]}
    (one,) = run_batch(spec)
    (mine,) = [r for r in summary["points"] if r["point"] == point]
    assert one["curve"] == mine["curve"] and one["test_mse"] == mine["test_mse"]
    # The table: one row per cell, mean and sd over the two seeds.
    table = (tmp_path / "all" / "table.md").read_text()
    assert table.count("\n") == 2 + 4
    assert (tmp_path / "all" / "stability.png").exists() and (tmp_path / "all" / "curves.png").exists()


def test_a_sweep_resumes_from_its_cache_and_recomputes_a_damaged_point(tmp_path):
    sweep = _small_sweep(tmp_path, grid={"kp": [20.0, 60.0]}, seeds=1)
    first = run_sweep(sweep, workers=1)
    assert first["points_run"] == 2
    again = run_sweep(sweep, workers=1)
    assert again["points_run"] == 0 and again["points_reused"] == 2
    path = next((tmp_path / "points").glob("*.json"))
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.warns(UserWarning, match="fails its checksum|unreadable"):
        third = run_sweep(sweep, workers=1)
    assert third["points_run"] == 1
    assert [p["curve"] for p in third["points"]] == [p["curve"] for p in first["points"]]


def test_the_sweep_command_prints_the_table(tmp_path, capsys):
    from felnn.cli import main

    code = main(["sweep", "exp2", "--grid", "rls.forgetting=0.999,0.9995", "--set", "rule=rls", "--set",
                 "repetitions=2", "--set", "test=none", "--out", str(tmp_path), "--quiet"])  # fmt: skip
    assert code == 0
    out = capsys.readouterr().out
    assert "rls.forgetting" in out and "2 points run in" in out
    assert main(["sweep", "exp2", "--grid", "colour=red", "--out", str(tmp_path)]) == 2


@pytest.fixture
def local_ray():
    """A local Ray instance with 2 CPUs, for the test's duration."""
    import sys

    ray = pytest.importorskip("ray")
    # Ray's workers cannot import this test module: its functions travel by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()
    ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


def test_the_ray_backend_equals_the_local_one(tmp_path, local_ray):
    local = run_sweep(_small_sweep(tmp_path / "local", seeds=1), workers=1)
    with_ray = run_sweep(_small_sweep(tmp_path / "ray", seeds=1), backend="ray")
    assert with_ray["backend"] == "ray" and with_ray["batches"] == 2
    assert [p["curve"] for p in local["points"]] == [p["curve"] for p in with_ray["points"]]
    assert [p["test_mse"] for p in local["points"]] == [p["test_mse"] for p in with_ray["points"]]
    # The cache is the output folder's: a second run reuses every point.
    assert run_sweep(_small_sweep(tmp_path / "ray", seeds=1), backend="ray")["points_run"] == 0


def _dies_once(spec):
    """A batch whose first attempt kills its worker process (as a lost node would)."""
    import os
    from pathlib import Path

    marker = Path(spec["sweep"]["out"]) / f"died-{spec['keys'][0]}"
    if not marker.exists():
        marker.write_text("died")
        os._exit(1)
    return run_batch(spec)


def test_a_ray_task_whose_worker_dies_is_retried(tmp_path, local_ray):
    from felnn.sweep_ray import ray_map

    sweep = _small_sweep(tmp_path, grid={"kp": [20.0, 60.0]}, seeds=1)
    points = sweep.points()
    spec = {"sweep": sweep.__dict__, "points": points, "keys": [sweep.key(p) for p in points]}
    (results,) = list(ray_map(_dies_once, [spec], retries=2))
    assert [r["curve"] for r in results] == [r["curve"] for r in run_batch(spec)]


@pytest.mark.slow
@pytest.mark.parametrize("rule", ["paper", "rls"])
def test_the_full_exp2_curve_matches_pybullet(rule):
    cfg = _exp_config(rule)
    plant = PumaPlant()
    train = make_trajectory("training", cfg, plant)
    single, _ = _single_run(cfg, plant, train, cfg.repetitions)
    batched, _ = _batched_run(cfg, plant, train, cfg.repetitions, 1)
    assert rel_err(batched.mse[:, 0, 1], single.mse[:, 1]) < 1e-6
    plant.close()


def test_a_batched_mlp_is_its_networks_side_by_side():
    nets = []
    for seed in range(3):
        torch.manual_seed(seed)
        net = felnn.MLPInverseDynamics(hidden=16)
        torch.nn.init.normal_(net.output.weight)  # not zero, so that the output says something
        nets.append(net)
    batched = felnn.BatchedMLP.stack(nets)
    assert len(list(batched.parameters())) == 4
    gen = torch.Generator().manual_seed(0)
    q, qd, qdd = (torch.randn(5, 3, 3, generator=gen, dtype=torch.float64) for _ in range(3))
    out = batched(q, qd, qdd)
    assert out.shape == (5, 3, 3)
    for b, net in enumerate(nets):
        assert rel_err(out[:, b], net(q[:, b], qd[:, b], qdd[:, b])) < 1e-13
    # One FEL step: learner b's weights move by its own arm's voltage only.
    v_fb = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    opt = felnn.FELOptimizer(batched.parameters(), tau=1.0, dt=0.01)
    felnn.fel_backward(batched(q[0], qd[0], qdd[0]), v_fb)
    opt.step()
    for b, net in enumerate(nets):
        single = felnn.FELOptimizer(net.parameters(), tau=1.0, dt=0.01)
        felnn.fel_backward(net(q[0, b], qd[0, b], qdd[0, b]), v_fb[b])
        single.step()
        assert rel_err(batched.hidden_weight.detach()[b], net.hidden.weight.detach()) < 1e-13


def test_a_batched_mlp_run_matches_its_runs_on_pybullet():
    cfg = ExperimentConfig.preset("exp2", model="mlp")
    plant = PumaPlant()
    train = make_trajectory("training", cfg, plant)
    singles, nets = [], []
    for seed in (0, 1):
        torch.manual_seed(seed)
        net = felnn.MLPInverseDynamics(hidden=16)
        nets.append(net)
        copy = felnn.MLPInverseDynamics(hidden=16)
        copy.load_state_dict(net.state_dict())
        opt = felnn.FELOptimizer(copy.parameters(), tau=cfg.mlp_tau, dt=cfg.control_dt)
        singles.append(felnn.run(plant, copy, PDController(cfg.kp, cfg.kd), train, 2, opt).mse)
    batched = felnn.BatchedMLP.stack(nets)
    opt = felnn.FELOptimizer(batched.parameters(), tau=cfg.mlp_tau, dt=cfg.control_dt)
    hist = felnn.run(BatchedPlant(plant, batch=2), batched, BatchedPDController(cfg.kp, cfg.kd, 0.01, 3, 2), train, 2,
                     opt)  # fmt: skip
    for b in range(2):
        assert rel_err(hist.mse[:, b], singles[b]) < RUN_RTOL
    plant.close()


def test_mlp_sweep_points_are_their_seeded_runs(tmp_path):
    from felnn.builders import make_model_for

    sweep = SweepConfig("exp2", grid={"rule": ["paper", "adam"]}, seeds=2, out=str(tmp_path),
                        settings={"model": "mlp", "mlp_hidden": 8, "repetitions": 2, "test": None})  # fmt: skip
    summary = run_sweep(sweep, workers=1)
    plant = PumaPlant()
    for point in summary["points"]:
        cfg = sweep.config(point["point"])
        torch.manual_seed(cfg.seed)
        model = make_model_for(cfg, plant)
        train = make_trajectory("training", cfg, plant)
        alone = felnn.run(plant, model, PDController(cfg.kp, cfg.kd), train, 2, make_learning_rule(cfg, model, train))
        assert rel_err(torch.tensor(point["curve"], dtype=torch.float64), alone.mse) < RUN_RTOL
    assert summary["points"][0]["curve"] != summary["points"][1]["curve"]  # the seeds differ
    plant.close()


def _close(a, b, path="") -> None:
    """Two plain-data results equal: numbers to RUN_RTOL, everything else exactly."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            if k not in ("wall_s", "key"):
                _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert abs(a - b) <= RUN_RTOL * max(abs(b), 1e-300), (path, a, b)
    else:
        assert a == b, (path, a, b)


@pytest.mark.parametrize("learner", ["computed_torque", "direct_inverse", "basis_rls", "mlp_adam"])
def test_batched_ablation_jobs_equal_the_jobs_alone(learner):
    from felnn.ablation import AblationConfig, run_job, run_jobs_batched

    config = AblationConfig.quick(repetitions=4, payload_repetitions=2, seeds=2)
    jobs = [("exp2", 0), ("exp3", 1)]
    batched = run_jobs_batched(config, learner, jobs)
    for (condition, seed), result in zip(jobs, batched):
        _close(result, run_job(config, learner, condition, seed))


def test_the_batched_plant_is_a_batch_of_plants():
    from felnn.interfaces import BatchOfPlants, Plant

    plant = PumaPlant()
    assert isinstance(BatchedPlant(plant, batch=2), BatchOfPlants)
    assert not isinstance(plant, BatchOfPlants) and isinstance(plant, Plant)
    plant.close()


def test_a_short_6dof_batched_run_matches_pybullet_with_a_payload():
    plant = PumaPlant(dof=6)
    train = felnn.test_pattern(plant)
    basis = felnn.symbolic_basis(plant)
    pd = felnn.PDController.for_plant(plant)
    events = {1: lambda p: p.attach_payload(0.315)}
    model = BasisInverseDynamics(basis)
    single = felnn.run(plant, model, pd, train, 2, felnn.FELOptimizer(model.parameters(), tau=1e4), events=events)
    plant.detach_payload()
    batched_model = BasisInverseDynamics(basis, batch=2)
    batched = felnn.run(BatchedPlant(plant, batch=2), batched_model,
                        BatchedPDController(pd.kp, pd.kd, pd.dt, 6, 2), train, 2,
                        felnn.FELOptimizer(batched_model.parameters(), tau=1e4), events=events)  # fmt: skip
    for b in range(2):
        assert rel_err(batched.mse[:, b], single.mse) < RUN_RTOL
        assert rel_err(batched_model.weights[0].detach()[b], model.weights[0].detach()) < RUN_RTOL
    plant.close()
