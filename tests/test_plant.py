"""The plant against independent computations: Newton-Euler, a symbolic Lagrangian,
and an integrator that does not use PyBullet."""

import math

import pytest
import sympy as sp
import torch
from conftest import INTEGRATION_RTOL, PHYSICS_RTOL, random_states, rel_err

import felnn
from felnn import LinkParams, Puma260Params, PumaPlant, table1_features
from felnn.plant.chain import puma260_chain
from felnn.plant.ground_truth import forward_dynamics, motor_vectors
from felnn.plant.rne import mass_matrix, rne
from felnn.plant.urdf import chain_to_urdf


def _sympy_lagrangian_torques(params: Puma260Params, payload: float, q, qd, qdd):
    """An independent derivation: Lagrange's equations of the chain's point masses
    and rigid bodies, in sympy, evaluated numerically."""
    chain = puma260_chain(params, payload)
    th = sp.symbols("th1:4")
    w = sp.symbols("w1:4")
    t = sp.Symbol("t")
    funcs = [sp.Function(f"q{i}")(t) for i in range(3)]

    def rot(axis, a):
        c, s = sp.cos(a), sp.sin(a)
        if axis == (0.0, 0.0, 1.0):
            return sp.Matrix([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        return sp.Matrix([[c, 0, s], [0, 1, 0], [-s, 0, c]])

    R = sp.eye(3)
    p = sp.zeros(3, 1)
    T = 0
    U = 0
    for i in range(3):
        p = p + R * sp.Matrix(chain.origins[i])
        R = R * rot(chain.axes[i], funcs[i])
        for b in chain.bodies[i]:
            c = p + R * sp.Matrix(b.com)
            v = c.diff(t)
            # Angular velocity from R^T dR/dt (skew-symmetric).
            Om = R.T * R.diff(t)
            om = sp.Matrix([Om[2, 1], Om[0, 2], Om[1, 0]])
            inertia = sp.diag(*b.inertia)
            T += sp.Rational(1, 2) * b.mass * (v.T * v)[0] + sp.Rational(1, 2) * (om.T * inertia * om)[0]
            U += b.mass * params.gravity * c[2]
    L = T - U
    eqs = []
    for i in range(3):
        e = sp.diff(sp.diff(L, funcs[i].diff(t)), t) - sp.diff(L, funcs[i])
        eqs.append(e)
    dd = sp.symbols("dd1:4")
    subs = {}
    for i in range(3):
        subs[funcs[i].diff(t, 2)] = dd[i]
    for i in range(3):
        subs[funcs[i].diff(t)] = w[i]
    for i in range(3):
        subs[funcs[i]] = th[i]
    exprs = [e.subs(subs) for e in eqs]
    f = sp.lambdify((th, w, dd), exprs, "math")
    return torch.tensor([f(a.tolist(), b.tolist(), c.tolist()) for a, b, c in zip(q, qd, qdd)], dtype=torch.float64)


def test_rne_matches_symbolic_lagrangian(rng):
    params = Puma260Params()
    q, qd, qdd = random_states(rng, 8)
    for payload in (0.0, 0.315):
        ref = _sympy_lagrangian_torques(params, payload, q, qd, qdd)
        got = rne(puma260_chain(params, payload), q, qd, qdd, params.gravity)
        assert rel_err(got, ref) < PHYSICS_RTOL


@pytest.mark.parametrize("payload", [0.0, 0.315])
def test_true_weights_span_inverse_dynamics_exactly(rng, plant, payload):
    if payload:
        plant.attach_payload(payload)
    q, qd, qdd = random_states(rng, 2000)
    v_ref = plant.inverse_dynamics(q, qd, qdd)
    w = plant.true_weights()
    feats = table1_features(q, qd, qdd, plant.params.coulomb_width)
    v_basis = torch.stack([f @ wj for f, wj in zip(feats, w)], -1)
    assert rel_err(v_basis, v_ref) < PHYSICS_RTOL


def test_payload_changes_every_weight_but_friction(plant):
    before = plant.true_weights()
    plant.attach_payload(0.315)
    after = plant.true_weights()
    friction = {0: {15, 16}, 1: {12, 13}, 2: {7, 8}}  # zero-based: viscous and Coulomb
    for j, (a, b) in enumerate(zip(before, after)):
        for k in range(len(a)):
            if k in friction[j]:
                assert a[k] == b[k]
            else:
                assert a[k] != b[k], f"joint {j + 1} weight {k + 1} did not change"
    plant.detach_payload()
    assert all(torch.equal(a, b) for a, b in zip(before, plant.true_weights()))


@pytest.mark.parametrize("payload", [0.0, 0.315])
def test_one_physics_step_matches_independent_forward_dynamics(rng, payload):
    plant = PumaPlant(control_dt=1e-3)  # one physics step per control step
    if payload:
        plant.attach_payload(payload)
    q, qd, _ = random_states(rng, 20, q_scale=1.5)
    volts = torch.randn(20, 3, generator=rng, dtype=torch.float64) * 3
    for i in range(20):
        plant.reset(q[i], qd[i])
        plant.step(volts[i])
        _, qd1 = plant.state()
        acc = (qd1 - qd[i]) / plant.physics_dt
        ref = plant.forward_dynamics(q[i], qd[i], volts[i])
        assert rel_err(acc, ref) < PHYSICS_RTOL
    plant.close()


def _independent_rollout(params, payload, q0, qd0, volts_per_control, n_sub, dt):
    """Semi-implicit Euler with the Newton-Euler forward dynamics: no PyBullet."""
    chain = puma260_chain(params, payload)
    q, qd = q0.clone(), qd0.clone()
    out = []
    for v in volts_per_control:
        for _ in range(n_sub):
            qdd = forward_dynamics(params, chain, q, qd, v)
            qd = qd + dt * qdd
            q = q + dt * qd
        out.append(q.clone())
    return torch.stack(out)


def test_zero_voltage_fall_under_gravity_matches_independent_model(plant):
    q0 = torch.tensor([0.0, 0.3, 0.4], dtype=torch.float64)
    plant.reset(q0)
    got = torch.stack([plant.step(torch.zeros(3)) for _ in range(100)])  # 1 s
    ref = _independent_rollout(
        plant.params, 0.0, q0, torch.zeros(3, dtype=torch.float64), [torch.zeros(3)] * 100, 10, 1e-3
    )
    # The arm really falls (motors and damping are off) ...
    assert (got[-1, 1] - q0[1]).abs() > 0.3
    # ... exactly as the independent model predicts.
    assert rel_err(got, ref) < INTEGRATION_RTOL


def test_closed_loop_3s_matches_independent_integrator(plant):
    """3 s of PD control at 1 kHz physics against the same equations integrated
    without PyBullet, the controller evaluated on the reference's own states."""
    traj = felnn.training_pattern()
    pd_a = felnn.PDController(20.0, 0.4)
    pd_b = felnn.PDController(20.0, 0.4)
    q0, qd0 = traj.q[0], traj.qd[0]
    qa = plant.reset(q0, qd0)
    pd_a.reset(qa)
    chain = puma260_chain(plant.params)
    qb, wb = q0.clone(), qd0.clone()
    pd_b.reset(qb)
    a_hist, b_hist = [], []
    for k in range(300):
        va = pd_a(traj.q[k], traj.qd[k], qa)
        vb = pd_b(traj.q[k], traj.qd[k], qb)
        vb = vb.clamp(-10, 10)
        qa = plant.step(va)
        for _ in range(10):
            qdd = forward_dynamics(plant.params, chain, qb, wb, vb)
            wb = wb + 1e-3 * qdd
            qb = qb + 1e-3 * wb
        a_hist.append(qa)
        b_hist.append(qb.clone())
    a, b = torch.stack(a_hist), torch.stack(b_hist)
    assert rel_err(a, b) < INTEGRATION_RTOL


def test_closed_loop_agrees_with_scipy_rk45_to_integration_order(plant):
    scipy = pytest.importorskip("scipy.integrate")
    chain = puma260_chain(plant.params)
    v = torch.tensor([1.0, 2.5, 0.8], dtype=torch.float64)
    q0 = torch.tensor([0.1, 0.5, 0.6], dtype=torch.float64)
    plant.reset(q0)
    for _ in range(50):
        q = plant.step(v)

    def f(_, y):
        y = torch.tensor(y, dtype=torch.float64)
        return torch.cat([y[3:], forward_dynamics(plant.params, chain, y[:3], y[3:], v)]).tolist()

    sol = scipy.solve_ivp(f, (0, 0.5), [*q0.tolist(), 0, 0, 0], rtol=1e-10, atol=1e-12)
    # Semi-implicit Euler is first order: 1 ms steps give errors of about 1e-3 rad.
    assert (q - torch.tensor(sol.y[:3, -1])).abs().max() < 5e-3


def test_mass_matrix_matches_pybullet_and_is_symmetric(rng, plant):
    q, _, _ = random_states(rng, 10)
    m = mass_matrix(puma260_chain(plant.params), q)
    for i in range(10):
        pb = torch.tensor(plant.simulator.mass_matrix(q[i].tolist()), dtype=torch.float64)
        assert rel_err(pb, m[i]) < PHYSICS_RTOL
    assert torch.allclose(m, m.transpose(-1, -2))


def test_payload_in_pybullet_matches_independent_model_after_attach_and_detach(rng):
    plant = PumaPlant(control_dt=1e-3)
    q, qd, _ = random_states(rng, 6, q_scale=1.5)
    for mass in (0.315, 0.0, 1.0):
        plant.attach_payload(mass)
        for i in range(6):
            plant.reset(q[i], qd[i])
            v = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
            plant.step(v)
            acc = (plant.state()[1] - qd[i]) / plant.physics_dt
            assert rel_err(acc, plant.forward_dynamics(q[i], qd[i], v)) < PHYSICS_RTOL
    plant.close()


def test_voltage_saturates_at_motor_limit(plant):
    lim = plant.params.motors[0].voltage_limit
    plant.reset()
    plant.step(torch.tensor([100.0, -100.0, 1.0]))
    assert plant.last_voltage.tolist() == [lim, -lim, 1.0]


def test_two_runs_are_bitwise_equal():
    traj = felnn.training_pattern()
    outs = []
    for _ in range(2):
        p = PumaPlant()
        pd = felnn.PDController(60, 1.2)
        q = p.reset(traj.q[0], traj.qd[0])
        pd.reset(q)
        qs = []
        for k in range(200):
            q = p.step(pd(traj.q[k], traj.qd[k], q))
            qs.append(q)
        outs.append(torch.stack(qs))
        p.close()
    assert torch.equal(outs[0], outs[1])


def test_encoder_quantization():
    res = 2 * math.pi / 4000
    p = PumaPlant(encoder_resolution=res)
    q = p.reset([0.1234, 0.5, 0.3])
    assert torch.allclose(q / res, (q / res).round(), atol=1e-9)
    assert not torch.equal(q, p.state()[0])
    p.close()


def test_plants_run_side_by_side_independently():
    a, b = PumaPlant(), PumaPlant()
    a.reset([0, 0.5, 0.5])
    b.reset([0, -0.5, 0.2])
    qa = a.step([0.0, 0.0, 0.0])
    b.step([3.0, 3.0, 3.0])
    a2 = PumaPlant()
    a2.reset([0, 0.5, 0.5])
    assert torch.equal(qa, a2.step([0.0, 0.0, 0.0]))
    for p in (a, b, a2):
        p.close()


def test_bad_inputs_name_the_bad_value(plant):
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        plant.step(torch.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        plant.step(torch.tensor([0.0, float("nan"), 0.0]))
    with pytest.raises(ValueError, match="finite"):
        plant.step_list([0.0, float("inf"), 0.0])
    with pytest.raises(ValueError, match="mass must be positive, got -1.0"):
        LinkParams(mass=-1.0, com_along=0.1, com_axis=0.0, inertia=(1e-3, 1e-3, 1e-4))
    with pytest.raises(ValueError, match="-0.2"):
        plant.attach_payload(-0.2)
    with pytest.raises(ValueError, match="dof"):
        PumaPlant(dof=7)
    with pytest.raises(ValueError, match="integer multiple"):
        PumaPlant(physics_dt=0.003, control_dt=0.01)


def test_parameters_are_plausible():
    """docs/reference.md, section 4: reflected rotor inertia and friction of the order of the
    link terms; gear ratios within 30-100."""
    p = Puma260Params()
    chain = puma260_chain(p)
    a, b, fc, c = motor_vectors(p)
    m = mass_matrix(chain, torch.tensor([[0.0, 0.6, 0.9]], dtype=torch.float64))[0].diagonal()
    ratio = a / m
    assert ((ratio > 0.3) & (ratio < 10)).all(), ratio
    grav = rne(
        chain,
        torch.tensor([0.0, 0.8, 0.8], dtype=torch.float64),
        torch.zeros(3, dtype=torch.float64),
        torch.zeros(3, dtype=torch.float64),
    ).abs()
    assert 0.05 < fc[1] / grav[1] < 1.0
    assert all(30 <= mm.gear_ratio <= 100 for mm in p.motors)


def test_urdf_is_generated_from_parameters():
    p = Puma260Params()
    text = chain_to_urdf(puma260_chain(p))
    assert repr(p.upper_arm_link.mass) in text
    assert repr(p.shoulder_offset) in text
    assert 'ixy="0"' in text


def test_puma_plant_reproduces_its_stored_fingerprint_bit_for_bit():
    """PumaPlant, now a configuration of ArmPlant, steps and learns exactly as the plant
    that produced the published PUMA numbers (tests/data/puma_reference.json)."""
    import json

    import puma_reference

    stored = json.loads(puma_reference.REFERENCE.read_text())
    made_on = stored.pop("machine")
    now = puma_reference.fingerprint()
    if made_on == puma_reference.machine():
        assert {k: now[k] == stored[k] for k in stored} == dict.fromkeys(stored, True)
        return
    # Another CPU or library build: BLAS and LAPACK may round the last bits otherwise, so
    # the bits are not comparable; the numbers must still agree far inside any printed digit.
    import warnings

    warnings.warn(f"the PUMA fingerprint was made on {made_on}; comparing numbers, not bits", stacklevel=1)
    for key in stored:
        for field in ("final", "mse"):
            if field in stored[key]:
                a, b = torch.tensor(now[key][field]), torch.tensor(stored[key][field])
                assert ((a - b).abs().max() / b.abs().max()).item() < 1e-9, (key, field)


@pytest.mark.parametrize("dof", [3, 6])
@pytest.mark.parametrize("payload", [0.0, 0.315])
def test_the_general_arm_truth_agrees_with_the_puma_truth(rng, dof, payload):
    """Two Newton-Euler codes written apart: the PUMA's chain model (rne.py) and the
    general arm's (arm_dynamics.py, on the ArmModel the PUMA is configured as)."""
    with PumaPlant(dof=dof) as plant:
        assert isinstance(plant, felnn.ArmPlant)
        if payload:
            plant.attach_payload(payload)
        q = (torch.rand(50, dof, generator=rng, dtype=torch.float64) * 2 - 1) * 1.5
        qd = torch.randn(50, dof, generator=rng, dtype=torch.float64)
        qdd = torch.randn(50, dof, generator=rng, dtype=torch.float64) * 3
        puma = plant.inverse_dynamics(q, qd, qdd)
        general = felnn.ArmPlant.inverse_dynamics(plant, q, qd, qdd)
        assert rel_err(general, puma) < PHYSICS_RTOL
        v = torch.randn(50, dof, generator=rng, dtype=torch.float64) * 3
        assert (
            rel_err(felnn.ArmPlant.forward_dynamics(plant, q, qd, v), plant.forward_dynamics(q, qd, v)) < PHYSICS_RTOL
        )
        a, _, _, _ = motor_vectors(plant.params, motors=plant.params.motors_for(dof))
        m = mass_matrix(plant.chain, q) + torch.diag(a)
        assert rel_err(plant.mass_matrix(q), m) < PHYSICS_RTOL
