"""Figures and a markdown report from an evaluation (`agbr report`, the end of `agbr demo`).

An evaluation is every test trial's `TrialPrediction` per experiment, test set and model, plus the
experiment summary and (synthetic data) the true v_b; `Evaluation.save` keeps it as `evaluation.npz`
beside `summary.json` (arrays + JSON metadata, no pickle). `write_report` draws the paper's figures from
it with matplotlib's object API on the Agg canvas (no display, the global backend is left alone), saves
each figure's data beside it (CSV or JSON) and writes `report.md` embedding them with captions.
"""
from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse
from scipy.stats import gaussian_kde

from .atomic import atomic_open, atomic_path
from .config import MODEL_NAMES as MODEL_ORDER
from .errors import AgbrError, MocapFormatError
from .npz import npz_problem
from .evaluate import COORDS
from .se2 import compose, integrate_body_velocity, reexpress, stride_batch
from .pipeline import TrialPrediction

EVALUATION_FILE = "evaluation.npz"
FORMAT_VERSION = 2
COLORS = {"truth": "black", "phase": "tab:blue", "geometric": "tab:orange", "gbr": "tab:green",
          "agbr": "tab:red", "mean": "0.45", "oracle": "tab:purple"}
UNITS = {"x": "m", "y": "m", "theta": "rad"}
_FRAME_FIELDS = ("times", "pose", "v_body", "phase", "v_onestep", "v_rollout")
_STRIDE_FIELDS = ("stride_starts", "disp_true", "disp_pred", "stride_valid")


@dataclass
class EvalSet:
    """One test set of one experiment: trial names, true v_b per trial (None without ground truth) and
    the predictions {model: [TrialPrediction per trial]} in the same trial order."""

    experiment: str
    test_set: str
    trials: list[str]
    truth_v_body: list[np.ndarray | None]
    predictions: dict[str, list[TrialPrediction]] = field(default_factory=dict)

    @property
    def models(self) -> list[str]:
        return sorted(self.predictions, key=lambda m: (MODEL_ORDER + (m,)).index(m))


