"""Benchmarks of kinlearn fit (issue 4). Prints figures; asserts nothing.

    .venv/bin/python tools/bench_fit.py epoch   [--dataset DIR] [--threads 1]
    .venv/bin/python tools/bench_fit.py fit     [--dataset DIR] [--epochs N]
                                                [--methods augnet,ffnet] [--seeds 1]
    .venv/bin/python tools/bench_fit.py call
    .venv/bin/python tools/bench_fit.py compare [--dataset DIR] [--threads 2] [--seeds 1]
    .venv/bin/python tools/bench_fit.py stack   [--dataset DIR] [--epochs 3] [--seeds 5]
                                                [--threads 1] [--methods augnet,ffnet]

``epoch``: cost of one training epoch for AugNet (hand-written forward-mode tangent
and ``torch.func.jvp``), FFNet, and the explicit way (each sample's Jacobian by reverse
mode in a loop, then J·Δθ; timed on a few batches and scaled; for the chain also the
vectorised ``vmap`` of per-sample ``jacrev`` over whole epochs): for the default preset's chain
(``ChainNet``, :mod:`kinlearn.model.chain.objective`) and for the four cells (``AugNet``) of
``default --set architecture=cells`` and of ``paper``.
``fit``: a preset end to end (``--preset``, default ``default``), wall time and the
held-out errors against the simulator's ground truth; with several methods/seeds also
the Jacobian accuracy comparison. ``call``: the single-sample pose + Jacobian call
(and batches of 100 and 1,000) of the default chain and of the two cell layouts.
``stack``: ``--seeds`` K seeds trained as one stack (``fit_seeds``) vs K separate
``fit`` calls, a few epochs each (``--presets``; ``cells`` means ``default --set
architecture=cells``): training-loop seconds per epoch per seed, and the largest weight
difference between the two ways (they train the same models). A chain preset is skipped:
``fit_seeds`` fits a chain's seeds one after another, there is no stack.

``compare``: in one run, a candidate fit (``--preset`` with ``--set``) against the
one-model Adam recipe of earlier versions (``--set optimizer=adam ensemble_members=1
epochs=1000``: 0.03 mm / 0.01° on the paper-size iiwa14): wall and CPU seconds, held-out
errors against ground truth, per seed.

Without ``--dataset`` the data are a synthetic iiwa14 (analytic DH, 30 motions × 443
samples, exact same-instant rates) from the test helpers.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "tests" / "model")]  # test helpers

from kinlearn.model.cells.net import AugNet  # noqa: E402
from kinlearn.model.cells.objective import cell_losses, make_spec, make_targets  # noqa: E402
from kinlearn.model.chain.evaluator import ChainPoseModel  # noqa: E402
from kinlearn.model.chain.net import ChainNet  # noqa: E402
from kinlearn.model.chain.objective import ChainTargets, chain_loss, make_chain_spec  # noqa: E402
from kinlearn.model.chain.spec import ChainSpec  # noqa: E402
from kinlearn.train.evaluate import evaluate  # noqa: E402
from kinlearn.train.fitting import fit, fit_seeds  # noqa: E402
from kinlearn.train.settings import preset, with_overrides  # noqa: E402
from kinlearn.train.split import split_indices  # noqa: E402


def load_data(path: str | None):
    """(training set, ground truth or None, label)."""
    if path is None:
        from dh_arm import DHArm, dh_training_set

        return dh_training_set(motions=30, samples=443, seed=0), DHArm(), "synthetic DH iiwa14"
    from kinlearn.data.dataset import Dataset
    from kinlearn.hal.registry import shipped_ground_truth

    ds = Dataset.open(path)
    # the robot stays open for the benchmark's lifetime (the process ends with it)
    gt = _OPEN.enter_context(shipped_ground_truth(ds.robot_identity))
    return ds.training_set(smoothed=True), gt, f"dataset {path}"


_OPEN = contextlib.ExitStack()


def _load():
    return "load avg {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def settings_for(name: str):
    """A preset by name; ``cells`` is ``default --set architecture=cells --set epochs=2000``."""
    if name == "cells":
        return with_overrides(preset("default"), {"architecture": "cells", "epochs": 2000})
    return preset(name)


def bench_epoch(ts, args):
    torch.set_num_threads(args.threads)
    print(f"{args.threads} torch thread(s), {_load()} at start")
    _bench_epoch_chain(ts, "[default: chain]", preset("default"), args)
    _bench_epoch_cells(ts, "[cells: default --set architecture=cells]", settings_for("cells"), args)
    _bench_epoch_cells(ts, "[paper]", preset("paper"), args)
    print(f"{_load()} at end")


def _timer(N, bs, repeats):
    """``epoch_time(step, *, max_steps)``: the best of ``repeats`` epochs of ``step(rows)``
    over batches of ``bs`` (with ``max_steps``, that many batches scaled to an epoch)."""
    steps = -(-N // bs)

    def epoch_time(step, *, max_steps=None):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            n = 0
            for start in range(0, N, bs):
                step(slice(start, start + bs))
                n += 1
                if max_steps and n >= max_steps:
                    break
            times.append((time.perf_counter() - t0) * steps / n)
        return min(times)

    return epoch_time


def _print_epoch(label, head, t_ff, t_tan, t_jvp, t_exp, t_batched=None):
    print(f"{label} {head}: seconds per epoch")
    print(f"  FFNet                      {t_ff:8.3f}")
    print(f"  AugNet (tangent, default)  {t_tan:8.3f}   = {t_tan / t_ff:.2f} x FFNet")
    print(f"  AugNet (torch.func.jvp)    {t_jvp:8.3f}   = {t_jvp / t_ff:.2f} x FFNet")
    print(f"  explicit per-sample J      {t_exp:8.1f}   = {t_exp / t_tan:.0f} x AugNet (tangent)")
    if t_batched is not None:
        print(
            f"  explicit, vmap of jacrev   {t_batched:8.1f}   = {t_batched / t_tan:.0f} x AugNet "
            "(tangent), same batch, whole epoch"
        )


def _epoch_times(loss_of, opt, s, N, args, *, batched=False):
    """Seconds per epoch of FFNet, AugNet (tangent, jvp) and the explicit way (timed on
    4 batches of 64 rows after a warm-up batch, ``loss_of(..., True)``, scaled to ``N``);
    with ``batched``, also ``loss_of`` mode ``"explicit-batched"`` over a whole epoch at
    the training batch size."""
    aug, ff = s.loss_weights("augnet"), s.loss_weights("ffnet")

    def stepper(w, mode, small=False):
        def step(rows):
            loss = loss_of(rows, w, mode, small)
            opt.zero_grad()
            loss.backward()
            opt.step()

        return step

    epoch_time = _timer(N, s.batch_size, args.repeats)
    t_ff = epoch_time(stepper(ff, "none"))
    t_tan = epoch_time(stepper(aug, "tangent"))
    t_jvp = epoch_time(stepper(aug, "jvp"))
    # The explicit way on 4 batches of 64 rows, scaled to N: one batch first as a warm-up
    # (the first call traces), then the best of ``repeats`` (at least 3), as the
    # others are timed; a single cold shot varied 1.5-2.6 s per epoch between runs.
    explicit = stepper(aug, "explicit", True)
    explicit(slice(0, 64))
    t_exp = _timer(256, 64, max(args.repeats, 3))(explicit) / 256 * N
    if not batched:
        return t_ff, t_tan, t_jvp, t_exp
    vectorised = stepper(aug, "explicit-batched")
    vectorised(slice(0, s.batch_size))
    return t_ff, t_tan, t_jvp, t_exp, epoch_time(vectorised)


def _per_sample_rate(net):
    """``J(θ_k)·Δθ_k`` with each sample's 12 × n Jacobian formed on its own (reverse mode,
    graph kept), as :meth:`AugNet.explicit_rate` does for the cells and as the authors'
    code did: the issue's "per-sample explicit Jacobians"."""

    def rate(theta, dtheta):
        rows = []
        for k in range(theta.shape[0]):
            J = torch.autograd.functional.jacobian(
                lambda t: net.forward(t[None])[0], theta[k], create_graph=True, vectorize=True
            )
            rows.append(J @ dtheta[k])
        return torch.stack(rows)

    return rate


