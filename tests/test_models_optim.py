import pytest
import torch
from conftest import random_states

import felnn
from felnn import BasisInverseDynamics, FELOptimizer, MLPInverseDynamics, table1_features
from felnn.experiments import TABLE2_TAU


def test_basis_model_shapes_and_zero_start(rng):
    m = BasisInverseDynamics()
    assert [w.numel() for w in m.weights] == [17, 16, 10]
    assert all((w == 0).all() for w in m.weights)
    q, qd, qdd = random_states(rng, 5)
    assert m(q, qd, qdd).shape == (5, 3)
    assert m(q[0], qd[0], qdd[0]).shape == (3,)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        m(torch.zeros(5, 2), torch.zeros(5, 2), torch.zeros(5, 2))


def test_features_dtype_and_batch(rng):
    q, qd, qdd = random_states(rng, 7)
    f64 = table1_features(q, qd, qdd)
    f32 = table1_features(q.float(), qd.float(), qdd.float())
    assert [f.shape for f in f64] == [(7, 17), (7, 16), (7, 10)]
    assert all(f.dtype == torch.float32 for f in f32)
    assert all(torch.allclose(a.float(), b, rtol=1e-5, atol=1e-5) for a, b in zip(f64, f32))


def test_basis_forward_with_true_weights_is_inverse_dynamics(rng, plant):
    m = BasisInverseDynamics()
    with torch.no_grad():
        for w, t in zip(m.weights, plant.true_weights()):
            w.copy_(t)
    q, qd, qdd = random_states(rng, 100)
    assert torch.allclose(m(q, qd, qdd), plant.inverse_dynamics(q, qd, qdd), rtol=1e-10, atol=1e-12)


def test_contributions(rng):
    m = BasisInverseDynamics()
    with torch.no_grad():
        m.weights[0].fill_(2.0)
    q, qd, qdd = random_states(rng, 50)
    c = m.contributions(q, qd, qdd)
    f = table1_features(q, qd, qdd)[0]
    assert torch.allclose(c[0], 2 * f.abs().mean(0))
    assert (c[1] == 0).all()


def _grads_like(params, gen):
    return [torch.randn(p.shape, generator=gen, dtype=p.dtype) for p in params]


def test_optimizer_equals_sgd_with_lr_dt_over_tau(rng):
    a, b = BasisInverseDynamics(), BasisInverseDynamics()
    fel = FELOptimizer(a.parameters(), tau=700.0, dt=0.01)
    sgd = torch.optim.SGD(b.parameters(), lr=0.01 / 700.0)
    for _ in range(5):
        g = _grads_like(list(a.parameters()), rng)
        for p, q, gg in zip(a.parameters(), b.parameters(), g):
            p.grad, q.grad = gg.clone(), gg.clone()
        fel.step()
        sgd.step()
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))


def test_optimizer_step_is_hand_computed_eq2(rng):
    m = BasisInverseDynamics()
    opt = FELOptimizer(m.parameters(), tau=[torch.tensor(t, dtype=torch.float64) for t in TABLE2_TAU], dt=0.01)
    q, qd, qdd = random_states(rng, 1)
    q, qd, qdd = q[0], qd[0], qdd[0]
    v_fb = torch.tensor([0.3, -1.2, 0.7], dtype=torch.float64)
    v_i = m(q, qd, qdd)
    felnn.fel_backward(v_i, v_fb)
    opt.step()
    feats = table1_features(q, qd, qdd)
    for j, (w, f) in enumerate(zip(m.weights, feats)):
        expected = 0.01 / torch.tensor(TABLE2_TAU[j], dtype=torch.float64) * f * v_fb[j]
        assert torch.allclose(w.detach(), expected, rtol=1e-14, atol=0)


def test_fast_path_equals_general_path_bitwise(rng):
    taus = [1000.0, [torch.tensor(t, dtype=torch.float64) for t in TABLE2_TAU]]
    for tau in taus:
        gen_model, fast_model, grad_model = BasisInverseDynamics(), BasisInverseDynamics(), BasisInverseDynamics()
        gen_opt = FELOptimizer(gen_model.parameters(), tau=tau)
        fast_opt = FELOptimizer(fast_model.parameters(), tau=tau)
        grad_opt = FELOptimizer(grad_model.parameters(), tau=tau)
        update = fast_opt.basis_updater(list(fast_model.weights))
        q, qd, qdd = random_states(rng, 30)
        feats = gen_model.features(q, qd, qdd)
        for k in range(30):
            fk = tuple(f[k] for f in feats)
            v_fb = torch.randn(3, generator=rng, dtype=torch.float64)
            # general: autograd through the model
            gen_opt.zero_grad()
            felnn.fel_backward(gen_model.forward_features(fk), v_fb)
            gen_opt.step()
            # gradients without autograd, then the same step
            grad_model.fel_gradients_(fk, v_fb)
            grad_opt.step()
            # the fast updater
            update(fk, v_fb.tolist())
        for a, b, c in zip(gen_model.weights, grad_model.weights, fast_model.weights):
            assert torch.equal(a, b) and torch.equal(a, c)
            assert (a != 0).any()


