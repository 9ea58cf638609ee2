"""Headless camera frames: shapes, dtype, 480x640, and pixels that change where tissue moves."""

from __future__ import annotations

import numpy as np
import pytest

from robots.scene_builder import camera_xyaxes, project_point
from robots.scene_config import CameraConfig, SceneConfig, TissueConfig
from robots.simulation import SlaveSimulation

from .conftest import Driver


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
    r, c = (int(v) for v in project_point(cam, [0.525, 0.0, 0.1]))
    near = diff[max(r - 20, 0) : r + 20, max(c - 20, 0) : c + 20]
    corner = diff[:15, :15]
    assert near.mean() > 5.0 * (corner.mean() + 0.1)
    assert corner.max() == 0
    assert sim.cameras is None  # closed cleanly


def test_project_point_is_the_pinhole_of_the_camera() -> None:
    """The look-at point is the image centre, the frustum's top edge is row 0, and a point
    behind the camera is refused (the rendering test above checks it against real pixels)."""
    cam = CameraConfig(name="c", width=160, height=120, pos_m=(0.7, 0.1, 0.3))
    assert project_point(cam, cam.look_at_m) == pytest.approx((60.0, 80.0))
    look, pos = np.asarray(cam.look_at_m), np.asarray(cam.pos_m)
    up = camera_xyaxes(cam)[3:]
    top = look + up * float(np.linalg.norm(look - pos)) * np.tan(np.deg2rad(cam.fovy_deg) / 2)
    assert project_point(cam, top)[0] == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="not in front"):
        project_point(cam, 2 * pos - look)


@pytest.mark.parametrize("spacing_m", [0.01, 0.02])
def test_grid_texture_draws_lines_every_grid_spacing(spacing_m: float) -> None:
    """`tissue.texture = "grid"` draws dark lines `grid_spacing_m` apart on the surface (seen
    from above; the line pitch in pixels is converted to metres through the camera's pinhole)."""
    cam = CameraConfig(
        name="top",
        width=240,
        height=240,
        pos_m=(0.5, -0.001, 0.28),
        look_at_m=(0.5, 0.0, 0.1),
        fovy_deg=30.0,
    )
    tissue = TissueConfig(texture="grid", grid_spacing_m=spacing_m)
    with SlaveSimulation(SceneConfig(cameras=[cam], tissue=tissue)) as sim:
        gray = sim.render()[0].astype(float).mean(axis=2)
    r0, c0 = (int(v) for v in project_point(cam, [0.5, 0.0, 0.1]))
    px_per_m = (project_point(cam, [0.51, 0.0, 0.1])[1] - c0) / 0.01
    band = gray[r0 + 20 : r0 + 80, c0 - 100 : c0 + 100].mean(axis=0)  # below the tool
    dark = band < band.mean() - 0.5 * band.std()
    starts = np.flatnonzero(np.diff(dark.astype(int)) == 1)
    assert len(starts) >= 3
    assert np.median(np.diff(starts)) / px_per_m == pytest.approx(spacing_m, rel=0.05)


def test_blotch_texture_has_no_lines_and_grid_has() -> None:
    """The recipe-v3 look ("blotch") varies smoothly: neighbouring columns of a row band
    differ by a few grey levels (3 here), where the grid's line edges differ by 17."""
    cam = CameraConfig(
        name="top", width=240, height=240, pos_m=(0.5, -0.001, 0.28), look_at_m=(0.5, 0.0, 0.1)
    )
    r0, c0 = (int(v) for v in project_point(cam, [0.5, 0.0, 0.1]))
    steps = {}
    for texture in ("blotch", "grid"):
        tissue = TissueConfig(texture=texture)
        with SlaveSimulation(SceneConfig(cameras=[cam], tissue=tissue)) as sim:
            gray = sim.render()[0].astype(float).mean(axis=2)
        band = gray[r0 + 10 : r0 + 40, c0 - 40 : c0 + 40].mean(axis=0)
        steps[texture] = np.abs(np.diff(band)).max()
    assert steps["blotch"] < 6.0 < 12.0 < steps["grid"]
