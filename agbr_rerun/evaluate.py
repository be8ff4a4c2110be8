"""Per-stride displacement, residuals and the paper's loss (design, "Evaluation"); the propagation of
per-step predictive covariances to the stride displacement, and the calibration of its intervals."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from scipy.stats import norm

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
        rows.append(
            {
                "set": name,
                "model": model,
                "loss": stride_loss(pred, truth),
                **{f"rms_{c}": float(r) for c, r in zip(COORDS, rms)},
                "n_strides": int(ok.sum()),
            }
        )
    return rows


def _sym_sqrt(cov: np.ndarray) -> np.ndarray:
    """Symmetric square roots (..., n, n) of positive semi-definite matrices (negative rounding clipped)."""
    lam, Q = np.linalg.eigh(cov)
    return (Q * np.sqrt(np.maximum(lam, 0.0))[..., None, :]) @ np.swapaxes(Q, -1, -2)


def _white_jacobians(poses: np.ndarray, dt: float) -> np.ndarray:
    """∂ final displacement / ∂ v_t (S, L, 3, 3) from the poses (S, L+1, 3) of the integration in the
    stride's start frame: a change δ of step t's body velocity moves the end by
    dt (R(θ̄_t) δ_xy + δ_ω J (p_L − p̄_t), δ_ω), with θ̄_t, p̄_t the step's mid heading and position
    (the arc's own turn within the step, exact to second order in dt) and J the rotation by +90°."""
    mid = 0.5 * (poses[:, 1:] + poses[:, :-1])
    c, s = np.cos(mid[..., 2]), np.sin(mid[..., 2])
    arm = poses[:, -1:, :2] - mid[..., :2]  # (S, L, 2): p_L − p̄_t
    J = np.zeros(mid.shape[:2] + (3, 3))
    J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1] = c, -s, s, c
    J[..., 0, 2], J[..., 1, 2], J[..., 2, 2] = -arm[..., 1], arm[..., 0], 1.0
    return J * dt


def stride_displacement_cov(
    v: np.ndarray, cov: np.ndarray, inside: np.ndarray, dt: float, correlation: float = 1.0
) -> np.ndarray:
    """Covariance (S, 3, 3) of the stride displacements (x, y, θ) of S batched strides.

    Parameters
    ----------
    v : (S, L, 3)
        Predicted body velocities (v_x, v_y, ω) of each step (the rollout's mean).
    cov : (S, L, 3, 3)
        Their predictive covariances.
    inside : (S, L) bool
        The strides' own steps (`se2.StrideBatch.inside`); padded steps integrate to nothing.
    dt : float
        Step length, s.
    correlation : float in [0, 1]
        How the velocity errors e_t of one stride are correlated in time. e_t = Σ_t^½ (√ρ ξ + √(1 − ρ) η_t)
        with ξ ~ N(0, I) shared by the whole stride and η_t ~ N(0, I) white: ρ = 1 (default) is an error
        that persists over the stride, ρ = 0 independent steps. In a free-running rollout the error is
        mostly the model's offset from this stride's own behaviour (the within-component scatter, the
        branch mixture), which persists from step to step; independent steps would shrink the
        displacement's spread by about √L.

    The shared part is propagated with the unscented transform (sigma points ξ = ±√3 e_i, weights 1/6,
    each a full SE(2) integration, batched with the strides); the white part to first order
    (Σ_t J_t Σ_t J_tᵀ with J_t the sensitivity of the end pose to step t, `_white_jacobians`).
    """
    v, cov = np.asarray(v, float), np.asarray(cov, float)
    inside = np.asarray(inside, bool)
    S, L, n = v.shape
    if cov.shape != (S, L, n, n) or inside.shape != (S, L) or n != 3:
        raise ModelError(
            f"stride_displacement_cov: need v (S, L, 3), cov (S, L, 3, 3) and inside (S, L); "
            f"got {v.shape}, {cov.shape}, {inside.shape}"
        )
    if not 0.0 <= correlation <= 1.0:
        raise ModelError(f"stride_displacement_cov: correlation must be in [0, 1], got {correlation!r}")
    v = np.where(inside[..., None], v, 0.0)
    cov = np.where(inside[..., None, None], cov, 0.0)
    out = np.zeros((S, n, n))
    if correlation > 0:
        root = _sym_sqrt(cov) * np.sqrt(correlation * n)  # (S, L, 3, 3); column i = step t's point i
        pts = np.concatenate([root, -root], axis=-1)  # (S, L, 3, 2n)
        sigma = v[:, None] + np.moveaxis(pts, -1, 1)  # (S, 2n, L, 3)
        ends = integrate_body_velocity(sigma, dt)[:, :, -1]  # (S, 2n, 3)
        dev = ends - ends.mean(axis=1, keepdims=True)
        out += np.swapaxes(dev, 1, 2) @ dev / (2 * n)
    if correlation < 1:
        J = _white_jacobians(integrate_body_velocity(v, dt), dt)
        out += (1.0 - correlation) * np.einsum("slij,sljk,slmk->sim", J, cov, J)
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def interval_coverage(
    pred: np.ndarray, cov: np.ndarray, truth: np.ndarray, levels: Sequence[float] = (0.5, 0.9)
) -> dict[float, np.ndarray]:
    """Fraction (3,) of strides whose truth lies in the central interval pred ± z σ of each nominal level,
    per coordinate (σ² the diagonal of cov), from pred (S, 3), cov (S, 3, 3), truth (S, 3).

    Rows with a non-finite value or a zero variance are dropped; NaN when none is left."""
    pred, cov, truth = np.asarray(pred, float), np.asarray(cov, float), np.asarray(truth, float)
    if pred.shape != truth.shape or pred.ndim != 2 or cov.shape != pred.shape + pred.shape[-1:]:
        raise ModelError(
            f"interval_coverage: need pred (S, c), cov (S, c, c), truth (S, c); "
            f"got {pred.shape}, {cov.shape}, {truth.shape}"
        )
    z = standard_errors(pred, cov, truth)
    ok = np.isfinite(z).all(axis=1)
    out = {}
    for level in levels:
        if not 0.0 < level < 1.0:
            raise ModelError(f"interval_coverage: levels must be in (0, 1), got {level!r}")
        half = norm.ppf(0.5 + 0.5 * level)
        out[level] = (np.abs(z[ok]) <= half).mean(axis=0) if ok.any() else np.full(pred.shape[1], np.nan)
    return out


