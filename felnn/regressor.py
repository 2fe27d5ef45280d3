"""A numeric subsystem basis for any serial arm: the rows of its inverse-dynamics regressor.

The voltage of joint j is linear in the ten inertial parameters of every link,
[m, m cx, m cy, m cz, Ixx, Ixy, Iyy, Ixz, Iyz, Izz] (inertia about the joint frame's
origin, in that frame: pinocchio's order), and in its motor's armature A, viscous
friction B and Coulomb friction Fc, all divided by the motor gain C:

    C_j V_j = sum_k Y_jk(q, qd, qdd) pi_k + A_j qdd_j + B_j qd_j + Fc_j sig(qd_j).

:class:`RegressorBasis` evaluates row j of that regressor, batched in torch on any
device, and keeps for joint j only the columns that are not identically zero: the
subsystems of joint j, like Table 1 for the PUMA. With ``reduce=True`` it keeps only a
linearly independent set of them (the base parameters of row j), and the others' weights
fold into theirs (:meth:`RegressorBasis.weights_for`). It needs only the arm's
kinematics (:class:`felnn.kinematics.Kinematics`), never its masses or inertias.
"""

from __future__ import annotations

import math

import torch

from felnn.features import DEFAULT_SIGN_WIDTH
from felnn.kinematics import Kinematics, forward_pass, skew, to_child

__all__ = ["LINK_PARAMETERS", "MOTOR_PARAMETERS", "RegressorBasis", "joint_torque_regressor", "regressor_basis"]

#: Per-link parameters, in pinocchio's column order.
LINK_PARAMETERS = ("m", "mcx", "mcy", "mcz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")
#: Per-motor parameters (columns qdd_j, qd_j, sig(qd_j)).
MOTOR_PARAMETERS = ("A", "B", "Fc")


