"""The schema of a dataset's ``meta.json`` (pydantic, strict) and the checks between its parts.

``meta.json`` is one JSON object in three groups of fields:

1. **Recording settings** (:class:`RecordingSettings`): what is fixed before the first
   motion is recorded — robot identity and config, controls, sample and control period,
   RPY convention, seed, sizes, noise, excitation, merge and smoother settings. Every
   motion file carries a copy of them (:attr:`MotionRecord.recording`), so an edit of
   ``meta.json`` is found and named by field, and ``collect --resume`` must match them.
2. **Per-motion entries** (:class:`MotionEntry`, the list ``motions``): file, SHA-256 and
   the motion's summary (sample counts, coverage, alignment error).
3. **Provenance and progress** (the rest of :class:`DatasetMeta`): format, schema
   version, software version, the calibration file's name, ``motions_finished``,
   ``complete``.

The **dataset checksum** that models record (:func:`dataset_checksum`) is the SHA-256 of
the canonical JSON of all of ``meta.json``: it covers the three groups and, through the
per-motion SHA-256, every motion file.

Consistency rules checked on top of the types (:func:`check_consistency`): the robot
identity is the one the robot config gives (name, controls, limits hash), the periods and
controls equal the config's, the excitation's sizes equal the dataset's, the progress
counts agree with the list of motions.

**Adding fields** (the lab arm's tracker time alignment and pose frame, the tendon
robot's settledness): a quantity fixed before recording goes into
:class:`RecordingSettings` (then resume compares it and every motion file carries it); a
per-motion result into :class:`MotionEntry`; a result found from the finished motions
(e.g. a time alignment estimated on all of them) into :class:`DatasetMeta` as an
optional sub-model. Each such change bumps :data:`SCHEMA_VERSION` once and extends
:data:`READABLE_VERSIONS`: an older file reads with a default for the new field, or its
version is dropped from the tuple and it is refused by name.

Schema history: 1 — meta.json only checked by its motion checksums (read: yes, without
the motion cross-check; resume: no). 2 — validated, the recording settings in every
motion file (read: yes, as schema 3 with poses in the base frame; resume: no).
3 — this schema: a tracker with its own clock (motion capture). Recording settings gain
``pose_frame`` (the frame the poses are in: ``base``, or the tracker's own frame id) and
``merge.tracker`` (:class:`TrackerRecording`: how it was recorded, aligned, gated and
resampled), a motion entry ``tracker`` (:class:`MotionTracker`: its frame counts); the
meta gains ``time_alignment`` (:class:`TimeAlignment`: the one linear
clock model over the collection, its uncertainty and how it was found) and ``raw`` (one
:class:`RawEntry` per motion: the kept raw joint readings and tracker frames in ``raw/``,
which the dataset checksum covers through their SHA-256). Both are present exactly when
``merge.tracker`` is.
4 — this schema: settled samples (a quasi-static robot, e.g. a continuum robot). Recording
settings gain ``quasi_static`` (:class:`QuasiStaticRecording`: the settle wait at every
sample, the robot's settle time, the tip-speed tolerance, the schedule; ``None`` for other
robots), a motion entry ``settled`` (:class:`MotionSettled`: its tip-speed statistics and
robot seconds), motion files (format 3) the per-sample ``robot_time`` and ``tip_speed``.
Schema 3 reads as schema 4 without them (read-only: it cannot be resumed).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from kinlearn.errors import DatasetError
from kinlearn.fileio import canonical_sha256
from kinlearn.hal.config import RobotConfig, format_validation_error

log = logging.getLogger(__name__)

DATASET_FORMAT = "kinlearn-dataset"
SCHEMA_VERSION = 4
#: schema versions this kinlearn opens (1: without the motion cross-check; 1-3: read-only)
READABLE_VERSIONS = (1, 2, 3, 4)
META_FILE = "meta.json"
RAW_DIR = "raw"


def motion_file_name(index: int) -> str:
    return f"motion_{index:04d}.safetensors"


def raw_file_name(index: int) -> str:
    """A motion's raw recording, relative to the dataset folder."""
    return f"{RAW_DIR}/motion_{index:04d}.safetensors"


