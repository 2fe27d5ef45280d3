"""The symbolic basis at run time: :func:`symbolic_basis` derives (or loads from the
cache) the generated module of an arm and wraps it as a :class:`SymbolicBasis`, a
:class:`felnn.interfaces.Basis` for :class:`felnn.BasisInverseDynamics`.

The weights that make it the arm's exact inverse model come from the arm's inertial
and motor parameters, which is ground truth: they are
:func:`felnn.plant.symbolic_true_weights`, on the plant side.
"""

from __future__ import annotations

import hashlib
import importlib.util
from pathlib import Path

import torch

from felnn import storage
from felnn.features import DEFAULT_SIGN_WIDTH
from felnn.symbolic.codegen import cached_module, description_key, render
from felnn.symbolic.derivation import KINDS, derive, describe, form_options

__all__ = ["SymbolicBasis", "symbolic_basis"]


class SymbolicBasis:
    """The generated basis: ``basis(q, qd, qdd)`` -> one (..., sizes[j]) tensor per joint.

    Attributes:
        sizes: Subsystems per joint.
        names: Readable formula of each subsystem, per joint (C2 = cos q2, S2 = sin q2,
            C23 = cos(q2 + q3) with ``angle_sums``, d2 = qd2, dd2 = qdd2,
            sig2 = tanh(qd2 / sign_width)).
        kinds: The kind of each subsystem, per joint (:data:`KINDS`).
        weight_forms: The weight of each subsystem as a linear form in the physical
            parameters (name -> coefficient), before division by the motor gain.
        path: The generated module on disk.
        seconds: Time the derivation took (0 when loaded from the cache).
    """

    def __init__(self, module, path: Path, sign_width: float, seconds: float) -> None:
        self._module = module
        self.path = path
        self.sign_width = sign_width
        self.seconds = seconds
        self.sizes = tuple(module.SIZES)
        self.names = tuple(tuple(x) for x in module.NAMES)
        self.kinds = tuple(tuple(x) for x in module.KINDS)
        self.weight_forms = tuple(tuple(x) for x in module.WEIGHTS)
        self._tables: dict = {}
        self._compiled: dict = {}
        #: States per evaluation chunk on large batches.
        self.chunk = 1024

    @property
    def n_joints(self) -> int:
        return len(self.sizes)

    def counts(self) -> dict:
        """Subsystems per joint and per kind."""
        per_kind = {k: sum(row.count(k) for row in self.kinds) for k in KINDS}
        return {"total": sum(self.sizes), "per_joint": list(self.sizes), "per_kind": per_kind}

    def __call__(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> tuple[torch.Tensor, ...]:
        n = self.n_joints
        q, qd, qdd = self._checked(q, qd, qdd)
        key = (q.device, q.dtype)
        if key not in self._tables:
            self._tables[key] = self._module.tables(q.device, q.dtype)
        tabs, width = self._tables[key], self.sign_width
        batch = q.shape[:-1]
        flat = [x.reshape(-1, n) for x in (q, qd, qdd)]
        if flat[0].shape[0] <= self.chunk:
            return self._module.features(q, qd, qdd, width, tabs)
        # The monomial buffer is (monomials x states): chunks keep it in cache.
        parts = [
            self._module.features(*(x[k : k + self.chunk] for x in flat), width, tabs)
            for k in range(0, flat[0].shape[0], self.chunk)
        ]
        return tuple(torch.cat(cols, 0).reshape(*batch, -1) for cols in zip(*parts, strict=True))

    def _checked(self, q, qd, qdd):
        n = self.n_joints
        for name, x in (("q", q), ("qd", qd), ("qdd", qdd)):
            if x.shape[-1:] != (n,):
                raise ValueError(f"{name} must have shape (..., {n}), got {tuple(x.shape)}")
        return torch.broadcast_tensors(q, qd, qdd)

    def _compiled_fn(self, name: str):
        """``torch.compile`` of one of the generated module's fused functions, made once."""
        if name not in self._compiled:
            self._compiled[name] = torch.compile(getattr(self._module, name), dynamic=True)
        return self._compiled[name]

    def compiled_features(self):
        """The basis as one fused kernel: ``torch.compile`` of the generated straight-line
        form. Same signature and outputs as calling the basis (to rounding); about 3x
        faster on large CPU batches, but the first call per dtype and device compiles
        (about a minute for the 6-DOF arm on 2 cores; needs a C++ compiler on CPU).
        """
        fn = self._compiled_fn("features_fused")

        def features(q, qd, qdd):
            return fn(*self._checked(q, qd, qdd), self.sign_width)

        return features

    def compiled_voltages(self):
        """``V(q, qd, qdd, weights)`` -> (..., n): sum_k f_jk w_jk fused into one kernel
        without materializing the subsystems (the model's forward pass, for a benchmark
        or a controller with fixed weights). Compiles on first use, as
        :meth:`compiled_features`."""
        fn = self._compiled_fn("voltages_fused")
        shapes = [(s,) for s in self.sizes]

        def voltages(q, qd, qdd, weights):
            if [tuple(w.shape) for w in weights] != shapes:
                raise ValueError(f"weights must have shapes {shapes}")
            return fn(*self._checked(q, qd, qdd), self.sign_width, list(weights))

        return voltages

    def __repr__(self) -> str:
        return f"SymbolicBasis(sizes={self.sizes}, path={str(self.path)!r})"


def symbolic_basis(
    chain,
    *,
    gravity: float | None = None,
    structural: bool | None = None,
    merge: str = "compact",
    angle_sums: bool | None = None,
    eliminate: str | None = None,
    sign_width: float = DEFAULT_SIGN_WIDTH,
    cache_dir: str | Path | None = None,
    regenerate: bool = False,
) -> SymbolicBasis:
    """Derive (or load from the cache) the subsystem basis of ``chain``.

    Args:
        chain: A :class:`felnn.plant.chain.Chain`, any arm's
            :class:`felnn.kinematics.Kinematics`, an :class:`~felnn.plant.arm.ArmModel`,
            or a plant holding one (:class:`felnn.PumaPlant`, :class:`felnn.ArmPlant`);
            see :func:`derive`.
        gravity: Gravitational acceleration along -z (m/s^2); default the Kinematics'
            own, or 9.81.
        structural: Treat parameters that are exactly zero in ``chain`` as zero
            (default True for a Chain, False, the only choice, for the others).
        merge: ``"compact"`` (the paper's form; Table 1 on the 3-DOF PUMA), ``"kind"``,
            ``"all"`` or ``"none"`` (see :func:`derive`).
        angle_sums: Trig atoms of parallel joints in absolute angles, C23 = cos(q2 + q3)
            (default: True for ``"compact"``; see :func:`derive`).
        eliminate: ``"sin"`` or ``"cos"``, the square the trig reduction removes
            (default: ``"cos"`` for ``"compact"``, else ``"sin"``; see :func:`derive`).
        sign_width: Width of the smooth Coulomb sign (rad/s).
        cache_dir: Where generated modules live; default the per-user cache
            (``$FELNN_CACHE``, else ``~/.cache/felnn``; see :func:`felnn.storage.cache_dir`).
            Each module is named by the hash of its content and checked against it
            before it is imported.
        regenerate: Derive again even if a cached module exists.
    """
    if not sign_width > 0:
        raise ValueError(f"sign_width must be positive, got {sign_width!r}")
    desc = describe(chain, gravity, structural)
    form = form_options(merge, angle_sums, eliminate)
    key = description_key(desc, form)
    folder = Path(cache_dir) if cache_dir is not None else storage.cache_dir("basis")
    folder.mkdir(parents=True, exist_ok=True)
    stem = f"basis_{desc.dof}dof_{key}"
    path = None if regenerate else cached_module(folder, stem)
    seconds = 0.0
    if path is None:
        derivation = derive(desc, None, None, *form)
        seconds = derivation.seconds
        text = render(derivation, key).encode("utf-8")
        path = storage.atomic_write_bytes(folder / f"{stem}.{hashlib.sha256(text).hexdigest()}.py", text)
    spec = importlib.util.spec_from_file_location(f"felnn_generated_{key}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return SymbolicBasis(module, path, sign_width, seconds)
