"""Calibration of the per-stride uncertainty on held-out strides of the training conditions (the table in
docs/models.md).

`python -m agbr_rerun.examples.calibration [--recordings recordings] [--quick] [--correlation 1.0]` fits
each model (the variant `experiments.CHOSEN` names) on all training trials of an experiment but one and
predicts the strides of the one left out (every training trial in turn). It prints, per coordinate, the
coverage of the nominal 50 % and 90 % central intervals of `TrialPrediction.disp_cov`:
- raw: the covariance as propagated from the models' per-step predictive covariances;
- calibrated: scaled by `evaluate.fit_disp_cov_scale` fitted on the *other* held-out trials only
  (cross-fitted, so no stride calibrates its own interval),
and the scale fitted on all held-out trials (what `model.set_disp_cov_scale` would store for the test sets).
Test trials are not read.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .. import experiments as ex
from ..evaluate import cross_fitted_calibration
from ..experiments.runner import _make
from ..pipeline import MotilityPipeline

LEVELS = (0.5, 0.9)


def held_out(root: Path, exp: str, model: str, quick: bool, correlation: float):
    """Per training trial left out: (disp_pred, disp_cov, disp_true) of its strides."""
    entries = [e for e in ex.load_manifest(root) if e["experiment"] == exp and e["split"] == "train"]
    recs = ex.load_recordings(root, entries, MotilityPipeline("phase"))
    label = ex.CHOSEN.get(exp, {}).get(model, ex.VARIANTS[model][0].label)
    variant = next(c for c in ex.VARIANTS[model] if c.label == label)
    out = []
    for v in recs:
        p = _make(model, variant, quick, None).fit(None, kins=[r.kin for r in recs if r is not v])
        q = p.predict_trial(feats=p.features_from(v.kin), correlation=correlation)
        out.append((q.disp_pred, q.disp_cov, q.disp_true))
    return label, out


def calibration_rows(folds) -> dict:
    """Raw and cross-fitted coverage {level: (3,)} and the scale fitted on all folds."""
    raw, cal, scale = cross_fitted_calibration(folds, LEVELS)
    n = int(sum(np.isfinite(p).all(axis=1).sum() for p, _, _ in folds))
    return {"n": n, "raw": raw, "calibrated": cal, "scale": scale}


def _pct(v) -> str:
    return "/".join(f"{100 * x:.0f}" for x in v)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--recordings", default="recordings")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--correlation", type=float, default=1.0)
    p.add_argument("--json", help="also write the numbers to this file")
    a = p.parse_args(argv)
    print(
        "| experiment | model | strides | raw 50 % (x/y/θ) | raw 90 % | calibrated 50 % | calibrated 90 % "
        "| scale (x/y/θ) |\n|---|---|---:|---|---|---|---|---|"
    )
    record = {}
    for exp in ("bigant", "multipod"):
        for model in ex.MODEL_NAMES:
            label, folds = held_out(Path(a.recordings), exp, model, a.quick, a.correlation)
            r = calibration_rows(folds)
            print(
                f"| {exp} | {model} ({label}) | {r['n']} | {_pct(r['raw'][0.5])} | {_pct(r['raw'][0.9])} | "
                f"{_pct(r['calibrated'][0.5])} | {_pct(r['calibrated'][0.9])} | "
                f"{'/'.join(f'{s:.2f}' for s in r['scale'])} |",
                flush=True,
            )
            record[f"{exp}/{model}"] = {
                "variant": label,
                "n": r["n"],
                "scale": r["scale"].tolist(),
                **{f"{k}_{int(100 * lv)}": r[k][lv].tolist() for k in ("raw", "calibrated") for lv in LEVELS},
            }
    if a.json:
        Path(a.json).write_text(json.dumps({"correlation": a.correlation, "quick": a.quick, "rows": record}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