def test_optimizer_validates_hyperparameters():
    m = BasisInverseDynamics()
    with pytest.raises(ValueError, match="-5"):
        FELOptimizer(m.parameters(), tau=-5.0)
    with pytest.raises(ValueError, match="dt"):
        FELOptimizer(m.parameters(), tau=1.0, dt=0.0)
    with pytest.raises(ValueError, match=r"tau\[1\]"):
        FELOptimizer(m.parameters(), tau=[torch.ones(17), -torch.ones(16), torch.ones(10)])
    with pytest.raises(ValueError, match="entries"):
        FELOptimizer(m.parameters(), tau=[torch.ones(17)])
    opt = FELOptimizer(m.parameters(), tau=10.0)
    assert opt.defaults["tau"] == 10.0 and opt.param_groups[0]["dt"] == 0.01


def test_optimizer_state_dict_roundtrip():
    m = BasisInverseDynamics()
    opt = FELOptimizer(m.parameters(), tau=[torch.tensor(t, dtype=torch.float64) for t in TABLE2_TAU])
    for w in m.weights:
        w.grad = torch.ones_like(w)
    opt.step()
    sd = opt.state_dict()
    opt2 = FELOptimizer(
        BasisInverseDynamics().parameters(), tau=[torch.tensor(t, dtype=torch.float64) for t in TABLE2_TAU]
    )
    opt2.load_state_dict(sd)
    assert torch.equal(opt2.state_dict()["state"][0]["tau"], sd["state"][0]["tau"])


def test_mlp_learns_by_backpropagated_feedback(rng):
    torch.manual_seed(0)
    m = MLPInverseDynamics(hidden=16)
    q, qd, qdd = random_states(rng, 4)
    assert (m(q, qd, qdd) == 0).all()  # zero output layer: starts as PD alone
    opt = FELOptimizer(m.parameters(), tau=1.0)
    target = torch.tensor([1.0, -1.0, 0.5], dtype=torch.float64)
    for _ in range(200):
        v = m(q[0], qd[0], qdd[0])
        opt.zero_grad()
        felnn.fel_backward(v, target - v)  # feedback proportional to the remaining error
        opt.step()
    assert torch.allclose(m(q[0], qd[0], qdd[0]), target, atol=0.05)


def test_model_table():
    assert set(felnn.MODELS) == {"basis", "mlp"}
    assert isinstance(felnn.make_model("mlp", hidden=8), MLPInverseDynamics)
    with pytest.raises(ValueError, match="unknown model 'cnn'"):
        felnn.make_model("cnn")


#: The harness: the only modules besides the plant package that may touch the plant
#: (they build it, run baselines that read its truth, and report). Every other module
#: of felnn, present or future, is on the learner side and is checked.
HARNESS = {"felnn", "felnn.__main__", "felnn.cli", "felnn.config", "felnn.builders", "felnn.experiments",
           "felnn.checkpointing", "felnn.reports", "felnn.ablation", "felnn.ablation_report", "felnn.baselines",
           "felnn.figures", "felnn.sweep", "felnn.sweep_report", "felnn.sweep_ray"}  # fmt: skip
FORBIDDEN = ("felnn.plant", "pybullet", "pybullet_data", "pybullet_utils", "pinocchio", "yourdfpy")


def _felnn_modules() -> dict:
    from pathlib import Path

    root = Path(felnn.__file__).parent
    out = {}
    for path in root.rglob("*.py"):
        parts = path.relative_to(root.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _imports_of(path) -> set[str]:
    """Every module a file imports, at any depth of its code (function-level and
    TYPE_CHECKING imports included): ``from felnn import x`` counts as felnn.x."""
    import ast

    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
    return found


def _closure(start: str, modules: dict) -> set[str]:
    """``start`` and everything it reaches through imports, packages' __init__ included
    (importing a.b.c runs a and a.b); the lazy root ``felnn`` package is not followed."""
    seen, todo = set(), [start]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        if name not in modules or name == "felnn":
            continue
        for imp in _imports_of(modules[name]):
            parts = imp.split(".")
            todo += [".".join(parts[:k]) for k in range(1, len(parts) + 1)]
    return seen


def test_learner_side_never_reaches_the_plant_through_the_import_graph():
    """The learner sees only the desired trajectory, measurements and V_f: no module
    outside the harness reaches the plant, directly or through another module."""
    modules = _felnn_modules()
    learner = sorted(m for m in modules if m not in HARNESS and not m.startswith("felnn.plant"))
    assert {"felnn.learning", "felnn.models", "felnn.optim", "felnn.control", "felnn.regressor",
            "felnn.kinematics", "felnn.symbolic.basis", "felnn.trajectory"} <= set(learner)  # fmt: skip
    for name in learner:
        reached = _closure(name, modules)
        bad = sorted(m for m in reached if m.startswith(FORBIDDEN))
        assert not bad, f"{name} reaches {bad}"
    # The walk does find the plant where it is imported, even only inside a function.
    assert "felnn.plant.puma" in _closure("felnn.builders", modules)


def test_importing_the_learner_side_loads_no_plant_module():
    """The same at run time, in a fresh interpreter."""
    import subprocess
    import sys

    modules = _felnn_modules()
    learner = sorted(m for m in modules if m not in HARNESS and not m.startswith("felnn.plant"))
    code = (
        f"import importlib, sys\nfor m in {learner!r}: importlib.import_module(m)\n"
        f"print(sorted(m for m in sys.modules if m.startswith({FORBIDDEN!r})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out
