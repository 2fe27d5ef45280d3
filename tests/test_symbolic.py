"""The symbolic subsystem basis against independent dynamics: a numpy Newton-Euler
written here, PyBullet's own inverse dynamics, and the hand-written Table 1."""

import os
import shutil

import numpy as np
import pytest
import torch
from conftest import PHYSICS_RTOL

import felnn
from felnn import BasisInverseDynamics, Puma260Params, PumaPlant, table1_features
from felnn.plant import symbolic_true_weights
from felnn.plant.chain import puma260_chain
from felnn.plant.table1_weights import table1_true_weights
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
    tau = plant.simulator.bias(q.tolist(), qd.tolist(), qdd.tolist())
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
    chain, motors, p = plant.chain, plant.params.motors_for(dof), plant.params
    q, qd, qdd = _states(dof, 40, seed=dof)
    ref = np.stack([
        _numpy_rne(chain, motors, p.coulomb_width, p.gravity, a.numpy(), b.numpy(), c.numpy())
        for a, b, c in zip(q, qd, qdd)
    ])  # fmt: skip
    bullet = np.stack([_bullet_volts(plant, a, b, c) for a, b, c in zip(q, qd, qdd)])
    scale = np.abs(ref).max(0)
    assert (np.abs(bullet - ref).max(0) / scale).max() < PHYSICS_RTOL
    # The plant's own pairing (Table 1 and its hand-derived weights for 3 DOF), and
    # every form of the generator with its weights; the basis is derived from the
    # nominal arm, so the payload tests that only the weights carry it.
    nominal = puma260_chain(p, dof=dof)
    candidates = {"plant": (plant.basis(), plant.true_weights())}
    for merge in ("compact", "kind", "all", "none"):
        basis = symbolic_basis(nominal, merge=merge, gravity=p.gravity, sign_width=p.coulomb_width)
        candidates[merge] = (basis, symbolic_true_weights(basis, chain, motors))
    for name, (basis, weights) in candidates.items():
        v = torch.stack([f @ w for f, w in zip(basis(q, qd, qdd), weights)], -1).numpy()
        assert (np.abs(v - ref).max(0) / scale).max() < PHYSICS_RTOL, name
    plant.close()


def _signed_matches(table, generated):
    """For each column of ``table``, the one column of ``generated`` equal to it up to
    sign, as (index, sign); fails unless that is a bijection."""
    matches = []
    for k in range(table.shape[1]):
        t = table[:, k]
        found = [
            (g, sign)
            for g in range(generated.shape[1])
            for sign in (1.0, -1.0)
            if ((generated[:, g] - sign * t).norm() / t.norm()).item() < 1e-12
        ]
        assert len(found) == 1, (k, found)
        matches.append(found[0])
    assert sorted(g for g, _ in matches) == list(range(generated.shape[1]))
    return matches


@pytest.mark.parametrize(
    "params, payload",
    [
        (Puma260Params(), 0.0),
        (Puma260Params(), 0.315),
        (Puma260Params(upper_arm=0.25, shoulder_offset=0.09, hand_mass=0.8), 0.0),
    ],
    ids=["nominal", "payload", "other-arm"],
)
def test_compact_three_dof_basis_is_table1(params, payload):
    """Run on the 3-DOF PUMA, the generator's compact form is Table 1: each of the 43
    hand-written functions is one generated function (up to sign), so the spans are
    equal, and the generated true weights are the hand-derived Table-1 weights."""
    chain = puma260_chain(params, payload=payload)
    q, qd, qdd = _states(3, 2000, seed=1)
    table = table1_features(q, qd, qdd, params.coulomb_width)
    basis = symbolic_basis(puma260_chain(params), gravity=params.gravity, sign_width=params.coulomb_width)
    assert basis.sizes == (17, 16, 10)
    generated = basis(q, qd, qdd)
    w_gen = symbolic_true_weights(basis, chain, params.motors)
    w_table = table1_true_weights(params, chain)
    for j in range(3):
        matches = _signed_matches(table[j], generated[j])
        expected = torch.tensor([sign * w_gen[j][g] for g, sign in matches], dtype=torch.float64)
        torch.testing.assert_close(w_table[j], expected, rtol=PHYSICS_RTOL, atol=0.0)
    # The merged forms are smaller exact bases: the smallest lies inside Table 1's span.
    smallest = symbolic_basis(puma260_chain(params), merge="all")(q, qd, qdd)
    for j in range(3):
        sol = torch.linalg.lstsq(table[j], smallest[j]).solution
        assert ((table[j] @ sol - smallest[j]).norm(dim=0) / smallest[j].norm(dim=0)).max() < 1e-9


