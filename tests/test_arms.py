"""Any serial arm from a URDF: loading, dynamics and regressor against pinocchio, the
general plant, its motors, gains and patterns, and FEL on the 7-DOF arms."""

import json
import math
import os

import numpy as np
import pytest
import torch
from conftest import PHYSICS_RTOL

import felnn
from felnn.plant import ArmPlant, JointMotor, URDFError, load_urdf, symbolic_true_weights
from felnn.plant.arm_dynamics import mass_matrix, rnea
from felnn.plant.chain import puma260_chain
from felnn.plant.urdf import chain_to_urdf
from felnn.regressor import joint_torque_regressor, regressor_basis
from felnn.symbolic import symbolic_basis

pin = pytest.importorskip("pinocchio")


def _data(name: str) -> str:
    import pybullet_data

    return os.path.join(pybullet_data.getDataPath(), name)


def _puma_urdf(tmp_path, dof: int, payload: float = 0.0) -> str:
    params = felnn.Puma260Params()
    path = tmp_path / f"puma{dof}_{payload}.urdf"
    path.write_text(chain_to_urdf(puma260_chain(params, payload, dof), limits=params.limits_for(dof)))
    return str(path)


ROBOT_FILES = {"iiwa": ("kuka_iiwa/model.urdf", None), "panda": ("franka_panda/panda.urdf", "panda_link8")}


def _robot(name: str, tmp_path):
    """(URDF path, end link) of every robot the checks run on."""
    if name.startswith("puma"):
        return _puma_urdf(tmp_path, int(name[4:])), None
    file, end = ROBOT_FILES[name]
    return _data(file), end


def _pinocchio(path: str, arm, payload: float = 0.0):
    """pinocchio's own model of the same file: joints off the chain locked at 0, and a
    payload added as a point mass at the last joint's origin."""
    model = pin.buildModelFromUrdf(path)
    lock = [i for i in range(1, model.njoints) if model.names[i] not in arm.joint_names]
    if lock:
        model = pin.buildReducedModel(model, lock, pin.neutral(model))
    if payload:
        model.inertias[model.njoints - 1] = model.inertias[model.njoints - 1] + pin.Inertia(
            payload, np.zeros(3), np.zeros((3, 3))
        )
    return model


def _pinocchio_voltage(model, plant, q, qd, qdd) -> np.ndarray:
    """pinocchio's RNEA plus the plant's motor model: the voltage (n, dof)."""
    data = model.createData()
    a, b, fc, c = (np.array([getattr(m, k) for m in plant.motors]) for k in ("armature", "viscous", "coulomb", "gain"))
    return np.stack([
        (pin.rnea(model, data, _pin_q(model, x), y, z) + a * z + b * y + fc * np.tanh(y / plant.coulomb_width)) / c
        for x, y, z in zip(q.numpy(), qd.numpy(), qdd.numpy())
    ])  # fmt: skip


