"""The demo through ROS 2: collect → fit → execute over rmw_zenoh against the in-process robot.

Starts a Zenoh router (``kinlearn driver router``, the stand-in for rmw_zenohd) and the
simulated ros2_control iiwa14 (``kinlearn driver ros2``), then with the same settings:

1. ``collect`` through the ``ros2`` backend (``iiwa14-ros2``, real time) and in process;
2. ``fit`` a model on each dataset (the default model; held-out figures against ground
   truth, as ``fit`` reports them for a shipped simulated robot);
3. ``execute`` the shipped infinity path with the ROS 2 model through ROS 2 (measured by the
   simulated tracker over ``/vrpn_mocap/iiwa14/pose``: its noise and dropouts included), the
   same model in process (ground truth: what the model learnt through ROS 2 is worth), and
   the in-process model in process (the reference).

Usage::

    python tools/demo_ros2.py                       # 10 motions x 150 samples (~3 min of collect)
    python tools/demo_ros2.py --motions 30 --samples 443 --out runs/demo_ros2   # paper size
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml
from bench_drivers import free_port
from bench_drivers import start_driver as start  # tools/ is on the path when run as a script

REPO = Path(__file__).resolve().parents[1]
KINLEARN = [sys.executable, "-m", "kinlearn.cli.main"]
PATH = REPO / "robots" / "iiwa14" / "paths" / "infinity.yaml"


def run(*args: str, check: bool = True) -> float:
    """Run ``kinlearn ARGS``: its wall time, or minus its exit code when it failed."""
    print("$ kinlearn " + " ".join(args), flush=True)
    t = time.monotonic()
    done = subprocess.run([*KINLEARN, *args], check=check)
    return time.monotonic() - t if done.returncode == 0 else -float(done.returncode)


def collect(robot: str, out: Path, size: list[str], retries: int) -> float:
    """Collect, resuming after a lost link (the finished motions are kept) up to ``retries``."""
    first = ["--resume"] if (out / "meta.json").exists() else ["--force"]
    took = run("collect", "--robot", robot, "-o", str(out), *size, *first, check=False)
    while took == -1 and retries > 0:  # exit 1: a failure while running (link lost)
        retries -= 1
        print("  link lost: resuming (the finished motions are kept)")
        took = run("collect", "--robot", robot, "-o", str(out), *size, "--resume", check=False)
    if took < 0:
        raise SystemExit(f"collect into {out} failed")
    return took


def held_out(model: Path) -> str:
    meta = json.loads((model / "model.json").read_text())
    rep = meta.get("metrics", {}).get("test_ground_truth") or meta.get("metrics", {}).get(
        "test_measured", {}
    )
    tip = rep.get("tip_error_mm", {}).get("median")
    ang = rep.get("orientation_error_deg", {}).get("median")
    tip_s = f"{tip:.3f} mm" if tip is not None else "?"
    ang_s = f"{ang:.3f} deg" if ang is not None else "?"
    return f"held-out median tip {tip_s}, orientation {ang_s} ({rep.get('reference', '?')})"


def executed(run_dir: Path) -> str:
    if not (run_dir / "metrics.json").exists():
        return "not executed (refused or failed: see its output above)"
    ev = json.loads((run_dir / "metrics.json").read_text()).get("evaluation", {})
    p = ev.get("eps_p_mm", {}).get("mean")
    r = ev.get("eps_rpy", {}).get("mean")
    g = ev.get("geodesic_deg", {}).get("mean")
    return (
        f"eps_P {p:.3f} mm, eps_RPY {r:.2e}, geodesic {g:.3f} deg "
        f"({ev.get('samples_reached', '?')} samples, {ev.get('source', '?')})"
        if p is not None
        else f"no evaluation ({ev.get('status', '?')})"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--motions", type=int, default=10)
    ap.add_argument("--samples", type=int, default=150)
    ap.add_argument("--epochs", type=int, default=None, help="override the fit preset's epochs")
    ap.add_argument("--out", type=Path, default=Path("runs/demo_ros2"))
    ap.add_argument("--mode", choices=["client", "peer"], default="client")
    ap.add_argument(
        "--rt-priority", type=int, default=0, help="SCHED_FIFO for the router and the arm"
    )
    ap.add_argument("--retries", type=int, default=3, help="resumes after a lost link")
    ap.add_argument("--port", type=int, default=0, help="the router's port (default: a free one)")
    args = ap.parse_args()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    for name in ("run-ros2", "run-ros2-model-local", "run-local"):
        shutil.rmtree(out / name, ignore_errors=True)  # execute refuses an existing folder
    port = args.port or free_port()  # resuming a dataset needs the same robot config
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = yaml.safe_load((REPO / "robots" / "iiwa14" / "ros2.yaml").read_text())
    cfg["collision_model"] = str(REPO / "robots" / "iiwa14" / cfg["collision_model"])
    cfg["backend_options"].update(endpoint=endpoint, mode=args.mode)
    ros2_cfg = out / "iiwa14-ros2.yaml"
    ros2_cfg.write_text(yaml.safe_dump(cfg))
    one, five, _ = os.getloadavg()
    print(f"== demo through ROS 2 (load {one:.1f} / {five:.1f} on {os.cpu_count()} CPUs)")
    rt = ["--rt-priority", str(args.rt_priority)] if args.rt_priority > 0 else []
    router = start(["driver", "router", "--listen", endpoint, *rt], "router listening")
    arm = start(["driver", "ros2", "--robot", "iiwa14", "--router", endpoint, *rt], "driver ros2:")
    size = ["--motions", str(args.motions), "--samples", str(args.samples), "--no-progress"]
    fit = ["--force", "--no-progress"] + (
        [] if args.epochs is None else ["--epochs", str(args.epochs)]
    )
    times: dict[str, float] = {}
    try:
        times["collect ros2"] = collect(str(ros2_cfg), out / "data-ros2", size, args.retries)
        times["collect in process"] = collect("iiwa14", out / "data-local", size, 0)
        times["fit ros2"] = run("fit", str(out / "data-ros2"), "-o", str(out / "model-ros2"), *fit)
        times["fit in process"] = run(
            "fit", str(out / "data-local"), "-o", str(out / "model-local"), *fit
        )
        ex = ["execute", str(PATH)]
        # a model too poor for the path is refused (exit 2, nothing moves): reported below
        ros2_model, run_ros2 = ["--model", str(out / "model-ros2")], ["-o", str(out / "run-ros2")]
        times["execute ros2"] = run(
            *ex, *ros2_model, "--robot", str(ros2_cfg), *run_ros2, check=False
        )
        run(*ex, *ros2_model, "-o", str(out / "run-ros2-model-local"), check=False)
        run(*ex, "--model", str(out / "model-local"), "-o", str(out / "run-local"), check=False)
    finally:
        for proc in (arm, router):
            proc.send_signal(signal.SIGTERM)
            try:
                proc.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
    print("\n== results (same settings; held-out = test motions only)")
    print(f"dataset through ROS 2:   {held_out(out / 'model-ros2')}")
    print(f"dataset in process:      {held_out(out / 'model-local')}")
    print(f"execute, ROS 2 model through ROS 2:  {executed(out / 'run-ros2')}")
    print(f"execute, ROS 2 model in process:     {executed(out / 'run-ros2-model-local')}")
    print(f"execute, in-process model in process: {executed(out / 'run-local')}")
    print(
        "times: "
        + ", ".join(f"{k} {v:.0f} s" if v >= 0 else f"{k} exit {-v:.0f}" for k, v in times.items())
    )
    one, five, _ = os.getloadavg()
    print(f"load after: {one:.1f} / {five:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
