"""report.json and the plots of one run (keys defined in docs/metrics.md)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from estimator.atomic import atomic_write  # noqa: E402
from estimator.observation import WRENCH_COMPONENTS  # noqa: E402
from estimator.signal_metrics import json_safe  # noqa: E402
from teleop.feedback import MAX_AGE_SLACK_S  # noqa: E402
from teleop.metrics import (  # noqa: E402
    PASSIVITY_EPSILON_J,
    estimation_metrics,
    impedance_ratio,
    last_phase_ticks,
    opposing_force_rms_N,
    oscillation_index,
    passivity_summary,
    peak_norm,
    percentile_ms,
    port_throughput_J,
    safety_metrics,
    stale_time_s,
    transparency_metrics,
)
from teleop.operator import Palpate  # noqa: E402
from teleop.runner import RunLog  # noqa: E402
from teleop.scenario import Scenario  # noqa: E402


def outage_spans(supervisor: dict[str, Any], end_s: float) -> list[tuple[float, float]]:
    """(outage, resumption) of each outage [s]; a last one never resumed ends at `end_s`."""
    resumes = supervisor.get("resume_times_s", [])
    spans, k = [], 0
    for t_out in supervisor.get("outage_times_s", []):
        while k < len(resumes) and resumes[k] < t_out:
            k += 1
        spans.append((t_out, resumes[k] if k < len(resumes) else end_s))
    return spans


def feedback_lost_s(supervisor: dict[str, Any], duration_s: float) -> float:
    """Simulated time the estimator was down (outage to resumption, or to the end) [s]."""
    return sum((max(0.0, t1 - t0) for t0, t1 in outage_spans(supervisor, duration_s)), 0.0)


def feedback_stale_s(log: RunLog, max_age_s: float) -> float:
    """Simulated time the display had no estimate younger than `max_age_s` [s], whatever the
    cause (outage, hang, latency), from the age the feedback path held each tick (nan if the
    log has no per-tick ages)."""
    if len(log.estimate_age_s) != len(log.t_s):
        return math.nan
    return stale_time_s(log.estimate_age_s, max_age_s + MAX_AGE_SLACK_S, log.dt_s)


def slave_depth_limit_m(scn: Scenario) -> float | None:
    """Deepest tool-tip target allowed below the tissue surface at rest [m]: the floor or the
    box's lower z, whichever is higher (None when the limits are off)."""
    lower_z = float(scn.slave_target_limits().lower_m[2])
    return scn.tissue.pos_m[2] - lower_z if math.isfinite(lower_z) else None


#: A realtime run held real time if at most this share of its ticks missed their deadline
#: (and none fell so far behind that the schedule restarted).
REALTIME_MISS_FRACTION = 0.01


