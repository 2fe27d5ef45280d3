"""The feedback-error-learning rule as a ``torch.optim.Optimizer``.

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
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence

import torch
from torch.optim import Optimizer

__all__ = ["FELOptimizer", "fel_backward"]


def fel_backward(v_i: torch.Tensor, v_fb: torch.Tensor) -> None:
    """Backpropagate the feedback voltage as the output error of V_i."""
    if v_i.shape != v_fb.shape:
        raise ValueError(f"v_i and v_fb must have the same shape, got {tuple(v_i.shape)} and {tuple(v_fb.shape)}")
    v_i.backward(-v_fb.to(v_i.dtype))


def _check_tau(tau, params: Sequence[torch.Tensor]) -> None:
    if isinstance(tau, (int, float)):
        if not (math.isfinite(tau) and tau > 0):
            raise ValueError(f"Invalid time constant tau: {tau!r} (must be positive)")
        return
    if isinstance(tau, torch.Tensor):
        raise ValueError("tau must be a float or a sequence with one tensor per parameter, got a single tensor")
    tau = list(tau)
    if len(tau) != len(params):
        raise ValueError(f"tau has {len(tau)} entries for {len(params)} parameters")
    for i, (t, p) in enumerate(zip(tau, params, strict=True)):
        t = torch.as_tensor(t)
        if t.shape != p.shape and t.numel() != 1:
            raise ValueError(f"tau[{i}] has shape {tuple(t.shape)}, parameter has {tuple(p.shape)}")
        if not (torch.isfinite(t).all() and (t > 0).all()):
            raise ValueError(f"Invalid time constant tau[{i}]: {t.tolist()!r} (all must be positive)")


class FELOptimizer(Optimizer):
    """Feedback-error learning: w <- w - (dt / tau) * grad, with grad = -f V_f.

    Args:
        params: Parameters or parameter groups.
        tau: Time constant (s). A float, or one tensor per parameter (same shape as the
            parameter, or a single number), as in Table 2.
        dt: Control period (s), the Euler step of Eq. 2.

    Per-parameter state: ``state[p]["tau"]``, the time constant as a tensor, when a
    group's tau is a sequence.
    """

    def __init__(self, params: Iterable, tau=1000.0, dt: float = 0.01) -> None:
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"Invalid control period dt: {dt!r} (must be positive)")
        if not isinstance(tau, (int, float)):
            tau = [torch.as_tensor(t) for t in tau]
        super().__init__(params, {"tau": tau, "dt": float(dt)})
        for group in self.param_groups:
            _check_tau(group["tau"], group["params"])

    def add_param_group(self, param_group: dict) -> None:
        super().add_param_group(param_group)
        group = self.param_groups[-1]
        if group["dt"] <= 0 or not math.isfinite(group["dt"]):
            raise ValueError(f"Invalid control period dt: {group['dt']!r} (must be positive)")
        _check_tau(group["tau"], group["params"])

    def learning_rates(self) -> list:
        """dt / tau per parameter, as floats or tensors."""
        out = []
        for group in self.param_groups:
            tau = group["tau"]
            for i, p in enumerate(group["params"]):
                t = tau if isinstance(tau, (int, float)) else torch.as_tensor(tau[i], dtype=p.dtype)
                out.append(group["dt"] / t)
        return out

    @torch.no_grad()
    def step(self, closure=None):
        """One Euler step of Eq. 2 on every parameter that has a gradient."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            for i, p in enumerate(group["params"]):
                if p.grad is not None:
                    self._update(p, p.grad, group, i)
        return loss

    def _tau_tensor(self, p: torch.Tensor, group: dict, i: int) -> torch.Tensor:
        state = self.state[p]
        t = state.get("tau")
        if t is None or t.dtype != p.dtype:
            t = state["tau"] = torch.as_tensor(group["tau"][i], dtype=p.dtype, device=p.device).expand_as(p).clone()
        return t

    def _update(self, p: torch.Tensor, grad: torch.Tensor, group: dict, i: int) -> None:
        tau, dt = group["tau"], group["dt"]
        if isinstance(tau, (int, float)):
            p.add_(grad, alpha=-dt / tau)
        else:
            p.addcdiv_(grad, self._tau_tensor(p, group, i), value=-dt)

    def basis_updater(
        self, weights: Sequence[torch.Tensor]
    ) -> Callable[[Sequence[torch.Tensor], Sequence[float]], None]:
        """The fast path of Eq. 2 for a linear-in-weights model.

        Returns ``update(features, v_fb)`` which applies, for each weight vector w_j,
        exactly the step that ``step()`` takes after
        :meth:`BasisInverseDynamics.fel_gradients_` (the same grad f_j * (-V_fj) and the
        same in-place kernel, hence bitwise the same numbers), without autograd,
        ``.grad`` bookkeeping or the Optimizer's per-call hooks.

        Args:
            weights: The model's weight vectors, all of them in this optimizer.
        """
        where = {id(p): (g, i) for g in self.param_groups for i, p in enumerate(g["params"])}
        plan = []
        for w in weights:
            if id(w) not in where:
                raise ValueError("every weight vector must belong to this optimizer")
            group, i = where[id(w)]
            tau, dt = group["tau"], group["dt"]
            target = w.detach()  # shares storage: updating it updates the parameter
            if isinstance(tau, (int, float)):
                plan.append((target, -dt / tau, None))
            else:
                plan.append((target, -dt, self._tau_tensor(w, group, i)))

        def update(features: Sequence[torch.Tensor], v_fb: Sequence[float]) -> None:
            for (target, scale, tau_t), f, v in zip(plan, features, v_fb, strict=True):
                grad = f * (-v)
                if tau_t is None:
                    target.add_(grad, alpha=scale)
                else:
                    target.addcdiv_(grad, tau_t, value=scale)

        return update
