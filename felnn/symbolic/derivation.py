"""A linear-in-parameters subsystem basis for any revolute serial arm, derived symbolically.

The paper derived its 6-DOF PUMA basis with REDUCE (942 subsystems). Here sympy plays
REDUCE's part, with the scaling advice of the paper's Discussion: not a Lagrangian, but a symbolic
Newton-Euler recursion in the link frames, over a sparse polynomial ring
Q[c_i, s_i, qd_i, qdd_i, sig_i, parameters], reducing one of s_i^2, c_i^2 with
s_i^2 + c_i^2 = 1 after every product. Each joint torque comes out as a sum of state monomials (the subsystems' raw
material) times linear forms in the physical parameters (the weights).

Physical parameters per link i, in its own frame at joint i (the frame of
:class:`felnn.plant.chain.Chain`, parallel to the world at q = 0): mass ``m``, first
moment ``hx hy hz`` (= m c), inertia about the frame origin ``Ixx Ixy Ixz Iyy Iyz Izz``;
per motor: armature ``A``, viscous ``B``, Coulomb ``Fc`` and the voltage gain C, by which
each joint's weights are divided (the output is a voltage, as in Table 1).

Subsystems: every nonzero term is a state monomial times a linear form; ``merge``
decides which terms share one weight. The default, ``"compact"``, is the paper's form:
trig atoms of parallel joints in absolute angles (C23 = cos(q2 + q3)), sines kept to
any power (S2^2), and only terms that one trig or rate identity makes a single
function merged (C2 C23 + S2 S23 = C3, and (qd2 + qd3)^2). On the 3-DOF PUMA it gives
Table 1's 43 functions, one for one. ``"kind"`` merges every set of terms whose forms
are proportional within a kind (inertia, centripetal, Coriolis, gravity, friction),
``"all"`` across kinds as well (the smallest exact basis), and ``"none"`` keeps every
monomial. Forms that are identically zero are dropped in all of them.
``structural=True`` (default) treats the parameters that are exactly zero in the arm's
description (products of inertia, off-plane centres of mass) as zero, the way Table 1
does; ``structural=False`` keeps all 10 per link.

The derivation reads only the kinematic description (and, with ``structural=True``,
which inertial parameters are exactly zero); :mod:`felnn.symbolic.codegen` turns its
result into a module, :mod:`felnn.symbolic.basis` evaluates it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from fractions import Fraction

__all__ = [
    "KINDS",
    "LINK_PARAMETERS",
    "MOTOR_PARAMETERS",
    "SNAP",
    "Derivation",
    "Description",
    "derive",
    "describe",
    "form_options",
    "lumped_parameters",
]

#: Subsystem kinds, in the paper's order, plus friction (the motor model) and "mixed"
#: (a subsystem merged across kinds, only with ``merge="all"``).
KINDS = ("inertia", "centripetal", "coriolis", "gravity", "friction", "mixed")

#: Link parameter names, in order.
LINK_PARAMETERS = ("m", "hx", "hy", "hz", "Ixx", "Ixy", "Ixz", "Iyy", "Iyz", "Izz")
MOTOR_PARAMETERS = ("A", "B", "Fc")


def _rational(x: float) -> Fraction:
    # The decimal text of a float is what a person wrote; its exact binary value would
    # turn 0.33 into a 54-bit fraction and slow the algebra down for nothing.
    return Fraction(repr(float(x)))


def lumped_parameters(chain) -> list[dict[str, float]]:
    """Mass, first moment and inertia about the link origin of each link's bodies."""
    out = []
    for bodies in chain.bodies:
        m = sum(b.mass for b in bodies)
        h = [sum(b.mass * b.com[k] for b in bodies) for k in range(3)]
        inertia = [[0.0] * 3 for _ in range(3)]
        for b in bodies:
            c = b.com
            cc = sum(x * x for x in c)
            for r in range(3):
                for s in range(3):
                    inertia[r][s] += (b.inertia[r] if r == s else 0.0) + b.mass * (
                        (cc if r == s else 0.0) - c[r] * c[s]
                    )
        out.append({
            "m": m, "hx": h[0], "hy": h[1], "hz": h[2],
            "Ixx": inertia[0][0], "Ixy": inertia[0][1], "Ixz": inertia[0][2],
            "Iyy": inertia[1][1], "Iyz": inertia[1][2], "Izz": inertia[2][2],
        })  # fmt: skip
    return out