def build_report(
    scn: Scenario, log: RunLog, *, estimator_info: dict[str, Any], clock: str, seed: int
) -> dict[str, Any]:
    """The report dict of a run."""
    dt = log.dt_s
    k_f = scn.scaling.force_scale
    k_p = scn.scaling.position_scale
    ok = np.all(np.isfinite(log.obs_wrench_est), axis=1)
    est_d: dict[str, Any]
    if ok.any():
        est = estimation_metrics(log.obs_wrench_true[ok], log.obs_wrench_est[ok])
        est_d = {"rmse": list(est.rmse), "pcc": list(est.pcc)}
    else:
        est_d = {"rmse": [None] * 6, "pcc": [None] * 6}
    est_d["components"] = list(WRENCH_COMPONENTS)
    est_d["answered_fraction"] = float(ok.mean()) if len(ok) else 0.0
    tr = transparency_metrics(log.f_display_N, log.f_ideal_N, dt, log.x_target_m, log.x_tool_m)
    tr_d = tr.to_dict()
    palp = [p for p in scn.parsed_task().primitives if isinstance(p, Palpate)]
    if palp:
        ratios = {}
        for f in sorted({f for p in palp for f in p.frequencies_hz}):
            ratios[f"{f:g}"] = impedance_ratio(
                log.f_hand_N, log.v_master_m_s, log.f_env_N, log.v_tool_m_s, dt, f, k_f, k_p
            )
        tr_d["impedance_ratio"] = ratios
    drift = np.linalg.norm(log.slave_drift_m, axis=1) if len(log.slave_drift_m) else np.zeros(1)
    # bilateral passivity: how far the slave-side controller moved the slave off the command
    tr_d["position_drift_m"] = float(drift.max())
    tr_d["position_drift_final_m"] = float(drift[-1])
    retract = last_phase_ticks(log.phase, "approach")  # every task ends leaving the tissue
    tr_d["retract_drag_N"] = (
        opposing_force_rms_N(log.f_display_N[retract], log.v_master_m_s[retract])
        if len(retract)
        else None
    )
    throughput = port_throughput_J(
        log.f_hand_N, log.v_master_m_s, log.f_env_N, log.v_tool_m_s, k_f, k_p, dt
    )
    ps = passivity_summary(log.energy_J, PASSIVITY_EPSILON_J, throughput)
    stab = {
        "passive": ps.passive,
        "min_energy_J": ps.min_energy_J,
        "final_energy_J": ps.final_energy_J,
        "epsilon_J": ps.epsilon_J,
        "throughput_J": throughput,
        "oscillation_index": oscillation_index(log.f_display_N, dt),
        "pc_active_fraction": float(np.mean(log.pc_active)) if len(log.pc_active) else 0.0,
        "passivity_controller": scn.feedback.passivity.active_mode != "off",
        "passivity_mode": scn.feedback.passivity.active_mode,
        "slave_pc_active_fraction": float(np.mean(log.slave_pc_active))
        if len(log.slave_pc_active)
        else 0.0,
        "slave_passivity": log.slave_passivity or None,
    }
    safety = safety_metrics(log.f_display_N, dt).to_dict()
    safety["force_limit_N"] = scn.master.force_limit_N
    safety["slave_limited_s"] = float(np.count_nonzero(log.slave_limited) * dt)
    safety["slave_depth_limit_m"] = slave_depth_limit_m(scn)
    safety["grasp_slips"] = int(log.grasp_slips)
    cs = log.clock_stats
    lat = log.obs_latency_wall_s[np.isfinite(log.obs_latency_wall_s)]
    delay = log.obs_delay_sim_s[np.isfinite(log.obs_delay_sim_s)]
    sup = log.supervisor
    ticks = len(log.t_s)
    realtime = scn.clock.kind == "realtime"
    misses, resyncs = int(cs.get("deadline_misses", 0)), int(cs.get("resyncs", 0))
    slack = cs.get("slack", {})
    miss_fraction = misses / ticks if ticks else 0.0
    timing = {
        # real time: a realtime run's misses and lag (None under lockstep, which has no
        # deadlines); held = misses <= 1 % of the ticks and no resync
        "realtime_held": (miss_fraction <= REALTIME_MISS_FRACTION and resyncs == 0)
        if realtime
        else None,
        "deadline_miss_fraction": miss_fraction if realtime else None,
        "slack_p1_ms": cs.get("slack_p1_ms") if realtime else None,
        "slack_p50_ms": slack.get("p50_ms") if realtime else None,
        "max_lag_ms": cs.get("max_lag_ms", 0.0) if realtime else None,
        "resyncs": resyncs,
        "latency_model": log.latency_model,
        "camera": log.camera_stats,
        "tick_p50_ms": percentile_ms(log.tick_wall_s, 50),
        "tick_p99_ms": percentile_ms(log.tick_wall_s, 99),
        "realtime_factor": cs.get("realtime_factor"),
        "estimate_latency_p50_ms": percentile_ms(lat, 50),
        "estimate_latency_p99_ms": percentile_ms(lat, 99),
        "estimate_delay_sim_p50_ms": percentile_ms(delay, 50),
        "injected_latency_ms": scn.clock.latency_ms,
        "estimator_compute_p50_ms": log.link_stats.get("compute_p50_ms"),
        "estimator_compute_p99_ms": log.link_stats.get("compute_p99_ms"),
        "deadline_misses": misses,
        "ticks": ticks,
        "sections": cs.get("sections", {}),
        "wall_s": log.wall_s,
    }
    faults = {
        "estimator_outages": sup.get("outages", 0),
        "estimator_restarts": sup.get("restarts", 0),
        "rejected_messages": int(log.link_stats.get("rejected", 0))
        + int(log.link_stats.get("service_rejections", 0))
        + int(log.feedback_stats.get("rejected", 0)),
        "rejected_by_feedback": log.feedback_stats.get("rejected", 0),
        "estimate_timeouts": sup.get("timeouts", 0),
        "lost_in_transit": log.link_stats.get("skipped", 0),
        "outage_times_s": [round(t, 6) for t in sup.get("outage_times_s", [])],
        "outage_reasons": sup.get("outage_reasons", []),
        "resume_times_s": [round(t, 6) for t in sup.get("resume_times_s", [])],
        "replayed_observations": sup.get("replayed_observations", 0),
        "cold_restarts": sup.get("cold_restarts", 0),
        "standby_takeovers": sup.get("standby_takeovers", 0),
        "gave_up_at_s": sup.get("gave_up_at_s"),
        "feedback_lost_s": feedback_lost_s(sup, float(len(log.t_s) * dt)),
        "feedback_stale_s": feedback_stale_s(log, scn.feedback.max_age_s),
        "last_error": sup.get("last_error", ""),
    }
    estimator = dict(estimator_info)
    if estimator.get("process") == "zenoh":  # the service running at the end, and the first
        estimator["first_pid"] = estimator.get("pid")
        estimator["pid"] = log.estimator_pid
        if log.estimator_endpoint:
            estimator["endpoint"] = log.estimator_endpoint
    report = {
        "scenario": scn.name,
        "description": scn.description,
        "arm": scn.arm.name,
        "estimator": estimator,
        "clock": clock,
        "seed": seed,
        "duration_s": float(len(log.t_s) * dt),
        "estimation": est_d,
        "transparency": tr_d,
        "stability": stab,
        "safety": safety,
        "timing": timing,
        "ground_truth": {
            "peak_force_N": peak_norm(log.f_env_N),
            "peak_wrench_sensor": np.max(np.abs(log.wrench_true), axis=0),
        },
        "faults": faults,
        "master_link": log.master_link,
        "feedback": log.feedback_stats,
        "link": {k: v for k, v in log.link_stats.items()},
    }
    return json_safe(report)


