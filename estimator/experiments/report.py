"""report.md: every experiment's table with the paper's figure beside ours, and the figures.

`render(results, paper, paper_path)` turns the results document of `runner.Study.run` (as
written to results.json) and the paper's tables into Markdown. Cells read "ours (paper)";
"n/a" marks a number the paper does not give or a metric that is undefined (constant
signal). Metrics are on the paper's normalized +/-5 scale unless units are given.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from estimator.evaluation.plots import WRENCH_UNITS
from estimator.experiments.config import CASES, CELLS
from estimator.observation import WRENCH_COMPONENTS
from estimator.training.departures import departures
from estimator.training.presets import CELL_NAMES, PAPER_CNN_ITERATIONS, PAPER_LSTM_ITERATIONS_K

#: Figure files of the report, by role.
FIGURES = {
    "cases": "fig09_cases.png",
    "cases_heldout": "fig09_cases_heldout.png",
    "output_vs_target_push": "fig10_output_vs_target_push.png",
    "output_vs_target_pull": "fig10_output_vs_target_pull.png",
    "traces_push": "fig11_traces_push.png",
    "traces_pull": "fig11_traces_pull.png",
    "noise": "fig12_noise.png",
    "cells": "fig_cells.png",
}
#: Section titles, in order (the test checks each is there).
SECTIONS = (
    "Setup and budgets",
    "1. The six cases (table 4, figure 9)",
    "2. Case III-A in physical units (table 5)",
    "3. Robustness to noise on the tool data (figure 12)",
    "4. Offline vs real-time preprocessing (table 6)",
    "5. RCNN vs ARMAX (table 7)",
    "6. Vanilla LSTM vs LSTM-CIFG vs GRU (section 5.3)",
    "7. VGG16 vs the compact backbone",
    "8. Checks",
    "Reproducing",
)


def _f(v: float | None, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.{digits}f}"


def _e(v: float | None) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.1e}"


def _cell(ours: float | None, paper: float | None, digits: int = 4) -> str:
    return f"{_f(ours, digits)} ({_f(paper, digits)})"


def _stats(values: Sequence[float | None]) -> tuple[float | None, float | None, float | None]:
    """(max, min, mean) over the defined values, as the paper's table 4."""
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return None, None, None
    return max(v), min(v), sum(v) / len(v)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out + [""]


def _m(results: Mapping[str, Any], key: str, split: str, task: str) -> dict[str, Any]:
    return dict(results["metrics"].get(key, {}).get(split, {}).get(task, {}))


def _name(key: str) -> str:
    return "III-A shipped" if key == "shipped" else key


def _iii_a_keys(results: Mapping[str, Any]) -> list[str]:
    """Our case III-A models: this study's, and the shipped one when it was scored."""
    return ["III-A"] + (["shipped"] if "shipped" in results["metrics"] else [])


def _budget_text(model: Mapping[str, Any]) -> tuple[str, str]:
    """(stage 1, stage 2) budgets of a trained model, from its plan and history."""
    plan = model.get("plan") or {}
    if not plan:
        return "none (tool data only)", "least squares (Hannan-Rissanen), no iterations"
    hist = model.get("history") or {}
    arch = plan.get("model") or {}
    cnn, lstm = plan.get("cnn"), plan.get("lstm") or {}
    stage1 = "none (tool data only)"
    if cnn:
        steps = (hist.get("cnn") or [{}])[-1].get("iteration")
        amount = f"{cnn['epochs']:g} epochs" if cnn.get("epochs") else f"{cnn['iterations']} it"
        if cnn.get("epochs") and steps:
            amount += f" = {steps} it"
        stage1 = (
            f"{arch.get('backbone')} {arch.get('input_size_px')} px, {amount} x "
            f"{cnn['batch_frames']} frames"
        )
        if plan.get("max_train_episodes"):
            stage1 += f", <= {plan['max_train_episodes']} training episodes"
        if model.get("cnn_reused_from"):
            stage1 += " (shared: reused)"
    steps = (hist.get("lstm") or [{}])[-1].get("iteration")
    amount = f"{lstm['epochs']:g} epochs" if lstm.get("epochs") else f"{lstm.get('iterations')} it"
    if lstm.get("epochs") and steps:
        amount += f" = {steps} it"
    stage2 = (
        f"{CELL_NAMES.get(arch.get('cell', 'cifg'), arch.get('cell'))} {arch.get('layers')} x "
        f"{arch.get('hidden')}, {amount} x {lstm.get('batch_windows')} windows of "
        f"T = {arch.get('time_steps')}"
    )
    return stage1, stage2


