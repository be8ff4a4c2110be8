"""The report's figures, drawn with matplotlib's object API (`Figure`, no pyplot, no display): each
function returns the figure and the data it was drawn from (`data`)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse

from ..config import MODEL_COLORS, REFERENCE_COLORS
from ..config import MODEL_NAMES as MODEL_ORDER
from ..evaluate import COORDS
from .data import chained_paths, distribution_data, loss_rows, motility_data, stride_table, stride_window
from .evaluation import EvalSet

COLORS = {**MODEL_COLORS, **REFERENCE_COLORS}
UNITS = {"x": "m", "y": "m", "theta": "rad"}

_MARKERS = {"truth": "^", "phase": "o", "geometric": "o", "gbr": "D", "agbr": "D"}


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
        if len(w):
            starts = np.asarray(p0.stride_starts, int)
            a, b = starts[w[0]], starts[w[-1] + 1]
            marks = np.r_[starts[w], b - 1]
            ax.plot(p0.pose[a:b, 0], p0.pose[a:b, 1], color=COLORS["truth"], lw=3, alpha=0.5, label="measured")
            ax.plot(p0.pose[marks, 0], p0.pose[marks, 1], _MARKERS["truth"], color=COLORS["truth"], ms=6)
        for m in es.models:
            paths = chained_paths(es.predictions[m][t], w)
            if not len(paths) or not np.isfinite(paths).all():
                continue
            flat = np.concatenate([paths, np.full((len(paths), 1, 3), np.nan)], axis=1).reshape(-1, 3)
            ax.plot(flat[:, 0], flat[:, 1], color=COLORS.get(m), lw=1.4, label=m)
            ends = np.r_[paths[:1, 0], paths[:, -1]]
            ax.plot(ends[:, 0], ends[:, 1], _MARKERS.get(m, "s"), color=COLORS.get(m), ms=5, mfc="none")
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


def loss_figure(summary: Mapping) -> tuple[Figure, list[dict]]:
    """Bar chart of the per-stride loss per experiment/test set and model; the `mean` (2.12) and
    `oracle` reference rows as dashed and dotted lines over each group (log axis when losses spread
    over more than 20×)."""
    rows = loss_rows(summary)
    groups = list(dict.fromkeys((r["experiment"], r["test_set"]) for r in rows))
    models = [m for m in MODEL_ORDER if any(r["model"] == m for r in rows)]
    models += sorted({r["model"] for r in rows} - set(models) - {"mean", "oracle"})
    get = {(r["experiment"], r["test_set"], r["model"]): r["loss"] for r in rows}
    fig = Figure(figsize=(max(6.0, 1.6 * len(groups) * max(1, len(models)) / 2), 4.2), layout="constrained")
    ax = fig.subplots()
    w = 0.8 / max(1, len(models))
    vals = [v for v in get.values() if v is not None and np.isfinite(v) and v > 0]
    log = bool(vals) and max(vals) / min(vals) > 20
    for j, m in enumerate(models):
        xs = np.arange(len(groups)) - 0.4 + w * (j + 0.5)
        ys = np.array([get.get((g[0], g[1], m), np.nan) for g in groups], float)
        ax.bar(xs, np.nan_to_num(ys, nan=0.0), w, color=COLORS.get(m), label=m)
        for x, y in zip(xs, ys):
            if np.isfinite(y):
                ax.text(x, y, f"{y:.2f}", ha="center", va="bottom", fontsize=6, rotation=90 if len(models) > 4 else 0)
    for ref, ls in (("mean", "--"), ("oracle", ":")):
        for i, g in enumerate(groups):
            y = get.get((g[0], g[1], ref))
            if y is not None and np.isfinite(y):
                ax.hlines(
                    y, i - 0.45, i + 0.45, colors=COLORS[ref], linestyles=ls, lw=1.5, label=ref if i == 0 else None
                )
    if log:
        ax.set_yscale("log")
    ax.set_xticks(np.arange(len(groups)), [f"{e}\n{t}" for e, t in groups])
    ax.set_ylabel("per-stride loss (0 = perfect)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title("Per-stride loss per experiment, test set and model")
    return fig, rows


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
            ax.plot(tv[ok, k], v1[ok, k], ".", ms=1.5, alpha=0.4, color=COLORS.get(m), rasterized=True)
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
