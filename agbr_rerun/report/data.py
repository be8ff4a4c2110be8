"""Figure data: the numbers each report figure is drawn from, computed from an `Evaluation`'s test sets
and the experiment summary. Every figure saves its data beside its PNG (CSV or JSON)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy.stats import gaussian_kde

from ..evaluate import COORDS, interval_coverage
from ..pipeline import TrialPrediction
from ..se2 import compose, integrate_body_velocity, stride_batch
from .evaluation import EvalSet, experiment_summary

# ---- per-stride geometry ------------------------------------------------------------------------


def _local_paths(pred: TrialPrediction, idx: np.ndarray) -> np.ndarray:
    """Paths (len(idx), L+1, 3) of strides `idx` integrated from the identity with the model's
    free-running v_rollout; shorter strides are padded by repeating their end pose."""
    if not len(idx):
        return np.zeros((0, 1, 3))
    seg = stride_batch(pred.stride_starts, idx).gather(pred.v_rollout, fill=0.0)
    return integrate_body_velocity(seg, _dt(pred))  # zero padding integrates to nothing


def _dt(pred: TrialPrediction) -> float:
    return float(np.median(np.diff(pred.times)))


def _usable(p: TrialPrediction) -> np.ndarray:
    starts = np.asarray(p.stride_starts, int)
    ok = np.isfinite(p.disp_true).all(axis=1) & np.isfinite(p.disp_pred).all(axis=1)
    if p.stride_valid is not None:
        ok &= np.asarray(p.stride_valid, bool)
    return ok & np.isfinite(p.pose[starts[:-1]]).all(axis=1)


def stride_window(es: EvalSet, trial: int, n_strides: int) -> np.ndarray:
    """Indices of the first run of `n_strides` consecutive strides every model predicts in `trial`
    (the longest run when none is that long); a model that predicts no stride at all is left out."""
    usable = [u for u in (_usable(es.predictions[m][trial]) for m in es.models) if u.any()]
    ok = np.logical_and.reduce(usable) if usable else np.zeros(0, bool)
    best, run = np.zeros(0, int), []
    for i, good in enumerate(np.r_[ok, False]):
        if good:
            run.append(i)
            if len(run) == n_strides:
                return np.asarray(run)
        else:
            best, run = (np.asarray(run) if len(run) > len(best) else best), []
    return best


def chained_paths(pred: TrialPrediction, window: np.ndarray) -> np.ndarray:
    """The model's dead-reckoned path over consecutive strides `window`: stride k's free-running path
    starts where the model's prediction of stride k−1 ended; the first starts at the measured pose.
    → (len(window), L+1, 3) world poses."""
    local = _local_paths(pred, window)
    if not len(window):
        return local
    g = np.empty((len(window), 3))
    g[0] = pred.pose[pred.stride_starts[window[0]]]
    for k in range(1, len(window)):  # a handful of strides; each step needs the previous pose
        g[k] = compose(g[k - 1], pred.disp_pred[window[k - 1]])
    return compose(g[:, None], local)


def stride_table(es: EvalSet, windows: Mapping[int, np.ndarray] | None = None) -> list[dict]:
    """Rows per (trial, model, usable stride): start pose (world, measured), true and predicted
    displacement (stride-start frame), predicted end pose from the measured start = start ∘ predicted
    displacement, and, for strides in the trial's plotted window, the dead-reckoned (chained) end pose."""
    rows = []
    windows = windows or {}
    for model in es.models:
        for t, (trial, p) in enumerate(zip(es.trials, es.predictions[model])):
            starts = np.asarray(p.stride_starts, int)
            i = np.flatnonzero(_usable(p))
            g0 = p.pose[starts[i]]
            end = compose(g0, p.disp_pred[i])
            chain = np.full((len(i), 3), np.nan)
            w = np.asarray(windows.get(t, np.zeros(0, int)), int)
            if len(w) and np.isin(w, i).all():
                chain[np.searchsorted(i, w)] = chained_paths(p, w)[:, -1]
            cols = {
                "start_frame": starts[i],
                "t_start": p.times[starts[i]],
                "phase_start": p.phase[starts[i]],
                **{f"start_{c}": g0[:, k] for k, c in enumerate(COORDS)},
                **{f"true_{c}": p.disp_true[i, k] for k, c in enumerate(COORDS)},
                **{f"pred_{c}": p.disp_pred[i, k] for k, c in enumerate(COORDS)},
                **{f"end_{c}": end[:, k] for k, c in enumerate(COORDS)},
                **{f"chain_{c}": chain[:, k] for k, c in enumerate(COORDS)},
            }
            for j, s in enumerate(i):
                rows.append(
                    {
                        "experiment": es.experiment,
                        "test_set": es.test_set,
                        "trial": trial,
                        "model": model,
                        "stride": int(s),
                        **{k: float(v[j]) for k, v in cols.items()},
                    }
                )
    return rows


