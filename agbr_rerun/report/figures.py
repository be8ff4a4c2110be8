"""The report's figures, drawn with matplotlib's object API (`Figure`, no pyplot, no display): each
function returns the figure and the data it was drawn from (`data`)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse

from ..config import MODEL_COLORS, MODEL_LABELS, REFERENCE_COLORS
from ..config import MODEL_NAMES as MODEL_ORDER
from ..evaluate import COORDS
from ..experiments.references import REFERENCE_LABELS
from .data import (
    calibration_data,
    chained_paths,
    distribution_data,
    loss_rows,
    motility_data,
    stride_table,
    stride_window,
)
from .evaluation import EvalSet

COLORS = {**MODEL_COLORS, **REFERENCE_COLORS}
UNITS = {"x": "m", "y": "m", "theta": "rad"}

_MARKERS = {"truth": "^", "phase": "o", "geometric": "o", "gbr": "D", "agbr": "D"}


def _frame(xy: np.ndarray, margin: float = 0.75) -> tuple[tuple[float, float], tuple[float, float]]:
    """Square x and y limits around a path (N, 2): centred on its bounding box, side (1 + 2 `margin`) × the
    box's larger side."""
    lo, hi = np.nanmin(xy, axis=0), np.nanmax(xy, axis=0)
    mid, half = (lo + hi) / 2, (0.5 + margin) * max(float(np.max(hi - lo)), 1e-3)
    return (mid[0] - half, mid[0] + half), (mid[1] - half, mid[1] + half)


def _inside(xy: np.ndarray, frame) -> bool:
    ok = np.isfinite(xy).all(axis=1)
    (x0, x1), (y0, y1) = frame
    return bool(np.all((xy[ok, 0] >= x0) & (xy[ok, 0] <= x1) & (xy[ok, 1] >= y0) & (xy[ok, 1] <= y1)))


def trajectory_figure(es: EvalSet, max_trials: int = 2, n_strides: int = 6) -> tuple[Figure, list[dict]]:
    """The paper's trajectory plot, one panel per test trial (at most `max_trials`): over `n_strides`
    consecutive strides, the measured body path (thick, triangles at every stride start: the same phase
    of each cycle) and each model's stride-by-stride prediction chained from the measured start (open
    markers at each predicted stride end). Returns the figure and `stride_table` (every stride; chained
    poses for the plotted windows)."""
    n = min(max_trials, len(es.trials))
    windows = {t: stride_window(es, t, n_strides) for t in range(n)}
    fig = Figure(figsize=(max(6.5, 5.2 * n), 4.8), layout="constrained")
    axes = fig.subplots(1, n, squeeze=False)[0]
    for t, ax in enumerate(axes):
        w = windows[t]
        p0 = es.predictions[es.models[0]][t]
        frame = None
        if len(w):
            starts = np.asarray(p0.stride_starts, int)
            a, b = starts[w[0]], starts[w[-1] + 1]
            marks = np.r_[starts[w], b - 1]
            ax.plot(p0.pose[a:b, 0], p0.pose[a:b, 1], color=COLORS["truth"], lw=3, alpha=0.5, label="measured")
            ax.plot(p0.pose[marks, 0], p0.pose[marks, 1], _MARKERS["truth"], color=COLORS["truth"], ms=6)
            frame = _frame(p0.pose[a:b, :2])
        for m in es.models:
            paths = chained_paths(es.predictions[m][t], w)
            if not len(paths) or not np.isfinite(paths).all():
                continue
            flat = np.concatenate([paths, np.full((len(paths), 1, 3), np.nan)], axis=1).reshape(-1, 3)
            out = frame is not None and not _inside(flat[:, :2], frame)
            label = label_of(m) + (" (leaves the frame)" if out else "")
            ax.plot(flat[:, 0], flat[:, 1], color=color_of(m), lw=1.4, label=label)
            ends = np.r_[paths[:1, 0], paths[:, -1]]
            ax.plot(ends[:, 0], ends[:, 1], _MARKERS.get(m, "s"), color=color_of(m), ms=5, mfc="none")
        if frame is not None:  # framed on the measured path, so one diverging model does not hide the rest
            ax.set_xlim(frame[0])
            ax.set_ylim(frame[1])
            ax.set_aspect("equal", adjustable="box")
        else:
            ax.set_aspect("equal", adjustable="datalim")
        span = f"strides {w[0]}–{w[-1]}" if len(w) else "no usable strides"
        name = Path(es.trials[t]).name
        ax.set_title(f"{name if len(name) <= 44 else '…' + name[-43:]}: {span}", fontsize=8)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(fontsize=7)
    fig.suptitle(f"{es.experiment} / {es.test_set}: measured path and chained per-stride predictions")
    return fig, stride_table(es, windows)


