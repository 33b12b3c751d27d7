"""softtendon benchmarks (issue #17): gravity sag and coupling vs constant curvature, the
settle wait, the collection cost. Prints figures (and writes a PNG); set
``OMP_NUM_THREADS=1`` and state the load.

    python tools/bench_tendon.py sag [--count 400] [--png runs/tendon_sag.png]
    python tools/bench_tendon.py settle [--samples 200]
    python tools/bench_tendon.py cost [--workers 2] [-o /tmp/softtendon-paper]

``sag``: settled tip positions (base frame) of random commands inside the feasible set
against the **best-fit constant-curvature model** (Webster & Jones 2010: each section an
arc, its bend from the tendon displacements through the routing of every tendon through
the proximal sections, ``B_k = 2/(3r) Σ_i (u_{k,i} − o_{k,i}) e(β_{k,i})``,
``b_k = B_k − B_{k−1}``), its constants fitted by least squares on half the commands
(tendon radius, both section lengths, the six tendon zero offsets) and scored on the
other half; the same with gravity switched off (what is left is the tendons' loads on the
discs: the distal tendons bend the proximal section, the coupling), and the sag itself
(gravity on vs off at the same commands).

``settle``: the collector's stream (moves at the excitation's speed, holds) on one motion;
per hold length the largest distance of the tip at the sample instant from its fully
settled shape: what ``quasi_static.settle_time`` must cover.

``cost``: ``kinlearn collect`` of the paper-size set (30 x 443 settled samples), wall time.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _load() -> str:
    return "load " + " ".join(f"{v:.1f}" for v in os.getloadavg())


def _robot(gravity: bool = True):
    from kinlearn.hal.registry import load_robot_config, open_robot

    cfg = load_robot_config("softtendon")
    if not gravity:
        opts = dict(cfg.backend_options, gravity=[0.0, 0.0, 0.0])
        cfg = cfg.model_copy(update={"backend_options": opts})
    handle = open_robot(cfg)
    handle.robot.configure()
    return cfg, handle


def cc_tip(params: np.ndarray, u: np.ndarray, cfg) -> np.ndarray:
    """Tip positions (N, 3) of the constant-curvature model; ``params`` = [r, L1, L2, o (6)]."""
    fs = cfg.feasible_set
    names = list(cfg.controls)
    r, lengths, offsets = params[0], params[1:3], params[3:]
    N = u.shape[0]
    T = np.broadcast_to(np.eye(4), (N, 4, 4)).copy()
    prev = np.zeros((N, 2))
    for k, sec in enumerate(fs.sections):
        B = np.zeros((N, 2))
        for name, beta in zip(sec.controls, np.radians(sec.tendon_angles_deg), strict=True):
            j = names.index(name)
            B += np.outer(u[:, j] - offsets[j], [np.cos(beta), np.sin(beta)])
        B *= 2.0 / (3.0 * r)
        b = B - prev
        prev = B
        th = np.linalg.norm(b, axis=1)
        phi = np.arctan2(b[:, 1], b[:, 0])
        L = lengths[k]
        small = th < 1e-6
        ths = np.where(small, 1.0, th)
        s = np.where(small, L * (1 - th**2 / 6), L * np.sin(ths) / ths)  # L sin θ / θ
        c = np.where(small, L * th / 2, L * (1 - np.cos(ths)) / ths)  # L (1 − cos θ) / θ
        cp, sp, ct, st = np.cos(phi), np.sin(phi), np.cos(th), np.sin(th)
        A = np.zeros((N, 4, 4))
        # Rz(φ) Ry(θ) Rz(−φ), position [cos φ c, sin φ c, s]
        A[:, 0, 0] = cp * cp * ct + sp * sp
        A[:, 0, 1] = cp * sp * (ct - 1)
        A[:, 0, 2] = cp * st
        A[:, 1, 0] = cp * sp * (ct - 1)
        A[:, 1, 1] = sp * sp * ct + cp * cp
        A[:, 1, 2] = sp * st
        A[:, 2, 0] = -cp * st
        A[:, 2, 1] = -sp * st
        A[:, 2, 2] = ct
        A[:, 0, 3], A[:, 1, 3], A[:, 2, 3], A[:, 3, 3] = cp * c, sp * c, s, 1.0
        T = T @ A
    return T[:, :3, 3]


def fit_cc(u: np.ndarray, P: np.ndarray, cfg) -> np.ndarray:
    from scipy.optimize import least_squares

    fs = cfg.feasible_set
    x0 = np.r_[fs.tendon_radius, [s.length for s in fs.sections], np.zeros(u.shape[1])]
    lo = np.r_[0.5 * x0[0], 0.5 * x0[1:3], np.full(u.shape[1], -5e-3)]
    hi = np.r_[2.0 * x0[0], 1.5 * x0[1:3], np.full(u.shape[1], 5e-3)]

    def residual(x):  # a section's common offset moves no bend: a tiny ridge pins it
        return np.r_[(cc_tip(x, u, cfg) - P).ravel(), 1e-3 * x[3:]]

    return least_squares(residual, x0, bounds=(lo, hi), x_scale=np.abs(x0) + 1e-3).x


def _commands(cfg, count: int, seed: int) -> np.ndarray:
    d = cfg.robot_description()
    rng = np.random.default_rng(seed)
    return np.array([d.feasible.draw(rng, d.lower, d.upper) for _ in range(count)])


def _settled(handle, u: np.ndarray) -> np.ndarray:
    gt = handle.robot.ground_truth()
    order = np.argsort(u[:, 0])  # neighbours warm-start each other
    P = np.empty((len(u), 3))
    P[order] = gt.settled_base(u[order])[0]
    return P


def sag(args) -> None:
    t0 = time.perf_counter()
    cfg, on = _robot(True)
    _, off = _robot(False)
    u = _commands(cfg, args.count, args.seed)
    P_on, P_off = _settled(on, u), _settled(off, u)
    total = sum(s.length for s in cfg.feasible_set.sections)
    half = len(u) // 2
    out = {}
    for name, P in (("gravity on", P_on), ("gravity off", P_off)):
        x = fit_cc(u[:half], P[:half], cfg)
        e = np.linalg.norm(cc_tip(x, u[half:], cfg) - P[half:], axis=1) * 1e3
        ideal = np.r_[cfg.feasible_set.tendon_radius, [s.length for s in cfg.feasible_set.sections]]
        e0 = np.linalg.norm(cc_tip(np.r_[ideal, np.zeros(6)], u, cfg) - P, axis=1) * 1e3
        out[name] = (x, e)
        print(
            f"{name}: best-fit CC on {half} commands, held-out {len(u) - half}: tip error "
            f"median {np.median(e):.2f} mm, p95 {np.percentile(e, 95):.2f}, max {e.max():.2f} "
            f"({np.median(e) / total / 10:.2f} % of {total * 1e3:.0f} mm); fitted r "
            f"{x[0] * 1e3:.3f} mm, L {x[1] * 1e3:.1f}/{x[2] * 1e3:.1f} mm, offsets "
            f"{np.abs(x[3:]).max() * 1e3:.3f} mm max; nominal constants: median {np.median(e0):.2f}"
        )
    s = np.linalg.norm(P_on - P_off, axis=1) * 1e3
    home = cfg.robot_description().home[None]
    straight = np.linalg.norm(_settled(on, home) - _settled(off, home)) * 1e3
    print(
        f"gravity sag (same commands, on vs off): median {np.median(s):.2f} mm, p95 "
        f"{np.percentile(s, 95):.2f}, max {s.max():.2f}; straight (home): {straight:.2f} mm"
    )
    # coupling: section 2 driven alone moves section 1's end disc
    d = cfg.robot_description()
    gt = off.robot.ground_truth()
    body = int(off.robot.tendon.model.body(f"link{off.robot.tendon.spec.links_per_section}").id)
    fs = cfg.feasible_set
    names = list(cfg.controls)
    moved = []
    for ang in np.linspace(0.0, 1.0, 6)[1:]:
        uu = d.home.copy()
        for name, beta in zip(
            fs.sections[1].controls, np.radians(fs.sections[1].tendon_angles_deg), strict=True
        ):
            uu[names.index(name)] += fs.tendon_radius * ang * np.sin(beta)
        gt.settled_base(d.home[None])
        a = gt._data.xpos[body].copy()
        gt.settled_base(uu[None])
        moved.append((ang, np.linalg.norm(gt._data.xpos[body] - a) * 1e3))
    print(
        "coupling (gravity off): section 2 bent alone by "
        + ", ".join(f"{a:.1f}" for a, _ in moved)
        + " rad moves section 1's end disc by "
        + ", ".join(f"{m:.2f}" for _, m in moved)
        + " mm (CC: 0)"
    )
    print(f"[{time.perf_counter() - t0:.1f} s, {_load()}]")
    if args.png:
        os.environ.setdefault("MPLBACKEND", "Agg")
        import matplotlib.pyplot as plt

        x, e = out["gravity on"]
        Q = cc_tip(x, u, cfg)
        fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
        ax = axes[0]
        ax.scatter(P_on[:, 2] * 1e3, P_on[:, 0] * 1e3, s=6, label="true (settled)")
        ax.scatter(Q[:, 2] * 1e3, Q[:, 0] * 1e3, s=6, label="best-fit CC")
        for a, b in zip(P_on[::4], Q[::4], strict=True):
            ax.plot([a[2] * 1e3, b[2] * 1e3], [a[0] * 1e3, b[0] * 1e3], "k-", lw=0.4)
        ax.set_xlabel("z (mm, along the base)")
        ax.set_ylabel("x (mm, up: gravity is -x)")
        ax.set_title("tip: true vs constant curvature (gravity on)")
        ax.legend()
        ax = axes[1]
        for name, (_, ee) in out.items():
            ax.hist(ee, bins=30, alpha=0.6, label=f"{name}: median {np.median(ee):.1f} mm")
        ax.set_xlabel("held-out tip error of the best-fit CC model (mm)")
        ax.legend()
        ax = axes[2]
        bend = np.linalg.norm(u[:, :3] @ _bend_rows(cfg)[0].T, axis=1)
        ax.scatter(np.degrees(bend), s, s=6)
        ax.set_xlabel("section 1 commanded bend (deg)")
        ax.set_ylabel("gravity sag of the tip (mm)")
        fig.suptitle(f"softtendon: constant curvature does not hold ({_load()})")
        fig.tight_layout()
        Path(args.png).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.png, dpi=100)
        print(f"png: {args.png}")


def _bend_rows(cfg):
    M = cfg.feasible_set.bend_maps(list(cfg.controls))
    return [m[:, :3] for m in M]


def settle(args) -> None:
    from kinlearn.collect.excitation import Excitation, ExcitationSettings
    from kinlearn.collect.sample_schedule import SampleSchedule

    t0 = time.perf_counter()
    cfg, handle = _robot(True)
    robot = handle.robot
    d = robot.description
    st = ExcitationSettings(
        samples_per_motion=args.samples, sample_period=cfg.sample_period,
        control_period=cfg.control_period,
    )  # fmt: skip
    ex = Excitation(d, st, seed=args.seed)
    motion = ex.motion(0)
    gt = robot.ground_truth()
    truth = gt.settled_base(motion.sample_theta)[0]
    r = ex.ticks_per_sample
    print(f"one motion of {args.samples} samples, the excitation's speed:")
    for hold_s in args.holds:
        hold = round(hold_s / cfg.control_period)
        sched = SampleSchedule.settled(args.samples, r, hold)
        robot.reset(motion.theta[0])
        robot.activate()
        at = set(sched.sample_rows() * sched.stride)
        tips = []
        for k, cmd in enumerate(sched.stream(motion.theta)):
            robot.write(cmd)
            if k in at:
                tips.append(robot.tip_at(np.array([robot.sim_time]))[0][0])
        robot.deactivate()
        e = np.linalg.norm(np.array(tips) - truth, axis=1) * 1e3
        print(
            f"  hold {hold_s:.2f} s: tip at the sample vs settled: median {np.median(e):.3f} mm, "
            f"p95 {np.percentile(e, 95):.3f}, max {e.max():.3f}"
        )
    print(f"[{time.perf_counter() - t0:.1f} s, {_load()}]")


def cost(args) -> None:
    print(f"before: {_load()}")
    cmd = [
        sys.executable, "-m", "kinlearn.cli.main", "collect", "--robot", "softtendon", "-o",
        args.output, "--force", "--no-progress", "--workers", str(args.workers),
    ]  # fmt: skip
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ})
    wall = time.perf_counter() - t0
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(out.stdout[-1500:], out.stderr[-500:])
    print(
        f"wall {wall:.1f} s (target <= 180 s), CPU {ru.ru_utime + ru.ru_stime:.1f} s (user + "
        f"system, all processes), workers {args.workers}, after: {_load()}"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="part", required=True)
    a = sub.add_parser("sag")
    a.add_argument("--count", type=int, default=400)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--png", default="runs/tendon_sag.png")
    b = sub.add_parser("settle")
    b.add_argument("--samples", type=int, default=200)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--holds", type=float, nargs="*", default=[0.1, 0.2, 0.3, 0.5])
    c = sub.add_parser("cost")
    c.add_argument("--workers", type=int, default=2)
    c.add_argument("-o", "--output", default="/tmp/softtendon-paper")
    args = p.parse_args()
    {"sag": sag, "settle": settle, "cost": cost}[args.part](args)


if __name__ == "__main__":
    main()