def write_report(out: Path, report: dict[str, Any]) -> Path:
    """Write `report` to `out`/report.json whole or not at all (temporary file, renamed)."""
    path = out / "report.json"
    text = json.dumps(report, indent=2, allow_nan=False) + "\n"  # a bad value fails here
    atomic_write(path, lambda tmp: tmp.write_text(text))
    return path


def plot_forces(log: RunLog, scn: Scenario, path: Path, estimator_name: str) -> None:
    """True vs estimated vs displayed force per world axis, and Fz in the sensor frame."""
    t = log.t_s
    k_f = scn.scaling.force_scale
    R = np.asarray(scn.scaling.rotation_slave_master, dtype=float)  # slave <- master
    fig, axes = plt.subplots(4, 1, figsize=(10, 9.5), sharex=True)
    rot = _sensor_to_world(log)
    est_world = np.einsum("nij,nj->ni", rot, log.wrench_held[:, :3])  # nan before the first
    disp_slave = (log.f_display_N @ R.T) / k_f  # what the display corresponds to on the slave
    down = outage_spans(log.supervisor, float(t[-1]) if len(t) else 0.0)
    for i, name in enumerate("xyz"):
        ax = axes[i]
        _phase_bands(ax, log, labels=i == 0)
        for j, (t0, t1) in enumerate(down):
            ax.axvspan(
                t0,
                t1,
                facecolor="none",
                edgecolor="tab:red",
                hatch="//",
                lw=0,
                label="estimator down (outage to resumption)" if j == 0 else None,
            )
        ax.plot(t, log.f_env_N[:, i], label="true tissue force F_e", color="k", lw=1.4)
        ax.plot(
            t,
            est_world[:, i],
            label=f"estimate ({estimator_name}), as applied",
            color="tab:blue",
            lw=1,
        )
        ax.plot(
            t,
            disp_slave[:, i],
            label="displayed on the master / k_f (PC damping incl.)",
            color="tab:orange",
            lw=1,
            ls="--",
        )
        ax.set_ylabel(f"F{name} world [N]")
        ax.grid(alpha=0.3)
    _phase_bands(axes[3], log, labels=False)
    for t0, t1 in down:
        axes[3].axvspan(t0, t1, facecolor="none", edgecolor="tab:red", hatch="//", lw=0)
    axes[3].plot(t, log.wrench_true[:, 2], color="k", lw=1.4)
    axes[3].plot(t, log.wrench_held[:, 2], color="tab:blue", lw=1)
    axes[3].set_ylabel("Fz sensor frame [N]\n(along the shaft;\n- = compressive)")
    axes[3].set_xlabel("time [s]")
    axes[3].grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.suptitle(
        f"{scn.name}: force on the instrument, true vs estimated vs displayed (k_f = {k_f:g})"
    )
    _save_with_top_legend(fig, handles, labels, ncol=3, top=0.96, path=path)