def _states(arm, n: int, seed: int = 0, slow: bool = True):
    """States within the joint limits; slow velocities inside the smooth-sign band."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([max(a, -math.pi) for a, _ in arm.limits], dtype=torch.float64)
    hi = torch.tensor([min(b, math.pi) for _, b in arm.limits], dtype=torch.float64)
    q = lo + (hi - lo) * torch.rand(n, arm.dof, generator=g, dtype=torch.float64)
    qd = torch.randn(n, arm.dof, generator=g, dtype=torch.float64) * (0.02 if slow else 1.0)
    qdd = torch.randn(n, arm.dof, generator=g, dtype=torch.float64)
    return q, qd, qdd


def _rel(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / np.abs(b).max())


ROBOT_NAMES = ["puma3", "puma6", "iiwa", "panda"]


# ---------------------------------------------------------------------- loading
@pytest.mark.parametrize("name", ["iiwa", "panda"])
def test_urdf_joints_axes_origins_and_inertias_match_pinocchio(name, tmp_path):
    path, end = _robot(name, tmp_path)
    arm = load_urdf(path, end)
    model = _pinocchio(path, arm)
    assert arm.dof == 7 == model.nv
    assert list(arm.joint_names) == list(model.names)[1:]
    for i, joint in enumerate(arm.joints, start=1):
        placement = model.jointPlacements[i]
        origin = np.array(joint.origin)
        assert np.allclose(origin[:3, :3], placement.rotation, atol=1e-12)
        assert np.allclose(origin[:3, 3], placement.translation, atol=1e-12)
        assert np.allclose(model.inertias[i].toDynamicParameters(), arm.bodies[i - 1].dynamic_parameters(), atol=1e-12)
    # Every joint of both arms turns about its own z axis, as pinocchio's JointModelRZ.
    assert all(np.allclose(j.axis, (0, 0, 1)) for j in arm.joints)
    assert all(model.joints[i].shortname() == "JointModelRZ" for i in range(1, model.njoints))


def test_panda_without_end_link_takes_the_arm_chain_and_merges_the_hand():
    arm = load_urdf(_data("franka_panda/panda.urdf"))
    assert arm.dof == 7 and "panda_hand" in arm.bodies[-1].links and "panda_leftfinger" in arm.bodies[-1].links
    assert arm.joint_names == load_urdf(_data("franka_panda/panda.urdf"), "panda_link8").joint_names


_LINK = '<link name="{n}"><inertial><mass value="{m}"/><inertia ixx="{i}" ixy="0" ixz="0" iyy="{i}" iyz="0" izz="{i}"/></inertial></link>'


def _urdf(tmp_path, joints: list[tuple], links=None, name="t.urdf", extra="") -> str:
    """A small URDF: joints (name, type, parent, child[, extra xml])."""
    names = {j[2] for j in joints} | {j[3] for j in joints}
    body = "".join((links or {}).get(n, _LINK.format(n=n, m=1.0, i=0.01)) for n in sorted(names))
    js = "".join(
        f'<joint name="{j[0]}" type="{j[1]}"><parent link="{j[2]}"/><child link="{j[3]}"/>'
        f'<origin xyz="0 0 0.1"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" velocity="3" effort="10"/>'
        f"{j[4] if len(j) > 4 else ''}</joint>"
        for j in joints
    )
    path = tmp_path / name
    path.write_text(f'<?xml version="1.0"?><robot name="t">{body}{js}{extra}</robot>')
    return str(path)


def test_a_plain_serial_urdf_needs_no_other_argument(tmp_path):
    path = _urdf(tmp_path, [("j1", "revolute", "base", "l1"), ("j2", "continuous", "l1", "l2")])
    with ArmPlant(path) as plant:
        assert plant.dof == 2 and plant.limits[1] == (-math.inf, math.inf)
        q = plant.step([1.0, -1.0])
        assert q.shape == (2,) and torch.isfinite(q).all()


def test_missing_mesh_files_do_not_matter(tmp_path):
    mesh = '<visual><geometry><mesh filename="package://nowhere/missing.stl"/></geometry></visual>'
    links = {
        "l1": f'<link name="l1"><inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>{mesh}</link>'
    }
    path = _urdf(tmp_path, [("j1", "revolute", "base", "l1")], links)
    assert load_urdf(path).dof == 1


_BAD = {
    "prismatic joint": ([("j1", "revolute", "base", "l1"), ("slide", "prismatic", "l1", "l2")], None, "'slide'"),
    "floating base": ([("free", "floating", "world", "l1"), ("j1", "revolute", "l1", "l2")], None, "'free'"),
    "mimic joint": ([("j1", "revolute", "base", "l1"), ("j2", "revolute", "l1", "l2", '<mimic joint="j1"/>')],
                    None, "'j2'"),
    "negative mass": ([("j1", "revolute", "base", "l1")], {"l1": _LINK.format(n="l1", m=-1.0, i=0.01)}, "'l1'"),
    "inertia not positive definite": ([("j1", "revolute", "base", "l1")],
                                      {"l1": _LINK.format(n="l1", m=1.0, i=-0.01)}, "'l1'"),
    "a body with no mass": ([("j1", "revolute", "base", "l1")], {"l1": '<link name="l1"/>'}, "'j1'"),
    "branching without an end link": (
        [("j1", "revolute", "base", "l1"), ("a", "revolute", "l1", "la"), ("b", "revolute", "l1", "lb")], None, "'la'"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(_BAD))
def test_bad_urdfs_name_the_joint_or_link_at_fault(tmp_path, case):
    joints, links, needle = _BAD[case]
    path = _urdf(tmp_path, joints, links)
    with pytest.raises(URDFError) as info:
        load_urdf(path)
    assert needle in str(info.value), str(info.value)


def test_an_end_link_that_does_not_exist_is_named(tmp_path):
    path = _urdf(tmp_path, [("j1", "revolute", "base", "l1")])
    with pytest.raises(URDFError, match="'hand'"):
        load_urdf(path, end_link="hand")
    with pytest.raises(FileNotFoundError, match="nowhere.urdf"):
        load_urdf(tmp_path / "nowhere.urdf")


# ---------------------------------------------------------------------- dynamics
@pytest.mark.parametrize("payload", [0.0, 0.5])
@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_dynamics_regressor_and_mass_matrix_match_pinocchio(name, payload, tmp_path):
    path, end = _robot(name, tmp_path)
    arm = load_urdf(path, end)
    if payload:
        arm = arm.with_payload(payload)
    model = _pinocchio(path, arm, payload)
    data = model.createData()
    q, qd, qdd = _states(arm, 200, slow=False)
    kin, params = arm.kinematics(), torch.tensor(arm.dynamic_parameters())
    tau = rnea(kin, params, q, qd, qdd)
    y = joint_torque_regressor(kin, q, qd, qdd)
    m = mass_matrix(kin, params, q)
    qs, qds, qdds = q.numpy(), qd.numpy(), qdd.numpy()
    ref_tau = np.stack([pin.rnea(model, data, a, b, c) for a, b, c in zip(qs, qds, qdds)])
    ref_y = np.stack([pin.computeJointTorqueRegressor(model, data, a, b, c).copy() for a, b, c in zip(qs, qds, qdds)])
    ref_m = np.stack([pin.crba(model, data, a).copy() for a in qs])
    ref_m = np.triu(ref_m) + np.triu(ref_m, 1).transpose(0, 2, 1)
    assert _rel(tau, ref_tau) < PHYSICS_RTOL
    assert _rel(y, ref_y) < PHYSICS_RTOL
    assert _rel(m, ref_m) < PHYSICS_RTOL


@pytest.mark.parametrize("payload", [0.0, 0.5])
@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_plant_truth_and_basis_weights_match_pinocchio_plus_the_motors(name, payload, tmp_path):
    path, end = _robot(name, tmp_path)
    plant = ArmPlant(path, end_link=end)
    try:
        if payload:
            plant.attach_payload(payload)
        model = _pinocchio(path, plant.arm, payload)
        data = model.createData()
        q, qd, qdd = _states(plant.arm, 200)
        ref = _pinocchio_voltage(model, plant, q, qd, qdd)
        a = np.array([m.armature for m in plant.motors])
        assert _rel(plant.inverse_dynamics(q, qd, qdd), ref) < PHYSICS_RTOL
        phi, w = plant.basis()(q, qd, qdd), plant.true_weights()
        v = torch.stack([f @ wj for f, wj in zip(phi, w)], -1)
        assert _rel(v, ref) < PHYSICS_RTOL
        ref_m = np.stack([pin.crba(model, data, x).copy() for x in q.numpy()[:20]])
        ref_m = np.triu(ref_m) + np.triu(ref_m, 1).transpose(0, 2, 1) + np.diag(a)
        assert _rel(plant.mass_matrix(q[:20]), ref_m) < PHYSICS_RTOL
    finally:
        plant.close()


def test_the_puma_truth_matches_pinocchio_on_its_own_urdf(tmp_path):
    """PumaPlant's independent Newton-Euler model against pinocchio on the URDF it loads."""
    for dof in (3, 6):
        plant = felnn.PumaPlant(dof=dof)
        arm = load_urdf(_puma_urdf(tmp_path, dof))
        model = _pinocchio(_puma_urdf(tmp_path, dof), arm)
        data = model.createData()
        q, qd, qdd = _states(arm, 100)
        motors = plant.params.motors_for(dof)
        a, b, fc, c = (np.array([getattr(m, k) for m in motors]) for k in ("armature", "viscous", "coulomb", "gain"))
        w = plant.params.coulomb_width
        ref = np.stack([(pin.rnea(model, data, x, y, z) + a * z + b * y + fc * np.tanh(y / w)) / c
                        for x, y, z in zip(q.numpy(), qd.numpy(), qdd.numpy())])  # fmt: skip
        assert _rel(plant.inverse_dynamics(q, qd, qdd), ref) < PHYSICS_RTOL
        plant.close()