def _snap(x: float) -> float:
    # A URDF writes pi/2 as 1.5707963267949, whose cosine is 5e-15, not 0: such an entry
    # would keep every term it multiplies alive, and the exact algebra would grow with
    # no end. Entries within SNAP of 0 or +-1 are taken as exact; the arm this changes
    # differs from the file's by less than SNAP (relative), far inside the tests' 1e-9.
    for v in (0.0, 1.0, -1.0):
        if abs(x - v) <= SNAP:
            return v
    return float(x)


#: Frame and axis entries this close to 0 or +-1 are taken as exactly that.
SNAP = 1e-10


@dataclass(frozen=True)
class Description:
    """What the derivation reads of an arm, from a Chain or a Kinematics alike.

    ``rotations[i]``: joint i's fixed frame rotation at q = 0 (3x3 rows), None for the
    identity; ``zeros[i]``: the link parameters known to be zero (structural), or None.
    """

    origins: tuple
    axes: tuple
    rotations: tuple
    zeros: tuple | None
    gravity: float

    @property
    def dof(self) -> int:
        return len(self.axes)

    def key(self) -> dict:
        return {"origins": self.origins, "axes": self.axes, "rotations": self.rotations, "zeros": self.zeros,
                "gravity": self.gravity}  # fmt: skip


def describe(arm, gravity: float | None, structural: bool | None) -> Description:
    desc = _normalized(arm, gravity, structural)
    for i, axis in enumerate(desc.axes):
        norm = sum(a * a for a in axis) ** 0.5
        if abs(norm - 1.0) > 1e-9:
            raise ValueError(
                f"the axis of joint {i + 1} must have unit length, got {tuple(axis)!r} (length {norm:.6g})"
            )
    return desc


def _normalized(arm, gravity: float | None, structural: bool | None) -> Description:
    """Normalize a :class:`~felnn.plant.chain.Chain`, a :class:`felnn.kinematics.Kinematics`,
    an :class:`~felnn.plant.arm.ArmModel` or a plant holding one of them."""
    from felnn.kinematics import Kinematics

    arm = getattr(arm, "chain", arm)  # a plant
    if hasattr(arm, "kinematics") and not isinstance(arm, Kinematics):
        arm = arm.kinematics()  # an ArmModel: only its kinematics
    if isinstance(arm, Kinematics):
        if structural:
            raise ValueError(
                "structural=True needs the arm's inertial description (a Chain); a Kinematics has none: "
                "use structural=False"
            )
        rotations, origins, axes = [], [], []
        for t, z in zip(arm.origins, arm.axes, strict=True):
            r = tuple(tuple(_snap(t[a][b]) for b in range(3)) for a in range(3))
            rotations.append(None if r == ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)) else r)
            origins.append(tuple(_snap(t[a][3]) for a in range(3)))
            axes.append(tuple(_snap(x) for x in z))
        g = arm.gravity if gravity is None else gravity
        return Description(tuple(origins), tuple(axes), tuple(rotations), None, float(g))
    if not (hasattr(arm, "axes") and hasattr(arm, "origins") and hasattr(arm, "bodies")):
        raise ValueError(
            f"expected a Chain, a Kinematics, an ArmModel or a plant holding one, got {type(arm).__name__}"
        )
    structural = True if structural is None else structural
    zeros = None
    if structural:
        zeros = tuple(tuple(k for k, v in p.items() if v == 0.0) for p in lumped_parameters(arm))
    return Description(tuple(tuple(o) for o in arm.origins), tuple(tuple(a) for a in arm.axes),
                        (None,) * arm.dof, zeros, float(9.81 if gravity is None else gravity))  # fmt: skip


