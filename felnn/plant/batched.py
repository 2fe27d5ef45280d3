"""B arms in lockstep, in float64, exact against the PyBullet plant they are made from.

:class:`BatchedPlant` simulates what :class:`felnn.ArmPlant` (and so
:class:`felnn.PumaPlant`) simulates, for B arms at once:

    (A + M(q)) qdd + h(q, qd) + B qd + Fc tanh(qd / w) = C V,  |V| <= V_max,

with the voltage held over ``control_dt`` and ``control_dt / physics_dt`` steps of
semi-implicit Euler (qd += dt qdd, then q += dt qd), as PyBullet integrates it. The
equation is linear in the arm's parameters: its symbolic subsystem basis
(:func:`felnn.symbolic_basis`, kinematics only) times the exact weights of each arm
(:func:`felnn.plant.symbolic_true_weights`, from that arm's inertia, payload and
motors) gives each arm's left-hand side, and V = Phi W is linear in qdd, so one pass
over the basis' monomials with qdd set to 1 gives both A + M and the rest. Each arm
has its own coefficients: its own parameters, payload and start state.

Before use, the weights of every arm are checked against that arm's independent
Newton-Euler model (the plant's truth) at random states; PyBullet is the reference
the tests compare with, per control period and over whole runs.

Two implementations of the same arithmetic: a C kernel (:mod:`felnn.native`,
vectorized across arms, CPU) and torch (device-agnostic code for CUDA, not yet run on a
GPU here; ``index_add`` on CUDA is not deterministic to the bit). They agree to
rounding; an arm's numbers never depend on the other arms' in either.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from felnn import native
from felnn.plant.arm_plant import ArmPlant
from felnn.plant.basis_weights import symbolic_true_weights
from felnn.plant.voltage_arm import MAX_JOINT_SPEED

__all__ = ["BatchedPlant"]

#: Random states at which each arm's weights are checked against its Newton-Euler model.
_CHECK_STATES = 16
#: Relative agreement (to the largest voltage) that check demands.
_CHECK_TOLERANCE = 1e-9
#: Payload (kg) the structural basis is derived with: a point mass at the hand only
#: adds parameters, so the basis of the loaded arm covers the unloaded one too.
_REFERENCE_PAYLOAD = 1.0


class _Tables:
    """A symbolic basis as the kernel's tables: atoms, the monomial tree (with qdd = 1,
    levels of equal degree in order), and the terms of bias and mass matrix, each term a (row, [column,] monomial) with one coefficient per
    arm made by :meth:`coefficients`."""

    def __init__(self, basis) -> None:
        mod = basis._module
        n = mod.N
        self.basis, self.n = basis, n
        self.angles = [list(g) for g in mod.ANGLES]
        self.rates = [list(g) for g in mod.RATES]
        parent, atom = list(mod.PARENT), list(mod.ATOM)
        T, R = len(self.angles), len(self.rates)
        qdd0 = 1 + 2 * T + R
        # Column of the qdd factor of each monomial, -1 if none (at most one: V is linear
        # in qdd). With qdd set to 1 a qdd factor multiplies by one: such a monomial is
        # its parent's value (``same``), and only the others are computed.
        column, same = [-1] * len(parent), list(range(len(parent)))
        for k in range(1, len(parent)):
            own = atom[k] - qdd0 if qdd0 <= atom[k] < qdd0 + n else -1
            if own >= 0 and column[parent[k]] >= 0:
                raise ValueError("the basis is not linear in the accelerations")
            column[k] = own if own >= 0 else column[parent[k]]
            same[k] = same[parent[k]] if own >= 0 else k
        depth = [0] * len(parent)
        for k in range(1, len(parent)):
            depth[k] = depth[same[parent[k]]] + 1
        kept = sorted((k for k in range(len(parent)) if same[k] == k), key=lambda k: (depth[k], k))
        new = {k: i for i, k in enumerate(kept)}
        self.parent = [0] + [new[same[parent[k]]] for k in kept[1:]]
        self.atom = [0] + [atom[k] for k in kept[1:]]
        self.levels = [sum(1 for k in kept if depth[k] == d) for d in range(max(depth[k] for k in kept) + 1)]
        offsets = np.cumsum([0, *mod.SIZES])
        bias, mass = {}, {}
        sources = []  # (combined index, is_mass, flat weight index, ratio)
        for j, k, ratio, mono in mod.TERMS:
            col, mono = column[mono], new[same[mono]]
            key = (j, mono) if col < 0 else (j, col, mono)
            table = bias if col < 0 else mass
            if key not in table:
                table[key] = len(table)
            sources.append((table[key], col >= 0, int(offsets[j] + k), float(ratio), j))
        self.bias_keys, self.mass_keys = list(bias), list(mass)
        nb = len(bias)
        self.n_bias, self.n_mass = nb, len(mass)
        self.term_target = torch.tensor([t + (nb if m else 0) for t, m, *_ in sources])
        self.term_weight = torch.tensor([s[2] for s in sources])
        self.term_ratio = torch.tensor([s[3] for s in sources], dtype=torch.float64)
        self.term_joint = torch.tensor([s[4] for s in sources])

    def coefficients(self, weights: Sequence[torch.Tensor], gain: torch.Tensor) -> torch.Tensor:
        """Torque-space coefficients (n_bias + n_mass,) of one arm from its basis weights
        (V per unit) and motor gains (N m / V)."""
        flat = torch.cat([w.to(torch.float64) for w in weights])
        values = flat[self.term_weight] * self.term_ratio * gain[self.term_joint]
        return torch.zeros(self.n_bias + self.n_mass, dtype=torch.float64).index_add_(0, self.term_target, values)


def _same_form(a: ArmPlant, b: ArmPlant) -> str | None:
    """Why two plants cannot share a batch, or None."""
    for name in ("dof", "physics_dt", "control_dt", "coulomb_width", "encoder_resolution", "gravity"):
        if getattr(a, name) != getattr(b, name):
            return f"{name} differs ({getattr(a, name)!r} vs {getattr(b, name)!r})"
    if type(a) is not type(b):
        return f"the plants are of different types ({type(a).__name__} vs {type(b).__name__})"
    ka, kb = a.kinematics(), b.kinematics()
    if ka.origins != kb.origins or ka.axes != kb.axes:
        return "their kinematics (joint frames or axes) differ"
    return None


class BatchedPlant:
    """B copies of a felnn plant, simulated together in torch or C, float64.

    The same contract as the plant (``reset`` / ``step`` / ``measure``, voltage in V,
    angles in rad) with a leading batch dimension: states and voltages are (B, dof).

    Args:
        plant: A :class:`felnn.PumaPlant` or :class:`felnn.ArmPlant` (3 or 6 DOF PUMA,
            any serial arm), or a sequence of B of them with their own parameters (same
            kinematics, time steps and encoder).
        batch: B (>= 1); default 1, or the length of ``plant`` when it is a sequence.
        payload: Payload of each arm at the hand (kg): one number, or B of them;
            default each source plant's current payload.
        device: Where the state lives (``"cpu"``, ``"cuda"``, ...).
        native: Use the C kernel (CPU only): None (default) when it compiles, True to
            demand it, False for the torch path.

    Attributes:
        batch, dof, physics_dt, control_dt, encoder_resolution, limits: As the plant's.
        payload: Each arm's payload (kg), float64 (B,).
    """

    def __init__(self, plant, batch: int | None = None, *, payload=None, device=None, native: bool | None = None):
        plants = list(plant) if isinstance(plant, (list, tuple)) else [plant]
        if not plants:
            raise ValueError("plant must be a plant or a non-empty sequence of plants, got an empty sequence")
        for i, p in enumerate(plants):
            if not isinstance(p, ArmPlant):
                raise TypeError(f"plant[{i}] must be a felnn PumaPlant or ArmPlant, got {type(p).__name__}")
        if batch is None:
            batch = len(plants)
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch must be a positive integer, got batch={batch!r}")
        if len(plants) not in (1, batch):
            raise ValueError(f"got {len(plants)} plants for batch={batch}: give one plant or exactly {batch}")
        for i, p in enumerate(plants[1:], 1):
            why = _same_form(plants[0], p)
            if why is not None:
                raise ValueError(f"plant[{i}] cannot share a batch with plant[0]: {why}")
        first = plants[0]
        self.batch, self.dof = batch, first.dof
        self.physics_dt, self.control_dt = first.physics_dt, first.control_dt
        self.encoder_resolution = first.encoder_resolution
        self.coulomb_width = first.coulomb_width
        self.limits = tuple(first.limits)
        self._n_sub = round(first.control_dt / first.physics_dt)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self._native = self._choose_native(native)
        self._tables = self._derive_tables(first)
        per_arm = plants if len(plants) == batch else plants * batch
        self._source = per_arm
        motors = [p.motors for p in per_arm]
        self._gain = torch.tensor([[m.gain for m in ms] for ms in motors], dtype=torch.float64)
        self._vmax = torch.tensor([[m.voltage_limit for m in ms] for ms in motors], dtype=torch.float64)
        self._weights_cache: dict = {}
        self.payload = torch.zeros(batch, dtype=torch.float64)
        self._set_payload(self._payloads(payload, default=[p.payload for p in per_arm]))
        self._gain_dev, self._vmax_dev = self._gain.to(self.device), self._vmax.to(self.device)
        lo = torch.tensor([a for a, _ in self.limits], dtype=torch.float64)
        hi = torch.tensor([b for _, b in self.limits], dtype=torch.float64)
        self._lo, self._hi = lo, hi
        self._kernel_tables()
        self.reset()

    # ------------------------------------------------------------------ construction
    def _choose_native(self, native) -> bool:
        if native not in (None, True, False):
            raise ValueError(f"native must be None, True or False, got {native!r}")
        if native is False or self.device.type != "cpu":
            if native is True:
                raise ValueError(f"native=True needs the CPU, got device={self.device}")
            return False
        lib = _kernel()
        if lib is None and native is True:
            raise RuntimeError("native=True, but the C kernel could not be compiled or loaded (see felnn.native)")
        return lib is not None

    def _derive_tables(self, plant: ArmPlant) -> _Tables:
        from felnn.symbolic import symbolic_basis

        # A PUMA's chain knows its exact zeros (a smaller basis; other arms' descriptions
        # give the general one). Derived with a payload so that the payload's terms are
        # there; every arm's weights are checked before use anyway.
        reference = plant.description_with_payload(_REFERENCE_PAYLOAD)
        return _Tables(symbolic_basis(reference, gravity=plant.gravity, sign_width=plant.coulomb_width))

    def _payloads(self, payload, default) -> list[float]:
        if payload is None:
            values = list(default)
        else:
            if isinstance(payload, (bool, str, bytes)):
                raise TypeError(f"payload must be a number or {self.batch} numbers (kg), got {payload!r}")
            try:
                t = torch.as_tensor(payload, dtype=torch.float64).reshape(-1)
            except (TypeError, ValueError, RuntimeError):
                raise TypeError(f"payload must be a number or {self.batch} numbers (kg), got {payload!r}") from None
            if t.numel() == 1:
                t = t.expand(self.batch)
            if t.numel() != self.batch:
                raise ValueError(f"payload must be one number or {self.batch} (one per arm), got {t.numel()}")
            values = t.tolist()
        for b, (m, p) in enumerate(zip(values, self._source, strict=True)):
            if not (math.isfinite(m) and 0.0 <= m <= p.max_payload):
                raise ValueError(f"payload[{b}]={m!r} kg must be between 0 and {p.max_payload:.3g} kg")
        return values

    def _arm_coefficients(self, b: int, mass: float) -> torch.Tensor:
        plant = self._source[b]
        key = (id(plant), mass)
        if key not in self._weights_cache:
            description = plant.description_with_payload(mass)
            weights = symbolic_true_weights(self._tables.basis, description, plant.motors)
            self._check_weights(plant, mass, weights, b)
            self._weights_cache[key] = self._tables.coefficients(weights, self._gain[b])
        return self._weights_cache[key]

    def _check_weights(self, plant, mass: float, weights, b: int) -> None:
        n = self.dof
        gen = torch.Generator().manual_seed(0)
        lo = torch.tensor([max(a, -math.pi) for a, _ in self.limits], dtype=torch.float64)
        hi = torch.tensor([min(c, math.pi) for _, c in self.limits], dtype=torch.float64)
        q = lo + (hi - lo) * torch.rand(_CHECK_STATES, n, generator=gen, dtype=torch.float64)
        qd = 4 * torch.rand(_CHECK_STATES, n, generator=gen, dtype=torch.float64) - 2
        qdd = 20 * torch.rand(_CHECK_STATES, n, generator=gen, dtype=torch.float64) - 10
        phi = self._tables.basis(q, qd, qdd)
        v = torch.stack([f @ w for f, w in zip(phi, weights, strict=True)], -1)
        truth = plant.inverse_dynamics_with_payload(mass, q, qd, qdd)
        err = (v - truth).abs().max().item() / max(truth.abs().max().item(), 1e-300)
        if not err <= _CHECK_TOLERANCE:
            raise RuntimeError(
                f"arm {b}: the symbolic basis reproduces its Newton-Euler model only to {err:.2e} "
                f"(relative; {_CHECK_TOLERANCE:g} needed): its parameters have terms the batch's basis lacks"
            )

    def _set_payload(self, masses: list[float]) -> None:
        coef = torch.stack([self._arm_coefficients(b, m) for b, m in enumerate(masses)])  # (B, terms)
        self.payload = torch.tensor(masses, dtype=torch.float64)
        if self._native:
            self._coef_np = np.ascontiguousarray(coef.T.numpy())  # (terms, B): arms innermost
        else:
            c = coef.to(self.device)
            self._coef_bias, self._coef_mass = c[:, : self._tables.n_bias], c[:, self._tables.n_bias :]

    def _kernel_tables(self) -> None:
        t, dev = self._tables, self.device
        n = self.dof
        if self._native:
            i32 = np.int32

            def csr(groups):
                ptr = np.cumsum([0] + [len(g) for g in groups]).astype(i32)
                return ptr, np.array([j for g in groups for j in g], dtype=i32)

            self._ang_ptr, self._ang_idx = csr(t.angles)
            self._rate_ptr, self._rate_idx = csr(t.rates)
            self._parent, self._atom = np.array(t.parent, dtype=i32), np.array(t.atom, dtype=i32)
            self._bias_row = np.array([k[0] for k in t.bias_keys], dtype=i32)
            self._bias_mono = np.array([k[1] for k in t.bias_keys], dtype=i32)
            self._mass_row = np.array([k[0] for k in t.mass_keys], dtype=i32)
            self._mass_col = np.array([k[1] for k in t.mass_keys], dtype=i32)
            self._mass_mono = np.array([k[2] for k in t.mass_keys], dtype=i32)
            ip = _int_pointer
            # The kernel's fixed arguments (the tables live as long as this plant).
            self._static_args = (
                self.batch, self.dof, self._n_sub, self.physics_dt, 1.0 / self.coulomb_width,
                len(t.angles), ip(self._ang_ptr), ip(self._ang_idx), len(t.rates), ip(self._rate_ptr),
                ip(self._rate_idx), len(t.parent), ip(self._parent), ip(self._atom),
                t.n_bias, ip(self._bias_row), ip(self._bias_mono),
                t.n_mass, ip(self._mass_row), ip(self._mass_col), ip(self._mass_mono),
            )  # fmt: skip
            return

        def sums(groups):
            out = torch.zeros(len(groups), n, dtype=torch.float64, device=dev)
            for r, g in enumerate(groups):
                out[r, g] = 1.0
            return out

        self._ang_m, self._rate_m = sums(t.angles), sums(t.rates)
        self._parent_t = torch.tensor(t.parent, device=dev)
        self._atom_t = torch.tensor(t.atom, device=dev)
        self._bias_row_t = torch.tensor([k[0] for k in t.bias_keys], device=dev)
        self._bias_mono_t = torch.tensor([k[1] for k in t.bias_keys], device=dev)
        self._mass_flat_t = torch.tensor([k[0] * n + k[1] for k in t.mass_keys], device=dev)
        self._mass_mono_t = torch.tensor([k[2] for k in t.mass_keys], device=dev)

    # ------------------------------------------------------------------ state
    def _batched(self, name: str, value, default) -> torch.Tensor:
        shape = (self.batch, self.dof)
        if value is None:
            return default.expand(shape).clone()
        t = torch.as_tensor(value, dtype=torch.float64).to("cpu")
        if t.shape not in ((self.dof,), shape):
            raise ValueError(f"{name} must have shape ({self.dof},) or {shape}, got {tuple(t.shape)}")
        t = t.expand(shape).clone()
        bad = ~torch.isfinite(t)
        if bad.any():
            b = int(bad.any(1).nonzero()[0])
            raise ValueError(f"{name} must be finite, got {t[b].tolist()!r} for arm {b}")
        return t

    def _rest(self) -> torch.Tensor:
        return torch.tensor(self._source[0].rest_pose, dtype=torch.float64)

    def reset(self, q=None, qd=None) -> torch.Tensor:
        """Put every arm at (q, qd) and the clock at 0; returns the measured angles (B, dof).

        Args:
            q: Joint angles (rad), (dof,) for all arms or (B, dof). Default: the rest pose.
            qd: Joint velocities (rad/s), same shapes. Default: zeros.
        """
        qv = self._batched("q", q, self._rest())
        qdv = self._batched("qd", qd, torch.zeros(self.dof, dtype=torch.float64))
        outside = (qv < self._lo) | (qv > self._hi)
        if outside.any():
            b, j = (int(x) for x in outside.nonzero()[0])
            lo, hi = self.limits[j]
            raise ValueError(
                f"q[{b}, {j}]={qv[b, j].item()!r} rad is outside joint {j + 1}'s limits [{lo:.4g}, {hi:.4g}]"
            )
        fast = qdv.abs() > MAX_JOINT_SPEED
        if fast.any():
            b, j = (int(x) for x in fast.nonzero()[0])
            raise ValueError(
                f"qd[{b}, {j}]={qdv[b, j].item()!r} rad/s exceeds the maximum joint speed {MAX_JOINT_SPEED} rad/s"
            )
        self._put(qv, qdv)
        self._steps = 0
        self._last = torch.zeros(self.batch, self.dof, dtype=torch.float64, device=self.device)
        return self.measure()

    def reset_arms(self, mask, q=None, qd=None) -> None:
        """Put only the arms where ``mask`` ((B,) bool) is true at (q, qd) ((dof,) or
        (B, dof); default the rest pose, at rest); the others go on untouched. The clock
        is shared and does not change."""
        mask = torch.as_tensor(mask).cpu()
        if mask.dtype != torch.bool or mask.shape != (self.batch,):
            raise ValueError(
                f"mask must be a bool tensor of shape ({self.batch},), got {mask.dtype} {tuple(mask.shape)}"
            )
        qv = self._batched("q", None if q is None else torch.as_tensor(q).cpu(), self._rest())
        qdv = self._batched("qd", None if qd is None else torch.as_tensor(qd).cpu(),
                            torch.zeros(self.dof, dtype=torch.float64))  # fmt: skip
        cur_q, cur_qd = self.state()
        cur_q, cur_qd = cur_q.cpu(), cur_qd.cpu()
        cur_q[mask], cur_qd[mask] = qv[mask], qdv[mask]
        self._put(cur_q, cur_qd)

    def _put(self, q: torch.Tensor, qd: torch.Tensor) -> None:
        if self._native:
            self._q, self._qd = np.ascontiguousarray(q.numpy()), np.ascontiguousarray(qd.numpy())
        else:
            self._q, self._qd = q.to(self.device), qd.to(self.device)

    def _tensor(self, x) -> torch.Tensor:
        return torch.from_numpy(x.copy()) if self._native else x.clone()

    def state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """True joint angles (rad) and velocities (rad/s), each (B, dof) float64."""
        return self._tensor(self._q), self._tensor(self._qd)

    def measure(self) -> torch.Tensor:
        """Measured joint angles (rad) after encoder quantization, (B, dof)."""
        q = self._tensor(self._q)
        res = self.encoder_resolution
        return q if res is None else torch.round(q / res) * res

    def measure_velocity(self) -> torch.Tensor:
        """The simulator's joint velocities (rad/s), (B, dof), as a tachometer gives them."""
        return self._tensor(self._qd)

    @property
    def last_voltage(self) -> torch.Tensor:
        """The saturated voltage of the latest step (V), (B, dof)."""
        return self._last.clone()

    @property
    def time(self) -> float:
        """Simulated time since the last reset (s)."""
        return self._steps * self.physics_dt

    @property
    def native(self) -> bool:
        """Whether the C kernel steps this batch."""
        return self._native

    def get_state(self) -> dict:
        """Everything needed to continue exactly: tensors and plain data only."""
        q, qd = self.state()
        return {"q": q, "qd": qd, "steps": self._steps, "payload": self.payload.clone(),
                "last_voltage": self._last.cpu().clone()}  # fmt: skip

    def set_state(self, state: dict) -> None:
        """Restore :meth:`get_state`'s output."""
        if not torch.equal(torch.as_tensor(state["payload"], dtype=torch.float64), self.payload):
            self.attach_payload(state["payload"])
        q, qd = self._batched("state['q']", state["q"], None), self._batched("state['qd']", state["qd"], None)
        last = self._batched("state['last_voltage']", state["last_voltage"], None)
        # A saved state may lie past a limit (the arms have no stops): only speeds are checked.
        fast = qd.abs() > MAX_JOINT_SPEED
        if fast.any():
            b, j = (int(x) for x in fast.nonzero()[0])
            raise ValueError(f"state['qd'][{b}, {j}]={qd[b, j].item()!r} rad/s exceeds {MAX_JOINT_SPEED} rad/s")
        steps = state["steps"]
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ValueError(f"state['steps'] must be a non-negative integer, got {steps!r}")
        self._put(q, qd)
        self._steps = steps
        self._last = last.to(self.device)

    # ------------------------------------------------------------------ payload
    def attach_payload(self, mass) -> None:
        """Put a point mass (kg) at every arm's hand: one number or B of them; replaces any."""
        if mass is None:
            raise TypeError(f"payload mass must be a number or {self.batch} numbers (kg), got None")
        self._set_payload(self._payloads(mass, default=None))

    def detach_payload(self) -> None:
        """Remove every payload."""
        self.attach_payload(0.0)

    # ------------------------------------------------------------------ stepping
    def step(self, voltage) -> torch.Tensor:
        """Hold ``voltage`` (V, (B, dof)) for one control period; returns the measured
        angles (B, dof). Each motor saturates at its limit. An arm whose state stops
        being finite (its A + M no longer positive definite) comes back as NaN, alone;
        :func:`felnn.run` then stops that arm."""
        v = torch.as_tensor(voltage)
        if v.shape != (self.batch, self.dof):
            raise ValueError(f"voltage must have shape ({self.batch}, {self.dof}), got {tuple(v.shape)}")
        v = v.to(device=self.device, dtype=torch.float64)
        if not torch.isfinite(v).all():
            b = int((~torch.isfinite(v)).any(1).nonzero()[0])
            raise ValueError(f"voltage must be finite, got {v[b].tolist()!r} for arm {b}")
        v = torch.clamp(v, -self._vmax_dev, self._vmax_dev)
        self._last = v
        cv = self._gain_dev * v
        if self._native:
            self._native_period(cv.cpu().contiguous())
        else:
            self._torch_period(cv)
        self._steps += self._n_sub
        return self.measure()

    def _native_period(self, cv: torch.Tensor) -> None:
        dp = native.as_pointer
        if _kernel()(*self._static_args, dp(self._coef_np), cv.data_ptr(), dp(self._q), dp(self._qd)) < 0:
            raise MemoryError("the batched plant's kernel could not allocate its work buffers")

    def _torch_period(self, cv: torch.Tensor) -> None:
        t, n, dt = self._tables, self.dof, self.physics_dt
        q, qd = self._q, self._qd
        batch = q.shape[0]
        ones = torch.ones(batch, 1, dtype=torch.float64, device=self.device)
        qdd_ones = ones.expand(batch, n)
        inv_w = 1.0 / self.coulomb_width
        for _ in range(self._n_sub):
            phi = q @ self._ang_m.T
            atoms = torch.cat([ones, torch.cos(phi), torch.sin(phi), qd @ self._rate_m.T, qdd_ones,
                               torch.tanh(qd * inv_w)], 1)  # fmt: skip
            m = torch.empty(batch, len(t.parent), dtype=torch.float64, device=self.device)
            m[:, 0] = 1.0
            start = 1
            for count in t.levels[1:]:
                stop = start + count
                m[:, start:stop] = m[:, self._parent_t[start:stop]] * atoms[:, self._atom_t[start:stop]]
                start = stop
            r = cv.index_add(1, self._bias_row_t, self._coef_bias * m[:, self._bias_mono_t], alpha=-1.0)
            mm = torch.zeros(batch, n * n, dtype=torch.float64, device=self.device)
            mm.index_add_(1, self._mass_flat_t, self._coef_mass * m[:, self._mass_mono_t])
            chol, info = torch.linalg.cholesky_ex(mm.reshape(batch, n, n))
            qdd = torch.cholesky_solve(r.unsqueeze(-1), chol).squeeze(-1)
            if info.any():  # not positive definite (a non-finite state): NaN for that arm alone
                qdd = torch.where((info != 0)[:, None], math.nan, qdd)
            qd = qd + dt * qdd
            q = q + dt * qd
        self._q, self._qd = q, qd

    def close(self) -> None:
        """Nothing to release (no simulator client); for the plant contract."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        kind = "C" if self._native else f"torch on {self.device}"
        return f"BatchedPlant(batch={self.batch}, dof={self.dof}, {kind})"


def _int_pointer(array: np.ndarray) -> int:
    return native.as_pointer(array, np.int32)


def _kernel():
    return native.function("plant_step", "felnn_plant_period", "iiidd" + "ipp" * 4 + "ippp" + "pppp")
