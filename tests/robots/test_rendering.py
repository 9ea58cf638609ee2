"""Headless camera frames: shapes, dtype, 480x640, and pixels that change where tissue moves."""

from __future__ import annotations

import numpy as np

from robots.scene_config import CameraConfig, SceneConfig
from robots.simulation import SlaveSimulation

from .conftest import Driver


def _project(cam: CameraConfig, point: np.ndarray) -> tuple[int, int]:
    """Pixel (row, col) of a world point for a camera looking at cam.look_at_m."""
    from robots.scene_builder import camera_xyaxes

    ax = camera_xyaxes(cam)
    x, y = ax[:3], ax[3:]
    z = np.cross(x, y)
    rel = point - np.asarray(cam.pos_m)
    pc = np.array([rel @ x, rel @ y, rel @ z])
    f = 0.5 * cam.height / np.tan(np.deg2rad(cam.fovy_deg) / 2)
    col = cam.width / 2 + f * pc[0] / -pc[2]
    row = cam.height / 2 - f * pc[1] / -pc[2]
    return int(row), int(col)


def test_frames_of_every_camera_including_480x640() -> None:
    """Every camera gives uint8 (H, W, 3), the paper's 480x640 included, and not blank."""
    cams = [
        CameraConfig(name="small", width=128, height=96),
        CameraConfig(name="paper", width=640, height=480, pos_m=(0.5, 0.3, 0.35)),
    ]
    with SlaveSimulation(SceneConfig(cameras=cams)) as sim:
        frames = sim.render()
    assert [f.shape for f in frames] == [(96, 128, 3), (480, 640, 3)]
    assert all(f.dtype == np.uint8 for f in frames)
    assert all(f.std() > 5 for f in frames)


def test_frame_changes_where_the_tissue_deforms() -> None:
    """Pressing the tissue changes the pixels around the contact, not the far corners."""
    cam = CameraConfig(
        name="top", width=160, height=120, pos_m=(0.62, 0.0, 0.3), look_at_m=(0.5, 0.0, 0.1)
    )
    sim = SlaveSimulation(SceneConfig(cameras=[cam]))
    drv = Driver(sim)
    drv.go(drv.at(0.002, drv.centre + [0.025, 0.0]), 0.4)  # tip just above, off-centre
    before = sim.render()[0].astype(int)
    drv.press_to_depth(0.010, settle_s=0.3)
    drv.go(drv.at(-0.012, drv.centre + [0.025, 0.0]), 0.3)  # slide there: tissue stays dented
    # Move the tool away from where we look so only the tissue shape can differ.
    after = sim.render()[0].astype(int)
    sim.close()
    diff = np.abs(after - before).sum(axis=2)
    r, c = _project(cam, np.array([0.525, 0.0, 0.1]))
    near = diff[max(r - 20, 0) : r + 20, max(c - 20, 0) : c + 20]
    corner = diff[:15, :15]
    assert near.mean() > 5.0 * (corner.mean() + 0.1)
    assert corner.max() == 0
    assert sim.cameras is None  # closed cleanly