# ---- per-stride distributions -----------------------------------------------------------------


def _kde_block(samples: Mapping[str, np.ndarray], n_grid: int = 256) -> dict:
    """Scott-bandwidth KDEs of each sample on one grid spanning their pooled 1–99 % range (+25 %)."""
    pooled = np.concatenate([v for v in samples.values() if len(v)]) if samples else np.zeros(0)
    if not len(pooled):
        return {"grid": [], "sources": {}}
    lo, hi = np.percentile(pooled, [1, 99])
    pad = 0.25 * max(hi - lo, 1e-12)
    grid = np.linspace(lo - pad, hi + pad, n_grid)
    out = {"grid": grid.tolist(), "sources": {}}
    for name, v in samples.items():
        d: dict[str, Any] = {
            "n": len(v),
            "median": float(np.median(v)) if len(v) else None,
            "n_outside": int(((v < grid[0]) | (v > grid[-1])).sum()),
            "bandwidth": None,
            "density": None,
        }
        try:
            kde = gaussian_kde(v)
        except (np.linalg.LinAlgError, ValueError):
            pass  # fewer than two distinct values: no density, the median and count still stand
        else:
            d["bandwidth"] = float(np.sqrt(kde.covariance[0, 0]))
            d["density"] = kde(grid).tolist()
        out["sources"][name] = d
    return out


def distribution_data(es: EvalSet) -> dict:
    """Per coordinate: KDEs of the per-stride displacement of the truth and each model (`values`) and of
    the truth minus its mean and each model's residual (`residuals`). Strides where a model has no
    prediction are dropped for that model only; the truth uses the first model's valid strides."""
    pred = {m: np.concatenate([p.disp_pred for p in es.predictions[m]]) for m in es.models}
    true = {m: np.concatenate([p.disp_true for p in es.predictions[m]]) for m in es.models}
    t0 = true[es.models[0]]
    t0 = t0[np.isfinite(t0).all(axis=1)]
    out = {"experiment": es.experiment, "test_set": es.test_set, "coords": {}}
    for k, c in enumerate(COORDS):
        vals = {"truth": t0[:, k]}
        res = {"truth - mean": t0[:, k] - t0[:, k].mean()}
        for m in es.models:
            ok = np.isfinite(pred[m]).all(axis=1) & np.isfinite(true[m]).all(axis=1)
            vals[m] = pred[m][ok, k]
            res[m] = pred[m][ok, k] - true[m][ok, k]
        out["coords"][c] = {
            "values": _kde_block(vals),
            "residuals": _kde_block(res),
            "observed": {m: v.tolist() for m, v in vals.items()},
        }
    return out


def loss_rows(summary: Mapping) -> list[dict]:
    """Flat loss table rows (experiment, test_set, model, loss, rms_x, rms_y, rms_theta, n_strides,
    map_error) from an experiment summary."""
    keys = ("loss", "rms_x", "rms_y", "rms_theta", "n_strides", "map_error")
    return [
        {"experiment": exp, "test_set": ts, "model": model, **{k: r.get(k) for k in keys}}
        for exp, e in experiment_summary(summary)["experiments"].items()
        for ts, models in e["test_sets"].items()
        for model, r in models.items()
    ]


