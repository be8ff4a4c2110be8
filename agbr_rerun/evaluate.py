"""Per-stride displacement, residuals and the paper's loss (design, "Evaluation")."""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .errors import ModelError

COORDS = ("x", "y", "theta")


def integrate_body_velocity(v: np.ndarray, dt: float) -> np.ndarray:
    """Poses (..., L+1, 3) = (x, y, θ) from the identity, integrating body velocities v (..., L, 3)
    (v_x, v_y m/s, ω rad/s), each held constant over its step of `dt` seconds (exact SE(2) exponential,
    so a constant twist traces an exact circular arc)."""
    v = np.asarray(v, float)
    a = v[..., 2] * dt
    small = np.abs(a) < 1e-8
    a_safe = np.where(small, 1.0, a)
    s = np.where(small, 1 - a**2 / 6, np.sin(a_safe) / a_safe)
    c = np.where(small, a / 2, (1 - np.cos(a_safe)) / a_safe)
    # step displacement in the frame at the start of the step
    dx = (s * v[..., 0] - c * v[..., 1]) * dt
    dy = (c * v[..., 0] + s * v[..., 1]) * dt
    zero = np.zeros(v.shape[:-2] + (1,))
    theta = np.concatenate([zero, np.cumsum(a, axis=-1)], axis=-1)
    ct, st = np.cos(theta[..., :-1]), np.sin(theta[..., :-1])
    x = np.concatenate([zero, np.cumsum(ct * dx - st * dy, axis=-1)], axis=-1)
    y = np.concatenate([zero, np.cumsum(st * dx + ct * dy, axis=-1)], axis=-1)
    return np.stack([x, y, theta], axis=-1)


def stride_displacements(v: np.ndarray, stride_starts: np.ndarray, dt: float) -> np.ndarray:
    """Displacement (S, 3) of each stride [starts[i], starts[i+1]) in its start frame, from v (T, 3).

    A stride containing a NaN velocity gets a NaN displacement."""
    v = np.asarray(v, float)
    starts = np.asarray(stride_starts, int)
    if len(starts) < 2:
        return np.zeros((0, 3))
    lengths = np.diff(starts)
    if (lengths <= 0).any() or starts[0] < 0 or starts[-1] > len(v):
        raise ModelError(f"stride_starts must increase within [0, {len(v)}], got {starts.tolist()}")
    L = lengths.max()
    idx = starts[:-1, None] + np.arange(L)[None]
    inside = np.arange(L)[None] < lengths[:, None]
    seg = np.where(inside[..., None], v[np.minimum(idx, len(v) - 1)], 0.0)  # padding integrates to nothing
    disp = integrate_body_velocity(seg, dt)[:, -1]
    bad = ~(np.isfinite(seg) | ~inside[..., None]).all(axis=(1, 2))
    disp[bad] = np.nan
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
