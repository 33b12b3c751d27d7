"""Pictures of a run: the desired and actual path (``path.png``, like the paper's Fig. 6),
the error along it (``error.png``), a 3-D view of the tip path (``path3d.png``) and a few
rendered frames of the executed motion (``frame_NN.png``). matplotlib, headless (Agg).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kinlearn.execute.executor import Plan
from kinlearn.execute.tasks import COMPONENTS
from kinlearn.geometry import metrics
from kinlearn.geometry.rotations import wrap_angle


def plot_run(folder: str | Path, plan: Plan, evaluation: dict | None) -> list[Path]:
    """``path.png`` (desired vs actual, like the paper's Fig. 6) and ``error.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    actual = None if evaluation is None else evaluation.get("actual")
    mask = np.asarray(plan.mask, dtype=bool)
    comps = [i for i in range(6) if mask[i]]
    x = plan.desired_times
    xlabel = "path time (s)" if plan.kind == "path" else "target"
    files = []
    fig, axes = plt.subplots(len(comps), 1, figsize=(8, 1.8 * len(comps) + 0.8), sharex=True)
    axes = np.atleast_1d(axes)

    def near_desired(values, i):
        # angles drawn next to the desired one (no jumps at ±π)
        if i < 3:
            return values[:, i]
        return plan.desired[:, i] + wrap_angle(values[:, i] - plan.desired[:, i])

    for ax, i in zip(axes, comps, strict=True):
        scale, unit = (1e3, "mm") if i < 3 else (np.degrees(1.0), "deg")
        ax.plot(x, plan.desired[:, i] * scale, "k-", lw=1.5, label="desired")
        ax.plot(x, near_desired(plan.predicted, i) * scale, "b--", lw=1, label="model (planned)")
        if actual is not None:
            ax.plot(x, near_desired(actual, i) * scale, "r-", lw=1, label="actual")
        ax.set_ylabel(f"{COMPONENTS[i]} ({unit})")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel(xlabel)
    fig.tight_layout()
    fig.savefig(folder / "path.png", dpi=110)
    plt.close(fig)
    files.append(folder / "path.png")
    if actual is not None:
        fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
        ok = np.all(np.isfinite(actual), axis=1)
        if mask[:3].any():
            ep = metrics.eps_p(plan.desired[ok][:, :3][:, mask[:3]], actual[ok][:, :3][:, mask[:3]])
            axes[0].plot(x[ok], ep * 1e3, "r.-")
        axes[0].set_ylabel("eps_P (mm)")
        if mask[3:].any():
            er = metrics.eps_rpy(
                plan.desired[ok][:, 3:][:, mask[3:]], actual[ok][:, 3:][:, mask[3:]]
            )
            axes[1].plot(x[ok], er, "r.-")
        axes[1].set_ylabel("eps_RPY")
        axes[1].set_xlabel(xlabel)
        fig.tight_layout()
        fig.savefig(folder / "error.png", dpi=110)
        plt.close(fig)
        files.append(folder / "error.png")
    # a 3-D view of the tip path
    if mask[:3].sum() >= 2:
        fig = plt.figure(figsize=(5, 5))
        ax = fig.add_subplot(projection="3d")
        ax.plot(*plan.desired[:, :3].T, "k-", label="desired")
        if actual is not None:
            ok = np.all(np.isfinite(actual), axis=1)
            ax.plot(*actual[ok][:, :3].T, "r-", label="actual")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(folder / "path3d.png", dpi=110)
        plt.close(fig)
        files.append(folder / "path3d.png")
    return files


def render_frames(folder: str | Path, robot, theta: np.ndarray, *, frames: int = 4) -> list[Path]:
    """A few MuJoCo frames of the executed motion (needs the backend's ``render_frame``)."""
    render = getattr(robot, "render_frame", None)
    if render is None or len(theta) == 0:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg

    folder = Path(folder)
    files = []
    for k, i in enumerate(np.linspace(0, len(theta) - 1, frames).round().astype(int)):
        image = render(theta[i], width=480, height=360)
        path = folder / f"frame_{k:02d}.png"
        mpimg.imsave(path, image)
        files.append(path)
    return files
