"""Random smooth excitation motions within every limit: Ruckig-connected random waypoints.

Why waypoints and not the paper's sum of cosines: cosines min-max scaled to the full
joint range break the iiwa14's velocity limits (FACTS.md) and, once time-scaled to
fit, no longer have a known acceleration or jerk bound without a search. Connecting
random targets with Ruckig's jerk-limited, time-optimal profiles gives

- every position, velocity, acceleration and jerk limit by construction
  (the limits are scaled by ``limit_scale`` < 1 for margin). The acceleration and jerk
  used are further capped so full speed takes at least ``ramp_time`` (1 s) and full
  acceleration ``ramp_time / 2``: the robot's own acceleration limits (8.6 rad/s² on
  the iiwa14) change the velocity by 0.8 rad/s within one 100 ms sample, which no
  rate estimate at that sample period can follow; the paper's cosines (≤ 0.25 Hz)
  were band-limited too;
- full range coverage: targets are drawn uniformly over ``[lower, upper]`` shrunk by
  ``margin`` of the range at each end;
- exact contact checks: segments are *phase synchronized* rest-to-rest motions, so in
  control space each segment is the straight line between two waypoints whatever its
  timing. The line is checked (MuJoCo contacts, optional workspace box) at a step of
  at most ``check_step`` per control before the segment is accepted, and so is the
  line back to home from the new waypoint, so the final return is contact-free too.

A motion of ``N`` samples lasts ``T = (N − 1)·T_s``. It starts at rest at home and
ends at rest at home at exactly ``T`` (the last segment uses Ruckig's
``minimum_duration``): those are the ramps from and back to home. Each segment runs at
a random fraction in ``[speed_min, 1]`` of the scaled velocity limit so rates vary.

Determinism: motion ``i`` of seed ``s`` draws from ``SeedSequence([s, i])`` only, so a
motion is the same whether or not earlier motions were generated in this process.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory

from kinlearn.errors import ConfigError, RuntimeFailure
from kinlearn.hal.description import RobotDescription

log = logging.getLogger(__name__)

#: ``free(theta (N, n)) -> (N,) bool``: True where a configuration is allowed.
FreeCheck = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class ExcitationSettings:
    """How motions are generated (stored in the dataset's meta)."""

    samples_per_motion: int
    sample_period: float
    control_period: float
    limit_scale: float = 0.95
    ramp_time: float = 1.0
    margin: float = 0.02
    speed_min: float = 0.5
    check_step: float = 0.02
    max_attempts: int = 60

    def to_dict(self) -> dict:
        return {
            "method": "ruckig phase-synchronized rest-to-rest segments between random waypoints",
            "samples_per_motion": self.samples_per_motion,
            "sample_period": self.sample_period,
            "control_period": self.control_period,
            "limit_scale": self.limit_scale,
            "ramp_time": self.ramp_time,
            "margin": self.margin,
            "speed_min": self.speed_min,
            "check_step": self.check_step,
            "max_attempts": self.max_attempts,
        }


@dataclass(frozen=True)
class ExcitationMotion:
    """One motion: commands at every control tick ``k·T_c``, ``k = 0 … K``.

    ``theta[0]`` is home; ``theta[K]`` is home at ``t = (N − 1)·T_s``. ``velocity`` and
    ``acceleration`` are Ruckig's exact values at the same ticks.
    """

    index: int
    control_period: float
    ticks_per_sample: int
    theta: np.ndarray  # (K+1, n)
    velocity: np.ndarray  # (K+1, n)
    acceleration: np.ndarray  # (K+1, n)
    waypoints: np.ndarray  # (W, n), home first and last

    @property
    def num_ticks(self) -> int:
        return int(self.theta.shape[0])

    @property
    def sample_theta(self) -> np.ndarray:
        """Commands at the sample instants, ``(N, n)``."""
        return self.theta[:: self.ticks_per_sample]

    @property
    def sample_velocity(self) -> np.ndarray:
        return self.velocity[:: self.ticks_per_sample]

    def coverage(self, description: RobotDescription) -> np.ndarray:
        """Fraction of each control's range the commands span, ``(n,)``."""
        return range_coverage(self.theta, description)


def range_coverage(theta: np.ndarray, description: RobotDescription) -> np.ndarray:
    """``(max − min) / (upper − lower)`` per control over the rows of ``theta``."""
    theta = np.asarray(theta, dtype=np.float64)
    span = np.nanmax(theta, axis=0) - np.nanmin(theta, axis=0)
    return span / (description.upper - description.lower)


class Excitation:
    """Generates seeded random excitation motions for one robot.

    ``free`` (optional) rejects configurations in contact or outside the workspace box;
    see :class:`kinlearn.contact_checker.ContactChecker`.
    """

    def __init__(
        self,
        description: RobotDescription,
        settings: ExcitationSettings,
        *,
        seed: int = 0,
        free: FreeCheck | None = None,
    ) -> None:
        self.description = description
        self.settings = settings
        self.seed = int(seed)
        self.free = free
        ratio = settings.sample_period / settings.control_period
        self.ticks_per_sample = round(ratio)
        if self.ticks_per_sample < 1 or abs(ratio - self.ticks_per_sample) > 1e-6:
            raise ConfigError("sample_period must be a whole multiple of control_period")
        s = settings.limit_scale
        if not 0 < s <= 1:
            raise ConfigError("limit_scale must be in (0, 1]", field="limit_scale")
        # Band-limit the motion to what the sample period resolves: full speed is reached
        # in no less than ramp_time, full acceleration in no less than ramp_time / 2.
        ramp = max(float(settings.ramp_time), 1e-9)
        self.velocity = description.velocity * s
        self.acceleration = np.minimum(description.acceleration * s, self.velocity / ramp)
        self.jerk = np.minimum(description.jerk * s, 2.0 * self.acceleration / ramp)
        span = description.upper - description.lower
        self.low = description.lower + settings.margin * span
        self.high = description.upper - settings.margin * span
        self.home = np.clip(description.home, description.lower, description.upper)
        self.duration = (settings.samples_per_motion - 1) * settings.sample_period
        self._n = description.dof
        self._otg = Ruckig(self._n)
        if free is not None and not bool(np.all(free(self.home[None, :]))):
            raise ConfigError("the home pose is in contact or outside the workspace box")

    # -- Ruckig -------------------------------------------------------------------
    def _segment(
        self, start: np.ndarray, target: np.ndarray, *, speed: float, min_duration: float = 0.0
    ) -> Trajectory | None:
        """A phase-synchronised rest-to-rest Ruckig trajectory, or None if Ruckig fails."""
        inp = InputParameter(self._n)
        inp.current_position = start.tolist()
        inp.current_velocity = [0.0] * self._n
        inp.current_acceleration = [0.0] * self._n
        inp.target_position = target.tolist()
        inp.target_velocity = [0.0] * self._n
        inp.target_acceleration = [0.0] * self._n
        inp.max_velocity = (self.velocity * speed).tolist()
        inp.max_acceleration = self.acceleration.tolist()
        inp.max_jerk = self.jerk.tolist()
        inp.synchronization = Synchronization.Phase
        if min_duration > 0:
            inp.minimum_duration = float(min_duration)
        traj = Trajectory(self._n)
        try:
            result = self._otg.calculate(inp, traj)
        except RuntimeError as err:  # ruckig raises on invalid input
            log.debug("ruckig: %s", err)
            return None
        if result not in (Result.Working, Result.Finished):
            log.debug("ruckig: %s", result)
            return None
        return traj

    def _line_free(self, a: np.ndarray, b: np.ndarray) -> bool:
        if self.free is None:
            return True
        steps = max(1, int(np.ceil(np.max(np.abs(b - a)) / self.settings.check_step)))
        s = np.linspace(0.0, 1.0, steps + 1)[1:, None]
        return bool(np.all(self.free(a + s * (b - a))))

    # -- motions --------------------------------------------------------------------
    def motion(self, index: int) -> ExcitationMotion:
        """Motion ``index`` (deterministic in ``(seed, index)``)."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(index)]))
        st = self.settings
        home = self.home
        segments: list[tuple[float, Trajectory]] = []
        waypoints = [home.copy()]
        t, q = 0.0, home.copy()
        while True:
            accepted = None
            for attempt in range(st.max_attempts):
                # Later attempts draw closer to the current point: shorter segments fit
                # into the remaining time and are less likely to hit something.
                shrink = 1.0 - attempt / st.max_attempts
                goal = q + shrink * (rng.uniform(self.low, self.high) - q)
                speed = rng.uniform(st.speed_min, 1.0)
                if np.max(np.abs(goal - q) / (self.high - self.low)) < 0.05:
                    continue
                seg = self._segment(q, goal, speed=speed)
                back = self._segment(goal, home, speed=1.0)
                if seg is None or back is None:
                    continue
                if t + seg.duration + back.duration > self.duration:
                    continue
                if not self._line_free(q, goal) or not self._line_free(goal, home):
                    continue
                accepted = (goal, seg)
                break
            if accepted is None:
                break
            goal, seg = accepted
            segments.append((t, seg))
            waypoints.append(goal)
            t += seg.duration
            q = goal
        if np.any(q != home):
            seg = self._segment(q, home, speed=1.0, min_duration=self.duration - t)
            if seg is None:  # the time-optimal return fits (checked on accept); hold after it
                seg = self._segment(q, home, speed=1.0)
            if seg is None or seg.duration > self.duration - t + 1e-9:
                raise RuntimeFailure(f"excitation motion {index}: no return to home found")
            segments.append((t, seg))
            waypoints.append(home.copy())
        return self._sample(index, segments, np.array(waypoints))

    def _sample(
        self, index: int, segments: Sequence[tuple[float, Trajectory]], waypoints: np.ndarray
    ) -> ExcitationMotion:
        dt = self.settings.control_period
        num = (self.settings.samples_per_motion - 1) * self.ticks_per_sample + 1
        theta = np.tile(self.home, (num, 1))
        vel = np.zeros((num, self._n))
        acc = np.zeros((num, self._n))
        times = np.arange(num) * dt
        for t0, seg in segments:
            end = t0 + seg.duration
            ks = np.flatnonzero((times >= t0) & (times < end))
            for k in ks:
                p, v, a = seg.at_time(times[k] - t0)
                theta[k], vel[k], acc[k] = p, v, a
            # Ticks after the last segment hold its end point (home at the end).
            after = times >= end
            theta[after] = seg.at_time(seg.duration)[0]
            vel[after] = 0.0
            acc[after] = 0.0
        theta = np.clip(theta, self.description.lower, self.description.upper)
        return ExcitationMotion(
            index=int(index),
            control_period=dt,
            ticks_per_sample=self.ticks_per_sample,
            theta=theta,
            velocity=vel,
            acceleration=acc,
            waypoints=waypoints,
        )

    def move(self, start: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Commands ``(K, n)`` at the control period from ``start`` (at rest) to ``target``.

        The first row is one control period after ``start``; the last is ``target``.
        Used to bring the robot home before a motion (not recorded).
        """
        start = np.asarray(start, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        if np.all(start == target):
            return np.empty((0, self._n))
        if not self._line_free(start, target):
            raise RuntimeFailure(
                "cannot move home contact-free on a straight line from the measured state; "
                "move the robot home first"
            )
        seg = self._segment(start, target, speed=1.0)
        if seg is None:
            raise RuntimeFailure("no jerk-limited move home from the measured state")
        dt = self.settings.control_period
        ks = int(np.ceil(seg.duration / dt - 1e-9))
        out = np.array([seg.at_time(min(k * dt, seg.duration))[0] for k in range(1, ks + 1)])
        out[-1] = target
        return np.clip(out, self.description.lower, self.description.upper)
