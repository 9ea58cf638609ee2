"""Benchmark of the simulated slave: physics step, rendering, real-time factor.

Usage: python bench/sim.py [--seconds S]
Prints a table; the last line is one JSON object with step_p50_ms, step_p99_ms, render_128_ms,
render_224_ms, render_480x640_ms and realtime_factor (physics + control + one camera at 50 fps).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(__file__)]

import numpy as np  # noqa: E402

from estimator.cli import positive_float  # noqa: E402
from robots.impedance_controller import CartesianImpedanceController, PoseReference  # noqa: E402
from robots.scene_config import CameraConfig, SceneConfig  # noqa: E402
from robots.simulation import SlaveSimulation  # noqa: E402

DOWN = np.diag([1.0, -1.0, -1.0])


def _pct(x: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(x) * 1e3, q))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--seconds", type=positive_float, default=4.0, help="simulated seconds per measurement"
    )
    args = ap.parse_args()
    try:
        import torch  # noqa: F401  (one core, like the loop's)

        torch.set_num_threads(1)
    except ImportError:
        pass
    cams = [
        CameraConfig(name="c128", width=128, height=128),
        CameraConfig(name="c224", width=224, height=224),
        CameraConfig(name="c480", width=640, height=480),
        CameraConfig(name="cam0"),
    ]
    sim = SlaveSimulation(SceneConfig(cameras=cams))
    ctl = CartesianImpedanceController(sim.slave_model)
    n = int(args.seconds / sim.config.timestep_s)
    surf = sim.config.tissue.pos_m

    def target(k: int) -> np.ndarray:  # press and release the tissue, 1 Hz, up to 8 mm deep
        depth = 0.004 - 0.012 * 0.5 * (1 - np.cos(2 * np.pi * k * sim.config.timestep_s))
        return np.array([surf[0], surf[1], surf[2] + depth])

    steps: list[float] = []
    ctrl: list[float] = []
    for k in range(n):
        t0 = time.perf_counter()
        tau = ctl.torque(sim.q(), sim.dq(), PoseReference.still(target(k), DOWN))
        t1 = time.perf_counter()
        sim.step(tau)
        t2 = time.perf_counter()
        ctrl.append(t1 - t0)
        steps.append(t2 - t1)
    render: dict[str, list[float]] = {c.name: [] for c in cams}
    for _ in range(30):
        for c in cams:
            t0 = time.perf_counter()
            sim.render(c.name)
            render[c.name].append(time.perf_counter() - t0)
    # Real-time factor: physics + control + state read + one 240x320 camera at 50 fps.
    sim.reset()
    every = int(round(1.0 / (cams[-1].fps * sim.config.timestep_s)))
    t0 = time.perf_counter()
    for k in range(n):
        tau = ctl.torque(sim.q(), sim.dq(), PoseReference.still(target(k), DOWN))
        sim.step(tau)
        sim.state()
        if k % every == 0:
            sim.render("cam0")
    wall = time.perf_counter() - t0
    sim.close()
    rtf = n * sim.config.timestep_s / wall
    res = {
        "step_p50_ms": round(_pct(steps, 50), 4),
        "step_p99_ms": round(_pct(steps, 99), 4),
        "control_p50_ms": round(_pct(ctrl, 50), 4),
        "render_128_ms": round(_pct(render["c128"], 50), 3),
        "render_224_ms": round(_pct(render["c224"], 50), 3),
        "render_480x640_ms": round(_pct(render["c480"], 50), 3),
        "render_240x320_ms": round(_pct(render["cam0"], 50), 3),
        "realtime_factor": round(rtf, 3),
        "tissue_vertices": sim.config.tissue.resolution**2,
        "mujoco_gl": os.environ.get("MUJOCO_GL", ""),
    }
    print(f"{'measure':<34}{'value':>12}")
    print("-" * 46)
    for k, v in res.items():
        print(f"{k:<34}{v!s:>12}")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