def distribution_figure(es: EvalSet) -> tuple[Figure, dict]:
    """Kernel-smoothed densities (scipy gaussian_kde, Scott's rule) of per-stride x, y, θ (top row) and of
    the residuals next to the truth-minus-its-mean (bottom row); the θ panel also shows every observed
    value as a tick, the medians as dashed lines and the truth's kernel width as a scale bar."""
    data = distribution_data(es)
    fig = Figure(figsize=(12, 6.4), layout="constrained")
    axes = fig.subplots(2, 3)
    for k, c in enumerate(COORDS):
        for row, key in enumerate(("values", "residuals")):
            ax, block = axes[row, k], data["coords"][c][key]
            grid = np.asarray(block["grid"])
            top = 0.0
            for name, d in block["sources"].items():
                col = COLORS.get(name.split()[0], None)
                label = name + (f" ({d['n_outside']} off-axis)" if d["n_outside"] else "")
                if d["density"] is None:
                    continue
                dens = np.asarray(d["density"])
                top = max(top, dens.max())
                if name.startswith("truth"):
                    ax.fill_between(grid, dens, color="0.8", label=label)
                else:
                    ax.plot(grid, dens, color=col, lw=1.3, label=label)
            if c == "theta" and key == "values" and top > 0:
                for j, (name, v) in enumerate(data["coords"][c]["observed"].items()):
                    if not len(v):
                        continue
                    col = COLORS.get(name, None)
                    ax.plot(v, np.full(len(v), -0.06 * top * (j + 1)), "|", color=col, ms=5, mew=0.8)
                    ax.axvline(np.median(v), color=col, ls="--", lw=0.9)
                bw = block["sources"]["truth"]["bandwidth"]
                if bw:
                    x0 = grid[0] + 0.05 * (grid[-1] - grid[0])
                    ax.plot([x0, x0 + bw], [0.92 * top] * 2, color="black", lw=3)
                    ax.text(x0, 0.95 * top, f"kernel σ = {bw:.3g} rad", fontsize=7, va="bottom")
                ax.set_ylim(-0.06 * top * (len(data["coords"][c]["observed"]) + 1), 1.08 * top)
            what = "per-stride" if key == "values" else "residual"
            ax.set_xlabel(f"{what} {c} ({UNITS[c]})")
            ax.set_ylabel("density")
            ax.tick_params(labelsize=7)
            ax.legend(fontsize=6)
    fig.suptitle(f"{es.experiment} / {es.test_set}: per-stride displacement (top) and residual (bottom) densities")
    return fig, data


#: the reference rows, in legend order: key → (line style, legend label); the last two use test data
REFERENCE_STYLE: dict[str, tuple[str, str]] = {
    "train_mean": ("-", "training mean stride (fair: training strides only)"),
    "ridge": ("-.", "per-stride ridge (fair: training strides only)"),
    "mean": ("--", "test-set mean (uses test data)"),
    "oracle": (":", "oracle: true v_b (uses test data)"),
}
#: fixed colours of the named variant rows: a lighter tint of the family's for the paper's recipes, a
#: colour of its own for the symmetry variant
VARIANT_COLORS: dict[str, str] = {
    "gbr:paper": "#98df8a",
    "agbr:paper": "#ff9896",
    "gbr:branching": "#bcbd22",
    "agbr:symmetry": "#e377c2",
}


def color_of(name: str) -> str | None:
    """The fixed colour of a model, variant row ("family:label") or reference; None lets matplotlib pick."""
    return COLORS.get(name) or VARIANT_COLORS.get(name)