@pytest.mark.parametrize("merge", ["compact", "kind"])
def test_counts_kinds_and_zero_terms(merge):
    chain = puma260_chain(Puma260Params(), dof=6)
    basis = symbolic_basis(chain, merge=merge)
    counts = basis.counts()
    assert counts["total"] == sum(counts["per_joint"]) == sum(counts["per_kind"].values())
    assert counts["per_kind"]["mixed"] == 0 and counts["per_kind"]["friction"] == 12
    assert set(k for row in basis.kinds for k in row) <= set(KINDS)
    # Every subsystem's weight is a nonzero linear form; none is identically zero.
    assert all(form for row in basis.weight_forms for form in row)
    generic = symbolic_basis(chain, merge=merge, structural=False)
    assert generic.counts()["total"] > counts["total"]
    # Each form merges some of the monomials and nothing more: fewer subsystems than
    # the monomials of its own trig form, and "kind" fewer than "compact".
    raw = derive(chain, merge="none", angle_sums=merge == "compact", eliminate="cos" if merge == "compact" else "sin")
    assert sum(len(s) for s in raw.subsystems) > counts["total"]
    if merge == "kind":
        assert counts["total"] < symbolic_basis(chain).counts()["total"]
    # The last joint only feels its own link: no term of joint 6 involves q1.
    assert all("C1" not in name and "S1" not in name for name in basis.names[5])


def test_compact_form_writes_angle_sums_and_group_rates():
    names = symbolic_basis(puma260_chain(Puma260Params())).names
    assert "-1*S23*(d2+d3)^2" in names[0] and "S2*S23*dd1" in names[0]
    assert "C3*dd2" in names[1] and "-1*S3*d2*d3" in names[1] and "C3" not in " ".join(names[0])
    # Without angle sums nothing has an identity to merge: compact is the monomials.
    chain = puma260_chain(Puma260Params(), dof=6)
    plain = symbolic_basis(chain, angle_sums=False, eliminate="sin")
    assert plain.sizes == symbolic_basis(chain, merge="none").sizes
    # A plant stands for its chain.
    with PumaPlant() as plant:
        assert symbolic_basis(plant).path == symbolic_basis(puma260_chain(plant.params)).path


def test_generated_module_is_cached_and_regenerated_on_change(tmp_path):
    params = Puma260Params()
    first = symbolic_basis(puma260_chain(params), cache_dir=tmp_path)
    again = symbolic_basis(puma260_chain(params), cache_dir=tmp_path)
    assert first.path == again.path and again.seconds == 0.0 and first.seconds > 0.0
    longer = symbolic_basis(puma260_chain(params.replace(upper_arm=0.25)), cache_dir=tmp_path)
    assert longer.path != first.path and longer.seconds > 0.0
    assert len(list(tmp_path.glob("*.py"))) == 2
    other_form = symbolic_basis(puma260_chain(params), merge="kind", cache_dir=tmp_path)
    assert other_form.path != first.path and other_form.sizes != first.sizes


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


@pytest.mark.parametrize("merge", ["compact", "kind", "all"])
def test_every_form_is_exact_on_an_arm_with_three_parallel_joints(merge):
    """Not the PUMA: a base joint, then three parallel pitch joints (a planar 3R arm on
    a turntable), bodies off every axis. The compact form's identities now span a run
    of three angles and rates (C234, (d2+d3+d4)^2); it must stay exact."""
    from felnn.plant.chain import Body, Chain

    bodies = tuple(
        (Body(f"link{i}", 1.0 + 0.3 * i, (0.0, 0.02 * (i - 1), 0.1 + 0.05 * i), (0.01, 0.012 + 0.001 * i, 0.008)),)
        for i in range(4)
    )
    chain = Chain(
        origins=((0.0, 0.0, 0.0), (0.0, 0.05, 0.3), (0.0, 0.0, 0.25), (0.0, -0.03, 0.2)),
        axes=((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0)),
        bodies=bodies,
    )
    motors = Puma260Params().motors_for(6)[:4]
    basis = symbolic_basis(chain, merge=merge)
    weights = symbolic_true_weights(basis, chain, motors)
    q, qd, qdd = _states(4, 30, seed=7)
    v = torch.stack([f @ w for f, w in zip(basis(q, qd, qdd), weights)], -1).numpy()
    ref = np.stack([
        _numpy_rne(chain, motors, basis.sign_width, 9.81, a.numpy(), b.numpy(), c.numpy())
        for a, b, c in zip(q, qd, qdd)
    ])  # fmt: skip
    assert (np.abs(v - ref).max(0) / np.abs(ref).max(0)).max() < PHYSICS_RTOL
    if merge == "compact":
        text = " ".join(n for row in basis.names for n in row)
        assert "C234" in text or "S234" in text
        assert "(d2+d3+d4)^2" in text