def _bench_epoch_chain(ts, label, settings, args):
    """One epoch of the chain (``chain_loss``) by rate mode, as the training loop steps.

    Two explicit references: the per-sample Jacobian loop (the issue's, timed on a few
    small batches like the cells') and ``ChainNet.explicit_rate`` (``vmap`` of per-sample
    ``jacrev``, vectorised over the batch: the stronger one), timed at the training
    batch size over a whole epoch.
    """
    s = with_overrides(settings, {"threads": args.threads})
    split = split_indices(ts, s, seed=0)
    train = ts.subset(split["train"])
    spec = make_chain_spec(train, s)
    net = ChainNet(spec, generator=torch.Generator().manual_seed(0))
    data = ChainTargets.of(
        train, spec, rate_gain=s.rate_gain, rate_pitch_limit_deg=s.rate_pitch_limit_deg
    )
    opt = torch.optim.Adam(net.parameters(), lr=1e-4, foreach=True)
    N, bs = len(train), s.batch_size
    vmap_rate, loop_rate = net.explicit_rate, _per_sample_rate(net)

    def loss_of(rows, w, mode, _small=False):
        if mode.startswith("explicit"):  # chain_loss calls net.explicit_rate
            net.explicit_rate = vmap_rate if mode == "explicit-batched" else loop_rate
            mode = "explicit"
        return chain_loss(net, data.rows(rows), weights=w, rate=mode)

    try:
        times = _epoch_times(loss_of, opt, s, N, args, batched=True)
    finally:
        del net.explicit_rate  # back to the method
    head = (
        f"{N} training samples, batch {bs}, rank {spec.rank}, columns {spec.columns}, "
        f"harmonics {spec.harmonics}, {args.threads} thread(s)"
    )
    _print_epoch(label, head, *times)


