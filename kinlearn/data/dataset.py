"""The on-disk dataset (collect → fit): open, validate, read motions, build a TrainingSet.

A dataset is a folder::

    meta.json                 self-description, rewritten atomically per motion
    motion_0000.safetensors   one file per finished motion (kinlearn.data.motion_record)
    motion_0001.safetensors
    ...
    damaged/                  motion files `collect --resume --rerecord-damaged` set aside

``meta.json``'s fields and their schema are in :mod:`kinlearn.data.meta` (recording
settings, per-motion entries, provenance and progress).

:meth:`Dataset.open` validates ``meta.json`` (types, consistency), checks every listed
file's SHA-256, and checks that each motion file was recorded with the recording
settings ``meta.json`` states (robot identity, periods, limits, …): a truncated, edited
or foreign file, or an edited ``meta.json``, is a :class:`~kinlearn.errors.DatasetError`
naming the file and the field. (This detects edits and mix-ups, not a forger who
rewrites every file consistently: there is no secret.)
"""

from __future__ import annotations

import json
import logging
from functools import cached_property
from pathlib import Path

import numpy as np

from kinlearn.data.meta import (
    DATASET_FORMAT,
    META_FILE,
    SCHEMA_VERSION,
    dataset_checksum,
    first_difference,
    motion_file_name,
    recording_json,
    validate_meta,
    validate_recording,
    value_at,
)
from kinlearn.data.motion_record import MotionRecord
from kinlearn.data.training_set import TrainingSet
from kinlearn.errors import DatasetError
from kinlearn.fileio import sha256_bytes
from kinlearn.geometry.rotations import wrap_angle

__all__ = [
    "DATASET_FORMAT",
    "META_FILE",
    "MOTION_GLOB",
    "SCHEMA_VERSION",
    "Dataset",
    "motion_file_name",
]

log = logging.getLogger(__name__)

MOTION_GLOB = "motion_*.safetensors"
_warned_old: set[Path] = set()


def _no_constant(token: str):
    raise ValueError(f"{token} is not a JSON number")


def read_meta(path: Path) -> dict:
    """``path/meta.json`` parsed and validated (:func:`kinlearn.data.meta.validate_meta`)."""
    meta_path = path / META_FILE
    if not path.is_dir():
        raise DatasetError("dataset folder not found", file=path)
    if not meta_path.is_file():
        raise DatasetError(f"not a dataset folder (no {META_FILE})", file=path)
    try:
        meta = json.loads(meta_path.read_bytes().decode("utf-8"), parse_constant=_no_constant)
    except (OSError, ValueError) as err:  # JSONDecodeError, UnicodeDecodeError are ValueErrors
        raise DatasetError(f"cannot read: {err}", file=meta_path) from None
    validate_meta(meta, file=meta_path)
    return meta


def check_motion_file(
    path: Path, meta: dict, entry: dict, *, ours: dict | None = None
) -> DatasetError | None:
    """What is wrong with one listed motion file (None: it is the one ``meta.json`` lists).

    ``ours``: :func:`~kinlearn.data.meta.recording_json` of ``meta``, when the caller
    checks many files.
    """
    file = path / entry["file"]
    try:
        data = file.read_bytes()
    except FileNotFoundError:
        return DatasetError("motion file listed in meta.json is missing", file=file)
    except OSError as err:
        return DatasetError(f"cannot read: {err.strerror}", file=file)
    if sha256_bytes(data) != entry["sha256"]:
        return DatasetError("checksum mismatch: the file was truncated or edited", file=file)
    try:
        header = MotionRecord.read_header(data, file=file)
    except DatasetError as err:
        return err
    if header["index"] != entry["index"]:
        return DatasetError(
            f"holds motion {header['index']}, meta.json says {entry['index']}", file=file
        )
    if meta["schema_version"] < 2:
        return None  # schema 1 motion files carry no recording settings
    recording = header.get("recording")
    if recording is None:
        return DatasetError(
            "a schema 1 motion file (no recording settings) in a schema 2+ dataset", file=file
        )
    try:
        theirs = validate_recording(recording, file=file, what="recording").model_dump(mode="json")
    except DatasetError as err:
        return err
    ours = ours if ours is not None else recording_json(meta, file=path / META_FILE)
    diff = first_difference(ours, theirs)
    if diff is not None:
        return DatasetError(
            f"{value_at(ours, diff)!r}, but {entry['file']} was recorded with "
            f"{value_at(theirs, diff)!r} (meta.json edited after recording, or the motion "
            "comes from another dataset)",
            file=path / META_FILE,
            field=diff,
        )
    return None


