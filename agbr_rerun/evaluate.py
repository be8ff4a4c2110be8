"""Per-stride displacement, residuals and the paper's loss (design, "Evaluation")."""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .errors import ModelError
from .se2 import integrate_body_velocity, stride_batch

COORDS = ("x", "y", "theta")


def stride_displacements(v: np.ndarray, stride_starts: np.ndarray, dt: float) -> np.ndarray:
    """Displacement (S, 3) of each stride [starts[i], starts[i+1]) in its start frame, from v (T, 3).

    A stride containing a NaN velocity gets a NaN displacement."""
    v = np.asarray(v, float)
    starts = np.asarray(stride_starts, int)
    if len(starts) < 2:
        return np.zeros((0, 3))
    if (np.diff(starts) <= 0).any() or starts[0] < 0 or starts[-1] > len(v):
        raise ModelError(f"stride_starts must increase within [0, {len(v)}], got {starts.tolist()}")
    seg = stride_batch(starts).gather(v, fill=0.0)  # padding integrates to nothing
    disp = integrate_body_velocity(seg, dt)[:, -1]
    disp[~np.isfinite(seg).all(axis=(1, 2))] = np.nan
    return disp


def stride_loss(pred: np.ndarray, truth: np.ndarray) -> float:
    """Σ_c RMS(pred_c − truth_c) / (√2 · std(truth_c)) over c ∈ (x, y, θ); rows with NaN are dropped.

    0 for a perfect model, → 3 for a random permutation of the truth, 3/√2 for the mean."""
    pred, truth = np.atleast_2d(pred), np.atleast_2d(truth)
    if pred.shape != truth.shape or pred.shape[-1] != 3:
        raise ModelError(f"pred {pred.shape} and truth {truth.shape} must both be (S, 3)")
    ok = np.isfinite(pred).all(axis=1) & np.isfinite(truth).all(axis=1)
    if ok.sum() < 2:
        return float("nan")
    return float(np.sum(residual_rms(pred[ok], truth[ok]) / (np.sqrt(2) * truth[ok].std(axis=0))))


def residual_rms(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """RMS of pred − truth per coordinate (3,), NaN rows dropped."""
    ok = np.isfinite(pred).all(axis=1) & np.isfinite(truth).all(axis=1)
    return np.sqrt(np.mean((pred[ok] - truth[ok]) ** 2, axis=0))


def loss_table(results: Mapping[tuple[str, str], tuple[np.ndarray, np.ndarray]]) -> list[dict]:
    """Rows {set, model, loss, rms_x, rms_y, rms_theta, n_strides} from {(set, model): (pred, truth)}."""
    rows = []
    for (name, model), (pred, truth) in results.items():
        ok = np.isfinite(pred).all(axis=1) & np.isfinite(truth).all(axis=1)
        rms = residual_rms(pred, truth) if ok.any() else np.full(3, np.nan)
        rows.append({"set": name, "model": model, "loss": stride_loss(pred, truth),
                     **{f"rms_{c}": float(r) for c, r in zip(COORDS, rms)}, "n_strides": int(ok.sum())})
    return rows