def _save_with_top_legend(
    fig: Any, handles: list[Any], labels: list[str], ncol: int, top: float, path: Path
) -> None:
    """One legend for all panels under the title, then save and close the figure."""
    fig.legend(
        handles,
        labels,
        loc="upper center",
        ncol=ncol,
        fontsize=8,
        frameon=False,
        bbox_to_anchor=(0.5, top + 0.005),
    )
    fig.tight_layout(rect=(0, 0, 1, top))
    save_figure(fig, path)


def save_figure(fig: Any, path: Path, dpi: int = 110) -> None:
    """Write `fig` to the PNG `path` whole or not at all, and close it.

    The image goes to a temporary file beside `path`, renamed into place once complete: a
    run killed while plotting (even by SIGKILL) leaves no empty or truncated PNG under the
    final name, at most the temporary file, which the next write of that plot replaces.
    """
    try:
        # format: the temporary name does not end in .png
        atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))
    finally:
        plt.close(fig)


def held_limits(log: RunLog, scn: Scenario) -> list[tuple[int, float]]:
    """(axis, bound [m]) of each slave-limit face the target reached during the run."""
    if not np.any(log.slave_limited):
        return []
    lim = scn.slave_target_limits()
    out = []
    for i in range(3):
        x = log.x_target_m[:, i]
        if np.isfinite(lim.lower_m[i]) and np.any(x < lim.lower_m[i]):
            out.append((i, float(lim.lower_m[i])))
        if np.isfinite(lim.upper_m[i]) and np.any(x > lim.upper_m[i]):
            out.append((i, float(lim.upper_m[i])))
    return out


def _sensor_to_world(log: RunLog) -> np.ndarray:
    """(N, 3, 3) sensor orientation per tick (logged; the nominal downward tool if absent)."""
    n = len(log.t_s)
    if log.R_world_sensor.shape == (n, 3, 3):
        return log.R_world_sensor
    return np.tile(np.diag([1.0, -1.0, -1.0]), (n, 1, 1))


def _phase_bands(ax: Any, log: RunLog, labels: bool = True) -> None:
    """Shade each operator phase; name it above the axes if `labels`."""
    names = log.phase
    if not names:
        return
    start = 0
    colors: dict[str, Any] = {}
    palette = plt.get_cmap("Pastel1")
    for k in range(1, len(names) + 1):
        if k == len(names) or names[k] != names[start]:
            nm = names[start]
            colors.setdefault(nm, palette(len(colors) % 9))
            ax.axvspan(
                log.t_s[start],
                log.t_s[k - 1] + log.dt_s,
                color=colors[nm],
                alpha=0.35,
                lw=0,
                zorder=0,
            )
            if labels:
                mid = 0.5 * (log.t_s[start] + log.t_s[k - 1])
                ax.text(
                    mid,
                    1.0,
                    nm,
                    transform=ax.get_xaxis_transform(),
                    ha="center",
                    va="bottom",
                    fontsize=7,
                )
            start = k


