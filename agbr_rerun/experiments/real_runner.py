"""A real runner: one person on a treadmill at 2.5, 3.5 and 4.5 m/s (the public Fukuchi RBDS0041 tables in
`../shared/data/gait/`), trained at 3.5 m/s and tested at the other two speeds.

The pelvis markers are the body, the leg markers the shape, and the belt travel is added (`treadmill="auto"`,
the belt estimated from the feet in stance) so that v_b is relative to the ground. Real data have no true
map, so besides the per-stride loss this reports the phase quality (strides found and valid, stride-duration
CV) and, per model and test speed, the **fraction of the speed change captured** in stride length
L = |(x, y)| of the per-stride displacement::

    captured = (mean predicted L − training mean L) / (mean true L − training mean L)

(1: the change is predicted, 0: the training stride is predicted, < 0: the wrong direction).

Models: the four families at the variants the protocol chose for the BigANT experiment (one training
condition, extrapolation to another gait, like this one), the references (training mean stride,
`references.StrideRidge`) and a symmetry-augmented GBR (`SymmetryGBR`): a principally kinematic system obeys
v_b(r, βṙ) = β v_b(r, ṙ), so the training samples (v_b, r, ṙ) are copied as (βv_b, r, βṙ) over a range of
β before a plain GBR fit. It is a variant of its own, beside the paper's A-GBR recipe.

Run: ``python -m agbr_rerun.experiments.real_runner ../shared/data/gait -o out/runner.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ..atomic import atomic_open
from ..config import DEFAULT_MAX_ITER, MIXTURES, MODEL_LABELS
from ..errors import AgbrError, ModelError
from ..evaluate import COORDS, residual_rms, stride_loss
from ..models._common import Interval, NumberArray
from ..models.gbr import GBR
from ..pipeline import MotilityPipeline, TrialPrediction
from ..references import StrideRidge, stride_features, training_mean
from .protocol import PROTOCOL, Variant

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
#: the symmetry variant's range of β (log-uniform) and augmenting-set size (× the training samples)
SYMMETRY_BETA = (0.6, 1.6)
SYMMETRY_ALPHA = 1.0


class SymmetryGBR(GBR):
    """A GBR fitted on the training samples plus copies (βv_b, r, βṙ), β log-uniform in `beta_range`:
    the scaling symmetry v_b(r, βṙ) = β v_b(r, ṙ) of a principally kinematic system, imposed by data.

    alpha: augmenting samples per training sample (⌈α N⌉ copies of randomly drawn rows, each with its own β).
    velocity_columns: indices into X of the ṙ columns (default: the second half of X = (r, ṙ)).
    Other parameters as in `GBR`; `random_state` also draws the copies.
    """

    def __init__(
        self,
        n_components: int = 10,
        slope: str = "conditional",
        branching: bool = False,
        *,
        beta_range: Sequence[float] = SYMMETRY_BETA,
        alpha: float = SYMMETRY_ALPHA,
        velocity_columns=None,
        tls: str = "rank",
        tls_floor: float = 1e-3,
        tls_max_gain: float | None = 3.0,
        scale="noise",
        gamma: float = 1.0,
        guard: float | None = 0.999,
        evidence: str = "current",
        reg_covar: float = 1e-6,
        n_init: int = 1,
        max_iter: int = DEFAULT_MAX_ITER,
        tol: float = 1e-3,
        random_state: int | None = 0,
    ):
        super().__init__(
            n_components,
            slope,
            branching,
            tls=tls,
            tls_floor=tls_floor,
            tls_max_gain=tls_max_gain,
            scale=scale,
            gamma=gamma,
            guard=guard,
            evidence=evidence,
            reg_covar=reg_covar,
            n_init=n_init,
            max_iter=max_iter,
            tol=tol,
            random_state=random_state,
        )
        self.beta_range = beta_range
        self.alpha = alpha
        self.velocity_columns = velocity_columns

    _parameter_constraints: ClassVar[dict[str, Any]] = {
        **GBR._parameter_constraints,
        "beta_range": NumberArray("two numbers 0 < lo < hi"),
        "alpha": Interval(float, 0, None, closed="neither"),
        "velocity_columns": (None, NumberArray("an array of column indices into X", integer=True)),
    }

    def augment(self, X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The augmenting set (X', y') (M, ·): rows of (X, y) with ṙ and v_b × β."""
        lo, hi = (float(b) for b in self.beta_range)
        if not (0 < lo < hi) or self.alpha <= 0:
            raise ModelError(
                f"SymmetryGBR: need 0 < beta_range[0] < beta_range[1] and alpha > 0, got "
                f"{self.beta_range}, {self.alpha}"
            )
        X, y = np.asarray(X, float), np.asarray(y, float)
        d = X.shape[1]
        vel = np.arange(d // 2, d) if self.velocity_columns is None else np.asarray(self.velocity_columns, int)
        rng = np.random.default_rng(self.random_state)
        m = int(np.ceil(self.alpha * len(X)))
        pick = rng.integers(len(X), size=m)
        beta = np.exp(rng.uniform(np.log(lo), np.log(hi), size=m))
        Xa, ya = X[pick].copy(), y[pick] * beta[:, None]
        Xa[:, vel] *= beta[:, None]
        return Xa, ya

    def fit(self, X, y, phase=None):
        Xa, ya = self.augment(X, y)
        self.n_augmented_ = len(Xa)
        return super().fit(np.vstack([np.asarray(X, float), Xa]), np.vstack([np.asarray(y, float), ya]))


def _variant(family: str) -> Variant:
    label = PROTOCOL.chosen.get(CHOSEN_FROM, {}).get(family)
    cands = PROTOCOL.variants[family]
    return next((v for v in cands if v.label == label), cands[0])


def _pipelines() -> dict[str, tuple[str, MotilityPipeline]]:
    """{row: (configuration label, unfitted pipeline)}: the four chosen variants, the paper's A-GBR
    augmentation at the chosen GBR settings, and the symmetry-augmented GBR at the same settings."""
    out: dict[str, tuple[str, MotilityPipeline]] = {}
    for family in ("phase", "geometric", "gbr", "agbr"):
        v = _variant(family)
        params = dict(v.params)
        if family in MIXTURES:
            params.setdefault("max_iter", DEFAULT_MAX_ITER)
        out[family] = (f"{family}:{v.label}", MotilityPipeline(family, model_params=params, name=family, **v.pipeline))
    g = _variant("gbr")
    sym = {k: val for k, val in g.params.items() if k in ("n_components", "slope", "branching")}
    out["agbr-symmetry"] = (
        f"symmetry GBR on gbr:{g.label}, beta {SYMMETRY_BETA[0]}–{SYMMETRY_BETA[1]} "
        f"log-uniform, alpha {SYMMETRY_ALPHA}",
        MotilityPipeline(SymmetryGBR(**sym), name="agbr-symmetry", **g.pipeline),
    )
    return out


def stride_length(disp: np.ndarray) -> np.ndarray:
    """Stride length |(x, y)| (S,) of per-stride displacements (S, 3); NaN rows stay NaN."""
    return np.hypot(disp[:, 0], disp[:, 1])


def _row(pred: np.ndarray, truth: np.ndarray, train_len: float) -> dict[str, Any]:
    ok = np.isfinite(pred).all(axis=1) & np.isfinite(truth).all(axis=1)
    rms = residual_rms(pred, truth) if ok.any() else np.full(3, np.nan)
    lp, lt = float(np.mean(stride_length(pred[ok]))), float(np.mean(stride_length(truth[ok])))
    return {
        "loss": stride_loss(pred, truth),
        **{f"rms_{c}": float(r) for c, r in zip(COORDS, rms)},
        "n_strides": int(ok.sum()),
        "stride_length_pred": lp,
        "stride_length_true": lt,
        "captured": (lp - train_len) / (lt - train_len) if lt != train_len else float("nan"),
    }


def _phase_quality(pred: TrialPrediction, rate: float) -> dict[str, Any]:
    dur = np.diff(pred.stride_starts) / rate
    return {
        "strides": int(len(dur)),
        "valid_strides": int(np.sum(pred.stride_valid)),
        "stride_duration_s": float(dur.mean()) if len(dur) else float("nan"),
        "stride_duration_cv": float(dur.std() / dur.mean()) if len(dur) else float("nan"),
    }


def run_real_runner(data_dir: str | Path, rows: Sequence[str] | None = None, progress=None) -> dict[str, Any]:
    """Fit every row on the 3.5 m/s trial and predict the 2.5 and 4.5 m/s strides (module docstring).

    data_dir: the folder with the `TRIALS` files. rows: a subset of the model rows (default all).
    Returns the JSON-able summary: per trial the estimated belt and the phase quality, per model its
    configuration, and per test speed {row: loss, rms, strides, mean stride lengths, captured}.
    """
    from ..readers import read_trial

    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    root = Path(data_dir)
    trials = {s: read_trial(root / f, units=UNITS) for s, f in TRIALS.items()}
    front = MotilityPipeline("phase", body_markers=list(BODY_MARKERS), treadmill="auto")
    front.fit_layout([trials[TRAIN_SPEED]])
    kins = {s: front.kinematics(t) for s, t in trials.items()}
    say(f"kinematics of {len(kins)} trials ({time.perf_counter() - t0:.0f} s)")
    pipes = _pipelines()
    chosen = list(pipes) if rows is None else list(rows)
    unknown = sorted(set(chosen) - set(pipes))
    if unknown:
        raise ModelError(f"unknown runner rows {unknown}; choose from {list(pipes)}")
    tests = [s for s in TRIALS if s != TRAIN_SPEED]
    summary: dict[str, Any] = {
        "data": str(root),
        "train": TRAIN_SPEED,
        "tests": tests,
        "body": list(BODY_MARKERS),
        "chosen_from": CHOSEN_FROM,
        "trials": {},
        "models": {},
        "test_speeds": {s: {} for s in tests},
    }
    first: MotilityPipeline | None = None
    for row in chosen:
        label, p = pipes[row]
        t1 = time.perf_counter()
        p.fit(None, kins=[kins[TRAIN_SPEED]])
        train_pred = p.predict_trial(feats=p.features_from(kins[TRAIN_SPEED]))
        train_len = float(np.nanmean(stride_length(train_pred.disp_true)))
        summary["models"][row] = {
            "configuration": label,
            "seconds": round(time.perf_counter() - t1, 1),
            "train": _row(train_pred.disp_pred, train_pred.disp_true, train_len),
        }
        if first is None:
            first = p
            summary["train_stride_length"] = train_len
        for s in tests:
            q = p.predict_trial(feats=p.features_from(kins[s]))
            summary["test_speeds"][s][row] = _row(q.disp_pred, q.disp_true, train_len)
        say(
            f"{row} ({label}): "
            + ", ".join(
                f"{s} m/s loss {summary['test_speeds'][s][row]['loss']:.2f} captured "
                f"{summary['test_speeds'][s][row]['captured']:.2f}"
                for s in tests
            )
        )
    # trial facts and the references, on the first model's strides (the shape basis and phase are shared
    # by rows of one pipeline configuration; the references use only per-stride features)
    ref = first
    tf = ref.features_from(kins[TRAIN_SPEED])
    tq = ref.predict_trial(feats=tf)
    ok = tq.stride_valid
    dt = 1.0 / kins[TRAIN_SPEED].rate
    ridge = StrideRidge().fit(stride_features(tf.X, tf.stride_starts, dt)[ok], tq.disp_true[ok])
    train_len = summary["train_stride_length"]
    for s, k in kins.items():
        f = ref.features_from(k)
        q = ref.predict_trial(feats=f)
        belt = k.belt
        summary["trials"][s] = {
            "file": TRIALS[s],
            "frames": int(len(k.times)),
            "rate_hz": float(k.rate),
            "belt": None if belt is None else {"speed": belt.speed, "axis": belt.axis},
            **_phase_quality(q, k.rate),
            "stride_length_true": float(np.nanmean(stride_length(q.disp_true))),
        }
        if s in tests:
            n = len(q.disp_true)
            mean_pred = np.where(q.stride_valid[:, None], training_mean(tq.disp_true[ok], n), np.nan)
            rp = ridge.predict(stride_features(f.X, f.stride_starts, 1.0 / k.rate))
            rp[~q.stride_valid] = np.nan
            summary["test_speeds"][s]["training mean"] = _row(mean_pred, q.disp_true, train_len)
            summary["test_speeds"][s]["stride ridge"] = _row(rp, q.disp_true, train_len)
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    return summary


def table(summary: dict[str, Any]) -> str:
    """The results as markdown: trials (belt, phase quality), then one row per test speed and model."""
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
    lines += [
        "",
        f"training mean stride length {summary['train_stride_length']:.3f} m",
        "",
        "| test speed | model | loss | rms x (m) | rms y (m) | rms θ (rad) | strides | L pred (m) | L true (m) "
        "| captured |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for s, rows in summary["test_speeds"].items():
        for name, r in rows.items():
            shown = MODEL_LABELS.get(name, name)
            lines.append(
                f"| {s} m/s | {shown} | {r['loss']:.2f} | {r['rms_x']:.3f} | {r['rms_y']:.3f} | "
                f"{r['rms_theta']:.3f} | {r['n_strides']} | {r['stride_length_pred']:.3f} | "
                f"{r['stride_length_true']:.3f} | {r['captured']:.2f} |"
            )
    lines += ["", "| model | configuration |", "|---|---|"]
    lines += [f"| {MODEL_LABELS.get(m, m)} | {v['configuration']} |" for m, v in summary["models"].items()]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m agbr_rerun.experiments.real_runner", description=__doc__.split("\n")[0]
    )
    ap.add_argument("data_dir", help="folder with the runner's tables (../shared/data/gait)")
    ap.add_argument("-o", "--output", help="summary JSON to write")
    ap.add_argument("--rows", help="comma-separated model rows (default all)")
    args = ap.parse_args(argv)
    try:
        summary = run_real_runner(
            args.data_dir, args.rows.split(",") if args.rows else None, progress=lambda m: print(m, file=sys.stderr)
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