def _inertia_map(x: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 6): I x as a linear map of [Ixx, Ixy, Iyy, Ixz, Iyz, Izz]."""
    x1, x2, x3 = x.unbind(-1)
    o = torch.zeros_like(x1)
    return torch.stack(
        [torch.stack([x1, x2, o, x3, o, o], -1), torch.stack([o, x1, x2, o, x3, o], -1),
         torch.stack([o, o, o, x1, x2, x3], -1)], -2,
    )  # fmt: skip


def _body_wrench_map() -> torch.Tensor:
    """(15, 60): the body's wrench regressor G (6, 10) as a linear map of [a, dw, w w^T].

    A body moving with (w, dw, a) exerts on its frame the moment N @ pi and force F @ pi
    of its parameters pi (10), with F = [a, [dw]x + [w]x^2, 0] and N = [0, -[a]x,
    I(dw) + [w]x I(w)]: linear in a and dw and, through [w]x^2 = w w^T - |w|^2 1 and
    [w]x I(w) = sum_ab w_a w_b [e_a]x I(e_b), in the nine products w w^T. So one matrix
    product of 15 numbers per state gives G = [N; F], found here by probing unit inputs.
    """
    eye = torch.eye(3, dtype=torch.float64)
    quad = [[skew(eye[a]) @ _inertia_map(eye[b]) for b in range(3)] for a in range(3)]
    rows = []
    for k in range(15):
        x = torch.zeros(15, dtype=torch.float64)
        x[k] = 1.0
        acc, dw, ww = x[:3], x[3:6], x[6:].reshape(3, 3)
        force = torch.cat([acc[:, None], skew(dw) + ww - torch.trace(ww) * eye, torch.zeros(3, 6, dtype=x.dtype)], 1)
        moment = torch.cat(
            [torch.zeros(3, 1, dtype=x.dtype), -skew(acc),
             _inertia_map(dw) + sum(ww[a, b] * quad[a][b] for a in range(3) for b in range(3))], 1,
        )  # fmt: skip
        rows.append(torch.cat([moment, force], 0).reshape(60))
    return torch.stack(rows)


_WRENCH_MAP = _body_wrench_map()
#: A basis keeps its regressor workspace between calls only up to this size: reuse saves
#: zeroing fresh memory on every call, but a huge batch should not stay allocated.
_MAX_WORKSPACE_BYTES = 64 * 2**20
#: States per chunk of a CPU evaluation (see RegressorBasis.__call__).
_CPU_CHUNK = 1024
_WRENCH_MAPS: dict = {}


def _wrench_map(device, dtype) -> torch.Tensor:
    key = (torch.device(device), dtype)
    if key not in _WRENCH_MAPS:
        _WRENCH_MAPS[key] = _WRENCH_MAP.to(device=device, dtype=dtype)
    return _WRENCH_MAPS[key]


def joint_torque_regressor(kin: Kinematics, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
    """Y (B, n, 10 n) with tau = Y @ pi, pi the links' parameters stacked in
    :data:`LINK_PARAMETERS` order: the columns of pinocchio's
    ``computeJointTorqueRegressor``."""
    out = q.new_zeros(q.shape[0], kin.dof, 10 * kin.dof)
    _regressor_into(kin, q, qd, qdd, out)
    return out


def _regressor_into(kin: Kinematics, q, qd, qdd, out: torch.Tensor) -> None:
    """Write the regressor's blocks j <= k into ``out`` (B, n, >= 10 n), whose entries
    of row j, link k > j must already be zero (they are never written).

    Block (j, k), the torque of joint j from link k's parameters, is S_j . G_k: G_k
    (6, 10) the wrench map of body k (:func:`_body_wrench_map`) and S_j = [z_j; z_j x
    (o_k - o_j)] joint j's axis as a unit twist seen at frame k's origin, in frame k.
    The twists of all joints j <= k are carried outward one frame at a time, so that each
    link costs one small batched product, not a wrench map pushed through every frame.
    """
    fw = forward_pass(kin, q, qd, qdd, rotations=False)
    maps, kp, _ = kin.child_maps(q.device, q.dtype)
    gmap = _wrench_map(q.device, q.dtype)
    n, batch = kin.dof, q.shape[0]
    zero = q.new_zeros(3)
    w = torch.stack(fw["w"], 1)
    inputs = torch.cat(
        [torch.stack(fw["a"], 1), torch.stack(fw["dw"], 1), (w[..., :, None] * w[..., None, :]).reshape(batch, n, 9)], 2
    )
    wrench = (inputs @ gmap).reshape(batch, n, 6, 10)
    twists = None  # (B, k + 1, 6): [angular | linear] of joints 0..k at frame k
    for k in range(n):
        own = torch.cat([fw["z"][k], zero]).expand(batch, 1, 6)
        if twists is None:
            twists = own
        else:
            ang, lin = twists[..., :3], twists[..., 3:]
            moved = to_child(maps[k], torch.cat([ang, lin + ang @ kp[k]], 1), fw["c"][k], fw["s"][k])
            m = ang.shape[1]
            twists = torch.cat([torch.cat([moved[:, :m], moved[:, m:]], 2), own], 1)
        out[:, : k + 1, 10 * k : 10 * k + 10] = torch.bmm(twists, wrench[:, k])


class RegressorBasis:
    """The subsystems of every joint: the regressor columns that reach it.

    Args:
        kinematics: The arm's kinematics (``plant.kinematics()``; no inertia needed).
        friction: Include the motor columns (A, B, Fc per joint).
        sign_width: Width of the smooth Coulomb sign tanh(qd / w) (rad/s).
        reduce: Keep only linearly independent columns per joint (base parameters).
        limits: (lower, upper) per joint to draw the probing states from; default
            [-pi, pi] (an infinite limit is clipped to that too).
        samples: States used to find the zero and dependent columns.
        tolerance: Relative size below which a column counts as zero or dependent.

    Attributes:
        sizes: Subsystems per joint.
        names: Per joint, the parameter each kept column multiplies (``"Izz3"``,
            ``"A2"``), or with ``reduce`` the parameter its combination is led by.
        columns: Per joint, the kept columns' indices into the full parameter vector
            (10 per link, then A, B, Fc per motor).
        combinations: Per joint, (sizes[j], 13 n) float64: the base weights are
            ``combinations[j] @ full_parameters`` (the identity rows without ``reduce``).
    """

    def __init__(
        self,
        kinematics: Kinematics,
        *,
        friction: bool = True,
        sign_width: float = DEFAULT_SIGN_WIDTH,
        reduce: bool = False,
        limits=None,
        samples: int = 256,
        tolerance: float = 1e-9,
    ) -> None:
        if not isinstance(kinematics, Kinematics):
            raise TypeError(f"kinematics must be a felnn.kinematics.Kinematics, got {type(kinematics).__name__}")
        if not sign_width > 0:
            raise ValueError(f"sign_width must be positive, got {sign_width!r}")
        self.kinematics = kinematics
        self.friction = bool(friction)
        self.sign_width = float(sign_width)
        self.reduce = bool(reduce)
        self._workspace = None
        n = kinematics.dof
        self._n = n
        names = [f"{p}{i + 1}" for i in range(n) for p in LINK_PARAMETERS]
        if self.friction:
            names += [f"{p}{j + 1}" for j in range(n) for p in MOTOR_PARAMETERS]
        self.parameter_names = tuple(names)
        self.columns, self.combinations = [], []
        # One thread: multi-threaded BLAS and LAPACK may split their sums differently from
        # call to call, and the combinations must be the same numbers every time.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            y = self._full(*self._probe(limits, samples))
            for j in range(n):
                cols, comb = _independent_columns(y[:, j, :], tolerance, self.reduce)
                self.columns.append(tuple(cols))
                self.combinations.append(comb)
        finally:
            torch.set_num_threads(threads)
        self.columns = tuple(self.columns)
        self.sizes = tuple(len(c) for c in self.columns)
        self.names = tuple(tuple(self.parameter_names[k] for k in cols) for cols in self.columns)
        self._index: dict = {}

    def _probe(self, limits, samples: int):
        n = self._n
        gen = torch.Generator().manual_seed(0)
        lo = torch.full((n,), -torch.pi, dtype=torch.float64)
        hi = torch.full((n,), torch.pi, dtype=torch.float64)
        if limits is not None:
            for j, (a, b) in enumerate(limits):
                lo[j] = float(a) if math.isfinite(a) else -torch.pi
                hi[j] = float(b) if math.isfinite(b) else torch.pi
        q = lo + (hi - lo) * torch.rand(samples, n, generator=gen, dtype=torch.float64)
        qd = torch.randn(samples, n, generator=gen, dtype=torch.float64)
        qdd = torch.randn(samples, n, generator=gen, dtype=torch.float64)
        return q, qd, qdd

    @property
    def n_joints(self) -> int:
        return self._n

    def _full(self, q, qd, qdd, reuse: bool = False) -> torch.Tensor:
        """(B, n, 13 n) (10 n without friction): the whole regressor in volts x C.

        With ``reuse`` the result is a workspace that the next call overwrites: zeroed
        once, since the entries that are zero for every state are never written.
        """
        n, batch = self._n, q.shape[0]
        width = (13 if self.friction else 10) * n
        # A workspace made under inference mode cannot be written outside it.
        key = (batch, q.dtype, q.device, torch.is_inference_mode_enabled())
        reuse = reuse and batch * n * width * q.element_size() <= _MAX_WORKSPACE_BYTES
        if reuse and self._workspace is not None and self._workspace[0] == key:
            y = self._workspace[1]
        else:
            y = q.new_zeros(batch, n, width)
            if reuse:
                self._workspace = (key, y)
        _regressor_into(self.kinematics, q, qd, qdd, y)
        if self.friction:
            # Joint j's own motor columns (qdd_j, qd_j, sig_j): a diagonal of the motor block.
            motor = y[:, :, 10 * n :].reshape(batch, n, n, 3).diagonal(dim1=1, dim2=2)
            motor.copy_(torch.stack([qdd, qd, torch.tanh(qd / self.sign_width)], 1))
        return y

    def __call__(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Subsystem outputs per joint, shapes (..., sizes[j]), from states (..., n)."""
        n = self._n
        for name, x in (("q", q), ("qd", qd), ("qdd", qdd)):
            if x.shape[-1:] != (n,):
                raise ValueError(f"{name} must have shape (..., {n}), got {tuple(x.shape)}")
        q, qd, qdd = torch.broadcast_tensors(q, qd, qdd)
        batch = q.shape[:-1]
        # The workspace is written in place, which autograd through the inputs forbids.
        reuse = not (torch.is_grad_enabled() and any(x.requires_grad for x in (q, qd, qdd)))
        q, qd, qdd = (x.reshape(-1, n) for x in (q, qd, qdd))
        key = q.device
        if key not in self._index:
            width = (13 if self.friction else 10) * n
            flat = [j * width + c for j, cols in enumerate(self.columns) for c in cols]
            self._index[key] = torch.tensor(flat, dtype=torch.long, device=key)
        index = self._index[key]
        # Every joint's columns by one gather, then views per joint; in chunks of states
        # on the CPU, so that the recursion's intermediates stay in cache.
        if not reuse or q.device.type != "cpu":
            # One pass, differentiable (no out= and no workspace).
            y = self._full(q, qd, qdd, reuse=False)
            picked = y.reshape(y.shape[0], -1).index_select(1, index)
        else:
            picked = q.new_empty(q.shape[0], index.numel())
            for start in range(0, q.shape[0], _CPU_CHUNK):
                part = slice(start, start + _CPU_CHUNK)
                y = self._full(q[part], qd[part], qdd[part], reuse=True)
                torch.index_select(y.reshape(y.shape[0], -1), 1, index, out=picked[part])
        return tuple(x.reshape(*batch, size) for x, size in zip(picked.split(self.sizes, 1), self.sizes, strict=True))

    def weights_for(self, parameters, armature=None, viscous=None, coulomb=None, gain=None) -> tuple[torch.Tensor, ...]:
        """The weight vectors that make ``basis(q, qd, qdd)[j] @ w[j]`` joint j's voltage.

        Args:
            parameters: (n, 10) link parameters (:data:`LINK_PARAMETERS` order).
            armature, viscous, coulomb: Per-joint motor parameters (n,) (joint side,
                N m s^2, N m s, N m); needed with ``friction``.
            gain: Per-joint motor gain C (N m per V), (n,); default 1 (torque).

        Returns:
            One float64 tensor of shape (sizes[j],) per joint.
        """
        n = self._n
        full = [torch.as_tensor(parameters, dtype=torch.float64).reshape(n * 10)]
        if self.friction:
            motors = torch.stack([torch.as_tensor(x, dtype=torch.float64).reshape(n)
                                  for x in (armature, viscous, coulomb)], 1)  # fmt: skip
            full.append(motors.reshape(3 * n))
        pi = torch.cat(full)
        c = torch.ones(n, dtype=torch.float64) if gain is None else torch.as_tensor(gain, dtype=torch.float64)
        return tuple(comb @ pi / c[j] for j, comb in enumerate(self.combinations))

    def __repr__(self) -> str:
        return f"RegressorBasis(sizes={self.sizes}, reduce={self.reduce})"