class _Strict(BaseModel):
    """Typed JSON: no coercion (a string is not a number), no NaN, unknown fields are errors."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


class _Section(BaseModel):
    """A settings record: the keys kinlearn reads are typed, the rest is description."""

    model_config = ConfigDict(extra="allow", strict=True, allow_inf_nan=False, frozen=True)


class RobotIdentity(_Strict):
    name: str = Field(min_length=1)
    controls: list[str] = Field(min_length=1)
    limits_hash: str = Field(pattern=r"^[0-9a-f]{16}$")


class Controls(_Strict):
    names: list[str] = Field(min_length=1)
    units: list[str]
    revolute: list[bool]


class ExcitationSection(_Section):
    method: str
    samples_per_motion: int = Field(ge=8)
    sample_period: float = Field(gt=0)
    control_period: float = Field(gt=0)


class CalibrationSection(_Section):
    theta_sigma: list[float]
    position_sigma: list[float]
    rpy_sigma: list[float]


class SmootherSection(_Section):
    model: str
    q_method: str
    calibration: CalibrationSection


class GivenClock(_Strict):
    given_shift: float = Field(description="s, tracker time − robot time at robot time 0")
    given_drift: float = Field(description="tracker s per robot s, minus 1")


class TrackerRecording(_Section):
    """``merge.tracker``: a tracker with its own clock (schema 3)."""

    own_clock: Literal[True]
    frame: str = Field(min_length=1, description="the tracker's frame id (PoseSample.frame)")
    clock: str | GivenClock = Field(description="estimated (how), or given")
    alignment: dict[str, Any]
    gating: dict[str, Any]
    processing: dict[str, Any]


class MergeSection(_Section):
    method: str
    tolerance: float = Field(ge=0, description="s, joint reading to sample instant")
    tracker: TrackerRecording | None = None


class QuasiStaticRecording(_Section):
    """``quasi_static`` (schema 4): the samples are settled shapes (the collector waited)."""

    settle: float = Field(gt=0, description="s the command was held before each sample")
    settle_time: float = Field(gt=0, description="s, the robot's own settle time")
    tip_speed_tolerance: float = Field(gt=0, description="m/s, above it a sample is no label")
    hold_ticks: int = Field(ge=1)
    robot_time_per_sample: float = Field(gt=0, description="s")

    @model_validator(mode="after")
    def _long_enough(self) -> QuasiStaticRecording:
        if self.settle < self.settle_time - 1e-9:
            raise ValueError("settle is shorter than the robot's settle_time")
        return self


class RecordingSettings(_Strict):
    """Group 1: fixed before the first motion; every motion file carries a copy.

    (The field order is the order differences are reported in: the config first.)
    """

    robot_config: RobotConfig
    robot_identity: RobotIdentity
    controls: Controls
    sample_period: float = Field(gt=0, description="s between samples")
    control_period: float = Field(gt=0, description="s between commands")
    rpy_convention: Literal["ZYX"]
    pose_frame: str = Field("base", min_length=1, description="frame id of the poses")
    seed: int
    motions_planned: int = Field(ge=1)
    samples_per_motion: int = Field(ge=8)
    noise: dict[str, Any]
    excitation: ExcitationSection
    merge: MergeSection
    smoother: SmootherSection
    quasi_static: QuasiStaticRecording | None = None


class AlignError(_Strict):
    theta: float | None = Field(ge=0)
    pose: float | None = Field(ge=0)


class MotionTracker(_Strict):
    """An own-clock tracker's frames in one motion (schema 3): how many were occluded or
    gated as outliers, and how many samples got a pose and a training label."""

    frames: int = Field(ge=0)
    occluded: int = Field(ge=0)
    outliers: int = Field(ge=0)
    samples_with_pose: int = Field(ge=0)
    labels: int = Field(ge=0)
    of: int = Field(ge=1, description="samples")

    @model_validator(mode="after")
    def _counts(self) -> MotionTracker:
        if not self.labels <= self.samples_with_pose <= self.of:
            raise ValueError("needs labels <= samples_with_pose <= of")
        if self.occluded + self.outliers > self.frames:
            raise ValueError("more occluded and outlier frames than frames")
        return self


class MotionSettled(_Strict):
    """How settled one motion's samples were (schema 4): tip speed (m/s) statistics, the
    samples above the tolerance (quasi-static robots) and the robot seconds it took."""

    tip_speed_median: float | None = Field(ge=0)
    tip_speed_max: float | None = Field(ge=0)
    above_tolerance: int | None = Field(ge=0)
    robot_seconds: float = Field(ge=0)


class MotionEntry(_Strict):
    """Group 2: one finished motion."""

    index: int = Field(ge=0)
    file: str
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    samples: int = Field(ge=1)
    valid: int = Field(ge=0)
    theta_valid: int = Field(ge=0)
    pose_valid: int = Field(ge=0)
    waypoints: int = Field(ge=0)
    coverage: list[float]
    max_align_error: AlignError
    tracker: MotionTracker | None = None
    settled: MotionSettled | None = None

    @model_validator(mode="after")
    def _file_and_counts(self) -> MotionEntry:
        if self.file != motion_file_name(self.index):
            raise ValueError(
                f"file must be {motion_file_name(self.index)!r} for index {self.index}"
            )
        if max(self.valid, self.theta_valid, self.pose_valid) > self.samples:
            raise ValueError("more valid samples than samples")
        return self


_Sigma = float | None  # None: not observed (infinite), as JSON writes ±inf


class TimeAlignment(_Strict):
    """The tracker's clock against the robot's: ``τ = a + (1 + d) t``; ``shift(t) = a + d t``
    is the clock offset plus the mean latency (the data cannot tell them apart)."""

    model: str
    method: str = Field(min_length=1, description="given, or estimated: how")
    a: float = Field(description="s")
    d: float = Field(description="drift, tracker s per robot s minus 1")
    t_ref: float = Field(description="robot-clock s at which the shift is least uncertain")
    shift_at_t_ref: float
    sigma_shift_at_t_ref: _Sigma = Field(ge=0)
    sigma_d: _Sigma = Field(ge=0)
    cov: list[list[_Sigma]] = Field(description="of (shift at t_ref, d)")
    frame_period: float | None = Field(gt=0, description="tracker s per frame number")
    frame_jitter: float | None = Field(ge=0, description="s, stamps about the frame line")
    scatter: float | None = Field(ge=0, description="s, rms of the motions about the line")
    iterations: int = Field(ge=0)
    rows: int = Field(ge=0)
    basis_size: int = Field(ge=0)
    motion_shift: list[float]
    motion_t: list[float]
    coarse: list[float]
    correlation: list[float]

    @model_validator(mode="after")
    def _shapes(self) -> TimeAlignment:
        if len(self.cov) != 2 or any(len(row) != 2 for row in self.cov):
            raise ValueError("cov must be 2 x 2")
        want = self.a + self.d * self.t_ref
        if abs(self.shift_at_t_ref - want) > 1e-12 * max(1.0, abs(want)):
            raise ValueError("shift_at_t_ref must be a + d t_ref")
        n = len(self.motion_t)
        if any(len(x) != n for x in (self.motion_shift, self.coarse, self.correlation)):
            raise ValueError("motion_shift, motion_t, coarse, correlation: one per motion")
        return self


class RawEntry(_Strict):
    """One motion's raw recording in ``raw/`` (joint readings and tracker frames as read)."""

    index: int = Field(ge=0)
    file: str
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    readings: int = Field(ge=0)
    frames: int = Field(ge=0)

    @model_validator(mode="after")
    def _file(self) -> RawEntry:
        if self.file != raw_file_name(self.index):
            raise ValueError(f"file must be {raw_file_name(self.index)!r} for index {self.index}")
        return self


