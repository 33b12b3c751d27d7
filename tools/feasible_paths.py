"""A seeded generator of feasible paths: every path has a joint solution within the limits.

    python tools/feasible_paths.py --robot iiwa14 --count 200 --seed 0 [--out DIR]

Each path is the exact tip pose (the simulator's ground truth, through its one
``ground_truth()`` call) along a *witness*: a smooth joint trajectory inside 90 % of the
position range whose velocity, acceleration and jerk stay within ``usage`` × 90 % of the
limits (``usage`` drawn in [0.3, 1], the path's speed). So a solution exists by
construction; the IK under test never sees the witness, only the poses. With ``--out`` the
paths are written as ``path.yaml`` files (waypoints every 20 ms, linearly interpolated:
for ``kinlearn execute``); the benchmarks use the exact, smooth poses in memory.

Families (drawn in turn):

- ``sines``: each joint a sum of three sines of random frequency (0.2–1 cycles per path),
  rescaled into a random part (10–80 % of the width) of the 90 % box; the time law is the quintic
  ``σ = 10τ³ − 15τ⁴ + 6τ⁵`` (rest to rest).
- ``spline``: a clamped cubic spline through 4–8 random configurations, same time law.
- ``sweep``: a rest-to-rest move of one to three joints between two random configurations.
- ``circle_down`` / ``rise_down`` / ``turn_down`` (arms, the cases of issue #18): the tool
  points down (its z axis along −z of the base) while the tip circles in a horizontal plane
  (radius 5–25 cm, yaw fixed or turning with the circle), rises or descends 10–40 cm, or
  stays put while the tool turns 90–324° about the vertical. These are defined in task space;
  their witness is found by Newton continuation of a *non-redundant* problem: one joint
  (the third) follows a prescribed smooth curve, the other six solve the full pose at each of
  600 samples from the previous solution. A draw whose continuation fails or leaves 90 % of
  the limits is drawn again (the count of redraws is reported), so the family is not filtered
  by the IK under test.
- ``*_tilt``: the same tool-down families with yaw free (controlled: x, y, z, roll, pitch).

Robots without a tool-down family (the soft robots) get the joint-space families, with
the controlled components given by ``--controlled`` (default all six).

Witnesses that pass within ``--min-sigma`` (× ℓ) of a singularity of the task Jacobian are
drawn again: there every solution of the S-R-S arms is singular (the elbow stretched), and a
velocity-bounded IK cannot follow a singular crossing exactly. The rejections are counted.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from kinlearn.execute.tasks import COMPONENTS, DesiredPath, Tolerance
from kinlearn.geometry import so3
from kinlearn.geometry.rotations import matrix_from_rpy, rpy_from_matrix
from kinlearn.hal.registry import load_robot_config, open_robot

FRACTION = 0.9  # of every limit the witness may use
FAMILIES_ARM = ("sines", "spline", "sweep", "circle_down", "rise_down", "turn_down",
                "circle_down_tilt", "rise_down_tilt")  # fmt: skip
FAMILIES_JOINT = ("sines", "spline", "sweep")
GRID = 600  # samples of σ the witness is built and checked on
DOWN = np.diag([1.0, -1.0, -1.0])  # tool z along −z of the base (yaw 0)


@dataclass
class FeasiblePath:
    """One generated path: its witness, exact poses and what it was drawn from."""

    name: str
    family: str
    robot: str
    mask: np.ndarray  # (6,) controlled components
    duration: float  # s
    samples: int
    witness_fn: object = field(repr=False)  # t (M,) -> θ (M, n)
    pose_fn: object = field(repr=False)  # t (M,) -> (M, 6)
    params: dict = field(default_factory=dict)

    @property
    def times(self) -> np.ndarray:
        return np.linspace(0.0, self.duration, self.samples)

    def witness(self, t) -> np.ndarray:
        return self.witness_fn(np.atleast_1d(np.asarray(t, dtype=float)))

    def task(self, tolerance: Tolerance | None = None) -> DesiredPath:
        """The path as the IK sees it (poses only)."""
        t = self.times
        return DesiredPath(
            t, self.pose_fn(t), self.mask.copy(), self.pose_fn, tolerance or Tolerance()
        )

    def to_yaml(self, period: float = 0.02) -> dict:
        """A ``path.yaml`` content with waypoints every ``period`` s."""
        t = np.arange(0.0, self.duration + 1e-9, period)
        if t[-1] < self.duration - 1e-9:
            t = np.append(t, self.duration)
        P = self.pose_fn(t)
        return {
            "robot": self.robot,
            "description": f"feasible path {self.name} ({self.family}), tools/feasible_paths.py",
            "controlled": [c for c, m in zip(COMPONENTS, self.mask, strict=True) if m],
            "path": {
                "samples": self.samples,
                "waypoints": [
                    {
                        "t": float(ti),
                        "position": [float(v) for v in p[:3]],
                        "rpy": [float(v) for v in p[3:]],
                    }
                    for ti, p in zip(t, P, strict=True)
                ],  # fmt: skip
            },
        }


def _quintic(tau):
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


class _Generator:
    def __init__(self, robot: str, *, seed: int, samples: int, min_sigma: float, controlled):
        self.robot = robot
        cfg = load_robot_config(robot)
        self.handle = open_robot(cfg)
        self.d = self.handle.robot.configure()
        self.gt = self.handle.robot.ground_truth()
        self.rng = np.random.default_rng(seed)
        self.samples = samples
        self.min_sigma = min_sigma
        d = self.d
        self.mid = (d.upper + d.lower) / 2
        self.half = (d.upper - d.lower) / 2 * FRACTION
        self.lo, self.hi = self.mid - self.half, self.mid + self.half
        self.n = d.dof
        self.mask = np.array([c in controlled for c in COMPONENTS])
        _, J = self.gt.pose_and_jacobian(d.home)
        self.scale = float(np.median(np.linalg.norm(J[:3], axis=0)))
        self.rejected: dict[str, int] = {}

    def close(self):
        self.handle.close()

    def _reject(self, why: str) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1

    # -- checks shared by all families -------------------------------------------------------
    def _sigma_min(self, theta: np.ndarray, mask: np.ndarray) -> float:
        """Smallest singular value of the weighted task Jacobian along the witness (÷ ℓ)."""
        p, R, Jp, Jw = self.gt.frame_and_jacobian(theta)
        rows = [Jp[:, mask[:3]]]
        if mask[3:].all():
            rows.append(0.6 * self.scale * Jw)
        elif mask[3:].any():  # tilt tasks: yaw free, the rotation rows about base x and y
            rows.append(0.6 * self.scale * Jw[:, :2])
        A = np.concatenate(rows, axis=1) / self.scale
        return float(np.min(np.linalg.svd(A, compute_uv=False)[:, -1]))

    def _duration(self, spline: CubicSpline, usage: float) -> float | None:
        """Shortest duration keeping the witness within ``usage·FRACTION`` of the rate limits
        (finite differences with the quintic time law; None: it leaves 90 % of the range)."""
        d = self.d
        tau = np.linspace(0.0, 1.0, 4 * GRID)
        th = spline(_quintic(tau))
        if np.any(th < self.lo - 1e-9) or np.any(th > self.hi + 1e-9):
            return None
        h = tau[1] - tau[0]
        v = np.abs(np.diff(th, axis=0)).max(axis=0) / h
        a = np.abs(np.diff(th, 2, axis=0)).max(axis=0) / h**2
        j = np.abs(np.diff(th, 3, axis=0)).max(axis=0) / h**3
        k = usage * FRACTION / 1.02  # 2 % for the finite differences
        T = max(
            float(np.max(v / (k * d.velocity))),
            float(np.sqrt(np.max(a / (k * d.acceleration)))),
            float(np.cbrt(np.max(j / (k * d.jerk)))),
        )
        return max(T, 0.5)

    def _finish(self, name, family, mask, sigma_grid, theta, usage, params, pose_fn=None):
        if self._sigma_min(theta, mask) < self.min_sigma:
            self._reject("near a singularity")
            return None
        spline = CubicSpline(sigma_grid, theta, axis=0)
        T = self._duration(spline, usage)
        if T is None:
            self._reject("outside 90 % of the range")
            return None

        def witness(t, T=T, spline=spline):
            return spline(_quintic(np.asarray(t) / T))

        gt = self.gt
        if pose_fn is None:

            def poses(t, witness=witness):
                return gt.pose(witness(t))

        else:

            def poses(t, T=T, f=pose_fn):
                return f(_quintic(np.asarray(t) / T))

        params = dict(params, usage=float(usage), duration=float(T))
        return FeasiblePath(name, family, self.robot, mask, T, self.samples, witness, poses, params)

    # -- joint-space families --------------------------------------------------------------------
    def _box_part(self):
        """A random sub-interval of the 90 % box per joint (10–80 % of its width)."""
        width = self.rng.uniform(0.1, 0.8, self.n) * 2 * self.half
        low = self.lo + self.rng.uniform(0, 1, self.n) * (2 * self.half - width)
        return low, width

    def sines(self, name):
        s = np.linspace(0.0, 1.0, GRID)
        f = self.rng.uniform(0.2, 1.0, (3, self.n))
        a = self.rng.uniform(0.2, 1.0, (3, self.n))
        ph = self.rng.uniform(0, 2 * np.pi, (3, self.n))
        raw = np.sum(
            a[:, None] * np.sin(2 * np.pi * f[:, None] * s[None, :, None] + ph[:, None]), 0
        )
        raw = (raw - raw.min(0)) / np.maximum(np.ptp(raw, 0), 1e-12)
        low, width = self._box_part()
        theta = low + raw * width
        usage = self.rng.uniform(0.3, 1.0)
        return self._finish(name, "sines", self.mask, s, theta, usage, {"frequencies": f.tolist()})

    def spline(self, name):
        k = int(self.rng.integers(4, 9))
        low, width = self._box_part()
        pts = low + self.rng.uniform(0, 1, (k, self.n)) * width
        knots = np.linspace(0.0, 1.0, k)
        s = np.linspace(0.0, 1.0, GRID)
        theta = CubicSpline(knots, pts, axis=0, bc_type="clamped")(s)  # may overshoot: redrawn
        usage = self.rng.uniform(0.3, 1.0)
        return self._finish(name, "spline", self.mask, s, theta, usage, {"knots": k})

    def sweep(self, name):
        a = self.rng.uniform(self.lo, self.hi)
        b = a.copy()
        moving = self.rng.choice(self.n, size=int(self.rng.integers(1, 4)), replace=False)
        b[moving] = self.rng.uniform(self.lo[moving], self.hi[moving])
        s = np.linspace(0.0, 1.0, GRID)
        theta = a + s[:, None] * (b - a)
        usage = self.rng.uniform(0.3, 1.0)
        return self._finish(name, "sweep", self.mask, s, theta, usage, {"joints": moving.tolist()})

    # -- tool-down families (task space, witness by continuation) --------------------------------
    def _newton(self, theta, target_p, target_R, free: int, iters: int = 20):
        """Full-pose Newton with joint ``free`` held: 6 equations, n − 1 = 6 unknowns."""
        cols = [j for j in range(self.n) if j != free]
        th = theta.copy()
        for _ in range(iters):
            p, R, Jp, Jw = self.gt.frame_and_jacobian(th)
            e = np.concatenate([target_p - p, so3.log_one(target_R @ R.T)])
            if float(np.dot(e, e)) < 1e-24:
                return th
            try:
                step = np.linalg.solve(np.concatenate([Jp, Jw])[:, cols], e)
            except np.linalg.LinAlgError:
                return None
            big = float(np.max(np.abs(step)))
            if big > 0.3:
                step *= 0.3 / big
            th[cols] += step
        return None

    def _down_start(self):
        """A configuration in the box with the tool pointing down: damped Gauss-Newton on the
        orientation alone (3 rows, all joints; the position is whatever it becomes)."""
        th = self.rng.uniform(self.lo, self.hi)
        for _ in range(60):
            _, R, _, Jw = self.gt.frame_and_jacobian(th)
            yaw = rpy_from_matrix(R)[2]
            e = so3.log(matrix_from_rpy(np.array([np.pi, 0.0, yaw])) @ R.T)
            if np.linalg.norm(e) < 1e-12:
                break
            step = Jw.T @ np.linalg.solve(Jw @ Jw.T + 1e-6 * np.eye(3), e)
            th = np.clip(th + step * min(1.0, 0.3 / np.max(np.abs(step))), self.lo, self.hi)
        else:
            return None
        return th

    def down(self, name, kind: str, tilt: bool):
        family = f"{kind}_down" + ("_tilt" if tilt else "")
        th0 = self._down_start()
        if th0 is None or np.any(th0 < self.lo) or np.any(th0 > self.hi):
            self._reject("no tool-down start")
            return None
        p0, R0, _, _ = self.gt.frame_and_jacobian(th0)
        yaw0 = float(rpy_from_matrix(R0)[2])
        rng = self.rng
        params: dict = {"start_position": p0.tolist(), "start_yaw": yaw0}
        if kind == "circle":
            r = rng.uniform(0.05, 0.25)
            phi0 = rng.uniform(0, 2 * np.pi)
            centre = p0 - r * np.array([np.cos(phi0), np.sin(phi0), 0.0])
            turns = rng.choice([-1.0, 1.0])
            follow = bool(rng.integers(0, 2))
            params.update(radius=r, centre=centre.tolist(), direction=turns, yaw_follows=follow)

            def at(s):
                u = phi0 + turns * 2 * np.pi * s
                P = centre + r * np.stack([np.cos(u), np.sin(u), np.zeros_like(u)], -1)
                yaw = yaw0 + (u - phi0) * follow
                return P, yaw

        elif kind == "rise":
            dz = rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 0.4)
            params.update(rise=dz)

            def at(s):
                return p0 + np.outer(s, [0.0, 0.0, dz]), np.full_like(s, yaw0)

        else:  # turn
            turn = rng.choice([-1.0, 1.0]) * rng.uniform(np.pi / 2, 1.8 * np.pi)
            params.update(turn_deg=float(np.degrees(turn)))

            def at(s):
                return np.tile(p0, (s.size, 1)), yaw0 + turn * s

        free = 2
        a3 = rng.uniform(-0.3, 0.3)  # the held joint's prescribed curve: θ3(s) = θ3(0) + a3·sin(πs)
        params.update(held_joint=free + 1, held_amplitude=a3)
        s = np.linspace(0.0, 1.0, GRID)
        P, yaw = at(s)
        Rs = matrix_from_rpy(np.stack([np.full_like(s, np.pi), np.zeros_like(s), yaw], -1))
        theta = np.empty((GRID, self.n))
        th = th0.copy()
        for i in range(GRID):
            th[free] = th0[free] + a3 * np.sin(np.pi * s[i])
            th = self._newton(th, P[i], Rs[i], free)
            if th is None:
                self._reject("continuation failed")
                return None
            if np.any(th < self.lo) or np.any(th > self.hi):
                self._reject("outside 90 % of the range")
                return None
            theta[i] = th
        mask = np.ones(6, dtype=bool)
        if tilt:
            mask[5] = False

        def pose_fn(sig, at=at):
            sig = np.atleast_1d(sig)
            P, yaw = at(sig)
            rpy = np.stack([np.full_like(sig, np.pi), np.zeros_like(sig), yaw], -1)
            return np.concatenate([P, rpy_from_matrix(matrix_from_rpy(rpy))], -1)

        usage = rng.uniform(0.3, 1.0)
        return self._finish(name, family, mask, s, theta, usage, params, pose_fn=pose_fn)

    def draw(self, family: str, name: str, tries: int = 200):
        for _ in range(tries):
            if family.endswith(("_down", "_down_tilt")):
                kind = family.split("_")[0]
                out = self.down(name, kind, family.endswith("_tilt"))
            else:
                out = getattr(self, family)(name)
            if out is not None:
                return out
        raise RuntimeError(f"{self.robot}: no feasible {family} path in {tries} draws")


def generate(
    robot: str,
    count: int,
    *,
    seed: int = 0,
    samples: int = 100,
    families=None,
    controlled=COMPONENTS,
    min_sigma: float = 0.04,
) -> tuple[list[FeasiblePath], dict]:
    """``count`` feasible paths on ``robot`` (families in turn) and the redraw counts."""
    g = _Generator(robot, seed=seed, samples=samples, min_sigma=min_sigma, controlled=controlled)
    try:
        if families is None:
            families = FAMILIES_ARM if g.n == 7 and _has_tool_down(g) else FAMILIES_JOINT
        paths = [g.draw(families[i % len(families)], f"{robot}-{i:03d}") for i in range(count)]
        return paths, dict(g.rejected)
    finally:
        g.close()


def _has_tool_down(g: _Generator) -> bool:
    """Whether the robot can point its tool down somewhere in its box (an arm)."""
    for _ in range(20):
        if g._down_start() is not None:
            return True
    return False


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robot", default="iiwa14")
    ap.add_argument("--count", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--samples", type=int, default=100)
    ap.add_argument("--controlled", default=",".join(COMPONENTS))
    ap.add_argument("--out", help="write path.yaml files here")
    args = ap.parse_args(argv)
    import yaml

    paths, rejected = generate(
        args.robot, args.count, seed=args.seed, samples=args.samples,
        controlled=tuple(args.controlled.split(",")),
    )  # fmt: skip
    for p in paths:
        print(f"{p.name} {p.family:18s} {p.duration:6.2f} s  usage {p.params['usage']:.2f}")
    print(f"redraws: {rejected}")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for p in paths:
            text = yaml.safe_dump(p.to_yaml(), sort_keys=False, default_flow_style=None, width=100)
            (out / f"{p.name}.yaml").write_text(text)
        print(f"wrote {len(paths)} files to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
