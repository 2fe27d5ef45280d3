"""Baselines run in the same harness as FEL: computed torque and direct inverse modelling.

- :class:`ComputedTorque`: feedforward = the exact inverse dynamics of the desired
  trajectory ("strict modeling and precise parameter estimation"), the upper bound.
  It is the one controller allowed to read the plant's truth, and it reads it once: a
  frozen model of the arm as it was when the controller was built, so that a payload
  attached later is a model error it cannot learn.
- :func:`direct_inverse_learning`: paper Fig. 4a. A model learns from the *actual*
  movement, with error T - T_i, where T is the voltage that was applied and T_i the
  model's output on the measured (q, qd, qdd). It is not in the control loop while it
  learns (learning mode, feedback alone), and must be switched to the desired
  trajectory for control (control mode: :func:`felnn.run` with no optimizer). That
  mode switch, and the fact that it learns nothing in control mode, is what the paper
  criticises.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from felnn.control import PDController
from felnn.learning import History, batch_trajectories, start_measurement
from felnn.models import BasisInverseDynamics
from felnn.optim import FeedbackErrorRule
from felnn.tensorboard import log_repetition
from felnn.trajectory import Trajectory

__all__ = ["ComputedTorque", "direct_inverse_learning"]


class ComputedTorque(nn.Module):
    """Feedforward V_i = inverse_dynamics(q_d, qd_d, qdd_d), with no parameters.

    Args:
        inverse_dynamics: Maps (q, qd, qdd), shapes (..., n), to voltages (V), (..., n).
            Use :meth:`from_plant` for the exact model of a simulated arm.
    """

    def __init__(self, inverse_dynamics: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]):
        super().__init__()
        self._inverse_dynamics = inverse_dynamics

    @classmethod
    def from_plant(cls, plant) -> ComputedTorque:
        """The exact model of ``plant`` as it is now (later payload changes are not seen)."""
        return cls(plant.frozen_inverse_dynamics())

    def forward(self, q_d: torch.Tensor, qd_d: torch.Tensor, qdd_d: torch.Tensor) -> torch.Tensor:
        """Feedforward voltage (V), shape (..., n)."""
        return self._inverse_dynamics(q_d, qd_d, qdd_d)


def _central_differences(q: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Velocity and acceleration at samples 1..N-2 of q, shape (N, n)."""
    qd = (q[2:] - q[:-2]) / (2 * dt)
    qdd = (q[2:] - 2 * q[1:-1] + q[:-2]) / (dt * dt)
    return qd, qdd


def direct_inverse_learning(
    plant,
    model: BasisInverseDynamics,
    feedback: PDController,
    trajectory: Trajectory,
    repetitions: int,
    optimizer: FeedbackErrorRule,
    writer=None,
    *,
    start_repetition: int = 0,
    reset: bool = True,
) -> History:
    """Learning mode of direct inverse modelling: feedback alone drives the arm along
    ``trajectory`` while ``model`` learns the map from the actual movement to the
    applied voltage.

    After each repetition the measured angles give (q, qd, qdd) by central differences,
    and each sample k updates the model with error T_k - T_i(q_k, qd_k, qdd_k), where
    T_k = (V_{k-1} + V_k) / 2 is the applied voltage averaged over the two control
    periods that the central difference spans. The update is the same rule (and
    optimizer) as FEL, with this error in place of V_f.

    A :class:`felnn.BatchedPlant` runs B learners at once: ``model`` is then
    ``BasisInverseDynamics(batch=B)``, ``feedback`` a :class:`felnn.BatchedPDController`
    and ``trajectory`` one or B trajectories.

    Returns:
        A :class:`History` of the tracking under feedback alone (V_i is 0 in this mode).
    """
    if getattr(plant, "batch", None) is not None:
        return _direct_inverse_batched(plant, model, feedback, trajectory, repetitions, optimizer, start_repetition,
                                       reset)  # fmt: skip
    if not isinstance(model, BasisInverseDynamics):
        raise ValueError(f"direct inverse learning here needs a BasisInverseDynamics, got {type(model).__name__}")
    if not (isinstance(repetitions, int) and repetitions > 0):
        raise ValueError(f"repetitions must be a positive integer, got {repetitions!r}")
    n_samples, n, dt = len(trajectory), trajectory.n_joints, trajectory.dt
    update = optimizer.basis_updater(list(model.weights))
    q_des, qd_des = trajectory.q.tolist(), trajectory.qd.tolist()
    q = start_measurement(plant, trajectory, feedback, reset)
    hist = History(n)
    for r in range(repetitions):
        qs, vs = [q], []
        for k in range(n_samples):
            v = feedback.compute(q_des[k], qd_des[k], q)
            vs.append(v)
            q = plant.step_list(v)
            qs.append(q)
        q_meas = torch.tensor(qs, dtype=torch.float64)  # (N + 1, n)
        v_app = torch.tensor(vs, dtype=torch.float64)  # (N, n)
        qd_act, qdd_act = _central_differences(q_meas[:-1], dt)
        target = 0.5 * (v_app[:-2] + v_app[1:-1])
        feats = model.features(q_meas[1:-2], qd_act, qdd_act)
        weights = [w.detach() for w in model.weights]
        for k in range(len(target)):
            fk = tuple(f[k] for f in feats)
            error = [(target[k, j] - fk[j].dot(weights[j])).item() for j in range(n)]
            update(fk, error)
        err = torch.tensor(q_des, dtype=torch.float64) - q_meas[:-1]
        mse = err.square().mean(0).tolist()
        ms_fb = v_app.square().mean(0).tolist()
        hist.append(start_repetition + r, mse, [0.0] * n, ms_fb, ms_fb)
        if writer is not None:
            log_repetition(writer, start_repetition + r, model, mse, [0.0] * n, ms_fb, ms_fb)
        if not all(torch.isfinite(w).all() for w in model.weights):
            hist.stopped = f"non-finite weights after repetition {start_repetition + r}"
            break
    return hist


