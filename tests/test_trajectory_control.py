import math

import pytest
import torch

import felnn
from felnn import PDController, Puma260Params, Trajectory, multisine


def test_from_function_autograd_derivatives_match_analytic():
    def fn(t):
        return torch.stack([torch.sin(2 * t), t**3, torch.cos(t) * t], dim=1)

    tr = Trajectory.from_function(fn, 2.0, 0.01)
    t = tr.t
    assert torch.allclose(tr.qd[:, 0], 2 * torch.cos(2 * t))
    assert torch.allclose(tr.qdd[:, 1], 6 * t)
    assert torch.allclose(tr.qdd[:, 2], -2 * torch.sin(t) - t * torch.cos(t))
    assert len(tr) == 200 and tr.duration == pytest.approx(2.0)


@pytest.mark.parametrize("make", [felnn.training_pattern, felnn.test_pattern])
def test_default_patterns_are_periodic_and_within_limits(make):
    tr = make()
    assert tr.duration == pytest.approx(6.0)
    tr.check_limits(Puma260Params().joint_limits)
    # The generator is periodic: two periods repeat exactly, so there is no jump at
    # the seam between repetitions in position, velocity or acceleration.
    two = multisine((0.0,), ((1.0, 0.5),), ((0.3, 1.0),), period=6.0, duration=12.0, dt=0.01)
    assert torch.allclose(two.q[600], two.q[0]) and torch.allclose(two.qd[600], two.qd[0])
    assert torch.allclose(two.qdd[600], two.qdd[0])


def test_training_pattern_ends_where_it_starts_with_continuous_derivatives():
    tr = felnn.training_pattern()
    # The next repetition's first sample is the analytic value at t = 6 s = t at 0.
    dt = tr.dt
    for x, dx in ((tr.q, tr.qd), (tr.qd, tr.qdd)):
        # A forward step from the last sample lands on the first sample to O(dt^2).
        assert (x[-1] + dt * dx[-1] - x[0]).abs().max() < 5 * dt**2 * 10


def test_training_pattern_moves_all_joints_and_test_is_faster():
    tr, te = felnn.training_pattern(), felnn.test_pattern()
    span = tr.q.max(0).values - tr.q.min(0).values
    assert (span > 0.5).all()
    ratio = te.qd.pow(2).mean(0).sqrt() / tr.qd.pow(2).mean(0).sqrt()
    assert ((ratio > 1.6) & (ratio < 2.4)).all()


def test_trajectory_rejects_nan_and_bad_shapes():
    q = torch.zeros(10, 3)
    q[4, 1] = float("nan")
    with pytest.raises(ValueError, match="sample 4, joint 1"):
        Trajectory.from_arrays(q, torch.zeros(10, 3), torch.zeros(10, 3), dt=0.01)
    with pytest.raises(ValueError, match="shape"):
        Trajectory.from_arrays(torch.zeros(10), torch.zeros(10), torch.zeros(10), dt=0.01)
    with pytest.raises(ValueError, match="dt"):
        Trajectory.from_arrays(torch.zeros(10, 3), torch.zeros(10, 3), torch.zeros(10, 3), dt=-1.0)
    with pytest.raises(ValueError, match="joint 2"):
        bad = Trajectory.from_arrays(
            torch.full((10, 3), 0.1) + torch.tensor([0, 9.0, 0]), torch.zeros(10, 3), torch.zeros(10, 3), 0.01
        )
        bad.check_limits(Puma260Params().joint_limits)