def test_the_regressor_keeps_only_nonzero_columns_and_reduces_to_base_parameters():
    plant = ArmPlant.preset("iiwa")
    full = regressor_basis(plant, reduce=False)
    base = plant.basis()
    n = plant.dof
    # The last joint sees only its own link's parameters and motor; the first sees all.
    assert all(name.endswith(str(n)) for name in full.names[-1])
    assert {name[-1] for name in full.names[0]} == {str(j + 1) for j in range(n)}
    q, qd, qdd = _states(plant.arm, 400, seed=3, slow=False)
    for f in base(q, qd, qdd):
        # Base columns are linearly independent: full column rank over random states.
        assert torch.linalg.matrix_rank(f).item() == f.shape[1]
    plant.close()


# ---------------------------------------------------------------------- the plant
@pytest.mark.parametrize("name", ["iiwa", "panda"])
def test_one_physics_step_matches_the_independent_forward_dynamics(name):
    plant = ArmPlant.preset(name, control_dt=1e-3)
    g = torch.Generator().manual_seed(2)
    c = torch.tensor([m.gain for m in plant.motors], dtype=torch.float64)
    for q, qd, _ in zip(*_states(plant.arm, 10, seed=4, slow=False)):
        v = torch.randn(plant.dof, generator=g, dtype=torch.float64) * 3
        plant.reset(q, qd * 0.5)
        plant.step(v)
        acc = (plant.state()[1] - qd * 0.5) / plant.physics_dt
        expect = torch.linalg.solve(plant.mass_matrix(q), c * (v - plant.inverse_dynamics(q, qd * 0.5, 0 * q)))
        assert _rel(acc, expect) < PHYSICS_RTOL
    plant.close()