def label_of(name: str) -> str:
    """A row's display name: the model label, the variant as "A-GBR (symmetry)", or the reference's."""
    family, sep, variant = name.partition(":")
    if sep and family in MODEL_LABELS:
        return f"{MODEL_LABELS[family]} ({variant})"
    return MODEL_LABELS.get(name) or REFERENCE_LABELS.get(name, name)


def loss_figure(summary: Mapping) -> tuple[Figure, list[dict]]:
    """Bar chart of the per-stride loss per experiment/test set and model (variant rows included); the
    reference rows (`REFERENCE_STYLE`) as horizontal lines over each group in their `REFERENCE_COLORS`, the
    legend saying which use test data (log axis when losses spread over more than 20×)."""
    rows = loss_rows(summary)
    groups = list(dict.fromkeys((r["experiment"], r["test_set"]) for r in rows))
    names = {r["model"] for r in rows}
    models = [m for m in MODEL_ORDER if m in names]
    models += sorted(names - set(models) - set(REFERENCE_STYLE))
    get = {(r["experiment"], r["test_set"], r["model"]): r["loss"] for r in rows}
    fig = Figure(figsize=(max(7.0, 0.45 * len(groups) * max(1, len(models)) + 3.5), 4.6), layout="constrained")
    ax = fig.subplots()
    w = 0.8 / max(1, len(models))
    vals = [v for v in get.values() if v is not None and np.isfinite(v) and v > 0]
    log = bool(vals) and max(vals) / min(vals) > 20
    for j, m in enumerate(models):
        xs = np.arange(len(groups)) - 0.4 + w * (j + 0.5)
        ys = np.array([get.get((g[0], g[1], m), np.nan) for g in groups], float)
        ax.bar(xs, np.nan_to_num(ys, nan=0.0), w, color=color_of(m), label=label_of(m), edgecolor="white", lw=0.5)
        for x, y in zip(xs, ys):
            if np.isfinite(y):
                ax.text(x, y, f"{y:.2f}", ha="center", va="bottom", fontsize=6, rotation=90 if len(models) > 4 else 0)
    for ref, (ls, label) in REFERENCE_STYLE.items():
        drawn = False
        for i, g in enumerate(groups):
            y = get.get((g[0], g[1], ref))
            if y is not None and np.isfinite(y) and (not log or y > 0):
                ax.hlines(
                    y,
                    i - 0.47,
                    i + 0.47,
                    colors=REFERENCE_COLORS[ref],
                    linestyles=ls,
                    lw=3.0 if ls == "-" else 1.8,
                    label=None if drawn else label,
                )
                drawn = True
    if log:
        ax.set_yscale("log")
    if vals:  # room above the tallest bar for its value label
        ax.set_ylim(top=max(vals) * (4.0 if log else 1.2))
    ax.set_xticks(np.arange(len(groups)), [f"{e}\n{t}" for e, t in groups])
    ax.set_xlim(-0.5, len(groups) - 0.5)
    ax.set_ylabel("per-stride loss (0 = perfect)")
    handles, labels = ax.get_legend_handles_labels()
    ax.legend(
        handles,
        labels,
        fontsize=7,
        loc="upper left",
        bbox_to_anchor=(1.0, 1.0),
        title="bars: models; lines: references",
        title_fontsize=7,
    )
    ax.set_title("Per-stride loss per experiment, test set and model")
    return fig, rows