@pytest.mark.skipif(shutil.which("g++") is None and shutil.which("c++") is None, reason="inductor needs a C++ compiler")
def test_compiled_basis_matches_the_eager_one():
    """The straight-line form through torch.compile gives the eager subsystems and
    voltages to rounding (3-DOF compact basis: small enough to compile in seconds)."""
    basis = symbolic_basis(puma260_chain(Puma260Params()))
    q, qd, qdd = _states(3, 500, seed=11)
    weights = [torch.randn(s, generator=torch.Generator().manual_seed(s), dtype=torch.float64) for s in basis.sizes]
    eager = basis(q, qd, qdd)
    fused = basis.compiled_features()(q, qd, qdd)
    for e, f in zip(eager, fused, strict=True):
        torch.testing.assert_close(f, e, rtol=PHYSICS_RTOL, atol=1e-12)
    v = basis.compiled_voltages()(q, qd, qdd, weights)
    torch.testing.assert_close(
        v, torch.stack([f @ w for f, w in zip(eager, weights)], -1), rtol=PHYSICS_RTOL, atol=1e-12
    )
    # Another batch shape does not need its own compile or break the result.
    part = basis.compiled_features()(q[:6].reshape(2, 3, 3), qd[:6].reshape(2, 3, 3), qdd[:6].reshape(2, 3, 3))
    torch.testing.assert_close(part[0].reshape(6, -1), eager[0][:6], rtol=PHYSICS_RTOL, atol=1e-12)
    with pytest.raises(ValueError, match="weights must have shapes"):
        basis.compiled_voltages()(q, qd, qdd, weights[:2])


@pytest.mark.parametrize("merge", ["compact", "kind"])
def test_generated_basis_follows_the_input_device(merge):
    """No tensor in the generated code is pinned to the CPU: on the meta device (shapes
    only, no data), every output lands on the input's device and dtype. This is the
    check that runs without a GPU; the benchmark's --device cuda runs the real one."""
    basis = symbolic_basis(puma260_chain(Puma260Params(), dof=6), merge=merge)
    for dtype in (torch.float32, torch.float64):
        q = torch.empty(3000, 6, device="meta", dtype=dtype)  # over one chunk
        out = basis(q, q, q)
        assert [tuple(f.shape) for f in out] == [(3000, s) for s in basis.sizes]
        assert all(f.device.type == "meta" and f.dtype == dtype for f in out)
    # The benchmark's other torch paths: the batched Newton-Euler and the model layer.
    from felnn.plant.rne import rne

    q = torch.empty(10, 6, device="meta", dtype=torch.float64)
    assert rne(puma260_chain(Puma260Params(), dof=6), q, q, q, 9.81).device.type == "meta"
    model = BasisInverseDynamics(basis).to("meta")
    assert model(q, q, q).shape == (10, 6) and model(q, q, q).device.type == "meta"


def test_generator_rejects_what_it_cannot_do():
    from felnn.plant.chain import Chain

    skew = Chain(
        origins=((0.0, 0.0, 0.0),), axes=((0.6, 0.8, 0.0),), bodies=(puma260_chain(Puma260Params()).bodies[0],)
    )
    with pytest.raises(ValueError, match="joint 1 must have unit length"):
        derive(Chain(origins=skew.origins, axes=((0.6, 0.9, 0.0),), bodies=skew.bodies))
    with pytest.raises(ValueError, match="merge must be one of"):
        derive(puma260_chain(Puma260Params()), merge="some")
    with pytest.raises(ValueError, match="expected a Chain.*str"):
        symbolic_basis("puma")
    with pytest.raises(ValueError, match="eliminate must be one of.*'tan'"):
        symbolic_basis(puma260_chain(Puma260Params()), eliminate="tan")
    with pytest.raises(ValueError, match="angle_sums must be.*'yes'"):
        derive(puma260_chain(Puma260Params()), angle_sums="yes")


