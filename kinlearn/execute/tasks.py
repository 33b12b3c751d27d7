"""``path.yaml``: the desired task for ``kinlearn execute``, validated with pydantic.

A path file names the robot it was written for, which pose components are
controlled, and either a **path** (tracked over time) or a **regulation** task
(target poses reached one by one from home). Poses are ``[x, y, z, roll, pitch,
yaw]`` (m, rad; RPY in the ZYX convention of :mod:`kinlearn.geometry.rotations`) of the
tracked body in the frame the model learned in (``frame: tracker``, the default: the
tracker's frame, which is the robot's base for a tracker that reports there), or in the
robot's base (``frame: base``: the model must carry a base registration, see
:mod:`kinlearn.calibration.hand_eye`). ``tool: [x, y, z]`` makes the path that of a
point fixed in the tracked body (m, in its frame); ``relative_to: home`` reads every pose
relative to the model's pose at the robot's home (``P = P_home + R_home p``,
``R = R_home R``), so a path is placed where the robot is (see
:mod:`kinlearn.execute.task_frame`)::

    robot: iiwa14
    controlled: [x, y, z, roll, pitch, yaw]   # default: all six; e.g. [x, y] for soft3cc
    tolerance: {position: 0.005, angle_deg: 2.0}
    guard: {position_mm: 1.0, angle_deg: 0.5, relative: 5.0}   # the defaults
    path:
      duration: 10.0          # s, before any time scaling the robot's limits need
      samples: 100            # evaluation samples, t_k = k·duration/(samples − 1)
      timing: smooth          # smooth (starts and ends at rest) | constant (constant speed)
      generator:
        type: infinity        # infinity | square | circle | line
        centre: [0.5, 0.0, 0.6]
        size: [0.3, 0.15]     # full width along the plane's 1st and 2nd axis
        plane: yz             # xy | xz | yz
        rpy: [3.1416, 0.0, 0.0]

or, instead of ``generator``, explicit ``waypoints: [{t, position, rpy}, …]`` with
increasing times (the pose is linearly interpolated between them, angles on the
circle), or ``waypoints_csv: FILE`` (relative to the path file) with the header
``t,x,y,z`` or ``t,x,y,z,roll,pitch,yaw`` and one waypoint per row: the form for long
lists (a YAML parser spends milliseconds per waypoint; numpy reads a CSV row in
microseconds). Bounds: a path file at most :data:`MAX_PATH_FILE_BYTES`, a CSV at most
:data:`MAX_CSV_BYTES`, :data:`MAX_WAYPOINTS` waypoints or samples, :data:`MAX_TARGETS`
regulation targets. A regulation file has ``regulation: {targets: [{position, rpy}, …],
settle: 0.5, on_unreachable: error}`` instead of ``path``; ``on_unreachable: run``
executes the IK's best solution for targets it does not reach on the model (and
reports them) instead of refusing the file.

Generators, with ``s ∈ [0, 1]`` the path parameter (``s = τ`` for ``constant``
timing, ``s = 10τ³ − 15τ⁴ + 6τ⁵`` for ``smooth``, ``τ = t/duration``), ``u = 2πs``
and ``(a, b)`` the plane's two axes:

- ``infinity`` (lemniscate of Gerono, the figure eight): ``a = w/2·sin u``,
  ``b = h/2·sin 2u``; starts and ends at the centre.
- ``circle``: ``a = r·cos(u + φ0)``, ``b = r·sin(u + φ0)``.
- ``square``: side ``L``, along its perimeter from the corner ``(+L/2, −L/2)``;
  with ``smooth`` timing the smooth law applies to each side, so the tip comes to
  rest at every corner; with ``constant`` timing the corners are sharp (the
  trajectory smoother rounds them within the joint limits and reports by how much).
- ``line``: from ``start`` to ``end``.

Orientation: ``rpy`` is the base orientation; ``rpy_amplitude`` adds
``A·sin(2πs)`` per angle (the paper's square path with varying yaw uses
``rpy_amplitude: [0, 0, A]``); ``line`` may give ``rpy_end`` to turn linearly.
Angles are needed only when one is controlled.

``guard`` limits the model's predicted error along the plan (an ensemble's 95 % bounds,
:mod:`kinlearn.execute.guard`): a configuration is flagged where the tip bound exceeds
``position_mm`` or ``relative ×`` the model's median bound on its calibration motions (the
same for ``angle_deg``); ``relative: null`` keeps only the absolute limits (a robot whose
model is less accurate, e.g. a soft one, may need a larger ``position_mm``).

Every problem is a :class:`~kinlearn.errors.ConfigError` naming the file and the
field; targets the model cannot reach are reported by the IK as well.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, model_validator

from kinlearn.errors import ConfigError
from kinlearn.geometry.rotations import wrap_angle
from kinlearn.hal.config import StrictModel, read_yaml, validate_model

COMPONENTS = ("x", "y", "z", "roll", "pitch", "yaw")
MAX_PATH_FILE_BYTES = 256 * 1024
MAX_CSV_BYTES = 32 * 1024 * 1024
MAX_WAYPOINTS = 100_000
MAX_TARGETS = 10_000
CSV_HEADERS = (("t", "x", "y", "z"), ("t", "x", "y", "z", "roll", "pitch", "yaw"))
_PLANES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Vec2 = Annotated[list[float], Field(min_length=2, max_length=2)]


class Tolerance(StrictModel):
    """How close the IK on the model must come to the path start / each target."""

    position: float = Field(0.005, gt=0, description="m")
    angle_deg: float = Field(2.0, gt=0, description="deg, per controlled angle")


class GuardLimits(StrictModel):
    """Where the model's predicted error refuses a plan (see the module docstring)."""

    position_mm: float = Field(1.0, gt=0, description="95 % bound of the tip error, mm")
    angle_deg: float = Field(0.5, gt=0, description="95 % bound of the rotation error, deg")
    relative: float | None = Field(
        5.0, gt=0, description="x the model's median bound on its calibration motions"
    )