def calibration_figure(summary: Mapping, sets) -> tuple[Figure, dict] | None:
    """Coverage of the nominal 50 % and 90 % central intervals (rows) per coordinate x, y, θ (groups) and
    model (bars), one column per held-out or extrapolation set (`data.calibration_data`); the nominal
    level as a black dashed line, ±5 points of it shaded. None when no model has covariances."""
    data = calibration_data(summary, sets)
    panels = data["panels"]
    if not panels:
        return None
    names = list(dict.fromkeys(m for p in panels for m in p["models"]))
    models = [m for m in MODEL_ORDER if m in names] + [m for m in names if m not in MODEL_ORDER]
    fig = Figure(figsize=(max(7.0, 2.6 * len(panels) + 1.8), 5.6), layout="constrained")
    axes = fig.subplots(len(data["levels"]), len(panels), squeeze=False, sharey="row")
    w = 0.8 / max(1, len(models))
    for r, level in enumerate(data["levels"]):
        key, nominal = f"{int(100 * level)}", 100 * level
        for c, panel in enumerate(panels):
            ax = axes[r, c]
            ax.axhspan(nominal - 5, nominal + 5, color="0.9", zorder=0)
            ax.axhline(nominal, color="black", ls="--", lw=1.0, zorder=1)
            for j, m in enumerate(models):
                got = panel["models"].get(m)
                if got is None:
                    continue
                xs = np.arange(3) - 0.4 + w * (j + 0.5)
                ax.bar(xs, 100 * np.asarray(got["coverage"][key]), w, color=color_of(m), label=label_of(m), zorder=2)
            ax.set_xticks(np.arange(3), ["x", "y", "θ"])
            ax.set_ylim(0, 100 if level < 0.75 else 105)
            ax.tick_params(labelsize=7)
            n = sorted({v["n_strides"] for v in panel["models"].values() if v.get("n_strides") is not None})
            if r == 0:
                kind = "held-out, training condition" if panel["kind"] == "held-out" else "extrapolation"
                strides = (
                    f"{n[0]} strides" if len(n) == 1 else "strides " + "–".join(map(str, (n[0], n[-1]))) if n else ""
                )
                ax.set_title(f"{panel['experiment']} / {panel['set']}\n({kind}; {strides})", fontsize=8)
            if c == 0:
                ax.set_ylabel(f"coverage of the {nominal:.0f} % interval (%)", fontsize=8)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    for ax in axes.flat:  # a model missing from the first panel still gets its legend entry
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(
        handles,
        labels,
        loc="outside right upper",
        fontsize=7,
        title="dashed: nominal;\ngrey: ±5 points",
        title_fontsize=7,
    )
    title = "Calibration: share of strides whose truth lies in the predicted interval, per coordinate"
    if not any(p["kind"] == "held-out" for p in panels):
        title += "\n(no held-out coverage of the training condition in this evaluation: extrapolation sets only)"
    fig.suptitle(title)
    return fig, data