class Dataset:
    """A validated dataset folder. Use :meth:`open`."""

    def __init__(self, path: Path, meta: dict, damaged: dict[int, DatasetError] | None = None):
        self.path = path
        self._meta = meta
        self._cache: dict[int, MotionRecord] = {}
        #: motions listed in meta.json whose file is damaged (only with ``allow_damaged``)
        self.damaged = dict(damaged or {})
        self._entries = {
            int(m["index"]): m for m in meta["motions"] if int(m["index"]) not in self.damaged
        }

    @classmethod
    def open(cls, path: str | Path, *, allow_damaged: bool = False) -> Dataset:
        """Open and verify a dataset folder (see the module docstring).

        ``allow_damaged``: a damaged motion file is not an error but listed in
        :attr:`damaged` and left out (``collect --resume --rerecord-damaged`` uses it);
        ``meta.json`` itself must still be valid.
        """
        path = Path(path)
        meta = read_meta(path)
        damaged = {}
        ours = recording_json(meta, file=path / META_FILE)
        for entry in meta["motions"]:
            problem = check_motion_file(path, meta, entry, ours=ours)
            if problem is not None:
                if not allow_damaged:
                    raise problem
                damaged[int(entry["index"])] = problem
        if meta["schema_version"] < 2 and path.resolve() not in _warned_old:
            _warned_old.add(path.resolve())
            log.warning(
                "%s: dataset schema %d (read-only: its motion files carry no recording "
                "settings, so meta.json is checked on its own); record it again for the "
                "full check",
                path,
                meta["schema_version"],
            )
        return cls(path, meta, damaged)

    # -- description ------------------------------------------------------------------
    @property
    def meta(self) -> dict:
        return self._meta

    @property
    def robot_identity(self) -> dict:
        return dict(self._meta["robot_identity"])

    @property
    def sample_period(self) -> float:
        return float(self._meta["sample_period"])

    @property
    def num_motions(self) -> int:
        """Finished motions (``motions_planned`` in the meta is the plan)."""
        return len(self._entries)

    @property
    def motion_indices(self) -> list[int]:
        return sorted(self._entries)

    @property
    def complete(self) -> bool:
        return bool(self._meta["complete"])

    @property
    def control_names(self) -> tuple[str, ...]:
        return tuple(self._meta["controls"]["names"])

    @property
    def revolute(self) -> tuple[bool, ...]:
        return tuple(bool(r) for r in self._meta["controls"]["revolute"])

    @property
    def incomplete_note(self) -> str | None:
        """One line saying how incomplete the dataset is (None: complete)."""
        if self.complete:
            return None
        return (
            f"dataset {self.path} is incomplete: {self.num_motions} of "
            f"{self._meta['motions_planned']} planned motions finished "
            "(`kinlearn collect ... --resume` continues it)"
        )

    @cached_property
    def checksum(self) -> str:
        """SHA-256 of ``meta.json``'s canonical content (see
        :func:`kinlearn.data.meta.dataset_checksum`): the recording settings, the progress,
        and every motion file's SHA-256."""
        return dataset_checksum(self._meta)

    # -- data -----------------------------------------------------------------------------
    def raw_motion(self, index: int):
        """Motion ``index``'s raw recording (own-clock tracker: ``raw/``), checksum verified:
        a :class:`~kinlearn.data.raw_record.RawMotion`."""
        from kinlearn.data.raw_record import RawMotion

        entries = {int(r["index"]): r for r in self._meta.get("raw") or []}
        if int(index) not in entries:
            raise DatasetError(f"no raw recording of motion {index} is listed", file=self.path)
        entry = entries[int(index)]
        file = self.path / entry["file"]
        try:
            data = file.read_bytes()
        except OSError as err:
            raise DatasetError(f"cannot read: {err.strerror}", file=file) from None
        if sha256_bytes(data) != entry["sha256"]:
            raise DatasetError("checksum mismatch: the file was truncated or edited", file=file)
        raw, _ = RawMotion.from_bytes(data, file=file)
        if raw.index != int(index):
            raise DatasetError(f"holds motion {raw.index}, meta.json says {index}", file=file)
        return raw

    def motion(self, index: int) -> MotionRecord:
        """The record of motion ``index`` (a motion index as listed in the meta)."""
        index = int(index)
        if index not in self._entries:
            raise DatasetError(
                f"no finished motion {index} (have {self.motion_indices})", file=self.path
            )
        if index not in self._cache:
            file = self.path / self._entries[index]["file"]
            data = file.read_bytes()
            if sha256_bytes(data) != self._entries[index]["sha256"]:
                raise DatasetError("checksum mismatch: the file changed since open", file=file)
            record = MotionRecord.from_bytes(data, file=file)
            if record.index != index:
                raise DatasetError(f"holds motion {record.index}, meta says {index}", file=file)
            if record.theta_raw.shape[1] != len(self.control_names):
                raise DatasetError("number of controls differs from meta.json", file=file)
            entry = self._entries[index]
            counts = {
                "samples": record.num_samples,
                "valid": int(record.valid.sum()),
                "theta_valid": int(record.theta_valid.sum()),
                "pose_valid": int(record.pose_valid.sum()),
            }
            for key, value in counts.items():
                if entry[key] != value:
                    raise DatasetError(
                        f"{entry[key]}, but {file.name} has {value}",
                        file=self.path / META_FILE,
                        field=f"motions.{self._meta['motions'].index(entry)}.{key}",
                    )
            self._cache[index] = record
        return self._cache[index]

    def records(self, motions=None) -> list[MotionRecord]:
        indices = self.motion_indices if motions is None else [int(m) for m in motions]
        return [self.motion(i) for i in indices]

    def coverage(self) -> np.ndarray:
        """Fraction of each control's range spanned by the measured controls, ``(n,)``."""
        limits = self._meta["robot_config"]["limits"]
        span = np.asarray(limits["upper"]) - np.asarray(limits["lower"])
        theta = np.concatenate([r.theta_raw[r.theta_valid] for r in self.records()])
        if theta.size == 0:
            return np.zeros_like(span)
        return (theta.max(axis=0) - theta.min(axis=0)) / span

    def training_set(self, *, smoothed: bool = True, motions=None) -> TrainingSet:
        """The paper's training quantities (see :class:`kinlearn.data.training_set.TrainingSet`).

        ``smoothed=True``: rows where the raw joint and pose readings are both valid, with
        the RTS-smoothed values and their same-instant increments.

        ``smoothed=False``: the raw measurements with central-difference increments
        ``Δy_k = (y_{k+1} − y_{k−1}) / 2`` (angles: of the wrapped difference), only at
        rows ``k`` whose neighbours ``k ± 1`` in the same motion are valid too, so no
        increment crosses a motion boundary or an invalid sample.
        """
        parts: dict[str, list[np.ndarray]] = {
            k: [] for k in ("theta", "dtheta", "position", "dposition", "rpy", "drpy", "motion")
        }
        revolute = np.asarray(self.revolute, dtype=bool)
        for rec in self.records(motions):
            valid = rec.valid
            if smoothed:
                rows = np.flatnonzero(valid)
                cols = {
                    "theta": rec.theta[rows],
                    "dtheta": rec.dtheta[rows],
                    "position": rec.position[rows],
                    "dposition": rec.dposition[rows],
                    "rpy": rec.rpy[rows],
                    "drpy": rec.drpy[rows],
                }
            else:
                inner = np.zeros_like(valid)
                inner[1:-1] = valid[:-2] & valid[1:-1] & valid[2:]
                rows = np.flatnonzero(inner)

                def central(y, angular, rows=rows):
                    d = (y[rows + 1] - y[rows - 1]) / 2.0
                    if np.any(angular):
                        diff = y[rows + 1][:, angular] - y[rows - 1][:, angular]
                        d[:, angular] = wrap_angle(diff) / 2
                    return d

                # Revolute joints are not wrapped: they live inside their limits.
                cols = {
                    "theta": rec.theta_raw[rows],
                    "dtheta": central(rec.theta_raw, np.zeros_like(revolute)),
                    "position": rec.position_raw[rows],
                    "dposition": central(rec.position_raw, np.zeros(3, dtype=bool)),
                    "rpy": rec.rpy_raw[rows],
                    "drpy": central(rec.rpy_raw, np.ones(3, dtype=bool)),
                }
            for key, value in cols.items():
                parts[key].append(value)
            parts["motion"].append(np.full(rows.size, rec.index, dtype=np.int64))
        n = len(self.control_names)
        shapes = {"theta": n, "dtheta": n, "position": 3, "dposition": 3, "rpy": 3, "drpy": 3}
        arrays = {
            k: (np.concatenate(v) if v else np.empty((0, shapes[k])))
            for k, v in parts.items()
            if k != "motion"
        }
        motion = np.concatenate(parts["motion"]) if parts["motion"] else np.empty(0, dtype=np.int64)
        return TrainingSet(
            **arrays,
            motion=motion,
            sample_period=self.sample_period,
            robot_identity=self.robot_identity,
            control_names=self.control_names,
            revolute=self.revolute,
            checksum=self.checksum,
            meta=self._meta,
        )