# ------------------------------------------------------------------ the derivation
@dataclass(frozen=True)
class Derivation:
    """The symbolic result, as plain data.

    Attributes:
        n: Joints.
        parameters: Parameter names, e.g. ``"m2"``, ``"Izz1"``, ``"A3"``.
        subsystems: Per joint, a list of subsystems, each a dict with ``kind``,
            ``terms`` (list of (exponents, ratio) with exponents over the atoms
            cos and sin of each of ``angles``, each of ``rates``, qdd_1..qdd_n,
            sig_1..sig_n, and ratio a string fraction) and ``weight`` (parameter name
            -> string fraction).
        raw_terms: Per joint, the distinct nonzero (monomial, kind) terms before merging.
        seconds: Wall time of the derivation.
        angles: Per trig angle, the joints whose angles sum to it (the first n are the
            atoms of the derivation; later ones are relative angles of ``"compact"``).
        rates: Per rate atom, the joints whose velocities sum to it (the first n are
            the joints; later ones are absolute rates of parallel runs, ``"compact"``).
    """

    n: int
    parameters: tuple[str, ...]
    subsystems: tuple[tuple[dict, ...], ...]
    raw_terms: tuple[int, ...]
    seconds: float
    angles: tuple[tuple[int, ...], ...]
    rates: tuple[tuple[int, ...], ...]


def _rotation(axis, c, s, one, zero, const):
    """Rot(axis, q), entries as ring elements: by sign pattern for a coordinate axis,
    else Rodrigues' I + s K + (1 - c) K^2 with K = [axis]x in exact rationals."""
    x, y, z = (round(a) for a in axis)
    if sorted(abs(v) for v in (x, y, z)) != [0, 0, 1] or any(abs(a - round(a)) > 0 for a in axis):
        kx, ky, kz = const(axis)
        k = [[zero, -kz, ky], [kz, zero, -kx], [-ky, kx, zero]]
        k2 = [[sum((k[r][m] * k[m][col] for m in range(3)), zero) for col in range(3)] for r in range(3)]
        return [[(one if r == col else zero) + s * k[r][col] + (one - c) * k2[r][col] for col in range(3)]
                for r in range(3)]  # fmt: skip
    if x:
        return [[one, zero, zero], [zero, c, -x * s], [zero, x * s, c]]
    if y:
        return [[c, zero, y * s], [zero, one, zero], [-y * s, zero, c]]
    return [[c, -z * s, zero], [z * s, c, zero], [zero, zero, one]]


_MERGES = ("compact", "kind", "all", "none")
_ELIMINATE = ("sin", "cos")


def form_options(merge: str, angle_sums: bool | None, eliminate: str | None) -> tuple[str, bool, str]:
    """Validate the form options and fill in the defaults that depend on ``merge``."""
    if merge not in _MERGES:
        raise ValueError(f"merge must be one of {_MERGES}, got {merge!r}")
    if eliminate is not None and eliminate not in _ELIMINATE:
        raise ValueError(f"eliminate must be one of {_ELIMINATE} or None, got {eliminate!r}")
    if angle_sums is not None and not isinstance(angle_sums, bool):
        raise ValueError(f"angle_sums must be True, False or None, got {angle_sums!r}")
    compact = merge == "compact"
    return (
        merge,
        compact if angle_sums is None else angle_sums,
        ("cos" if compact else "sin") if eliminate is None else eliminate,
    )


def _angle_groups(desc: Description, angle_sums: bool) -> tuple[tuple[int, ...], ...]:
    """Joints summed into each trig atom's angle: (i,) alone, or a run of parallel axes
    (the same axis, no fixed rotation between them: their rotations commute)."""
    groups = []
    for i in range(desc.dof):
        same = i > 0 and desc.rotations[i] is None and tuple(desc.axes[i]) == tuple(desc.axes[i - 1])
        groups.append((*groups[-1], i) if angle_sums and same else (i,))
    return tuple(groups)


