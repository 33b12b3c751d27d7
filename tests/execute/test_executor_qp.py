"""The executor's IK schemes (issue #18): "qp" (default) plans the redundancy over the whole
path and regulates with the QP (the LM as fallback); "dls" is today's tracker, unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from kinlearn.errors import ConfigError
from kinlearn.execute.executor import ExecuteSettings, Executor
from kinlearn.execute.ik import IKSettings
from kinlearn.execute.ik_qp import QPSettings
from kinlearn.execute.tasks import DesiredPath, PathSpec, Tolerance, parse_path
from kinlearn.hal.registry import open_robot


def _tool_down_turn(p0=(0.55, 0.0, 0.45), turn_deg=170.0, duration=3.0, samples=40):
    """The tip held still, the tool pointing down, turning about the vertical (smooth law)."""
    turn = np.radians(turn_deg)

    def at(t):
        s = np.clip(np.asarray(t, dtype=float) / duration, 0.0, 1.0)
        s = s**3 * (10 - 15 * s + 6 * s * s)
        yaw = np.angle(np.exp(1j * turn * s))
        n = s.size
        return np.column_stack([np.tile(p0, (n, 1)), np.full(n, np.pi), np.zeros(n), yaw])

    t = np.linspace(0.0, duration, samples)
    return PathSpec("iiwa14", DesiredPath(t, at(t), np.ones(6, bool), at, Tolerance()), None, {})


def _plan(spec, **settings):
    with open_robot("iiwa14") as h:
        ex = Executor(h, h.robot.ground_truth(), settings=ExecuteSettings(**settings))
        ex.connect()
        return ex.plan(spec)


def test_settings_validate_the_scheme():
    assert ExecuteSettings().ik_scheme == "qp" and isinstance(ExecuteSettings().ik, QPSettings)
    with pytest.raises(ValueError, match="ik_scheme"):
        ExecuteSettings(ik_scheme="pinv")
    with pytest.raises(TypeError, match="ik"):
        ExecuteSettings(ik={"gain": 3.0})
    with pytest.raises(ValueError, match="follow_scales"):
        ExecuteSettings(follow_scales=(1.5, 1.2))
    widened = ExecuteSettings(ik=IKSettings(gain=3.0, limit_margin=0.02)).qp
    assert isinstance(widened, QPSettings) and (widened.gain, widened.limit_margin) == (3.0, 0.02)


def test_qp_tracks_a_tool_down_turn_that_dls_cannot():
    """The issue's case: the tool down while the tip turns 170° about the vertical. Today's
    IK leaves the tolerance on the model itself; the planned QP IK tracks it within 1 µm and
    0.001° after smoothing, with no time warp, and reports its start search."""
    spec = _tool_down_turn()
    with pytest.raises(ConfigError, match="unreachable on the model"):
        _plan(spec, ik_scheme="dls")
    plan = _plan(spec)
    s = plan.summary()
    assert s["ik_scheme"] == "qp" and s["time_warp_share"] == 0.0 and plan.time_scale == 1.0
    e = s["model_space_errors"]
    assert e["eps_p_mm"]["max"] < 1e-3 and e["geodesic_deg"]["max"] < 1e-3
    ip = s["ik_plan"]
    assert ip["distinct_start_solutions"] >= 8 and len(ip["candidates"]) >= 8
    assert ip["rate_limits_in_ik"] and ip["candidates"][ip["chosen"]]["within_tolerance"]
    assert np.allclose(ip["start"], plan.start) and 0.0 < ip["min_limit_margin"] < 0.5
    assert set(ip["limit_distance_rad"]) == set(plan.description.control_names)


def test_a_path_too_fast_for_the_limits_is_left_to_the_time_warp():
    """An infinity in 1 s needs ~1.8x the velocity limits: the rate-limited QP lags, so the
    plan tracks within the position limits only and the time warp slows it (last resort)."""
    gen = {"type": "infinity", "size": [0.25, 0.125], "centre": [0.55, 0.0, 0.45],
           "plane": "yz", "rpy": [3.141593, 0.0, 3.141593]}  # fmt: skip
    spec = parse_path({"robot": "iiwa14", "path": {"duration": 1.0, "samples": 50,
                                                   "generator": gen}})  # fmt: skip
    plan = _plan(spec)
    ip = plan.ik_plan
    assert not ip["rate_limits_in_ik"] and not ip["repaired"] and ip["velocity_need"] > 1.5
    assert plan.time_scale > 1.5 and plan.time_warp_share > 0.5


def test_qp_regulation_is_never_worse_than_the_lm():
    """Random reachable targets (and a few beyond reach) from home: every target the LM
    regulation reaches, the QP regulation with its LM fallback reaches too."""
    rng = np.random.default_rng(5)
    with open_robot("iiwa14") as h:
        gt = h.robot.ground_truth()
        d = h.robot.configure()
        theta = rng.uniform(d.lower * 0.9, d.upper * 0.9, (24, d.dof))
        targets = gt.pose(theta)
        targets[-3:, 0] += 2.0  # out of reach
        mask = np.ones(6, bool)
        sols = {}
        for scheme in ("dls", "qp"):
            ex = Executor(h, gt, settings=ExecuteSettings(ik_scheme=scheme))
            ex.connect()
            sols[scheme] = ex.regulate(targets, mask, d)
    qp, lm = sols["qp"], sols["dls"]
    assert np.all(qp.converged[lm.converged]) and not qp.converged[-3:].any()
    assert qp.converged[:-3].sum() >= 20
    assert np.all(qp.theta >= d.lower) and np.all(qp.theta <= d.upper)
    info = qp.solver
    assert info["targets"] == 24 and info["converged"] == int(qp.converged.sum())
    assert info["lm_fallback_targets"] == 24 - info["qp_converged"] >= 3