class _Orientation(StrictModel):
    rpy: Vec3 | None = None
    rpy_amplitude: Vec3 = [0.0, 0.0, 0.0]


class InfinityGenerator(_Orientation):
    type: Literal["infinity"]
    centre: Vec3
    size: Vec2 = Field(description="full width along the plane's first and second axis, m")
    plane: Literal["xy", "xz", "yz"] = "xy"

    @model_validator(mode="after")
    def _positive(self):
        if min(self.size) <= 0:
            raise ValueError("size must be positive")
        return self


class CircleGenerator(_Orientation):
    type: Literal["circle"]
    centre: Vec3
    radius: float = Field(gt=0)
    plane: Literal["xy", "xz", "yz"] = "xy"
    start_angle: float = 0.0


class SquareGenerator(_Orientation):
    type: Literal["square"]
    centre: Vec3
    side: float = Field(gt=0)
    plane: Literal["xy", "xz", "yz"] = "xy"


class LineGenerator(_Orientation):
    type: Literal["line"]
    start: Vec3
    end: Vec3
    rpy_end: Vec3 | None = None


Generator = Annotated[
    InfinityGenerator | CircleGenerator | SquareGenerator | LineGenerator,
    Field(discriminator="type"),
]


class Waypoint(StrictModel):
    t: float = Field(ge=0)
    position: Vec3
    rpy: Vec3 | None = None


class PathSection(StrictModel):
    duration: float | None = Field(None, gt=0, description="s; or give sample_period")
    sample_period: float | None = Field(None, gt=0, description="s between samples")
    samples: int | None = Field(None, ge=2, le=MAX_WAYPOINTS)
    timing: Literal["smooth", "constant"] = "smooth"
    generator: Generator | None = None
    waypoints: list[Waypoint] | None = Field(None, min_length=2, max_length=MAX_WAYPOINTS)
    waypoints_csv: str | None = Field(None, min_length=1, description="CSV file, see above")

    @model_validator(mode="after")
    def _one_source(self):
        sources = (self.generator, self.waypoints, self.waypoints_csv)
        if sum(x is not None for x in sources) != 1:
            raise ValueError("give exactly one of generator, waypoints or waypoints_csv")
        if self.waypoints_csv is not None:
            return self
        if self.generator is not None:
            given = [v is not None for v in (self.duration, self.sample_period)]
            if self.samples is None:
                raise ValueError("samples is required with a generator")
            if sum(given) != 1:
                raise ValueError("give exactly one of duration or sample_period")
        else:
            times = [w.t for w in self.waypoints]
            if any(b <= a for a, b in zip(times, times[1:], strict=False)):
                raise ValueError("waypoint times must increase")
        return self


class RegulationTarget(StrictModel):
    position: Vec3
    rpy: Vec3 | None = None


class RegulationSection(StrictModel):
    targets: list[RegulationTarget] = Field(min_length=1, max_length=MAX_TARGETS)
    settle: float = Field(0.5, ge=0, description="s held at each target before measuring")
    on_unreachable: Literal["error", "run"] = Field(
        "error",
        description="a target the IK on the model does not reach within tolerance: refuse the "
        "file (error) or run the IK's best solution and report it (run, as the paper did)",
    )


