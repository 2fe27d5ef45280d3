"""The simulator wrapper: one PyBullet ``BulletClient`` per plant, never the global one.

It applies every fix of docs/reference.md, section 2, once, at load time, so that torque control
does what the equations say: velocity motors off, link damping off, inertia from the
file, explicit gravity and time step, no file caching.
"""

from __future__ import annotations

import contextlib
import os
import sys
from functools import partial

from felnn.plant.urdf import write_urdf
from felnn.storage import cache_dir


def _flush_c_stdio() -> None:
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to reach: nothing buffered we can flush
        pass


@contextlib.contextmanager
def _quiet(*streams):
    """Send what PyBullet's C code prints on these streams to the null device: its
    "argv[0]=" lines on stdout at every connect and its build time on stderr at import,
    which would otherwise mix with a run's own output (a table, JSON)."""
    fds = []
    for stream in streams:
        try:
            fds.append(stream.fileno())
            stream.flush()
        except (AttributeError, ValueError, OSError):  # no real descriptor (an embedding host)
            pass
    saved = [os.dup(fd) for fd in fds]
    try:
        with open(os.devnull, "w") as null:
            for fd in fds:
                os.dup2(null.fileno(), fd)
            try:
                yield
            finally:
                _flush_c_stdio()  # C's buffered output goes to the null device, not later to the terminal
                for fd, old in zip(fds, saved, strict=True):
                    os.dup2(old, fd)
    finally:
        for old in saved:
            os.close(old)


with _quiet(sys.__stdout__, sys.__stderr__):
    import pybullet
    from pybullet_utils import bullet_client

__all__ = ["BulletSim"]


class BulletSim:
    """A DIRECT-mode PyBullet world holding one fixed-base robot.

    Args:
        urdf_text: The robot's URDF.
        dt: Physics time step (s).
        gravity: Gravitational acceleration along -z (m/s^2).
    """

    def __init__(self, urdf_text: str, dt: float, gravity: float) -> None:
        with _quiet(sys.__stdout__):
            self.client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        c = self.client
        c.setPhysicsEngineParameter(
            fixedTimeStep=dt, numSubSteps=0, enableFileCaching=0, deterministicOverlappingPairs=1
        )
        c.setTimeStep(dt)
        c.setGravity(0.0, 0.0, -gravity)
        path = write_urdf(urdf_text, cache_dir("urdf"))
        self.body = c.loadURDF(str(path), useFixedBase=True, flags=pybullet.URDF_USE_INERTIA_FROM_FILE)
        n_joints = c.getNumJoints(self.body)
        self.movable = [j for j in range(n_joints) if c.getJointInfo(self.body, j)[2] == pybullet.JOINT_REVOLUTE]
        # Pitfall 1: the default velocity motors hold every joint in place.
        c.setJointMotorControlArray(
            self.body, self.movable, pybullet.VELOCITY_CONTROL, forces=[0.0] * len(self.movable)
        )
        # Pitfall 3: default damping of 0.04 puts the dynamics outside any basis.
        for link in [-1, *range(n_joints)]:
            c.changeDynamics(self.body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0)
        cid = c._client
        # Bound once: BulletClient builds a new partial on every attribute access,
        # which would cost more than the physics step itself in the 1 kHz loop.
        self.get_states = partial(pybullet.getJointStates, self.body, self.movable, physicsClientId=cid)
        self.mass_matrix = partial(pybullet.calculateMassMatrix, self.body, physicsClientId=cid)
        self.bias = partial(pybullet.calculateInverseDynamics, self.body, physicsClientId=cid)
        self.set_torques = partial(
            pybullet.setJointMotorControlArray,
            self.body,
            self.movable,
            pybullet.TORQUE_CONTROL,
            physicsClientId=cid,
        )
        self.step = partial(pybullet.stepSimulation, physicsClientId=cid)

    def reset_joints(self, q, qd) -> None:
        for j, a, v in zip(self.movable, q, qd, strict=True):
            self.client.resetJointState(self.body, j, float(a), float(v))

    def close(self) -> None:
        if self.client is not None:
            try:
                self.client.disconnect()
            except pybullet.error:
                pass
            self.client = None