def motility_data(es: EvalSet) -> dict | None:
    """One-step predicted vs true v_b on the test frames per model: RMS, true std and their ratio per
    component (as `map_error_*` of the summary) and `map_error` (their mean); None without ground truth."""
    if not es.truth_v_body or any(v is None for v in es.truth_v_body):
        return None
    tv = np.concatenate(es.truth_v_body)
    out: dict[str, Any] = {
        "experiment": es.experiment,
        "test_set": es.test_set,
        "components": ["vx", "vy", "omega"],
        "models": {},
    }
    for m in es.models:
        v1 = np.concatenate([p.v_onestep for p in es.predictions[m]])
        ok = np.isfinite(v1).all(axis=1) & np.isfinite(tv).all(axis=1)
        rms = np.sqrt(np.mean((v1[ok] - tv[ok]) ** 2, axis=0))
        sd = tv[ok].std(axis=0)
        out["models"][m] = {
            "n_frames": int(ok.sum()),
            "rms": rms.tolist(),
            "truth_std": sd.tolist(),
            "error": (rms / sd).tolist(),
            "map_error": float(np.mean(rms / sd)),
        }
    return out


# ---- calibration of the per-stride intervals -------------------------------------------------------

#: the nominal central-interval levels of the calibration figure
LEVELS: tuple[float, ...] = (0.5, 0.9)
#: where a summary experiment carries held-out coverage of the training condition: `held_out` →
#: {model: row with `coverage_<level %>_<coord>` keys and `n_strides`}
HELD_OUT_KEY = "held_out"


def _coverage_keys(row: Mapping) -> dict[str, list[float]] | None:
    got = {f"{int(100 * lv)}": [row.get(f"coverage_{int(100 * lv)}_{c}") for c in COORDS] for lv in LEVELS}
    return got if all(v is not None for vs in got.values() for v in vs) else None


def calibration_data(summary: Mapping, sets: Sequence[EvalSet]) -> dict:
    """Coverage of the nominal `LEVELS` central intervals pred ± z σ per coordinate (x, y, θ) and model.

    Extrapolation sets: computed here from each test stride's predicted covariance (`disp_cov` of the
    evaluation file, `evaluate.interval_coverage`). Held-out strides of the training condition: read from
    the summary (`HELD_OUT_KEY` of each experiment) when the run computed them. Returns {"levels",
    "coords", "panels": [{"experiment", "set", "kind" ("held-out" | "extrapolation"), "models": {model:
    {"coverage": {"50": [x, y, θ], "90": [...]}, "n_strides"}}}]}; a model without covariances is left out."""
    panels = []
    exps = experiment_summary(summary)["experiments"]
    for exp, e in exps.items():
        held = e.get(HELD_OUT_KEY) or {}
        models = {}
        for m, row in held.items():
            cov = _coverage_keys(row)
            if cov is not None:
                models[m] = {"coverage": cov, "n_strides": row.get("n_strides")}
        if models:
            panels.append({"experiment": exp, "set": "held-out training", "kind": "held-out", "models": models})
    for es in sets:
        models = {}
        for m in es.models:
            ps = es.predictions[m]
            if any(p.disp_cov is None for p in ps):
                continue
            P, C, T = (np.concatenate([getattr(p, f) for p in ps]) for f in ("disp_pred", "disp_cov", "disp_true"))
            ok = np.isfinite(P).all(axis=1) & np.isfinite(T).all(axis=1) & np.isfinite(C).all(axis=(1, 2))
            if not ok.any():
                continue
            cov = interval_coverage(P[ok], C[ok], T[ok], LEVELS)
            levels = {f"{int(100 * lv)}": cov[lv].tolist() for lv in LEVELS}
            models[m] = {"coverage": levels, "n_strides": int(ok.sum())}
        if models:
            panels.append({"experiment": es.experiment, "set": es.test_set, "kind": "extrapolation", "models": models})
    return {"levels": list(LEVELS), "coords": list(COORDS), "panels": panels}