def test_motors_are_sized_from_the_urdf_limits_or_ideal():
    with ArmPlant.preset("iiwa") as plant:
        joint, motor = plant.arm.joints[0], plant.motors[0]
        assert motor.gain * motor.voltage_limit == pytest.approx(joint.effort)
        assert motor.viscous == pytest.approx(joint.effort / (2.0 * joint.velocity))
        assert motor.armature == pytest.approx(0.05 * motor.viscous)
    with ArmPlant.preset("iiwa", motors="ideal") as plant:
        q, qd, qdd = _states(plant.arm, 5)
        tau = rnea(plant.arm.kinematics(), torch.tensor(plant.arm.dynamic_parameters()), q, qd, qdd)
        assert _rel(plant.inverse_dynamics(q, qd, qdd), tau) < PHYSICS_RTOL
    with pytest.raises(ValueError, match="JointMotor"):
        ArmPlant.preset("iiwa", motors=[JointMotor(1.0, 0.0, 0.0, 0.0)])


@pytest.mark.parametrize("name", ["iiwa", "panda"])
def test_gains_and_patterns_for_any_arm(name):
    with ArmPlant.preset(name) as plant:
        pd = felnn.PDController.for_plant(plant)
        train, test = felnn.exciting_pattern(plant), felnn.test_pattern(plant)
        for traj in (train, test):
            traj.check_limits(plant.limits)
            assert (traj.qd.abs().amax(0) < torch.tensor(plant.velocity_limits)).all()
        speed = test.qd.square().mean(0).sqrt() / train.qd.square().mean(0).sqrt()
        assert ((speed > 1.7) & (speed < 2.05)).all(), speed.tolist()  # about twice as fast
        assert (test.q[:600] - train.q[::2][:600]).abs().max() > 0.1  # another path, not the same one faster
        h = felnn.run(plant, None, pd, train, 2)
        assert h.stopped is None and (h.mse[-1] > 1e-7).all() and (h.mse[-1] < 0.05).all()
    assert felnn.exciting_pattern(dof=6).n_joints == 6 and felnn.test_pattern().n_joints == 3


