"""Offscreen rendering of a MuJoCo scene to an RGB array (``MUJOCO_GL=egl`` headless)."""

from __future__ import annotations

import mujoco
import numpy as np

from kinlearn.errors import RuntimeFailure


def render_scene(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    *,
    lookat,
    distance: float,
    width: int = 640,
    height: int = 480,
    azimuth: float = 135.0,
    elevation: float = -20.0,
) -> np.ndarray:
    """Render ``data`` (kinematics already computed) from a free camera: ``(H, W, 3)`` uint8."""
    # the offscreen framebuffer is the model's (MJCF <visual><global offwidth>): grown to the
    # size asked for, never a silently smaller image
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(width))
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(height))
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = lookat
    camera.distance = distance
    camera.azimuth = azimuth
    camera.elevation = elevation
    try:
        renderer = mujoco.Renderer(model, int(height), int(width))
    except Exception as err:  # no GL context: name the usual fix
        raise RuntimeFailure(
            f"cannot create an offscreen OpenGL context ({err}); try MUJOCO_GL=egl"
        ) from None
    try:
        renderer.update_scene(data, camera=camera)
        return renderer.render().copy()
    finally:
        renderer.close()
