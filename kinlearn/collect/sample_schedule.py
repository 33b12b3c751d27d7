"""When a motion's commands are streamed and its readings taken: the sample schedule.

An excitation motion is a command per control tick, ``r`` ticks between samples (path
time ``k·T_s``). For most robots the stream *is* the motion and the readings come every
``stride = r / m`` ticks (``m`` per sample). For a **quasi-static** robot (a continuum
robot: its kinematics are its settled shapes, ``RobotConfig.quasi_static``) the
collector waits: every sample's command is held ``hold`` ticks (the settle wait) before
the sample is taken, so the stream is

    θ_0 × hold,  then for k = 1 … N−1:  the r path ticks from sample k−1 to k,  θ_k × hold

(``hold + (N−1)(r + hold)`` ticks, sample ``k`` at tick ``hold + k(r + hold)``). Robot
time then runs ``(r + hold)·T_c`` per sample; the dataset's ``t`` stays path time ``k·T_s``
(rates are taken along the path, across the settled samples), and every sample records
its robot-clock instant. The readings keep coming every ``stride`` ticks through moves and
holds (the own-clock tracker's time alignment needs the moves); a sample's tip speed is
measured on the readings of the settled window (:meth:`hold_rows`), and the sample's
values are their means there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SampleSchedule:
    samples: int  # N
    ticks_per_sample: int  # r, path ticks between samples
    stride: int  # ticks between readings
    hold: int = 0  # ticks each sample's command is held before it is taken

    @classmethod
    def plain(cls, samples: int, ticks_per_sample: int, readings_per_sample: int):
        return cls(samples, ticks_per_sample, ticks_per_sample // readings_per_sample)

    @classmethod
    def settled(cls, samples: int, ticks_per_sample: int, hold: int, *, min_hold_readings=15):
        """Readings as often as divides both the moves and the holds, with at least
        ``min_hold_readings`` in a hold's last half (else every tick)."""
        g = math.gcd(ticks_per_sample, hold)
        stride = max(
            [d for d in range(1, g + 1) if g % d == 0 and (hold // 2) // d >= min_hold_readings]
            or [1]
        )
        return cls(samples, ticks_per_sample, stride, hold)

    @property
    def quasi_static(self) -> bool:
        return self.hold > 0

    @property
    def period(self) -> int:
        """Stream ticks per sample."""
        return self.ticks_per_sample + self.hold

    @property
    def readings_per_sample(self) -> int:
        return self.period // self.stride

    @property
    def num_ticks(self) -> int:
        return self.hold + (self.samples - 1) * self.period + 1

    @property
    def num_readings(self) -> int:
        """Readings on the grid, the first at tick 0."""
        return (self.num_ticks - 1) // self.stride + 1

    def sample_rows(self) -> np.ndarray:
        """Indices of the sample instants on the reading grid, ``(N,)``."""
        return (self.hold + np.arange(self.samples) * self.period) // self.stride

    def hold_rows(self) -> list[np.ndarray]:
        """Per sample, the reading-grid rows of its *settled window*: from half the hold to a
        quarter of the hold before the sample instant (empty: no hold). The quarter at the
        end is a guard: an own-clock tracker's estimated shift carries the robot's response
        lag (tens of ms, :mod:`kinlearn.collect.time_alignment`), so the window must not
        reach the next move."""
        if not self.quasi_static:
            return [np.zeros(0, dtype=np.int64)] * self.samples
        first = (self.hold // 2) // self.stride
        last = max(1, (self.hold // 4) // self.stride)
        return [np.arange(r - first, r - last + 1) for r in self.sample_rows()]

    def stream(self, theta: np.ndarray) -> np.ndarray:
        """The commands ``(num_ticks, n)`` from the motion's path commands ``((N−1)r+1, n)``."""
        if not self.quasi_static:
            return theta
        r, hold = self.ticks_per_sample, self.hold
        parts = [np.repeat(theta[:1], hold, axis=0), theta[:1]]
        for k in range(1, self.samples):
            parts.append(theta[(k - 1) * r + 1 : k * r + 1])
            parts.append(np.repeat(theta[k * r : k * r + 1], hold, axis=0))
        out = np.concatenate(parts)
        assert out.shape[0] == self.num_ticks
        return out

    def to_dict(self) -> dict:
        return {
            "ticks_per_sample": self.ticks_per_sample,
            "hold_ticks": self.hold,
            "reading_stride_ticks": self.stride,
        }


def tip_speed(times: np.ndarray, position: np.ndarray, valid: np.ndarray, rows) -> np.ndarray:
    """``(N,)`` m/s: per sample the norm of the least-squares slope of the tip position over
    its rows (``hold_rows``; NaN unless all of at least 3 are valid)."""
    out = np.full(len(rows), np.nan)
    for k, idx in enumerate(rows):
        if idx.size < 3 or not valid[idx].all():
            continue
        t = times[idx] - times[idx].mean()
        p = position[idx] - position[idx].mean(axis=0)
        out[k] = float(np.linalg.norm(t @ p / (t @ t)))
    return out
