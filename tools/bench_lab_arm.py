"""Measure the simulated lab arm: gravity sag, servo bandwidth and lag, kinematic errors, speed.

    .venv/bin/python tools/bench_lab_arm.py [--robot iiwa14-lab] [--configs 2000] [--payload KG]

1. The physical parameters as loaded (stiffness, damping, armature, friction, servo gains).
2. Gravity sag at the flange, ``|FK(θm + δ) − FK(θm)|`` with ``δ`` the static deflection, over
   random contact-free configurations within the limits (target: 1–5 mm over the workspace).
3. Servo bandwidth per joint: the −3 dB frequency of motor angle / command for a small sine
   at home (target 10–20 Hz).
4. Servo lag: the delay that best maps the command onto the motor angle along excitation
   motion 0, and what the lag and the dynamic deflection do to the marker pose.
5. Kinematic errors: flange position of the true arm against the nominal DH table.
6. Integration: the marker along motion 0 at the MJCF's timestep against 0.5 ms.
7. Speed: CPU and wall time per control period along motion 0, tracker read every 100 ms.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from kinlearn.collect.contact_checker import ContactChecker
from kinlearn.collect.excitation import Excitation, ExcitationSettings
from kinlearn.hal.registry import load_robot_config, open_robot


def percentiles(x: np.ndarray) -> str:
    p = np.percentile(x, [0, 5, 50, 95, 100])
    return "min {:.3f}  p5 {:.3f}  median {:.3f}  p95 {:.3f}  max {:.3f}".format(*p)


def open_arm(config, timestep: float | None = None):
    robot = open_robot(config).robot
    if timestep is not None:  # the same arm at another step (integration check)
        from kinlearn.robots.lab_arm import LabArm
        from kinlearn.robots.mujoco_kinematics import load_mjcf

        model = load_mjcf(config.resolve(robot.options.model))
        model.opt.timestep = timestep
        robot = LabArm(config, robot.options, model)
    robot.configure()
    return robot


def run_motion(robot, excitation, motion, *, tracker_every: int = 20):
    robot.activate()
    for cmd in excitation.move(robot.last_command, motion.theta[0]):
        robot.write(cmd)
    sensor = robot.pose_sensor()
    sensor.configure()
    seen = 0
    t_start = robot.sim_time
    c0, w0 = time.process_time(), time.perf_counter()
    for k, cmd in enumerate(motion.theta):
        robot.write(cmd)
        if k % 2 == 0:
            robot.read()
        if k % tracker_every == 0:
            new = sensor.read_since(seen)
            seen = new[-1].seq if new else seen
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    return t_start, cpu, wall


def sine_gain(config, joint: int, freq: float, amp: float = 0.005) -> float:
    robot = open_arm(config)
    robot.activate()
    d = robot.description
    T = d.control_period
    n = int(max(2.0, 6.0 / freq) / T)
    t = (np.arange(n) + 1) * T
    motor = np.empty(n)
    for k in range(n):
        q = d.home.copy()
        q[joint] += amp * np.sin(2 * np.pi * freq * k * T)
        robot.write(q)
        motor[k] = robot.true_theta()[joint] - d.home[joint]
    half = n // 2
    A = np.stack([np.sin(2 * np.pi * freq * t[half:]), np.cos(2 * np.pi * freq * t[half:])], 1)
    coef, *_ = np.linalg.lstsq(A, motor[half:], rcond=None)
    return float(np.hypot(*coef) / amp)


def bandwidth(config, joint: int) -> float:
    """−3 dB frequency (Hz) by bisection on the gain, from 2 to 40 Hz."""
    lo, hi = 2.0, 40.0
    if sine_gain(config, joint, hi) > 0.7071:
        return hi
    for _ in range(7):
        mid = 0.5 * (lo + hi)
        if sine_gain(config, joint, mid) > 0.7071:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="iiwa14-lab")
    ap.add_argument("--configs", type=int, default=2000)
    ap.add_argument("--payload", type=float, default=None, help="kg at 5 cm along flange z")
    ap.add_argument("--skip-bandwidth", action="store_true")
    args = ap.parse_args()
    config = load_robot_config(args.robot)
    if args.payload is not None:
        options = {
            **config.backend_options,
            "payload": {"mass": args.payload, "com": [0.0, 0.0, 0.05]},
        }
        config = config.model_copy(update={"backend_options": options})
    print(f"load: {os.getloadavg()[0]:.2f} (1 min), {os.cpu_count()} cores")
    robot = open_arm(config)
    m, lab = robot.model, robot.lab
    spring = [m.joint(f"joint{i + 1}").dofadr[0] for i in range(lab.dof)]
    motor = [m.joint(f"motor{i + 1}").dofadr[0] for i in range(lab.dof)]
    print(f"\n1. parameters ({config.name}, MuJoCo step {m.opt.timestep * 1e3:g} ms)")
    print("   stiffness Nm/rad      ", np.array2string(lab.stiffness, precision=0))
    print("   transmission damping  ", np.array2string(m.dof_damping[spring], precision=1))
    print("   armature kg m²        ", np.array2string(m.dof_armature[motor], precision=2))
    print("   motor damping Nm s/rad", np.array2string(m.dof_damping[motor], precision=2))
    print("   Coulomb friction Nm   ", np.array2string(m.dof_frictionloss[motor], precision=2))
    print("   servo kp Nm/rad       ", np.array2string(robot._kp, precision=0))
    print("   servo kv Nm s/rad     ", np.array2string(robot._kv, precision=1))
    print("   torque limit Nm       ", np.array2string(robot._torque_limit, precision=0))
    print(f"   payload {robot.options.payload.mass:g} kg at {robot.options.payload.com} m")

    gt = robot.ground_truth()
    d = robot.description
    rng = np.random.default_rng(1)
    free = ContactChecker.from_config(config)
    Q = rng.uniform(d.lower, d.upper, (int(args.configs * 1.3) + 10, d.dof))
    Q = Q[free(Q)][: args.configs]
    link = gt.settled_link_angles(Q)
    sag = 1e3 * np.linalg.norm(gt.flange_fk(link)[0] - gt.flange_fk(Q)[0], axis=1)
    print(f"\n2. gravity sag at the flange over {len(Q)} contact-free configurations (mm)")
    print("   " + percentiles(sag))
    print("   max deflection per joint (mrad)", np.round(1e3 * np.abs(link - Q).max(0), 3))

    if not args.skip_bandwidth:
        print("\n3. servo bandwidth at home (−3 dB, 5 mrad sine), Hz")
        print("   " + "  ".join(f"j{j + 1} {bandwidth(config, j):.1f}" for j in range(d.dof)))

    ex = Excitation(
        d,
        ExcitationSettings(
            samples_per_motion=config.excitation.samples_per_motion,
            sample_period=config.sample_period,
            control_period=config.control_period,
        ),
        seed=0,
        free=free,
    )
    motion = ex.motion(0)
    robot = open_arm(config)
    t_start, cpu, wall = run_motion(robot, ex, motion)
    gt = robot.ground_truth()
    T = d.control_period
    tt = t_start + (np.arange(len(motion.theta)) + 1) * T  # after each write
    motor_t = gt.motor_at(tt)
    cmd = motion.theta
    delays = np.arange(0.0, 0.04, 0.0005)
    rms = []
    for delay in delays:
        shifted = np.stack([np.interp(tt - delay, tt - T, cmd[:, j]) for j in range(d.dof)], axis=1)
        rms.append(np.sqrt(np.mean((motor_t - shifted) ** 2)))
    best = float(delays[int(np.argmin(rms))])
    every = slice(None, None, 20)
    P_true = gt.pose_at(tt[every])[0]
    P_motor = gt.fk(motor_t[every])[0]
    P_cmd = gt.fk(cmd[every])[0]
    dyn = 1e3 * np.linalg.norm(P_true - P_motor, axis=1)
    lag = 1e3 * np.linalg.norm(P_true - P_cmd, axis=1)
    print(f"\n4. servo lag along excitation motion 0 ({len(cmd)} control periods)")
    print(f"   best delay command → motor: {best * 1e3:.1f} ms (rms {min(rms) * 1e3:.3f} mrad,")
    print(f"   {rms[0] * 1e3:.3f} mrad at 0 delay); max |command − motor| per joint (mrad)")
    print("   ", np.round(1e3 * np.abs(cmd - motor_t).max(0), 2))
    print("   marker, true vs settled at the motor angles (dynamic deflection), mm:")
    print("   " + percentiles(dyn))
    print("   marker, true vs settled at the commanded angles (lag + deflection), mm:")
    print("   " + percentiles(lag))

    nominal = open_robot("iiwa14").robot.ground_truth()
    Qk = Q[:500]
    kin = 1e3 * np.linalg.norm(gt.flange_fk(Qk)[0] - nominal.fk(Qk)[0], axis=1)
    print("\n5. kinematic errors: true vs nominal DH flange position (mm, no sag)")
    print("   " + percentiles(kin))

    fine = open_arm(config, timestep=0.0005)
    t_fine, *_ = run_motion(fine, ex, motion)
    P_fine = fine.ground_truth().pose_at(t_fine + (np.arange(len(cmd)) + 1)[every] * T)[0]
    diff = 1e3 * np.linalg.norm(P_true - P_fine, axis=1)
    print(f"\n6. integration: marker at {m.opt.timestep * 1e3:g} ms vs 0.5 ms steps (mm)")
    print("   " + percentiles(diff))

    print("\n7. speed along motion 0 (write every 5 ms, joint read every 10 ms, tracker 100 ms)")
    print(f"   {cpu / len(cmd) * 1e6:.0f} µs CPU, {wall / len(cmd) * 1e6:.0f} µs wall per period")
    print(f"   paper-size set (30 × {len(cmd)} periods): {30 * cpu:.0f} s CPU of simulation")


if __name__ == "__main__":
    main()
