"""Writes a dataset folder one motion at a time, so a killed collection loses nothing.

Layout: ``meta.json`` + ``motion_NNNN.safetensors`` per finished motion (see
:mod:`kinlearn.data.dataset`). Every file is written atomically: a temporary file in the
same folder, ``fsync``, ``os.replace`` onto the final name, ``fsync`` of the folder
(:func:`kinlearn.fileio.write_atomic`).
A motion file is written first, then ``meta.json`` naming it with its SHA-256; a kill
between the two leaves a motion that meta does not list, which resume re-records
(deterministically the same bytes). A kill at any other moment leaves the previous,
complete ``meta.json`` and the motions it lists.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from kinlearn import __version__
from kinlearn.data.dataset import META_FILE, MOTION_GLOB, Dataset, motion_file_name
from kinlearn.data.motion_record import MotionRecord
from kinlearn.errors import DatasetError
from kinlearn.fileio import json_text, sha256_bytes, write_atomic

log = logging.getLogger(__name__)

#: meta keys that may differ between the run that started a dataset and one resuming it
#: (the calibration is compared by its σ values, not by where the file lies).
UNCOMPARED_KEYS = (
    "motions",
    "motions_finished",
    "complete",
    "software_version",
    "calibration_file",
)


def _first_difference(a, b, prefix: str = "") -> str | None:
    """Dotted path of the first difference between two JSON-like values."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if key not in a or key not in b:
                return f"{prefix}{key}"
            diff = _first_difference(a[key], b[key], f"{prefix}{key}.")
            if diff:
                return diff
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            diff = _first_difference(x, y, f"{prefix}{i}.")
            if diff:
                return diff
        return None
    return None if a == b else prefix.rstrip(".") or "(root)"


class DatasetWriter:
    """Creates, resumes or overwrites a dataset folder; appends finished motions."""

    def __init__(self, path: Path, meta: dict) -> None:
        self.path = path
        self.meta = meta

    @classmethod
    def start(
        cls, path: str | Path, settings: dict, *, resume: bool = False, force: bool = False
    ) -> DatasetWriter:
        """Open ``path`` for writing a dataset with ``settings`` (the meta without progress).

        Existing dataset: ``DatasetError`` unless ``resume`` (settings must match; the
        finished motions are verified) or ``force`` (its dataset files are removed).
        """
        path = Path(path)
        if path.exists() and not path.is_dir():
            raise DatasetError("exists and is not a folder", file=path)
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise DatasetError(
                f"cannot create the output folder: {err.strerror}", file=path
            ) from None
        probe = path / f".write-test-{os.getpid()}"
        try:
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as err:
            raise DatasetError(
                f"output folder is not writable: {err.strerror}", file=path
            ) from None
        meta_path = path / META_FILE
        motion_files = sorted(path.glob(MOTION_GLOB))
        for tmp in [*path.glob(".*.tmp-*"), *path.glob(".write-test-*")]:  # a killed writer's
            tmp.unlink(missing_ok=True)
        if force:
            for f in [*motion_files, meta_path]:
                f.unlink(missing_ok=True)
            if motion_files or meta_path.exists():
                log.info("--force: removed the previous dataset in %s", path)
        elif meta_path.exists():
            if not resume:
                raise DatasetError(
                    "a dataset exists here: use --resume to continue it or --force to replace it",
                    file=path,
                )
            existing = Dataset.open(path)  # verifies checksums of the finished motions
            old = {k: v for k, v in existing.meta.items() if k not in UNCOMPARED_KEYS}
            new = {k: v for k, v in settings.items() if k not in UNCOMPARED_KEYS}
            diff = _first_difference(old, new)
            if diff is not None:
                raise DatasetError(
                    "cannot resume: the dataset was recorded with different settings "
                    "(robot, seed, sizes, noise, smoother or calibration)",
                    file=meta_path,
                    field=diff,
                )
            meta = dict(existing.meta)
            meta["software_version"] = __version__
            return cls(path, meta)
        elif motion_files:
            raise DatasetError(
                f"holds motion files but no {META_FILE}: use --force to replace them", file=path
            )
        meta = {
            **settings,
            "software_version": __version__,
            "motions": [],
            "motions_finished": 0,
            "complete": False,
        }
        writer = cls(path, meta)
        writer._write_meta()
        return writer

    # -- progress ------------------------------------------------------------------
    @property
    def finished(self) -> set[int]:
        return {int(m["index"]) for m in self.meta["motions"]}

    def write_motion(self, record: MotionRecord, summary: dict) -> str:
        """Write one motion file, then the meta that lists it; returns its SHA-256."""
        name = motion_file_name(record.index)
        data = record.to_bytes()
        digest = sha256_bytes(data)
        write_atomic(self.path / name, data)
        entry = {"index": record.index, "file": name, "sha256": digest, **summary}
        motions = [m for m in self.meta["motions"] if m["index"] != record.index]
        motions.append(entry)
        motions.sort(key=lambda m: m["index"])
        self.meta["motions"] = motions
        self.meta["motions_finished"] = len(motions)
        self.meta["complete"] = len(motions) >= self.meta["motions_planned"]
        self._write_meta()
        return digest

    def _write_meta(self) -> None:
        write_atomic(self.path / META_FILE, json_text(self.meta, indent=1, sort_keys=True).encode())