def _paper_budget(key: str) -> str:
    case_loss = key.split()[-1] if key.startswith("vgg16") else key.split()[0]
    case_loss = "III-A" if key == "shipped" else case_loss
    lstm = PAPER_LSTM_ITERATIONS_K.get(case_loss)
    cnn = "" if case_loss.startswith("I-") else f"VGG16 224 px, {PAPER_CNN_ITERATIONS} it x 50; "
    return f"{cnn}LSTM {lstm}k it x 512" if lstm else "MATLAB line searches"


def _setup(results: Mapping[str, Any], paper_path: str) -> list[str]:
    data, budget = results["data"], results["budget"]
    lines = ["## Setup and budgets", ""]

    def describe(d: Mapping[str, Any] | None, name: str) -> str:
        if not d:
            return f"- {name}: none (the held-out split of the training directory is the test set)"
        t = d["per_task"]
        return (
            f"- {name}: `{d['dir']}`, {d['episodes']} episodes (push {t['push']['episodes']} / "
            f"{t['push']['samples']} samples, pull {t['pull']['episodes']} / "
            f"{t['pull']['samples']} samples), {', '.join(f'{f:g}' for f in d['fps'])} fps, "
            f"frames {' '.join('x'.join(map(str, s)) for s in d['frame_hw'])} px"
        )

    ep = results["episodes"]
    lines += [
        describe(data["train"], "training data"),
        f"  - held-out split of it (in-distribution, never trained on): {len(ep['heldout'])} "
        f"episodes ({', '.join(ep['heldout'])})",
        describe(data["test"], "test data (the held-out evaluation)"),
        f"- paper's numbers: `{paper_path}` (Marban et al. 2019, their data: 44 sequences, "
        "4.31 h, real phantom tissue, 4 cameras at 480x640). They are beside ours for trends, "
        "not digit for digit.",
        f"- every model learns from `{budget['train_preprocessing']}` space-time frames "
        "(the paper: offline ones) and is scored streaming-equivalent (causal frames, state "
        "carried over each whole episode).",
        "",
        "Budgets (ours vs the paper's, tables 2-3):",
        "",
    ]
    rows = []
    for key, model in results["models"].items():
        s1, s2 = _budget_text(model)
        name = f"**REDUCED** {key}" if key.startswith("vgg16") else _name(key)
        wall = "trained before (`--reuse-cnn`)" if key == "shipped" else f"{model['wall_s']:.0f}"
        rows.append([name, s1, s2, _paper_budget(key), wall])
    lines += _table(["model", "stage 1 (CNN)", "stage 2", "paper", "wall s (this run)"], rows)
    return lines + ["", *_departures(results)]


#: ARMAX's departures: it has no training plan to compare.
ARMAX_DEPARTURE = (
    "Hannan-Rissanen least squares with a ridge of 1e-4 on the 8-D tool data (the paper: "
    "MATLAB's system identification, its orders not given); orders {orders}"
)


def _departures(results: Mapping[str, Any]) -> list[str]:
    """Per model, its preset and each way its plan departs from the paper's (the fields),
    then every field once with its reason (`estimator.training.departures`)."""
    lines = [
        "### Departures from the paper",
        "",
        "Each model's training plan against the paper's for its case and loss (tables 2-3, "
        "VGG16 for the video cases), field by field; the values are ours (paper's). Cells "
        "computed with the `paper` preset are marked **paper preset**; the others depart as "
        "listed, and their numbers reflect these departures, not the paper's method alone.",
        "",
    ]
    rows: list[list[str]] = []
    why: dict[str, str] = {}
    for key, model in results["models"].items():
        plan = model.get("plan")
        if not plan:
            search = model.get("order_search")
            orders = (
                "by AIC (section 5)"
                if search
                else f"fixed, not searched: {model.get('label') or 'see the model'}"
            )
            rows.append([_name(key), "-", ARMAX_DEPARTURE.format(orders=orders)])
            continue
        found = departures(plan)
        for d in found:
            why.setdefault(d.field, d.reason)
        preset = plan.get("preset", "?")
        mark = f"**{preset} preset**" if preset == "paper" else preset
        text = "; ".join(f"`{d.field}` {_dv(d.ours)} ({_dv(d.paper)})" for d in found)
        rows.append([_name(key), mark, text or "none"])
    lines += _table(["model", "preset", "departures: field ours (paper)"], rows)
    lines += ["", "Why:", ""]
    lines += [f"- `{f}`: {r or 'an option of this run'}" for f, r in why.items()]
    return lines + [""]