@dataclass
class Evaluation:
    """Experiment `summary` (as `run_experiments` returns it) and its test sets {(experiment, test set)}."""

    summary: dict[str, Any]
    sets: dict[tuple[str, str], EvalSet] = field(default_factory=dict)

    @classmethod
    def from_result(cls, result, recordings_dir: str | os.PathLike[str] | None = None) -> "Evaluation":
        """From an `experiments.ExperimentResult`; the true v_b comes from the manifest's `.truth.npz`
        files in `recordings_dir` (default: the summary's `recordings`), matched in manifest order."""
        from .experiments import load_manifest

        root = Path(recordings_dir if recordings_dir is not None else result.summary.get("recordings", "recordings"))
        entries = load_manifest(root)
        ev = cls(result.summary)
        for (exp, ts, model), preds in result.predictions.items():
            if (exp, ts) not in ev.sets:
                tests = [e for e in entries if e["experiment"] == exp and e["split"] == "test" and str(e["test_set"]) == ts]
                if len(tests) != len(preds):
                    raise MocapFormatError(root / "manifest.json", f"{exp}/{ts}: {len(tests)} test entries but "
                                                                   f"{len(preds)} predictions (manifest changed?)")
                truth = [_truth_v_body(root, e, p.pose) for e, p in zip(tests, preds)]
                ev.sets[(exp, ts)] = EvalSet(exp, ts, [e["file"] for e in tests], truth)
            ev.sets[(exp, ts)].predictions[model] = list(preds)
        return ev

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write all arrays and the JSON metadata to one compressed `.npz` (atomic, no pickle)."""
        arrays: dict[str, np.ndarray] = {}
        sets = []
        for (exp, ts), s in self.sets.items():
            absent = {m: sorted({n for p in ps for n in _FRAME_FIELDS + _STRIDE_FIELDS + ("guard_fired",)
                                 if getattr(p, n) is None}) for m, ps in s.predictions.items()}
            sets.append({"experiment": exp, "test_set": ts, "trials": s.trials, "models": s.models,
                         "truth": [v is not None for v in s.truth_v_body], "absent": absent})
            for i, v in enumerate(s.truth_v_body):
                if v is not None:
                    arrays[f"{exp}|{ts}|{i}|truth_v_body"] = v
            for model, preds in s.predictions.items():
                for i, p in enumerate(preds):
                    for name in _FRAME_FIELDS + _STRIDE_FIELDS + ("guard_fired",):
                        if name in absent[model]:
                            continue
                        value, shared = np.asarray(getattr(p, name)), f"{exp}|{ts}|{i}|@{name}"
                        if shared not in arrays:  # the first model's copy; the models share kinematics
                            arrays[shared] = value
                        elif not np.array_equal(arrays[shared], value, equal_nan=value.dtype.kind == "f"):
                            arrays[f"{exp}|{ts}|{i}|{model}|{name}"] = value
        meta = {"format": "agbr-evaluation", "version": FORMAT_VERSION, "summary": self.summary, "sets": sets}
        arrays["__meta__"] = np.array(json.dumps(meta, default=_json_default))
        with atomic_open(path, "wb") as fh:
            np.savez_compressed(fh, **arrays)
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> "Evaluation":
        """Read an `evaluation.npz` written by `save` (MocapFormatError for anything else)."""
        try:
            if problem := npz_problem(path):
                raise MocapFormatError(path, f"not an agbr evaluation file ({problem})")
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["__meta__"]))
                if meta.get("format") != "agbr-evaluation" or meta.get("version") != FORMAT_VERSION:
                    raise MocapFormatError(path, f"not an agbr evaluation file of version {FORMAT_VERSION}")
                ev = cls(meta["summary"])
                for s in meta["sets"]:
                    exp, ts = s["experiment"], s["test_set"]
                    truth = [z[f"{exp}|{ts}|{i}|truth_v_body"] if has else None for i, has in enumerate(s["truth"])]
                    es = ev.sets[(exp, ts)] = EvalSet(exp, ts, list(s["trials"]), truth)
                    for model in s["models"]:
                        es.predictions[model] = [_prediction(z, f"{exp}|{ts}|{i}|{model}|", model, s["absent"][model])
                                                 for i in range(len(s["trials"]))]
        except (OSError, ValueError, KeyError) as exc:
            if isinstance(exc, MocapFormatError):
                raise
            raise MocapFormatError(path, f"cannot read the evaluation ({type(exc).__name__}: {exc})") from exc
        return ev


def _prediction(z, prefix: str, model: str, absent: Sequence[str]) -> TrialPrediction:
    """A model's fields of one trial: its own array where it differs from the shared one, else shared."""
    shared = prefix.rsplit("|", 2)[0] + "|@"
    get = {name: None if name in absent else z[prefix + name] if prefix + name in z.files else z[shared + name]
           for name in _FRAME_FIELDS + _STRIDE_FIELDS + ("guard_fired",)}
    return TrialPrediction(model_name=model, weights=None, **get)


def _truth_v_body(root: Path, entry: dict, pose: np.ndarray) -> np.ndarray | None:
    """True v_b (T, 3) expressed in the measured body frame (`pose` (T, 3), as the summary's map error
    and `experiments.oracle_velocity`: a marker-based frame sits at a fixed offset from the simulator's)."""
    from .synth.truth import GroundTruth

    if not entry.get("truth"):
        return None  # recorded data: no ground truth
    path = root / entry["truth"]
    truth = GroundTruth.load(path)
    if truth.v_body.shape != (len(pose), 3):
        raise MocapFormatError(path, f"true v_body has shape {truth.v_body.shape}, the trial has {len(pose)} frames")
    return reexpress(truth.v_body, truth.pose, pose)


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def experiment_summary(summary: Mapping) -> dict:
    """The `run_experiments` summary inside a demo `summary.json` (its `details`) or the summary itself."""
    s = summary.get("details", summary)
    if not isinstance(s.get("experiments"), Mapping) or not all("test_sets" in e for e in s["experiments"].values()):
        raise AgbrError("not an experiment summary: no experiments → test_sets table")
    return dict(s)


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
            cols = {"start_frame": starts[i], "t_start": p.times[starts[i]], "phase_start": p.phase[starts[i]],
                    **{f"start_{c}": g0[:, k] for k, c in enumerate(COORDS)},
                    **{f"true_{c}": p.disp_true[i, k] for k, c in enumerate(COORDS)},
                    **{f"pred_{c}": p.disp_pred[i, k] for k, c in enumerate(COORDS)},
                    **{f"end_{c}": end[:, k] for k, c in enumerate(COORDS)},
                    **{f"chain_{c}": chain[:, k] for k, c in enumerate(COORDS)}}
            for j, s in enumerate(i):
                rows.append({"experiment": es.experiment, "test_set": es.test_set, "trial": trial, "model": model,
                             "stride": int(s), **{k: float(v[j]) for k, v in cols.items()}})
    return rows


