"""What the learning loop needs of its parts, as explicit interfaces.

:func:`felnn.run` drives any :class:`Plant`, closes the loop with any
:class:`FeedbackController`, and learns with any model; a linear-in-weights model
(:class:`felnn.BasisInverseDynamics`) takes any :class:`Basis`. felnn's own parts
(:class:`felnn.PumaPlant`, :class:`felnn.ArmPlant`, :class:`felnn.PDController`,
:class:`felnn.Table1Basis`, :class:`felnn.regressor.RegressorBasis`,
:class:`felnn.symbolic.SymbolicBasis`) satisfy them; so may a user's own, without
inheriting from anything. ``isinstance`` works on all three (``runtime_checkable``:
it checks that the members exist, not their signatures).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

__all__ = ["Basis", "BatchOfPlants", "FastPlant", "FeedbackController", "Plant"]


@runtime_checkable
class Plant(Protocol):
    """An arm driven by voltage at a fixed control period.

    Attributes:
        dof: Number of joints n.
        control_dt: Control period (s): each :meth:`step` holds the voltage this long.
    """

    dof: int
    control_dt: float

    def reset(self, q=None, qd=None) -> torch.Tensor:
        """Put the arm at angles ``q`` (rad) and velocities ``qd`` (rad/s), shape (n,);
        returns the measured angles (n,)."""
        ...

    def step(self, voltage) -> torch.Tensor:
        """Hold ``voltage`` (V, (n,)) for one control period; returns the measured angles."""
        ...

    def measure(self) -> torch.Tensor:
        """The measured angles now (rad), (n,)."""
        ...


@runtime_checkable
class BatchOfPlants(Protocol):
    """B arms in lockstep (:class:`felnn.BatchedPlant`): what :func:`felnn.run` needs to
    run B learners, one per arm. States and voltages are (B, n).

    Attributes:
        batch: Number of arms B (the loop tells a batch from a single arm by it).
        dof: Number of joints n.
        control_dt: Control period (s).
        device: Where the states live.
    """

    batch: int
    dof: int
    control_dt: float
    device: torch.device

    def reset(self, q=None, qd=None) -> torch.Tensor:
        """Every arm at ``q``, ``qd`` ((n,) or (B, n)); returns the measured angles (B, n)."""
        ...

    def step(self, voltage) -> torch.Tensor:
        """Hold ``voltage`` (V, (B, n)) for one control period; returns the measured angles
        (B, n), NaN for an arm whose state stopped being finite."""
        ...

    def measure(self) -> torch.Tensor:
        """The measured angles now (rad), (B, n)."""
        ...

    def measure_velocity(self) -> torch.Tensor:
        """The measured joint velocities now (rad/s), (B, n)."""
        ...

    def reset_arms(self, mask, q=None, qd=None) -> None:
        """Put only the arms where ``mask`` ((B,) bool) is true at ``q``, ``qd``."""
        ...


@runtime_checkable
class FastPlant(Plant, Protocol):
    """A :class:`Plant` with the loop's fast path on Python floats, and a velocity
    measurement for feedback that uses it (``PDController(velocity="true")``)."""

    def step_list(self, voltage: list[float]) -> list[float]:
        """:meth:`step` on Python floats in and out."""
        ...

    def measure_velocity(self) -> torch.Tensor:
        """The measured joint velocities now (rad/s), (n,)."""
        ...


@runtime_checkable
class FeedbackController(Protocol):
    """V_f from the desired and measured movement (it never sees the plant).

    Attributes:
        n_joints: Number of joints n.
        dt: Control period (s) it was designed for.
    """

    n_joints: int
    dt: float

    def reset(self, q_measured=None) -> None:
        """Forget the past; the next call starts from ``q_measured`` (rad), if given."""
        ...

    def compute(self, q_des: list[float], qd_des: list[float], q_meas: list[float], qd_meas=None) -> list[float]:
        """Feedback voltage (V) per joint from desired angles and velocities and the
        measured angles (and velocities, if it uses them), all Python floats."""
        ...

    def state_dict(self) -> dict:
        """Plain data that :meth:`load_state_dict` restores exactly."""
        ...

    def load_state_dict(self, state: dict) -> None: ...


@runtime_checkable
class Basis(Protocol):
    """The fixed subsystems of a linear-in-weights inverse model: V_j = f_j . w_j.

    Attributes:
        sizes: Subsystems per joint.
        names: Per joint, a readable name of each subsystem.
    """

    sizes: tuple[int, ...]
    names: tuple[tuple[str, ...], ...]

    @property
    def n_joints(self) -> int: ...

    def __call__(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Subsystem outputs per joint, shapes (..., sizes[j]), from states (..., n)."""
        ...
