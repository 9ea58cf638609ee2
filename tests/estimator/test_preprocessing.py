"""Tests of the paper's video preprocessing: mean removal, ROI, space-time frames, resizing."""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from estimator.preprocessing import (
    PreprocessConfig,
    RealtimePreprocessor,
    Roi,
    RoiConfig,
    RoiTracker,
    RunningMeanRemover,
    SpaceTimeBuffer,
    aspect_crop,
    fit_resize,
    mean_frame,
    preprocess_offline,
    remove_mean,
    roi_size,
    spacetime_indices_causal,
    spacetime_offline,
)

H, W = 96, 128  # small frames keep the tests fast


def textured_background(h: int = H, w: int = W, seed: int = 0) -> npt.NDArray[np.uint8]:
    """Smooth random texture, gray levels 80..200, like tissue."""
    rng = np.random.default_rng(seed)
    coarse = (rng.random((h // 8, w // 8)) * 120 + 80).astype(np.uint8)
    return np.asarray(cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR), np.uint8)


def bar_scene(
    n: int, h: int = H, w: int = W, noise: int = 2, seed: int = 0
) -> tuple[npt.NDArray[np.uint8], list[tuple[int, int]]]:
    """RGB frames of a dark vertical bar (the tool) from the top edge moving right.

    Returns the frames (n, h, w, 3) and the tip (row, col) of each frame.
    """
    rng = np.random.default_rng(seed)
    bg = textured_background(h, w, seed)
    tip_row = int(0.6 * h)
    frames, tips = [], []
    for t in range(n):
        col = int(0.2 * w + 0.6 * w * t / max(1, n - 1))
        f = bg.astype(np.int16)
        f[:tip_row, col - 4 : col + 4] = 20
        f = f + rng.integers(-noise, noise + 1, f.shape)
        gray = np.clip(f, 0, 255).astype(np.uint8)
        frames.append(np.repeat(gray[:, :, None], 3, axis=2))
        tips.append((tip_row, col))
    return np.stack(frames), tips


def static_scene(n: int, noise: int = 0, seed: int = 0) -> npt.NDArray[np.uint8]:
    rng = np.random.default_rng(seed)
    bg = textured_background(seed=seed).astype(np.int16)
    frames = [np.clip(bg + rng.integers(-noise, noise + 1, bg.shape), 0, 255) for _ in range(n)]
    return np.repeat(np.stack(frames).astype(np.uint8)[..., None], 3, axis=3)


def gray_of(rgb: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    return np.asarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), np.uint8)


# -- mean removal ---------------------------------------------------------------------------


def test_offline_mean_removal_of_static_scene_is_zero() -> None:
    """Identical frames minus their mean are exactly zero, float32, same shape."""
    frames = static_scene(10)
    out = remove_mean(frames)
    assert out.dtype == np.float32 and out.shape == frames.shape
    assert np.abs(out).max() == 0.0


def test_realtime_mean_removal_of_static_scene_is_zero() -> None:
    """With past-only running mean, a static scene gives zero from the first frame on."""
    remover = RunningMeanRemover()
    for f in static_scene(10):
        assert np.abs(remover.apply(f)).max() == 0.0


def test_mean_removal_of_noisy_static_scene_is_only_noise() -> None:
    """Sensor noise of +/-3 levels stays within +/-6 levels after removal, both modes."""
    frames = static_scene(30, noise=3)
    assert np.abs(remove_mean(frames)).max() <= 6.0 / 255.0 + 1e-6
    remover = RunningMeanRemover()
    worst = max(float(np.abs(remover.apply(f)).max()) for f in frames)
    assert worst <= 6.0 / 255.0 + 1e-6


def test_mean_removal_keeps_negative_values_and_scale() -> None:
    """A frame darker than the mean gives negative values, pixel_scale * (frame - mean)."""
    frames = np.stack([np.full((4, 4), 100, np.uint8), np.full((4, 4), 200, np.uint8)])
    out = remove_mean(frames, pixel_scale=0.5)
    np.testing.assert_allclose(out[0], -25.0)
    np.testing.assert_allclose(out[1], 25.0)
    np.testing.assert_allclose(mean_frame(frames), 150.0)


def test_running_mean_uses_only_past_frames() -> None:
    """Output t equals scale * (frame_t - mean(frames_0..t-1)); future frames change nothing."""
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (12, 8, 10), dtype=np.uint8)
    remover = RunningMeanRemover()
    outs = [remover.apply(f) for f in frames]
    for t in range(1, len(frames)):
        expected = (frames[t] - frames[:t].astype(np.float64).mean(axis=0)) / 255.0
        np.testing.assert_allclose(outs[t], expected, atol=1e-5)
    np.testing.assert_array_equal(outs[0], 0.0)
    other = frames.copy()
    other[6:] = 255 - other[6:]
    remover.reset()
    outs_other = [remover.apply(f) for f in other]
    for t in range(6):
        np.testing.assert_array_equal(outs_other[t], outs[t])
    assert not np.array_equal(outs_other[6], outs[6])