# ---- figures ---------------------------------------------------------------------------------------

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
        d: dict[str, Any] = {"n": int(len(v)), "median": float(np.median(v)) if len(v) else None,
                             "n_outside": int(((v < grid[0]) | (v > grid[-1])).sum()), "bandwidth": None,
                             "density": None}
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
        out["coords"][c] = {"values": _kde_block(vals), "residuals": _kde_block(res),
                            "observed": {m: v.tolist() for m, v in vals.items()}}
    return out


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


def loss_rows(summary: Mapping) -> list[dict]:
    """Flat loss table rows (experiment, test_set, model, loss, rms_x, rms_y, rms_theta, n_strides,
    map_error) from an experiment summary."""
    keys = ("loss", "rms_x", "rms_y", "rms_theta", "n_strides", "map_error")
    return [{"experiment": exp, "test_set": ts, "model": model, **{k: r.get(k) for k in keys}}
            for exp, e in experiment_summary(summary)["experiments"].items()
            for ts, models in e["test_sets"].items() for model, r in models.items()]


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
                ax.hlines(y, i - 0.45, i + 0.45, colors=COLORS[ref], linestyles=ls, lw=1.5, label=ref if i == 0 else None)
    if log:
        ax.set_yscale("log")
    ax.set_xticks(np.arange(len(groups)), [f"{e}\n{t}" for e, t in groups])
    ax.set_ylabel("per-stride loss (0 = perfect)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title("Per-stride loss per experiment, test set and model")
    return fig, rows


def branching_data(n: int = 1000, sigma: float = 0.05, seed: int = 0, n_components: int = 12) -> dict:
    """The illustrative example (`examples.branching`): samples, the fitted mixture in data coordinates
    (means (K, 2) and covariances (K, 2, 2) of (x, y)), GBR followed from each branch and classic GMR
    along x ∈ [-0.8, 0.8], and the largest branch errors."""
    from .examples import branching as br

    x, y = br.sample(n, sigma, seed)
    model = br.fit(x, y, n_components, seed)
    order = [1, 0]  # the mixture lives in (y, x); show (x, y)
    S = np.diag(model.scale_[order])
    means = model.center_[order] + model.means_[:, order] * model.scale_[order]
    covs = S @ model.covariances_[:, order][:, :, order] @ S
    xp = np.linspace(br.X_START, br.X_END, br.N_STEPS)
    truth = br.branch_values(xp)
    return {"params": {"n": n, "sigma": sigma, "seed": seed, "n_components": n_components},
            "samples": {"x": x.tolist(), "y": y.tolist()}, "weights": model.weights_.tolist(),
            "means": means.tolist(), "covariances": covs.tolist(), "x_path": xp.tolist(),
            "branch_plus": truth[0].tolist(), "branch_minus": truth[1].tolist(),
            "gbr_plus": br.follow(model, xp, truth[0, 0]).tolist(),
            "gbr_minus": br.follow(model, xp, truth[1, 0]).tolist(),
            "classic": br.classic(model, xp).tolist(), "errors": br.branch_errors(model, xp)}


def branching_figure(**params) -> tuple[Figure, dict]:
    """Left: samples, 2σ component ellipses and GBR started on each branch; right: classic GMR."""
    d = branching_data(**params)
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
        axes[0].add_patch(Ellipse(mu, *(4 * np.sqrt(np.maximum(ev[::-1], 0))), angle=ang, fill=False,
                                  color="tab:blue", lw=0.8, alpha=0.7))
    e = d["errors"]
    axes[0].plot(xp, d["gbr_plus"], color="tab:red", lw=2, label=f"GBR from + branch (max err {e['gbr_plus']:.3f})")
    axes[0].plot(xp, d["gbr_minus"], color="tab:green", lw=2, label=f"GBR from − branch (max err {e['gbr_minus']:.3f})")
    axes[1].plot(xp, d["classic"], color="tab:purple", lw=2,
                 label=f"classic GMR (max err {max(e['classic_plus'], e['classic_minus']):.3f})")
    axes[0].set_title(f"GBR, K = {d['params']['n_components']} (ellipses: 2σ)")
    axes[1].set_title("classic GMR (weights from x alone)")
    axes[0].set_ylabel("y")
    for ax in axes:
        ax.legend(fontsize=7, loc="lower center")
    return fig, d


def motility_data(es: EvalSet) -> dict | None:
    """One-step predicted vs true v_b on the test frames per model: RMS, true std and their ratio per
    component (as `map_error_*` of the summary) and `map_error` (their mean); None without ground truth."""
    if not es.truth_v_body or any(v is None for v in es.truth_v_body):
        return None
    tv = np.concatenate(es.truth_v_body)
    out: dict[str, Any] = {"experiment": es.experiment, "test_set": es.test_set, "components": ["vx", "vy", "omega"],
                           "models": {}}
    for m in es.models:
        v1 = np.concatenate([p.v_onestep for p in es.predictions[m]])
        ok = np.isfinite(v1).all(axis=1) & np.isfinite(tv).all(axis=1)
        rms = np.sqrt(np.mean((v1[ok] - tv[ok]) ** 2, axis=0))
        sd = tv[ok].std(axis=0)
        out["models"][m] = {"n_frames": int(ok.sum()), "rms": rms.tolist(), "truth_std": sd.tolist(),
                            "error": (rms / sd).tolist(), "map_error": float(np.mean(rms / sd))}
    return out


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


# ---- the report ------------------------------------------------------------------------------------


@dataclass
class ReportFigure:
    """One figure of the report: PNG path, data path (CSV/JSON), section and caption."""

    name: str
    png: Path
    data: Path
    section: str
    caption: str


def _save_png(fig: Figure, path: Path, dpi: int) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)


