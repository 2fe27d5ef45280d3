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
:meth:`FELOptimizer.basis_updater`, the exact fast path that :func:`felnn.run` takes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence

import torch
from torch.optim import Optimizer

__all__ = ["RULES", "FELOptimizer", "NLMSOptimizer", "RLSOptimizer", "fel_backward", "make_optimizer"]


def fel_backward(v_i: torch.Tensor, v_fb: torch.Tensor) -> None:
    """Backpropagate the feedback voltage as the output error of V_i."""
    if v_i.shape != v_fb.shape:
        raise ValueError(f"v_i and v_fb must have the same shape, got {tuple(v_i.shape)} and {tuple(v_fb.shape)}")
    v_i.backward(-v_fb.to(v_i.dtype))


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
        if t.shape != p.shape and t.numel() != 1:
            raise ValueError(f"{name}[{i}] has shape {tuple(t.shape)}, parameter has {tuple(p.shape)}")
        if not (torch.isfinite(t).all() and (t > 0).all()):
            raise ValueError(f"Invalid {name}[{i}]: {t.tolist()!r} (all must be positive)")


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


class FELOptimizer(Optimizer):
    """Feedback-error learning: w <- w - (dt / tau) * grad / s^2, with grad = -f V_f.

    Args:
        params: Parameters or parameter groups.
        tau: Time constant (s). A float, or one tensor per parameter (same shape as the
            parameter, or a single number), as in Table 2.
        dt: Control period (s), the Euler step of Eq. 2.
        scales: Optional subsystem sizes s, one positive tensor per parameter (the
            ``"normalized"`` rule); None is the paper's rule. With all s = 1 the step is
            exactly the plain one.

    Per-parameter state: ``state[p]["tau"]`` (the time constant as a tensor, when a
    group's tau is a sequence) and ``state[p]["scale_sq"]`` (s^2, when scaled).
    """

    #: Name in :data:`RULES`.
    rule = "paper"
    #: Whether ``step`` needs the regressor ``features``.
    needs_features = False

    def __init__(self, params: Iterable, tau=1000.0, dt: float = 0.01, scales=None) -> None:
        _positive("control period dt", dt)
        super().__init__(params, {"tau": _as_tensors(tau), "dt": float(dt), "scales": _as_tensors(scales, "scales")})

    def add_param_group(self, param_group: dict) -> None:
        for key in ("tau", "scales"):
            if key in param_group:
                param_group[key] = _as_tensors(param_group[key], key)
        super().add_param_group(param_group)
        self._check_group(self.param_groups[-1])

    def _check_group(self, group: dict) -> None:
        _positive("control period dt", group["dt"])
        _check_per_param("time constant tau", group["tau"], group["params"])
        if group["scales"] is not None:
            if isinstance(group["scales"], (int, float)):
                raise ValueError("scales must be one tensor per parameter")
            _check_per_param("scales", group["scales"], group["params"])

    def learning_rates(self) -> list:
        """dt / tau per parameter, as floats or tensors (before any scaling)."""
        out = []
        for group in self.param_groups:
            tau = group["tau"]
            for i, p in enumerate(group["params"]):
                t = tau if isinstance(tau, (int, float)) else torch.as_tensor(tau[i], dtype=p.dtype)
                out.append(group["dt"] / t)
        return out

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
        if self.needs_features:
            if features is None or len(features) != len(todo):
                got = None if features is None else len(features)
                raise ValueError(
                    f"{type(self).__name__}.step needs features=: one regressor per parameter with a gradient "
                    f"({len(todo)}), got {got}"
                )
        for n, (p, group, i) in enumerate(todo):
            f = features[n] if self.needs_features else None
            if f is not None and f.shape != p.shape:
                raise ValueError(f"features[{n}] has shape {tuple(f.shape)}, parameter has {tuple(p.shape)}")
            self._update(p, p.grad, f, group, i)
        return loss

    def _per_param(self, key: str, p: torch.Tensor, values, transform=None) -> torch.Tensor:
        """``state[p][key]``: one of a group's per-parameter values, as a tensor shaped
        like ``p`` (optionally transformed), made once per dtype."""
        state = self.state[p]
        t = state.get(key)
        if t is None or t.dtype != p.dtype:
            t = torch.as_tensor(values, dtype=p.dtype, device=p.device).expand_as(p).clone()
            state[key] = t = transform(t) if transform is not None else t
        return t

    def _tau_tensor(self, p, group, i) -> torch.Tensor:
        return self._per_param("tau", p, group["tau"][i])

    def _scale_sq(self, p, group, i) -> torch.Tensor | None:
        return None if group["scales"] is None else self._per_param("scale_sq", p, group["scales"][i], torch.square)

    def _update(self, p: torch.Tensor, grad: torch.Tensor, f, group: dict, i: int) -> None:
        tau, dt = group["tau"], group["dt"]
        s2 = self._scale_sq(p, group, i)
        if s2 is not None:
            grad = grad.div(s2)
        if isinstance(tau, (int, float)):
            p.add_(grad, alpha=-dt / tau)
        else:
            p.addcdiv_(grad, self._tau_tensor(p, group, i), value=-dt)

    def basis_updater(
        self, weights: Sequence[torch.Tensor]
    ) -> Callable[[Sequence[torch.Tensor], Sequence[float]], None]:
        """The fast path for a linear-in-weights model.

        Returns ``update(features, v_fb)`` which applies, for each weight vector w_j,
        exactly the step that ``step(features=features)`` takes after
        :meth:`BasisInverseDynamics.fel_gradients_` (the same grad f_j * (-V_fj) and the
        same in-place kernels, hence bitwise the same numbers), without autograd,
        ``.grad`` bookkeeping or the Optimizer's per-call hooks.

        Args:
            weights: The model's weight vectors, all of them in this optimizer.
        """
        where = {id(p): (g, i) for g in self.param_groups for i, p in enumerate(g["params"])}
        for w in weights:
            if id(w) not in where:
                raise ValueError("every weight vector must belong to this optimizer")
        if type(self)._update is not FELOptimizer._update or any(
            where[id(w)][0]["scales"] is not None for w in weights
        ):
            # Keyed by the parameter itself, so that the state lands in state_dict().
            plan = [(w, *where[id(w)]) for w in weights]
            no_grad = torch.no_grad

            def update(features: Sequence[torch.Tensor], v_fb: Sequence[float]) -> None:
                with no_grad():
                    for (w, group, i), f, v in zip(plan, features, v_fb, strict=True):
                        self._update(w, f * (-v), f, group, i)

            return update

        fast = []
        for w in weights:
            group, i = where[id(w)]
            tau, dt = group["tau"], group["dt"]
            target = w.detach()  # shares storage: updating it updates the parameter
            if isinstance(tau, (int, float)):
                fast.append((target, -dt / tau, None))
            else:
                fast.append((target, -dt, self._tau_tensor(w, group, i)))

        def update_plain(features: Sequence[torch.Tensor], v_fb: Sequence[float]) -> None:
            for (target, scale, tau_t), f, v in zip(fast, features, v_fb, strict=True):
                grad = f * (-v)
                if tau_t is None:
                    target.add_(grad, alpha=scale)
                else:
                    target.addcdiv_(grad, tau_t, value=scale)

        return update_plain