class PathFile(StrictModel):
    """The top level of a ``path.yaml``."""

    robot: str = Field(min_length=1)
    description: str = ""
    frame: Literal["tracker", "base"] = Field(
        "tracker", description="the model's frame (the tracker's), or the robot base"
    )
    tool: Vec3 | None = Field(None, description="m, a tool point in the tracked body's frame")
    relative_to: Literal["origin", "home"] = Field(
        "origin", description="home: poses relative to the model's pose at the robot's home"
    )
    controlled: list[Literal["x", "y", "z", "roll", "pitch", "yaw"]] = list(COMPONENTS)
    tolerance: Tolerance = Tolerance()
    guard: GuardLimits = GuardLimits()
    path: PathSection | None = None
    regulation: RegulationSection | None = None

    @model_validator(mode="after")
    def _one_task(self):
        if (self.path is None) == (self.regulation is None):
            raise ValueError("give exactly one of path or regulation")
        if len(set(self.controlled)) != len(self.controlled) or not self.controlled:
            raise ValueError("controlled must list distinct pose components")
        return self


# -- the tasks the IK and executor use -----------------------------------------------


@dataclass(frozen=True)
class DesiredPath:
    """A desired pose path: samples for evaluation and a function for any time.

    ``times (N,)`` s, ``poses (N, 6)``; ``mask (6,)`` marks the controlled components;
    ``pose_at(t (M,)) -> (M, 6)`` evaluates it anywhere in ``[0, duration]``.
    """

    times: np.ndarray
    poses: np.ndarray
    mask: np.ndarray
    pose_at: Callable[[np.ndarray], np.ndarray] = field(repr=False)
    tolerance: Tolerance = Tolerance()

    @property
    def duration(self) -> float:
        return float(self.times[-1])


@dataclass(frozen=True)
class RegulationTask:
    """Target poses ``(N, 6)`` to reach from home, each held ``settle`` s."""

    targets: np.ndarray
    mask: np.ndarray
    settle: float
    tolerance: Tolerance = Tolerance()
    on_unreachable: str = "error"


@dataclass(frozen=True)
class PathSpec:
    """A loaded path file: the robot it is for, the task, and its validated content."""

    robot: str
    task: DesiredPath | RegulationTask
    source: Path | None
    content: dict
    frame: str = "tracker"
    tool: tuple[float, float, float] | None = None
    relative_to: str = "origin"
    guard: GuardLimits = GuardLimits()

    @property
    def mask(self) -> np.ndarray:
        return self.task.mask