class DatasetMeta(RecordingSettings):
    """All of ``meta.json``: group 1 (inherited), group 2 (``motions``) and group 3."""

    format: Literal["kinlearn-dataset"]
    schema_version: int
    software_version: str
    calibration_file: str
    motions: list[MotionEntry]
    motions_finished: int = Field(ge=0)
    complete: bool
    time_alignment: TimeAlignment | None = None
    raw: list[RawEntry] | None = None


RECORDING_KEYS = tuple(RecordingSettings.model_fields)


def recording_of(meta: dict) -> dict:
    """The recording settings (group 1) of a meta dict, as JSON values."""
    return {k: meta[k] for k in RECORDING_KEYS if k in meta}


def recording_json(meta: dict, *, file: str | Path) -> dict:
    """The recording settings of ``meta`` validated and dumped as JSON, in field order:
    the form every two copies are compared in."""
    return validate_recording(recording_of(meta), file=file, what="").model_dump(mode="json")


def _invalid(err: ValidationError, *, file, prefix: str = "") -> DatasetError:
    field, msg = format_validation_error(err)
    return DatasetError(msg, file=file, field=".".join(p for p in (prefix, field) if p) or None)


def validate_meta(meta: Any, *, file: str | Path) -> DatasetMeta:
    """``meta.json``'s content checked: format, readable version, types, consistency."""
    if not isinstance(meta, dict):
        raise DatasetError("expected a JSON object", file=file)
    if meta.get("format") != DATASET_FORMAT:
        raise DatasetError(
            f"not a kinlearn dataset (format {meta.get('format')!r}, expected {DATASET_FORMAT!r})",
            file=file,
            field="format",
        )
    version = meta.get("schema_version")
    if type(version) is not int or version not in READABLE_VERSIONS:
        readable = ", ".join(str(v) for v in READABLE_VERSIONS)
        raise DatasetError(
            f"schema version {version!r}: this kinlearn reads versions {readable}"
            + (
                " (a newer kinlearn wrote it)"
                if type(version) is int and version > SCHEMA_VERSION
                else ""
            ),
            file=file,
            field="schema_version",
        )
    try:
        parsed = DatasetMeta.model_validate(meta, strict=True)  # strict reaches robot_config
    except ValidationError as err:
        raise _invalid(err, file=file) from None
    check_consistency(parsed, file=file)
    return parsed