class NLMSOptimizer(FELOptimizer):
    """Normalized LMS driven by the feedback voltage, per weight vector (joint):

        w <- w + mu * (f / s^2) * V_f / (eps + ||f / s||^2)

    The weights stay in physical units; ``scales`` (optional) normalize the regressor
    first, so that no single large subsystem dominates ||f||^2.

    Args:
        params: Parameters (one linear neuron each, e.g. the basis weight vectors).
        mu: Step size per control period, dimensionless; the error is corrected with a
            time constant of about dt / mu when the regressor is steady.
        eps: Regularizer of the normalization, in units of ||f / s||^2.
        dt: Control period (s), kept for the family's interface.
        scales: Optional subsystem sizes, one positive tensor per parameter.
    """

    rule = "nlms"
    needs_features = True

    def __init__(self, params: Iterable, mu: float = 0.02, eps: float = 1.0, dt: float = 0.01, scales=None):
        _positive("control period dt", dt)
        defaults = {"tau": 1.0, "dt": dt, "scales": _as_tensors(scales, "scales"), "mu": mu, "eps": eps}
        Optimizer.__init__(self, params, defaults)

    def _check_group(self, group: dict) -> None:
        super()._check_group(group)
        _positive("step size mu", group["mu"])
        eps = group["eps"]
        if isinstance(eps, bool) or not (isinstance(eps, (int, float)) and math.isfinite(eps) and eps >= 0):
            raise ValueError(f"Invalid regularizer eps: {eps!r} (must be non-negative)")

    def _update(self, p, grad, f, group, i) -> None:
        s2 = self._scale_sq(p, group, i)
        energy = (f.dot(f) if s2 is None else f.dot(f / s2)).item()
        if group["eps"] + energy == 0.0:
            return  # eps = 0 and a zero regressor: nothing to learn from, and no 0 / 0
        if s2 is not None:
            grad = grad.div(s2)
        p.add_(grad, alpha=-group["mu"] / (group["eps"] + energy))