def _save_json(obj, path: Path) -> None:
    with atomic_open(path, "w", encoding="utf-8") as fh:
        json.dump(obj, fh, default=_json_default)


def _save_csv(rows: Sequence[dict], path: Path) -> None:
    import polars as pl

    with atomic_open(path, "wb") as fh:
        pl.DataFrame(list(rows), infer_schema_length=None).write_csv(fh)


def resolve_source(source) -> tuple[dict, Evaluation | None]:
    """(experiment summary, evaluation or None) from an `Evaluation`, an `ExperimentResult`, an
    `evaluation.npz`, a `summary.json` (its sibling `evaluation.npz` is used when present) or a folder
    holding either."""
    if isinstance(source, Evaluation):
        return experiment_summary(source.summary), source
    if hasattr(source, "predictions") and hasattr(source, "summary"):
        ev = Evaluation.from_result(source)
        return experiment_summary(ev.summary), ev
    path = Path(source)
    if path.is_dir():
        path = path / EVALUATION_FILE if (path / EVALUATION_FILE).is_file() else path / "summary.json"
    if path.suffix == ".npz":
        ev = Evaluation.load(path)
        return experiment_summary(ev.summary), ev
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise MocapFormatError(path, f"cannot read the summary ({exc})") from exc
    if not isinstance(summary, dict):
        raise MocapFormatError(path, "a summary must be a JSON object")
    try:
        exp = experiment_summary(summary)
    except AgbrError as exc:
        raise MocapFormatError(path, str(exc)) from None
    sibling = path.with_name(EVALUATION_FILE)
    return exp, (Evaluation.load(sibling) if sibling.is_file() else None)


