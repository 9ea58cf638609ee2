"""What a killed estimator service costs the feedback: the same run with and without a SIGKILL.

Usage: python bench/fault_recovery.py [--scenario push] [--estimator rcnn] [--model PATH]
       [--kill-at 3.42] [--clock lockstep|realtime] [--seed 0]

Runs the scenario four times with the estimator in its own zenoh process (as `teleop run`
does): undisturbed; with the service SIGKILLed just before the first observation at or after
`--kill-at` seconds of simulated time, restarted and replayed the episode so far
(docs/protocol.md, "What the teleop loop does"); the same kill with a warm standby service
taking over (`estimator.standby = true`), replayed as well; and the kill with the replay off
(`replay_budget_bytes = 0`: the new estimator resumes cold, from a reset). Prints per run the
simulated time the feedback came back, the force
NRMSE and PCC of the whole run, and the RMSE of the estimate against the true Fx, Fy, Fz
over the window after the resumption (both runs over the same window; the hand moves
differently while it feels nothing, so their inputs differ there), plus the replay's
figures. The last line is one JSON object with the same figures.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(__file__)]

from estimator.cli import positive_float  # noqa: E402
from estimator.observation import Observation  # noqa: E402
from teleop.estimator_link import REPLAY_BUDGET_BYTES  # noqa: E402
from teleop.report import build_report  # noqa: E402
from teleop.runner import RunLog, TeleopLoop  # noqa: E402
from teleop.scenario import load_scenario  # noqa: E402
from teleop.session import open_link  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class KillAt:
    """The spawned client, with its service SIGKILLed before the first observation at or
    after `t_s` (None: never); everything else passes through."""

    def __init__(self, client: Any, t_s: float | None) -> None:
        self.client, self.t_s = client, t_s

    def __getattr__(self, name: str) -> Any:
        return getattr(self.client, name)

    def publish(self, obs: Observation) -> None:
        if self.t_s is not None and obs.sim_time_s >= self.t_s - 1e-9:
            self.t_s = None
            os.kill(self.client.process.pid, signal.SIGKILL)
            self.client.process.wait(timeout=10)
        self.client.publish(obs)


def run(
    args: argparse.Namespace, kill_at: float | None, replay: bool = True, standby: bool = False
) -> tuple[RunLog, dict[str, Any], float]:
    overrides = [f'estimator.name="{args.estimator}"', f'clock.kind="{args.clock}"']
    overrides.append(f"estimator.standby={str(standby).lower()}")
    if args.model:
        overrides.append(f'estimator.model="{args.model}"')
    scn = load_scenario(ROOT / "scenarios" / f"{args.scenario}.toml", overrides)
    client, info = open_link(scn)
    budget = REPLAY_BUDGET_BYTES if replay else 0  # 0: no history, restarts resume cold
    loop = TeleopLoop(
        scn, KillAt(client, kill_at), seed=args.seed, progress=False, replay_budget_bytes=budget
    )
    t0 = time.perf_counter()
    try:
        log = loop.run()
    finally:
        loop.close()
    report = build_report(scn, log, estimator_info=info, clock=scn.clock.kind, seed=args.seed)
    return log, report, time.perf_counter() - t0


def rmse_after(log: RunLog, t_s: float) -> list[float]:
    """RMSE of the estimate against the truth, Fx Fy Fz [N], on observations from `t_s`."""
    m = (log.obs_t_s >= t_s) & np.all(np.isfinite(log.obs_wrench_est), axis=1)
    err = log.obs_wrench_est[m, :3] - log.obs_wrench_true[m, :3]
    return [float(v) for v in np.sqrt(np.mean(err**2, axis=0))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="push", help="scenario in scenarios/ (default push)")
    ap.add_argument("--estimator", default="rcnn", help="estimator name (default rcnn)")
    ap.add_argument(
        "--model",
        default=str(ROOT / "models" / "rcnn_compact_IIIA.json"),
        help="model file (default: the shipped RCNN); '' for estimators without one",
    )
    ap.add_argument(
        "--kill-at", type=positive_float, default=3.42, help="simulated time of the kill [s]"
    )
    ap.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if not (ROOT / "scenarios" / f"{args.scenario}.toml").is_file():
        ap.error(f"--scenario: no scenarios/{args.scenario}.toml")

    clean, r_clean, w_clean = run(args, None)
    killed, r_kill, w_kill = run(args, args.kill_at)
    warm, r_warm, w_warm = run(args, args.kill_at, standby=True)
    cold, r_cold, w_cold = run(args, args.kill_at, replay=False)
    fa = r_kill["faults"]
    if not fa["resume_times_s"]:
        print(f"the estimator did not come back: {fa['last_error']}", file=sys.stderr)
        return 1
    t_back = fa["resume_times_s"][0]
    rows = {
        "clean": (r_clean, rmse_after(clean, t_back), w_clean),
        "killed": (r_kill, rmse_after(killed, t_back), w_kill),
        "standby": (r_warm, rmse_after(warm, t_back), w_warm),
        "cold": (r_cold, rmse_after(cold, t_back), w_cold),
    }
    back = {k: (v[0]["faults"]["resume_times_s"] or [None])[0] for k, v in rows.items()}
    print(
        f"{args.scenario} / {args.estimator} / {args.clock}: SIGKILL at t = {args.kill_at} s, "
        f"feedback back at {t_back:.2f} s after replaying {fa['replayed_observations']} "
        f"observations ({fa['cold_restarts']} cold restarts)"
    )
    print(
        "clean: no fault; killed: SIGKILL, restart, replay; standby: the same, a warm standby "
        "service takes over; cold: the kill, no replay"
    )
    print(
        f"{'run':8s} {'back [s]':>8s} {'NRMSE':>7s} {'PCC':>7s}  RMSE after resumption Fx Fy "
        f"Fz [N]  {'min E [mJ]':>10s} passive  wall [s]"
    )
    for name, (rep, rmse, wall) in rows.items():
        tr, st = rep["transparency"], rep["stability"]
        t = back[name]
        print(
            f"{name:8s} {'-' if t is None else f'{t:.2f}':>8s} "
            f"{tr['force_nrmse']:7.3f} {tr['force_pcc']:7.3f}  "
            f"{rmse[0]:.3f} {rmse[1]:.3f} {rmse[2]:.3f}{'':18s} "
            f"{st['min_energy_J'] * 1e3:10.2f} {str(st['passive']):7s} {wall:8.1f}"
        )
    print(
        json.dumps(
            {
                "scenario": args.scenario,
                "estimator": args.estimator,
                "clock": args.clock,
                "kill_at_s": args.kill_at,
                "resume_s": t_back,
                "resume_s_by_run": back,
                "standby_takeovers": r_warm["faults"]["standby_takeovers"],
                "replayed_observations": fa["replayed_observations"],
                "cold_restarts": fa["cold_restarts"],
                "nrmse": {k: v[0]["transparency"]["force_nrmse"] for k, v in rows.items()},
                "pcc": {k: v[0]["transparency"]["force_pcc"] for k, v in rows.items()},
                "rmse_after_resume_N": {k: v[1] for k, v in rows.items()},
                "min_energy_J": {k: v[0]["stability"]["min_energy_J"] for k, v in rows.items()},
                "passive": {k: v[0]["stability"]["passive"] for k, v in rows.items()},
                "peak_tissue_force_N": {
                    k: v[0]["ground_truth"]["peak_force_N"] for k, v in rows.items()
                },
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