def _direct_inverse_batched(plant, model, feedback, trajectory, repetitions, optimizer, start_repetition,
                            reset) -> History:  # fmt: skip
    """:func:`direct_inverse_learning` for B arms in lockstep, each learner on its own arm's data."""
    batch = plant.batch
    if not isinstance(model, BasisInverseDynamics) or model.batch != batch:
        raise ValueError(f"a batched direct inverse learning needs BasisInverseDynamics(batch={batch})")
    if not (isinstance(repetitions, int) and repetitions > 0):
        raise ValueError(f"repetitions must be a positive integer, got {repetitions!r}")
    if getattr(feedback, "batch", None) != batch or feedback.velocity != "difference":
        raise ValueError(f"a batched direct inverse learning needs BatchedPDController(..., batch={batch}) with "
                         f"velocity='difference', got {feedback!r}")  # fmt: skip
    trajs = batch_trajectories(trajectory, batch)
    n_samples, n, dt = len(trajs[0]), trajs[0].n_joints, trajs[0].dt
    q_des = torch.stack([t.q for t in trajs], 1)  # (N, B, n)
    qd_des = torch.stack([t.qd for t in trajs], 1)
    update = optimizer.batch_updater(list(model.weights))
    if reset:
        q = plant.reset(q_des[0], qd_des[0])
        feedback.reset(q)
    else:
        q = plant.measure()
    hist = History(n, batch=batch)
    weights = [w.detach() for w in model.weights]
    alive = torch.ones(batch, 1, dtype=torch.bool)
    for r in range(repetitions):
        qs, vs = [q], []
        for k in range(n_samples):
            v = feedback.compute(q_des[k], qd_des[k], q)
            vs.append(v)
            q = plant.step(v)
            qs.append(q)
        q_meas = torch.stack(qs)  # (N + 1, B, n)
        v_app = torch.stack(vs)  # (N, B, n)
        qd_act, qdd_act = _central_differences(q_meas[:-1], dt)
        target = 0.5 * (v_app[:-2] + v_app[1:-1])
        feats = model.features(q_meas[1:-2], qd_act, qdd_act)  # (N - 2, B, m) per joint
        for k in range(target.shape[0]):
            fk = [f[k] for f in feats]
            error = target[k] - torch.stack([(f * w).sum(-1) for f, w in zip(fk, weights, strict=True)], -1)
            update(fk, torch.where(alive, error, 0.0))  # a stopped learner learns no more
        mse = (q_des - q_meas[:-1]).square().mean(0)
        ms_fb = v_app.square().mean(0)
        finite = torch.stack([torch.isfinite(w).all(-1) for w in weights]).all(0)
        for b in (~finite & alive[:, 0]).nonzero().flatten().tolist():
            hist.stopped_arms[b] = f"non-finite weights after repetition {start_repetition + r}"
        alive &= finite[:, None]
        rows = [torch.where(alive, x, torch.nan) for x in (mse, torch.zeros_like(mse), ms_fb, ms_fb)]
        hist.append(start_repetition + r, *rows)
        if not alive.any():
            hist.stopped = f"every arm stopped by repetition {start_repetition + r}"
            break
    return hist
