"""Fair references for per-stride predictions, and paired cluster-bootstrap intervals for loss differences.

A reference that uses the test data (the test set's own mean stride, the oracle) says how hard a set is;
it is never a baseline. The fair ones here see only the training strides:

- `training_mean`: every test stride predicted as the training strides' mean displacement;
- `StrideRidge`: a ridge regression of each stride's displacement (x, y, θ) on per-stride features
  that need no model of the map — the stride-mean shape r̄, the RMS shape velocity, and the duration.

`paired_bootstrap` resamples test *trials* (clusters; the strides of a trial stay together, since they
share the trial's drift and noise) and recomputes a set-level statistic of two predictions on the same
resampled strides, so the interval of their difference accounts for the pairing.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from .errors import ModelError


def stride_features(X: np.ndarray, stride_starts: np.ndarray, dt: float) -> np.ndarray:
    """Per-stride features (S, d + 1 + 1) of inputs X (T, 2d) = (r, ṙ): the stride-mean r (d), the RMS
    of ṙ over the stride (1, all components together), and the duration (s). NaN rows (gaps) are left
    out of the means; a stride without a finite row gets NaN features."""
    X = np.asarray(X, float)
    starts = np.asarray(stride_starts, np.int64)
    if X.ndim != 2 or X.shape[1] % 2:
        raise ModelError(f"stride_features: X must be (T, 2d) = (r, ṙ), got shape {X.shape}")
    if len(starts) < 2:
        return np.zeros((0, X.shape[1] // 2 + 2))
    d = X.shape[1] // 2
    ok = np.isfinite(X).all(axis=1)
    Xz = np.where(ok[:, None], X, 0.0)
    n = np.add.reduceat(ok.astype(float), starts[:-1])
    with np.errstate(invalid="ignore", divide="ignore"):
        r_mean = np.add.reduceat(Xz[:, :d], starts[:-1], axis=0) / n[:, None]
        rd_rms = np.sqrt(np.add.reduceat((Xz[:, d:] ** 2).sum(axis=1), starts[:-1]) / n)
    out = np.column_stack([r_mean, rd_rms, np.diff(starts) * dt])
    out[n == 0] = np.nan
    return out


def training_mean(train_disp: np.ndarray, n_test: int) -> np.ndarray:
    """(n_test, 3): every test stride predicted as the mean of the finite training displacements."""
    d = np.asarray(train_disp, float)
    ok = np.isfinite(d).all(axis=1)
    if not ok.any():
        raise ModelError("training_mean: no finite training stride")
    return np.broadcast_to(d[ok].mean(axis=0), (n_test, 3)).copy()


class StrideRidge:
    """Ridge regression of per-stride displacement (S, 3) on per-stride features (S, F), with features
    standardised on the training strides; `alpha` is per training stride (the penalty is alpha · S)."""

    def __init__(self, alpha: float = 1.0):
        self.alpha = alpha

    def fit(self, features: np.ndarray, disp: np.ndarray) -> StrideRidge:
        F, Y = np.asarray(features, float), np.asarray(disp, float)
        ok = np.isfinite(F).all(axis=1) & np.isfinite(Y).all(axis=1)
        if ok.sum() < 2:
            raise ModelError(f"StrideRidge.fit: {int(ok.sum())} usable training strides, need at least 2")
        F, Y = F[ok], Y[ok]
        self.mean_, sd = F.mean(axis=0), F.std(axis=0)
        self.scale_ = np.where(sd > 0, sd, 1.0)
        Z = (F - self.mean_) / self.scale_
        self.intercept_ = Y.mean(axis=0)
        self.coef_ = np.linalg.solve(Z.T @ Z + self.alpha * len(Z) * np.eye(Z.shape[1]), Z.T @ (Y - self.intercept_))
        return self

    def predict(self, features: np.ndarray) -> np.ndarray:
        """(S, 3) displacements; NaN for strides with NaN features."""
        if not hasattr(self, "coef_"):
            raise ModelError("StrideRidge is not fitted: call fit() first")
        return self.intercept_ + ((np.asarray(features, float) - self.mean_) / self.scale_) @ self.coef_


def paired_bootstrap(
    statistic: Callable[[np.ndarray, np.ndarray], float],
    pred_a: Sequence[np.ndarray],
    pred_b: Sequence[np.ndarray],
    truth: Sequence[np.ndarray],
    *,
    n_boot: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, float]:
    """Paired cluster bootstrap of statistic(a) − statistic(b) over trials.

    pred_a, pred_b, truth: one (S_i, 3) array per test trial (the same strides in all three).
    `statistic(pred, truth)` is computed on the strides of the resampled trials, e.g. `stride_loss`.
    Returns {"diff": the difference on the data, "lo", "hi": the percentile interval at `level`,
    "p_le_0": the fraction of bootstrap differences ≤ 0, "n_trials", "n_boot"}.
    """
    k = len(truth)
    if not (len(pred_a) == len(pred_b) == k) or k < 2:
        raise ModelError(
            f"paired_bootstrap needs the same >= 2 trials for both predictions, got {len(pred_a)}, {len(pred_b)}, {k}"
        )
    for i, (a, b, t) in enumerate(zip(pred_a, pred_b, truth)):
        if np.shape(a) != np.shape(t) or np.shape(b) != np.shape(t):
            raise ModelError(
                f"paired_bootstrap: trial {i} has predictions {np.shape(a)}, {np.shape(b)} for truth {np.shape(t)}"
            )
    A, B, T = (np.concatenate(x) for x in (pred_a, pred_b, truth))
    owner = np.repeat(np.arange(k), [len(t) for t in truth])
    rows = [np.flatnonzero(owner == i) for i in range(k)]
    rng = np.random.default_rng(seed)
    diffs = np.empty(n_boot)
    for j in range(n_boot):  # one resample per iteration; each is a vectorised statistic over its strides
        idx = np.concatenate([rows[i] for i in rng.integers(k, size=k)])
        diffs[j] = statistic(A[idx], T[idx]) - statistic(B[idx], T[idx])
    tail = (1.0 - level) / 2.0
    lo, hi = np.nanquantile(diffs, [tail, 1.0 - tail])
    return {
        "diff": float(statistic(A, T) - statistic(B, T)),
        "lo": float(lo),
        "hi": float(hi),
        "p_le_0": float(np.mean(diffs <= 0)),
        "n_trials": k,
        "n_boot": n_boot,
    }
