"""One recorded motion: raw and smoothed columns side by side, stored as safetensors.

Per sample ``k`` (``N`` samples, ``n`` controls), arrays are float64 unless noted:

===================  ========  ==========================================================
``t``                (N,)      sample instant, s from the motion's first sample
``theta_raw``        (N, n)    measured controls (NaN where ``theta_valid`` is False)
``theta_valid``      (N,)      bool: a valid joint reading was merged onto this sample
``position_raw``     (N, 3)    measured tip position, m (NaN where ``pose_valid`` False)
``rpy_raw``          (N, 3)    measured roll, pitch, yaw (ZYX), rad
``pose_valid``       (N,)      bool
``align_theta``      (N,)      reading time − sample instant, s (NaN: no reading)
``align_pose``       (N,)      same for the pose reading
``theta_cmd``        (N, n)    commanded controls at the sample instant
``dtheta_cmd``       (N, n)    commanded velocity × sample period (exact, from Ruckig)
``theta``            (N, n)    RTS-smoothed controls
``position``         (N, 3)    smoothed tip position
``rpy``              (N, 3)    smoothed angles (from the smoothed quaternion), in (−π, π]
``dtheta``           (N, n)    smoothed rate × sample period (the paper's Δθ)
``dposition``        (N, 3)    smoothed ΔP
``drpy``             (N, 3)    smoothed ΔRPY: E(rpy)⁻¹ ω × sample period, ω from q and q̇
``q_theta``          (n,)      white-jerk spectral density the smoother used per channel
``q_pose``           (7,)      same for x, y, z and the quaternion w, x, y, z
``robot_time``       (N,)      the sample's instant on the robot clock, s (waits included)
``tip_speed``        (N,)      m/s, how settled: a quasi-static robot's tip speed over the
                               settle wait's last half; else the smoothed tip speed
===================  ========  ==========================================================

Format 3 (dataset schema 4) added ``robot_time`` and ``tip_speed``; a format 1 or 2 file
reads with them NaN (not recorded).

The file is safetensors (no pickle; deterministic bytes for the same content, so a
resumed collection reproduces an uninterrupted one byte for byte). Its header holds the
motion's index and (format 2, dataset schema 2) ``recording``: a copy of the dataset's
recording settings, robot identity included (:mod:`kinlearn.data.meta`), so a motion
file says on its own which robot and settings it was recorded with.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import safetensors.numpy
from safetensors import SafetensorError

from kinlearn.errors import DatasetError

RECORD_FORMAT = "kinlearn-motion/3"
#: formats read: 1 (dataset schema 1, no recording copy), 2 (schemas 2, 3) and 3
READABLE_FORMATS = ("kinlearn-motion/1", "kinlearn-motion/2", RECORD_FORMAT)
#: arrays format 3 added (NaN when an older file is read)
_ADDED_IN_3 = ("robot_time", "tip_speed")

_PER_SAMPLE_N = ("theta_raw", "theta_cmd", "dtheta_cmd", "theta", "dtheta")
_PER_SAMPLE_3 = ("position_raw", "rpy_raw", "position", "rpy", "dposition", "drpy")
_PER_SAMPLE_1 = ("t", "align_theta", "align_pose", "robot_time", "tip_speed")
_BOOL = ("theta_valid", "pose_valid")


@dataclass(frozen=True)
class MotionRecord:
    index: int
    t: np.ndarray
    theta_raw: np.ndarray
    theta_valid: np.ndarray
    position_raw: np.ndarray
    rpy_raw: np.ndarray
    pose_valid: np.ndarray
    align_theta: np.ndarray
    align_pose: np.ndarray
    theta_cmd: np.ndarray
    dtheta_cmd: np.ndarray
    theta: np.ndarray
    position: np.ndarray
    rpy: np.ndarray
    dtheta: np.ndarray
    dposition: np.ndarray
    drpy: np.ndarray
    q_theta: np.ndarray
    q_pose: np.ndarray
    robot_time: np.ndarray
    tip_speed: np.ndarray
    #: the dataset's recording settings (None: a format-1 file, or not yet written)
    recording: dict | None = field(default=None, compare=False, repr=False)

    @property
    def num_samples(self) -> int:
        return int(self.t.shape[0])

    @property
    def valid(self) -> np.ndarray:
        """Both the joint and the pose reading of the sample are valid."""
        return self.theta_valid & self.pose_valid

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in _ARRAYS}

    def to_bytes(self) -> bytes:
        if self.recording is None:
            raise ValueError("a motion is written with its recording settings")
        tensors = {k: np.ascontiguousarray(v) for k, v in self.arrays().items()}
        # One metadata key, its JSON with sorted keys: safetensors keeps metadata in a hash
        # map whose key order changes between processes, and the bytes must not (resume ==
        # uninterrupted).
        head = {"format": RECORD_FORMAT, "index": self.index, "recording": self.recording}
        meta = {"kinlearn": json.dumps(head, sort_keys=True, allow_nan=False)}
        return safetensors.numpy.save(tensors, metadata=meta)

    @staticmethod
    def read_header(data: bytes, *, file: str | Path) -> dict:
        """The ``kinlearn`` header of a motion file's bytes: format, index, recording."""
        try:
            (size,) = struct.unpack("<Q", data[:8])
            if size > len(data) - 8:
                raise ValueError("header longer than the file")
            header = json.loads(data[8 : 8 + size])
            meta = json.loads(header.get("__metadata__", {}).get("kinlearn", "{}"))
        except (ValueError, struct.error, UnicodeDecodeError, AttributeError) as err:
            raise DatasetError(f"not a readable motion file ({err})", file=file) from None
        if not isinstance(meta, dict) or meta.get("format") not in READABLE_FORMATS:
            got = meta.get("format") if isinstance(meta, dict) else None
            raise DatasetError(f"unknown motion format {got!r}", file=file)
        if type(meta.get("index")) is not int:
            raise DatasetError("motion header has no index", file=file)
        return meta

    @classmethod
    def from_bytes(cls, data: bytes, *, file: str | Path) -> MotionRecord:
        meta = cls.read_header(data, file=file)
        try:
            tensors = safetensors.numpy.load(data)
        except (SafetensorError, ValueError) as err:
            raise DatasetError(f"not a readable motion file ({err})", file=file) from None
        names = list(_ARRAYS)
        if meta["format"] != RECORD_FORMAT and "t" in tensors:
            for key in _ADDED_IN_3:
                tensors.setdefault(key, np.full(tensors["t"].shape, np.nan))
        missing = [k for k in names if k not in tensors]
        if missing:
            raise DatasetError(f"missing arrays {missing}", file=file)
        N = tensors["t"].shape[0]
        n = tensors["theta_raw"].shape[1] if tensors["theta_raw"].ndim == 2 else -1
        expect = {k: (N, n) for k in _PER_SAMPLE_N}
        expect |= {k: (N, 3) for k in _PER_SAMPLE_3}
        expect |= {k: (N,) for k in _PER_SAMPLE_1 + _BOOL}
        expect |= {"q_theta": (n,), "q_pose": (7,)}
        for key, shape in expect.items():
            if tensors[key].shape != shape:
                raise DatasetError(
                    f"array {key} has shape {tensors[key].shape}, expected {shape}", file=file
                )
            want = np.bool_ if key in _BOOL else np.float64
            if tensors[key].dtype != want:
                raise DatasetError(f"array {key} has dtype {tensors[key].dtype}", file=file)
        return cls(
            index=meta["index"], recording=meta.get("recording"), **{k: tensors[k] for k in names}
        )


_ARRAYS = tuple(f.name for f in fields(MotionRecord) if f.name not in ("index", "recording"))