@pytest.mark.parametrize("name", ["iiwa", "panda"])
def test_smoke_rls_learns_on_a_seven_dof_arm(name):
    with ArmPlant.preset(name) as plant:
        train = felnn.exciting_pattern(plant)
        pd = felnn.PDController.for_plant(plant)
        pd_mse = felnn.run(plant, None, pd, train, 1).mse[0]
        model = felnn.BasisInverseDynamics(plant.basis())
        scales = list(model.subsystem_scales(train.q, train.qd, train.qdd))
        opt = felnn.RLSOptimizer(model.parameters(), scales=scales)
        h = felnn.run(plant, model, pd, train, 3, opt)
        assert h.stopped is None and (h.mse[-1] < 0.5 * pd_mse).all(), (h.mse[-1] / pd_mse).tolist()


def test_cli_runs_on_a_named_robot_and_resumes_exactly(tmp_path):
    from felnn.cli import main

    args = ["run", "exp2", "--robot", "panda", "--rule", "rls", "--repetitions", "3", "--checkpoint-every", "1",
            "--logdir", str(tmp_path), "--quiet", "--no-figures", "--set", "test=none"]  # fmt: skip
    assert main([*args, "--name", "a"]) == 0
    full = json.loads((tmp_path / "a" / "results.json").read_text())
    assert len(full["mse_first"]) == 7 and full["config"]["kp"] == "auto"
    import felnn.learning as learning

    real, calls = learning._Loop.repetition, {"n": 0}

    def stop_third(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:  # a Ctrl-C in repetition 2
            raise KeyboardInterrupt
        return real(*a, **k)

    learning._Loop.repetition = stop_third
    try:
        assert main([*args, "--name", "b"]) == 130
    finally:
        learning._Loop.repetition = real
    assert main([*args, "--name", "b"]) == 0
    resumed = json.loads((tmp_path / "b" / "results.json").read_text())
    assert resumed["mse_joint2"] == full["mse_joint2"] and resumed["weights"] == full["weights"]


def test_a_robot_that_is_no_file_is_bad_input(tmp_path):
    with pytest.raises(ValueError, match="nowhere.urdf"):
        felnn.ExperimentConfig.preset("exp2", robot=str(tmp_path / "nowhere.urdf"))
    with pytest.raises(ValueError, match="table2"):
        felnn.ExperimentConfig(robot="iiwa", tau="table2")


@pytest.mark.slow
def test_full_arm_result(tmp_path):
    """The table of docs/results.md: RLS on the iiwa and the Panda, 10 repetitions."""
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).parent.parent / "experiments" / "arm_fel.py"
    proc = subprocess.run([sys.executable, str(script), "--rules", "rls", "--out", str(tmp_path)], capture_output=True,
                          text=True, timeout=1800)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads((tmp_path / "arms.json").read_text())
    for row in rows:
        assert row["stopped"] is None and row["reps_to_10x"] is not None
        assert min(row["final_ratio"]) > 10


def _synthetic_urdf(tmp_path) -> str:
    """Every frame case at once: a fixed world-to-base joint with rpy, inertial rpy on
    every link, a non-unit axis off every coordinate axis, a continuous joint about -y, a
    fixed child with rpy, a revolute branch off the chain, and a last axis (1, 1, 0)."""

    def link(n, m, xyz="0 0 0", rpy="0 0 0", inertia="0.02 0.001 0.003 0.03 -0.002 0.04"):
        i = inertia.split()
        return (f'<link name="{n}"><inertial><origin xyz="{xyz}" rpy="{rpy}"/><mass value="{m}"/>'
                f'<inertia ixx="{i[0]}" ixy="{i[1]}" ixz="{i[2]}" iyy="{i[3]}" iyz="{i[4]}" izz="{i[5]}"/>'
                "</inertial></link>")  # fmt: skip

    def joint(n, t, p, c, xyz, rpy, axis="0 0 1"):
        return (f'<joint name="{n}" type="{t}"><parent link="{p}"/><child link="{c}"/><origin xyz="{xyz}" '
                f'rpy="{rpy}"/><axis xyz="{axis}"/><limit lower="-2" upper="2" velocity="3" effort="10"/></joint>')  # fmt: skip

    text = (
        '<robot name="synthetic"><link name="world"/>' + link("base", 2.0)
        + link("l1", 1.2, "0.05 0.02 0.1", "0.3 -0.7 1.1") + link("t1", 0.4, "0.01 0.03 0.0", "1.0 0.2 -0.5")
        + link("l2", 0.9, "0.1 0 0", "-0.4 0.9 0.2") + link("f", 0.3, "0 0.02 0.01", "0.5 0.5 0.5")
        + link("l3", 0.5, "0 0 0.05", "0.2 0.1 0.0")
        + joint("w", "fixed", "world", "base", "0.1 0.2 0.3", "0.2 0.1 -0.4")
        + joint("j1", "revolute", "base", "l1", "0 0 0.2", "0.1 0.2 0.3", "0.3 -0.5 0.8")
        + joint("tf", "fixed", "l1", "t1", "0.1 0 0.1", "0.7 -0.3 0.2")
        + joint("j2", "continuous", "t1", "l2", "0.2 0.1 0", "-0.2 0.4 0.1", "0 -1 0")
        + joint("fing", "revolute", "l2", "f", "0.05 0.05 0", "0.3 0.0 0.9", "1 0 0")
        + joint("j3", "revolute", "l2", "l3", "0.3 0 0", "0 1.5707963267948966 0", "1 1 0") + "</robot>"
    )  # fmt: skip
    path = tmp_path / "synthetic.urdf"
    path.write_text(text)
    return str(path)


