"""Headless multi-camera rendering (EGL by default, OSMesa as fallback)."""

from __future__ import annotations

import os

import mujoco
import numpy as np

from robots.scene_config import CameraConfig


class RenderingError(RuntimeError):
    """No headless OpenGL context could be created."""


class CameraRig:
    """Renders uint8 RGB frames from named cameras; close() releases the GL contexts.

    Args:
        model: Compiled scene with the cameras.
        cameras: Camera configurations (name, resolution).
    """

    def __init__(self, model: mujoco.MjModel, cameras: list[CameraConfig]) -> None:
        self.cameras = list(cameras)
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        try:
            for cam in self.cameras:
                key = (cam.height, cam.width)
                if key not in self._renderers:
                    self._renderers[key] = mujoco.Renderer(
                        model, height=cam.height, width=cam.width
                    )
        except Exception as e:  # the GL backends raise assorted types
            self.close()
            raise RenderingError(
                f"cannot create a headless renderer with MUJOCO_GL={os.environ.get('MUJOCO_GL')}"
                f" ({e}); install Mesa (libegl1, libgl1-mesa-dri) or try MUJOCO_GL=osmesa"
            ) from e

    def render(self, data: mujoco.MjData, name: str | None = None) -> list[np.ndarray]:
        """Frames (H, W, 3) uint8 of every camera, or only camera `name`."""
        frames = []
        for cam in self.cameras:
            if name is not None and cam.name != name:
                continue
            r = self._renderers[(cam.height, cam.width)]
            r.update_scene(data, camera=cam.name)
            frames.append(r.render().copy())
        if name is not None and not frames:
            raise KeyError(f"no camera named {name!r}")
        return frames

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    def __enter__(self) -> CameraRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