def branching_figure(data: Mapping[str, Any]) -> tuple[Figure, Mapping[str, Any]]:
    """The illustrative example from its figure data (`experiments.branching.branching_example`).
    Left: samples, 2σ component ellipses and GBR started on each branch; right: classic GMR."""
    d = data
    fig = Figure(figsize=(10, 4.2), layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    xp = np.asarray(d["x_path"])
    for ax in axes:
        ax.plot(d["samples"]["x"], d["samples"]["y"], ".", color="0.7", ms=2, label="samples")
        for b in ("branch_plus", "branch_minus"):
            ax.plot(xp, d[b], color="black", ls=":", lw=1, label="true branches" if b == "branch_plus" else None)
        ax.set_xlabel("x")
        ax.set_xlim(-1.7, 1.7)
    for mu, cov in zip(np.asarray(d["means"]), np.asarray(d["covariances"])):
        ev, vec = np.linalg.eigh(cov)
        ang = np.degrees(np.arctan2(vec[1, -1], vec[0, -1]))
        axes[0].add_patch(
            Ellipse(
                mu, *(4 * np.sqrt(np.maximum(ev[::-1], 0))), angle=ang, fill=False, color="tab:blue", lw=0.8, alpha=0.7
            )
        )
    e = d["errors"]
    axes[0].plot(xp, d["gbr_plus"], color="tab:red", lw=2, label=f"GBR from + branch (max err {e['gbr_plus']:.3f})")
    axes[0].plot(xp, d["gbr_minus"], color="tab:green", lw=2, label=f"GBR from − branch (max err {e['gbr_minus']:.3f})")
    axes[1].plot(
        xp,
        d["classic"],
        color="tab:purple",
        lw=2,
        label=f"classic GMR (max err {max(e['classic_plus'], e['classic_minus']):.3f})",
    )
    axes[0].set_title(f"GBR, K = {d['params']['n_components']} (ellipses: 2σ)")
    axes[1].set_title("classic GMR (weights from x alone)")
    axes[0].set_ylabel("y")
    for ax in axes:
        ax.legend(fontsize=7, loc="lower center")
    return fig, d


def motility_figure(es: EvalSet, max_points: int = 3000) -> tuple[Figure, dict] | None:
    """Predicted (one step, observed inputs) vs true v_b per model (rows) and component (columns), with
    the identity line; at most `max_points` evenly spaced frames drawn per panel, all frames scored."""
    data = motility_data(es)
    if data is None:
        return None
    tv = np.concatenate(es.truth_v_body)
    labels = ("v_x (m/s)", "v_y (m/s)", "ω (rad/s)")
    fig = Figure(figsize=(10, 2.7 * len(es.models) + 0.5), layout="constrained")
    axes = fig.subplots(len(es.models), 3, squeeze=False)
    for r, m in enumerate(es.models):
        v1 = np.concatenate([p.v_onestep for p in es.predictions[m]])
        ok = np.flatnonzero(np.isfinite(v1).all(axis=1) & np.isfinite(tv).all(axis=1))
        ok = ok[:: max(1, len(ok) // max_points)]
        for k in range(3):
            ax = axes[r, k]
            ax.plot(tv[ok, k], v1[ok, k], ".", ms=1.5, alpha=0.4, color=color_of(m), rasterized=True)
            lo, hi = np.percentile(tv[ok, k], [0.5, 99.5]) if len(ok) else (0.0, 1.0)
            ax.plot([lo, hi], [lo, hi], color="black", lw=0.8)
            ax.set_xlim(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo))
            ax.set_ylim(lo - 0.3 * (hi - lo), hi + 0.3 * (hi - lo))
            ax.set_title(f"{m}: RMS/std = {data['models'][m]['error'][k]:.3f}", fontsize=8)
            ax.set_xlabel(f"true {labels[k]}", fontsize=8)
            ax.set_ylabel(f"predicted {labels[k]}", fontsize=8)
            ax.tick_params(labelsize=7)
    fig.suptitle(f"{es.experiment} / {es.test_set}: motility map, predicted vs true v_b on test frames")
    return fig, data


# ---- the real runner (experiments.real_runner's summary) ------------------------------------------------

#: the runner's speeds: colour and marker (the training speed neutral)
SPEED_STYLE: dict[str, tuple[str, str]] = {"2.5": ("#4575b4", "o"), "3.5": ("#737373", "s"), "4.5": ("#d73027", "^")}


def _runner_rows(summary: Mapping) -> list[str]:
    rows = list(summary["strides"][summary["train"]])
    return [r for r in rows if r not in REFERENCE_STYLE] + [r for r in rows if r == "ridge"]


def _lengths(rec: Mapping) -> tuple[np.ndarray, np.ndarray]:
    t, p = np.asarray(rec["true"], float).reshape(-1, 3), np.asarray(rec["pred"], float).reshape(-1, 3)
    return np.hypot(t[:, 0], t[:, 1]), np.hypot(p[:, 0], p[:, 1])


def runner_stride_length_figure(summary: Mapping) -> tuple[Figure, dict]:
    """The real runner: per model (panels), predicted vs true stride length of every stride at each speed
    (colours; big markers the means), the identity line and the training mean stride length (the
    `train_mean` reference's prediction). Titles give the fraction of the speed change captured with its
    bootstrap interval."""
    rows = _runner_rows(summary)
    speeds = list(summary["strides"])
    base = float(summary["train_stride_length"])
    ncol = min(3, len(rows))
    nrow = -(-len(rows) // ncol)
    fig = Figure(figsize=(3.6 * ncol + 0.6, 3.5 * nrow + 0.6), layout="constrained")
    axes = fig.subplots(nrow, ncol, squeeze=False, sharex=True, sharey=True)
    data: dict[str, Any] = {"train_stride_length": base, "rows": {}}
    every = [v for s in speeds for r in rows for v in np.concatenate(_lengths(summary["strides"][s][r]))]
    lo, hi = (min(every), max(every)) if every else (0.0, 1.0)
    pad = 0.06 * (hi - lo)
    lim = (lo - pad, hi + pad)
    for ax, row in zip(axes.flat, rows):
        ax.plot(lim, lim, color="black", lw=0.8, label="identity (perfect)")
        ax.axhline(base, color=REFERENCE_COLORS["train_mean"], lw=1.6, ls="-", label="training mean stride")
        data["rows"][row] = {}
        for s in speeds:
            lt, lp = _lengths(summary["strides"][s][row])
            col, mk = SPEED_STYLE.get(s, ("0.4", "o"))
            tag = " (train)" if s == summary["train"] else ""
            ax.plot(lt, lp, mk, color=col, ms=3.5, alpha=0.55, mfc="none", mew=0.8, label=f"{s} m/s{tag}")
            if len(lt):
                ax.plot(lt.mean(), lp.mean(), mk, color=col, ms=10, mec="black", mew=1.0)
            data["rows"][row][s] = {"true": lt.tolist(), "pred": lp.tolist()}
        caps = []
        for s in summary["tests"]:
            r = summary["test_speeds"][s].get(row, {})
            if "captured" in r:
                ci = r.get("captured_ci")
                caps.append(
                    f"{s}: {100 * r['captured']:.0f} %" + (f" [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]" if ci else "")
                )
        ax.set_title(f"{label_of(row)}\ncaptured {'; '.join(caps)}", fontsize=8, color=color_of(row) or "black")
        ax.set_xlim(lim)
        ax.set_ylim(lim)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("true stride length (m)", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("predicted stride length (m)", fontsize=8)
    for ax in list(axes.flat)[len(rows) :]:
        ax.set_visible(False)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize=7, title="big markers: means", title_fontsize=7)
    fig.suptitle(
        f"Real runner, trained at {summary['train']} m/s: predicted vs true stride length of each stride", fontsize=10
    )
    return fig, data


def runner_residual_figure(summary: Mapping) -> tuple[Figure, dict]:
    """The real runner's per-stride residuals (prediction − truth) of x, y, θ (rows) at each speed
    (columns) against the stride's start time, one line per model in its colour, the training mean
    stride's (the fair reference) dashed."""
    rows = _runner_rows(summary)
    rows = [r for r in rows if r != "ridge"] + ["train_mean"]
    speeds = list(summary["strides"])
    fig = Figure(figsize=(4.2 * len(speeds) + 1.8, 7.2), layout="constrained")
    axes = fig.subplots(3, len(speeds), squeeze=False, sharey="row")
    data: dict[str, Any] = {}
    for c, s in enumerate(speeds):
        data[s] = {}
        for row in rows:
            rec = summary["strides"][s].get(row)
            if rec is None:
                continue
            t = np.asarray(rec["t_start"], float)
            res = np.asarray(rec["pred"], float).reshape(-1, 3) - np.asarray(rec["true"], float).reshape(-1, 3)
            data[s][row] = {"stride": rec["stride"], "t_start": t.tolist(), "residual": res.tolist()}
            # no line across strides left out (a stride spanning a marker gap): a NaN point breaks it
            cut = np.flatnonzero(np.diff(np.asarray(rec["stride"], int)) > 1) + 1
            t, res = np.insert(t, cut, np.nan), np.insert(res, cut, np.nan, axis=0)
            ref = row in REFERENCE_STYLE
            for k in range(3):
                axes[k, c].plot(
                    t,
                    res[:, k],
                    "--" if ref else "-",
                    marker=".",
                    ms=3,
                    lw=1.6 if ref else 1.0,
                    color=color_of(row),
                    label=label_of(row),
                )
        tag = " (training trial, in-sample)" if s == summary["train"] else " (test)"
        axes[0, c].set_title(f"{s} m/s{tag}", fontsize=9)
        axes[-1, c].set_xlabel("stride start (s)", fontsize=8)
    for k, c in enumerate(COORDS):
        axes[k, 0].set_ylabel(f"residual {c} ({UNITS[c]})", fontsize=8)
        for ax in axes[k]:
            ax.axhline(0, color="black", lw=0.7)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize=7)
    fig.suptitle(
        "Real runner: per-stride residuals, prediction − measured displacement (stride-start frame)", fontsize=10
    )
    return fig, data
