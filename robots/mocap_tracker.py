"""A simulated motion-capture system: its own rate, clock, frame, latency, noise, outliers, gaps.

A marker body is fixed to the flange (``T_flange←marker``: 3–8 cm away, any rotation) and
the system reports its pose in its own world frame (``T_tracker←base``: metres away, any
rotation); both are drawn from ``seed`` (a fixed lab set-up). Frame ``k`` is captured at
``τ_k = k / rate`` on the tracker's clock, which runs against the robot's as

    τ = clock_offset + (1 + clock_drift) · t          (t: robot clock, s)

and is stamped on receipt, ``latency_k`` later on the same clock (``latency ±
latency_jitter``, uniform), as drivers that stamp on receipt do: the stamps carry the
latency. A frame reaches the reader (``read``/``read_since``) once the robot clock has
passed its capture instant plus its latency. Each frame adds Gaussian noise
(``noise.position_sigma`` m, ``noise.orientation_sigma`` rad as a random rotation vector
applied on the left); a fraction ``outlier_rate`` is off by ``outlier_distance`` (m, random
direction) and ``outlier_angle`` (rad, random axis), as after a marker swap; occlusions
start at ``gap_rate`` per second and last ``gap_duration`` s, their frames delivered
invalid (NaN), with their frame numbers, as an untracked rigid body is.

Every number a frame draws depends only on ``(noise.seed, frame number)``: draws are
made per block of :data:`BLOCK` frames from ``SeedSequence([seed, stream, block])``, so
what is read does not depend on when it is read, and a collector that reopens the robot
per motion with a per-motion noise seed and a running clock gets the same frames on a
resume. ``PoseSample.t`` is the stamp on the tracker's clock, ``seq`` the frame number and
``frame`` the tracker's frame id (``MocapOptions.frame``); ``own_clock`` is True.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pydantic import Field, model_validator

from kinlearn.hal.config import NoiseConfig, StrictModel
from kinlearn.hal.pose_sensor import PoseSensor
from kinlearn.hal.samples import PoseSample

#: Frames per block of random draws (about 34 s at 120 Hz).
BLOCK = 4096


def _range(lo: float, hi: float, *, what: str):
    return Field(default_factory=lambda: [lo, hi], min_length=2, max_length=2, description=what)


class MocapOptions(StrictModel):
    """The tracker's effects; each can be zeroed (a zero range or rate switches it off)."""

    frame: str = Field("tracker", min_length=1, description="frame id of the poses")
    rate: float = Field(120.0, gt=0, le=10000, description="Hz, frames on the tracker clock")
    clock_offset: float = Field(3.2, description="s, tracker clock at robot time 0")
    clock_drift: float = Field(3.0e-5, gt=-1e-2, lt=1e-2, description="tracker s per robot s − 1")
    latency: float = Field(0.008, ge=0, le=1, description="s, capture to stamp (mean)")
    latency_jitter: float = Field(0.002, ge=0, description="s, half-width of a uniform jitter")
    seed: int = Field(0, description="the set-up: tracker placement and marker mounting")
    base_distance: list[float] = _range(1.5, 3.0, what="m, tracker origin from the robot base")
    base_rotation: bool = Field(True, description="the tracker's frame is rotated (any way)")
    marker_offset: list[float] = _range(0.03, 0.08, what="m, marker from the flange")
    marker_rotation: bool = Field(True, description="the marker is rotated on the flange")
    outlier_rate: float = Field(0.003, ge=0, le=0.5, description="fraction of frames")
    outlier_distance: list[float] = _range(0.02, 0.05, what="m, an outlier's position error")
    outlier_angle: list[float] = _range(0.035, 0.17, what="rad, an outlier's rotation error")
    gap_rate: float = Field(0.05, ge=0, le=10, description="occlusions per second")
    gap_duration: list[float] = _range(0.1, 1.0, what="s, length of an occlusion")

    @model_validator(mode="after")
    def _ranges(self) -> MocapOptions:
        for key in (
            "base_distance",
            "marker_offset",
            "outlier_distance",
            "outlier_angle",
            "gap_duration",
        ):
            lo, hi = getattr(self, key)
            if not 0 <= lo <= hi:
                raise ValueError(f"{key} must be [low, high] with 0 <= low <= high")
        if self.latency_jitter > self.latency:
            raise ValueError("latency_jitter exceeds latency (a frame would arrive early)")
        if self.gap_duration[1] * self.rate > BLOCK // 2:
            raise ValueError("gap_duration too long for the tracker rate")
        return self