def standard_errors(pred: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(truth − pred) / σ per coordinate (S, c), σ² the diagonal of cov (S, c, c); NaN where σ = 0 or any
    input is not finite."""
    sd = np.sqrt(np.diagonal(cov, axis1=-2, axis2=-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        z = (truth - pred) / sd
    bad = ~(np.isfinite(z).all(axis=1) & (sd > 0).all(axis=1))
    z[bad] = np.nan
    return z


def fit_disp_cov_scale(
    pred: np.ndarray, cov: np.ndarray, truth: np.ndarray, levels: Sequence[float] = (0.5, 0.9)
) -> np.ndarray:
    """Standard-deviation multipliers (c,) that calibrate the central intervals of pred (S, c) ± z σ
    (σ² the diagonal of cov (S, c, c)) on held-out truth (S, c): per coordinate the geometric mean over
    `levels` of q_level(|z|) / z_level, the scale that would make each level's coverage exact on these
    strides (the levels' scales differ when the errors have heavier tails than a Gaussian; the
    geometric mean splits the difference). Fit it on strides the model was not fitted on (validation
    folds of the training trials) and store it with `model.set_disp_cov_scale`."""
    z = standard_errors(np.asarray(pred, float), np.asarray(cov, float), np.asarray(truth, float))
    a = np.abs(z[np.isfinite(z).all(axis=1)])
    if len(a) < 2:
        raise ModelError(f"fit_disp_cov_scale: need at least 2 strides with finite errors, got {len(a)}")
    logs = [np.log(np.quantile(a, level, axis=0) / norm.ppf(0.5 + 0.5 * level)) for level in levels]
    return np.exp(np.mean(logs, axis=0))


def scale_disp_cov(cov: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """cov (S, c, c) with standard deviations × scale (c,): diag(s) cov diag(s)."""
    s = np.asarray(scale, float)
    return np.asarray(cov, float) * s[:, None] * s[None, :]


def cross_fitted_calibration(
    folds: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], levels: Sequence[float] = (0.5, 0.9)
) -> tuple[dict[float, np.ndarray], dict[float, np.ndarray], np.ndarray]:
    """Coverage on held-out folds [(pred (S_i, c), cov (S_i, c, c), truth (S_i, c)), ...] (≥ 2 folds):
    raw {level: (c,)}; calibrated, each fold's intervals scaled by `fit_disp_cov_scale` of the *other*
    folds (so no stride calibrates its own interval); and the scale (c,) fitted on all folds (what a model
    fitted on every fold's data would store with `set_disp_cov_scale`)."""
    if len(folds) < 2:
        raise ModelError(f"cross_fitted_calibration: need at least 2 held-out folds, got {len(folds)}")
    P, C, T = (np.concatenate(a) for a in zip(*folds))
    scaled = []
    for j, (_, cov, _) in enumerate(folds):
        others = [f for i, f in enumerate(folds) if i != j]
        scaled.append(
            scale_disp_cov(cov, fit_disp_cov_scale(*(np.concatenate(a) for a in zip(*others)), levels=levels))
        )
    return (
        interval_coverage(P, C, T, levels),
        interval_coverage(P, np.concatenate(scaled), T, levels),
        fit_disp_cov_scale(P, C, T, levels=levels),
    )
