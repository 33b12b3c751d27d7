"""Validated configuration: robot configs (YAML) and the one helper that loads them.

Every YAML file goes through :func:`read_yaml` (UTF-8, bounded size, a safe loader, no
duplicate keys or alias bombs) and, for configs, :func:`load_yaml_model`: a pydantic model
with ``extra="forbid"``, validated strictly (no coercion), whose first problem becomes a
one-line :class:`~kinlearn.errors.ConfigError` naming the file and the field.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from kinlearn.errors import ConfigError
from kinlearn.hal.description import RobotDescription
from kinlearn.hal.feasible_set import TendonSectionsConfig

M = TypeVar("M", bound=BaseModel)


class StrictModel(BaseModel):
    """Base for config models: unknown fields are errors, NaN/inf are rejected."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class LimitsConfig(StrictModel):
    """Per-control limits. Position limits as ``lower``/``upper``; the rest are magnitudes."""

    lower: list[float]
    upper: list[float]
    velocity: list[float]
    acceleration: list[float]
    jerk: list[float]

    @model_validator(mode="after")
    def _consistent(self) -> LimitsConfig:
        n = len(self.lower)
        for key in ("upper", "velocity", "acceleration", "jerk"):
            if len(getattr(self, key)) != n:
                raise ValueError(f"{key} has {len(getattr(self, key))} values, lower has {n}")
        for i, (lo, hi) in enumerate(zip(self.lower, self.upper, strict=True)):
            if lo >= hi:
                raise ValueError(f"lower[{i}] = {lo} is not below upper[{i}] = {hi}")
        for key in ("velocity", "acceleration", "jerk"):
            for i, v in enumerate(getattr(self, key)):
                if v <= 0:
                    raise ValueError(f"{key}[{i}] = {v} must be positive")
        return self


class NoiseConfig(StrictModel):
    """Measurement noise a simulated backend adds to what it reports (seeded)."""

    theta_sigma: float = Field(0.0, ge=0)
    position_sigma: float = Field(0.0, ge=0, description="tip position noise, m")
    orientation_sigma: float = Field(0.0, ge=0, description="tip rotation noise, rad")
    drop_rate: float = Field(0.0, ge=0, le=0.5, description="fraction of samples dropped")
    seed: int = 0


class ExcitationDefaults(StrictModel):
    motions: int = Field(30, ge=1)
    samples_per_motion: int = Field(443, ge=8)


class QuasiStaticConfig(StrictModel):
    """A robot whose kinematics are its *settled* shapes (a continuum robot with dynamics).

    ``kinlearn collect`` then holds every sample's command for a settle wait (``--settle``,
    at least ``settle_time``) before the sample is taken, measures the tip speed over the
    hold's last half and labels only samples slower than ``tip_speed``. Robot time is
    ``samples × (sample_period + settle)``.
    """

    settle_time: float = Field(
        gt=0, le=60, description="s the command is held before the tip is settled (measured)"
    )
    tip_speed: float = Field(gt=0, description="m/s: a sample whose tip is faster is no label")


class PoseSensorConfig(StrictModel):
    backend: str
    options: dict[str, Any] = Field(default_factory=dict)


class ModelHints(StrictModel):
    """Training settings a robot's description suggests for the chain model.

    Applied over the preset by ``kinlearn fit`` (``--set`` still wins): only the shape of
    the chain (:mod:`kinlearn.model.chain.net`), which follows from the robot's kinematics, e.g.
    ``chain_order: [psi1, rho1, psi1, …]`` for constant-curvature segments
    ``Rz(ψ) A(ρ) Rz(−ψ)`` (the control of each core, in product order; a control may
    drive several cores).
    """

    chain_harmonics: int | None = Field(None, ge=1, le=8)
    chain_rank: int | None = Field(None, ge=1, le=128)
    chain_columns: int | None = Field(None, ge=1, le=64)
    chain_order: list[str] | None = Field(None, min_length=1, max_length=256)

    def settings(self) -> dict[str, object]:
        out = {k: v for k, v in self.model_dump().items() if v is not None}
        if "chain_order" in out:
            out["chain_order"] = tuple(out["chain_order"])
        return out


def chain_order_problem(order, controls) -> str | None:
    """What is wrong with a chain order (the control of each core) for ``controls``, or
    ``None``: every name must be a control and every control must appear at least once."""
    unknown = sorted(set(order) - set(controls))
    missing = [c for c in controls if c not in order]
    parts = []
    if unknown:
        parts.append(f"names unknown controls {', '.join(unknown)}")
    if missing:
        parts.append(f"misses {', '.join(missing)} (each control at least once)")
    return "; ".join(parts) or None