def plot_positions(log: RunLog, scn: Scenario, path: Path) -> None:
    """Scaled master target vs smoothed reference vs slave tool tip, per axis."""
    t = log.t_s
    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    for i, name in enumerate("xyz"):
        ax = axes[i]
        _phase_bands(ax, log, labels=i == 0)
        ax.plot(t, log.x_target_m[:, i] * 1e3, label="scaled master k_p R x_m + offset", lw=1.6)
        ax.plot(t, log.x_ref_m[:, i] * 1e3, label="ruckig reference", lw=1, ls="--")
        ax.plot(t, log.x_tool_m[:, i] * 1e3, label="slave tool tip", lw=1, color="k")
        ax.set_ylabel(f"{name} slave frame [mm]")
        ax.grid(alpha=0.3)
    surf = scn.tissue.pos_m[2] * 1e3
    axes[2].axhline(surf, color="tab:red", lw=0.9, ls=":", label="tissue surface at rest")
    handles, labels = axes[0].get_legend_handles_labels()
    h2, l2 = axes[2].get_legend_handles_labels()
    handles.append(h2[-1])
    labels.append(l2[-1])
    for i, lim_m in held_limits(log, scn):  # the bounds that held the target, where they did
        line = axes[i].axhline(lim_m * 1e3, color="tab:purple", lw=0.9, ls="-.")
        if "slave limit (held the target)" not in labels:
            handles.append(line)
            labels.append("slave limit (held the target)")
    axes[2].set_xlabel("time [s]")
    fig.suptitle(f"{scn.name}: master vs slave position")
    _save_with_top_legend(fig, handles, labels, ncol=len(labels), top=0.95, path=path)


#: What E(n) in report.json and energy.png integrates (docs/metrics.md, "Stability").
METRIC_LEDGER = "the two-port with the hand and the true tissue force"


def plot_energy(log: RunLog, scn: Scenario, path: Path, epsilon_J: float) -> None:
    """Passivity observer energy E(n) and the passivity controller's damping force."""
    t = log.t_s
    fig, (a0, a1) = plt.subplots(
        2, 1, figsize=(10, 5.5), sharex=True, gridspec_kw={"height_ratios": [3, 1]}
    )
    _phase_bands(a0, log)
    _phase_bands(a1, log, labels=False)
    a0.plot(
        t,
        log.energy_J * 1e3,
        color="k",
        lw=1.2,
        label=f"E(n): {METRIC_LEDGER} (the metric)",
    )
    a0.axhline(0.0, color="0.5", lw=0.6)
    a0.axhline(
        -epsilon_J * 1e3,
        color="tab:red",
        ls="--",
        lw=0.9,
        label=f"-epsilon = {-epsilon_J * 1e3:.3g} mJ (passive above)",
    )
    a0.set_ylabel("energy into the\nteleoperator [mJ]")
    a0.grid(alpha=0.3)
    a0.legend(loc="lower left", fontsize=8)
    e_min = min(0.0, float(np.min(log.energy_J, initial=0.0)))
    verdict = "passive" if e_min >= -epsilon_J else "NOT passive"
    pc = scn.feedback.passivity
    # The verdict is the metric's (the curve); the controller may keep another ledger, which
    # the title names apart so the two are not read as one.
    ledger = {
        "display": "acting on its own ledger, the display port",
        "two_port": "acting on its own ledger, the two-port with the estimates",
        "two_port_true": f"acting on the same ledger, {METRIC_LEDGER}",
    }
    mode = pc.active_mode
    pc_text = f"on, {ledger.get(pc.observer, pc.observer)}" if mode != "off" else "off"
    if mode == "bilateral":
        pc_text += f"; bilateral, slave side observing {pc.slave_observer}"
    a0.set_title(
        f"{scn.name}: {verdict} by E(n), {METRIC_LEDGER}: min E = {e_min * 1e3:.3g} mJ\n"
        f"passivity controller {pc_text}",
        pad=10,
        fontsize=10,
    )
    # The damping force the controller asks for, |alpha v_m|: the device applies it within
    # its force limit and the feedback's rate limit, so the hand may feel less.
    f_pc = log.pc_damping * np.linalg.norm(log.v_master_m_s, axis=1)
    a1.plot(t, f_pc, color="tab:purple", lw=1)
    a1.set_ylabel("PC damping asked\n|α v_m| [N]")
    a1.set_xlabel("time [s]")
    a1.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


def write_plots(
    out: Path,
    log: RunLog,
    scn: Scenario,
    estimator_name: str,
    epsilon_J: float = PASSIVITY_EPSILON_J,
) -> list[Path]:
    paths = [out / "forces.png", out / "positions.png", out / "energy.png"]
    plot_forces(log, scn, paths[0], estimator_name)
    plot_positions(log, scn, paths[1])
    plot_energy(log, scn, paths[2], epsilon_J)
    return paths
