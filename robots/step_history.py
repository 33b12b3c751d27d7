"""``StepHistory``: the recent past of a simulation, one row per MuJoCo step.

A tracker on its own clock (:mod:`kinlearn.robots.mocap_tracker`) asks where the robot was
at instants between the simulator's steps, and some time back. The dynamic robots
(``iiwa14-lab``, ``softtendon``) keep one row per step (``(qpos, qvel)``, or the tip pose)
in a ring buffer of ``history`` seconds and interpolate between the two rows around an
instant. Row ``k`` is the state at ``t0 + k·dt``; before ``t0`` the robot was at rest where
it started (the first row). An instant after the newest row, or older than the buffer
keeps, is a ``ValueError``.
"""

from __future__ import annotations

import math

import numpy as np


class StepHistory:
    """A ring buffer of ``width`` floats per step of ``dt`` seconds, ``seconds`` long."""

    def __init__(self, *, width: int, dt: float, seconds: float, t0: float) -> None:
        self.dt = float(dt)
        self.length = int(math.ceil(seconds / self.dt)) + 1
        self.rows = np.empty((self.length, width))
        self.t0 = float(t0)
        self.steps = 0  # steps since t0: the newest row is row `steps`

    def restart(self, t0: float) -> np.ndarray:
        """Start anew at ``t0`` (the robot placed at rest); the first row, to fill."""
        self.t0, self.steps = float(t0), 0
        return self.rows[0]

    def next_row(self) -> np.ndarray:
        """The row of the next step (one ``dt`` later), to fill."""
        self.steps += 1
        return self.rows[self.steps % self.length]

    @property
    def now(self) -> float:
        """The newest row's instant."""
        return self.t0 + self.steps * self.dt

    def bracket(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(a, b, s, h)`` for instants ``t``: the rows before and after each instant, the
        fraction ``s ∈ [0, 1]`` between them (column), and ``h`` the time between them
        (``dt``, or 0 where both are the same row: at rest before ``t0``, or the newest)."""
        t = np.asarray(t, dtype=np.float64)
        x = (t - self.t0) / self.dt
        newest = self.steps
        oldest = max(0, newest - self.length + 1)
        if np.any(x > newest + 1e-6):
            raise ValueError(
                f"instant {t.max():.6f} s is after the simulation time {self.now:.6f} s"
            )
        if oldest > 0 and np.any(x < oldest - 1e-9):
            raise ValueError("instant older than the kept history (backend_options.history)")
        x = np.clip(x, 0.0, newest)
        i0 = np.minimum(np.floor(x).astype(np.int64), max(newest - 1, 0))
        i1 = np.minimum(i0 + 1, newest)
        a, b = self.rows[i0 % self.length], self.rows[i1 % self.length]
        return a, b, (x - i0)[:, None], self.dt * (i1 > i0)[:, None]
