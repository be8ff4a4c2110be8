"""Reference rows of the loss tables: what a model-free or all-knowing predictor scores on the same strides.

Each reference maps (the first model's fitted pipeline, the training recordings, the test recordings, the
first model's test predictions) to predicted per-stride displacements (S, 3), stacked over the test trials
in the order of the predictions' `disp_true`, or None when it cannot be formed (e.g. no ground truth). Every
model shares the strides of one experiment (same training trials, same phase estimator), so the first
model's strides are every model's; the pipeline gives a reference that learns from the training strides
their features and strides (`pipeline.features_from(rec.kin)`). `REFERENCES` lists them in table order and
`REFERENCE_LABELS` gives each its name in tables.

Two are fair baselines (they see only the training strides): `train_mean` (every test stride predicted as
the training strides' mean displacement) and `ridge` (`StrideRidge` on `stride_features`: stride-mean r,
RMS ṙ and duration → displacement; its alpha is chosen on the validation folds of the training trials
from `RIDGE_ALPHAS`). Two use the test data and only say how hard a set is: `mean` (the test set's own
mean displacement; loss 3/√2 by construction) and `oracle` (the true v_b over each measured stride).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from ..evaluate import stride_displacements, stride_loss
from ..pipeline import MotilityPipeline, TrialPrediction
from ..references import StrideRidge, stride_features, training_mean
from .recordings import Recording

Reference = Callable[
    [MotilityPipeline, Sequence[Recording], Sequence[Recording], Sequence[TrialPrediction]], "np.ndarray | None"
]
#: the ridge penalties (per training stride, on standardised features) tried on the validation folds
RIDGE_ALPHAS = (1e-3, 1e-2, 1e-1, 1.0, 10.0)


def _strides(pipeline: MotilityPipeline, rec: Recording) -> tuple[np.ndarray, np.ndarray]:
    """Per-stride features (S, F) and measured displacements (S, 3) of one recording (NaN rows for
    strides across a gap)."""
    f = pipeline.features_from(rec.kin)
    dt = 1.0 / rec.kin.rate
    disp = stride_displacements(rec.kin.v_body, f.stride_starts, dt)
    feats = stride_features(f.X, f.stride_starts, dt)
    disp[~f.stride_valid] = np.nan
    feats[~f.stride_valid] = np.nan
    return feats, disp


def mean_of_test_set(
    pipeline: MotilityPipeline, train: Sequence[Recording], tests: Sequence[Recording], preds: Sequence[TrialPrediction]
) -> np.ndarray:
    """Every test stride predicted as the test set's own mean displacement (uses the test data; its
    loss is 3/√2 by construction)."""
    dt = np.concatenate([q.disp_true for q in preds])
    ok = np.isfinite(dt).all(axis=1)
    return np.where(ok[:, None], np.nanmean(dt, axis=0), np.nan)


def train_mean(
    pipeline: MotilityPipeline, train: Sequence[Recording], tests: Sequence[Recording], preds: Sequence[TrialPrediction]
) -> np.ndarray:
    """Every test stride predicted as the training strides' mean displacement."""
    disp = np.concatenate([_strides(pipeline, r)[1] for r in train])
    n = sum(len(q.disp_true) for q in preds)
    dt = np.concatenate([q.disp_true for q in preds])
    out = training_mean(disp, n)
    out[~np.isfinite(dt).all(axis=1)] = np.nan
    return out


def _ridge_folds(train: Sequence[Recording]) -> list[tuple[list[int], list[int]]]:
    """Validation folds over training recordings (indices): each trial held out in turn."""
    return [([j for j in range(len(train)) if j != i], [i]) for i in range(len(train))] if len(train) > 1 else []


def ridge_alpha(pipeline: MotilityPipeline, train: Sequence[Recording]) -> float:
    """The `RIDGE_ALPHAS` value with the lowest mean validation loss, holding each training trial out."""
    per = [_strides(pipeline, r) for r in train]
    folds = _ridge_folds(train)
    if not folds:
        return 1.0
    scores = []
    for a in RIDGE_ALPHAS:
        losses = []
        for fit_i, val_i in folds:
            F = np.concatenate([per[i][0] for i in fit_i])
            Y = np.concatenate([per[i][1] for i in fit_i])
            Fv = np.concatenate([per[i][0] for i in val_i])
            Yv = np.concatenate([per[i][1] for i in val_i])
            losses.append(stride_loss(StrideRidge(a).fit(F, Y).predict(Fv), Yv))
        scores.append(np.mean(losses))
    return float(RIDGE_ALPHAS[int(np.nanargmin(scores))])


def ridge(
    pipeline: MotilityPipeline, train: Sequence[Recording], tests: Sequence[Recording], preds: Sequence[TrialPrediction]
) -> np.ndarray:
    """`StrideRidge` fitted on the training strides (alpha from `ridge_alpha`), predicting each test
    stride from its own features."""
    per = [_strides(pipeline, r) for r in train]
    model = StrideRidge(ridge_alpha(pipeline, train)).fit(
        np.concatenate([p[0] for p in per]), np.concatenate([p[1] for p in per])
    )
    dt = 1.0 / tests[0].kin.rate
    feats = []
    for r, q in zip(tests, preds):
        f = pipeline.features_from(r.kin)
        F = stride_features(f.X, q.stride_starts, dt)
        F[~q.stride_valid] = np.nan
        feats.append(F)
    return model.predict(np.concatenate(feats))


def oracle(
    pipeline: MotilityPipeline, train: Sequence[Recording], tests: Sequence[Recording], preds: Sequence[TrialPrediction]
) -> np.ndarray | None:
    """The true v_b (in the measured body frame) integrated over each measured stride: the
    measurement-noise floor. None when a test trial has no ground truth."""
    if any(r.truth_v_body is None for r in tests):
        return None
    out = []
    for r, q in zip(tests, preds):
        d = stride_displacements(r.truth_v_body, q.stride_starts, 1.0 / r.kin.rate)
        d[~q.stride_valid] = np.nan
        out.append(d)
    return np.concatenate(out)


#: the reference rows of every test set, in table order: key → reference
REFERENCES: dict[str, Reference] = {
    "train_mean": train_mean,
    "ridge": ridge,
    "mean": mean_of_test_set,
    "oracle": oracle,
}
#: each reference's name in tables (the `mean` key is kept for readers of older evaluation files)
REFERENCE_LABELS: dict[str, str] = {
    "train_mean": "training mean stride",
    "ridge": "per-stride ridge",
    "mean": "test-set mean (uses test data)",
    "oracle": "oracle (uses truth)",
}