def test_an_oblique_axis_derives_and_matches_newton_euler(tmp_path):
    """Joint axes off the coordinate axes (Rodrigues' rotation in exact rationals),
    against the chain's independent Newton-Euler model."""
    from types import SimpleNamespace

    from felnn.plant.chain import Chain
    from felnn.plant.rne import rne

    puma = puma260_chain(Puma260Params())
    chain = Chain(origins=puma.origins, axes=((0.0, 0.0, 1.0), (0.6, 0.8, 0.0), (0.0, 0.6, -0.8)), bodies=puma.bodies)
    basis = symbolic_basis(chain, merge="kind", cache_dir=tmp_path)
    motor = SimpleNamespace(armature=0.0, viscous=0.0, coulomb=0.0, gain=1.0)
    w = symbolic_true_weights(basis, chain, [motor] * 3)
    g = torch.Generator().manual_seed(3)
    q, qd, qdd = (torch.randn(100, 3, generator=g, dtype=torch.float64) for _ in range(3))
    v = torch.stack([f @ wj for f, wj in zip(basis(q, qd, qdd), w, strict=True)], -1)
    ref = rne(chain, q, qd, qdd, 9.81)
    assert ((v - ref).abs().max() / ref.abs().max()).item() < PHYSICS_RTOL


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


@pytest.mark.parametrize("basis", ["merged", "compact"])
def test_sixdof_fel_script_smoke(tmp_path, basis):
    """experiments/sixdof_fel.py on 2 repetitions: NLMS learns on either basis, and a
    rule that diverges (tau = 0.01 s) is reported as stopped, not a crash."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "experiments" / "sixdof_fel.py"
    args = ["--repetitions", "2", "--rules", "nlms,normalized", "--rule-tau", "0.01", "--basis", basis]
    subprocess.run([sys.executable, str(script), *args, "--out", str(tmp_path)], check=True, capture_output=True)
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["basis"] == basis and res["counts"]["total"] == (160 if basis == "merged" else 915)
    nlms, diverged = res["rules"]["nlms"], res["rules"]["normalized"]
    assert nlms["stopped"] is None and all(r > 1.0 for r in nlms["ratio_to_pd"])
    assert diverged["stopped"] is not None
    assert (tmp_path / "sixdof.md").exists() and (tmp_path / "sixdof_learning.png").exists()


def test_six_dof_exciting_pattern_is_feasible_and_better_conditioned():
    """felnn.exciting_pattern(dof=6): periodic, within the limits and 8 V, and its
    normalized regressor is far better conditioned than the plain 6 s movement of
    experiments/sixdof_fel.py, whose Gram matrix is numerically singular."""
    plant = PumaPlant(dof=6)
    tr = felnn.exciting_pattern(dof=6)
    assert tr.n_joints == 6 and tr.duration == pytest.approx(12.0)
    tr.check_limits(plant.params.limits_for(6))
    assert plant.inverse_dynamics(tr.q, tr.qd, tr.qdd).abs().max() < 8.0
    plain = felnn.multisine(
        (0.0, 0.6, 0.9, 0.0, 0.4, 0.0),
        ((0.6, 0.3, 0.15), (0.5, 0.25, 0.12), (0.5, 0.25, 0.1), (0.8, 0.3, 0.2), (0.6, 0.3, 0.1), (0.9, 0.4, 0.2)),
        ((0.0, 1.3, 2.1), (0.4, 2.0, 0.7), (1.1, 0.2, 2.8), (2.2, 0.9, 1.7), (0.6, 2.4, 0.3), (1.5, 0.1, 2.6)),
        period=6.0, duration=6.0, dt=0.01,
    )  # fmt: skip

    def conditions(traj):
        out = []
        for f in plant.basis()(traj.q, traj.qd, traj.qdd):
            z = f / f.square().mean(0).sqrt()
            eig = torch.linalg.eigvalsh(z.T @ z / len(z))
            out.append((eig[-1] / eig[0].abs()).item())
        return out

    designed, before = conditions(tr), conditions(plain)
    assert max(designed) < 1e6 and min(before[:3]) > 1e9
    with pytest.raises(ValueError, match="dof must be 3 or 6"):
        felnn.exciting_pattern(dof=4)
    plant.close()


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