def test_pd_is_eq5_with_backward_difference():
    pd = PDController(kp=60.0, kd=1.2, dt=0.01)
    pd.reset(torch.tensor([0.0, 0.0, 0.0]))
    v = pd(torch.tensor([0.1, 0.2, 0.3]), torch.tensor([1.0, 0.0, -1.0]), torch.tensor([0.01, 0.02, 0.03]))
    vel = torch.tensor([0.01, 0.02, 0.03]) / 0.01
    expected = 60 * (torch.tensor([0.1, 0.2, 0.3]) - torch.tensor([0.01, 0.02, 0.03])) + 1.2 * (
        torch.tensor([1.0, 0.0, -1.0]) - vel
    )
    assert torch.allclose(v, expected.double())
    pd_true = PDController(60.0, 1.2, velocity="true")
    v2 = pd_true(torch.zeros(3), torch.ones(3), torch.zeros(3), torch.full((3,), 0.5))
    assert torch.allclose(v2, torch.full((3,), 0.6, dtype=torch.float64))


def test_pd_rejects_negative_gains():
    with pytest.raises(ValueError, match="kp"):
        PDController(kp=-1.0, kd=1.0)
    with pytest.raises(ValueError, match="kd"):
        PDController(kp=1.0, kd=[1.0, math.nan, 1.0])
    with pytest.raises(ValueError, match="velocity"):
        PDController(1.0, 1.0, velocity="magic")


def _pd_run(kp, kd):
    plant = felnn.PumaPlant()
    h = felnn.run(plant, None, PDController(kp, kd), felnn.training_pattern(), 1, keep_traces=(0,))
    plant.close()
    return h


def test_calibration_pd_only_leaves_something_to_learn():
    """The PD calibration: joint-2 RMS >= 0.02 rad at Kp=60/Kd=1.2, worse at 20/0.4,
    with overshoot, and both loops stable."""
    stiff, soft = _pd_run(60.0, 1.2), _pd_run(20.0, 0.4)
    rms_stiff, rms_soft = stiff.mse[0].sqrt(), soft.mse[0].sqrt()
    assert rms_stiff[1] >= 0.02
    assert (rms_soft > rms_stiff).all()
    assert stiff.stopped is None and soft.stopped is None
    # Overshoot: after the desired joint-2 angle peaks, the realized one goes past it.
    tr = soft.traces[0]
    qd2, q2 = tr["q_desired"][:, 1], tr["q"][:, 1]
    assert (q2.max() > qd2.max()) or (q2.min() < qd2.min())


def test_feedback_delay_holds_back_the_feedback_voltage_by_whole_periods(plant):
    """delay_steps=d: the V_f that reaches the motor (and teaches the model) at period k
    is the PD output of period k - d, and zero for the first d periods."""
    from felnn import FELController

    delayed, direct = PDController(60.0, 1.2), PDController(60.0, 1.2)
    ctrl = FELController(None, delayed, delay_steps=3)
    ctrl.reset([0.0] * 3)
    direct.reset([0.0] * 3)
    q_des = [[0.1 * k, -0.05 * k, 0.02 * k] for k in range(8)]
    out = [ctrl.feedback_voltage(q, [0.0] * 3, [0.0] * 3) for q in q_des]
    ref = [direct.compute(q, [0.0] * 3, [0.0] * 3) for q in q_des]
    assert out[:3] == [[0.0] * 3] * 3 and out[3:] == ref[:5]
    # In the loop: the applied V_f starts with d zero periods, and a checkpointed
    # delay line continues exactly.
    traj = felnn.training_pattern()
    pd = PDController(60.0, 1.2)
    h = felnn.run(plant, None, pd, traj, 1, controller=FELController(None, pd, 2), keep_traces=(0,))
    assert torch.equal(h.traces[0]["v_fb"][:2], torch.zeros(2, 3, dtype=torch.float64))
    assert not torch.equal(h.traces[0]["v_fb"][2], torch.zeros(3, dtype=torch.float64))
    state = ctrl.state_dict()
    again = FELController(None, PDController(60.0, 1.2), delay_steps=3)
    again.load_state_dict(state)
    assert again.feedback_voltage([0.3] * 3, [0.0] * 3, [0.0] * 3) == ctrl.feedback_voltage(
        [0.3] * 3, [0.0] * 3, [0.0] * 3
    )
