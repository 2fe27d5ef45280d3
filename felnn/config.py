"""The experiment configuration: one dataclass, the paper's presets and Table 2.

Every field is validated when a config is made (:class:`InvalidConfigError` names the
field and its value), values given as text (the command line's ``--set``) are parsed
against the field's type by :meth:`ExperimentConfig.parse_value`, and
:meth:`ExperimentConfig.identity` is what a checkpoint must match to be resumed: paths
and output switches are not part of it, so a moved run folder still resumes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import typing
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

# The config is harness-side: it may know the plant's limits (the learner may not).
from felnn.control import MAX_GAIN
from felnn.plant.puma import PAPER_PAYLOAD
from felnn.plant.voltage_arm import MAX_PAYLOAD, physics_substeps
from felnn.trajectory import PATTERN_PERIOD as ARM_PATTERN_PERIOD

__all__ = [
    "CONFIG_RULES",
    "IDENTITY_EXCLUDED",
    "MAX_PAYLOAD",
    "PRESETS",
    "RULE_OPTIONS",
    "TABLE2_TAU",
    "TRAJECTORIES",
    "ConfigMismatchError",
    "ExperimentConfig",
    "InvalidConfigError",
    "check_run_name",
]

#: Table 2 of the paper: time constants (s) per subsystem, joints 1-3.
TABLE2_TAU = (
    (1000.0,) * 3 + (3000.0,) * 4 + (700.0,) * 4 + (1000.0,) + (2000.0,) * 3 + (700.0,) * 2,
    (1000.0,) * 12 + (700.0,) + (100.0,) * 3,
    (1000.0,) * 2 + (2000.0,) + (1000.0,) * 4 + (700.0,) + (500.0,) * 2,
)

#: Trajectory names a config can use (the functions live in :mod:`felnn.trajectory`).
TRAJECTORIES = ("training", "test", "exciting")

#: Learning rules a config can name: the FEL family (:data:`felnn.RULES`), plus Adam fed
#: with the same feedback-voltage gradient (a documented variant, not the paper's rule).
CONFIG_RULES = ("paper", "normalized", "nlms", "rls", "adam")

#: Each rule's own options and their defaults: the config field named after the rule
#: holds a mapping of them (``rls={"forgetting": 0.999}``; ``--set rls.forgetting=0.999``).
#: The paper's rule takes ``tau`` (and ``mlp_tau``) instead: Table 2 is its own field.
RULE_OPTIONS = {
    "normalized": {"tau": 3.0},
    "nlms": {"mu": 0.03, "eps": 1.0},
    "rls": {"forgetting": 0.9995, "delta": 0.03, "regularized": True},
    "adam": {"lr": 1e-3},
}

#: The flat spellings the options had before they were grouped by rule, still read
#: (with a warning) from saved configs, ``from_dict`` and ``--set``.
LEGACY_OPTION_NAMES = {
    "rule_tau": ("normalized", "tau"),
    "nlms_mu": ("nlms", "mu"),
    "nlms_eps": ("nlms", "eps"),
    "rls_forgetting": ("rls", "forgetting"),
    "rls_delta": ("rls", "delta"),
    "rls_regularized": ("rls", "regularized"),
    "adam_lr": ("adam", "lr"),
}

_MODELS = ("basis", "mlp")
_VELOCITY_SOURCES = ("difference", "true")

#: Duration (s) of each named pattern (:mod:`felnn.trajectory`; a test keeps them
#: equal): the control period must divide it.
PATTERN_PERIODS = {"training": 6.0, "test": 6.0, "exciting": 6.0}


#: Fields that do not change a run's numbers: where it is written and what is drawn.
IDENTITY_EXCLUDED = frozenset({"name", "logdir", "figures", "checkpoint_every"})

#: On an arm other than the PUMA: the time constant of the paper's rule where a preset
#: says Table 2 (s).
ARM_TAU = 1000.0

#: The paper's experiments (section 4).
PRESETS = {
    "exp1": {"name": "exp1", "kp": 60.0, "kd": 1.2, "tau": 1000.0},
    "exp2": {"name": "exp2", "kp": 60.0, "kd": 1.2, "tau": "table2"},
    "exp3": {"name": "exp3", "kp": 20.0, "kd": 0.4, "tau": "table2"},
    "exp4": {"name": "exp4", "kp": 60.0, "kd": 1.2, "tau": "table2", "payload_at": 150},
}


class InvalidConfigError(ValueError, TypeError):
    """A config field has a wrong value or type; the message names the field and value.

    It is both a ``ValueError`` and a ``TypeError``, so either ``except`` catches it.
    """


class ConfigMismatchError(ValueError):
    """A checkpoint was written by a config that differs in fields that define the run.

    Attributes:
        differences: Field name -> (value in the checkpoint, value now).
    """

    def __init__(self, path, differences: dict[str, tuple]) -> None:
        self.path = Path(path)
        self.differences = differences
        listed = "; ".join(f"{k}: {a!r} in the checkpoint, {b!r} now" for k, (a, b) in sorted(differences.items()))
        super().__init__(
            f"{self.path} was written by a different config ({listed}); "
            "start over with --no-resume (resume=False in Python), or use the same settings"
        )


def check_run_name(name) -> str:
    """A run name is one plain folder name: not empty, no path separators, not . or .."""
    if not isinstance(name, str):
        raise InvalidConfigError(f"name must be a string, got {name!r}")
    bad = [c for c in ("/", "\\", "\0") if c in name]
    if not name or name in (".", "..") or bad or name != name.strip() or len(name) > 200:
        raise InvalidConfigError(
            f"name must be a plain folder name (no '/', '\\', not '.' or '..', not empty), got {name!r}"
        )
    return name


def _number(name: str, value, *, low: float = 0.0, strict: bool = True, high: float | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InvalidConfigError(f"{name} must be a number, got {value!r}")
    ok = math.isfinite(value) and (value > low if strict else value >= low) and (high is None or value <= high)
    if not ok:
        if high is not None:
            rng = f"in {'(' if strict else '['}{low:g}, {high:g}]"
        else:
            rng = "positive" if strict else "non-negative"
        raise InvalidConfigError(f"{name} must be {rng}, got {value!r}")


def _integer(name: str, value, *, low: int = 0, high: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidConfigError(f"{name} must be an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        rng = f">= {low}" + (f" and <= {high}" if high is not None else "")
        raise InvalidConfigError(f"{name} must be an integer {rng}, got {value!r}")


def _choice(name: str, value, choices, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if not isinstance(value, str) or value not in choices:
        extra = " or None" if allow_none else ""
        raise InvalidConfigError(f"{name} must be one of {list(choices)}{extra}, got {value!r}")


def _boolean(name: str, value) -> None:
    if not isinstance(value, bool):
        raise InvalidConfigError(f"{name} must be true or false, got {value!r}")


@dataclass
class ExperimentConfig:
    """One run. Presets: :meth:`preset` ``("exp1" ... "exp4")``.

    Attributes:
        name: Run name, a plain folder name; outputs go to ``<logdir>/<name>``.
        robot: ``"puma"`` (the paper's arm, :class:`felnn.PumaPlant`), a named robot of
            :data:`felnn.plant.ROBOTS` (``"iiwa"``, ``"panda"``), or the path of a serial
            URDF (:class:`felnn.ArmPlant`). Other arms train on
            ``felnn.exciting_pattern(plant)`` and test on ``felnn.test_pattern(plant)``.
        kp: Proportional gain (V/rad), >= 0, or ``"auto"``: per joint from
            :meth:`felnn.PDController.for_plant`.
        kd: Derivative gain (V s/rad), >= 0, or ``"auto"``.
        tau: Learning time constant (s): a positive number, ``"table2"``, or per-joint
            lists of positive numbers.
        repetitions: Repetitions of the training pattern (300 = 30 minutes of the 6 s one).
        payload_at: Repetition before which the payload is attached (0 <= payload_at <
            repetitions), or None.
        payload_mass: Payload mass (kg), 0 to :data:`MAX_PAYLOAD`; 0.315 in the paper.
        model: ``"basis"`` or ``"mlp"``.
        mlp_hidden: Hidden width of the MLP (> 0).
        mlp_tau: Time constant for the MLP's parameters (s); tau applies to the basis.
        rule: Learning rule: ``"paper"`` (Eq. 2 with ``tau``), ``"normalized"`` (one
            common tau over RMS-normalized subsystems), ``"nlms"``, ``"rls"`` (both over
            normalized subsystems), or ``"adam"`` (Adam on the feedback-voltage
            gradient). The scales are the RMS sizes over the desired training trajectory.
        normalized: Options of the ``"normalized"`` rule: ``tau``, its common time
            constant (s). Every rule's options are a mapping, missing ones at their
            defaults (:data:`RULE_OPTIONS`).
        nlms: NLMS options: ``mu``, the step size per control period; ``eps``, the
            regularizer (units of ||f / s||^2, >= 0).
        rls: RLS options: ``forgetting``, per control period, in (0, 1]; ``delta``, the
            prior covariance (V^2 per scaled weight^2); ``regularized``, forget towards
            the prior (bounded covariance) or plainly.
        adam: Adam options: ``lr``, the learning rate.
        seed: Seed for torch and random (MLP initialization), 0 <= seed < 2^63.
        logdir: Root of the outputs.
        train: Training trajectory name (``"training"``, ``"exciting"`` or ``"test"``).
        test: Test trajectory name, evaluated before and after learning; None skips it.
        checkpoint_every: Repetitions between checkpoints (> 0).
        physics_dt: Physics step (s).
        control_dt: Control period (s), an integer multiple of ``physics_dt``.
        feedback_delay: Feedback delay in control periods (>= 0).
        velocity: PD velocity source: ``"difference"`` (of the measured angles, as in
            the paper) or ``"true"`` (the plant's measured joint velocity).
        figures: Write the PNG figures.
    """

    name: str = "exp1"
    robot: str = "puma"
    kp: float | str = 60.0
    kd: float | str = 1.2
    tau: float | str | list = 1000.0
    repetitions: int = 300
    payload_at: int | None = None
    payload_mass: float = PAPER_PAYLOAD
    model: str = "basis"
    mlp_hidden: int = 64
    mlp_tau: float = 10.0
    rule: str = "paper"
    normalized: dict = field(default_factory=lambda: dict(RULE_OPTIONS["normalized"]))
    nlms: dict = field(default_factory=lambda: dict(RULE_OPTIONS["nlms"]))
    rls: dict = field(default_factory=lambda: dict(RULE_OPTIONS["rls"]))
    adam: dict = field(default_factory=lambda: dict(RULE_OPTIONS["adam"]))
    seed: int = 0
    logdir: str = "runs"
    train: str = "training"
    test: str | None = "test"
    checkpoint_every: int = 50
    physics_dt: float = 1e-3
    control_dt: float = 1e-2
    feedback_delay: int = 0
    velocity: str = "difference"
    figures: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.logdir, os.PathLike):
            self.logdir = os.fspath(self.logdir)
        if isinstance(self.tau, tuple) and all(isinstance(row, (list, tuple)) for row in self.tau):
            self.tau = [list(row) for row in self.tau]
        check_run_name(self.name)
        if not isinstance(self.logdir, str) or not self.logdir or "\0" in self.logdir:
            raise InvalidConfigError(f"logdir must be a non-empty path, got {self.logdir!r}")
        self._check_robot()
        for name in ("kp", "kd"):
            if getattr(self, name) != "auto":
                _number(name, getattr(self, name), strict=False, high=MAX_GAIN)
        self._check_tau()
        _integer("repetitions", self.repetitions, low=1)
        if self.payload_at is not None:
            _integer("payload_at", self.payload_at, low=0)
            if self.payload_at >= self.repetitions:
                raise InvalidConfigError(
                    f"payload_at must be below repetitions={self.repetitions} (the payload would never be "
                    f"attached), got {self.payload_at!r}"
                )
        _number("payload_mass", self.payload_mass, strict=False, high=MAX_PAYLOAD)
        _choice("model", self.model, _MODELS)
        _integer("mlp_hidden", self.mlp_hidden, low=1, high=1_000_000)
        _number("mlp_tau", self.mlp_tau)
        self._check_rule_options()
        _choice("rule", self.rule, CONFIG_RULES)
        if self.rule in ("nlms", "rls", "normalized") and self.model != "basis":
            raise InvalidConfigError(
                f"rule {self.rule!r} needs the basis model (linear in its weights), got model={self.model!r}"
            )
        _integer("seed", self.seed, low=0, high=2**63 - 1)
        _choice("train", self.train, TRAJECTORIES)
        _choice("test", self.test, TRAJECTORIES, allow_none=True)
        _integer("checkpoint_every", self.checkpoint_every, low=1)
        _number("physics_dt", self.physics_dt)
        _number("control_dt", self.control_dt)
        try:
            physics_substeps(self.physics_dt, self.control_dt)
        except ValueError as e:
            raise InvalidConfigError(str(e)) from None
        periods = PATTERN_PERIODS if self.robot == "puma" else dict.fromkeys(TRAJECTORIES, ARM_PATTERN_PERIOD)
        for name in (self.train, self.test):
            period = periods.get(name)
            if period is not None and abs(round(period / self.control_dt) * self.control_dt - period) > 1e-6 * period:
                raise InvalidConfigError(
                    f"control_dt={self.control_dt!r} must divide the {period:g} s of the {name!r} pattern"
                )
        _integer("feedback_delay", self.feedback_delay, low=0, high=10_000)
        _choice("velocity", self.velocity, _VELOCITY_SOURCES)
        _boolean("figures", self.figures)

    def _check_rule_options(self) -> None:
        for rule, defaults in RULE_OPTIONS.items():
            given = getattr(self, rule)
            if not isinstance(given, dict):
                raise InvalidConfigError(f"{rule} must be a mapping of {sorted(defaults)}, got {given!r}")
            unknown = sorted(str(k) for k in set(given) - set(defaults))
            if unknown:
                raise InvalidConfigError(f"{rule} has no option(s) {unknown}; its options are {sorted(defaults)}")
            options = {**defaults, **given}
            setattr(self, rule, options)
        _number("normalized.tau", self.normalized["tau"])
        _number("nlms.mu", self.nlms["mu"])
        _number("nlms.eps", self.nlms["eps"], strict=False)
        _number("rls.forgetting", self.rls["forgetting"], high=1.0)
        _number("rls.delta", self.rls["delta"])
        _boolean("rls.regularized", self.rls["regularized"])
        _number("adam.lr", self.adam["lr"])

    def _check_robot(self) -> None:
        from felnn.plant import ROBOTS

        robot = self.robot
        if not isinstance(robot, str) or not robot:
            raise InvalidConfigError(f"robot must be 'puma', one of {sorted(ROBOTS)} or a URDF path, got {robot!r}")
        if robot != "puma" and robot not in ROBOTS and not Path(robot).is_file():
            raise InvalidConfigError(
                f"robot must be 'puma', one of {sorted(ROBOTS)} or the path of a URDF file, got {robot!r}"
            )
        if robot != "puma" and self.tau == "table2":
            raise InvalidConfigError(
                f"tau='table2' holds the PUMA's 43 time constants; give a number for robot={robot!r}"
            )

    def _check_tau(self) -> None:
        tau = self.tau
        if isinstance(tau, str):
            if tau != "table2":
                raise InvalidConfigError(f"tau must be a positive number, 'table2' or per-joint lists, got {tau!r}")
            return
        if isinstance(tau, (int, float)) and not isinstance(tau, bool):
            _number("tau", tau)
            return
        if not isinstance(tau, list) or not tau:
            raise InvalidConfigError(f"tau must be a positive number, 'table2' or per-joint lists, got {tau!r}")
        for j, row in enumerate(tau):
            if not isinstance(row, (list, tuple)) or not row:
                raise InvalidConfigError(f"tau for joint {j + 1} must be a non-empty list of numbers, got tau={tau!r}")
            for t in row:
                if isinstance(t, bool) or not isinstance(t, (int, float)) or not (math.isfinite(t) and t > 0):
                    raise InvalidConfigError(f"tau for joint {j + 1} must be positive numbers, got tau={tau!r}")
        if self.model == "basis" and self.robot == "puma" and [len(r) for r in tau] != [len(r) for r in TABLE2_TAU]:
            raise InvalidConfigError(
                f"tau has {[len(r) for r in tau]} entries per joint, the basis model has "
                f"{[len(r) for r in TABLE2_TAU]} (Table 1), got tau={tau!r}"
            )

    @classmethod
    def preset(cls, preset: str, /, **overrides) -> ExperimentConfig:
        """The paper's experiments (:data:`PRESETS`), with optional overrides
        (including ``name``, the run's output folder).

        The PUMA's gains and Table 2 do not fit another arm: with ``robot`` other than
        ``"puma"`` the preset's gains become ``"auto"`` and a ``"table2"`` tau becomes
        ``ARM_TAU`` seconds, unless given.
        """
        if preset not in PRESETS:
            raise InvalidConfigError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
        values = dict(PRESETS[preset])
        if overrides.get("robot", "puma") != "puma":
            values.update(kp="auto", kd="auto")
            if values.get("tau") == "table2":
                values["tau"] = ARM_TAU
        return cls.from_dict({**values, **overrides})

    @classmethod
    def from_dict(cls, values: dict) -> ExperimentConfig:
        """Build from a dict; an unknown key is an error naming it."""
        if not isinstance(values, dict):
            raise InvalidConfigError(f"a config is a dict of fields, got {type(values).__name__}")
        values = _grouped(values)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(str(k) for k in set(values) - known)
        if unknown:
            raise InvalidConfigError(f"unknown config key(s) {unknown}; known keys are {sorted(known)}")
        return cls(**values)

    @classmethod
    def parse_value(cls, key: str, text: str):
        """Parse ``text`` (as given to ``--set key=text``) against the type of field ``key``.

        Booleans take true/false (also yes/no, on/off, 1/0); optional fields take
        none/null; ``tau`` takes a number, ``table2`` or a JSON list of lists. A rule's
        option is ``rule.option`` (``rls.forgetting``), parsed by its default's type.
        """
        if key in LEGACY_OPTION_NAMES:
            key = _legacy_warning(key)
        if "." in key:
            return _parse_option(key, text)
        hints = typing.get_type_hints(cls)
        if key not in hints:
            raise InvalidConfigError(f"unknown config key {key!r}; known keys are {sorted(hints)}")
        kinds = set(typing.get_args(hints[key])) or {hints[key]}
        raw = text.strip()
        if type(None) in kinds and raw.lower() in ("none", "null"):
            return None
        if bool in kinds:
            return _parse_bool(key, text)
        if list in kinds and raw.startswith("["):
            try:
                return json.loads(raw)
            except json.JSONDecodeError:
                raise InvalidConfigError(f"{key} must be a JSON list, got {text!r}") from None
        if str in kinds and float in kinds and not re.fullmatch(r"[-+0-9.eE]+|inf|nan", raw, re.IGNORECASE):
            return text
        if int in kinds:
            if not re.fullmatch(r"[+-]?[0-9]+", raw):
                raise InvalidConfigError(f"{key} must be an integer, got {text!r}")
            return int(raw)
        if float in kinds:
            if _FLOAT.fullmatch(raw):
                return float(raw)
            if str not in kinds:
                raise InvalidConfigError(f"{key} must be a number, got {text!r}")
        return text

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def canonical_key(key: str) -> str:
        """A key as ``--set`` and :meth:`from_dict` read it: a flat option name of
        :data:`LEGACY_OPTION_NAMES` as ``rule.option``, any other key as it is."""
        return ".".join(LEGACY_OPTION_NAMES[key]) if key in LEGACY_OPTION_NAMES else key

    def hparams(self) -> dict[str, float | str | bool]:
        """The fields that define the run (:meth:`identity`), flattened to one scalar type
        each, for TensorBoard's HParams tab: options as ``rls.forgetting``, ``tau`` and
        ``payload_at`` as text (they are numbers in some runs and words in others), lists
        as JSON text."""
        out = {}
        for key, value in self.identity().items():
            if isinstance(value, dict):
                out.update({f"{key}.{k}": v for k, v in value.items()})
            elif key in ("tau", "payload_at", "kp", "kd", "test") or isinstance(value, (list, tuple)):
                out[key] = json.dumps(value) if not isinstance(value, str) else value
            else:
                out[key] = value
        return out

    def identity(self) -> dict:
        """The fields that define the run's numbers (all but :data:`IDENTITY_EXCLUDED`)."""
        return {k: v for k, v in self.to_dict().items() if k not in IDENTITY_EXCLUDED}

    def differences(self, other: dict) -> dict[str, tuple]:
        """Fields of :meth:`identity` whose value in ``other`` (a saved config) differs:
        name -> (other's value, this value). A saved config with the flat option names
        is compared by what they mean."""
        mine = self.identity()
        other = _grouped(dict(other), warn=False)
        for rule, defaults in RULE_OPTIONS.items():
            if isinstance(other.get(rule, {}), dict):
                other[rule] = {**defaults, **other.get(rule, {})}
        other = {k: v for k, v in other.items() if k not in IDENTITY_EXCLUDED}
        return {k: (other.get(k), mine.get(k)) for k in sorted(set(mine) | set(other)) if other.get(k) != mine.get(k)}

    @property
    def out_dir(self) -> Path:
        return Path(self.logdir) / self.name

    def tau_for(self, model):
        """The optimizer's tau argument for ``model``: a float, or one tensor per weight vector."""
        import torch

        from felnn.models import BasisInverseDynamics

        if not isinstance(model, BasisInverseDynamics):
            return float(self.mlp_tau)
        if isinstance(self.tau, (int, float)):
            return float(self.tau)
        rows = TABLE2_TAU if self.tau == "table2" else self.tau
        if [len(r) for r in rows] != list(model.sizes):
            raise InvalidConfigError(
                f"tau has {[len(r) for r in rows]} entries per joint, the model has {list(model.sizes)}"
            )
        return [torch.tensor([float(t) for t in r], dtype=torch.float64) for r in rows]


def _legacy_warning(key: str) -> str:
    rule, option = LEGACY_OPTION_NAMES[key]
    # A FutureWarning, not a DeprecationWarning: Python shows it by default, from the
    # command line too.
    warnings.warn(f"config key {key!r} is now {rule}.{option} (a mapping per rule); {key!r} still works",
                  FutureWarning, stacklevel=2)  # fmt: skip
    return f"{rule}.{option}"


def _grouped(values: dict, warn: bool = True) -> dict:
    """``values`` with the flat option names (:data:`LEGACY_OPTION_NAMES`) and dotted ones
    (``rls.forgetting``) moved into their rule's mapping."""
    out = {k: v for k, v in values.items() if k not in LEGACY_OPTION_NAMES and "." not in str(k)}
    for key, value in values.items():
        if key in LEGACY_OPTION_NAMES:
            dotted = _legacy_warning(key) if warn else ".".join(LEGACY_OPTION_NAMES[key])
        elif "." in str(key):
            dotted = key
        else:
            continue
        rule, _, option = dotted.partition(".")
        if rule not in RULE_OPTIONS:
            raise InvalidConfigError(f"unknown config key {key!r}: {rule!r} is not a rule with options "
                                     f"({sorted(RULE_OPTIONS)})")  # fmt: skip
        base = out.get(rule, {})
        if not isinstance(base, dict):
            raise InvalidConfigError(f"{rule} must be a mapping of {sorted(RULE_OPTIONS[rule])}, got {base!r}")
        out[rule] = {**base, option: value}
    return out


def _parse_option(key: str, text: str):
    """``--set rule.option=text``: parsed by the type of the option's default."""
    rule, _, option = key.partition(".")
    if rule not in RULE_OPTIONS:
        raise InvalidConfigError(f"unknown config key {key!r}: {rule!r} is not a rule with options "
                                 f"({sorted(RULE_OPTIONS)})")  # fmt: skip
    if option not in RULE_OPTIONS[rule]:
        raise InvalidConfigError(f"{rule} has no option {option!r}; its options are {sorted(RULE_OPTIONS[rule])}")
    if isinstance(RULE_OPTIONS[rule][option], bool):
        return _parse_bool(key, text)
    if _FLOAT.fullmatch(text.strip()):
        return float(text.strip())
    raise InvalidConfigError(f"{key} must be a number, got {text!r}")


_FLOAT = re.compile(r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?|[+-]?(inf|nan)", re.IGNORECASE)
_BOOL_WORDS = {"true": True, "yes": True, "on": True, "1": True, "false": False, "no": False, "off": False, "0": False}


def _parse_bool(key: str, text: str) -> bool:
    """true/false, yes/no, on/off or 1/0, in any case."""
    word = text.strip().lower()
    if word not in _BOOL_WORDS:
        raise InvalidConfigError(f"{key} must be true or false, got {text!r}")
    return _BOOL_WORDS[word]