def test_running_mean_horizon_forgets_old_background() -> None:
    """With a horizon of n frames, a changed background fades from the output."""
    remover = RunningMeanRemover(horizon_frames=10)
    for _ in range(50):
        remover.apply(np.zeros((4, 4), np.uint8))
    for _ in range(100):
        out = remover.apply(np.full((4, 4), 100, np.uint8))
    assert np.abs(out).max() < 0.01


# -- region of interest ---------------------------------------------------------------------


def test_roi_size_scales_the_paper_window() -> None:
    """480x640 frames give the paper's 200x300 window; others scale in proportion."""
    frac = RoiConfig().fraction_hw
    assert roi_size((480, 640), frac) == (200, 300)
    assert roi_size((240, 320), frac) == (100, 150)


def run_tracker(frames: npt.NDArray[np.uint8], tracker: RoiTracker) -> list[Roi]:
    remover = RunningMeanRemover()
    rois = []
    for f in frames:
        g = gray_of(f)
        rois.append(tracker.update(g, remover.apply(g)))
    return rois


def test_causal_roi_follows_moving_tool() -> None:
    """After settling, the window centre stays within 15 % of the frame of the bar's tip."""
    frames, tips = bar_scene(60)
    rois = run_tracker(frames, RoiTracker())
    for t in range(10, 60):
        cy, cx = rois[t].center_yx
        ty, tx = tips[t]
        assert abs(cx - tx) < 0.15 * W, (t, cx, tx)
        assert abs(cy - ty) < 0.15 * H, (t, cy, ty)
    assert rois[-1].x0 > rois[10].x0  # it moved with the tool
    for r in rois:
        assert 0 <= r.y0 and r.y0 + r.height <= H and 0 <= r.x0 and r.x0 + r.width <= W


def test_offline_roi_follows_moving_tool() -> None:
    """The offline (zero-lag) track is within 10 % of the frame of the tip after the start."""
    frames, tips = bar_scene(60)
    grays = [gray_of(f) for f in frames]
    mean = mean_frame(grays)
    mn = [(g - mean) / np.float32(255.0) for g in grays]
    rois = RoiTracker().track_offline(grays, mn)
    assert len(rois) == 60
    for t in range(15, 45):
        cy, cx = rois[t].center_yx
        assert abs(cx - tips[t][1]) < 0.10 * W and abs(cy - tips[t][0]) < 0.15 * H, t


def test_roi_is_still_when_nothing_moves() -> None:
    """On a static (noisy) scene the window never moves, offline or causal."""
    frames = static_scene(40, noise=3)
    rois = run_tracker(frames, RoiTracker())
    assert len(set(rois)) == 1
    grays = [gray_of(f) for f in frames]
    mean = mean_frame(grays)
    off = RoiTracker().track_offline(grays, [(g - mean) / np.float32(255) for g in grays])
    assert len(set(off)) == 1


def test_roi_holds_when_tool_stops() -> None:
    """Once the tool stops, the window stops within a few frames and then stays put."""
    frames, _ = bar_scene(30)
    held = np.concatenate([frames, np.repeat(frames[-1:], 30, axis=0)])
    rois = run_tracker(held, RoiTracker())
    assert len(set(rois[40:])) == 1


def test_roi_hysteresis_ignores_small_tool_jitter() -> None:
    """A tool jittering by +/-2 px (inside the dead band) never moves the window once found."""
    bg = textured_background()
    frames = []
    for t in range(40):
        f = bg.copy()
        col = 64 + (2 if t % 2 else -2)
        f[:57, col - 4 : col + 4] = 20
        frames.append(np.repeat(f[:, :, None], 3, axis=2))
    rois = run_tracker(np.stack(frames), RoiTracker())
    assert abs(rois[2].center_yx[1] - 64) < 0.1 * W  # found the tool
    assert len(set(rois[2:])) == 1