def _bench_epoch_cells(ts, label, settings, args):
    s = with_overrides(settings, {"threads": args.threads})
    split = split_indices(ts, s, seed=0)
    train = ts.subset(split["train"])
    spec = make_spec(train, s)
    net = AugNet(spec, generator=torch.Generator().manual_seed(0))
    data = make_targets(train, spec, rate_gain=s.rate_gain)
    opt = torch.optim.Adam(net.parameters(), lr=1e-4, foreach=True)
    N, bs = len(train), s.batch_size
    small = data.rows(slice(0, 256))  # the rows the explicit way is timed on

    def loss_of(rows, w, mode, small_set=False):
        batch = (small if small_set else data).rows(rows)
        return sum(cell_losses(net, batch, weights=w, rate=mode).values())

    # The explicit way on small batches (a per-sample loop): see _epoch_times.
    times = _epoch_times(loss_of, opt, s, N, args)
    head = (
        f"{N} training samples, batch {bs}, layers {spec.position_layers}/"
        f"{spec.angle_layers}, {args.threads} thread(s)"
    )
    _print_epoch(label, head, *times)


def _progress(method, t0):
    def report(epoch, epochs, train, val):
        if epoch % 50 == 0 or epoch == epochs:
            print(
                f"  {method} epoch {epoch}/{epochs} train {train:.3g} val {val:.3g} "
                f"({time.perf_counter() - t0:.0f} s, CPU {time.process_time():.0f} s)",
                flush=True,
            )

    return report


#: the one-model Adam recipe the default replaced (issue 19): ``compare``'s baseline
ADAM_ONE_MODEL = {"optimizer": "adam", "ensemble_members": "1", "epochs": "1000"}


def bench_compare(ts, gt, args):
    """The default fit and the one-model Adam recipe, alternately per seed, same data."""
    base = list(args.set)
    print(f"{args.threads} torch thread(s), {_load()} at start")
    for seed in range(args.seeds):
        for label, extra in (("candidate", []), ("adam 1 model", ADAM_ONE_MODEL)):
            one = argparse.Namespace(**{**vars(args), "seeds": 1, "json": None})
            one.set = base + [f"{k}={v}" for k, v in dict(extra).items()]
            one.first_seed = seed
            print(f"-- {label} (seed {seed}): --set {' '.join(one.set) or '(none)'}", flush=True)
            bench_fit(ts, gt, one)
            print(f"   {_load()}", flush=True)