class RLSOptimizer(FELOptimizer):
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
        dt: Control period (s), kept for the family's interface.
        scales: Optional subsystem sizes, one positive tensor per parameter.

    Per-parameter state: ``state[p]["R"]``, the information matrix, shape (m, m);
    :meth:`covariance` gives P = R^-1.
    """

    rule = "rls"
    needs_features = True

    def __init__(
        self,
        params: Iterable,
        forgetting: float = 0.9995,
        delta: float = 0.03,
        regularized: bool = True,
        dt: float = 0.01,
        scales=None,
    ):
        _positive("control period dt", dt)
        if not isinstance(regularized, bool):
            raise ValueError(f"Invalid regularized: {regularized!r} (must be True or False)")
        defaults = {
            "tau": 1.0, "dt": dt, "scales": _as_tensors(scales, "scales"),
            "forgetting": forgetting, "delta": delta, "regularized": regularized,
        }  # fmt: skip
        Optimizer.__init__(self, params, defaults)

    def _check_group(self, group: dict) -> None:
        super()._check_group(group)
        lam = group["forgetting"]
        if isinstance(lam, bool) or not (isinstance(lam, (int, float)) and 0 < lam <= 1):
            raise ValueError(f"Invalid forgetting factor: {lam!r} (must be in (0, 1])")
        _positive("prior covariance delta", group["delta"])
        if not isinstance(group["regularized"], bool):
            raise ValueError(f"Invalid regularized: {group['regularized']!r} (must be True or False)")

    def _information(self, p, group) -> torch.Tensor:
        state = self.state[p]
        if "R" not in state:
            state["R"] = torch.eye(p.numel(), dtype=p.dtype, device=p.device) / group["delta"]
        return state["R"]

    def covariance(self, p: torch.Tensor) -> torch.Tensor:
        """P = R^-1 of a parameter, shape (m, m)."""
        group = next(g for g in self.param_groups if any(q is p for q in g["params"]))
        return torch.linalg.inv(self._information(p, group))

    def _update(self, p, grad, f, group, i) -> None:
        if p.ndim != 1:
            raise ValueError(f"RLSOptimizer works on weight vectors, got a parameter of shape {tuple(p.shape)}")
        lam = group["forgetting"]
        R = self._information(p, group)
        s2 = self._scale_sq(p, group, i)
        if s2 is None:
            z, g = f, grad
        else:
            s = s2.sqrt()
            z, g = f / s, grad / s
        R.mul_(lam).addr_(z, z)
        if group["regularized"] and lam < 1.0:
            R.diagonal().add_((1.0 - lam) / group["delta"])
        du = torch.linalg.solve(R, g)
        if s2 is not None:
            du = du.div_(s)
        p.sub_(du)


#: Learning rules by name; ``"normalized"`` is :class:`FELOptimizer` with ``scales``.
RULES: dict[str, type[FELOptimizer]] = {
    "paper": FELOptimizer,
    "normalized": FELOptimizer,
    "nlms": NLMSOptimizer,
    "rls": RLSOptimizer,
}


def make_optimizer(rule: str, params: Iterable, **kwargs) -> FELOptimizer:
    """Build a learning rule from :data:`RULES` by name.

    ``"normalized"`` requires ``scales`` (and takes one float ``tau``).
    """
    if rule not in RULES:
        raise ValueError(f"unknown rule {rule!r}; choose from {sorted(RULES)}")
    if rule == "normalized":
        if kwargs.get("scales") is None:
            raise ValueError("the 'normalized' rule needs scales (see BasisInverseDynamics.subsystem_scales)")
        if not isinstance(kwargs.get("tau", 1.0), (int, float)):
            raise ValueError(f"the 'normalized' rule takes one common tau, got {kwargs['tau']!r}")
    return RULES[rule](params, **kwargs)
