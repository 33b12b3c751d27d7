"""Planning the redundancy over a whole path: which IK solution of the first pose to start from.

A redundant robot reaches the first pose of a path in many ways (the branches of its
inverse: elbow up or down, wrist flipped, and a self-motion within each). Step-by-step
tracking only uses the redundancy locally; which joint ranges a path will need is decided
at the start. So:

1. **Start solutions** (:func:`start_solutions`): the first pose is solved by the QP
   regulation (:class:`~kinlearn.execute.ik_qp.QPRegulator`) from home and from ``seeds`` seeded
   random points of the IK's box, all as one batch. Of the converged solutions,
   ``starts`` distinct ones are picked by farthest-point selection in the normalised joint
   coordinates ``u = (θ − mid)/half`` (max-norm; the first is the one with the largest limit
   margin, each next one the farthest from those picked, if at least ``distinct`` away), so
   different branches are taken before two points of one self-motion. More seeds are drawn
   (up to ``rounds``) while fewer than ``starts`` distinct solutions are found.
2. **Track the whole path on the model from each** (:class:`~kinlearn.execute.ik_qp.QPTracker`).
3. **If no track stayed within the tolerance**, the tracks of the ``retry_starts`` starts that
   got furthest are repaired (:meth:`~kinlearn.execute.ik_qp.QPTracker.repair`): from ``back`` s
   before each left the tolerance, tracked again with a few constant self-motion rates
   (``drifts``, fractions of the velocity limits along a null-space direction carried through
   the path), the furthest kept and repaired in turn. Near the velocity limits only some
   self-motions fit the rest of the path, and the minimum-norm step does not look ahead.
   If none is within still, the self-motion search over the whole path
   (:func:`~kinlearn.execute.ik_search.search`: a beam over piecewise-constant self-motion
   rates, from every start) adds its track; if that is not within either, the same search
   on the path backwards, from solutions of its last pose (its track reversed).
4. **Pick**: the track whose largest model-space error is within the tolerance
   (``position``, ``angle``), else the smallest (normalised) error; among those within, the
   largest limit margin (the smallest distance of any joint to its position limit along the
   path, as a fraction of its range). The starts are tracked in step; once one is still
   within the tolerance, a track that has left it is stopped there (it cannot be chosen).

The model alone is used (no simulator): the plan is open loop.

**Staged** (:func:`plan_staged`, the executor's): the rate-limited plan without repair;
if no start tracks the path, the same starts within the position limits only; if those
need less than ``repair_below`` × the velocity limits, the rate-limited plan with the
repair; the rate-limited plan is kept if within the tolerance, else the more accurate (a
position-only track leaves the rate limits to the time warp: the last resort).

**Regulation** (:func:`regulate`): the QP regulation with the multi-start of
:func:`~kinlearn.execute.ik.solve_within`; the targets it leaves unconverged are solved
again by the Levenberg–Marquardt regulation (:class:`~kinlearn.execute.ik.Regulator`),
from the QP's result (a polish) and as a whole ``solve_within`` from the start, and per
target the better is kept: never worse than the LM alone.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np

from kinlearn.execute.ik import RegulationResult, Regulator, solve_within
from kinlearn.execute.ik_qp import JointLimits, QPRegulator, QPSettings, QPTrack, QPTracker
from kinlearn.execute.ik_search import (
    farthest_points,
    reversed_path,
    reversed_track,
    search,
    starts_at_rest,
)
from kinlearn.model.pose_model import PoseModel

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlanSettings:
    """The start search (all have working defaults)."""

    starts: int = 8  # distinct start solutions tracked
    seeds: int = 32  # random regulation seeds per round (plus home)
    rounds: int = 3  # rounds of seeds while fewer than ``starts`` distinct solutions
    distinct: float = 0.05  # least max-norm distance of two starts in u = (θ − mid)/half
    position: float = 2e-5  # m: a track within this (and ``angle``) counts as exact
    angle: float = 2e-4  # rad
    retry_starts: int = 4  # if no start is within: the starts that got furthest are repaired
    drifts: tuple[float, ...] = (-0.15, 0.15, -0.3, 0.3)  # with these self-motions ...
    back: float = 1.0  # s: ... from this long before where each left the tolerance
    # plan_staged: repair only if the position-only tracks need less than this × the
    # velocity limits (a path too fast for the limits is not fixed by a self-motion)
    repair_below: float = 1.5
    # if the repair did not help either: the self-motion search (kinlearn.execute.ik_search)
    # from every start, branching into these rates every ``segment`` s, ``beam`` tracks kept
    search_rates: tuple[float, ...] = (0.0, -0.15, 0.15, -0.3, 0.3)
    segment: float = 0.5
    beam: int = 4
    # and if that fails too: the same search on the path backwards (its self-motion faded out
    # ``settle`` s before its end, so the reversed track starts from rest)
    backwards: bool = True
    settle: float = 1.0
    seed: int = 0


@dataclass
class StartCandidate:
    """One start of the path and how its whole track went (model space)."""

    theta: np.ndarray
    track: QPTrack
    drifts: list  # (from t, self-motion rate) changes made by the repair, if any
    max_position_error: float  # m
    max_angle_error: float  # rad
    min_margin: float  # fraction of the range, worst joint along the path
    within: bool  # errors within the plan's tolerance
    progress: float  # s: path time until the errors first left the tolerance

    def summary(self) -> dict:
        return {
            "start": [float(v) for v in self.theta],
            "self_motion": [{"from_s": t, "rate": c} for t, c in self.drifts],
            "max_position_error_mm": self.max_position_error * 1e3,
            "max_angle_error_deg": float(np.degrees(self.max_angle_error)),
            "min_limit_margin": self.min_margin,
            "within_tolerance": self.within,
            "bound_active_steps": int(self.track.solver_steps),
            "tracked_until_s": float(self.track.times[-1]),
        }


@dataclass
class PathPlan:
    """The chosen track and the alternatives it was chosen from."""

    track: QPTrack
    chosen: int
    candidates: list[StartCandidate]
    solutions_found: int  # distinct converged solutions of the first pose
    seconds: dict = field(default_factory=dict)

    @property
    def start(self) -> np.ndarray:
        return self.candidates[self.chosen].theta

    def summary(self, limits: JointLimits | None = None, names=None) -> dict:
        """The ``metrics.json`` block: the chosen start, its margins, every candidate."""
        best = self.candidates[self.chosen]
        out = {
            "chosen": self.chosen,
            "start": [float(v) for v in best.theta],
            "distinct_start_solutions": self.solutions_found,
            "candidates": [c.summary() for c in self.candidates],
            "min_limit_margin": best.min_margin,
            "seconds": dict(self.seconds),
        }
        if limits is not None:
            th = self.track.theta
            room = np.minimum(th - limits.lower, limits.upper - th).min(axis=0)
            keys = names or [f"control{i}" for i in range(th.shape[1])]
            out["limit_distance_rad"] = {k: float(v) for k, v in zip(keys, room, strict=True)}
        return out


def start_solutions(
    model: PoseModel,
    pose: np.ndarray,
    mask: np.ndarray,
    *,
    lower: np.ndarray,
    upper: np.ndarray,
    home: np.ndarray,
    settings: QPSettings | None = None,
    plan: PlanSettings | None = None,
) -> tuple[np.ndarray, int]:
    """Up to ``plan.starts`` distinct solutions of ``pose`` (rows; see the module docstring)
    and the number of distinct converged solutions found. Empty if none converged."""
    plan = plan or PlanSettings()
    reg = QPRegulator(model, lower=lower, upper=upper, settings=settings)
    lim = reg.limits
    rng = np.random.default_rng(plan.seed)
    found: list[np.ndarray] = []
    for r in range(max(1, plan.rounds)):
        seeds = rng.uniform(lim.lower, lim.upper, (plan.seeds, lim.lower.size))
        if r == 0:
            seeds = np.vstack([np.clip(home, lim.lower, lim.upper), seeds])
        sol = reg.solve(np.tile(pose, (len(seeds), 1)), mask, seeds)
        found.extend(sol.theta[sol.converged])
        picked = _farthest(np.array(found), lim, plan.starts, plan.distinct) if found else []
        if len(picked) >= plan.starts:
            break
    if not found:
        return np.zeros((0, lim.lower.size)), 0
    allp = np.array(found)
    count = len(_farthest(allp, lim, len(allp), plan.distinct))
    return allp[_farthest(allp, lim, plan.starts, plan.distinct)], count


def _farthest(theta: np.ndarray, lim: JointLimits, k: int, distinct: float) -> list[int]:
    """Farthest-point selection in ``u = (θ − mid)/half`` (max-norm), from the largest margin."""
    margin = lim.margin(theta).min(axis=1)
    return farthest_points(theta, lim, first=int(np.argmax(margin)), k=k, distinct=distinct)


def plan_path(
    model: PoseModel,
    path,
    *,
    limits: JointLimits,
    home: np.ndarray,
    dt: float,
    settings: QPSettings | None = None,
    plan: PlanSettings | None = None,
    starts: np.ndarray | None = None,
) -> PathPlan:
    """Track ``path`` (a :class:`~kinlearn.execute.tasks.DesiredPath`) from distinct
    solutions of its first pose and keep the best (module docstring). ``limits``: the IK's
    box and the rate limits; ``starts``: start solutions to use instead of the search. If no
    solution of the first pose converges, the path is tracked from ``home`` (its errors then
    say so)."""
    settings = settings or QPSettings()
    plan = plan or PlanSettings()
    t0 = time.perf_counter()
    found = 0
    if starts is None:
        starts, found = start_solutions(
            model, path.poses[0], path.mask, lower=limits.lower, upper=limits.upper,
            home=home, settings=settings, plan=plan,
        )  # fmt: skip
        if len(starts) == 0:
            starts = np.asarray(home, dtype=float)[None]
    else:
        starts = np.atleast_2d(np.asarray(starts, dtype=float))
        found = len(starts)
    t1 = time.perf_counter()
    tracker = QPTracker(model, limits=limits, settings=settings)
    prune = (plan.position, plan.angle)
    cands = _candidates(tracker.track_many(path, starts, dt=dt, prune=prune), starts, [], plan)
    if not any(c.within for c in cands) and plan.drifts:
        # none tracked the path: repair the starts that got furthest with self-motions
        order = sorted(range(len(cands)), key=lambda i: -cands[i].progress)[: plan.retry_starts]
        for i in order:
            tr, changes = tracker.repair(
                path, cands[i].track, dt=dt, tolerance=prune, drifts=plan.drifts, back=plan.back
            )
            if changes:
                cands += _candidates([tr], starts[i][None], changes, plan)
            if cands[-1].within:
                break
    if not any(c.within for c in cands) and plan.drifts and plan.search_rates:
        tr, changes = search(
            tracker, path, starts, dt=dt, tolerance=prune, segment=plan.segment,
            rates=plan.search_rates, beam=plan.beam,
        )  # fmt: skip
        cands += _candidates([tr], tr.theta[:1], changes, plan)
        if not cands[-1].within and plan.backwards:
            cands += _backwards(model, path, tracker, limits, home, dt, settings, plan, prune)
    t2 = time.perf_counter()

    def key(c: StartCandidate):
        err = c.max_position_error / plan.position + c.max_angle_error / plan.angle
        return (not c.track.complete, 0.0 if c.within else err, -c.min_margin)

    chosen = min(range(len(cands)), key=lambda i: key(cands[i]))
    seconds = {"start_search": t1 - t0, "tracking": t2 - t1}
    log.info(
        "plan: %d starts (%d distinct solutions), chose %d: %.3g mm, %.3g deg, margin %.3f",
        len(cands), found, chosen, cands[chosen].max_position_error * 1e3,
        np.degrees(cands[chosen].max_angle_error), cands[chosen].min_margin,
    )  # fmt: skip
    return PathPlan(cands[chosen].track, chosen, cands, found, seconds)


def _backwards(model, path, tracker, limits, home, dt, settings, plan, prune) -> list:
    """The self-motion search on the reversed path from solutions of its last pose, its
    track reversed (:mod:`kinlearn.execute.ik_search`); none if it does not start from rest."""
    back = reversed_path(path)
    ends, _ = start_solutions(
        model, back.poses[0], back.mask, lower=limits.lower, upper=limits.upper, home=home,
        settings=settings, plan=plan,
    )  # fmt: skip
    if len(ends) == 0:
        return []
    tr, changes = search(
        tracker, back, ends, dt=dt, tolerance=prune, segment=plan.segment,
        rates=plan.search_rates, beam=plan.beam, settle=plan.settle,
    )  # fmt: skip
    tr = reversed_track(tr)
    if not starts_at_rest(tr, tracker.limits, tracker.settings.limit_fraction):
        h = float(tr.times[1] - tr.times[0])
        need = np.max(np.abs(tr.theta[1] - tr.theta[0]) / (tracker.limits.acceleration * h * h))
        log.info(
            "plan: the backward search's track (max %.3g mm) does not start from rest (first "
            "step %.3g x the acceleration limit's); not used",
            np.max(tr.position_error) * 1e3, need,
        )  # fmt: skip
        return []
    T = float(tr.times[-1])
    return _candidates([tr], tr.theta[:1], [(T - t, c) for t, c in changes], plan)


def _candidates(tracks, starts, drifts: list, plan: PlanSettings) -> list[StartCandidate]:
    out = []
    for th0, tr in zip(starts, tracks, strict=True):
        pe, ae = float(np.max(tr.position_error)), float(np.max(tr.angle_error))
        bad = (tr.position_error > plan.position) | (tr.angle_error > plan.angle)
        out.append(
            StartCandidate(
                theta=th0,
                track=tr,
                drifts=list(drifts),
                max_position_error=pe,
                max_angle_error=ae,
                min_margin=float(np.min(tr.margin)),
                within=tr.complete and not bad.any(),
                progress=float(tr.times[int(np.argmax(bad))] if bad.any() else tr.times[-1]),
            )
        )
    return out


def _worst(c: StartCandidate, plan: PlanSettings) -> float:
    return max(c.max_position_error / plan.position, c.max_angle_error / plan.angle)


def plan_staged(
    model: PoseModel,
    path,
    *,
    limits: JointLimits,
    home: np.ndarray,
    dt: float,
    settings: QPSettings | None = None,
    plan: PlanSettings | None = None,
    starts: np.ndarray | None = None,
) -> tuple[PathPlan, dict]:
    """:func:`plan_path` in stages (module docstring). Returns the plan and what was done
    (``rate_limits_in_ik``, ``repaired``, ``velocity_need``: the position-only tracks'
    least peak joint speed over the velocity limits, if they were tracked)."""
    plan = plan or PlanSettings()
    args = dict(home=home, dt=dt, settings=settings)
    t0 = time.perf_counter()
    pp = plan_path(model, path, limits=limits, plan=replace(plan, drifts=()), starts=starts, **args)
    info: dict = {"rate_limits_in_ik": True, "repaired": False, "velocity_need": None}
    search = pp.seconds.get("start_search", 0.0)
    if pp.candidates[pp.chosen].within or limits.velocity is None:
        pp.seconds["total"] = time.perf_counter() - t0
        return pp, info
    found = pp.solutions_found
    starts = np.array([c.theta for c in pp.candidates])
    free = plan_path(model, path, limits=limits.positions(), plan=replace(plan, drifts=()),
                     starts=starts, **args)  # fmt: skip
    need = min(
        float(np.max(np.abs(np.diff(c.track.theta, axis=0)) / np.diff(c.track.times)[:, None]
                     / limits.velocity))
        for c in free.candidates
    )  # fmt: skip
    info["velocity_need"] = need
    if need < plan.repair_below and plan.drifts:
        pp = plan_path(model, path, limits=limits, plan=plan, starts=starts, **args)
        info["repaired"] = True
    other = free.candidates[free.chosen]
    if not pp.candidates[pp.chosen].within and (
        other.within or _worst(other, plan) < _worst(pp.candidates[pp.chosen], plan)
    ):
        pp, info["rate_limits_in_ik"] = free, False
    pp.solutions_found = found
    total = time.perf_counter() - t0
    pp.seconds = {"start_search": search, "tracking": total - search, "total": total}
    return pp, info


def regulate(
    model: PoseModel,
    targets: np.ndarray,
    mask: np.ndarray,
    theta0: np.ndarray,
    *,
    box: tuple[np.ndarray, np.ndarray],
    limits: tuple[np.ndarray, np.ndarray],
    settings: QPSettings | None = None,
) -> RegulationResult:
    """Regulation of ``targets`` inside ``box`` by the QP, with the LM as fallback (module
    docstring); ``result.solver`` counts what each solved."""
    settings = settings or QPSettings()
    targets = np.atleast_2d(np.asarray(targets, dtype=np.float64))
    t0 = time.perf_counter()
    sol = solve_within(
        model, targets, mask, theta0, box=box, limits=limits, settings=settings,
        regulator=QPRegulator,
    )  # fmt: skip
    qp_ok = int(sol.converged.sum())
    miss = np.flatnonzero(~sol.converged)
    improved = np.zeros(miss.size, dtype=bool)
    if miss.size:
        polish = Regulator(model, lower=box[0], upper=box[1], settings=settings).solve(
            targets[miss], mask, sol.theta[miss]
        )
        lm = solve_within(
            model, targets[miss], mask, theta0, box=box, limits=limits, settings=settings
        )
        for alt in (polish, lm):
            better = (alt.converged & ~sol.converged[miss]) | (
                (alt.converged == sol.converged[miss])
                & (
                    alt.position_error + alt.angle_error
                    < sol.position_error[miss] + sol.angle_error[miss]
                )
            )
            k = miss[better]
            improved |= better
            for name in ("theta", "predicted", "position_error", "angle_error", "converged"):
                getattr(sol, name)[k] = getattr(alt, name)[better]
            sol.iterations += alt.iterations
    sol.solver = {
        "scheme": "qp",
        "targets": int(targets.shape[0]),
        "qp_converged": qp_ok,
        "lm_fallback_targets": int(miss.size),
        "lm_improved": int(improved.sum()),
        "converged": int(sol.converged.sum()),
        "seconds": time.perf_counter() - t0,
    }
    return sol
