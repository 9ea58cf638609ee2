"""The region of interest on real recordings: MuJoCo renders of the pushing task, four views.

The CNN can only see a tool-tissue contact that lies inside its input square. This records one
pushing episode of the default recipe from all four cameras and follows the projected tool tip
(`robots.scene_builder.project_point`) through the causal preprocessing.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from estimator.data.episode_file import read_episode
from estimator.preprocessing.pipeline import PreprocessConfig, RealtimePreprocessor, _input_box
from estimator.preprocessing.roi import RoiConfig
from robots.scene_builder import project_point
from robots.scene_config import CameraConfig
from teleop.recording import RecordRequest, record_dataset

REPO = Path(__file__).resolve().parents[2]
#: The first defaults, tuned on synthetic bars: the mask stayed empty on rendered episodes.
OLD_ROI = RoiConfig(analysis_width_px=80, mean_threshold=20.0, diff_threshold=6.0)


@pytest.fixture(scope="module")
def push_episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rec")
    req = RecordRequest(
        [REPO / "scenarios" / "record_push.toml"], out, episodes=1, all_views=True, progress=False
    )
    record_dataset(req)
    (path,) = sorted(out.glob("*.h5"))
    return path


def tip_inside_share(path: Path, roi: RoiConfig, camera: int) -> float:
    """Share of contact samples (|Fz| > 0.2 N) whose tip lies in the middle 70 % of the square."""
    ep = read_episode(path)
    cam_cfg = tomllib.loads(ep.meta.scenario_toml)["cameras"][camera]
    cam = CameraConfig(**cam_cfg)
    cfg = PreprocessConfig(k=15, out_size=112, roi=roi)
    pre = RealtimePreprocessor(cfg)
    inside, n = 0, 0
    with ep.open_frames(camera) as frames:
        for t in range(ep.n_samples):
            pre.process(np.asarray(frames[t]))
            if abs(ep.wrench[t, 2]) <= 0.2:
                continue
            assert pre.roi is not None
            box = _input_box(pre.roi, cfg.out_size)
            r, c = project_point(cam, ep.x_tool[t, :3])
            v, u = (r - box.y0) / box.height, (c - box.x0) / box.width
            inside += 0.15 < v < 0.85 and 0.15 < u < 0.85
            n += 1
    assert n > 50, "the episode should press the tissue for more than a second"
    return inside / n


@pytest.fixture(scope="module")
def shares(push_episode: Path) -> dict[str, list[float]]:
    """Per view, the share of contact samples with the tip in view: defaults and old ones."""
    return {
        name: [tip_inside_share(push_episode, roi, v) for v in range(4)]
        for name, roi in (("default", RoiConfig()), ("old", OLD_ROI))
    }


def test_the_window_holds_the_tool_tip_while_it_presses_in_every_view(
    shares: dict[str, list[float]],
) -> None:
    assert min(shares["default"]) >= 0.6, shares
    assert float(np.mean(shares["default"])) >= 0.8, shares


def test_the_first_thresholds_lose_the_tip_on_renders(shares: dict[str, list[float]]) -> None:
    """Why the defaults changed: the old ones keep the contact in view far less often."""
    assert np.mean(shares["default"]) - np.mean(shares["old"]) >= 0.2, shares
