"""One motion's raw readings from a robot with an own-clock tracker, as safetensors.

A motion-capture tracker's clock is estimated over the whole collection
(:mod:`kinlearn.collect.time_alignment`), so the collector first records every motion's
raw readings, then aligns, then smooths. This file is that first step's output,
``raw/motion_<i>.safetensors`` in the dataset folder, kept so the alignment can be redone:

=====================  ========  ========================================================
``t``                  (M,)      joint reading instants, robot clock (s)
``theta``              (M, n)    joint readings (NaN where invalid)
``theta_valid``        (M,)      bool
``align_theta``        (M,)      reading time − instant (s; NaN: no reading)
``frame_stamp``        (F,)      tracker frames' stamps, tracker clock (s)
``frame_seq``          (F,)      int64, frame numbers
``frame_valid``        (F,)      bool (False: occluded, values NaN)
``frame_position``     (F, 3)    m, in the tracker's frame
``frame_quaternion``   (F, 4)    unit ``[w, x, y, z]``
``theta_cmd``          (N, n)    commanded controls at the N sample instants
``dtheta_cmd``         (N, n)    commanded velocity × sample period
=====================  ========  ========================================================

The joint readings are on the reading grid ``t_0 + k·T_s/m`` (``m`` readings per sample);
sample ``j`` is reading ``j·m``.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import safetensors.numpy
from safetensors import SafetensorError

from kinlearn.data.meta import RAW_DIR, raw_file_name
from kinlearn.errors import DatasetError

RAW_FORMAT = "kinlearn-raw-motion/1"

_FLOAT = ("t", "theta", "align_theta", "frame_stamp", "frame_position", "frame_quaternion")
_FLOAT += ("theta_cmd", "dtheta_cmd")
_BOOL = ("theta_valid", "frame_valid")
_INT = ("frame_seq",)


__all__ = ["RAW_DIR", "RAW_FORMAT", "RawMotion", "raw_file_name"]


@dataclass(frozen=True)
class RawMotion:
    index: int
    t: np.ndarray
    theta: np.ndarray
    theta_valid: np.ndarray
    align_theta: np.ndarray
    frame_stamp: np.ndarray
    frame_seq: np.ndarray
    frame_valid: np.ndarray
    frame_position: np.ndarray
    frame_quaternion: np.ndarray
    theta_cmd: np.ndarray
    dtheta_cmd: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.frame_stamp.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "index"}

    def to_bytes(self, *, recording: dict | None = None) -> bytes:
        tensors = {k: np.ascontiguousarray(v) for k, v in self.arrays().items()}
        meta = {"format": RAW_FORMAT, "index": self.index}
        if recording is not None:
            meta["recording"] = recording
        # one metadata key: safetensors' metadata order is not stable between processes
        payload = json.dumps(meta, sort_keys=True, allow_nan=False)
        return safetensors.numpy.save(tensors, metadata={"kinlearn": payload})

    @classmethod
    def from_bytes(cls, data: bytes, *, file: str | Path) -> tuple[RawMotion, dict]:
        """The record and its metadata (``recording`` if it was written with one)."""
        try:
            tensors = safetensors.numpy.load(data)
            (size,) = struct.unpack("<Q", data[:8])
            header = json.loads(data[8 : 8 + size])
            meta = json.loads(header.get("__metadata__", {}).get("kinlearn", "{}"))
        except (SafetensorError, ValueError, struct.error, UnicodeDecodeError) as err:
            raise DatasetError(f"not a readable raw motion file ({err})", file=file) from None
        if meta.get("format") != RAW_FORMAT:
            raise DatasetError(f"unknown raw motion format {meta.get('format')!r}", file=file)
        names = [f.name for f in fields(cls) if f.name != "index"]
        missing = [k for k in names if k not in tensors]
        if missing:
            raise DatasetError(f"missing arrays {missing}", file=file)
        for key in names:
            want = np.bool_ if key in _BOOL else np.int64 if key in _INT else np.float64
            if tensors[key].dtype != want:
                raise DatasetError(f"array {key} has dtype {tensors[key].dtype}", file=file)
        M, F = tensors["t"].shape[0], tensors["frame_stamp"].shape[0]
        for key, n in (("theta", M), ("theta_valid", M), ("align_theta", M)):
            if tensors[key].shape[0] != n:
                raise DatasetError(
                    f"array {key} has {tensors[key].shape[0]} rows, not {M}", file=file
                )
        for key in ("frame_seq", "frame_valid", "frame_position", "frame_quaternion"):
            if tensors[key].shape[0] != F:
                raise DatasetError(f"array {key} has {tensors[key].shape[0]} rows", file=file)
        return cls(index=int(meta.get("index", -1)), **tensors), meta