@dataclass(frozen=True)
class TrackerClock:
    """``τ = offset + (1 + drift) · t``: tracker clock against the robot clock (s)."""

    offset: float
    drift: float

    def to_tracker(self, t):
        return self.offset + (1.0 + self.drift) * np.asarray(t, dtype=np.float64)

    def to_robot(self, tau):
        return (np.asarray(tau, dtype=np.float64) - self.offset) / (1.0 + self.drift)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (a normalised Gaussian quaternion)."""
    from kinlearn.geometry.quaternions import matrix_from_quat

    q = rng.standard_normal(4)
    return matrix_from_quat(q / np.linalg.norm(q))


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def exp_so3(w: np.ndarray) -> np.ndarray:
    """``(N, 3)`` rotation vectors → ``(N, 3, 3)`` rotations (Rodrigues, series near 0)."""
    w = np.atleast_2d(w)
    a = np.linalg.norm(w, axis=1)
    small = a < 1e-4
    a2 = a * a
    safe = np.where(small, 1.0, a)
    s = np.where(small, 1.0 - a2 / 6.0, np.sin(safe) / safe)
    c = np.where(small, 0.5 - a2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return np.eye(3) + s[:, None, None] * K + c[:, None, None] * (K @ K)


@dataclass(frozen=True)
class MocapGeometry:
    """Where things are: ``base`` = T_tracker←base, ``marker`` = T_flange←marker (4x4)."""

    base: np.ndarray
    marker: np.ndarray

    @classmethod
    def draw(cls, options: MocapOptions) -> MocapGeometry:
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([options.seed, 7])))
        base = np.eye(4)
        rot = random_rotation(rng)  # drawn either way: switching one off keeps the others
        base[:3, :3] = rot if options.base_rotation else np.eye(3)
        base[:3, 3] = _unit(rng) * rng.uniform(*options.base_distance)
        marker = np.eye(4)
        rot = random_rotation(rng)
        marker[:3, :3] = rot if options.marker_rotation else np.eye(3)
        marker[:3, 3] = _unit(rng) * rng.uniform(*options.marker_offset)
        return cls(base, marker)

    def marker_in_tracker(self, P: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flange poses in the base frame ``(N, 3)``, ``(N, 3, 3)`` → marker in the tracker's."""
        Rb, pb = self.base[:3, :3], self.base[:3, 3]
        Rm, pm = self.marker[:3, :3], self.marker[:3, 3]
        P_marker = P + R @ pm
        return P_marker @ Rb.T + pb, Rb @ R @ Rm


class MarkerSource(Protocol):
    """What the tracker watches: a simulation with a robot clock and a marker."""

    clock: TrackerClock
    geometry: MocapGeometry

    @property
    def sim_time(self) -> float: ...

    def marker_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class _Block:
    """The draws of frames ``b·BLOCK … (b+1)·BLOCK − 1``."""

    latency: np.ndarray  # (B,) s
    noise: np.ndarray  # (B, 6) standard normal
    outlier: np.ndarray  # (B,) bool
    outlier_dp: np.ndarray  # (B, 3) m
    outlier_dw: np.ndarray  # (B, 3) rad (rotation vector)
    gaps: np.ndarray  # (G, 2) frame-number intervals [start, end) starting in this block
    occluded: np.ndarray  # (B,) bool, from the gaps of this block and the one before