def test_roi_finds_a_slowly_pressing_tool_by_its_motion_over_several_frames() -> None:
    """A bar entering from the top at 0.15 px per frame (a press seen from afar).

    Frame-to-frame differences stay under the motion threshold; against the frame
    `motion_lag_frames` earlier they do not, so the default lag finds the tip and the
    one-frame variant (the old behaviour) finds it far less often. Copy width and thresholds
    are set explicitly (80 px, 6 and 20 gray levels): the lag is what is tested, at a threshold
    the per-frame motion stays under.
    """
    bg = textured_background()
    frames, tips = [], []
    for t in range(80):
        tip = 40.0 + 0.15 * t
        f = bg.astype(np.float32)
        rows = np.arange(H, dtype=np.float32)[:, None]
        cover = np.clip(tip - rows, 0.0, 1.0)  # anti-aliased tip: sub-pixel motion
        f[:, 60:68] = f[:, 60:68] * (1.0 - cover) + 20.0 * cover
        frames.append(np.repeat(np.clip(f, 0, 255).astype(np.uint8)[:, :, None], 3, axis=2))
        tips.append((tip, 64.0))

    def hits(lag: int) -> int:
        cfg = RoiConfig(
            motion_lag_frames=lag, analysis_width_px=80, diff_threshold=6.0, mean_threshold=20.0
        )
        tracker = RoiTracker(cfg)
        remover = RunningMeanRemover()
        n = 0
        for f, (ty, tx) in zip(frames, tips, strict=True):
            g = gray_of(f)
            target = tracker.measure(g, remover.apply(g))
            n += target is not None and abs(target[0] - ty) < 6 and abs(target[1] - tx) < 6
        return int(n)

    assert RoiConfig().motion_lag_frames == 10
    lagged, one = hits(10), hits(1)
    assert lagged >= 50, lagged  # of 80 (at first too little differs from the running mean)
    assert one <= 5, (one, lagged)


# -- space-time frames ----------------------------------------------------------------------


def index_frames(n: int) -> npt.NDArray[np.float32]:
    """Frames whose every pixel holds their own index."""
    return np.broadcast_to(np.arange(n, dtype=np.float32)[:, None, None], (n, 4, 5)).copy()


def test_offline_spacetime_frame_is_t_minus_k_t_t_plus_k_clamped() -> None:
    """Offline channels hold frames (t-k, t, t+k), clamped to the sequence."""
    n, k = 40, 15
    st = spacetime_offline(index_frames(n), k)
    assert st.shape == (n, 3, 4, 5)
    for t in range(n):
        assert tuple(st[t, :, 0, 0]) == (max(0, t - k), t, min(n - 1, t + k))


def test_causal_spacetime_buffer_never_reads_the_future() -> None:
    """After pushing frame t, the channels are (t-2k, t-k, t) clamped at 0, never > t."""
    n, k = 70, 15
    buf = SpaceTimeBuffer(k)
    for t, frame in enumerate(index_frames(n)):
        buf.push(frame)
        st = buf.stack()
        assert st.shape == (3, 4, 5)
        assert tuple(st[:, 0, 0]) == spacetime_indices_causal(t, k)
        assert st.max() <= t


def test_realtime_pipeline_is_causal() -> None:
    """Outputs up to t do not change when the frames after t are replaced."""
    frames, _ = bar_scene(40)
    other = frames.copy()
    other[20:] = 255 - other[20:]
    cfg = PreprocessConfig(k=5, out_size=32)
    a, b = RealtimePreprocessor(cfg), RealtimePreprocessor(cfg)
    for t in range(40):
        ya, yb = a.process(frames[t]), b.process(other[t])
        if t < 20:
            np.testing.assert_array_equal(ya, yb)
    assert not np.array_equal(ya, yb)


