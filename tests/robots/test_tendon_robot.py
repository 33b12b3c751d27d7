"""softtendon (issue #17): the HAL contract with a feasible set, and the physics it shows."""

from __future__ import annotations

import numpy as np
import pytest

from kinlearn.errors import LifecycleError, LimitError
from kinlearn.hal.registry import load_robot_config, open_robot


@pytest.fixture(scope="module")
def config():
    return load_robot_config("softtendon")


@pytest.fixture
def robot(config):
    with open_robot(config) as handle:
        yield handle.robot


def _bent(config, b1, b2, common=0.00075):
    """Tendon displacements of nominal section bends ``b1``, ``b2`` (rad vectors)."""
    fs = config.feasible_set
    names = list(config.controls)
    u = np.zeros(len(names))
    total = np.zeros(2)
    for sec, b in zip(fs.sections, (b1, b2), strict=True):
        total = total + np.asarray(b, dtype=float)
        for name, beta in zip(sec.controls, np.radians(sec.tendon_angles_deg), strict=True):
            u[names.index(name)] = fs.tendon_radius * total @ [np.cos(beta), np.sin(beta)] + (
                common / 3
            )
    return u


def test_write_refused_unless_active_and_outside_the_feasible_set(robot, config):
    d = robot.configure()
    assert d.feasible is not None and d.feasible.contains(d.home)
    with pytest.raises(LifecycleError, match="not active"):
        robot.write(d.home)
    robot.activate()
    robot.write(d.home)  # inside, one step away: taken
    # all three of section 1's tendons pulled 0.3 mm more: inside the box, the servos fight
    pulled = d.home + np.r_[np.full(3, 3e-4), np.zeros(3)]
    with pytest.raises(LimitError, match="feasible set: section 1 common mode"):
        robot.write(pulled)
    # a bend beyond the backbone's strain limit (1.25 rad > 1.2 rad), every tendon in its box
    over = _bent(config, [1.25, 0.0], [0.0, 0.0])
    assert not d.within_limits(over) and np.all(np.abs(over) <= d.upper)
    with pytest.raises(LimitError, match=r"section 1 strain .* > 0.6 %"):
        robot.write(over)
    assert np.array_equal(robot.last_command, d.home)  # nothing refused was sent


def test_feasible_set_draw_and_project(config):
    d = config.robot_description()
    fs = d.feasible
    rng = np.random.default_rng(0)
    pts = np.array([fs.draw(rng, d.lower, d.upper) for _ in range(50)])
    assert np.all(fs.contains(pts, tol=1e-9))
    common = pts[:, :3].sum(axis=1)  # spread over the band, not only on its faces
    assert np.ptp(common) > 0.5 * 1.5e-3
    far = rng.uniform(d.lower, d.upper, (20, d.dof))
    back = fs.project(far, lower=d.lower, upper=d.upper)
    assert np.all(fs.contains(back, tol=1e-9))
    inside = fs.contains(far)
    assert np.array_equal(back[inside], far[inside])


def test_gravity_sag_and_section_coupling(robot, config):
    """Straight commands sag under gravity (base -x); the distal section's tendons, routed
    through the proximal discs, move the proximal section too."""
    d = robot.configure()
    gt = robot.ground_truth()
    P0, _ = gt.settled_base(d.home)
    assert P0[0, 0] < -2e-3 and abs(P0[0, 1]) < 1e-6  # mm of sag along -x, none sideways
    tm = robot.tendon
    mid = int(tm.model.body("link12").id)  # section 1's end disc
    ends = []
    for b2 in ([0.0, 0.0], [0.0, 0.6]):
        gt.settled_base(_bent(config, [0.0, 0.0], b2))
        ends.append(gt._data.xpos[mid].copy())
    # the proximal section's end moves by more than a millimetre with only section 2 driven
    assert np.linalg.norm(ends[1] - ends[0]) > 1e-3
    strain = gt.backbone_strain(_bent(config, [1.0, 0.0], [0.0, 0.0]))
    assert 0.003 < strain[0, 0] < 0.008  # about 1 rad over 120 mm of a 1.2 mm rod: 0.5 %
