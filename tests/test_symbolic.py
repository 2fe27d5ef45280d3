"""The symbolic subsystem basis against independent dynamics: a numpy Newton-Euler
written here, PyBullet's own inverse dynamics, and the hand-written Table 1."""

import os

import numpy as np
import pytest
import torch
from conftest import PHYSICS_RTOL

from felnn import BasisInverseDynamics, Puma260Params, PumaPlant, table1_features
from felnn.plant.chain import puma260_chain
from felnn.symbolic import KINDS, derive, lumped_parameters, symbolic_basis


def _states(n, count, seed):
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(count, n, generator=g, dtype=torch.float64) * 2 - 1) * 2.0
    qd = torch.randn(count, n, generator=g, dtype=torch.float64) * 2.0
    qdd = torch.randn(count, n, generator=g, dtype=torch.float64) * 5.0
    return q, qd, qdd


def _rot(axis, angle):
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + s * k + (1 - c) * k @ k


def _numpy_rne(chain, motors, width, gravity, q, qd, qdd):
    """Link-frame Newton-Euler with each body's own inertia (not the lumped parameters
    the basis uses), plus the motor model; volts."""
    n = chain.dof
    w, dw, dv = np.zeros(3), np.zeros(3), np.array([0.0, 0.0, gravity])
    frames = []
    for i in range(n):
        r = _rot(chain.axes[i], q[i])
        p = np.array(chain.origins[i])
        a = np.array(chain.axes[i])
        dv = r.T @ (dv + np.cross(dw, p) + np.cross(w, np.cross(w, p)))
        w_prev = r.T @ w
        w = w_prev + a * qd[i]
        dw = r.T @ dw + np.cross(w_prev, a * qd[i]) + a * qdd[i]
        frames.append((r, p, a, w, dw, dv))
    f_next, n_next, tau = np.zeros(3), np.zeros(3), np.zeros(n)
    for i in reversed(range(n)):
        r, p, a, w, dw, dv = frames[i]
        f_i, n_i = np.zeros(3), np.zeros(3)
        for b in chain.bodies[i]:
            c = np.array(b.com)
            acc_c = dv + np.cross(dw, c) + np.cross(w, np.cross(w, c))
            inertia = np.diag(b.inertia)
            force = b.mass * acc_c
            f_i += force
            n_i += inertia @ dw + np.cross(w, inertia @ w) + np.cross(c, force)
        if i + 1 < n:
            r_c, p_c = frames[i + 1][0], frames[i + 1][1]
            f_i += r_c @ f_next
            n_i += r_c @ n_next + np.cross(p_c, r_c @ f_next)
        tau[i] = a @ n_i
        f_next, n_next = f_i, n_i
    m = motors
    out = []
    for i in range(n):
        extra = m[i].armature * qdd[i] + m[i].viscous * qd[i] + m[i].coulomb * np.tanh(qd[i] / width)
        out.append((tau[i] + extra) / m[i].gain)
    return np.array(out)


def _bullet_volts(plant, q, qd, qdd):
    """PyBullet's calculateInverseDynamics plus the motor model (Eq. 3), volts."""
    motors = plant.params.motors_for(plant.dof)
    width = plant.params.coulomb_width
    tau = plant._sim.bias(q.tolist(), qd.tolist(), qdd.tolist())
    return np.array([
        (t + m.armature * a + m.viscous * v + m.coulomb * np.tanh(v / width)) / m.gain
        for t, m, v, a in zip(tau, motors, qd.tolist(), qdd.tolist())
    ])  # fmt: skip


@pytest.mark.parametrize("dof", [3, 6])
@pytest.mark.parametrize("payload", [0.0, 0.315])
def test_basis_times_true_weights_is_rne_and_pybullet(dof, payload):
    plant = PumaPlant(dof=dof)
    if payload:
        plant.attach_payload(payload)
    basis = plant.basis() if dof == 6 else symbolic_basis(puma260_chain(plant.params, dof=3))
    weights = basis.true_weights(plant._chain, plant.params.motors_for(dof))
    q, qd, qdd = _states(dof, 40, seed=dof)
    feats = basis(q, qd, qdd)
    v = torch.stack([f @ w for f, w in zip(feats, weights)], -1).numpy()
    ref = np.stack([
        _numpy_rne(plant._chain, plant.params.motors_for(dof), plant.params.coulomb_width, plant.params.gravity,
                   a.numpy(), b.numpy(), c.numpy())
        for a, b, c in zip(q, qd, qdd)
    ])  # fmt: skip
    bullet = np.stack([_bullet_volts(plant, a, b, c) for a, b, c in zip(q, qd, qdd)])
    scale = np.abs(ref).max(0)
    assert (np.abs(v - ref).max(0) / scale).max() < PHYSICS_RTOL
    assert (np.abs(bullet - ref).max(0) / scale).max() < PHYSICS_RTOL
    if dof == 6:  # the plant's own true_weights are these
        assert all(torch.equal(a, b) for a, b in zip(plant.true_weights(), weights))
    plant.close()


