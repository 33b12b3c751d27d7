"""The on-disk dataset (collect → fit): open, validate, read motions, build a TrainingSet.

A dataset is a folder::

    meta.json                 self-description (below), rewritten atomically per motion
    motion_0000.safetensors   one file per finished motion (kinlearn.data.motion_record)
    motion_0001.safetensors
    ...

``meta.json`` keys: ``format`` ("kinlearn-dataset"), ``schema_version``,
``software_version``, ``robot_identity`` (``RobotDescription.identity()``),
``robot_config`` (``RobotConfig.to_dict()``), ``controls`` (names, units, revolute),
``sample_period``, ``control_period``, ``rpy_convention`` ("ZYX", see
:mod:`kinlearn.geometry.rotations`), ``seed``, ``motions_planned``, ``samples_per_motion``,
``noise`` (the configured simulated noise and how it is seeded per motion),
``excitation`` (generator settings), ``merge`` (how readings are put on the sample
grid), ``smoother`` (model, Q choice, R and the calibration file it came from),
``motions`` (per finished motion: index, file, SHA-256, samples, valid count,
coverage, alignment error), ``motions_finished`` and ``complete``.

:meth:`Dataset.open` checks the schema and every listed file's SHA-256, so a
truncated or edited file is a :class:`~kinlearn.errors.DatasetError` naming it.
"""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path

import numpy as np

from kinlearn.data.motion_record import MotionRecord
from kinlearn.data.training_set import TrainingSet
from kinlearn.errors import DatasetError
from kinlearn.fileio import sha256_bytes, sha256_file
from kinlearn.geometry.rotations import wrap_angle

SCHEMA_VERSION = 1
DATASET_FORMAT = "kinlearn-dataset"
META_FILE = "meta.json"
MOTION_GLOB = "motion_*.safetensors"

REQUIRED_KEYS = (
    "format",
    "schema_version",
    "software_version",
    "robot_identity",
    "robot_config",
    "controls",
    "sample_period",
    "control_period",
    "rpy_convention",
    "seed",
    "motions_planned",
    "samples_per_motion",
    "noise",
    "excitation",
    "smoother",
    "motions",
    "motions_finished",
    "complete",
)


def motion_file_name(index: int) -> str:
    return f"motion_{index:04d}.safetensors"


class Dataset:
    """A validated dataset folder. Use :meth:`open`."""

    def __init__(self, path: Path, meta: dict) -> None:
        self.path = path
        self._meta = meta
        self._cache: dict[int, MotionRecord] = {}
        self._entries = {int(m["index"]): m for m in meta["motions"]}

    @classmethod
    def open(cls, path: str | Path) -> Dataset:
        path = Path(path)
        meta_path = path / META_FILE
        if not path.is_dir():
            raise DatasetError("dataset folder not found", file=path)
        if not meta_path.is_file():
            raise DatasetError(f"not a dataset folder (no {META_FILE})", file=path)
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise DatasetError(f"cannot read: {err}", file=meta_path) from None
        if not isinstance(meta, dict):
            raise DatasetError("expected a JSON object", file=meta_path)
        missing = [k for k in REQUIRED_KEYS if k not in meta]
        if missing:
            raise DatasetError(f"missing keys {missing}", file=meta_path)
        if meta["format"] != DATASET_FORMAT:
            raise DatasetError(f"not a kinlearn dataset ({meta['format']!r})", file=meta_path)
        if meta["schema_version"] != SCHEMA_VERSION:
            raise DatasetError(
                f"schema version {meta['schema_version']} (this kinlearn reads {SCHEMA_VERSION})",
                file=meta_path,
                field="schema_version",
            )
        if not isinstance(meta["motions"], list):
            raise DatasetError("expected a list", file=meta_path, field="motions")
        for i, entry in enumerate(meta["motions"]):
            if not isinstance(entry, dict) or not {"index", "file", "sha256"} <= set(entry):
                raise DatasetError(
                    "needs index, file and sha256", file=meta_path, field=f"motions.{i}"
                )
            file = path / entry["file"]
            if Path(entry["file"]).name != entry["file"]:
                raise DatasetError(
                    "file must be a plain name", file=meta_path, field=f"motions.{i}"
                )
            if not file.is_file():
                raise DatasetError("motion file listed in meta.json is missing", file=file)
            if sha256_file(file) != entry["sha256"]:
                raise DatasetError("checksum mismatch: the file was truncated or edited", file=file)
        return cls(path, meta)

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

    @cached_property
    def checksum(self) -> str:
        """SHA-256 over the motions' ``index:sha256`` lines, in index order."""
        lines = "".join(f"{i}:{self._entries[i]['sha256']}\n" for i in self.motion_indices)
        return sha256_bytes(lines.encode())

    # -- data -----------------------------------------------------------------------------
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
