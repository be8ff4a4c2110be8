"""Reference rows of the loss tables: what a model-free or all-knowing predictor scores on the same strides.

Each reference maps (the first model's fitted pipeline, the training recordings, the test recordings, the
first model's test predictions) to predicted per-stride displacements (S, 3), stacked over the test trials
in the order of the predictions' `disp_true`, or None when it cannot be formed (e.g. no ground truth). Every
model shares the shape basis, phase and strides of one experiment (same training trials), so the first
model's strides are every model's; the pipeline gives a reference that learns from the training strides
their features and strides (`pipeline.features_from(rec.kin)`). `REFERENCES` lists them in table order.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from ..evaluate import stride_displacements
from ..pipeline import MotilityPipeline, TrialPrediction
from .recordings import Recording

Reference = Callable[[MotilityPipeline, Sequence[Recording], Sequence[Recording], Sequence[TrialPrediction]],
                     "np.ndarray | None"]


def mean_of_test_set(pipeline: MotilityPipeline, train: Sequence[Recording], tests: Sequence[Recording],
                     preds: Sequence[TrialPrediction]) -> np.ndarray:
    """Every test stride predicted as the test set's own mean displacement (uses the test data; its
    loss is 3/√2 by construction)."""
    dt = np.concatenate([q.disp_true for q in preds])
    ok = np.isfinite(dt).all(axis=1)
    return np.where(ok[:, None], np.nanmean(dt, axis=0), np.nan)


def oracle(pipeline: MotilityPipeline, train: Sequence[Recording], tests: Sequence[Recording],
           preds: Sequence[TrialPrediction]) -> np.ndarray | None:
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


#: the reference rows of every test set, in table order: name → reference
REFERENCES: dict[str, Reference] = {"mean": mean_of_test_set, "oracle": oracle}