class MocapTracker(PoseSensor):
    """``PoseSensor`` of the simulated motion-capture system (see the module docstring)."""

    #: frames kept for ``read_since`` (about 8 s at 120 Hz)
    HISTORY = 1024
    own_clock = True

    def __init__(
        self, source: MarkerSource, options: MocapOptions, noise: NoiseConfig, *, stream: int
    ) -> None:
        super().__init__()
        self.source = source
        self.options = options
        self.noise = noise
        self.stream = int(stream)
        self.clock = source.clock
        self._blocks: dict[int, _Block] = {}
        self._frames: deque[PoseSample] = deque(maxlen=self.HISTORY)
        self._next: int | None = None  # next frame number to generate

    @property
    def frame(self) -> str:
        """Frame id of the poses (``MocapOptions.frame``)."""
        return self.options.frame

    def restart(self) -> None:
        """Forget the frames made so far (the simulation's clock was set anew)."""
        self._frames.clear()
        self._next = None

    # -- random draws, per block of frame numbers ---------------------------------------------
    def _gaps(self, b: int, rng: np.random.Generator | None = None) -> np.ndarray:
        o = self.options
        if rng is None:
            rng = self._rng(b)
        count = rng.poisson(o.gap_rate * BLOCK / o.rate)
        starts = b * BLOCK + np.sort(rng.integers(0, BLOCK, count))
        lengths = np.maximum(1, np.round(rng.uniform(*o.gap_duration, count) * o.rate))
        return np.stack([starts, starts + lengths.astype(np.int64)], axis=1).reshape(-1, 2)

    def _rng(self, b: int) -> np.random.Generator:
        seq = np.random.SeedSequence([int(self.noise.seed) & 0xFFFFFFFF, self.stream, 11, b])
        return np.random.Generator(np.random.PCG64(seq))

    def _block(self, b: int) -> _Block:
        blk = self._blocks.get(b)
        if blk is not None:
            return blk
        o = self.options
        rng = self._rng(b)
        gaps = self._gaps(b, rng)
        latency = o.latency + o.latency_jitter * rng.uniform(-1.0, 1.0, BLOCK)
        noise = rng.standard_normal((BLOCK, 6))
        outlier = rng.random(BLOCK) < o.outlier_rate
        dirs = rng.standard_normal((BLOCK, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        axes = rng.standard_normal((BLOCK, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        dp = dirs * rng.uniform(*o.outlier_distance, BLOCK)[:, None]
        dw = axes * rng.uniform(*o.outlier_angle, BLOCK)[:, None]
        k = b * BLOCK + np.arange(BLOCK)
        occluded = np.zeros(BLOCK, dtype=bool)
        if b == 0:
            before = np.zeros((0, 2), dtype=np.int64)
        else:
            before = self._blocks[b - 1].gaps if b - 1 in self._blocks else self._gaps(b - 1)
        for start, end in np.concatenate([before, gaps]):
            occluded |= (k >= start) & (k < end)
        blk = _Block(latency, noise, outlier & ~occluded, dp, dw, gaps, occluded)
        self._blocks[b] = blk
        for old in [j for j in self._blocks if j < b - 2]:
            del self._blocks[old]
        return blk

    def _draws(self, k0: int, k1: int) -> dict[str, np.ndarray]:
        """The draws of frames ``k0 … k1 − 1`` (slices when they sit in one block)."""
        cols = ("latency", "noise", "outlier", "outlier_dp", "outlier_dw", "occluded")
        parts: dict[str, list] = {c: [] for c in cols}
        k = k0
        while k < k1:
            b = k // BLOCK
            blk = self._block(b)
            end = min(k1, (b + 1) * BLOCK)
            for c in cols:
                parts[c].append(getattr(blk, c)[k - b * BLOCK : end - b * BLOCK])
            k = end
        return {c: v[0] if len(v) == 1 else np.concatenate(v) for c, v in parts.items()}

    # -- frames ------------------------------------------------------------------------------
    def capture_time(self, k) -> np.ndarray:
        """Robot-clock instant frame ``k`` is captured."""
        return self.clock.to_robot(np.asarray(k, dtype=np.float64) / self.options.rate)

    def _generate(self) -> None:
        """Make every frame that has reached the reader by now (robot clock)."""
        o = self.options
        now = float(self.source.sim_time)
        newest = math.floor(o.rate * float(self.clock.to_tracker(now)))  # captured by now
        if self._next is None:
            # the system was running before: start a few frames back (the arm was at rest)
            self._next = max(1, newest - 4)
        if newest < self._next:
            return
        k0, k1 = self._next, newest + 1
        draws = self._draws(k0, k1)
        k = np.arange(k0, k1, dtype=np.int64)
        t_capture = self.capture_time(k)
        ready = t_capture + draws["latency"] / (1.0 + o.clock_drift) <= now + 1e-12
        n = len(k) if ready.all() else int(np.argmin(ready))  # frames arrive in order
        if n == 0:
            return
        k, t_capture = k[:n], t_capture[:n]
        draws = {c: v[:n] for c, v in draws.items()}
        P, R = self.source.marker_at(t_capture)
        sp, sr = self.noise.position_sigma, self.noise.orientation_sigma
        P = P + sp * draws["noise"][:, :3]
        if sr:
            R = exp_so3(sr * draws["noise"][:, 3:]) @ R
        out = draws["outlier"]
        if out.any():
            P[out] += draws["outlier_dp"][out]
            R[out] = exp_so3(draws["outlier_dw"][out]) @ R[out]
        occluded = draws["occluded"]
        stamps = k / o.rate + draws["latency"]
        nan_p, nan_r = np.full(3, np.nan), np.full((3, 3), np.nan)
        for j in range(n):
            gap = bool(occluded[j])
            self._frames.append(
                PoseSample(
                    t=float(stamps[j]),
                    position=nan_p if gap else P[j],
                    rotation=nan_r if gap else R[j],
                    valid=not gap,
                    seq=int(k[j]),
                    frame=self.options.frame,
                )
            )
        self._next = int(k[-1]) + 1

    def _read(self) -> PoseSample:
        self._generate()
        if not self._frames:
            raise RuntimeError("no tracker frame has arrived yet")
        return self._frames[-1]

    def _read_since(self, seq: int) -> list[PoseSample]:
        self._generate()
        out = []
        for f in reversed(self._frames):  # newest first; frames are in seq order
            if f.seq <= seq:
                break
            out.append(f)
        out.reverse()
        return out

    # -- evaluation only ------------------------------------------------------------------
    def truth_of(self, k) -> dict[str, np.ndarray]:
        """What frames ``k`` really are (tests and benchmarks): capture instants (robot
        clock), latency, outlier and occlusion flags."""
        k = np.atleast_1d(np.asarray(k, dtype=np.int64))
        draws = [self._draws(int(j), int(j) + 1) for j in k]
        return {
            "t_capture": self.capture_time(k),
            "latency": np.array([d["latency"][0] for d in draws]),
            "outlier": np.array([d["outlier"][0] for d in draws]),
            "occluded": np.array([d["occluded"][0] for d in draws]),
        }
