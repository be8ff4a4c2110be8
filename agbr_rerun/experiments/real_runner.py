"""A real runner: one person on a treadmill at 2.5, 3.5 and 4.5 m/s (the public Fukuchi RBDS0041 tables in
`../shared/data/gait/`), trained at 3.5 m/s and tested at the other two speeds.

The pelvis markers are the body, the leg markers the shape, and the belt travel is added (`treadmill="auto"`,
the belt estimated from the feet in stance) so that v_b is relative to the ground. Real data have no true
map, so besides the per-stride loss this reports the phase quality (strides found and valid, stride-duration
CV) and, per model and test speed, the **fraction of the speed change captured** in stride length
L = |(x, y)| of the per-stride displacement::

    captured = (mean predicted L − training mean L) / (mean true L − training mean L)

(1: the change is predicted, 0: the training stride is predicted, < 0: the wrong direction).

Uncertainty. There is one trial per speed, so the resampling unit is the stride: a moving-block bootstrap
(`BLOCK` consecutive valid strides per block, `N_BOOT` resamples, percentile intervals at `LEVEL`) of each
row's loss and captured fraction and of the paired differences that carry the claims (`PAIRS`, the same
resampled strides for both rows). Blocks keep the correlation of neighbouring strides inside a resample
(the summary's `autocorrelation` gives the lag-1 autocorrelation of the true stride length and of each
row's stride-length residual). The training mean stride length in `captured` is held fixed (it comes from
the training trial, not the resampled test strides). The mixture rows are also refitted with each of
`RANDOM_STATES` (EM start and the symmetry draws; same kinematics): `seeds` has their loss and captured
fraction per random_state.

Models: the four families at the variants the protocol chose for the BigANT experiment (one training
condition, extrapolation to another gait, like this one), the references (`train_mean`: the training mean
stride; `ridge`: `references.StrideRidge`) and the protocol's fixed A-GBR row `agbr:symmetry`
(`AGBR(extrapolate="symmetry")`): a principally kinematic system obeys v_b(r, βṙ) = β v_b(r, ṙ), so the
training samples (v_b, r, ṙ) are copied as (βv_b, r, βṙ), β log-uniform in `beta_range`, and one mixture
is fitted on both. It is a variant of its own, beside the paper's A-GBR recipe.

Run: ``python -m agbr_rerun.experiments.real_runner ../shared/data/gait -o out/runner.json``; its figures:
``agbr report out/runner.json -o out/report/runner``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import atomic_open
from ..config import DEFAULT_MAX_ITER, MIXTURES, MODEL_LABELS
from ..errors import AgbrError, ModelError
from ..evaluate import COORDS, residual_rms, stride_loss
from ..pipeline import MotilityPipeline, TrialPrediction
from ..references import StrideRidge, stride_features, training_mean
from ..trial import Trial
from .protocol import PROTOCOL, Variant
from .references import REFERENCE_LABELS
from .runner import model_config

#: the runner's trials: belt speed (m/s, as the data set names it) → file in the gait folder
TRIALS: dict[str, str] = {
    "2.5": "fukuchi_RBDS0041_runT25.txt",
    "3.5": "fukuchi_RBDS0041_runT35.txt",
    "4.5": "fukuchi_RBDS0041_runT45.txt",
}
TRAIN_SPEED = "3.5"
#: the pelvis markers that define the body frame
BODY_MARKERS: tuple[str, ...] = ("R.ASIS", "L.ASIS", "R.PSIS", "L.PSIS")
#: the files give no units row; the data README says millimetres
UNITS = "mm"
#: the protocol experiment whose chosen variants the models use
CHOSEN_FROM = "bigant"
#: the symmetry variant: the protocol's fixed A-GBR row (`AGBR(extrapolate="symmetry")`, variants.json)
SYMMETRY = "agbr:symmetry"
#: the mixture rows' random_states: the first gives the main table, all of them the `seeds` spread
RANDOM_STATES: tuple[int, ...] = (0, 1, 2)
#: bootstrap: resamples, interval level, strides per block, seed of the resampling
N_BOOT = 2000
LEVEL = 0.95
BLOCK = 5
BOOT_SEED = 0
#: the paired differences (a − b) that carry the claims
PAIRS: tuple[tuple[str, str], ...] = (
    ("agbr", "geometric"),
    ("agbr", "train_mean"),
    (SYMMETRY, "agbr"),
    (SYMMETRY, "geometric"),
    (SYMMETRY, "train_mean"),
)
#: the reference rows (fitted on the training strides only)
REFERENCE_ROWS: tuple[str, ...] = ("train_mean", "ridge")


def _variant(family: str) -> Variant:
    label = PROTOCOL.chosen.get(CHOSEN_FROM, {}).get(family)
    cands = PROTOCOL.variants[family]
    return next((v for v in cands if v.label == label), cands[0])


def _pipelines(random_state: int = 0) -> dict[str, tuple[str, MotilityPipeline]]:
    """{row: (configuration label, unfitted pipeline)}: the four chosen variants and the protocol's fixed
    `SYMMETRY` row; the mixtures with `random_state`."""
    out: dict[str, tuple[str, MotilityPipeline]] = {}
    rows = [(f, _variant(f)) for f in ("phase", "geometric", "gbr", "agbr")]
    family, label = SYMMETRY.split(":")
    rows.append((family, PROTOCOL.variant(family, label)))
    for family, v in rows:
        params = dict(v.params)
        if family in MIXTURES:
            params.setdefault("max_iter", DEFAULT_MAX_ITER)
            params["random_state"] = random_state
        name = family if v.label == _variant(family).label else f"{family}:{v.label}"
        config = model_config(family, v.pipeline, params)
        out[name] = (
            f"{family}:{v.label} ({config})" if config else f"{family}:{v.label}",
            MotilityPipeline(family, model_params=params, name=name, **v.pipeline),
        )
    return out


def stride_length(disp: np.ndarray) -> np.ndarray:
    """Stride length |(x, y)| (S,) of per-stride displacements (S, 3); NaN rows stay NaN."""
    return np.hypot(disp[:, 0], disp[:, 1])


def _captured(pred: np.ndarray, truth: np.ndarray, train_len: float) -> float:
    lp, lt = float(np.mean(stride_length(pred))), float(np.mean(stride_length(truth)))
    return (lp - train_len) / (lt - train_len) if lt != train_len else float("nan")


def _row(pred: np.ndarray, truth: np.ndarray, train_len: float) -> dict[str, Any]:
    ok = np.isfinite(pred).all(axis=1) & np.isfinite(truth).all(axis=1)
    rms = residual_rms(pred, truth) if ok.any() else np.full(3, np.nan)
    return {
        "loss": stride_loss(pred, truth),
        **{f"rms_{c}": float(r) for c, r in zip(COORDS, rms)},
        "n_strides": int(ok.sum()),
        "stride_length_pred": float(np.mean(stride_length(pred[ok]))),
        "stride_length_true": float(np.mean(stride_length(truth[ok]))),
        "captured": _captured(pred[ok], truth[ok], train_len),
    }


def _phase_quality(pred: TrialPrediction, rate: float) -> dict[str, Any]:
    dur = np.diff(pred.stride_starts) / rate
    return {
        "strides": int(len(dur)),
        "valid_strides": int(np.sum(pred.stride_valid)),
        "stride_duration_s": float(dur.mean()) if len(dur) else float("nan"),
        "stride_duration_cv": float(dur.std() / dur.mean()) if len(dur) else float("nan"),
    }


# ---- the stride-block bootstrap ------------------------------------------------------------------


def block_indices(n: int, block: int, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """Moving-block bootstrap resamples (n_boot, n) of the indices 0 … n−1: ⌈n / block⌉ blocks of
    `block` consecutive indices, each starting uniformly in 0 … n − block, concatenated and cut to n."""
    if n < 2:
        raise ModelError(f"block bootstrap: need at least 2 strides, got {n}")
    b = min(block, n)
    k = -(-n // b)
    starts = rng.integers(n - b + 1, size=(n_boot, k))
    return (starts[:, :, None] + np.arange(b)).reshape(n_boot, k * b)[:, :n]


def _boot_loss(pred: np.ndarray, truth: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """`stride_loss` (n_boot,) of every resample idx (n_boot, n) of the strides (n, 3)."""
    p, t = pred[idx], truth[idx]
    rms = np.sqrt(np.mean((p - t) ** 2, axis=1))
    return np.sum(rms / (np.sqrt(2) * t.std(axis=1)), axis=1)


def _boot_captured(pred: np.ndarray, truth: np.ndarray, idx: np.ndarray, train_len: float) -> np.ndarray:
    lp, lt = stride_length(pred)[idx].mean(axis=1), stride_length(truth)[idx].mean(axis=1)
    return (lp - train_len) / (lt - train_len)


def _interval(samples: np.ndarray) -> list[float]:
    tail = (1.0 - LEVEL) / 2.0
    return [float(q) for q in np.nanquantile(samples, [tail, 1.0 - tail])]


def _lag1(v: np.ndarray) -> float:
    v = v - v.mean()
    return float(np.sum(v[1:] * v[:-1]) / np.sum(v * v)) if len(v) > 2 and np.any(v) else float("nan")


def bootstrap_speed(
    preds: dict[str, np.ndarray],
    truth: np.ndarray,
    train_len: float,
    *,
    n_boot: int = N_BOOT,
    block: int = BLOCK,
    seed: int = BOOT_SEED,
) -> dict[str, Any]:
    """Stride-block bootstrap at one test speed. preds {row: (S, 3)}, truth (S, 3) on the same strides
    (time order; rows with any NaN in a prediction or the truth are dropped for every row, so the
    differences are paired). Returns {"rows": {row: {loss_ci, captured_ci}}, "differences": {"a − b":
    {loss, loss_ci, captured, captured_ci, p_loss_ge_0}}, "autocorrelation": {...}, "n_strides"}."""
    ok = np.isfinite(truth).all(axis=1) & np.logical_and.reduce([np.isfinite(p).all(axis=1) for p in preds.values()])
    T = truth[ok]
    P = {r: p[ok] for r, p in preds.items()}
    idx = block_indices(len(T), block, n_boot, np.random.default_rng(seed))
    loss = {r: _boot_loss(p, T, idx) for r, p in P.items()}
    cap = {r: _boot_captured(p, T, idx, train_len) for r, p in P.items()}
    out: dict[str, Any] = {
        "n_strides": int(ok.sum()),
        "rows": {r: {"loss_ci": _interval(loss[r]), "captured_ci": _interval(cap[r])} for r in P},
        "differences": {},
        "autocorrelation": {
            "stride_length_true": _lag1(stride_length(T)),
            **{r: _lag1(stride_length(p) - stride_length(T)) for r, p in P.items()},
        },
    }
    for a, b in PAIRS:
        if a in P and b in P:
            dl, dc = loss[a] - loss[b], cap[a] - cap[b]
            out["differences"][f"{a} − {b}"] = {
                "a": a,
                "b": b,
                "loss": stride_loss(P[a], T) - stride_loss(P[b], T),
                "loss_ci": _interval(dl),
                "p_loss_ge_0": float(np.mean(dl >= 0)),
                "captured": _captured(P[a], T, train_len) - _captured(P[b], T, train_len),
                "captured_ci": _interval(dc),
            }
    return out


# ---- the experiment ------------------------------------------------------------------------------


def _fit_rows(kins, rows: Sequence[str], tests: Sequence[str], random_state: int, say) -> dict[str, Any]:
    """Fit `rows` (at `random_state`) on the training trial; per row its configuration, fit time and the
    per-stride predictions {speed: TrialPrediction} of every trial (the training one included)."""
    pipes = _pipelines(random_state)
    out = {}
    for row in rows:
        label, p = pipes[row]
        t1 = time.perf_counter()
        p.fit(None, kins=[kins[TRAIN_SPEED]])
        seconds = time.perf_counter() - t1
        out[row] = {
            "configuration": label,
            "seconds": round(seconds, 1),
            "pipeline": p,
            "predictions": {s: p.predict_trial(feats=p.features_from(kins[s])) for s in (TRAIN_SPEED, *tests)},
        }
        say(f"{row} ({label}, random_state {random_state}) fitted in {seconds:.1f} s")
    return out


def _stride_record(q: TrialPrediction, pred: np.ndarray) -> dict[str, Any]:
    """The per-stride numbers the runner figures draw: start time (s), true and predicted (x, y, θ)."""
    ok = np.flatnonzero(np.isfinite(pred).all(axis=1) & np.isfinite(q.disp_true).all(axis=1))
    return {
        "stride": ok.tolist(),
        "t_start": q.times[q.stride_starts[ok]].tolist(),
        "true": q.disp_true[ok].tolist(),
        "pred": pred[ok].tolist(),
    }


def run_real_runner(
    data_dir: str | Path,
    rows: Sequence[str] | None = None,
    progress=None,
    *,
    random_states: Sequence[int] = RANDOM_STATES,
    n_boot: int = N_BOOT,
    block: int = BLOCK,
    seconds: float | None = None,
) -> dict[str, Any]:
    """Fit every row on the 3.5 m/s trial and predict the 2.5 and 4.5 m/s strides (module docstring).

    data_dir: the folder with the `TRIALS` files. rows: a subset of the model rows (default all).
    random_states: of the mixture rows; the first gives the table, the bootstrap and the figures' strides,
    all of them `seeds`. n_boot, block: the stride-block bootstrap (0 resamples: none). seconds: use only
    the first `seconds` of every trial (None: all 30 s).
    Returns the JSON-able summary: per trial the estimated belt and the phase quality, per model its
    configuration, per test speed {row: loss (+ CI), rms, strides, mean stride lengths, captured (+ CI)},
    per test speed the paired `differences`, `seeds`, and `strides` {speed: {row: per-stride numbers}}.
    """
    from ..readers import read_trial

    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    root = Path(data_dir)
    trials = {s: _first_seconds(read_trial(root / f, units=UNITS), seconds) for s, f in TRIALS.items()}
    front = MotilityPipeline("phase", body_markers=list(BODY_MARKERS), treadmill="auto")
    front.fit_layout([trials[TRAIN_SPEED]])
    kins = {s: front.kinematics(t) for s, t in trials.items()}
    say(f"kinematics of {len(kins)} trials ({time.perf_counter() - t0:.0f} s)")
    known = list(_pipelines())
    chosen = known if rows is None else list(rows)
    unknown = sorted(set(chosen) - set(known))
    if unknown:
        raise ModelError(f"unknown runner rows {unknown}; choose from {known}")
    if not chosen or not random_states:
        raise ModelError("the runner needs at least one row and one random_state")
    tests = [s for s in TRIALS if s != TRAIN_SPEED]
    summary: dict[str, Any] = {
        "data": str(root),
        "seconds_used": seconds,
        "train": TRAIN_SPEED,
        "tests": tests,
        "body": list(BODY_MARKERS),
        "chosen_from": CHOSEN_FROM,
        "random_states": list(random_states),
        "bootstrap": {
            "method": "moving block of consecutive valid strides, percentile interval",
            "unit": "stride",
            "block": block,
            "n_boot": n_boot,
            "level": LEVEL,
            "seed": BOOT_SEED,
            "train_stride_length": "fixed (from the training trial)",
        },
        "trials": {},
        "models": {},
        "test_speeds": {s: {} for s in tests},
        "differences": {s: {} for s in tests},
        "autocorrelation": {},
        "seeds": {},
        "strides": {s: {} for s in TRIALS},
    }
    fitted = _fit_rows(kins, chosen, tests, random_states[0], say)
    # the training mean stride, the references and the trial facts on the first row's strides (the phase
    # estimator and so the strides are shared by every row: `_check_same_strides`)
    ref = fitted[chosen[0]]
    tq = ref["predictions"][TRAIN_SPEED]
    _check_same_strides(fitted)
    ok = tq.stride_valid
    train_len = float(np.nanmean(stride_length(tq.disp_true)))
    summary["train_stride_length"] = train_len
    tf = ref["pipeline"].features_from(kins[TRAIN_SPEED])
    dt = 1.0 / kins[TRAIN_SPEED].rate
    ridge = StrideRidge().fit(stride_features(tf.X, tf.stride_starts, dt)[ok], tq.disp_true[ok])
    per_speed: dict[str, dict[str, np.ndarray]] = {}
    for s, k in kins.items():
        q = ref["predictions"][s]
        f = ref["pipeline"].features_from(k)
        summary["trials"][s] = {
            "file": TRIALS[s],
            "frames": int(len(k.times)),
            "rate_hz": float(k.rate),
            "belt": None if k.belt is None else {"speed": k.belt.speed, "axis": k.belt.axis},
            **_phase_quality(q, k.rate),
            "stride_length_true": float(np.nanmean(stride_length(q.disp_true))),
        }
        preds = {row: fitted[row]["predictions"][s].disp_pred for row in chosen}
        preds["train_mean"] = np.where(
            q.stride_valid[:, None], training_mean(tq.disp_true[ok], len(q.disp_true)), np.nan
        )
        rp = ridge.predict(stride_features(f.X, f.stride_starts, 1.0 / k.rate))
        rp[~q.stride_valid] = np.nan
        preds["ridge"] = rp
        per_speed[s] = preds
        for row, pred in preds.items():
            summary["strides"][s][row] = _stride_record(q, pred)
    for row in chosen:
        summary["models"][row] = {
            "configuration": fitted[row]["configuration"],
            "seconds": fitted[row]["seconds"],
            "train": _row(per_speed[TRAIN_SPEED][row], tq.disp_true, train_len),
        }
    for s in tests:
        truth = ref["predictions"][s].disp_true
        for row, pred in per_speed[s].items():
            summary["test_speeds"][s][row] = _row(pred, truth, train_len)
        if n_boot:
            boot = bootstrap_speed(per_speed[s], truth, train_len, n_boot=n_boot, block=block)
            for row, ci in boot["rows"].items():
                summary["test_speeds"][s][row].update(ci)
            summary["differences"][s] = boot["differences"]
            summary["autocorrelation"][s] = boot["autocorrelation"]
        say(
            f"{s} m/s: "
            + ", ".join(
                f"{row} loss {r['loss']:.2f} captured {r['captured']:.2f}"
                for row, r in summary["test_speeds"][s].items()
            )
        )
    # the spread over random_states of the rows that have one
    mix = [row for row in chosen if row in MIXTURES or row == SYMMETRY]
    seeds = {row: {s: {"loss": [], "captured": []} for s in tests} for row in mix}
    for i, rs in enumerate(random_states):
        again = fitted if i == 0 else _fit_rows(kins, mix, tests, rs, say)
        for row in mix:
            for s in tests:
                r = _row(again[row]["predictions"][s].disp_pred, ref["predictions"][s].disp_true, train_len)
                seeds[row][s]["loss"].append(r["loss"])
                seeds[row][s]["captured"].append(r["captured"])
    summary["seeds"] = seeds
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    return summary


def _first_seconds(trial: Trial, seconds: float | None) -> Trial:
    """The trial's first `seconds` (all of it for None)."""
    if seconds is None:
        return trial
    if seconds <= 0:
        raise ModelError(f"the runner's seconds must be positive, got {seconds!r}")
    n = int(np.searchsorted(trial.times, trial.times[0] + seconds))
    return dataclasses.replace(
        trial,
        times=trial.times[:n],
        markers=trial.markers[:n],
        bodies={k: v[:n] for k, v in trial.bodies.items()},
        events=[e for e in trial.events if e.frame < n],
        analog=None,
    )


