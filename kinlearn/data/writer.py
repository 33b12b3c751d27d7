"""Writes a dataset folder one motion at a time, so a killed collection loses nothing.

Layout: ``meta.json`` + ``motion_NNNN.safetensors`` per finished motion (see
:mod:`kinlearn.data.dataset`). Every file is written atomically: a temporary file in the
same folder, ``fsync``, ``os.replace`` onto the final name, ``fsync`` of the folder
(:func:`kinlearn.fileio.write_atomic`).
A motion file is written first, then ``meta.json`` naming it with its SHA-256; a kill
between the two leaves a motion that meta does not list, which resume re-records
(deterministically the same bytes). A kill at any other moment leaves the previous,
complete ``meta.json`` and the motions it lists.

Nothing recorded is ever replaced silently: a damaged listed motion file is re-recorded
only with ``rerecord_damaged`` and an unlisted motion file whose bytes differ from the
re-recording is kept too; both are moved to ``damaged/`` first (:attr:`set_aside` lists
them; ``kinlearn collect`` prints them).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

from kinlearn import __version__
from kinlearn.data.dataset import META_FILE, MOTION_GLOB, Dataset, motion_file_name
from kinlearn.data.meta import (
    RAW_DIR,
    SCHEMA_VERSION,
    first_difference,
    raw_file_name,
    recording_json,
    recording_of,
    validate_meta,
    value_at,
)
from kinlearn.data.motion_record import MotionRecord
from kinlearn.errors import DatasetError
from kinlearn.fileio import json_text, sha256_bytes, write_atomic

log = logging.getLogger(__name__)

DAMAGED_DIR = "damaged"


@dataclass(frozen=True)
class SetAside:
    """A motion file moved to ``damaged/`` before its motion is recorded again."""

    index: int
    reason: str
    moved_to: Path | None  # None: the file was missing

    def note(self) -> str:
        kept = f"kept as {self.moved_to}" if self.moved_to else "no file to keep"
        return f"motion {self.index}: {self.reason}; {kept}; recording it again"


class DatasetWriter:
    """Creates, resumes or overwrites a dataset folder; appends finished motions."""

    def __init__(self, path: Path, meta: dict, set_aside: list[SetAside] | None = None) -> None:
        self.path = path
        self.meta = meta
        self.recording = recording_of(meta)
        #: motion files moved to damaged/ (by start() or write_motion())
        self.set_aside = list(set_aside or [])

    @classmethod
    def start(
        cls,
        path: str | Path,
        settings: dict,
        *,
        resume: bool = False,
        force: bool = False,
        rerecord_damaged: bool = False,
    ) -> DatasetWriter:
        """Open ``path`` for writing a dataset with ``settings`` (the meta without progress).

        Existing dataset: ``DatasetError`` unless ``resume`` (the recording settings must
        match; the finished motions are verified) or ``force`` (its dataset files are
        removed). ``rerecord_damaged`` (with ``resume``): a damaged listed motion file is
        moved to ``damaged/`` and its motion recorded again instead of refusing.
        """
        path = Path(path)
        if rerecord_damaged and not resume:
            raise DatasetError("--rerecord-damaged needs --resume", field="--rerecord-damaged")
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
            for f in [*motion_files, meta_path, *(path / RAW_DIR).glob(MOTION_GLOB)]:
                f.unlink(missing_ok=True)
            if motion_files or meta_path.exists():
                log.info("--force: removed the previous dataset in %s", path)
        elif meta_path.exists():
            if not resume:
                raise DatasetError(
                    "a dataset exists here: use --resume to continue it or --force to replace it",
                    file=path,
                )
            return cls._resume(path, settings, rerecord_damaged=rerecord_damaged)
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

    @classmethod
    def _resume(cls, path: Path, settings: dict, *, rerecord_damaged: bool) -> DatasetWriter:
        meta_path = path / META_FILE
        existing = Dataset.open(path, allow_damaged=True)  # meta.json must be valid
        if existing.meta["schema_version"] != SCHEMA_VERSION:
            raise DatasetError(
                f"a schema {existing.meta['schema_version']} dataset cannot be resumed by this "
                f"kinlearn (it writes schema {SCHEMA_VERSION}): record a new one (--force "
                "replaces it)",
                file=meta_path,
                field="schema_version",
            )
        old = recording_json(existing.meta, file=meta_path)
        new = recording_json(settings, file="the collector's settings")
        diff = first_difference(old, new)
        if diff is not None:
            raise DatasetError(
                f"cannot resume: the dataset was recorded with {value_at(old, diff)!r}, "
                f"this run has {value_at(new, diff)!r} (robot, seed, sizes, noise, smoother "
                "or calibration differ)",
                file=meta_path,
                field=diff,
            )
        if existing.damaged and not rerecord_damaged:
            index, err = next(iter(existing.damaged.items()))
            raise DatasetError(
                f"{err.message}: --rerecord-damaged moves it to {DAMAGED_DIR}/ and records "
                f"motion {index} again",
                file=err.file,
                field=err.field,
            )
        meta = dict(existing.meta)
        meta["software_version"] = __version__
        writer = cls(path, meta)
        if existing.damaged:
            for index, err in sorted(existing.damaged.items()):
                reason = (
                    err.message if err.file == str(path / motion_file_name(index)) else str(err)
                )
                writer._set_aside(index, reason)
            meta["motions"] = [m for m in meta["motions"] if m["index"] not in existing.damaged]
            writer._update_progress()
            writer._write_meta()
        return writer

    # -- progress ------------------------------------------------------------------
    @property
    def finished(self) -> set[int]:
        return {int(m["index"]) for m in self.meta["motions"]}

    def write_motion(self, record: MotionRecord, summary: dict) -> str:
        """Write one motion file, then the meta that lists it; returns its SHA-256."""
        from dataclasses import replace

        name = motion_file_name(record.index)
        data = replace(record, recording=self.recording).to_bytes()
        digest = sha256_bytes(data)
        target = self.path / name
        if record.index not in self.finished and target.exists():
            # Not listed: a kill between the motion and the meta (same bytes), or not ours.
            if target.read_bytes() != data:
                self._set_aside(record.index, "an unlisted motion file with other content")
        write_atomic(target, data)
        entry = {"index": record.index, "file": name, "sha256": digest, **summary}
        motions = [m for m in self.meta["motions"] if m["index"] != record.index]
        motions.append(entry)
        motions.sort(key=lambda m: m["index"])
        self.meta["motions"] = motions
        self._update_progress()
        self._write_meta()
        return digest

    def write_raw(self, index: int, data: bytes, *, readings: int, frames: int) -> str:
        """Write one motion's raw recording to ``raw/`` (a file there with other bytes is
        set aside first) and list it; the meta is written with the next motion. Bytes
        already there are listed without writing. Returns the SHA-256."""
        target = self.path / raw_file_name(index)
        target.parent.mkdir(exist_ok=True)
        if not (target.is_file() and target.read_bytes() == data):
            if target.exists():
                self._set_aside(index, "a raw recording with other content", source=target)
            write_atomic(target, data)
        digest = sha256_bytes(data)
        entry = {
            "index": index,
            "file": raw_file_name(index),
            "sha256": digest,
            "readings": readings,
            "frames": frames,
        }
        raw = [r for r in self.meta.get("raw") or [] if r["index"] != index]
        self.meta["raw"] = sorted([*raw, entry], key=lambda r: r["index"])
        return digest

    def _update_progress(self) -> None:
        self.meta["motions_finished"] = len(self.meta["motions"])
        self.meta["complete"] = len(self.meta["motions"]) >= self.meta["motions_planned"]

    def _set_aside(self, index: int, reason: str, *, source: Path | None = None) -> None:
        source = self.path / motion_file_name(index) if source is None else source
        kept = None
        if source.exists():
            folder = self.path / DAMAGED_DIR / source.parent.relative_to(self.path)
            folder.mkdir(parents=True, exist_ok=True)
            kept = folder / source.name
            k = 1
            while kept.exists():
                kept = folder / f"{source.name}.{k}"
                k += 1
            os.replace(source, kept)
        moved = SetAside(index, reason, kept)
        self.set_aside.append(moved)
        log.info("%s", moved.note())  # reported through set_aside (the CLI prints it)

    def _write_meta(self) -> None:
        validate_meta(self.meta, file=self.path / META_FILE)  # never write an invalid meta
        write_atomic(self.path / META_FILE, json_text(self.meta, indent=1, sort_keys=True).encode())