def bench_fit(ts, gt, args):
    rows = []
    first = getattr(args, "first_seed", 0)
    for method in args.methods.split(","):
        for seed in range(first, first + args.seeds):
            over = {"threads": args.threads}
            if args.epochs:
                over["epochs"] = args.epochs
            for item in args.set:
                k, _, v = item.partition("=")
                over[k] = v
            s = with_overrides(settings_for(args.preset), over)
            t0, c0 = time.perf_counter(), time.process_time()
            r = fit(ts, method=method, settings=s, seed=seed, progress=_progress(method, t0))
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            test = ts.subset(r.split["test"])
            rep = evaluate(r.model, test, ground_truth=gt) if gt is not None else r.test_metrics
            row = {
                "method": method,
                "seed": seed,
                "wall_s": wall,
                "train_s": r.train_seconds,
                "tip_mm": rep["tip_error_mm"],
                "orient_deg": rep["orientation_deg"],
                "eps_rpy_median": rep["eps_rpy"]["median"],
                "rate_mm_median": rep["rate_error_mm"]["median"],
                "jac_pos": rep.get("jacobian_position_rel_error", {}).get("median"),
                "jac_rpy": rep.get("jacobian_rpy_rel_error", {}).get("median"),
                "jac_all": rep.get("jacobian_rel_error", {}).get("median"),
            }
            rows.append(row)
            print(
                f"{method} seed {seed}: {s.epochs} epochs ({s.optimizer}, "
                f"{s.ensemble_members} member(s)), wall {wall:.1f} s (CPU {cpu:.1f} s)"
                f" | tip mm mean "
                f"{row['tip_mm']['mean']:.4g} median {row['tip_mm']['median']:.4g} p95 "
                f"{row['tip_mm']['p95']:.4g} | orient deg median {row['orient_deg']['median']:.4g}"
                f" p95 {row['orient_deg']['p95']:.4g} | eps_RPY median {row['eps_rpy_median']:.2e}"
                f" | rate mm median {row['rate_mm_median']:.4f} | Jacobian rel. median pos "
                f"{row['jac_pos']} rpy {row['jac_rpy']} all {row['jac_all']}",
                flush=True,
            )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    for method in args.methods.split(","):
        mine = [r for r in rows if r["method"] == method]
        if len(mine) > 1 and mine[0]["jac_all"] is not None:
            print(
                f"{method} over {len(mine)} seeds: median of medians tip "
                f"{statistics.median(r['tip_mm']['median'] for r in mine):.3f} mm, "
                f"Jacobian pos {statistics.median(r['jac_pos'] for r in mine):.4f}, "
                f"rpy {statistics.median(r['jac_rpy'] for r in mine):.4f}, "
                f"all {statistics.median(r['jac_all'] for r in mine):.4f}"
            )


def chain_model(settings, *, n_inputs: int = 7, seed: int = 0) -> ChainPoseModel:
    """A random chain of ``settings``' rank/columns/harmonics for ``n_inputs`` revolute inputs."""
    from dh_arm import IIWA_IDENTITY

    spec = ChainSpec(
        n_inputs=n_inputs,
        revolute=(True,) * n_inputs,
        rank=settings.chain_rank,
        columns=settings.chain_columns,
        harmonics=settings.chain_harmonics,
    )
    net = ChainNet(spec, generator=torch.Generator().manual_seed(seed))
    tensors = {k: v.detach().numpy().copy() for k, v in net.tensors().items()}
    lim = np.full(n_inputs, np.pi)
    return ChainPoseModel(spec, tensors, robot_identity=IIWA_IDENTITY, training_range=(-lim, lim))


def bench_call(args):
    from test_model_folder import random_model

    d = preset("default")
    cells = settings_for("cells")
    models = [
        (
            f"default chain (rank {d.chain_rank}, columns {d.chain_columns}, harmonics "
            f"{d.chain_harmonics}, 7 revolute)",
            chain_model(d),
        ),
        (
            f"cells layers (default --set architecture=cells: sin/cos, SiLU) "
            f"{tuple(cells.position_layers)}",
            random_model(sincos=True, layers=tuple(cells.position_layers))[0],
        ),
        (
            "paper layers (raw θ, sigmoid) (100, 50, 50)",
            random_model(
                sincos=False, layers=(100, 50, 50), angle_layers=(100, 50), activation="sigmoid"
            )[0],
        ),
    ]
    for label, model in models:
        theta = np.random.default_rng(0).uniform(-1, 1, 7)
        for _ in range(200):
            model.pose_and_jacobian(theta)
        wall, cpu = [], []
        for _ in range(args.calls):
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            model.pose_and_jacobian(theta)
            c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
            wall.append(t1 - t0)
            cpu.append(c1 - c0)
        us, cus = np.array(wall) / 1e3, np.array(cpu) / 1e3
        print(
            f"single pose+Jacobian, {label} ({_load()}): median "
            f"{np.median(us):.1f} us wall (p95 {np.percentile(us, 95):.1f}), median "
            f"{np.median(cus):.1f} us thread CPU (target <= 20 us; the wall figure includes "
            "time lost to other processes on a loaded machine)"
        )
        for N in (100, 1000):
            th = np.random.default_rng(1).uniform(-1, 1, (N, 7))
            model.pose_and_jacobian(th)
            ts = []
            for _ in range(5):
                t0 = time.perf_counter()
                model.pose_and_jacobian(th)
                ts.append(time.perf_counter() - t0)
            print(f"  batched {N}: median {np.median(ts) * 1e3:.2f} ms over 5")