def test_three_dof_basis_against_table1():
    """The generator and the hand-written Table 1 describe the same arm: the smallest
    generated basis lies in Table 1's span, Table 1's in the monomial basis, and the
    torques with true weights agree."""
    chain = puma260_chain(Puma260Params())
    plant = PumaPlant()
    q, qd, qdd = _states(3, 3000, seed=1)
    table = table1_features(q, qd, qdd)

    def residual(a, b):  # how far the columns of a are from the span of b
        sol = torch.linalg.lstsq(b, a).solution
        return ((b @ sol - a).norm(dim=0) / a.norm(dim=0)).max().item()

    smallest, monomials = (
        symbolic_basis(chain, merge="all")(q, qd, qdd),
        symbolic_basis(chain, merge="none")(q, qd, qdd),
    )
    for j in range(3):
        assert residual(smallest[j], table[j]) < 1e-9
        assert residual(table[j], monomials[j]) < 1e-9
    gen = symbolic_basis(chain)
    w_gen = gen.true_weights(chain, plant.params.motors)
    w_t1 = plant.true_weights()
    v_gen = torch.stack([f @ w for f, w in zip(gen(q, qd, qdd), w_gen)], -1)
    v_t1 = torch.stack([f @ w for f, w in zip(table, w_t1)], -1)
    assert ((v_gen - v_t1).abs().max(0).values / v_t1.abs().max(0).values).max() < PHYSICS_RTOL
    plant.close()


def test_counts_kinds_and_zero_terms():
    chain = puma260_chain(Puma260Params(), dof=6)
    basis = symbolic_basis(chain)
    counts = basis.counts()
    assert counts["total"] == sum(counts["per_joint"]) == sum(counts["per_kind"].values())
    assert counts["per_kind"]["mixed"] == 0 and counts["per_kind"]["friction"] == 12
    assert set(k for row in basis.kinds for k in row) <= set(KINDS)
    # Every subsystem's weight is a nonzero linear form; none is identically zero.
    assert all(form for row in basis.weight_forms for form in row)
    generic = symbolic_basis(chain, structural=False)
    assert generic.counts()["total"] > counts["total"]
    raw = derive(chain, merge="none")
    assert sum(len(s) for s in raw.subsystems) > counts["total"]
    # The last joint only feels its own link: no term of joint 6 involves q1.
    assert all("C1" not in name and "S1" not in name for name in basis.names[5])


def test_generated_module_is_cached_and_regenerated_on_change(tmp_path):
    params = Puma260Params()
    first = symbolic_basis(puma260_chain(params), cache_dir=tmp_path)
    again = symbolic_basis(puma260_chain(params), cache_dir=tmp_path)
    assert first.path == again.path and again.seconds == 0.0 and first.seconds > 0.0
    longer = symbolic_basis(puma260_chain(params.replace(upper_arm=0.25)), cache_dir=tmp_path)
    assert longer.path != first.path and longer.seconds > 0.0
    assert len(list(tmp_path.glob("*.py"))) == 2


def test_symbolic_basis_as_a_torch_layer():
    plant = PumaPlant(dof=6)
    model = BasisInverseDynamics(plant.basis())
    assert model.sizes == plant.basis().sizes
    q, qd, qdd = _states(6, 5, seed=3)
    assert model(q, qd, qdd).shape == (5, 6)
    assert model(q[0], qd[0], qdd[0]).shape == (6,)
    f32 = plant.basis()(q.float(), qd.float(), qdd.float())
    assert all(f.dtype == torch.float32 for f in f32)
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        plant.basis()(q[:, :3], qd[:, :3], qdd[:, :3])
    plant.close()


def test_generator_rejects_what_it_cannot_do():
    from felnn.plant.chain import Chain

    skew = Chain(
        origins=((0.0, 0.0, 0.0),), axes=((0.6, 0.8, 0.0),), bodies=(puma260_chain(Puma260Params()).bodies[0],)
    )
    with pytest.raises(ValueError, match="coordinate axes"):
        derive(skew)
    with pytest.raises(ValueError, match="merge must be one of"):
        derive(puma260_chain(Puma260Params()), merge="some")


def test_lumped_parameters_match_the_bodies():
    chain = puma260_chain(Puma260Params())
    p = lumped_parameters(chain)[2]
    fore, hand = chain.bodies[2]
    assert p["m"] == pytest.approx(fore.mass + hand.mass)
    assert p["hz"] == pytest.approx(fore.mass * fore.com[2] + hand.mass * hand.com[2])


@pytest.mark.parametrize("payload", [0.0, 0.315])
def test_six_dof_physics_step_matches_independent_forward_dynamics(payload):
    plant = PumaPlant(dof=6, control_dt=1e-3)
    if payload:
        plant.attach_payload(payload)
    q, qd, _ = _states(6, 10, seed=5)
    volts = torch.randn(10, 6, generator=torch.Generator().manual_seed(6), dtype=torch.float64) * 3
    for i in range(10):
        plant.reset(q[i] * 0.7, qd[i])
        plant.step(volts[i])
        _, qd1 = plant.state()
        acc = (qd1 - qd[i]) / plant.physics_dt
        ref = plant.forward_dynamics(q[i] * 0.7, qd[i], volts[i])
        assert ((acc - ref).abs().max() / ref.abs().max()).item() < PHYSICS_RTOL
    plant.close()


def test_sixdof_notebook_executes_on_small_sizes():
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    nb = nbformat.read(root / "notebooks" / "sixdof.ipynb", as_version=4)
    os.environ["FELNN_NOTEBOOK_SMALL"] = "1"
    try:
        nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                resources={"metadata": {"path": str(root / "notebooks")}}).execute()  # fmt: skip
    finally:
        del os.environ["FELNN_NOTEBOOK_SMALL"]
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs)
    assert "relative residual per joint" in text


@pytest.mark.slow
def test_sixdof_fel_full_run(tmp_path):
    """experiments/sixdof_fel.py at full length: every rule cuts every joint's MSE."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "experiments" / "sixdof_fel.py"
    subprocess.run([sys.executable, str(script), "--out", str(tmp_path)], check=True)
    res = json.loads((tmp_path / "results.json").read_text())
    for rule in ("normalized", "nlms", "rls"):
        assert res["rules"][rule]["stopped"] is None
        assert min(res["rules"][rule]["ratio_to_pd"]) > 100