def _pin_q(model, q: np.ndarray) -> np.ndarray:
    """pinocchio's configuration: a continuous joint is (cos, sin)."""
    out = []
    for i in range(1, model.njoints):
        out += [math.cos(q[i - 1]), math.sin(q[i - 1])] if model.joints[i].nq == 2 else [q[i - 1]]
    return np.array(out)


def test_any_frame_convention_matches_pinocchio(tmp_path):
    path = _synthetic_urdf(tmp_path)
    arm = load_urdf(path, "l3")
    assert arm.joint_names == ("j1", "j2", "j3") and "f" in arm.bodies[1].links
    model = _pinocchio(path, arm)
    data = model.createData()
    q, qd, qdd = _states(arm, 100, slow=False)
    kin, params = arm.kinematics(), torch.tensor(arm.dynamic_parameters())
    tau, y = rnea(kin, params, q, qd, qdd), joint_torque_regressor(kin, q, qd, qdd)
    ref = np.stack(
        [pin.rnea(model, data, _pin_q(model, a), b, c) for a, b, c in zip(q.numpy(), qd.numpy(), qdd.numpy())]
    )
    ref_y = np.stack([pin.computeJointTorqueRegressor(model, data, _pin_q(model, a), b, c).copy()
                      for a, b, c in zip(q.numpy(), qd.numpy(), qdd.numpy())])  # fmt: skip
    assert _rel(tau, ref) < PHYSICS_RTOL and _rel(y, ref_y) < PHYSICS_RTOL
    # The URDF the simulator loads describes the same arm.
    again = tmp_path / "again.urdf"
    again.write_text(arm.to_urdf())
    arm2 = load_urdf(again)
    assert np.abs(arm2.dynamic_parameters() - arm.dynamic_parameters()).max() < 1e-12
    assert max(np.abs(np.array(a.origin) - np.array(b.origin)).max() for a, b in zip(arm.joints, arm2.joints)) < 1e-12
    with ArmPlant(path, end_link="l3", control_dt=1e-3) as plant:
        c = torch.tensor([m.gain for m in plant.motors], dtype=torch.float64)
        for x, v in zip(*_states(plant.arm, 5, seed=9, slow=False)[:2]):
            volts = torch.ones(3, dtype=torch.float64)
            plant.reset(x, v)
            plant.step(volts)
            acc = (plant.state()[1] - v) / plant.physics_dt
            expect = torch.linalg.solve(plant.mass_matrix(x), c * (volts - plant.inverse_dynamics(x, v, 0 * x)))
            assert _rel(acc, expect) < PHYSICS_RTOL


def test_roll_pitch_yaw_is_exact_even_at_gimbal_lock():
    from felnn.plant.arm import _xyz_rpy

    def rot(r, p, y):
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        return rz @ ry @ rx

    worst = 0.0
    for k in range(200):
        pitch = math.copysign(math.pi / 2 - 10.0 ** -(k % 16), (-1) ** k) if k % 2 else 0.37 * k
        t = np.eye(4)
        t[:3, :3] = rot(0.1 * k, pitch, 0.3 * k)
        worst = max(worst, np.abs(rot(*_xyz_rpy(t)[1]) - t[:3, :3]).max())
    assert worst < 1e-13