def bench_stack(ts, args):
    """K seeds as one stack vs K separate fits: seconds per epoch per seed.

    Timed from the end of epoch 1 to the end of the last (the progress callback), so
    setup, the first epoch's warm-up and the final evaluation are left out; wall and
    process CPU both, the better of ``--repeats`` alternating rounds (the machine is
    shared: CPU time is the steadier figure under load).
    """
    K = args.seeds
    epochs = max(args.epochs or 4, 2)
    print(
        f"{K} seeds (stacks of {args.stack_size or K}), {epochs} epochs each (timed: epochs "
        f"2..{epochs}), {args.threads} torch "
        f"thread(s); load average {' '.join(f'{x:.2f}' for x in os.getloadavg())} at start"
    )

    def timed(call, first_seeds):
        """(result, wall, CPU) from epoch 1's end to the last epoch's, summed over stacks
        (``first_seeds``: the first seed of each stack, trained one after the other)."""
        marks = {}

        def progress(*a):
            seed = a[0] if len(a) == 5 else None
            marks.setdefault((seed, a[-4]), (time.perf_counter(), time.process_time()))

        out = call(progress)
        wall = cpu = 0.0
        for k in first_seeds:
            (w1, c1), (w2, c2) = marks[(k, 1)], marks[(k, epochs)]
            wall, cpu = wall + w2 - w1, cpu + c2 - c1
        return out, wall, cpu

    size = args.stack_size or K
    first_seeds = list(range(0, K, size))

    for name in args.presets.split(","):
        if settings_for(name).architecture == "chain":
            print(
                f"[{name}] skipped: architecture=chain, whose seeds fit_seeds fits one after "
                "another (no stack), so stacking does not apply"
            )
            continue
        for method in args.methods.split(","):
            over = {"threads": args.threads, "epochs": epochs}
            for item in args.set:
                k, _, v = item.partition("=")
                over[k] = v
            s = with_overrides(settings_for(name), over)
            sep, stk = [], []
            for _ in range(args.repeats):
                wall = cpu = 0.0
                alone = []
                for k in range(K):
                    r, w, c = timed(
                        lambda cb, k=k, m=method, s=s: fit(
                            ts, method=m, settings=s, seed=k, progress=cb
                        ),
                        [None],
                    )
                    alone.append(r)
                    wall, cpu = wall + w, cpu + c
                sep.append((wall, cpu))
                stacked, w, c = timed(
                    lambda cb, m=method, s=s: fit_seeds(
                        ts,
                        method=m,
                        settings=s,
                        seeds=range(K),
                        progress=cb,
                        stack_size=args.stack_size,
                    ),
                    first_seeds,
                )
                stk.append((w, c))
            diff = max(
                float(np.max(np.abs(x - y)))
                for a, b in zip(alone, stacked, strict=True)
                for key in a.model.layers
                for (x, _), (y, _) in zip(a.model.layers[key], b.model.layers[key], strict=True)
            )
            per = K * (epochs - 1)
            ws, cs = min(x[0] for x in sep) / per, min(x[1] for x in sep) / per
            wk, ck = min(x[0] for x in stk) / per, min(x[1] for x in stk) / per
            n = len(alone[0].split["train"])
            print(
                f"[{name} {method}] {n} training rows, batch {s.batch_size}, seconds per epoch "
                f"per seed: separate wall {ws:.3f} CPU {cs:.3f} | stacked wall {wk:.3f} CPU "
                f"{ck:.3f} | separate/stacked: wall {ws / wk:.2f}, CPU {cs / ck:.2f} | max "
                f"weight difference {diff:.1e}",
                flush=True,
            )
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())} at end")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("part", choices=("epoch", "fit", "call", "stack", "compare"))
    p.add_argument("--dataset", default=None)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--preset", default="default", help="fit: a preset, or cells")
    p.add_argument("--methods", default="augnet")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--calls", type=int, default=20000)
    p.add_argument("--json", default=None)
    p.add_argument("--stack-size", type=int, default=None, help="stack: seeds per stack")
    p.add_argument(
        "--presets",
        default="default,cells,paper",
        help="stack: presets to time (cells: default --set architecture=cells)",
    )
    args = p.parse_args()
    if args.part == "call":
        bench_call(args)
        return
    ts, gt, label = load_data(args.dataset)
    print(f"data: {label}, {len(ts)} samples, {len(ts.motions())} motions")
    if args.part == "epoch":
        bench_epoch(ts, args)
    elif args.part == "stack":
        bench_stack(ts, args)
    elif args.part == "compare":
        bench_compare(ts, gt, args)
    else:
        bench_fit(ts, gt, args)


if __name__ == "__main__":
    main()