def derive(
    chain,
    gravity: float | None = None,
    structural: bool | None = None,
    merge: str = "compact",
    angle_sums: bool | None = None,
    eliminate: str | None = None,
) -> Derivation:
    """The symbolic Newton-Euler derivation for ``chain`` (see the module docstring).

    Args:
        chain: The arm: a :class:`felnn.plant.chain.Chain`, or any arm's
            :class:`felnn.kinematics.Kinematics` (general joint origins, fixed frame
            rotations and unit axes; an :class:`~felnn.plant.arm.ArmModel` or a plant is
            read through its kinematics). Frame and axis entries within :data:`SNAP` of
            0 or +-1 are taken as exact.
        gravity: Gravitational acceleration along -z (m/s^2); default the Kinematics'
            own, or 9.81.
        structural: Treat parameters that are exactly zero in ``chain`` as zero
            (default: True for a Chain; a Kinematics knows no inertia, so False).
        merge: Which terms become one subsystem.

            - ``"compact"``: only what a trig or rate identity makes one term,
              C_i C_j + S_i S_j = cos(phi_i - phi_j), S_i C_j - C_i S_j =
              sin(phi_i - phi_j), and (qd_2 + qd_3)^2 from its three monomials; every
              other monomial is its own subsystem. This is the form of Table 1 and of
              the paper's REDUCE output; on the 3-DOF PUMA it gives Table 1's 43
              functions exactly.
            - ``"kind"``: every set of terms with proportional weights within one kind
              (the smallest basis that keeps the paper's taxonomy).
            - ``"all"``: proportional terms across kinds too (the smallest basis).
            - ``"none"``: every distinct monomial (the largest).
        angle_sums: Write the trig atoms of a run of parallel joints in absolute
            angles, cos(q2 + q3) instead of cos q3 (Table 1's C23). The relative rotation
            of joint i is then cos q_i = C_i C_(i-1) + S_i S_(i-1). The atoms stay
            independent (q -> absolute angles is invertible), so the reduction stays
            canonical and the derivation exact. Default: True for ``"compact"``.
        eliminate: Which square the reduction removes: ``"sin"`` (s^2 = 1 - c^2) or
            ``"cos"`` (c^2 = 1 - s^2, Table 1's S2^2 and S2 C2). Default: ``"cos"`` for
            ``"compact"``, ``"sin"`` otherwise. It changes the monomials, not the span
            of the merged bases.
    """
    merge, angle_sums, eliminate = form_options(merge, angle_sums, eliminate)
    from sympy import QQ
    from sympy.polys.rings import ring

    t0 = time.perf_counter()
    desc = chain if isinstance(chain, Description) else describe(chain, gravity, structural)
    n = desc.dof
    angles = _angle_groups(desc, angle_sums)
    params = []
    for i in range(n):
        for name in LINK_PARAMETERS:
            if desc.zeros is not None and name != "m" and name in desc.zeros[i]:
                continue
            params.append(f"{name}{i + 1}")
    params += [f"{name}{i + 1}" for i in range(n) for name in MOTOR_PARAMETERS]
    atoms = [f"{k}{i + 1}" for k in ("c", "s", "d", "a", "g") for i in range(n)]
    R, *gens = ring(",".join(atoms + params), QQ)
    c, s, d, a, sg = (gens[k * n : (k + 1) * n] for k in range(5))
    pg = dict(zip(params, gens[5 * n :], strict=True))
    zero, one = R.zero, R.one
    n_atoms = 5 * n
    squared, other = (range(n), range(n, 2 * n)) if eliminate == "cos" else (range(n, 2 * n), range(n))
    pairs = list(zip(squared, other, strict=True))

    def reduce(p):
        if not any(m[k] >= 2 for m in p for k in squared):
            return p
        out = {}
        stack = list(p.items())
        while stack:
            m, cf = stack.pop()
            for k, o in pairs:
                if m[k] >= 2:
                    m1 = list(m)
                    m1[k] -= 2
                    stack.append((tuple(m1), cf))
                    m1[o] += 2
                    stack.append((tuple(m1), -cf))
                    break
            else:
                out[m] = out.get(m, QQ.zero) + cf
        return R({m: v for m, v in out.items() if v})

    def mv(M, v):
        return [reduce(sum((M[r][k] * v[k] for k in range(3)), zero)) for r in range(3)]

    def mtv(M, v):
        return [reduce(sum((M[k][r] * v[k] for k in range(3)), zero)) for r in range(3)]

    def cross(u, v):
        return [
            reduce(u[1] * v[2] - u[2] * v[1]),
            reduce(u[2] * v[0] - u[0] * v[2]),
            reduce(u[0] * v[1] - u[1] * v[0]),
        ]

    def add(*vs):
        return [sum((v[k] for v in vs), zero) for k in range(3)]

    def scale(x, v):
        return [reduce(x * vk) for vk in v]

    def const(v):
        return [R(QQ(_rational(x).numerator, _rational(x).denominator)) for x in v]

    def par(name, i):
        return pg.get(f"{name}{i + 1}", zero)

    rots = []
    for i in range(n):
        if len(angles[i]) > 1:  # relative angle from the two absolute ones
            cr, sr = reduce(c[i] * c[i - 1] + s[i] * s[i - 1]), reduce(s[i] * c[i - 1] - c[i] * s[i - 1])
        else:
            cr, sr = c[i], s[i]
        rot = _rotation(desc.axes[i], cr, sr, one, zero, const)
        if desc.rotations[i] is not None:  # the fixed frame rotation, then the joint's
            r0 = [const(row) for row in desc.rotations[i]]
            rot = [[reduce(sum((r0[r][m] * rot[m][col] for m in range(3)), zero)) for col in range(3)]
                   for r in range(3)]  # fmt: skip
        rots.append(rot)
    axes = [const(desc.axes[i]) for i in range(n)]
    origins = [const(desc.origins[i]) for i in range(n)]
    g = _rational(desc.gravity)
    w, dw, dv = [zero] * 3, [zero] * 3, [zero, zero, R(QQ(g.numerator, g.denominator))]
    frames = []
    for i in range(n):
        p = origins[i]
        lin = add(dv, cross(dw, p), cross(w, cross(w, p)))
        dv_i = mtv(rots[i], lin)
        w_prev = mtv(rots[i], w)
        zq = scale(d[i], axes[i])
        w_i = add(w_prev, zq)
        dw_i = add(mtv(rots[i], dw), cross(w_prev, zq), scale(a[i], axes[i]))
        frames.append((w_i, dw_i, dv_i))
        w, dw, dv = w_i, dw_i, dv_i

    torques = [None] * n
    f_next, n_next = [zero] * 3, [zero] * 3
    for i in reversed(range(n)):
        w_i, dw_i, dv_i = frames[i]
        h = [par("hx", i), par("hy", i), par("hz", i)]
        J = [
            [par("Ixx", i), par("Ixy", i), par("Ixz", i)],
            [par("Ixy", i), par("Iyy", i), par("Iyz", i)],
            [par("Ixz", i), par("Iyz", i), par("Izz", i)],
        ]
        m = par("m", i)
        F = add(scale(m, dv_i), cross(dw_i, h), cross(w_i, cross(w_i, h)))
        Jw = [sum((J[r][k] * w_i[k] for k in range(3)), zero) for r in range(3)]
        Jdw = [sum((J[r][k] * dw_i[k] for k in range(3)), zero) for r in range(3)]
        N = add(Jdw, cross(w_i, Jw), cross(h, dv_i))
        if i + 1 < n:
            f_child = mv(rots[i + 1], f_next)
            n_child = mv(rots[i + 1], n_next)
            f_i = add(F, f_child)
            n_i = add(N, n_child, cross(origins[i + 1], f_child))
        else:
            f_i, n_i = F, N
        tau = sum((axes[i][k] * n_i[k] for k in range(3)), zero)
        tau += par("A", i) * a[i] + par("B", i) * d[i] + par("Fc", i) * sg[i]
        torques[i] = reduce(tau)
        f_next, n_next = f_i, n_i

    # Every monomial is written over the layout [cos T][sin T][rates R][qdd n][sig n]:
    # T trig angles (the atoms' angles, then relative angles that "compact" may use),
    # R rates (each joint's, then the absolute rates of parallel runs).
    runs = _parallel_pairs(angles)
    trig = list(angles) + sorted({rel for *_, rel in runs} - set(angles))
    rates = [(i,) for i in range(n)] + sorted({a for a in angles if len(a) > 1})
    T, Rn = len(trig), len(rates)
    widen = [*range(n), *range(T, T + n), *range(2 * T, 2 * T + n), *range(2 * T + Rn, 2 * T + Rn + 2 * n)]
    width = 2 * T + Rn + 2 * n

    subsystems, raw = [], []
    for i in range(n):
        forms: dict[tuple, dict[str, Fraction]] = {}
        for mono, cf in torques[i].items():
            state, which = mono[:n_atoms], mono[n_atoms:]
            (k,) = [j for j, e in enumerate(which) if e]  # linear in the parameters
            frac = Fraction(int(cf.numerator), int(cf.denominator))
            forms.setdefault(state, {})[params[k]] = frac
        raw.append(len(forms))
        terms = {}
        for state, form in sorted(forms.items()):
            form = {k: v for k, v in form.items() if v}
            if form:
                wide = [0] * width
                for a, e in zip(widen, state, strict=True):
                    wide[a] = e
                terms[tuple(wide)] = (_kind(state, n), form)
        if merge == "compact":
            terms = _compact(terms, runs, trig, rates, n)
        groups: dict[tuple, dict] = {}
        for state, (kind, form) in sorted(terms.items()):
            lead = min(form)
            # A compact subsystem is one monomial, signed so its weight leads with +.
            ratio = form[lead] if merge != "compact" else Fraction(1 if form[lead] > 0 else -1)
            normalized = tuple(sorted((k, v / ratio) for k, v in form.items()))
            key = {"kind": (kind, normalized), "all": normalized, "none": state, "compact": state}[merge]
            grp = groups.setdefault(key, {"kind": kind, "terms": [], "weight": {k: v / ratio for k, v in form.items()}})
            if grp["kind"] != kind:
                grp["kind"] = "mixed"
            grp["terms"].append((list(state), ratio))
        ordered = sorted(groups.values(), key=lambda g: (KINDS.index(g["kind"]), g["terms"][0][0]))
        subsystems.append(
            tuple(
                {
                    "kind": g["kind"],
                    "terms": [(e, str(r)) for e, r in g["terms"]],
                    "weight": {k: str(v) for k, v in sorted(g["weight"].items())},
                }
                for g in ordered
            )
        )
    # Drop the relative angles and run rates that no subsystem uses.
    used = [any(e[a] for subs in subsystems for sub in subs for e, _ in sub["terms"]) for a in range(width)]
    keep_trig = [t for t in range(T) if t < n or used[t] or used[T + t]]
    keep_rate = [r for r in range(Rn) if r < n or used[2 * T + r]]
    columns = keep_trig + [T + t for t in keep_trig] + [2 * T + r for r in keep_rate] + list(range(2 * T + Rn, width))
    subsystems = tuple(
        tuple({**sub, "terms": [([e[a] for a in columns], r) for e, r in sub["terms"]]} for sub in subs)
        for subs in subsystems
    )
    return Derivation(
        n, tuple(params), subsystems, tuple(raw), time.perf_counter() - t0,
        tuple(trig[t] for t in keep_trig), tuple(rates[r] for r in keep_rate),
    )  # fmt: skip