def _dv(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return "none" if v is None else str(v)


def _cases(results: Mapping[str, Any], paper: Mapping[str, Any]) -> list[str]:
    t4 = paper["table4_metric_statistics"]
    lines = ["## 1. The six cases (table 4, figure 9)", ""]
    lines += [
        "Per case, task and metric: maximum, minimum and mean over the six wrench components "
        "on the test episodes, ours (paper).",
        "",
    ]
    keys = [(f"{c}-{lo}", f"{c}-{lo}") for c, lo in CASES]
    if "shipped" in results["metrics"]:
        keys.append(("shipped", "III-A"))  # the shipped model, beside the paper's III-A
    for metric, name in (("pcc", "PCC"), ("rmse_normalized", "RMSE (+/-5)")):
        rows = []
        for key, paper_key in keys:
            row = [_name(key)]
            for task in ("push", "pull"):
                ours = _stats(_m(results, key, "test", task).get(metric, []))
                ref = t4["pcc" if metric == "pcc" else "rmse"][task][paper_key]
                row += [_cell(o, p) for o, p in zip(ours, ref, strict=True)]
            rows.append(row)
        head = ["case"] + [f"{t} {s}" for t in ("push", "pull") for s in ("max", "min", "mean")]
        lines += [f"**{name}**", ""] + _table(head, rows)
    lines += [
        f"![figure 9: per-component PCC and RMSE of the six cases]({FIGURES['cases']})",
        "",
        "In-distribution: the same models on the held-out split of the training directory "
        "(means over the six components; the paper has no such split).",
        "",
    ]
    rows = []
    for case, loss in CASES:
        key = f"{case}-{loss}"
        row = [key]
        for split in ("heldout", "test"):
            for task in ("push", "pull"):
                m = _m(results, key, split, task)
                row.append(f"{_f(m.get('pcc_mean'))} / {_f(m.get('rmse_normalized_mean'))}")
        rows.append(row)
    head = ["case", "held-out push", "held-out pull", "test push", "test pull"]
    lines += ["PCC mean / RMSE mean:", ""] + _table(head, rows)
    lines += [f"![figure 9 on the held-out split]({FIGURES['cases_heldout']})", ""]
    ranking = sorted(
        (f"{c}-{lo}" for c, lo in CASES),
        key=lambda k: -(_m(results, k, "test", "all").get("pcc_mean") or -9),
    )
    paper_rank = sorted(
        (f"{c}-{lo}" for c, lo in CASES),
        key=lambda k: -(t4["pcc"]["push"][k][2] + t4["pcc"]["pull"][k][2]),
    )
    lines += [
        f"Ranking by mean test PCC (push and pull together), ours: {' > '.join(ranking)}; "
        f"the paper's (mean of its push and pull means): {' > '.join(paper_rank)}.",
        "",
    ]
    return lines


def _physical(results: Mapping[str, Any], paper: Mapping[str, Any]) -> list[str]:
    t5 = paper["table5_case_IIIA_rmse_physical_units"]
    lines = ["## 2. Case III-A in physical units (table 5)", ""]
    lines += ["RMSE on the test episodes in N and N m, ours (paper):", ""]
    rows = []
    for key in _iii_a_keys(results):
        for task in ("push", "pull"):
            ours = _m(results, key, "test", task).get("rmse", [None] * 6)
            row = [_name(key), task] + [_cell(o, p) for o, p in zip(ours, t5[task], strict=True)]
            rows.append(row)
    units = zip(WRENCH_COMPONENTS, WRENCH_UNITS, strict=True)
    head = ["model", "task"] + [f"{c} [{u}]" for c, u in units]
    lines += _table(head, rows)
    req = paper.get("requirement_force_rmse_N")
    if req is not None:
        lines += [f"The paper's requirement for real use: force RMSE below {req} N.", ""]
    lines += [
        f"![figure 10, push]({FIGURES['output_vs_target_push']})",
        f"![figure 10, pull]({FIGURES['output_vs_target_pull']})",
        "",
        f"![figure 11, push]({FIGURES['traces_push']})",
        f"![figure 11, pull]({FIGURES['traces_pull']})",
        "",
    ]
    return lines


def _noise(results: Mapping[str, Any]) -> list[str]:
    noise = results["noise"]
    lines = ["## 3. Robustness to noise on the tool data (figure 12)", ""]
    cols = noise.get("columns")
    alpha = noise.get("velocity_smoothing")
    if cols is None:  # results from before the noise went on the paper's tool data only
        what = (
            "Gaussian noise N(0, sigma^2) added to every component of the normalized tool "
            "vector (position scaled to +/-1, shaft axis, roll / pi, grasp)"
        )
    else:
        what = (
            "Gaussian noise N(0, sigma^2) added to the paper's tool data, the normalized "
            "position (scaled to +/-1) and the grasp status, of every test sample; the shaft "
            "axis and roll, which the paper's experiments did not have, are left alone"
        )
    lines += [
        f"{what}; the video is untouched. The velocity inputs of our models (20 x dP, a "
        "departure from the paper's phi_tool, see the setup) are derived from the noisy "
        "positions, as the running estimator would derive them: at sigma their noise is "
        "about 20 sqrt(2) sigma (0.57 at sigma = 0.02), and 4x that in case III's scaled "
        "input, where the paper's model saw only sigma on each input. That is why our III-A "
        "loses more than the paper's 'small margin'. The **smoothed** columns derive the "
        "velocities from positions smoothed first (a causal exponential average of weight "
        f"{alpha if alpha is not None else 'n/a'}: about 5x less velocity noise, 3 frames of "
        "lag), a derivative a deployment would use. Means over the six components, PCC / "
        "RMSE (+/-5):",
        "",
    ]
    smoothed = noise.get("smoothed") or {}
    columns: list[tuple[str, str, str]] = []
    for key in ("III-A", "I-A", "armax"):
        if key in noise["models"]:
            columns += [(key, "models", t) for t in ("push", "pull")]
        if key in smoothed:
            columns += [(key, "smoothed", t) for t in ("push", "pull")]
    rows = []
    for i, sigma in enumerate(noise["sigmas"]):
        row = [f"{sigma:g}"]
        for key, variant, task in columns:
            m = noise[variant][key][i][task]
            row.append(f"{_f(m.get('pcc_mean'))} / {_f(m.get('rmse_normalized_mean'))}")
        rows.append(row)
    head = ["sigma"] + [f"{k}{' smoothed' if v == 'smoothed' else ''} {t}" for k, v, t in columns]
    lines += _table(head, rows)
    lines += [
        "The paper gives this experiment as a figure only (no numbers): PCC and RMSE "
        '"deteriorated by a small margin as the noise intensity is strengthened", more for '
        'pushing than pulling; "the estimation of interaction forces heavily relies on the '
        'input video sequences".',
        "",
        f"![figure 12: III-A under tool noise]({FIGURES['noise']})",
        "",
    ]
    return lines


def _offline(results: Mapping[str, Any], paper: Mapping[str, Any]) -> list[str]:
    t6 = paper["table6_offline_vs_realtime"]
    lines = ["## 4. Offline vs real-time preprocessing (table 6)", ""]
    lines += [
        "Case III-A on one push and one pull test episode: offline = the mean of the whole "
        "sequence and frames (t - k, t, t + k); real time = the running mean of past frames "
        "and frames (t - 2k, t - k, t). Relative error in %, positive when real time is worse "
        "(the paper's convention). Ours (paper). Note: the paper trained on offline frames, "
        "our models on real-time ones, so for us offline is the unfamiliar input.",
        "",
    ]
    head = ["", *WRENCH_COMPONENTS]
    for task in ("push", "pull"):
        row = results["offline_vs_realtime"].get(task)
        if not row:
            continue
        lines += [f"**{task}** (episode {row['episode']})", ""]
        rows = []
        for metric in ("pcc", "rmse"):
            for mode in ("offline", "realtime"):
                rows.append(
                    [f"{metric.upper()} {mode}"]
                    + [
                        _cell(o, p)
                        for o, p in zip(row[mode][metric], t6[task][metric][mode], strict=True)
                    ]
                )
            rows.append(
                [f"{metric.upper()} rel. error %"]
                + [
                    _cell(o, p, 2)
                    for o, p in zip(
                        row["rel_error_pct"][metric], t6[task][metric]["rel_error_pct"], strict=True
                    )
                ]
            )
        lines += _table(head, rows)
    return lines


def _armax(results: Mapping[str, Any], paper: Mapping[str, Any]) -> list[str]:
    t7 = paper["table7_rcnn_vs_armax_pcc"]
    lines = ["## 5. RCNN vs ARMAX (table 7)", ""]
    lines += [
        "PCC per component on the test episodes, ours (paper). The tool-only LSTM (case I-A) "
        "is added; the paper gives its per-component PCC only as a figure.",
        "",
    ]
    rows = []
    for task in ("push", "pull"):
        models = [(k, "RCNN_IIIA") for k in _iii_a_keys(results)]
        for key, column in (*models, ("armax", "ARMAX"), ("I-A", None)):
            ours = _m(results, key, "test", task).get("pcc", [None] * 6)
            ref = t7[task][column] if column else [None] * 6
            name = {"armax": "ARMAX", "I-A": "tool-LSTM I-A"}.get(key, f"RCNN {_name(key)}")
            rows.append([task, name] + [_cell(o, p) for o, p in zip(ours, ref, strict=True)])
    lines += _table(["task", "model", *WRENCH_COMPONENTS], rows)
    scale = [
        f"{_name(k)} {_f(_m(results, k, 'test', 'all').get('rmse_normalized_mean'), 3)} test / "
        f"{_f(_m(results, k, 'heldout', 'all').get('rmse_normalized_mean'), 3)} held-out"
        for k in ("armax", "I-A", "III-A")
    ]
    lines += [
        "PCC ignores offsets and gains; for scale, the mean RMSE (+/-5) of the six components: "
        + "; ".join(scale)
        + ". ARMAX is simulated from its own past outputs (the force is not measured at run "
        "time), so a large static gain on an almost constant input shows up as a large bias.",
        "",
    ]
    search = (results["models"].get("armax") or {}).get("order_search")
    if search:
        best = search.get("best") or []
        lines += [
            f"ARMAX orders (na, nb, nc, nk) = ({', '.join(map(str, search['chosen']))}), "
            f"chosen by {search['criterion']} over {len(search.get('grid') or [])} models "
            "(na 1-3, nb 1-3, nc 0-2, nk 0); the best five, AIC / mean squared error (+/-5): "
            + "; ".join(
                f"({', '.join(map(str, r['orders']))}) {r['aic']:.4g} / {r['mse']:.4f}"
                for r in best
            )
            + ".",
            "",
        ]
    return lines


def _peepholes(results: Mapping[str, Any]) -> str:
    """Whether the LSTM-CIFG and vanilla LSTM arms have peepholes, from their plans."""
    plans = {
        cell: (results["models"].get(key) or {}).get("plan") or {}
        for cell, key in (("cifg", "III-A"), ("lstm", "III-A lstm"))
    }
    arms = {cell: (plan.get("model") or {}).get("peephole") for cell, plan in plans.items()}
    if None in arms.values():
        return "The GRU has no peepholes."
    if arms["cifg"] == arms["lstm"]:
        return (
            f"Peepholes {'on' if arms['cifg'] else 'off'} in both the LSTM-CIFG and the vanilla "
            f"LSTM (the `{plans['cifg'].get('preset')}` preset's choice); the GRU has none."
        )
    return (
        f"Peepholes differ: LSTM-CIFG {'on' if arms['cifg'] else 'off'}, vanilla LSTM "
        f"{'on' if arms['lstm'] else 'off'}; the GRU has none."
    )


def _cells(results: Mapping[str, Any]) -> list[str]:
    lines = ["## 6. Vanilla LSTM vs LSTM-CIFG vs GRU (section 5.3)", ""]
    lines += [
        "Case III-A, the same shared CNN, stage-2 budget and seed; only the cell differs. "
        "Test means over the six components, PCC / RMSE (+/-5); held-out = the split of the "
        f"training directory after the last epoch. {_peepholes(results)}",
        "",
    ]
    rows = []
    for cell in CELLS:
        key = "III-A" if cell == "cifg" else f"III-A {cell}"
        model = results["models"].get(key) or {}
        hist = (model.get("history") or {}).get("lstm") or [{}]
        last = hist[-1]
        held = last.get("heldout") or {}
        train_s = sum(r.get("train_s", 0.0) for r in hist)
        row = [CELL_NAMES[cell]]
        for task in ("push", "pull"):
            m = _m(results, key, "test", task)
            row.append(f"{_f(m.get('pcc_mean'))} / {_f(m.get('rmse_normalized_mean'))}")
        row += [
            f"{_f(held.get('pcc_mean'))} / {_f(held.get('rmse_normalized_mean'))}",
            _f(last.get("train_loss")),
            f"{train_s / max(1, len(hist)):.1f}",
            str(model.get("parameters", "n/a")),
        ]
        rows.append(row)
    head = ["cell", "test push", "test pull", "held-out (last epoch)", "final train loss",
            "s / epoch", "parameters"]  # fmt: skip
    lines += _table(head, rows)
    lines += [
        "The paper's claim: \"In terms of convergence and quality of prediction, the LSTM-CIFG "
        "was superior to the vanilla LSTM and GRU networks; the worst results were obtained "
        'with the GRU model" (no numbers given).',
        "",
        f"![learning curves per cell]({FIGURES['cells']})",
        "",
    ]
    return lines


def _backbones(results: Mapping[str, Any], paper: Mapping[str, Any]) -> list[str]:
    t4 = paper["table4_metric_statistics"]
    lines = ["## 7. VGG16 vs the compact backbone", ""]
    subset = results["episodes"]["vgg16_test_subset"]
    lines += [
        f"Case III-A on the same {len(subset)} test episodes ({', '.join(subset)}); the "
        "REDUCED VGG16 is scored on these only (its features are slow on the CPU). Means "
        "over the six components. Frames per second: the registered streaming estimator "
        "(`rcnn`: real-time preprocessing + CNN + LSTM step) on one test episode, "
        f"{results['fps']['compact'].get('torch_threads')} torch thread(s).",
        "",
    ]
    rows = []
    for key, split in (("III-A", "test_subset"), ("vgg16 III-A", "test")):
        model = results["models"].get(key) or {}
        fps = results["fps"]["compact" if key == "III-A" else "vgg16"]
        s1, s2 = _budget_text(model)
        hist = (model.get("history") or {}).get("cnn") or [{}]
        push, pull = _m(results, key, split, "push"), _m(results, key, split, "pull")
        fz = [(m.get("pcc") or [None] * 6)[2] for m in (push, pull)]
        name = "compact" if key == "III-A" else "**REDUCED** VGG16"
        rows.append(
            [
                name,
                f"{s1}; {s2}",
                f"{_f(push.get('pcc_mean'))} / {_f(pull.get('pcc_mean'))}",
                f"{_f(push.get('rmse_normalized_mean'))} / {_f(pull.get('rmse_normalized_mean'))}",
                f"{_f(fz[0])} / {_f(fz[1])}",
                _f(fps.get("frames_per_s"), 1),
                _f(hist[-1].get("throughput_per_s"), 1),
                str(model.get("parameters", "n/a")),
            ]
        )
    head = ["backbone", "training budget", "PCC push / pull", "RMSE push / pull",
            "Fz PCC push / pull", "frames/s (estimator)", "stage-1 training frames/s",
            "parameters"]  # fmt: skip
    lines += _table(head, rows)
    lines += [
        f"The paper's VGG16 III-A (224 px, ImageNet start, {PAPER_CNN_ITERATIONS} it x 50 "
        f"frames on GPUs): mean PCC {t4['pcc']['push']['III-A'][2]:.4f} push / "
        f"{t4['pcc']['pull']['III-A'][2]:.4f} pull, mean RMSE "
        f"{t4['rmse']['push']['III-A'][2]:.4f} / {t4['rmse']['pull']['III-A'][2]:.4f}; it "
        'gives no speed, only that the RCNN "is slow during both training and inference '
        'stages" and that "a compact model is needed" for real time.',
        "",
        "The REDUCED VGG16 starts from random weights (no ImageNet download on this machine) "
        "and trains a tiny fraction of the paper's budget: its accuracy says nothing about "
        "the paper's; its frames per second do.",
        "",
    ]
    return lines


def _checks(results: Mapping[str, Any], paper: Mapping[str, Any]) -> list[str]:
    t7 = paper["table7_rcnn_vs_armax_pcc"]
    lines = ["## 8. Checks", ""]
    for key in _iii_a_keys(results):
        for task in ("push", "pull"):
            ours = _m(results, key, "test", task).get("pcc", [None] * 6)[2]
            ref = t7[task]["RCNN_IIIA"][2]
            verdict = "beats" if ours is not None and ours > ref else "does not beat"
            lines.append(
                f"- {task}: our {_name(key)} Fz PCC {_f(ours)} {verdict} the paper's {ref:.4f}."
            )
        for rival, name in (("I-A", "tool-LSTM (I-A)"), ("armax", "ARMAX")):
            for task in ("push", "pull"):
                a = _m(results, key, "test", task).get("pcc", [None] * 6)
                b = _m(results, rival, "test", task).get("pcc", [None] * 6)
                worse = [
                    c
                    for c, x, y in zip(WRENCH_COMPONENTS, a, b, strict=True)
                    if x is None or (y is not None and x <= y)
                ]
                verdict = "every component" if not worse else f"not on {', '.join(worse)}"
                lines.append(f"- {task}: {_name(key)} PCC higher than {name}: {verdict}.")
    for name, v in (results.get("feature_variation") or {}).items():
        lines.append(
            f"- phi_video of the {name} CNN over {v['episodes']} test episode(s): per-dimension "
            f"std over time {_e(v['std_over_time_median'])} (median over episodes; max "
            f"{_e(v['std_over_time_max'])}), mean |phi| {_e(v['mean_abs_median'])}. "
            "Features that do not move within an episode carry no force information: the LSTM "
            "then leans on the tool data alone."
        )
    check = results["streaming_check"]
    lines.append(
        f"- Batch scoring vs the streaming `rcnn` estimator on {check['episode']}: max "
        f"difference {check['max_abs_difference_normalized']:.2e} on the +/-5 scale (the "
        "frame cache is float16)."
    )
    return lines + [""]


def _reproduce(results: Mapping[str, Any]) -> list[str]:
    lines = ["## Reproducing", ""]
    lines += ["```bash", results.get("command") or "estimator experiments ...", "```", ""]
    rows = [[k, f"{v:.0f}"] for k, v in results["timings_s"].items()]
    total = results.get("total_s")
    if total is not None:
        rows.append(["**total**", f"**{total:.0f}** ({total / 60:.1f} min)"])
    lines += _table(["part", "wall s"], rows)
    code = results.get("code") or {}
    if code.get("commit"):
        modified = code.get("modified") or []
        lines += [
            f"Code: commit `{code['commit']}`"
            + (f" with uncommitted changes to {', '.join(modified)}." if modified else "."),
            "",
        ]
    m = results["machine"]
    lines += [
        f"Machine: {m['cpus']} CPU cores, torch {m['torch']} with {m['torch_threads']} "
        f"thread(s), load average at the end {', '.join(f'{x:.1f}' for x in m['load_average'])}.",
        "Every number above is in `results.json` next to this file.",
        "",
    ]
    return lines


def render(results: Mapping[str, Any], paper: Mapping[str, Any], paper_path: str) -> str:
    """The whole report as Markdown."""
    budget = results["budget"]
    lines = [
        "# The paper's experiments on our data (Marban et al. 2019)",
        "",
        f"Generated by `estimator experiments` ({budget['name']} budget). Cells read "
        "**ours (paper)**; metrics are on the paper's normalized +/-5 scale unless units "
        "are given; n/a: not given by the paper, or undefined.",
        "",
    ]
    if budget["name"] == "quick":
        lines += [
            "**QUICK RUN on tiny synthetic episodes: a smoke test of the pipeline; the numbers "
            "mean nothing.**",
            "",
        ]
    lines += _setup(results, paper_path)
    lines += _cases(results, paper)
    lines += _physical(results, paper)
    lines += _noise(results)
    lines += _offline(results, paper)
    lines += _armax(results, paper)
    lines += _cells(results)
    lines += _backbones(results, paper)
    lines += _checks(results, paper)
    lines += _reproduce(results)
    return "\n".join(lines)
