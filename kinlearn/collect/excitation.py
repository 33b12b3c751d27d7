"""Random smooth excitation motions within every limit: two methods.

``method = "cosines"`` (in the spirit of the authors' code, FACTS.md): per control
``g(u) = Σ_{i=1}^{10} a_i cos(2π i u / 40 s + φ_i)``, ``a_i ~ U(0, 1)``,
``φ_i ~ U(0, 2π)``, min-max scaled to the margin-shrunk range over the played
window and *time-scaled*, ``c(t) = low + (high − low)(g(s t) − g_min)/(g_max − g_min)``
with ``s ≤ 1``, blended from and back to home by a septic smoothstep
``w(τ) = 35τ⁴ − 84τ⁵ + 70τ⁶ − 20τ⁷`` over ramps of ``T_r`` at both ends:
``θ(t) = h + w(t)(c(t) − h)`` (rest, zero acceleration and jerk at both ends).
``s`` and ``T_r`` are searched so the analytic velocity, acceleration and jerk keep the
capped limits below (core: ``s``; ramps: ``T_r``), then verified by finite differences
of the control-period commands (as a robot sees them) and slowed further if needed.
The whole motion's dense commands are checked with ``free``: on failure a new draw,
and after ``max_attempts // 3`` failures each draw is also shrunk toward home (the home
pose is free, so the search ends). No dwell: every sample moves, and most joints move
together along curved paths, which covers the space between motions better than
rest-to-rest straight lines.

``method = "waypoints"``: Ruckig-connected random waypoints (inside the robot's feasible set if it
has one, :meth:`kinlearn.hal.feasible_set.FeasibleSet.draw`). Connecting random targets
with Ruckig's jerk-limited, time-optimal profiles gives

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

Both methods: a motion of ``N`` samples lasts ``T = (N − 1)·T_s``. Waypoints: it starts
at rest at home and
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

METHODS = ("cosines", "waypoints")
_METHOD_TEXT = {
    "cosines": "sum of cosines (authors' code), time-scaled to the limits, septic "
    "smoothstep ramps from and back to home",
    "waypoints": "ruckig phase-synchronized rest-to-rest segments between random waypoints",
}


def _smoothstep7(x: np.ndarray) -> tuple[np.ndarray, ...]:
    """Septic smoothstep ``S(x)`` and its first three derivatives on ``x ∈ [0, 1]``."""
    x = np.clip(x, 0.0, 1.0)
    x2, x3 = x * x, x * x * x
    s = x2 * x2 * (35.0 - 84.0 * x + 70.0 * x2 - 20.0 * x3)
    d1 = 140.0 * x3 * (1.0 - x) ** 3
    d2 = 420.0 * x2 * (1.0 - x) ** 2 * (1.0 - 2.0 * x)
    d3 = 840.0 * x * (1.0 - x) * (1.0 - 5.0 * x + 5.0 * x2)
    return s, d1, d2, d3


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
    method: str = "waypoints"
    cosine_terms: int = 10
    cosine_period: float = 40.0  # s: frequencies i / cosine_period
    cosine_ramp_min: float = 2.0  # s: shortest ramp from / back to home

    def __post_init__(self):
        if self.method not in METHODS:
            raise ConfigError(
                f"unknown excitation method {self.method!r} (known: {', '.join(METHODS)})",
                field="excitation",
            )

    def to_dict(self) -> dict:
        extra = {}
        if self.method == "cosines":
            extra = {
                "cosine_terms": self.cosine_terms,
                "cosine_period": self.cosine_period,
                "cosine_ramp_min": self.cosine_ramp_min,
            }
        return {
            "method": self.method,
            "method_description": _METHOD_TEXT[self.method],
            **extra,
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
    see :class:`kinlearn.collect.contact_checker.ContactChecker`.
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
        # a robot with a feasible set (kinlearn.hal.feasible_set): waypoints are drawn inside
        # it, shrunk by the margin, so every straight segment between them stays inside
        fs = description.feasible
        self.feasible = None if fs is None else fs.shrunk(settings.margin)
        if fs is not None and not fs.contains(self.home):
            raise ConfigError("the home pose is outside the robot's feasible set", field="home")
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

    def _segment_feasible(self, seg: Trajectory) -> bool:
        """The segment inside the robot's feasible set (Ruckig falls back from phase to
        time synchronisation when it must, and then the segment is no straight line)."""
        if self.feasible is None:
            return True
        ts = np.linspace(0.0, seg.duration, 41)
        theta = np.array([seg.at_time(t)[0] for t in ts])
        return bool(np.all(self.description.feasible.contains(theta, tol=0.0)))

    # -- motions --------------------------------------------------------------------
    def motion(self, index: int) -> ExcitationMotion:
        """Motion ``index`` (deterministic in ``(seed, index)``)."""
        if self.settings.method == "cosines":
            return self._cosine_motion(index)
        return self._waypoint_motion(index)

    # -- sum of cosines ---------------------------------------------------------------
    def _cosine_motion(self, index: int) -> ExcitationMotion:
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(index)]))
        st = self.settings
        free_draws = max(1, st.max_attempts // 3)
        for attempt in range(st.max_attempts + 1):
            amp = rng.uniform(0.0, 1.0, (st.cosine_terms, self._n))
            phase = rng.uniform(0.0, 2.0 * np.pi, (st.cosine_terms, self._n))
            # After free_draws failures, shrink toward home (the last draw is home itself).
            excess = max(0, attempt - free_draws + 1)
            gain = max(0.0, 1.0 - excess / max(1, st.max_attempts - free_draws + 1))
            built = self._cosine_build(amp, phase, gain)
            if built is None:
                continue
            theta, vel, acc = built
            if self._stream_free(theta):
                if attempt:
                    log.debug("motion %d: accepted draw %d (gain %.2f)", index, attempt, gain)
                return ExcitationMotion(
                    index=int(index),
                    control_period=st.control_period,
                    ticks_per_sample=self.ticks_per_sample,
                    theta=theta,
                    velocity=vel,
                    acceleration=acc,
                    waypoints=np.array([self.home, self.home]),
                )
        raise RuntimeFailure(f"excitation motion {index}: no contact-free cosine motion found")

    def _stream_free(self, theta: np.ndarray) -> bool:
        """Check the commands at a step of at most ``check_step`` per control (and every one
        against the feasible set, if the robot has one)."""
        if self.feasible is not None and not np.all(
            self.description.feasible.contains(theta, tol=1e-12)
        ):
            return False
        if self.free is None:
            return True
        step = float(np.max(np.abs(np.diff(theta, axis=0)))) if len(theta) > 1 else 0.0
        stride = max(1, int(self.settings.check_step / max(step, 1e-12)))
        idx = np.unique(np.r_[np.arange(0, len(theta), stride), len(theta) - 1])
        return bool(np.all(self.free(theta[idx])))

    def _fd_ratio(self, theta: np.ndarray) -> float:
        """Largest finite-difference velocity/acceleration/jerk over its (capped) limit.

        The commands are padded with rest at both ends, as the robot holds before and after.
        """
        dt = self.settings.control_period
        stream = np.concatenate([np.repeat(theta[:1], 3, 0), theta, np.repeat(theta[-1:], 3, 0)])
        v = np.diff(stream, axis=0) / dt
        a = np.diff(v, axis=0) / dt
        j = np.diff(a, axis=0) / dt
        return max(
            float(np.max(np.abs(v) / self.velocity)),
            float(np.max(np.abs(a) / self.acceleration)),
            float(np.max(np.abs(j) / self.jerk)),
        )

    def _limit_factor(self, v: np.ndarray, a: np.ndarray, j: np.ndarray) -> float:
        """Time-scale factor ``f`` such that slowing by ``f`` meets every capped limit."""
        return max(
            float(np.max(np.abs(v) / self.velocity)),
            float(np.max(np.abs(a) / self.acceleration)) ** 0.5,
            float(np.max(np.abs(j) / self.jerk)) ** (1 / 3),
        )

    def _cosine_eval(
        self,
        amp: np.ndarray,
        phase: np.ndarray,
        gain: float,
        s: float,
        ramp: float,
        t: np.ndarray,
    ) -> tuple[np.ndarray, ...]:
        """θ and its first three time derivatives, and the cosines' own three, at ``t``."""
        st = self.settings
        T = self.duration
        h = self.home
        omega = 2.0 * np.pi * np.arange(1, st.cosine_terms + 1) / st.cosine_period  # (m,)
        arg = np.multiply.outer(s * t, omega)[..., None] + phase  # (N, m, n)
        cos, sin = np.cos(arg), np.sin(arg)
        om = omega[:, None]
        g = np.einsum("kmn,mn->kn", cos, amp)
        g1 = -np.einsum("kmn,mn->kn", sin, amp * om)
        g2 = -np.einsum("kmn,mn->kn", cos, amp * om**2)
        g3 = np.einsum("kmn,mn->kn", sin, amp * om**3)
        lo, hi = g.min(axis=0), g.max(axis=0)
        k = (self.high - self.low) / np.maximum(hi - lo, 1e-12)
        c = h + gain * (self.low + k * (g - lo) - h)  # in [low, high]: h and the cosines are
        k = gain * k
        c1, c2, c3 = k * s * g1, k * s**2 * g2, k * s**3 * g3
        # Blend weight: 0 → 1 over [0, T_r], 1, then 1 → 0 over [T − T_r, T].
        up = _smoothstep7(t / ramp)
        down = _smoothstep7((T - t) / ramp)
        rising = t < 0.5 * T
        sign = np.where(rising, 1.0, -1.0)
        w = np.minimum(up[0], down[0])[:, None]
        w1 = (np.where(rising, up[1], down[1]) * sign / ramp)[:, None]
        w2 = (np.where(rising, up[2], down[2]) / ramp**2)[:, None]
        w3 = (np.where(rising, up[3], down[3]) * sign / ramp**3)[:, None]
        d = c - h
        q = h + w * d
        q1 = w1 * d + w * c1
        q2 = w2 * d + 2.0 * w1 * c1 + w * c2
        q3 = w3 * d + 3.0 * w2 * c1 + 3.0 * w1 * c2 + w * c3
        return q, q1, q2, q3, c1, c2, c3

    def _cosine_build(
        self, amp: np.ndarray, phase: np.ndarray, gain: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Commands, velocity and acceleration at every tick, or None if no time scale fits.

        ``s`` and ``T_r`` are searched on a coarse grid (every 20 ms at most), then the
        commands at every control tick are checked by finite differences.
        """
        st = self.settings
        T = self.duration
        num = (st.samples_per_motion - 1) * self.ticks_per_sample + 1
        t = np.arange(num) * st.control_period
        t[-1] = T
        if gain <= 0.0:
            zero = np.zeros((num, self._n))
            return np.tile(self.home, (num, 1)), zero, zero.copy()
        coarse = t[:: max(1, int(0.02 / st.control_period))]
        coarse = np.r_[coarse, T] if coarse[-1] < T else coarse
        s, ramp = 1.0, min(st.cosine_ramp_min, 0.25 * T)
        max_ramp = 0.35 * T
        for _ in range(80):
            q, q1, q2, q3, c1, c2, c3 = self._cosine_eval(amp, phase, gain, s, ramp, coarse)
            # The cosines alone set the time scale s, with headroom for the ramps' cross
            # terms; the ramps' length T_r then fits the blended motion.
            fac_c = self._limit_factor(c1, c2, c3)
            if fac_c > 0.92:
                s *= 0.9 / fac_c
                continue
            fac_q = self._limit_factor(q1, q2, q3)
            if fac_q > 0.98:
                ramp *= min(2.0, 1.02 * fac_q / 0.98)
                if ramp > max_ramp:
                    return None
                continue
            q, q1, q2, *_ = self._cosine_eval(amp, phase, gain, s, ramp, t)
            q = np.clip(q, self.description.lower, self.description.upper)
            if self._fd_ratio(q) <= 1.0:
                return q, q1, q2
            s *= 0.97  # the sampled derivatives exceed the analytic ones: slow down a bit
        return None

    # -- waypoints ----------------------------------------------------------------------
    def _waypoint_motion(self, index: int) -> ExcitationMotion:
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
                if self.feasible is None:
                    goal = q + shrink * (rng.uniform(self.low, self.high) - q)
                else:  # convex: the segment from q (inside) to the goal stays inside
                    goal = q + shrink * (self.feasible.draw(rng, self.low, self.high) - q)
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
                if not (self._segment_feasible(seg) and self._segment_feasible(back)):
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
            if seg is None or not self._segment_feasible(seg):
                # the time-optimal return fits (checked on accept); hold after it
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