def write_report(source, out_dir: str | os.PathLike[str], *, max_trials: int = 2, n_strides: int = 6,
                 dpi: int = 110, branching: bool = True) -> list[ReportFigure]:
    """Draw every figure into `out_dir` (PNG + its data as CSV/JSON) and write `out_dir/report.md` and
    `out_dir/report.json` (the figure index). `source`: see `resolve_source`; without an evaluation only
    the loss table and the branching example are drawn (the report says so). Returns the figures."""
    summary, ev = resolve_source(source)
    out = Path(out_dir)
    figs: list[ReportFigure] = []

    def add(name, fig_data, ext, section, caption):
        fig, data = fig_data
        png, dpath = out / f"{name}.png", out / f"{name}.{ext}"
        _save_png(fig, png, dpi)
        (_save_csv if ext == "csv" else _save_json)(data, dpath)
        figs.append(ReportFigure(name, png, dpath, section, caption))

    sets = list(ev.sets.values()) if ev is not None else []
    for es in sets:
        add(f"trajectories_{es.experiment}_{es.test_set}", trajectory_figure(es, max_trials, n_strides), "csv",
            "Trajectories",
            f"{es.experiment}, test set {es.test_set}: measured body path over {n_strides} consecutive strides "
            "(thick black, triangles at every stride start, i.e. the same phase of each cycle) and each model's "
            "stride-by-stride prediction chained from the measured start (each stride's free-running path "
            "begins where the model's previous stride ended; open markers at the predicted stride ends); "
            f"first {min(max_trials, len(es.trials))} of {len(es.trials)} test trials. The CSV has one row per "
            "model and stride: displacements, the end pose from the measured start and the chained pose.")
    for es in sets:
        add(f"distributions_{es.experiment}_{es.test_set}", distribution_figure(es), "json", "Per-stride distributions",
            f"{es.experiment}, test set {es.test_set}: gaussian_kde densities (Scott's rule) of the per-stride "
            "displacement x, y, θ in the stride-start frame — truth grey, models in colour (top) — and of each "
            "model's residual next to the truth minus its mean, the spread a model must beat (bottom). θ: ticks "
            "are the observed values (truth first row, then each model), dashed lines the medians, the bar the "
            "truth's kernel width.")
    add("loss", loss_figure(summary), "csv", "Loss",
        "Per-stride loss Σ_c RMS(residual_c)/(√2·std(truth_c)) per experiment, test set and model; dashed: the "
        "`mean` reference (3/√2 ≈ 2.12), dotted: the `oracle` (true motility map, the measurement-noise floor).")
    if branching:
        add("branching", branching_figure(), "json", "Branching example",
            "The paper's illustrative example y² = (x−1)²(x+1)² (σ = 0.05, 1000 samples, K = 12): GBR fed "
            "its own previous output follows the branch it starts on; classic GMR averages the two branches.")
    for es in sets:
        fd = motility_figure(es)
        if fd is not None:
            add(f"motility_{es.experiment}_{es.test_set}", fd, "json", "Motility map vs truth",
                f"{es.experiment}, test set {es.test_set}: one-step v_b predicted from observed shape, shape "
                "velocity and previous v_b vs the simulator's true v_b on every test frame; panel titles give "
                "RMS error / std of the truth (the summary's map error).")
    _write_markdown(out, summary, figs, ev is None)
    _save_json([{"name": f.name, "png": f.png.name, "data": f.data.name, "section": f.section, "caption": f.caption}
                for f in figs], out / "report.json")
    return figs


def _write_markdown(out: Path, summary: dict, figs: Sequence[ReportFigure], no_eval: bool) -> None:
    from .experiments import markdown_table

    lines = ["# agbr evaluation report", "",
             f"Recordings: `{summary.get('recordings', '?')}`; quick run: {summary.get('quick', '?')}; "
             f"variant selection: {summary.get('select', '?')}.", ""]
    if no_eval:
        lines += [f"Only the loss table is drawn: no `{EVALUATION_FILE}` was found beside the summary "
                  "(it holds the per-stride and per-frame arrays the other figures need).", ""]
    section = None
    for f in figs:
        if f.section != section:
            section = f.section
            lines += [f"## {section}", ""]
            if section == "Loss":
                lines += [markdown_table(summary), ""]
        lines += [f"![{f.name}]({f.png.name})", "", f"*{f.caption}* Data: [`{f.data.name}`]({f.data.name}).", ""]
    with atomic_open(out / "report.md", "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines))