def validate_recording(recording: Any, *, file: str | Path, what: str) -> RecordingSettings:
    """A motion file's copy of the recording settings, validated (``what`` names it)."""
    try:
        return RecordingSettings.model_validate(recording, strict=True)
    except ValidationError as err:
        raise _invalid(err, file=file, prefix=what) from None


def check_consistency(meta: RecordingSettings, *, file: str | Path) -> None:
    """The rules between fields that types cannot say (see the module docstring)."""
    config = meta.robot_config
    description = config.robot_description()
    identity = description.identity()
    for key in ("name", "controls", "limits_hash"):
        if getattr(meta.robot_identity, key) != identity[key]:
            detail = " (the limits in robot_config were edited?)" if key == "limits_hash" else ""
            raise DatasetError(
                f"{getattr(meta.robot_identity, key)!r} is not what robot_config gives "
                f"({identity[key]!r}){detail}",
                file=file,
                field=f"robot_identity.{key}",
            )
    expected = {
        "controls.names": list(description.control_names),
        "controls.units": list(description.units),
        "controls.revolute": list(description.revolute),
        "sample_period": config.sample_period,
        "control_period": config.control_period,
        "excitation.samples_per_motion": meta.samples_per_motion,
        "excitation.sample_period": meta.sample_period,
        "excitation.control_period": meta.control_period,
    }
    for field, want in expected.items():
        head, _, tail = field.partition(".")
        value = getattr(getattr(meta, head), tail) if tail else getattr(meta, head)
        if value != want:
            raise DatasetError(
                f"{value!r} differs from the robot config and settings it was recorded with "
                f"({want!r})",
                file=file,
                field=field,
            )
    tracker = meta.merge.tracker
    if tracker is not None and meta.pose_frame != tracker.frame:
        raise DatasetError(
            f"{meta.pose_frame!r}, but the tracker reports in {tracker.frame!r}",
            file=file,
            field="pose_frame",
        )
    if not isinstance(meta, DatasetMeta):
        return
    _check_own_clock(meta, file=file)
    for i, entry in enumerate(meta.motions):
        if (entry.settled is not None) != (meta.schema_version >= 4):
            raise DatasetError(
                "needed exactly from schema 4 on", file=file, field=f"motions.{i}.settled"
            )
    if meta.quasi_static is not None and meta.schema_version < 4:
        raise DatasetError("settled samples need schema 4", file=file, field="quasi_static")
    indices = [m.index for m in meta.motions]
    if len(set(indices)) != len(indices):
        raise DatasetError("a motion index is listed twice", file=file, field="motions")
    if any(i >= meta.motions_planned for i in indices):
        raise DatasetError(
            f"lists a motion index >= motions_planned ({meta.motions_planned})",
            file=file,
            field="motions",
        )
    if meta.motions_finished != len(indices):
        raise DatasetError(
            f"{meta.motions_finished}, but {len(indices)} motions are listed",
            file=file,
            field="motions_finished",
        )
    if meta.complete != (len(indices) >= meta.motions_planned):
        raise DatasetError(
            f"{meta.complete}, but {len(indices)} of {meta.motions_planned} motions are listed",
            file=file,
            field="complete",
        )
    for i, entry in enumerate(meta.motions):
        if entry.samples != meta.samples_per_motion:
            raise DatasetError(
                f"{entry.samples}, but samples_per_motion is {meta.samples_per_motion}",
                file=file,
                field=f"motions.{i}.samples",
            )