def test_realtime_channels_hold_frames_k_apart() -> None:
    """On a whole-frame window, channel c of the output at t is frame t-(2-c)k minus the mean."""
    k, n = 3, 12
    values = np.arange(n, dtype=np.float64) * 10 + 20
    frames = np.broadcast_to(values[:, None, None, None], (n, 16, 16, 3)).astype(np.uint8)
    cfg = PreprocessConfig(k=k, out_size=16, roi=RoiConfig(fraction_hw=(1.0, 1.0)))
    pre = RealtimePreprocessor(cfg)
    for t in range(n):
        out = pre.process(frames[t])
        past_mean = values[:t].mean() if t else values[0]
        for c, j in enumerate(spacetime_indices_causal(t, k)):
            np.testing.assert_allclose(out[c], (values[j] - past_mean) / 255.0, atol=1e-5)


def test_pipeline_shapes_and_dtypes() -> None:
    """Real-time gives float32 (3, S, S) per frame; offline float32 (N, 3, S, S); both finite."""
    frames, _ = bar_scene(20)
    cfg = PreprocessConfig(k=4, out_size=48)
    pre = RealtimePreprocessor(cfg)
    for f in frames:
        y = pre.process(f)
        assert y.shape == (3, 48, 48) and y.dtype == np.float32
    off = preprocess_offline(frames, cfg)
    assert off.shape == (20, 3, 48, 48) and off.dtype == np.float32
    assert np.all(np.isfinite(off)) and np.abs(off).max() <= 1.0


def test_pipeline_refuses_bad_frames() -> None:
    """Non-uint8 or non-RGB input and a size change mid-episode raise ValueError."""
    pre = RealtimePreprocessor(PreprocessConfig(k=2, out_size=16))
    with pytest.raises(ValueError):
        pre.process(np.zeros((32, 32, 3), np.float32))  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        pre.process(np.zeros((32, 32), np.uint8))
    pre.process(np.zeros((32, 32, 3), np.uint8))
    with pytest.raises(ValueError):
        pre.process(np.zeros((40, 32, 3), np.uint8))


def test_offline_and_realtime_agree_on_a_static_scene() -> None:
    """A static scene gives all-zero space-time frames in both modes."""
    frames = static_scene(12)
    cfg = PreprocessConfig(k=3, out_size=24)
    assert np.abs(preprocess_offline(frames, cfg)).max() == 0.0
    pre = RealtimePreprocessor(cfg)
    assert max(float(np.abs(pre.process(f)).max()) for f in frames) == 0.0


def test_config_round_trips_through_dict_and_refuses_unknown_keys() -> None:
    """to_dict/from_dict rebuild the same config; an unknown key is an error naming it."""
    cfg = PreprocessConfig(k=7, out_size=112, roi=RoiConfig(fraction_hw=(0.5, 0.5)))
    assert PreprocessConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="roi.bogus"):
        PreprocessConfig.from_dict({"roi": {"bogus": 1}})
    with pytest.raises(ValueError):
        PreprocessConfig(k=0)
    with pytest.raises(ValueError):
        RoiConfig(enter_deadband=0.01, exit_deadband=0.1)


# -- resizing -------------------------------------------------------------------------------


def test_aspect_crop_centres_the_paper_roi() -> None:
    """A 200x300 window cropped to a square keeps its central 200x200."""
    assert aspect_crop(200, 300, (224, 224)) == (0, 50, 200, 200)
    assert aspect_crop(300, 200, (224, 224)) == (50, 0, 200, 200)


def test_resize_keeps_a_circle_round() -> None:
    """A circle in a 200x300 image is still a circle (equal extents) after fit_resize to 112."""
    img = np.zeros((200, 300), np.float32)
    cv2.circle(img, (150, 100), 60, 1.0, -1)
    out = fit_resize(img, 112)
    assert out.shape == (112, 112) and out.dtype == np.float32
    rows = np.flatnonzero(out.max(axis=1) > 0.5)
    cols = np.flatnonzero(out.max(axis=0) > 0.5)
    height, width = rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1
    assert abs(height - width) <= 1
    assert abs(height - 120 * 112 / 200) <= 2  # scaled by 112/200, not stretched


def test_resize_writes_into_out() -> None:
    """With `out`, the result is written in place (no hidden reallocation)."""
    out = np.zeros((2, 16, 16), np.float32)
    fit_resize(np.ones((40, 60), np.float32), 16, out=out[1])
    assert out[1].min() == 1.0 and out[0].max() == 0.0
    with pytest.raises(ValueError):
        fit_resize(np.ones((40, 60), np.float32), 16, out=np.zeros((8, 8), np.float32))
