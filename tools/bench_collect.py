"""Benchmark ``kinlearn collect``: speed, and rate accuracy of smoothed vs raw differences.

    .venv/bin/python tools/bench_collect.py [--robot iiwa14] [--motions 30] [--samples 443]

1. Collection speed: wall time of ``kinlearn.collect.collector.collect`` for the paper-size
   dataset on the simulated robot at its default control period (target: 13,290
   samples in ≤ 30 s).
2. Rate accuracy at the config's default noise: RMS error against ground truth of the
   per-sample increments ΔP, Δθ and ΔRPY, raw central differences vs RTS-smoothed,
   on the rows where both exist. Ground truth: the simulators are ideal position
   servos, so the true θ and θ̇ at a sample are Ruckig's commanded values
   (``theta_cmd``, ``dtheta_cmd``) and the true Δy = J_true(θ) Δθ from
   ``robot.ground_truth().pose_and_jacobian`` (target: smoothed ≥ 3× better).
3. Pairing: Σ‖ΔP − J_true(θ)Δθ‖ / Σ‖ΔP‖ on the smoothed data (noisy; the noise-free
   bound of 1 % is a test).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from kinlearn.collect.collector import collect
from kinlearn.geometry.rotations import wrap_angle
from kinlearn.hal.registry import load_robot_config, open_robot


def rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(a * a, axis=-1))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="iiwa14")
    ap.add_argument("--motions", type=int, default=None)
    ap.add_argument("--samples", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    config = load_robot_config(args.robot)
    with tempfile.TemporaryDirectory() as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        ds = collect(
            config, tmp, motions=args.motions, samples_per_motion=args.samples, seed=args.seed
        )
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        n_samples = sum(m["samples"] for m in ds.meta["motions"])
        print(
            f"robot {config.name}: control period {config.control_period * 1000:g} ms, "
            f"sample period {config.sample_period * 1000:g} ms, noise {config.noise.model_dump()}"
        )
        print(
            f"collection: {ds.num_motions} motions, {n_samples} samples "
            f"({n_samples * config.sample_period:.0f} s robot time) in {wall:.1f} s wall "
            f"({n_samples / wall:.0f} samples/s; {cpu:.1f} s CPU; load average "
            f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores); coverage "
            + " ".join(f"{c:.0%}" for c in ds.coverage())
        )
        with open_robot(config) as handle:
            gt = handle.robot.ground_truth()
        rows = {"dtheta": ([], []), "dposition": ([], []), "drpy": ([], []), "drpy<60": ([], [])}
        pair_num = pair_den = 0.0
        for rec in ds.records():
            v = rec.valid
            inner = np.zeros_like(v)
            inner[1:-1] = v[:-2] & v[1:-1] & v[2:]
            k = np.flatnonzero(inner)
            _, J = gt.pose_and_jacobian(rec.theta_cmd[k])
            d_true = np.einsum("nij,nj->ni", J, rec.dtheta_cmd[k])
            truth = {"dtheta": rec.dtheta_cmd[k], "dposition": d_true[:, :3], "drpy": d_true[:, 3:]}
            raw = {
                "dtheta": (rec.theta_raw[k + 1] - rec.theta_raw[k - 1]) / 2,
                "dposition": (rec.position_raw[k + 1] - rec.position_raw[k - 1]) / 2,
                "drpy": wrap_angle(rec.rpy_raw[k + 1] - rec.rpy_raw[k - 1]) / 2,
            }
            for key in ("dtheta", "dposition", "drpy"):
                rows[key][0].append(raw[key] - truth[key])
                rows[key][1].append(getattr(rec, key)[k] - truth[key])
            # RPY rates away from the singularity at pitch = ±90° (there they blow up)
            far = np.abs(rec.rpy_raw[k, 1]) < np.radians(60)
            rows["drpy<60"][0].append((raw["drpy"] - truth["drpy"])[far])
            rows["drpy<60"][1].append((rec.drpy[k] - truth["drpy"])[far])
            # pairing of the smoothed labels with the true Jacobian at the smoothed θ
            _, Js = gt.pose_and_jacobian(rec.theta[k])
            pred = np.einsum("nij,nj->ni", Js[:, :3], rec.dtheta[k])
            pair_num += float(np.sum(np.linalg.norm(rec.dposition[k] - pred, axis=1)))
            pair_den += float(np.sum(np.linalg.norm(rec.dposition[k], axis=1)))
        print("rate accuracy (RMS of the per-sample increment error vs ground truth):")
        for key, unit in (
            ("dposition", "mm"),
            ("dtheta", "mrad"),
            ("drpy", "mrad"),
            ("drpy<60", "mrad"),
        ):
            e_raw = rms(np.concatenate(rows[key][0])) * 1e3
            e_s = rms(np.concatenate(rows[key][1])) * 1e3
            print(
                f"  {key:9s}: central differences {e_raw:8.4f} {unit}, RTS-smoothed "
                f"{e_s:8.4f} {unit}, ratio {e_raw / e_s:5.1f}x"
            )
        print(
            f"pairing (noisy data): sum|dP - J_true dtheta| / sum|dP| = {pair_num / pair_den:.4%}"
        )


if __name__ == "__main__":
    main()