def test_a_loop_is_refused_not_followed(tmp_path):
    path = _urdf(tmp_path, [("j1", "revolute", "base", "l1"), ("ab", "fixed", "a", "b"), ("ba", "fixed", "b", "a")])
    with pytest.raises(URDFError, match="not reachable"):
        load_urdf(path, "a")


def test_the_plant_has_no_joint_stops_and_stays_exact_past_a_limit():
    with ArmPlant.preset("iiwa", motors="ideal", control_dt=1e-3) as plant:
        q = torch.zeros(7, dtype=torch.float64)
        q[1] = plant.limits[1][1] - 1e-4
        qd = torch.zeros(7, dtype=torch.float64)
        qd[1] = 1.0
        plant.reset(q, qd)
        v = torch.zeros(7, dtype=torch.float64)
        plant.step(v)
        acc = (plant.state()[1] - qd) / plant.physics_dt
        expect = torch.linalg.solve(plant.mass_matrix(q), -plant.inverse_dynamics(q, qd, 0 * q))
        assert _rel(acc, expect) < PHYSICS_RTOL
        for _ in range(5):
            plant.step(v)
        state = plant.get_state()
        assert state["q"][1] > plant.limits[1][1]
        plant.set_state(state)  # a saved state past a limit restores


# ---------------------------------------------------------------------- symbolic basis
@pytest.mark.parametrize("payload", [0.0, 0.5])
@pytest.mark.parametrize("name", ["synthetic", "panda", pytest.param("iiwa", marks=pytest.mark.slow)])
def test_the_symbolic_basis_of_any_frames_matches_pinocchio(name, payload, tmp_path):
    """The generator on general frames: the synthetic arm's rpy origins and oblique axes,
    the Panda's frames turned by +-pi/2 (snapped), the iiwa's seven joints."""
    if name == "synthetic":
        path, end = _synthetic_urdf(tmp_path), "l3"
    else:
        path, end = _robot(name, tmp_path)
    with ArmPlant(path, end_link=end) as plant:
        basis = symbolic_basis(plant, merge="kind")
        if payload:
            plant.attach_payload(payload)
        q, qd, qdd = _states(plant.arm, 200)
        ref = _pinocchio_voltage(_pinocchio(path, plant.arm, payload), plant, q, qd, qdd)
        w = symbolic_true_weights(basis, plant.chain, plant.motors)
        v = torch.stack([f @ wj for f, wj in zip(basis(q, qd, qdd), w, strict=True)], -1)
        assert _rel(v, ref) < PHYSICS_RTOL


def test_the_symbolic_basis_reads_only_kinematics_of_a_general_arm():
    with ArmPlant.preset("panda") as plant:
        with pytest.raises(ValueError, match="structural=True needs"):
            symbolic_basis(plant, structural=True)
        with pytest.raises(ValueError, match="expected a Chain, a Kinematics"):
            symbolic_basis(object())


def test_the_regressor_basis_takes_autograd_and_inference_mode():
    """The reused workspace is for plain calls: inputs that need a gradient go through a
    differentiable path, and inference mode never leaves a workspace others cannot write."""
    with ArmPlant.preset("iiwa") as plant:
        basis = plant.basis()
        q, qd, qdd = _states(plant.arm, 5)
        ref = basis(q, qd, qdd)
        qg = q.clone().requires_grad_(True)
        out = basis(qg, qd, qdd)
        assert all(torch.allclose(a, b, rtol=1e-12, atol=1e-12) for a, b in zip(out, ref))
        sum(x.sum() for x in out).backward()
        assert qg.grad is not None and torch.isfinite(qg.grad).all()
        with torch.inference_mode():
            inside = basis(q, qd, qdd)
        again = basis(q, qd, qdd)
        assert all(torch.equal(a, b) for a, b in zip(again, ref)) and all(
            torch.equal(a, b) for a, b in zip(inside, ref)
        )
        empty = basis(q[:0], qd[:0], qdd[:0])
        assert [x.shape for x in empty] == [(0, s) for s in basis.sizes]


def test_puma_plant_has_no_robot_presets():
    with pytest.raises(TypeError, match=r"ArmPlant.preset\('iiwa'\)"):
        felnn.PumaPlant.preset("iiwa")
