"""Benchmark of the simulated slave: the tissue against contact mechanics, the physics step in
contact, rendering and the real-time factor.

Usage: python bench/sim.py [--seconds S] [--quick]

Prints two tables (accuracy, cost); the last line is one JSON object with
indentation_ratio_min / indentation_ratio_max (simulated / reference force, over the sphere
and flat-punch combinations below), landing_variation, friction_ratio (sliding |F_t|/F_n over
mu), step_p50_ms and step_p99_ms (physics step while the tool is in the tissue), control_p50_ms,
render_*_ms and realtime_factor (physics + control + one 240x320 camera at 50 fps).

References (robots.contact_mechanics, docs/physics.md): a rigid sphere (R = 2-10 mm) against
Dimitriadis et al. (2002), the bonded-layer Hertz series; the instrument's flat jaws' face
pressed at 2 mm/s against Sneddon's punch times Hayes et al.'s (1972) bonded-layer factor.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(__file__)]

import numpy as np  # noqa: E402

from robots import contact_mechanics as cm  # noqa: E402
from robots import tissue_validation as tv  # noqa: E402
from robots.impedance_controller import CartesianImpedanceController, PoseReference  # noqa: E402
from robots.layer_contact import LayerMaterial, paraboloid_force_N  # noqa: E402
from robots.probe import DOWN  # noqa: E402
from robots.scene_config import CameraConfig, SceneConfig, TissueConfig  # noqa: E402
from robots.simulation import SlaveSimulation  # noqa: E402

MODULI_PA = (2.0e3, 3.0e4, 1.0e5)
POISSON = (0.3, 0.45, 0.49)
THICKNESS_M = (0.01, 0.02, 0.04)
SPHERE_R_M = (0.002, 0.005, 0.01)
DEPTHS_M = tv.PROBE_DEPTHS_M
PUNCH_MATERIALS = ((2.0e3, 0.3, 0.01), (3.0e4, 0.49, 0.02), (1.0e5, 0.45, 0.04))


def _positive(text: str) -> float:
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def _pct(x: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(x) * 1e3, q))


def sphere_ratios(quick: bool) -> list[float]:
    """Boundary-element sphere over Dimitriadis et al., every (E, nu, h, R, d <= 0.4 h)."""
    out = []
    materials = [(e, n, h) for e in MODULI_PA for n in POISSON for h in THICKNESS_M]
    for e, nu, h in materials[::4] if quick else materials:
        for r in SPHERE_R_M:
            for d in DEPTHS_M:
                if d <= 0.4 * h:
                    f = paraboloid_force_N(LayerMaterial(e, nu, h), r, d)
                    out.append(f / cm.dimitriadis_sphere_force_N(e, nu, h, r, d))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=_positive, default=4.0, help="simulated seconds of cost")
    ap.add_argument("--quick", action="store_true", help="a quarter of the sphere materials")
    args = ap.parse_args()
    try:
        import torch  # noqa: F401  (one core, like the loop's)

        torch.set_num_threads(1)
    except ImportError:
        pass

    t0 = time.perf_counter()
    spheres = sphere_ratios(args.quick)
    punches = [
        row.ratio
        for e, nu, h in PUNCH_MATERIALS
        for row in tv.press_ramp(TissueConfig(youngs_modulus_Pa=e, poisson_ratio=nu, thickness_m=h))
    ]
    landing = tv.landing_variation()
    mu = TissueConfig().friction
    slide = tv.slide_ratio(TissueConfig())
    friction = float(np.mean(slide[len(slide) // 2 :]) / mu)
    accuracy_s = time.perf_counter() - t0
    print(f"{'accuracy (simulated / reference)':<40}{'min':>8}{'max':>8}{'cases':>7}")
    print("-" * 63)
    print(
        f"{'sphere vs Dimitriadis 2002':<40}{min(spheres):>8.3f}{max(spheres):>8.3f}"
        f"{len(spheres):>7}"
    )
    print(
        f"{'jaws face vs Sneddon x Hayes 1972':<40}{min(punches):>8.3f}{max(punches):>8.3f}"
        f"{len(punches):>7}"
    )
    print(f"{'landing variation (F/d at 4 mm)':<40}{landing:>16.4f}")
    print(f"{'friction |Ft|/Fn / mu while sliding':<40}{friction:>16.4f}")
    print()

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
        t1 = time.perf_counter()
        tau = ctl.torque(sim.q(), sim.dq(), PoseReference.still(target(k), DOWN))
        t2 = time.perf_counter()
        sim.step(tau)
        t3 = time.perf_counter()
        ctrl.append(t2 - t1)
        if sim.tissue.state.in_contact:
            steps.append(t3 - t2)
    render: dict[str, list[float]] = {c.name: [] for c in cams}
    for _ in range(30):
        for c in cams:
            t1 = time.perf_counter()
            sim.render(c.name)
            render[c.name].append(time.perf_counter() - t1)
    # Real-time factor: physics + control + state read + one 240x320 camera at 50 fps.
    sim.reset()
    every = int(round(1.0 / (cams[-1].fps * sim.config.timestep_s)))
    t1 = time.perf_counter()
    for k in range(n):
        tau = ctl.torque(sim.q(), sim.dq(), PoseReference.still(target(k), DOWN))
        sim.step(tau)
        sim.state()
        if k % every == 0:
            sim.render("cam0")
    wall = time.perf_counter() - t1
    sim.close()
    res = {
        "indentation_ratio_min": round(min(spheres + punches), 4),
        "indentation_ratio_max": round(max(spheres + punches), 4),
        "sphere_ratio_min": round(min(spheres), 4),
        "sphere_ratio_max": round(max(spheres), 4),
        "punch_ratio_min": round(min(punches), 4),
        "punch_ratio_max": round(max(punches), 4),
        "landing_variation": round(landing, 5),
        "friction_ratio": round(friction, 4),
        "step_p50_ms": round(_pct(steps, 50), 4),
        "step_p99_ms": round(_pct(steps, 99), 4),
        "steps_in_contact": len(steps),
        "control_p50_ms": round(_pct(ctrl, 50), 4),
        "render_128_ms": round(_pct(render["c128"], 50), 3),
        "render_224_ms": round(_pct(render["c224"], 50), 3),
        "render_480x640_ms": round(_pct(render["c480"], 50), 3),
        "render_240x320_ms": round(_pct(render["cam0"], 50), 3),
        "realtime_factor": round(n * sim.config.timestep_s / wall, 3),
        "tissue_cells": sim.tissue.n_cells,
        "tissue_mesh_vertices": len(sim.scene.mesh_xy),
        "accuracy_s": round(accuracy_s, 1),
        "mujoco_gl": os.environ.get("MUJOCO_GL", ""),
    }
    print(f"{'cost':<34}{'value':>12}")
    print("-" * 46)
    for k in ("step_p50_ms", "step_p99_ms", "steps_in_contact", "control_p50_ms"):
        print(f"{k:<34}{res[k]!s:>12}")
    for k in ("render_128_ms", "render_224_ms", "render_480x640_ms", "render_240x320_ms"):
        print(f"{k:<34}{res[k]!s:>12}")
    for k in ("realtime_factor", "tissue_cells", "tissue_mesh_vertices", "mujoco_gl"):
        print(f"{k:<34}{res[k]!s:>12}")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
