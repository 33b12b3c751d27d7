"""Self-motion search over a whole path: a beam over piecewise-constant null-space rates.

A redundant arm's track is decided by its self-motion. The minimum-norm step chooses it
greedily, and a path near the rate limits may need a self-motion begun seconds before the
point where the greedy track fails (the repair of :meth:`~kinlearn.execute.ik_qp.QPTracker.repair`
looks back only ``back`` s, one change at a time). The search is a dynamic programme over
redundancy offsets whose states are whole tracks so far:

- the path is cut into segments of ``segment`` s; at each boundary every kept track branches
  into the self-motion rates ``rates`` (fractions of the velocity limits along the null-space
  direction carried through the path, faded in from the track's current rate, so the joint
  acceleration and jerk stay bounded — every step is still the QP of
  :mod:`kinlearn.execute.ik_qp`, within every limit);
- all children are tracked in step over the segment (one batched model call per IK step);
  a child that leaves the tolerance is dropped;
- of the survivors, ``beam`` are kept by farthest-point selection in ``u = (θ − mid)/half``
  (max-norm), from the one with the largest limit margin: the states are spread over the
  self-motion instead of binned on a grid (no coordinate of the redundancy is needed, so
  a learned model works as the exact one does).

The search ends with the first track that completes the path within the tolerance, or
returns the one that got furthest, tracked to the end (its errors then tell).

**Backwards.** Which self-motions fit a path depends on its direction: a track that must
have begun a self-motion early going forwards may only need to end one going backwards.
:func:`reversed_path` and :func:`reversed_track` let the planner search the path backwards,
from solutions of its last pose, with the self-motion faded out ``settle`` s before the end
(the reversed track must start from rest: :func:`starts_at_rest`); every bound of the QP
(position, velocity, acceleration, jerk) holds in either direction of time.
"""

from __future__ import annotations

import numpy as np

from kinlearn.execute.ik import length_scale
from kinlearn.execute.ik_qp import JointLimits, QPTrack, QPTracker, _PathData, _Run
from kinlearn.execute.tasks import DesiredPath


def search(
    tracker: QPTracker,
    path,
    starts: np.ndarray,
    *,
    dt: float,
    tolerance: tuple[float, float],
    segment: float = 0.5,
    rates: tuple[float, ...] = (0.0, -0.15, 0.15, -0.3, 0.3),
    beam: int = 4,
    distinct: float = 0.002,
    settle: float = 0.0,
) -> tuple[QPTrack, list[tuple[float, float]]]:
    """The track of ``path`` found by the beam (module docstring) from the rows of
    ``starts``, and its ``(from t, rate)`` changes of self-motion. ``settle`` s before the
    end only the rate 0 is branched into (the self-motion fades out: a track that ends at
    rest, as a reversed track must start)."""
    data = _PathData(path, dt)
    starts = np.atleast_2d(np.asarray(starts, dtype=float))
    lim = tracker.limits
    scale = length_scale(tracker.model, starts[0])
    kept = [(_Run(tracker.prepare(data.mask, data.h, scale), data, th0), []) for th0 in starts]
    rows = kept[0][0].stepper.rows
    seg = max(1, int(round(segment / data.h)))
    furthest: tuple[_Run, list] | None = None
    k = 0
    while k < data.steps:
        t = float(data.times[k])
        children = []
        here = (0.0,) if float(data.times[-1]) - t <= settle + 1e-9 else rates
        for run, changes in kept:
            for c in here:
                if c == run.stepper.drift:  # the parent itself goes on at its rate
                    children.append((run, changes))
                else:
                    children.append((run.fork(c), [*changes, (t, float(c))]))
        end = min(k + seg, data.steps)
        alive = list(range(len(children)))
        for kk in range(k, end):
            frames = rows.frames(np.stack([children[i][0].theta[kk] for i in alive]))
            for i, fr in zip(alive, frames, strict=True):
                children[i][0].advance(kk, fr)
            left = [i for i in alive if not children[i][0].within(*tolerance)]
            if left:
                if furthest is None or kk + 1 > furthest[0].k:
                    furthest = children[left[0]]
                alive = [i for i in alive if i not in left]
                if not alive:
                    break
        if not alive:
            break
        picked = _spread([children[i][0] for i in alive], end, lim, beam, distinct)
        kept = [children[alive[j]] for j in picked]
        k = end
    if k >= data.steps:
        run, changes = kept[0]
        return tracker._result(run.finish(), data), changes
    run, changes = furthest
    for kk in range(run.k, data.steps):  # to the end: its errors then tell
        run.advance(kk)
    return tracker._result(run.finish(), data), changes


def _spread(runs: list[_Run], k: int, lim, beam: int, distinct: float) -> list[int]:
    """Up to ``beam`` of ``runs`` by farthest-point selection of ``θ_k`` in ``u`` (max-norm),
    the first the one with the largest limit margin so far."""
    th = np.stack([r.theta[k] for r in runs])
    margin = [float(np.min(lim.margin(r.theta[: k + 1]))) for r in runs]
    return farthest_points(th, lim, first=int(np.argmax(margin)), k=beam, distinct=distinct)


def farthest_points(
    theta: np.ndarray, lim: JointLimits, *, first: int, k: int, distinct: float
) -> list[int]:
    """Up to ``k`` rows of ``theta`` by farthest-point selection in ``u = (θ − mid)/half``
    (max-norm) from row ``first``, stopping where the farthest is nearer than ``distinct``."""
    u = (theta - lim.mid) / lim.half
    picked = [first]
    dist = np.max(np.abs(u - u[first]), axis=1)
    while len(picked) < k:
        i = int(np.argmax(dist))
        if dist[i] < distinct:
            break
        picked.append(i)
        dist = np.minimum(dist, np.max(np.abs(u - u[i]), axis=1))
    return picked


def reversed_path(path) -> DesiredPath:
    """``path`` backwards in time: ``P_r(t) = P(T − t)``."""
    T = path.duration
    return DesiredPath(
        T - path.times[::-1], path.poses[::-1].copy(), path.mask,
        lambda t, f=path.pose_at, T=T: f(T - np.asarray(t)), path.tolerance,
    )  # fmt: skip


def reversed_track(track: QPTrack) -> QPTrack:
    """A track of the reversed path, forwards: every bound on the steps (position, velocity,
    acceleration, jerk) is symmetric in time, the errors stay at the same samples."""
    T = track.times[-1]
    return QPTrack(
        times=T - track.times[::-1],
        theta=track.theta[::-1].copy(),
        predicted=track.predicted[::-1].copy(),
        error=track.error[::-1].copy(),
        limit_steps=track.limit_steps,
        position_error=track.position_error[::-1].copy(),
        angle_error=track.angle_error[::-1].copy(),
        solver_steps=track.solver_steps,
        margin=track.margin[::-1].copy(),
        complete=track.complete,
    )


def starts_at_rest(track: QPTrack, limits, fraction: float) -> bool:
    """Whether the first step can follow rest: within ``fraction`` × the acceleration limits."""
    if limits.acceleration is None or track.theta.shape[0] < 2:
        return True
    h = float(track.times[1] - track.times[0])
    first = np.abs(track.theta[1] - track.theta[0])
    return bool(np.all(first <= fraction * limits.acceleration * h * h * (1 + 1e-9)))
