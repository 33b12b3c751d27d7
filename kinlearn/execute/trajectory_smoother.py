"""Ruckig smoothing: IK joint targets → commands within every joint limit.

The IK gives joint positions on its own time grid. Before anything moves they
are turned into commands at the robot's control period that respect the
position, velocity, acceleration and jerk limits:

1. **Time scaling.** The joint path is slowed by ``λ ≥ 1`` (``θ_ref(t) = θ_ik(t/λ)``:
   velocities scale by 1/λ, accelerations by 1/λ², jerks by 1/λ³) until its
   velocities (on the IK grid) and accelerations and jerks (differenced on the path's
   sample grid, which does not see sharp corners as infinite) are within ``margin`` ×
   the limits. :meth:`TrajectorySmoother.time_scale` finds one uniform ``λ``;
   :meth:`TrajectorySmoother.time_warp` (the executor's) lets ``λ(τ)`` vary along the
   path, so a short burst (an ill-conditioned model Jacobian, a corner) slows only its
   neighbourhood: real time ``t(τ) = ∫ λ(s) ds`` with ``λ`` the needed factor, spread
   by a running maximum over ``±window`` and averaged over ``±window/2`` (so
   ``λ(τ)`` never falls below the need and changes slowly), then checked on the warped
   path with the uniform test and stretched as a whole if that still finds a
   violation. Both are reported (overall ratio and largest local factor).
2. **Following with Ruckig's online** ``update``: each control cycle the target is
   the reference's next state (position, velocity, acceleration, clipped to the
   limits) with ``minimum_duration`` = one period, so a feasible reference is
   reproduced exactly and an infeasible spot (a corner) is rounded within the
   limits; the largest deviation from the reference is reported.

Moves between rest states (home → path start, regulation targets) are
single-target Ruckig segments; a stop brakes to zero velocity with Ruckig's
velocity interface. Ruckig's intermediate-waypoint input is never used (the
community build sends that problem to a remote service).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from ruckig import (
    ControlInterface,
    InputParameter,
    OutputParameter,
    Result,
    Ruckig,
    RuckigError,
    Synchronization,
)
from scipy.interpolate import CubicSpline

from kinlearn.errors import IKError
from kinlearn.hal.description import RobotDescription

log = logging.getLogger(__name__)


@dataclass
class JointTrajectory:
    """Commands at the control period: ``times (M,)`` s from the segment start.

    Row 0 is the starting state (already commanded); rows 1.. are to be written.
    """

    times: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray

    def __len__(self) -> int:
        return int(self.times.shape[0])

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    def end_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.position[-1].copy(), self.velocity[-1].copy(), self.acceleration[-1].copy()


@dataclass
class FollowReport:
    time_scale: float  # λ ≥ 1 applied to the IK path
    max_deviation: float  # largest |command − reference| over the path (control units)
    reference_duration: float  # s, after scaling


class TrajectorySmoother:
    """Turns joint targets into limit-respecting commands for one robot."""

    def __init__(self, description: RobotDescription, *, margin: float = 0.95) -> None:
        if not 0 < margin <= 1:
            raise ValueError("margin must be in (0, 1]")
        self.description = description
        self.margin = margin
        self.dt = float(description.control_period)
        self.n = description.dof
        self.vmax = description.velocity * margin
        self.amax = description.acceleration * margin
        self.jmax = description.jerk * margin

    # -- Ruckig plumbing -----------------------------------------------------------
    def _input(self, p, v, a) -> InputParameter:
        inp = InputParameter(self.n)
        inp.max_velocity = self.vmax.tolist()
        inp.max_acceleration = self.amax.tolist()
        inp.max_jerk = self.jmax.tolist()
        inp.min_position = self.description.lower.tolist()
        inp.max_position = self.description.upper.tolist()
        inp.current_position = np.asarray(p, dtype=float).tolist()
        inp.current_velocity = np.asarray(v, dtype=float).tolist()
        inp.current_acceleration = np.asarray(a, dtype=float).tolist()
        return inp

    def _run(self, inp: InputParameter, targets, *, max_cycles: int) -> JointTrajectory:
        """Online loop: ``targets(j)`` sets the target before cycle ``j`` (or None to keep)."""
        otg = Ruckig(self.n, self.dt)  # no waypoint count: intermediate positions impossible
        out = OutputParameter(self.n)
        P = [np.array(inp.current_position)]
        V = [np.array(inp.current_velocity)]
        A = [np.array(inp.current_acceleration)]
        for j in range(max_cycles):
            more = targets(j, inp)
            try:
                result = otg.update(inp, out)
            except RuckigError:
                # an inconsistent target state: fall back to a target at zero acceleration
                inp.target_acceleration = [0.0] * self.n
                try:
                    result = otg.update(inp, out)
                except RuckigError as err:
                    raise IKError(f"trajectory smoothing failed: {err}".strip()) from None
            if result not in (Result.Working, Result.Finished):
                raise IKError(f"trajectory smoothing failed: Ruckig returned {result.name}")
            P.append(np.array(out.new_position))
            V.append(np.array(out.new_velocity))
            A.append(np.array(out.new_acceleration))
            out.pass_to_input(inp)
            if not more and result == Result.Finished:
                break
        else:
            raise IKError(f"trajectory smoothing did not finish in {max_cycles} control periods")
        times = np.arange(len(P)) * self.dt
        return JointTrajectory(times, np.array(P), np.array(V), np.array(A))

    # -- segments --------------------------------------------------------------------
    def move_to(
        self, start, target, *, start_velocity=None, start_acceleration=None
    ) -> JointTrajectory:
        """A single-target, time-optimal move from ``start`` to rest at ``target``."""
        zero = np.zeros(self.n)
        v0 = zero if start_velocity is None else start_velocity
        a0 = zero if start_acceleration is None else start_acceleration
        inp = self._input(start, v0, a0)
        inp.target_position = np.asarray(target, dtype=float).tolist()
        inp.target_velocity = zero.tolist()
        inp.target_acceleration = zero.tolist()
        if self.description.feasible is not None:  # rest to rest: a straight line, inside
            inp.synchronization = Synchronization.Phase
        return self._inside(self._run(inp, lambda j, i: False, max_cycles=int(600 / self.dt)))

    def stop(self, position, velocity, acceleration) -> JointTrajectory:
        """Brake to zero velocity as fast as the limits allow (velocity interface)."""
        inp = self._input(position, velocity, np.clip(acceleration, -self.amax, self.amax))
        inp.control_interface = ControlInterface.Velocity
        inp.target_velocity = np.zeros(self.n).tolist()
        inp.target_acceleration = np.zeros(self.n).tolist()
        return self._inside(self._run(inp, lambda j, i: False, max_cycles=int(60 / self.dt)))

    def _inside(self, traj: JointTrajectory) -> JointTrajectory:
        """A robot with a feasible set (:mod:`kinlearn.hal.feasible_set`): rows a move or a
        brake leaves it by (Ruckig falls back from phase to time synchronisation when it
        must, and a brake is no line) projected back; nothing else changes."""
        fs = self.description.feasible
        if fs is None:
            return traj
        out = ~fs.contains(traj.position)
        if out.any():
            d = self.description
            traj.position[out] = fs.project(traj.position[out], lower=d.lower, upper=d.upper)
        return traj

    def hold(self, position, duration: float) -> JointTrajectory:
        cycles = max(0, int(round(duration / self.dt)))
        p = np.tile(np.asarray(position, dtype=float), (cycles + 1, 1))
        zero = np.zeros_like(p)
        return JointTrajectory(np.arange(cycles + 1) * self.dt, p, zero, zero.copy())

    # -- following an IK path ------------------------------------------------------------
    def _consistent_acceleration(self, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Clip a target acceleration so the velocity it leads to stays within the limit.

        With jerk limit ``j``, acceleration ``a`` (same sign as ``v``) still raises the
        velocity by ``a²/(2j)``: require ``|v| + a²/(2j) ≤ v_max``.
        """
        vmax = self.vmax * 0.999
        a = np.clip(a, -self.amax * 0.999, self.amax * 0.999)
        room = np.sqrt(2.0 * self.jmax * np.maximum(vmax - np.abs(v), 0.0))
        same = np.sign(a) == np.sign(v)
        return np.where(same, np.clip(a, -room, room), a)

    def time_scale(self, times: np.ndarray, theta: np.ndarray, *, coarse_period: float) -> float:
        """Smallest ``λ ≥ 1`` putting the path within ``margin`` × the limits (see module)."""
        times = np.asarray(times, dtype=float)
        theta = np.asarray(theta, dtype=float)
        vel = np.diff(theta, axis=0) / np.diff(times)[:, None]
        lam = max(1.0, float(np.max(np.abs(vel) / self.vmax)))
        h = max(coarse_period, times[1] - times[0])
        tc = np.arange(times[0], times[-1] + 1e-12, h)
        if tc.size >= 4:
            thc = np.stack([np.interp(tc, times, theta[:, i]) for i in range(self.n)], axis=1)
            acc = np.diff(thc, 2, axis=0) / h**2
            jerk = np.diff(thc, 3, axis=0) / h**3
            lam = max(lam, float(np.sqrt(np.max(np.abs(acc) / self.amax))))
            lam = max(lam, float(np.cbrt(np.max(np.abs(jerk) / self.jmax))))
        return lam

    def time_warp(
        self,
        times: np.ndarray,
        theta: np.ndarray,
        *,
        coarse_period: float,
        window: float | None = None,
        passes: int = 8,
    ) -> np.ndarray:
        """Real times ``t_k ≥ τ_k`` for the IK samples ``(τ_k, θ_k)`` (see module, step 1).

        Each pass measures, on the warped path, the factor every interval still needs
        (velocity on the IK grid; acceleration and jerk differenced on a ``coarse_period``
        grid in real time, each difference standing for the stretch it spans), spreads it
        over ``±window`` of path time (default: one ``coarse_period``) and multiplies the
        local factor by it. What is left after ``passes`` is removed by stretching the
        whole warp (the uniform test). Where nothing needs slowing ``t_k = τ_k`` exactly.
        """
        tau = np.asarray(times, dtype=float)
        theta = np.asarray(theta, dtype=float)
        h = np.diff(tau)
        if h.size == 0:
            return tau - tau[0]
        lam = np.ones_like(h)
        w = max(1, int(round((window or coarse_period) / float(np.median(h)))))
        half = max(1, w // 2)
        kernel = np.ones(2 * half + 1) / (2 * half + 1)
        warped = np.concatenate([[0.0], np.cumsum(h)])
        for _ in range(passes):
            need = self._interval_need(warped, theta, coarse_period)
            if np.all(need <= 1.0 + 1e-9):
                return warped
            env = np.lib.stride_tricks.sliding_window_view(
                np.pad(need, w, mode="edge"), 2 * w + 1
            ).max(axis=1)
            spread = np.convolve(np.pad(env, half, mode="edge"), kernel, mode="valid")
            lam = lam * np.maximum(spread, need)
            warped = np.concatenate([[0.0], np.cumsum(lam * h)])
        for _ in range(4):  # what the local passes left: stretch the whole warp
            g = self.time_scale(warped, theta, coarse_period=coarse_period)
            if g <= 1.0 + 1e-9:
                break
            warped = warped * g
        return warped

    def _interval_need(self, t: np.ndarray, theta: np.ndarray, coarse: float) -> np.ndarray:
        """Per interval of ``(t, θ)``: the slow-down factor ``≥ 1`` its limits need."""
        dt = np.diff(t)
        need = np.max(np.abs(np.diff(theta, axis=0)) / dt[:, None] / self.vmax, axis=1)
        mid = (t[:-1] + t[1:]) / 2
        hc = max(coarse, float(dt[0]))
        tc = np.arange(t[0], t[-1] + 1e-12, hc)
        if tc.size >= 4:
            thc = np.stack([np.interp(tc, t, theta[:, i]) for i in range(self.n)], axis=1)
            fa = np.sqrt(np.max(np.abs(np.diff(thc, 2, axis=0)) / hc**2 / self.amax, axis=1))
            fj = np.cbrt(np.max(np.abs(np.diff(thc, 3, axis=0)) / hc**3 / self.jmax, axis=1))
            for f, first, span in ((fa, tc[:-2], 2 * hc), (fj, tc[:-3], 3 * hc)):
                k = np.flatnonzero(f > 1.0)
                # the intervals whose midpoints lie in [first, first + span] (mid is sorted)
                a = np.searchsorted(mid, first[k], side="left")
                b = np.searchsorted(mid, first[k] + span, side="right")
                for i, j, fk in zip(a, b, f[k], strict=True):
                    np.maximum(need[i:j], fk, out=need[i:j])
        return np.maximum(need, 1.0)

    def follow(
        self, times: np.ndarray, theta: np.ndarray, *, scale: float = 1.0
    ) -> tuple[JointTrajectory, FollowReport]:
        """Commands following ``θ_ik(t/scale)`` from rest at ``theta[0]``, ending at rest.

        If Ruckig's rounding near a position limit still leaves the limits (it can, on a
        reference that runs into one), the targets are kept further inside (``inset``, a
        fraction of each range) and the trajectory is planned again; if no inset works, an
        ``IKError`` is raised before anything moves.
        """
        lo, hi = self.description.lower, self.description.upper
        for inset in (0.0, 0.002, 0.005, 0.01, 0.02):
            traj, report = self._follow(times, theta, scale=scale, inset=inset)
            if np.all(traj.position >= lo) and np.all(traj.position <= hi):
                if inset:
                    log.info("trajectory kept %.1f%% of each range inside the limits", 100 * inset)
                return traj, report
        raise IKError("cannot keep the smoothed trajectory inside the position limits")

    def _follow(
        self, times: np.ndarray, theta: np.ndarray, *, scale: float, inset: float
    ) -> tuple[JointTrajectory, FollowReport]:
        times = np.asarray(times, dtype=float) * scale
        theta = np.asarray(theta, dtype=float)
        ref = CubicSpline(times, theta, axis=0)
        dref, ddref = ref.derivative(1), ref.derivative(2)
        T = float(times[-1])
        cycles = int(np.ceil(T / self.dt - 1e-9))
        final = theta[-1]
        zero = np.zeros(self.n)
        vlim = self.vmax * 0.999

        # The spline through the IK samples may overshoot them, and a reference that runs
        # into a limit cannot stop within one cycle: keep each target a braking distance
        # inside the limits, from the robot's current velocity v and acceleration a
        # towards that limit (jerk-limited: first ramp a to zero, t₁ = a/j, reaching
        # v' = v + a²/2j; then brake from v': v'²/2a_max + v'·a_max/j_max), and never aim
        # outwards there. A small fixed room covers Ruckig's rounding of infeasible targets.
        lo, hi = self.description.lower, self.description.upper
        room = (2e-4 + inset) * (hi - lo)

        def brake(v, a):
            t1 = a / self.jmax
            v1 = v + a * t1 / 2
            return v * t1 + a * t1**2 / 2 + v1**2 / (2 * self.amax) + v1 * self.amax / self.jmax

        def targets(j, inp) -> bool:
            if j < cycles:
                t = min((j + 1) * self.dt, T)
                vc = np.asarray(inp.current_velocity)
                ac = np.asarray(inp.current_acceleration)
                p_lo = lo + room + brake(np.maximum(-vc, 0.0), np.maximum(-ac, 0.0))
                p_hi = hi - room - brake(np.maximum(vc, 0.0), np.maximum(ac, 0.0))
                p = np.minimum(np.maximum(ref(t), p_lo), p_hi)
                v = np.clip(dref(t), -vlim, vlim)
                a = self._consistent_acceleration(v, ddref(t))
                outward = ((p <= p_lo) & (v < 0)) | ((p >= p_hi) & (v > 0))
                v = np.where(outward, 0.0, v)
                a = np.where(outward, 0.0, a)
                inp.target_position = p.tolist()
                inp.target_velocity = v.tolist()
                inp.target_acceleration = a.tolist()
                inp.minimum_duration = self.dt
                return True
            if j == cycles:  # after the reference: come to rest on its last point
                inp.target_position = final.tolist()
                inp.target_velocity = zero.tolist()
                inp.target_acceleration = zero.tolist()
                inp.minimum_duration = None
            return False

        inp = self._input(theta[0], zero, zero)
        traj = self._run(inp, targets, max_cycles=cycles + int(60 / self.dt))
        k = min(len(traj), cycles + 1)
        ref_pos = ref(np.minimum(traj.times[:k], T))
        deviation = float(np.max(np.abs(traj.position[:k] - ref_pos))) if k else 0.0
        return traj, FollowReport(float(scale), deviation, T)


def check_commands(
    description: RobotDescription, position: np.ndarray, *, previous: np.ndarray | None = None
) -> str | None:
    """The first limit a command sequence breaks (as the HAL checks it, strictly), or None."""
    position = np.asarray(position, dtype=float)
    if not np.all(np.isfinite(position)):
        return "non-finite command"
    lo = description.lower - 1e-9
    hi = description.upper + 1e-9
    bad = np.argwhere((position < lo) | (position > hi))
    if bad.size:
        k, i = bad[0]
        return (
            f"command {k}: {description.control_names[i]} = {position[k, i]:.6g} outside "
            f"[{description.lower[i]:.6g}, {description.upper[i]:.6g}]"
        )
    seq = position if previous is None else np.vstack([previous, position])
    step = np.abs(np.diff(seq, axis=0))
    allowed = description.velocity * description.control_period + 1e-12
    bad = np.argwhere(step > allowed)
    if bad.size:
        k, i = bad[0]
        return (
            f"command {k}: {description.control_names[i]} steps {step[k, i]:.6g} > {allowed[i]:.6g}"
        )
    return None