class RobotConfig(StrictModel):
    """A robot config file (``robots/<name>/robot.yaml`` or a user's file)."""

    name: str = Field(min_length=1)
    backend: str
    controls: list[str] = Field(min_length=1)
    units: str | list[str] = "rad"
    revolute: bool | list[bool] = True
    limits: LimitsConfig
    home: list[float]
    control_period: float = Field(gt=0, description="s between commands the robot takes")
    sample_period: float = Field(0.1, gt=0, description="s between dataset samples")
    noise: NoiseConfig = NoiseConfig()
    excitation: ExcitationDefaults = ExcitationDefaults()
    backend_options: dict[str, Any] = Field(default_factory=dict)
    pose_sensor: PoseSensorConfig | None = None
    collision_model: str | None = Field(
        None, description="MJCF (relative to this file) used to keep excitation free of contacts"
    )
    workspace_box: list[list[float]] | None = Field(
        None, description="[[xmin, ymin, zmin], [xmax, ymax, zmax]] box for the tip, m"
    )
    summary: str = ""
    model_hints: ModelHints = ModelHints()
    quasi_static: QuasiStaticConfig | None = Field(
        None, description="samples are settled shapes: collect waits at each (see the model)"
    )
    feasible_set: TendonSectionsConfig | None = Field(
        None, description="the commands' feasible set beyond the box (kinlearn.hal.feasible_set)"
    )

    # set by the loader, not by the file
    source: Path | None = Field(default=None, exclude=True)

    @field_validator("controls")
    @classmethod
    def _unique(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError("control names must be unique")
        return v

    @model_validator(mode="after")
    def _shapes(self) -> RobotConfig:
        n = len(self.controls)
        if len(self.limits.lower) != n:
            raise ValueError(f"limits have {len(self.limits.lower)} entries, controls has {n}")
        if len(self.home) != n:
            raise ValueError(f"home has {len(self.home)} values, controls has {n}")
        for key in ("units", "revolute"):
            value = getattr(self, key)
            if isinstance(value, list) and len(value) != n:
                raise ValueError(f"{key} has {len(value)} entries, controls has {n}")
        order = self.model_hints.chain_order
        problem = None if order is None else chain_order_problem(order, self.controls)
        if problem:
            raise ValueError(f"model_hints.chain_order {problem}")
        lo, hi = np.array(self.limits.lower), np.array(self.limits.upper)
        home = np.array(self.home)
        if np.any(home < lo) or np.any(home > hi):
            raise ValueError("home is outside the position limits")
        if self.feasible_set is not None:
            named = [c for s in self.feasible_set.sections for c in s.controls]
            unknown = sorted(set(named) - set(self.controls))
            if unknown or len(set(named)) != len(named):
                raise ValueError(
                    "feasible_set.sections: every control at most once, and only controls"
                    + (f" (unknown: {', '.join(unknown)})" if unknown else "")
                )
            problem = self.feasible_set.feasible_set(self.controls).first_violation(home)
            if problem:
                raise ValueError(f"home is outside the feasible set ({problem})")
        if self.sample_period + 1e-12 < self.control_period:
            raise ValueError("sample_period is shorter than control_period")
        ratio = self.sample_period / self.control_period
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError("sample_period must be a whole multiple of control_period")
        return self

    def robot_description(self) -> RobotDescription:
        n = len(self.controls)
        units = self.units if isinstance(self.units, list) else [self.units] * n
        revolute = self.revolute if isinstance(self.revolute, list) else [self.revolute] * n
        return RobotDescription(
            name=self.name,
            control_names=tuple(self.controls),
            units=tuple(units),
            lower=np.array(self.limits.lower),
            upper=np.array(self.limits.upper),
            velocity=np.array(self.limits.velocity),
            acceleration=np.array(self.limits.acceleration),
            jerk=np.array(self.limits.jerk),
            home=np.array(self.home),
            control_period=self.control_period,
            revolute=tuple(revolute),
            feasible=None
            if self.feasible_set is None
            else self.feasible_set.feasible_set(list(self.controls)),
        )

    def resolve(self, relative: str | Path) -> Path:
        """A path given in this config, resolved against the config file's folder."""
        p = Path(relative)
        if p.is_absolute() or self.source is None:
            return p
        return self.source.parent / p

    def to_dict(self) -> dict:
        return self.model_dump(mode="json", exclude={"source"})


def format_validation_error(err: ValidationError) -> tuple[str, str]:
    """First error of a pydantic ``ValidationError`` as ``(field, message)``."""
    first = err.errors()[0]
    field = ".".join(str(p) for p in first.get("loc", ()) if p != "__root__")
    msg = first.get("msg", "invalid")
    if first.get("type") == "extra_forbidden":
        msg = "unknown field"
    elif first.get("type") == "missing":
        msg = "required field is missing"
    msg = msg.removeprefix("Value error, ")
    inp = first.get("input")
    if isinstance(inp, float) and not math.isfinite(inp):
        msg = f"{msg} (got {inp})"
    return field, msg


def validate_model(
    model: type[M],
    data: Any,
    *,
    file: str | Path | None,
    prefix: str = "",
    strict: bool | None = None,
) -> M:
    """``model.model_validate(data)`` with the first problem as a one-line ``ConfigError``.

    ``strict=True``: no coercion (a number written as a string is an error, not converted).
    """
    try:
        return model.model_validate(data, strict=strict)
    except ValidationError as err:
        field, msg = format_validation_error(err)
        field = ".".join(p for p in (prefix, field) if p)
        raise ConfigError(msg, file=file, field=field or None) from None


#: the largest YAML file read (robot configs, calibrations; path files: see execute.tasks)
MAX_YAML_BYTES = 1 << 20
#: nodes a YAML document may expand to through its aliases (a "billion laughs" file
#: is a few hundred bytes)
MAX_YAML_NODES = 1_000_000


class _Loader(yaml.CSafeLoader if yaml.__with_libyaml__ else yaml.SafeLoader):
    """Safe loader (libyaml's parser when available) that reads ``1e-3`` as a number, as
    YAML 1.2 does (YAML 1.1's float needs a dot, so PyYAML reads ``1e-3`` as a string)."""


_Loader.yaml_implicit_resolvers = {k: list(v) for k, v in _Loader.yaml_implicit_resolvers.items()}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def _line(node) -> str:
    return f"line {node.start_mark.line + 1}"


def _check_nodes(root, path: Path) -> None:
    """Refuse duplicate mapping keys and documents whose aliases expand beyond
    :data:`MAX_YAML_NODES` (or refer to themselves)."""
    size: dict[int, int] = {}
    stack = [(root, False)]
    open_ids: set[int] = set()
    while stack:
        node, done = stack.pop()
        key = id(node)
        if done:
            open_ids.discard(key)
            children = _children(node)
            size[key] = 1 + sum(size[id(c)] for c in children)
            if size[key] > MAX_YAML_NODES:
                raise ConfigError(
                    f"expands to more than {MAX_YAML_NODES} values through its aliases",
                    file=path,
                    field=_line(node),
                )
            continue
        if key in size:
            continue
        if key in open_ids:
            raise ConfigError("an alias refers to itself", file=path, field=_line(node))
        open_ids.add(key)
        if isinstance(node, yaml.MappingNode):
            seen: dict[object, int] = {}
            for k, _ in node.value:
                if isinstance(k, yaml.ScalarNode):
                    ident = (k.tag, k.value)
                    if ident in seen:
                        raise ConfigError(
                            f"duplicate key {k.value!r} (also on line {seen[ident]})",
                            file=path,
                            field=_line(k),
                        )
                    seen[ident] = k.start_mark.line + 1
        stack.append((node, True))
        stack.extend((c, False) for c in _children(node) if id(c) not in size)


def _children(node) -> list:
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    return []


def read_yaml(path: str | Path, *, max_bytes: int = MAX_YAML_BYTES, hint: str = "") -> Any:
    """A YAML file's content: UTF-8, at most ``max_bytes`` (``hint`` says what to do
    instead), no duplicate keys, no alias bombs; every problem a one-line ``ConfigError``."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = fh.read(max_bytes + 1)
    except FileNotFoundError:
        raise ConfigError("file not found", file=path) from None
    except IsADirectoryError:
        raise ConfigError("is a directory, expected a YAML file", file=path) from None
    except OSError as err:
        raise ConfigError(f"cannot read: {err.strerror}", file=path) from None
    if len(data) > max_bytes:
        raise ConfigError(f"file is larger than {max_bytes // 1024} KiB{hint}", file=path)
    data = data.removeprefix(b"\xef\xbb\xbf")  # a UTF-8 byte order mark
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data[: err.start].count(b"\n") + 1
        raise ConfigError(
            f"not UTF-8 text (byte 0x{data[err.start]:02x} cannot be decoded)",
            file=path,
            field=f"line {line}",
        ) from None
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_nodes(node, path)
        return loader.construct_document(node)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else None
        problem = getattr(err, "problem", None) or "invalid YAML"
        raise ConfigError(f"invalid YAML: {problem}", file=path, field=where) from None
    finally:
        loader.dispose()


def load_yaml_model(path: str | Path, model: type[M]) -> M:
    """A YAML file (:func:`read_yaml`) validated strictly: a number written as a string
    (``"0.5"``) or a boolean where a number belongs is an error, never converted."""
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError("expected a mapping at the top level", file=path)
    return validate_model(model, data, file=path, strict=True)
