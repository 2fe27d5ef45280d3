"""The feedback-error-learning rule as a ``torch.optim.Optimizer``, and faster variants.

Eq. 2 of the paper, tau dw_kj/dt = f_kj V_fj, integrated by Euler over the control
period dt: w <- w + (dt / tau) f V_f. Written as gradient descent, the gradient is
-f V_f, which is what autograd returns for V_i when the upstream gradient is -V_f:

    v_i = model(q_d, qd_d, qdd_d)
    optimizer.zero_grad()
    v_i.backward(-v_fb)        # the feedback voltage is the output error
    optimizer.step()

For the MLP the same call backpropagates V_f through the network (the Discussion's
modification of backpropagation). The step equals ``torch.optim.SGD`` with
lr = dt / tau.

The family (:data:`RULES`), all driven by the same gradient g = -f V_f, so that the
feedback voltage stays the only teacher:

- ``"paper"``: :class:`FELOptimizer`, Eq. 2 with one tau or Table 2's per-weight tau.
- ``"normalized"``: :class:`FELOptimizer` with ``scales``: the Exp II paragraph's
  proposal. Each subsystem is divided by its RMS size s_k (see
  :meth:`felnn.BasisInverseDynamics.subsystem_scales`) and learns with one common tau;
  in physical units w_k <- w_k + (dt / tau) f_k V_f / s_k^2.
- ``"nlms"``: :class:`NLMSOptimizer`, normalized LMS, the step divided by ||f / s||^2
  per joint.
- ``"rls"``: :class:`RLSOptimizer`, exponentially weighted recursive least squares
  that forgets towards its prior, so that its covariance stays bounded.

The weights always stay in physical units (volts per unit of the subsystem output),
so they compare directly with the plant's true coefficients. NLMS and RLS need the
regressor f, not only the gradient: pass ``step(features=...)``, or use
:meth:`FeedbackErrorRule.basis_updater`, the exact fast path that :func:`felnn.run` takes.

As in ``torch/optim/sgd.py``, each rule's arithmetic is one functional kernel
(:func:`fel`, :func:`nlms`, :func:`rls`) that both ``step`` and the fast path call, so
the two give the same bits.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence

import torch
from torch.optim import Optimizer

__all__ = [
    "RULES",
    "FELOptimizer",
    "FeedbackErrorRule",
    "NLMSOptimizer",
    "RLSOptimizer",
    "fel",
    "fel_backward",
    "make_optimizer",
    "nlms",
    "nlms_batched",
    "rls",
    "rls_batched",
]


def fel_backward(v_i: torch.Tensor, v_fb: torch.Tensor) -> None:
    """Backpropagate the feedback voltage as the output error of V_i."""
    if v_i.shape != v_fb.shape:
        raise ValueError(f"v_i and v_fb must have the same shape, got {tuple(v_i.shape)} and {tuple(v_fb.shape)}")
    v_i.backward(-v_fb.to(v_i.dtype))


def _positive_finite(v: float) -> bool:
    return math.isfinite(v) and v > 0


def _positive(name: str, value) -> None:
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0):
        raise ValueError(f"Invalid {name}: {value!r} (must be a positive number)")


def _check_per_param(name: str, values, params: Sequence[torch.Tensor]) -> None:
    """A float, or one tensor per parameter (its shape, or one number), all positive."""
    if isinstance(values, (int, float)):
        _positive(name, values)
        return
    if isinstance(values, torch.Tensor):
        raise ValueError(f"{name} must be a float or a sequence with one tensor per parameter, got a single tensor")
    values = list(values)
    if len(values) != len(params):
        raise ValueError(f"{name} has {len(values)} entries for {len(params)} parameters")
    for i, (t, p) in enumerate(zip(values, params, strict=True)):
        t = torch.as_tensor(t)
        if t.shape != p.shape and t.numel() != 1 and not _broadcasts(t.shape, p.shape):
            raise ValueError(f"{name}[{i}] has shape {tuple(t.shape)}, parameter has {tuple(p.shape)}")
        if not (torch.isfinite(t).all() and (t > 0).all()):
            raise ValueError(f"Invalid {name}[{i}]: {t.tolist()!r} (all must be positive)")


def _broadcasts(shape, target) -> bool:
    """Whether ``shape`` broadcasts to ``target`` (a per-joint value over a batch of learners)."""
    try:
        return torch.broadcast_shapes(shape, target) == target
    except RuntimeError:
        return False


def _as_tensors(values, name: str = "tau"):
    """A float as it is, or one tensor per parameter; anything else is a ValueError."""
    if values is None or (isinstance(values, (int, float)) and not isinstance(values, bool)):
        return values
    if isinstance(values, (str, bytes, bool)) or not hasattr(values, "__iter__"):
        raise ValueError(f"Invalid {name}: {values!r} (must be a positive number or one tensor per parameter)")
    try:
        return [torch.as_tensor(t) for t in values]
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(
            f"Invalid {name}: {values!r} (must be a positive number or one tensor per parameter)"
        ) from None


# ------------------------------------------------------------------ kernels
def fel(param: torch.Tensor, grad: torch.Tensor, *, alpha: float | None, tau: torch.Tensor | None,
        scale_sq: torch.Tensor | None) -> None:  # fmt: skip
    """Eq. 2 in place: ``param -= (dt / tau) grad / s^2``.

    Args:
        param: The weights (updated in place).
        grad: -f V_f, shaped like ``param``.
        alpha: -dt / tau for one float tau; None when ``tau`` is given; or a tensor
            broadcastable to ``param`` (one -dt / tau per learner of a batch).
        tau: Per-weight time constants (s), shaped like ``param``; then the step is
            ``-dt`` times ``grad / tau``, with ``alpha`` then -dt.
        scale_sq: s^2 per weight for the normalized rule, or None.
    """
    if scale_sq is not None:
        grad = grad.div(scale_sq)
    if isinstance(alpha, torch.Tensor):  # one step size per learner of a batch
        param.addcmul_(grad, alpha)
    elif tau is None:
        param.add_(grad, alpha=alpha)
    else:
        param.addcdiv_(grad, tau, value=alpha)


def nlms(param: torch.Tensor, grad: torch.Tensor, feature: torch.Tensor, *, mu: float, eps: float,
         scale_sq: torch.Tensor | None) -> None:  # fmt: skip
    """Normalized LMS in place: ``param -= mu (grad / s^2) / (eps + ||f / s||^2)``."""
    energy = (feature.dot(feature) if scale_sq is None else feature.dot(feature / scale_sq)).item()
    if eps + energy == 0.0:
        return  # eps = 0 and a zero regressor: nothing to learn from, and no 0 / 0
    if scale_sq is not None:
        grad = grad.div(scale_sq)
    param.add_(grad, alpha=-mu / (eps + energy))


def rls(param: torch.Tensor, grad: torch.Tensor, feature: torch.Tensor, information: torch.Tensor, *,
        forgetting: float, delta: float, regularized: bool, scale_sq: torch.Tensor | None) -> None:  # fmt: skip
    """One RLS step in place, in information form (see :class:`RLSOptimizer`): updates
    ``information`` (R, (m, m)) and then ``param``."""
    if scale_sq is None:
        z, g = feature, grad
    else:
        s = scale_sq.sqrt()
        z, g = feature / s, grad / s
    information.mul_(forgetting).addr_(z, z)
    if regularized and forgetting < 1.0:
        information.diagonal().add_((1.0 - forgetting) / delta)
    du = torch.linalg.solve(information, g)
    if scale_sq is not None:
        du = du.div_(s)
    param.sub_(du)


def nlms_batched(param: torch.Tensor, grad: torch.Tensor, feature: torch.Tensor, *, mu, eps,
                 scale_sq: torch.Tensor | None) -> None:  # fmt: skip
    """:func:`nlms` for B weight vectors at once: ``param``, ``grad`` (B, m), ``feature``
    (B, m) or (m,); ``mu`` and ``eps`` a float or a (B, 1) tensor, one per learner."""
    weighted = feature if scale_sq is None else feature / scale_sq
    denominator = (feature * weighted).sum(-1, keepdim=True) + eps
    if scale_sq is not None:
        grad = grad.div(scale_sq)
    step = -mu / denominator
    # eps = 0 and a zero regressor: nothing to learn from, and no 0 / 0 (a rare case:
    # one check, then the fix).
    if not torch.isfinite(step).all():
        step = torch.where(denominator == 0.0, 0.0, step)
    param.addcmul_(grad, step)


def rls_batched(param: torch.Tensor, grad: torch.Tensor, feature: torch.Tensor, information: torch.Tensor, *,
                forgetting, delta, regularized: bool, scale_sq: torch.Tensor | None,
                scale: torch.Tensor | None = None, ridge=None) -> None:  # fmt: skip
    """:func:`rls` for B weight vectors at once: ``param``, ``grad`` (B, m), ``feature``
    (B, m) or (m,), ``information`` (B, m, m); ``forgetting`` and ``delta`` a float or a
    (B, 1) tensor, one per learner. ``scale`` and ``ridge`` may pass ``scale_sq.sqrt()``
    and the regularization (1 - forgetting) / delta (0 unregularized), made once.

    On the CPU in float64 the C kernel of :mod:`felnn.native` does the arithmetic (the
    same operations, vectorized across learners); elsewhere torch does."""
    s = None if scale_sq is None else (scale if scale is not None else scale_sq.sqrt())
    if ridge is None:
        ridge = (1.0 - forgetting) / delta if regularized else 0.0
    z = feature if s is None else feature / s
    if _native_rls(param, grad, z, information, forgetting, ridge, s):
        return
    g = grad if s is None else grad / s
    z = z.expand_as(param)
    lam = forgetting if isinstance(forgetting, float) else forgetting[:, :, None]
    information.mul_(lam).add_(z[:, :, None] * z[:, None, :])
    if isinstance(ridge, torch.Tensor) or ridge:
        information.diagonal(dim1=-2, dim2=-1).add_(ridge)
    du, info = torch.linalg.solve_ex(information, g.unsqueeze(-1))
    du = du.squeeze(-1)
    if info.any():  # a singular matrix: NaN weights for that learner alone (its run stops)
        du = torch.where((info != 0)[:, None], math.nan, du)
    if scale_sq is not None:
        du = du.div_(s)
    param.sub_(du)


def rls_information(batch: int, m: int, delta, dtype=torch.float64, device=None) -> torch.Tensor:
    """The initial information matrices I / delta of B learners, (B, m, m), laid out
    learners innermost (the native kernel's layout; any torch op reads it as usual)."""
    eye = torch.eye(m, dtype=dtype, device=device)
    delta = delta[:, :, None] if isinstance(delta, torch.Tensor) else delta
    out = torch.empty(m, m, batch, dtype=dtype, device=device).permute(2, 0, 1)
    out.copy_(eye.expand(batch, m, m) / delta)
    return out


def _native_rls(param, grad, z, information, forgetting, ridge, s) -> bool:
    """:func:`rls_batched` by the C kernel (:mod:`felnn.native`) where it applies: CPU,
    float64, one regressor for the batch or one per learner, scales shared by the batch,
    the information matrices in the kernel's layout. Returns whether it ran."""
    b, m = param.shape
    tensors = [param, grad, z, information] + ([] if s is None else [s])
    if not (all(t.device.type == "cpu" and t.dtype == torch.float64 for t in tensors)
            and grad.shape == (b, m) and z.shape in ((m,), (b, m)) and (s is None or s.shape in ((m,), (b, m)))
            and information.shape == (b, m, m) and information.stride() == (1, m * b, b)
            and param.is_contiguous()):  # fmt: skip
        return False
    from felnn import native

    kernel = native.function("rls_step", "felnn_rls_step", "iiipppipippp")
    if kernel is None:
        return False
    lam, ridge = (torch.as_tensor(x, dtype=torch.float64).expand(b, 1).reshape(b).contiguous() for x in (forgetting,
                                                                                                         ridge))  # fmt: skip
    g, zc = grad.contiguous(), z.contiguous()
    sc = None if s is None else s.contiguous()
    status = kernel(b, m, 64, information.data_ptr(), param.data_ptr(), zc.data_ptr(), 0 if zc.ndim == 1 else m,
                    None if sc is None else sc.data_ptr(), 0 if sc is None or sc.ndim == 1 else m, g.data_ptr(),
                    lam.data_ptr(), ridge.data_ptr())  # fmt: skip
    if status < 0:
        raise MemoryError("the RLS kernel could not allocate its work buffers")
    return True


def _per_learner(name: str, value, params: Sequence[torch.Tensor], check: Callable[[float], bool], rule: str):
    """Validate a hyperparameter that is a number, or one number per learner of a batch
    (a 1-D tensor of length B for parameters of shape (B, m))."""
    if isinstance(value, torch.Tensor):
        if value.ndim != 1 or not params or any(p.ndim != 2 or p.shape[0] != value.shape[0] for p in params):
            shapes = [tuple(p.shape) for p in params]
            raise ValueError(
                f"Invalid {name}: a tensor of shape {tuple(value.shape)} must be 1-D with one value per learner, "
                f"for parameters of shape (B, m); got parameters of shapes {shapes}"
            )
        bad = [v for v in value.tolist() if not check(v)]
        if bad:
            raise ValueError(f"Invalid {name}: {bad[0]!r} ({rule})")
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not check(value):
        raise ValueError(f"Invalid {name}: {value!r} ({rule})")


def _column(value, p: torch.Tensor):
    """A per-learner tensor as a (B, 1) column in ``p``'s dtype; a number as a float."""
    if isinstance(value, torch.Tensor):
        return value.to(dtype=p.dtype, device=p.device).reshape(-1, 1)
    return float(value)


# ------------------------------------------------------------------ the family
class FeedbackErrorRule(Optimizer):
    """What every rule of the family shares: driven by the gradient g = -f V_f, an
    optional ``scales`` per parameter (the subsystems' RMS sizes), ``step(features=)``
    for the rules that need the regressor, and :meth:`basis_updater`, the fast path.

    A subclass names its :attr:`rule`, validates its own hyperparameters in
    ``_check_group`` and applies its kernel in ``_kernel(p, grad, f, group, i)``.
    """

    #: Name in :data:`RULES`.
    rule = ""
    #: Whether ``step`` needs the regressor ``features``.
    needs_features = False

    def add_param_group(self, param_group: dict) -> None:
        if "scales" in param_group:
            param_group["scales"] = _as_tensors(param_group["scales"], "scales")
        super().add_param_group(param_group)
        self._check_group(self.param_groups[-1])

    def _check_group(self, group: dict) -> None:
        if group["scales"] is not None:
            if isinstance(group["scales"], (int, float)):
                raise ValueError("scales must be one tensor per parameter")
            _check_per_param("scales", group["scales"], group["params"])

    @torch.no_grad()
    def step(self, closure=None, *, features: Sequence[torch.Tensor] | None = None):
        """One learning step on every parameter that has a gradient.

        Args:
            closure: Optional, re-evaluates the model and returns the loss.
            features: The regressor f of each parameter with a gradient, in order, same
                shapes as the parameters. Needed by NLMS and RLS; ignored by Eq. 2.
        """
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        todo = [
            (p, group, i) for group in self.param_groups for i, p in enumerate(group["params"]) if p.grad is not None
        ]
        if self.needs_features and (features is None or len(features) != len(todo)):
            got = None if features is None else len(features)
            raise ValueError(
                f"{type(self).__name__}.step needs features=: one regressor per parameter with a gradient "
                f"({len(todo)}), got {got}"
            )
        for n, (p, group, i) in enumerate(todo):
            f = features[n] if self.needs_features else None
            if f is not None and f.shape != p.shape:
                raise ValueError(f"features[{n}] has shape {tuple(f.shape)}, parameter has {tuple(p.shape)}")
            self._kernel(p, p.grad, f, group, i)
        return loss

    def _kernel(self, p: torch.Tensor, grad: torch.Tensor, f, group: dict, i: int) -> None:
        raise NotImplementedError

    def _per_param(self, key: str, p: torch.Tensor, values, transform=None) -> torch.Tensor:
        """``state[p][key]``: one of a group's per-parameter values, as a tensor shaped
        like ``p`` (for a batch of learners, broadcastable to it), optionally
        transformed, made once per dtype."""
        state = self.state[p]
        t = state.get(key)
        if t is None or t.dtype != p.dtype:
            t = torch.as_tensor(values, dtype=p.dtype, device=p.device)
            # A batch of learners (p: (B, m)) keeps a value shared by all as it is,
            # (m,) or (B, 1): broadcast, not copied B times.
            t = (t.expand_as(p) if p.ndim == 1 or t.numel() == 1 else t).clone()
            state[key] = t = transform(t) if transform is not None else t
        return t

    def _scale_sq(self, p, group, i) -> torch.Tensor | None:
        return None if group["scales"] is None else self._per_param("scale_sq", p, group["scales"][i], torch.square)

    def _bound_kernel(self, w: torch.Tensor, group: dict, i: int) -> Callable[[torch.Tensor, float], None]:
        """``update(f, v_fb)`` for one weight vector: the kernel with its arguments
        looked up once. The default goes through :meth:`_kernel` (on the parameter itself:
        :meth:`basis_updater` calls it under ``no_grad``)."""
        kernel = self._kernel

        def update(f: torch.Tensor, v: float) -> None:
            kernel(w, f * (-v), f, group, i)

        return update

    def basis_updater(
        self, weights: Sequence[torch.Tensor]
    ) -> Callable[[Sequence[torch.Tensor], Sequence[float]], None]:
        """The fast path for a linear-in-weights model.

        Returns ``update(features, v_fb)`` which applies, for each weight vector w_j,
        exactly the step that ``step(features=features)`` takes after
        :meth:`BasisInverseDynamics.fel_gradients_` (the same grad f_j * (-V_fj) and the
        same kernel, hence bitwise the same numbers), without autograd, ``.grad``
        bookkeeping or the Optimizer's per-call hooks.

        Args:
            weights: The model's weight vectors, all of them in this optimizer.
        """
        where = {id(p): (g, i) for g in self.param_groups for i, p in enumerate(g["params"])}
        for w in weights:
            if id(w) not in where:
                raise ValueError("every weight vector must belong to this optimizer")
        updates = [self._bound_kernel(w, *where[id(w)]) for w in weights]

        def update(features: Sequence[torch.Tensor], v_fb: Sequence[float]) -> None:
            with torch.no_grad():
                for up, f, v in zip(updates, features, v_fb, strict=True):
                    up(f, v)

        return update

    def batch_updater(self, weights: Sequence[torch.Tensor]) -> Callable[[Sequence[torch.Tensor], torch.Tensor], None]:
        """The fast path for B learners at once (a batched basis model).

        Returns ``update(features, v_fb)``: for each joint j, learner b's weights
        ``weights[j][b]`` take exactly this rule's step with its own feedback voltage
        ``v_fb[b, j]`` and regressor ``features[j]`` ((m,), shared by all learners, or
        (B, m)); no learner sees another's signals.

        Args:
            weights: The model's weight matrices, shapes (B, sizes[j]), all in this
                optimizer.
        """
        where = {id(p): (g, i) for g in self.param_groups for i, p in enumerate(g["params"])}
        for w in weights:
            if id(w) not in where:
                raise ValueError("every weight matrix must belong to this optimizer")
            if w.ndim != 2:
                raise ValueError(f"batch_updater needs weights of shape (B, m), got {tuple(w.shape)}")
        updates = [self._bound_batch_kernel(w, *where[id(w)]) for w in weights]

        def update(features: Sequence[torch.Tensor], v_fb: torch.Tensor) -> None:
            with torch.no_grad():
                for j, (up, f) in enumerate(zip(updates, features, strict=True)):
                    up(f, v_fb[:, j : j + 1])

        return update

    def _bound_batch_kernel(self, w: torch.Tensor, group: dict, i: int) -> Callable[[torch.Tensor, torch.Tensor], None]:
        """``update(f, v)`` for one batched weight matrix, v the (B, 1) voltages: by
        default :meth:`_kernel` on grad = f * (-v); a rule may bind its arguments once."""
        kernel = self._kernel

        def update(f: torch.Tensor, v: torch.Tensor) -> None:
            kernel(w, f * (-v), f, group, i)

        return update


class FELOptimizer(FeedbackErrorRule):
    """Feedback-error learning: w <- w - (dt / tau) * grad / s^2, with grad = -f V_f.

    Args:
        params: Parameters or parameter groups.
        tau: Time constant (s). A float, or one tensor per parameter (same shape as the
            parameter, or a single number), as in Table 2; for batched parameters
            (B, m), also a 1-D tensor of B time constants, one per learner.
        dt: Control period (s), the Euler step of Eq. 2.
        scales: Optional subsystem sizes s, one positive tensor per parameter (the
            ``"normalized"`` rule); None is the paper's rule. With all s = 1 the step is
            exactly the plain one.

    Per-parameter state: ``state[p]["tau"]`` (the time constant as a tensor, when a
    group's tau is a sequence) and ``state[p]["scale_sq"]`` (s^2, when scaled).
    """

    rule = "paper"

    def __init__(self, params: Iterable, tau=1000.0, dt: float = 0.01, scales=None) -> None:
        _positive("control period dt", dt)
        tau = tau if isinstance(tau, torch.Tensor) and tau.ndim == 1 else _as_tensors(tau)
        super().__init__(params, {"tau": tau, "dt": float(dt), "scales": _as_tensors(scales, "scales")})

    def add_param_group(self, param_group: dict) -> None:
        if "tau" in param_group and not isinstance(param_group["tau"], torch.Tensor):
            param_group["tau"] = _as_tensors(param_group["tau"])
        super().add_param_group(param_group)

    def _check_group(self, group: dict) -> None:
        _positive("control period dt", group["dt"])
        if isinstance(group["tau"], torch.Tensor):
            _per_learner("time constant tau", group["tau"], group["params"], _positive_finite, "must be positive")
        else:
            _check_per_param("time constant tau", group["tau"], group["params"])
        super()._check_group(group)

    def _arguments(self, p, group, i) -> dict:
        tau, dt = group["tau"], group["dt"]
        scale_sq = self._scale_sq(p, group, i)
        if isinstance(tau, (int, float)):
            return {"alpha": -dt / tau, "tau": None, "scale_sq": scale_sq}
        if isinstance(tau, torch.Tensor):  # one tau per learner of a batch
            alpha = self._per_param("alpha", p, (-dt / tau.to(torch.float64)).reshape(-1, 1))
            return {"alpha": alpha, "tau": None, "scale_sq": scale_sq}
        return {"alpha": -dt, "tau": self._per_param("tau", p, tau[i]), "scale_sq": scale_sq}

    def _kernel(self, p, grad, f, group, i) -> None:
        fel(p, grad, **self._arguments(p, group, i))

    def _bound_batch_kernel(self, w, group, i):
        args = self._arguments(w, group, i)  # per-learner steps and scales, made once
        wd = w.detach()

        def update(f: torch.Tensor, v: torch.Tensor) -> None:
            fel(wd, f * (-v), **args)

        return update

    def _bound_kernel(self, w, group, i):
        if isinstance(group["tau"], torch.Tensor):
            return super()._bound_kernel(w, group, i)
        # State is keyed by the parameter itself (so it lands in state_dict()); the
        # update goes to a detached view, which shares its storage.
        args = self._arguments(w, group, i)
        alpha, tau, scale_sq = args["alpha"], args["tau"], args["scale_sq"]
        w = w.detach()
        if tau is None and scale_sq is None:
            # The paper's rule, the hot loop of every experiment: the kernel's branch
            # taken once, here.
            def update(f: torch.Tensor, v: float) -> None:
                w.add_(f * (-v), alpha=alpha)

            return update

        def update_general(f: torch.Tensor, v: float) -> None:
            fel(w, f * (-v), alpha=alpha, tau=tau, scale_sq=scale_sq)

        return update_general


class NLMSOptimizer(FeedbackErrorRule):
    """Normalized LMS driven by the feedback voltage, per weight vector (joint):

        w <- w + mu * (f / s^2) * V_f / (eps + ||f / s||^2)

    The weights stay in physical units; ``scales`` (optional) normalize the regressor
    first, so that no single large subsystem dominates ||f||^2.

    Args:
        params: Parameters (one linear neuron each, e.g. the basis weight vectors).
        mu: Step size per control period, dimensionless; the error is corrected with a
            time constant of about dt / mu when the regressor is steady.
        eps: Regularizer of the normalization, in units of ||f / s||^2.
        (For parameters of shape (B, m), a batch of B learners one per row, ``mu`` and
        ``eps`` may also be 1-D tensors of B values.)
        scales: Optional subsystem sizes, one positive tensor per parameter.
    """

    rule = "nlms"
    needs_features = True

    def __init__(self, params: Iterable, mu: float = 0.02, eps: float = 1.0, scales=None):
        super().__init__(params, {"mu": mu, "eps": eps, "scales": _as_tensors(scales, "scales")})

    def _check_group(self, group: dict) -> None:
        params = group["params"]
        _per_learner("step size mu", group["mu"], params, _positive_finite, "must be a positive number")
        _per_learner("regularizer eps", group["eps"], params, lambda v: math.isfinite(v) and v >= 0,
                     "must be non-negative")  # fmt: skip
        super()._check_group(group)

    def _bound_batch_kernel(self, w, group, i):
        mu, eps, scale_sq, wd = (
            _column(group["mu"], w),
            _column(group["eps"], w),
            self._scale_sq(w, group, i),
            w.detach(),
        )

        def update(f: torch.Tensor, v: torch.Tensor) -> None:
            nlms_batched(wd, f * (-v), f, mu=mu, eps=eps, scale_sq=scale_sq)

        return update

    def _kernel(self, p, grad, f, group, i) -> None:
        scale_sq = self._scale_sq(p, group, i)
        if p.ndim == 2:  # a batch of learners, one per row
            nlms_batched(p, grad, f, mu=_column(group["mu"], p), eps=_column(group["eps"], p), scale_sq=scale_sq)
        else:
            nlms(p, grad, f, mu=group["mu"], eps=group["eps"], scale_sq=scale_sq)


class RLSOptimizer(FeedbackErrorRule):
    """Recursive least squares with forgetting, driven by the feedback voltage.

    Per weight vector (joint), in the coordinates u = s * w of the scaled regressor
    z = f / s, with the a-priori error e = V_f, RLS in information form:

        R <- lam R + (1 - lam) / delta * I + z z',   u <- u + R^-1 z e

    With ``regularized=False`` the middle term is dropped: that is textbook exponentially
    weighted RLS (k = P z / (lam + z' P z), P = R^-1), whose covariance P grows as
    lam^-t in every direction the movement does not excite and winds up. The
    regularized form forgets towards the prior instead of towards nothing: without
    excitation R relaxes to I / delta, so P <= delta * I in every direction at all
    times, and the gain in a weakly excited direction can never exceed the first
    step's (a continuous form of the regularized covariance reset). Since g = -f e,
    the step is computed from the gradient: u <- u - R^-1 (g / s).

    Args:
        params: Parameters (one linear neuron each).
        forgetting: lam in (0, 1]; the memory is about dt / (1 - lam) seconds.
        delta: Prior covariance P = delta * I of each scaled weight (V^2 per unit
            of u^2), at the start and as the limit without excitation.
        regularized: Forget towards the prior (default) or plainly.
        scales: Optional subsystem sizes, one positive tensor per parameter.

    Per-parameter state: ``state[p]["R"]``, the information matrix, shape (m, m), or
    (B, m, m) for a batch of learners (parameters (B, m), one per row; ``forgetting``
    and ``delta`` may then be 1-D tensors of B values); :meth:`covariance` gives P = R^-1.
    """

    rule = "rls"
    needs_features = True

    def __init__(
        self, params: Iterable, forgetting: float = 0.9995, delta: float = 0.03, regularized: bool = True, scales=None
    ):
        if not isinstance(regularized, bool):
            raise ValueError(f"Invalid regularized: {regularized!r} (must be True or False)")
        defaults = {"forgetting": forgetting, "delta": delta, "regularized": regularized,
                    "scales": _as_tensors(scales, "scales")}  # fmt: skip
        super().__init__(params, defaults)

    def _check_group(self, group: dict) -> None:
        params = group["params"]
        _per_learner("forgetting factor", group["forgetting"], params, lambda v: 0 < v <= 1, "must be in (0, 1]")
        _per_learner("prior covariance delta", group["delta"], params, _positive_finite, "must be a positive number")
        if not isinstance(group["regularized"], bool):
            raise ValueError(f"Invalid regularized: {group['regularized']!r} (must be True or False)")
        super()._check_group(group)

    def _information(self, p, group) -> torch.Tensor:
        state = self.state[p]
        if "R" not in state:
            m = p.shape[-1]
            eye = torch.eye(m, dtype=p.dtype, device=p.device)
            if p.ndim == 2:  # one information matrix per learner: (B, m, m)
                state["R"] = rls_information(p.shape[0], m, _column(group["delta"], p), p.dtype, p.device)
            else:
                state["R"] = eye / group["delta"]
        return state["R"]

    def _bound_batch_kernel(self, w, group, i):
        lam, delta, ridge = self._learner_columns(w, group)
        info, scale_sq, wd = self._information(w, group), self._scale_sq(w, group, i), w.detach()
        scale = None if scale_sq is None else scale_sq.sqrt()
        regularized = group["regularized"]

        def update(f: torch.Tensor, v: torch.Tensor) -> None:
            rls_batched(wd, f * (-v), f, info, forgetting=lam, delta=delta, regularized=regularized,
                        scale_sq=scale_sq, scale=scale, ridge=ridge)  # fmt: skip

        return update

    def _learner_columns(self, p, group) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The group's forgetting, delta and regularization (1 - forgetting) / delta (0
        unregularized) as (B, 1) float64 columns, made again only when the group's
        values change."""
        state = self.state[p]
        given = (group["forgetting"], group["delta"], group["regularized"])
        cached = state.get("_columns")
        if cached is None or any(a is not b for a, b in zip(cached[0], given, strict=True)):
            lam, delta = (torch.as_tensor(v, dtype=torch.float64, device=p.device).expand(p.shape[0]).reshape(-1, 1)
                          .contiguous() for v in given[:2])  # fmt: skip
            ridge = (1.0 - lam) / delta if given[2] else torch.zeros_like(lam)
            cached = state["_columns"] = (given, (lam, delta, ridge))
        return cached[1]

    def covariance(self, p: torch.Tensor) -> torch.Tensor:
        """P = R^-1 of a parameter, shape (m, m)."""
        group = next(g for g in self.param_groups if any(q is p for q in g["params"]))
        return torch.linalg.inv(self._information(p, group))

    def _kernel(self, p, grad, f, group, i) -> None:
        if p.ndim == 2:  # a batch of learners, one per row
            lam, delta, ridge = self._learner_columns(p, group)
            rls_batched(p, grad, f, self._information(p, group), forgetting=lam, delta=delta,
                        regularized=group["regularized"], scale_sq=self._scale_sq(p, group, i), ridge=ridge)  # fmt: skip
            return
        if p.ndim != 1:
            raise ValueError(
                f"RLSOptimizer works on weight vectors (m,) or batches of them (B, m), got a parameter of shape "
                f"{tuple(p.shape)}"
            )
        rls(p, grad, f, self._information(p, group), forgetting=group["forgetting"], delta=group["delta"],
            regularized=group["regularized"], scale_sq=self._scale_sq(p, group, i))  # fmt: skip


#: Learning rules by name; ``"normalized"`` is :class:`FELOptimizer` with ``scales``.
RULES: dict[str, type[FeedbackErrorRule]] = {
    "paper": FELOptimizer,
    "normalized": FELOptimizer,
    "nlms": NLMSOptimizer,
    "rls": RLSOptimizer,
}


def make_optimizer(rule: str, params: Iterable, **kwargs) -> FeedbackErrorRule:
    """Build a learning rule from :data:`RULES` by name.

    ``"normalized"`` requires ``scales`` (and takes one float ``tau``).
    """
    if rule not in RULES:
        raise ValueError(f"unknown rule {rule!r}; choose from {sorted(RULES)}")
    if rule == "normalized":
        if kwargs.get("scales") is None:
            raise ValueError("the 'normalized' rule needs scales (see BasisInverseDynamics.subsystem_scales)")
        tau = kwargs.get("tau", 1.0)
        if not isinstance(tau, (int, float)) and not (isinstance(tau, torch.Tensor) and tau.ndim == 1):
            raise ValueError(f"the 'normalized' rule takes one common tau (or one per learner of a batch), got {tau!r}")
    return RULES[rule](params, **kwargs)