def _time_law(tau: np.ndarray, timing: str) -> np.ndarray:
    tau = np.clip(tau, 0.0, 1.0)
    if timing == "constant":
        return tau
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def _plane_points(centre, plane: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    i, j = _PLANES[plane]
    P = np.tile(np.asarray(centre, dtype=np.float64), (a.size, 1))
    P[:, i] += a
    P[:, j] += b
    return P


def _square_ab(s: np.ndarray, side: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant speed in ``s`` along the perimeter, from the corner ``(+L/2, −L/2)``."""
    h = side / 2.0
    pts = np.array([[h, -h], [h, h], [-h, h], [-h, -h], [h, -h]])
    k = np.clip(np.floor(s * 4).astype(int), 0, 3)
    f = s * 4 - k
    ab = pts[k] + f[:, None] * (pts[k + 1] - pts[k])
    return ab[:, 0], ab[:, 1]


def _generator_fn(gen, timing: str, duration: float) -> Callable[[np.ndarray], np.ndarray]:
    base = np.asarray(gen.rpy if gen.rpy is not None else [0.0, 0.0, 0.0])
    amp = np.asarray(gen.rpy_amplitude)

    def pose_at(t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        tau = np.clip(t / duration, 0.0, 1.0)
        if gen.type == "square" and timing == "smooth":
            # rest at every corner: the smooth law on each side
            k = np.minimum(np.floor(tau * 4), 3)
            s = (k + _time_law(tau * 4 - k, timing)) / 4
        else:
            s = _time_law(tau, timing)
        u = 2.0 * np.pi * s
        if gen.type == "infinity":
            w, h = gen.size
            P = _plane_points(gen.centre, gen.plane, w / 2 * np.sin(u), h / 2 * np.sin(2 * u))
        elif gen.type == "circle":
            r, phi = gen.radius, gen.start_angle
            P = _plane_points(gen.centre, gen.plane, r * np.cos(u + phi), r * np.sin(u + phi))
        elif gen.type == "square":
            a, b = _square_ab(s, gen.side)
            P = _plane_points(gen.centre, gen.plane, a, b)
        else:  # line
            p0, p1 = np.asarray(gen.start), np.asarray(gen.end)
            P = p0 + s[:, None] * (p1 - p0)
        rpy = base + np.sin(u)[:, None] * amp
        if gen.type == "line" and gen.rpy_end is not None:
            turn = wrap_angle(np.asarray(gen.rpy_end) - base)
            rpy = rpy + s[:, None] * turn
        return np.concatenate([P, wrap_angle(rpy)], axis=1)

    return pose_at


def _waypoint_fn(tw: np.ndarray, pos: np.ndarray, rpy: np.ndarray) -> Callable:
    """Linear interpolation between waypoints ``(times (W,), positions (W, 3), rpy (W, 3))``."""
    rpy = np.unwrap(rpy, axis=0)  # interpolate angles on the circle, the short way

    def pose_at(t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        cols = [np.interp(t, tw, pos[:, i]) for i in range(3)]
        cols += [wrap_angle(np.interp(t, tw, rpy[:, i])) for i in range(3)]
        return np.stack(cols, axis=1)

    return pose_at


def _needs_rpy(mask: np.ndarray) -> bool:
    return bool(mask[3:].any())


def _yaml_waypoints(wps: list[Waypoint], mask, *, file):
    for i, w in enumerate(wps):
        if _needs_rpy(mask) and w.rpy is None:
            raise ConfigError(
                "rpy is required when an angle is controlled",
                file=file,
                field=f"path.waypoints.{i}.rpy",
            )
    if wps[0].t != 0.0:
        raise ConfigError(
            "the first waypoint must be at t = 0", file=file, field="path.waypoints.0.t"
        )
    tw = np.array([w.t for w in wps])
    pos = np.array([w.position for w in wps])
    rpy = np.array([w.rpy if w.rpy is not None else [0.0, 0.0, 0.0] for w in wps])
    return tw, pos, rpy


def _beside(file: str | Path | None, name: str) -> Path:
    """``name`` resolved against the folder of the path file that gives it."""
    p = Path(name)
    if p.is_absolute() or file is None:
        return p
    return Path(file).parent / p


def read_waypoints_csv(path: Path, mask: np.ndarray | None = None):
    """``(t (W,), position (W, 3), rpy (W, 3))`` from a waypoint CSV (see the module
    docstring); every problem a ``ConfigError`` naming the file and the line or column."""
    import io

    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_CSV_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError("file not found", file=path) from None
    except OSError as err:
        raise ConfigError(f"cannot read: {err.strerror}", file=path) from None
    if len(data) > MAX_CSV_BYTES:
        raise ConfigError(f"file is larger than {MAX_CSV_BYTES >> 20} MiB", file=path)
    data = data.removeprefix(b"\xef\xbb\xbf")  # a UTF-8 byte order mark
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data[: err.start].count(b"\n") + 1
        raise ConfigError("not UTF-8 text", file=path, field=f"line {line}") from None
    head, _, body = text.partition("\n")
    header = tuple(h.strip() for h in head.strip().split(","))
    if header not in CSV_HEADERS:
        raise ConfigError(
            f"header {','.join(header)!r}: expected {' or '.join(map(','.join, CSV_HEADERS))}",
            file=path,
            field="line 1",
        )
    lines = body.count("\n") + (0 if body.endswith("\n") or not body else 1)
    if lines > MAX_WAYPOINTS:  # before parsing them
        raise ConfigError(f"{lines} waypoints, more than {MAX_WAYPOINTS}", file=path)
    try:
        rows = np.loadtxt(io.StringIO(body), delimiter=",", ndmin=2, dtype=np.float64)
    except ValueError as err:
        msg = str(err).replace("row ", "data row ")
        raise ConfigError(f"not a table of numbers: {msg}", file=path) from None
    if rows.shape[0] < 2 or rows.shape[1] != len(header):
        raise ConfigError(
            f"needs at least 2 rows of {len(header)} numbers, has {rows.shape[0]} rows",
            file=path,
        )
    if rows.shape[0] > MAX_WAYPOINTS:
        raise ConfigError(f"{rows.shape[0]} waypoints, more than {MAX_WAYPOINTS}", file=path)
    bad = np.flatnonzero(~np.all(np.isfinite(rows), axis=1))
    if bad.size:
        raise ConfigError("non-finite value", file=path, field=f"line {int(bad[0]) + 2}")
    t = rows[:, 0]
    if t[0] != 0.0:
        raise ConfigError("the first waypoint must be at t = 0", file=path, field="line 2")
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        raise ConfigError("waypoint times must increase", file=path, field=f"line {back[0] + 3}")
    if len(header) == 4:
        if mask is not None and _needs_rpy(mask):
            raise ConfigError(
                "roll,pitch,yaw columns are required when an angle is controlled",
                file=path,
                field="line 1",
            )
        rpy = np.zeros((rows.shape[0], 3))
    else:
        rpy = rows[:, 4:7]
    return t, rows[:, 1:4].copy(), np.ascontiguousarray(rpy)


def build_task(spec: PathFile, *, file: str | Path | None = None) -> DesiredPath | RegulationTask:
    """Turn a validated :class:`PathFile` into the arrays the IK uses."""
    mask = np.array([c in spec.controlled for c in COMPONENTS])
    if spec.regulation is not None:
        reg = spec.regulation
        for i, target in enumerate(reg.targets):
            if _needs_rpy(mask) and target.rpy is None:
                raise ConfigError(
                    "rpy is required when an angle is controlled",
                    file=file,
                    field=f"regulation.targets.{i}.rpy",
                )
        targets = np.array(
            [[*t.position, *(t.rpy if t.rpy is not None else [0.0] * 3)] for t in reg.targets]
        )
        targets[:, 3:] = wrap_angle(targets[:, 3:])
        return RegulationTask(targets, mask, reg.settle, spec.tolerance, reg.on_unreachable)

    path = spec.path
    if path.generator is not None:
        gen = path.generator
        if _needs_rpy(mask) and gen.rpy is None:
            raise ConfigError(
                "rpy is required when an angle is controlled", file=file, field="path.generator.rpy"
            )
        n = path.samples
        duration = path.duration if path.duration else path.sample_period * (n - 1)
        fn = _generator_fn(gen, path.timing, duration)
    else:
        if path.waypoints is not None:
            tw, pos, rpy = _yaml_waypoints(path.waypoints, mask, file=file)
        else:
            tw, pos, rpy = read_waypoints_csv(_beside(file, path.waypoints_csv), mask)
        fn = _waypoint_fn(tw, pos, rpy)
        duration = float(tw[-1])
        if path.duration is not None and abs(path.duration - duration) > 1e-9:
            raise ConfigError(
                f"duration {path.duration} differs from the last waypoint's t = {duration}",
                file=file,
                field="path.duration",
            )
        if path.samples is not None:
            n = path.samples
        elif path.sample_period is not None:
            n = int(round(duration / path.sample_period)) + 1
        else:
            n = None
    if n is not None and n > MAX_WAYPOINTS:
        raise ConfigError(
            f"{n} samples, more than {MAX_WAYPOINTS}", file=file, field="path.sample_period"
        )
    times = tw if n is None else np.linspace(0, duration, n)
    poses = fn(times)
    if not np.all(np.isfinite(poses)):
        raise ConfigError("the path has non-finite poses", file=file, field="path")
    return DesiredPath(times, poses, mask, fn, spec.tolerance)


def parse_path(data: Any, *, file: str | Path | None = None) -> PathSpec:
    """Validate a path file's content (already parsed YAML)."""
    if not isinstance(data, dict):
        raise ConfigError("expected a mapping at the top level", file=file)
    spec = validate_model(PathFile, data, file=file, strict=True)
    task = build_task(spec, file=file)
    return PathSpec(
        robot=spec.robot,
        task=task,
        source=Path(file) if file is not None else None,
        content=spec.model_dump(mode="json", exclude_none=True),
        frame=spec.frame,
        tool=None if spec.tool is None else tuple(spec.tool),
        relative_to=spec.relative_to,
        guard=spec.guard,
    )


def load_path(file: str | Path) -> PathSpec:
    """Load and validate a ``path.yaml`` (:func:`kinlearn.hal.config.read_yaml`, at most
    :data:`MAX_PATH_FILE_BYTES`, + the schema above, strictly: no coercion)."""
    hint = " (path files are limited: give long waypoint lists as waypoints_csv: FILE)"
    return parse_path(read_yaml(file, max_bytes=MAX_PATH_FILE_BYTES, hint=hint), file=file)


def check_robot(spec: PathSpec, robot_name: str) -> None:
    """Refuse a path written for another robot."""
    if spec.robot != robot_name:
        raise ConfigError(
            f"path is for robot {spec.robot!r}, but the robot is {robot_name!r}",
            file=spec.source,
            field="robot",
        )