def _check_same_strides(fitted: dict[str, Any]) -> None:
    """Every row must have the same strides (one phase estimator): the references and the paired
    differences rely on it."""
    first = next(iter(fitted.values()))["predictions"]
    for row, f in fitted.items():
        for s, q in f["predictions"].items():
            a, b = first[s], q
            if not (
                np.array_equal(a.stride_starts, b.stride_starts) and np.array_equal(a.stride_valid, b.stride_valid)
            ):
                raise ModelError(f"runner row {row} has other strides at {s} m/s than the first row")


def _ci(r: dict[str, Any], key: str, fmt: str) -> str:
    ci = r.get(f"{key}_ci")
    v = format(r[key], fmt)
    return v if ci is None else f"{v} [{format(ci[0], fmt)}, {format(ci[1], fmt)}]"


def _label(row: str) -> str:
    """A row's name in tables: "A-GBR", "A-GBR (symmetry)", "training mean stride"."""
    family, sep, variant = row.partition(":")
    if sep and family in MODEL_LABELS:
        return f"{MODEL_LABELS[family]} ({variant})"
    return MODEL_LABELS.get(row, REFERENCE_LABELS.get(row, row))


def table(summary: dict[str, Any]) -> str:
    """The results as markdown: trials (belt, phase quality), one row per test speed and model (with the
    bootstrap intervals), the paired differences, the spread over random_states, the configurations."""
    lines = [
        "| trial | belt (m/s, axis) | strides (valid) | stride duration (s) | duration CV | stride length (m) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for s, t in summary["trials"].items():
        belt = "—" if t["belt"] is None else f"{t['belt']['speed']:.2f} {t['belt']['axis']}"
        lines.append(
            f"| {s} m/s{' (train)' if s == summary['train'] else ''} | {belt} | {t['strides']} "
            f"({t['valid_strides']}) | {t['stride_duration_s']:.3f} | {t['stride_duration_cv']:.3f} | "
            f"{t['stride_length_true']:.3f} |"
        )
    b = summary.get("bootstrap", {})
    lines += [
        "",
        f"training mean stride length {summary['train_stride_length']:.3f} m; brackets: "
        f"{100 * b.get('level', LEVEL):.0f} % stride-block bootstrap intervals (blocks of {b.get('block')} "
        f"strides, {b.get('n_boot')} resamples)",
        "",
        "| test speed | model | loss | rms x (m) | rms y (m) | rms θ (rad) | strides | L pred (m) | L true (m) "
        "| captured |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for s, rows in summary["test_speeds"].items():
        for name, r in rows.items():
            lines.append(
                f"| {s} m/s | {_label(name)} | {_ci(r, 'loss', '.2f')} | {r['rms_x']:.3f} | {r['rms_y']:.3f} | "
                f"{r['rms_theta']:.3f} | {r['n_strides']} | {r['stride_length_pred']:.3f} | "
                f"{r['stride_length_true']:.3f} | {_ci(r, 'captured', '.2f')} |"
            )
    if any(summary.get("differences", {}).values()):
        lines += ["", "| test speed | difference | loss | P(Δloss ≥ 0) | captured |", "|---|---|---:|---:|---:|"]
        for s, diffs in summary["differences"].items():
            for d in diffs.values():
                lines.append(
                    f"| {s} m/s | {_label(d['a'])} − {_label(d['b'])} | {_ci(d, 'loss', '.2f')} | "
                    f"{d['p_loss_ge_0']:.3f} | {_ci(d, 'captured', '.2f')} |"
                )
    if summary.get("seeds"):
        rs = summary["random_states"]
        lines += [
            "",
            f"| model | test speed | loss (random_state {', '.join(map(str, rs))}) | captured |",
            "|---|---|---|---|",
        ]
        for row, per in summary["seeds"].items():
            for s, v in per.items():
                lines.append(
                    f"| {_label(row)} | {s} m/s | {' / '.join(f'{x:.2f}' for x in v['loss'])} | "
                    f"{' / '.join(f'{100 * x:.0f} %' for x in v['captured'])} |"
                )
    lines += ["", "| model | configuration |", "|---|---|"]
    lines += [f"| {_label(m)} | {v['configuration']} |" for m, v in summary["models"].items()]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m agbr_rerun.experiments.real_runner", description=__doc__.split("\n")[0]
    )
    ap.add_argument("data_dir", help="folder with the runner's tables (../shared/data/gait)")
    ap.add_argument("-o", "--output", help="summary JSON to write (its figures: agbr report OUTPUT -o DIR)")
    ap.add_argument("--rows", help="comma-separated model rows (default all)")
    ap.add_argument(
        "--random-states",
        default=",".join(map(str, RANDOM_STATES)),
        help="comma-separated random_states of the mixture rows; the first gives the table (default %(default)s)",
    )
    ap.add_argument("--boot", type=int, default=N_BOOT, help="bootstrap resamples (default %(default)s)")
    ap.add_argument("--block", type=int, default=BLOCK, help="strides per bootstrap block (default %(default)s)")
    args = ap.parse_args(argv)
    try:
        states = [int(x) for x in args.random_states.split(",")]
    except ValueError:
        print(f"real_runner: error: --random-states must be integers, got {args.random_states!r}", file=sys.stderr)
        return 2
    try:
        summary = run_real_runner(
            args.data_dir,
            args.rows.split(",") if args.rows else None,
            progress=lambda m: print(m, file=sys.stderr),
            random_states=states,
            n_boot=args.boot,
            block=args.block,
        )
    except AgbrError as exc:
        print(f"real_runner: error: {exc}", file=sys.stderr)
        return 2
    if args.output:
        Path(args.output).parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(args.output, "w") as fh:
            json.dump(summary, fh, indent=1)
    print(table(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