def _parallel_pairs(angles) -> list[tuple[int, int, tuple[int, ...]]]:
    """(i, j, rel) for trig atoms i, j of one run of parallel joints, the angle of j a
    prefix of the angle of i: phi_i - phi_j is the sum of the joint angles ``rel``."""
    return [
        (i, j, angles[i][len(angles[j]) :])
        for i in range(len(angles))
        for j in range(i)
        if len(angles[i]) > len(angles[j]) and angles[i][: len(angles[j])] == angles[j]
    ]


def _compact(terms: dict, runs, trig, rates, n: int) -> dict:
    """Merge only what a trig or rate identity makes one term, as REDUCE's output and
    Table 1 do: C_i C_j + S_i S_j = cos(phi_i - phi_j), S_i C_j - C_i S_j =
    sin(phi_i - phi_j) (equal forms), and sum over the joints x, y of one run of
    m_xy qd_x qd_y = (qd of the run)^2 (forms in the ratios 1 : 2 : 1)."""
    T, Rn = len(trig), len(rates)
    out: dict[tuple, tuple[str, dict]] = {}
    used: set[tuple] = set()

    def shifted(e, minus, plus):
        e = list(e)
        for a in minus:
            e[a] -= 1
        for a in plus:
            e[a] += 1
        return tuple(e)

    def add(e, kind, form):
        old = out.get(e, (kind, {}))[1]
        total = {k: old.get(k, 0) + form.get(k, 0) for k in {*old, *form}}
        out[e] = (kind, {k: v for k, v in total.items() if v})

    for e, (kind, form) in sorted(terms.items()):
        if e in used:
            continue
        for i, j, rel in runs:
            r = trig.index(rel)
            ci, cj, si, sj = i, j, T + i, T + j
            negated = {k: -v for k, v in form.items()}
            candidates = (
                ((ci, cj), (si, sj), form, r),  # C_i C_j + S_i S_j
                ((si, cj), (ci, sj), negated, T + r),  # S_i C_j - C_i S_j
            )
            for (a, b), (pa, pb), partner_form, atom in candidates:
                if e[a] and e[b]:
                    p = shifted(e, (a, b), (pa, pb))
                    if p in terms and p not in used and terms[p][1] == partner_form:
                        used.update((e, p))
                        add(shifted(e, (a, b), (atom,)), kind, form)
                        break
            if e in used:
                break
    rest = {e: v for e, v in terms.items() if e not in used}
    done: set[tuple] = set()
    for g in sorted(range(n, Rn), key=lambda r: -len(rates[r])):  # longest runs first
        joints = rates[g]
        dx = [2 * T + x for x in joints]
        for e in sorted(rest):
            if e in done or sum(e[2 * T : 2 * T + n]) != 2 or sum(e[a] for a in dx) != 2:
                continue
            base = list(e)
            for a in dx:
                base[a] = 0
            square = {}
            for u, x in enumerate(dx):
                for y in dx[u:]:
                    square[shifted(base, (), (x, y))] = Fraction(1 if x == y else 2)
            first = next(iter(square))
            if not all(m in rest and m not in done for m in square):
                continue
            f0 = {k: v / square[first] for k, v in rest[first][1].items()}
            if all(rest[m][1] == {k: v * mult for k, v in f0.items()} for m, mult in square.items()):
                done.update(square)
                add(shifted(base, (), (2 * T + g, 2 * T + g)), "centripetal", f0)
    for e, (kind, form) in rest.items():
        if e not in done:
            add(e, kind, form)
    return {e: v for e, v in out.items() if v[1]}


def _kind(state: tuple, n: int) -> str:
    d = state[2 * n : 3 * n]
    a = state[3 * n : 4 * n]
    sg = state[4 * n : 5 * n]
    if any(sg) or (sum(d) == 1 and not any(state[: 2 * n]) and not any(a)):
        return "friction"
    if any(a):
        return "inertia"
    if sum(d) == 2:
        return "centripetal" if max(d) == 2 else "coriolis"
    return "gravity"


# ------------------------------------------------------------------ generated code
