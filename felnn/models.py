"""Inverse-dynamics models as torch layers: the Table-1 basis and a three-layer MLP.

Both map the desired trajectory (q_d, qd_d, qdd_d), shapes (..., n), to the
feedforward voltage V_i, shape (..., n). They know nothing of the plant.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import ClassVar

import torch
from torch import nn

from felnn.features import DEFAULT_SIGN_WIDTH, TABLE1_SIZES, table1_features, table1_names

__all__ = ["MODELS", "BasisInverseDynamics", "BatchedMLP", "MLPInverseDynamics", "Table1Basis", "make_model"]


class Table1Basis:
    """The 43 subsystems of Table 1 as a pluggable basis.

    It is a :class:`felnn.interfaces.Basis`, as the generated symbolic basis and the
    regressor basis of any arm are.
    """

    sizes = TABLE1_SIZES
    n_joints = 3

    def __init__(self, sign_width: float = DEFAULT_SIGN_WIDTH) -> None:
        if not sign_width > 0:
            raise ValueError(f"sign_width must be positive, got {sign_width!r}")
        self.sign_width = sign_width

    @property
    def names(self) -> tuple[tuple[str, ...], ...]:
        return table1_names()

    def __call__(self, q, qd, qdd):
        return table1_features(q, qd, qdd, self.sign_width)

    def __repr__(self) -> str:
        return f"Table1Basis(sign_width={self.sign_width})"


def _check_inputs(n: int, *xs: torch.Tensor, dtype: torch.dtype | None = None) -> None:
    """Shapes (..., n); floating point; and, given the model's ``dtype``, no more precise
    than it: a float64 input to a float32 model would lose digits silently, so it is
    refused (convert it, or make the model in float64). Less precise inputs are
    converted exactly."""
    for name, x in zip(("q_d", "qd_d", "qdd_d"), xs, strict=False):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.shape[-1:] != (n,):
            raise ValueError(f"{name} must have shape (..., {n}), got {tuple(x.shape)}")
        if not x.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got {x.dtype}")
        if dtype is not None and torch.finfo(x.dtype).bits > torch.finfo(dtype).bits:
            raise TypeError(
                f"{name} is {x.dtype} but the model's weights are {dtype}; convert the input "
                f"(x.to({dtype})) or make the model with dtype={x.dtype}"
            )


class BasisInverseDynamics(nn.Module):
    """V_ij = sum_k w_kj f_kj(q_d, qd_d, qdd_d): one linear neuron per joint over fixed
    nonlinear subsystems (paper Fig. 4b). Weights start at 0.

    Args:
        basis: The subsystem functions (default: :class:`Table1Basis`).
        dtype: Weight dtype; float64 by default so that learned weights can be compared
            with the true coefficients to many digits.

        batch: None (one model), or B: B independent models in one, for a
            :class:`felnn.BatchedPlant` (each learner b has its own row of weights).

    Attributes:
        weights: One parameter vector per joint, shapes (sizes[j],), in volts per unit
            of the subsystem output; (B, sizes[j]) with ``batch=B``.
    """

    def __init__(self, basis: Callable | None = None, dtype: torch.dtype = torch.float64, *,
                 batch: int | None = None) -> None:  # fmt: skip
        super().__init__()
        if batch is not None and (isinstance(batch, bool) or not isinstance(batch, int) or batch < 1):
            raise ValueError(f"batch must be a positive integer or None, got batch={batch!r}")
        self.basis = basis if basis is not None else Table1Basis()
        self.sizes = tuple(int(s) for s in self.basis.sizes)
        self.batch = batch
        lead = () if batch is None else (batch,)
        self.weights = nn.ParameterList([nn.Parameter(torch.zeros(*lead, s, dtype=dtype)) for s in self.sizes])

    @property
    def n_joints(self) -> int:
        return len(self.sizes)

    def features(self, q_d: torch.Tensor, qd_d: torch.Tensor, qdd_d: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Subsystem outputs per joint, shapes (..., sizes[j]), in the weights' dtype."""
        dtype = self.weights[0].dtype
        _check_inputs(self.n_joints, q_d, qd_d, qdd_d, dtype=dtype)
        return tuple(f.to(dtype) for f in self.basis(q_d.to(dtype), qd_d.to(dtype), qdd_d.to(dtype)))

    def forward_features(self, features: Sequence[torch.Tensor]) -> torch.Tensor:
        """V_i from precomputed subsystem outputs; shape (..., n), or (..., B, n) for a
        batch of B models: features (..., B, sizes[j]), one row per learner, when the
        next-to-last dimension is B; otherwise shared by all (to share N = B samples, give
        them as (N, 1, sizes[j]))."""
        if self.batch is None:
            return torch.stack([f @ w for f, w in zip(features, self.weights, strict=True)], dim=-1)
        return torch.stack([(f if f.shape[-2:-1] in ((self.batch,), (1,)) else f.unsqueeze(-2)).mul(w).sum(-1)
                            for f, w in zip(features, self.weights, strict=True)], dim=-1)  # fmt: skip

    def forward(self, q_d: torch.Tensor, qd_d: torch.Tensor, qdd_d: torch.Tensor) -> torch.Tensor:
        """Feedforward voltage V_i (V), shape (..., n)."""
        return self.forward_features(self.features(q_d, qd_d, qdd_d))

    @torch.no_grad()
    def contributions(self, q_d: torch.Tensor, qd_d: torch.Tensor, qdd_d: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Mean magnitude |w_k f_k| of each subsystem over the samples (paper Fig. 12b).

        Inputs have shape (N, n); returns one (sizes[j],) tensor per joint, in volts.
        """
        feats = self.features(q_d, qd_d, qdd_d)
        if self.batch is not None:  # (B, sizes[j]) per joint
            feats = [f.unsqueeze(-2) for f in feats]
        return tuple((f * w).abs().mean(0) for f, w in zip(feats, self.weights, strict=True))

    @torch.no_grad()
    def subsystem_scales(self, q_d: torch.Tensor, qd_d: torch.Tensor, qdd_d: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """RMS size of each subsystem over the given inputs: the paper's normalization.

        Pass a desired trajectory, or states sampled over the expected range of inputs,
        shapes (N, n). A subsystem that is identically zero there gets scale 1, so that
        it neither learns nor breaks the division.

        Returns:
            One positive (sizes[j],) tensor per joint, in the subsystem's own units.
        """
        out = []
        for f in self.features(q_d, qd_d, qdd_d):
            rms = f.reshape(-1, f.shape[-1]).square().mean(0).sqrt()
            out.append(torch.where(rms > 0, rms, torch.ones_like(rms)))
        return tuple(out)

    @torch.no_grad()
    def fel_gradients_(self, features: Sequence[torch.Tensor], v_fb: Sequence[float] | torch.Tensor) -> None:
        """Set ``.grad`` to what autograd gives for ``forward_features(features)`` with
        upstream gradient ``-v_fb``: grad_j = f_j * (-V_fj).

        Args:
            features: One sample's subsystem outputs, shapes (sizes[j],).
            v_fb: Feedback voltage (V), n numbers.
        """
        if self.batch is not None:  # v_fb (B, n): learner b's own voltages
            v_fb = torch.as_tensor(v_fb, dtype=self.weights[0].dtype)
            for j, (f, w) in enumerate(zip(features, self.weights, strict=True)):
                w.grad = (f * (-v_fb[:, j : j + 1])).expand_as(w).clone()
            return
        v = v_fb.tolist() if isinstance(v_fb, torch.Tensor) else list(v_fb)
        for f, w, vj in zip(features, self.weights, v, strict=True):
            w.grad = f * (-vj)


class MLPInverseDynamics(nn.Module):
    """A three-layer network (input, one hidden layer, output) with no prior knowledge of
    the dynamics (paper Discussion).

    Input encoding: ``"sincos"`` (default) feeds sin q, cos q, qd / velocity_scale and
    qdd / acceleration_scale (4n inputs); ``"raw"`` feeds q, qd / velocity_scale and
    qdd / acceleration_scale (3n inputs). The scales bring typical inputs to order 1.

    Initialization: hidden layer with PyTorch's default (Kaiming-uniform) under the
    global seed; output layer zero, so that V_i = 0 at the start, as for the basis.

    Args:
        n_joints: Number of joints.
        hidden: Width of the hidden layer.
        activation: ``"tanh"`` (default), ``"relu"``, ``"silu"`` or ``"softplus"``.
        encoding: ``"sincos"`` or ``"raw"``.
        velocity_scale: rad/s that maps to input 1.
        acceleration_scale: rad/s^2 that maps to input 1.
        output_scale: volts of output per unit of the last layer.
        dtype: Parameter dtype.
    """

    _ACTIVATIONS: ClassVar[dict[str, type[nn.Module]]] = {
        "tanh": nn.Tanh,
        "relu": nn.ReLU,
        "silu": nn.SiLU,
        "softplus": nn.Softplus,
    }

    def __init__(
        self,
        n_joints: int = 3,
        hidden: int = 64,
        activation: str = "tanh",
        encoding: str = "sincos",
        velocity_scale: float = 2.0,
        acceleration_scale: float = 5.0,
        output_scale: float = 1.0,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__()
        if activation not in self._ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(self._ACTIVATIONS)}, got {activation!r}")
        if encoding not in ("sincos", "raw"):
            raise ValueError(f"encoding must be 'sincos' or 'raw', got {encoding!r}")
        for name, v in (("hidden", hidden), ("n_joints", n_joints)):
            if not (isinstance(v, int) and v > 0):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        for name, v in (
            ("velocity_scale", velocity_scale),
            ("acceleration_scale", acceleration_scale),
            ("output_scale", output_scale),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v!r}")
        self.n_joints = n_joints
        self.encoding = encoding
        self.velocity_scale = velocity_scale
        self.acceleration_scale = acceleration_scale
        self.output_scale = output_scale
        n_in = (4 if encoding == "sincos" else 3) * n_joints
        self.hidden = nn.Linear(n_in, hidden, dtype=dtype)
        self.activation = self._ACTIVATIONS[activation]()
        self.output = nn.Linear(hidden, n_joints, dtype=dtype)
        nn.init.zeros_(self.output.weight)
        nn.init.zeros_(self.output.bias)

    def encode(self, q_d: torch.Tensor, qd_d: torch.Tensor, qdd_d: torch.Tensor) -> torch.Tensor:
        """The network input, shape (..., 4n) or (..., 3n)."""
        dtype = self.hidden.weight.dtype
        _check_inputs(self.n_joints, q_d, qd_d, qdd_d, dtype=dtype)
        q_d, qd_d, qdd_d = (x.to(dtype) for x in (q_d, qd_d, qdd_d))
        parts = [torch.sin(q_d), torch.cos(q_d)] if self.encoding == "sincos" else [q_d]
        parts += [qd_d / self.velocity_scale, qdd_d / self.acceleration_scale]
        return torch.cat(parts, dim=-1)

    def forward(self, q_d: torch.Tensor, qd_d: torch.Tensor, qdd_d: torch.Tensor) -> torch.Tensor:
        """Feedforward voltage V_i (V), shape (..., n)."""
        return self.output_scale * self.output(self.activation(self.hidden(self.encode(q_d, qd_d, qdd_d))))


class BatchedMLP(nn.Module):
    """B independent :class:`MLPInverseDynamics` in one module, for a
    :class:`felnn.BatchedPlant`: each layer's weights carry a leading batch dimension
    (grouped weights), and learner b's output depends on its own weights only, so the
    feedback voltage of arm b, backpropagated, reaches learner b's weights alone. Any
    elementwise rule (:class:`felnn.FELOptimizer`, Adam) then steps every learner as its
    own.

    Build it with :meth:`stack` from B single networks (their initializations, e.g.
    each under its own seed).

    Attributes:
        hidden_weight, hidden_bias, output_weight, output_bias: (B, H, inputs), (B, H),
            (B, n, H), (B, n).
        batch: B.
    """

    def __init__(self, template: MLPInverseDynamics, batch: int) -> None:
        super().__init__()
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch must be a positive integer, got batch={batch!r}")
        self.batch = batch
        # The encoding, activation and scales; not a submodule, so that its own weights
        # (unused) are not among this module's parameters.
        object.__setattr__(self, "template", template)
        lin1, lin2 = template.hidden, template.output
        self.hidden_weight = nn.Parameter(lin1.weight.detach().expand(batch, *lin1.weight.shape).clone())
        self.hidden_bias = nn.Parameter(lin1.bias.detach().expand(batch, *lin1.bias.shape).clone())
        self.output_weight = nn.Parameter(lin2.weight.detach().expand(batch, *lin2.weight.shape).clone())
        self.output_bias = nn.Parameter(lin2.bias.detach().expand(batch, *lin2.bias.shape).clone())

    @classmethod
    def stack(cls, models: Sequence[MLPInverseDynamics]) -> BatchedMLP:
        """One batched module of B networks of the same architecture."""
        models = list(models)
        if not models or not all(isinstance(m, MLPInverseDynamics) for m in models):
            raise ValueError("stack needs a non-empty sequence of MLPInverseDynamics")
        first = models[0]
        same = ("n_joints", "encoding", "velocity_scale", "acceleration_scale", "output_scale")
        for i, m in enumerate(models):
            if any(getattr(m, k) != getattr(first, k) for k in same) or m.hidden.weight.shape != first.hidden.weight.shape \
                    or type(m.activation) is not type(first.activation):  # fmt: skip
                raise ValueError(f"models[{i}] differs in architecture from models[0]")
        out = cls(first, len(models))
        with torch.no_grad():
            for name, get in (
                ("hidden_weight", lambda m: m.hidden.weight),
                ("hidden_bias", lambda m: m.hidden.bias),
                ("output_weight", lambda m: m.output.weight),
                ("output_bias", lambda m: m.output.bias),
            ):
                getattr(out, name).copy_(torch.stack([get(m).detach() for m in models]))  # fmt: skip
        return out

    @property
    def n_joints(self) -> int:
        return self.template.n_joints

    def forward(self, q_d: torch.Tensor, qd_d: torch.Tensor, qdd_d: torch.Tensor) -> torch.Tensor:
        """V_i (V), (..., B, n): inputs (..., B, n), one row per learner, when the
        next-to-last dimension is B; otherwise (..., n) shared by all (to share N = B
        samples, give them as (N, 1, n))."""
        x = self.template.encode(q_d, qd_d, qdd_d)
        if x.shape[-2:-1] != (self.batch,):
            if x.shape[-2:-1] != (1,):
                x = x.unsqueeze(-2)
            x = x.expand(*x.shape[:-2], self.batch, x.shape[-1])
        # Elementwise products and sums over the last dimension: learner b's numbers
        # come from its own weights alone, whatever the batch.
        h = self.template.activation((x.unsqueeze(-2) * self.hidden_weight).sum(-1) + self.hidden_bias)
        return self.template.output_scale * ((h.unsqueeze(-2) * self.output_weight).sum(-1) + self.output_bias)


#: Model choice by name.
MODELS: dict[str, type[nn.Module]] = {"basis": BasisInverseDynamics, "mlp": MLPInverseDynamics}


def make_model(kind: str, **kwargs) -> nn.Module:
    """Build a model from :data:`MODELS` by name."""
    if kind not in MODELS:
        raise ValueError(f"unknown model {kind!r}; choose from {sorted(MODELS)}")
    return MODELS[kind](**kwargs)