def _check_own_clock(meta: DatasetMeta, *, file) -> None:
    """``time_alignment`` and ``raw`` exactly with an own-clock tracker, raw for every motion."""
    own = meta.merge.tracker is not None
    if own and meta.schema_version < 3:
        raise DatasetError("an own-clock tracker needs schema 3", file=file, field="merge.tracker")
    for name in ("time_alignment", "raw"):
        present = getattr(meta, name) is not None
        if own and meta.motions and not present:
            raise DatasetError(
                "missing: the dataset's tracker has its own clock", file=file, field=name
            )
        if present and not own:
            raise DatasetError(
                "only for a tracker with its own clock (merge.tracker)", file=file, field=name
            )
    for i, entry in enumerate(meta.motions):
        if (entry.tracker is not None) != own:
            raise DatasetError(
                "needed exactly with a tracker with its own clock (merge.tracker)",
                file=file,
                field=f"motions.{i}.tracker",
            )
    if own and meta.raw is not None:
        raw = {r.index for r in meta.raw}
        if len(raw) != len(meta.raw):
            raise DatasetError("a motion index is listed twice", file=file, field="raw")
        missing = sorted({m.index for m in meta.motions} - raw)
        if missing:
            raise DatasetError(
                f"no raw recording listed for motion {missing[0]}", file=file, field="raw"
            )


def first_difference(a, b, prefix: str = "") -> str | None:
    """Dotted path of the first difference between two JSON-like values (None: equal), in
    ``a``'s key order."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in [*a, *(k for k in b if k not in a)]:
            if key not in a or key not in b:
                return f"{prefix}{key}"
            diff = first_difference(a[key], b[key], f"{prefix}{key}.")
            if diff:
                return diff
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            diff = first_difference(x, y, f"{prefix}{i}.")
            if diff:
                return diff
        return None
    return None if a == b else prefix.rstrip(".") or "(root)"


def value_at(doc, dotted: str):
    """The value at a dotted path of :func:`first_difference` (``<absent>`` if none)."""
    for part in dotted.split("."):
        if isinstance(doc, dict) and part in doc:
            doc = doc[part]
        elif isinstance(doc, list) and part.isdigit() and int(part) < len(doc):
            doc = doc[int(part)]
        else:
            return "<absent>"
    return doc


def dataset_checksum(meta: dict) -> str:
    """SHA-256 of ``meta.json``'s canonical content (sorted keys, no spaces).

    It lists every motion file's SHA-256, so it covers the motion files too.
    """
    return canonical_sha256(meta)