#: A scaled column whose residual, after projecting out the kept ones, is at least this
#: is independent of them. On the iiwa and the Panda kept residuals are at least 1.1 and
#: dropped ones at most 3e-11: the choice is far from either.
_INDEPENDENT = 1e-6


def _independent_columns(y: torch.Tensor, tolerance: float, reduce: bool) -> tuple[list[int], torch.Tensor]:
    """Columns of y (S, K) that are not identically zero, or with ``reduce`` a linearly
    independent subset, and the (r, K) map from all parameters to the kept weights."""
    scale = y.abs().amax(0)
    nonzero = [k for k in range(y.shape[1]) if scale[k] > tolerance * float(scale.max())]
    big = y.shape[1]
    if not reduce:
        comb = torch.zeros(len(nonzero), big, dtype=torch.float64)
        comb[range(len(nonzero)), nonzero] = 1.0
        return nonzero, comb
    kept: list[int] = []
    basis = torch.zeros(y.shape[0], 0, dtype=torch.float64)
    for k in nonzero:
        col = y[:, k] / scale[k]
        if basis.shape[1]:
            col = col - basis @ (basis.T @ col)
            col = col - basis @ (basis.T @ col)
        norm = col.norm()
        if norm > _INDEPENDENT:
            kept.append(k)
            basis = torch.cat([basis, (col / norm)[:, None]], 1)
    # Every column in terms of the kept ones, y[:, all] = y[:, kept] @ beta, by the normal
    # equations of the scaled kept columns (well conditioned over random states), which
    # unlike LAPACK's least squares give the same bits on every call.
    s = scale[kept]
    yk = y[:, kept] / s
    beta = torch.linalg.solve(yk.T @ yk, yk.T @ y) / s[:, None]
    beta[beta.abs() < 1e-12] = 0.0
    return kept, beta


def regressor_basis(arm, *, reduce: bool = True, friction: bool = True, sign_width: float | None = None, **kwargs):
    """The :class:`RegressorBasis` of an arm: a plant with ``kinematics()`` (such as
    :class:`felnn.ArmPlant`), an :class:`~felnn.plant.arm.ArmModel`, or a
    :class:`~felnn.kinematics.Kinematics`. Only the kinematics is read.

    Args:
        arm: The arm.
        reduce: Keep only identifiable (base) parameter combinations per joint.
        friction: Include the motor columns (A, B, Fc).
        sign_width: Width of the smooth Coulomb sign (rad/s); default the plant's, else :data:`felnn.features.DEFAULT_SIGN_WIDTH`.
        **kwargs: Passed to :class:`RegressorBasis` (``limits``, ``samples``, ``tolerance``).
    """
    kin = arm if isinstance(arm, Kinematics) else arm.kinematics()
    if sign_width is None:
        sign_width = getattr(arm, "coulomb_width", DEFAULT_SIGN_WIDTH)
    if "limits" not in kwargs and hasattr(arm, "limits"):
        kwargs["limits"] = arm.limits
    return RegressorBasis(kin, reduce=reduce, friction=friction, sign_width=sign_width, **kwargs)
