"""Servo lag: identified from command vs measured angles on the lab arm, and compensated."""

from __future__ import annotations

import numpy as np
from lab_helpers import lab_robot

from kinlearn.execute.servo_lag import advance, excursion, identify


def _run(robot, commands):
    t, meas = [], []
    for q in commands:
        robot.write(q)
        s = robot.read()
        t.append(s.t)
        meas.append(s.theta)
    return np.array(t), np.array(meas)


def test_lag_is_identified_and_advancing_the_commands_removes_most_of_it():
    robot = lab_robot()
    d = robot.description
    hold = robot.activate().theta
    plan = excursion(hold, lower=d.lower, upper=d.upper, velocity=d.velocity, dt=d.control_period)
    t, meas = _run(robot, plan)
    lag = identify(t, plan, meas)
    assert lag is not None and 0.008 < lag.delay < 0.03
    assert lag.rms_at_delay < 0.2 * lag.rms_at_zero
    # the same excursion again, commanded lag.delay early: measured follows the plan
    t2, meas2 = _run(robot, advance(plan, lag.delay, d.control_period))
    plain = np.sqrt(np.mean((meas - plan) ** 2))
    comp = np.sqrt(np.mean((meas2 - plan) ** 2))
    assert comp < 0.25 * plain
    assert identify(t[:5], plan[:5], meas[:5]) is None  # too little motion to tell
