"""Gaussian kernels for mixtures of K full-covariance components in D dimensions: Cholesky precision
factors, squared Mahalanobis distances and log densities of many rows at once, the conditional
Gaussians N(y | x) of a joint (y, x), and a row-wise log-sum-exp. Pure functions on arrays.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy.stats import chi2

from ..errors import ModelError
from .slopes import conditional_slopes

#: log(2π)
LOG_2PI = math.log(2.0 * math.pi)
#: float64 elements of one (rows, K, D) temporary: chunk rows so that it stays ~32 MB
CHUNK_FLOATS = 4_000_000


def precision_cholesky(cov: np.ndarray, owner: str = "GBR") -> tuple[np.ndarray, np.ndarray]:
    """Cholesky factors of the precisions of covariances `cov` (K, D, D).

    Returns
    -------
    prec_chol : (K, D, D)
        P_k = L_k⁻ᵀ with S_k = L_k L_kᵀ, so that (z − μ)ᵀ S_k⁻¹ (z − μ) = |(z − μ)ᵀ P_k|².
    half_logdet : (K,)
        ½ log|S_k⁻¹| = −Σ log diag(L_k).

    Raises ModelError (naming `owner`) when a covariance is not positive definite.
    """
    try:
        L = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError as exc:
        raise ModelError(f"{owner}: a component covariance is not positive definite ({exc})") from exc
    P = np.swapaxes(np.linalg.inv(L), 1, 2)
    return P, -np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)


@functools.lru_cache(maxsize=16)
def chi2_quantile(q: float, dof: int) -> float:
    """The q-quantile of χ²(dof), cached: scipy's ppf takes ~0.1 ms, too slow for every rollout step."""
    return float(chi2.ppf(q, dof))


def row_logsumexp(a: np.ndarray) -> np.ndarray:
    """Row-wise log-sum-exp (N, 1) of finite a (N, K); 3× faster than scipy's general one here."""
    m = a.max(axis=1, keepdims=True)
    return m + np.log(np.exp(a - m).sum(axis=1, keepdims=True))


def mahalanobis_logpdf(
    Z: np.ndarray, means: np.ndarray, prec_chol: np.ndarray, half_logdet: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Squared Mahalanobis distances and log densities of rows Z (N, D) under K Gaussians.

    Parameters
    ----------
    Z : (N, D)
    means : (K, D)
    prec_chol, half_logdet : (K, D, D), (K,)
        From `precision_cholesky`.

    Returns
    -------
    maha : (N, K)
        (z_n − μ_k)ᵀ S_k⁻¹ (z_n − μ_k).
    logpdf : (N, K)
        log N(z_n | μ_k, S_k).
    """
    K, D, _ = prec_chol.shape
    # one BLAS matmul over all components ((z-μ)P = zP - μP); einsum here ran 3× slower
    sol = (Z @ prec_chol.transpose(1, 0, 2).reshape(D, K * D)).reshape(len(Z), K, D)
    sol -= np.einsum("kd,kde->ke", means, prec_chol)
    maha = np.einsum("nke,nke->nk", sol, sol)
    return maha, half_logdet[None] - 0.5 * (D * LOG_2PI + maha)


def conditional_whitener(
    means: np.ndarray, cov: np.ndarray, n_out: int, owner: str = "GBR"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The conditionals N(y | x) of K joint Gaussians over z = (y, x), set up for `conditional_logpdf`.

    N(y, x) = N(x) N(y | x), with E[y | x] = μ_y + B (x − μ_x), B = S_yx S_xx⁻¹, and covariance
    S_yy − B S_xy. With P_c the Cholesky precision factor of that covariance, the whitened residual
    (y − B x − b) P_c is (y, x) W − h: one matmul over all components.

    Parameters
    ----------
    means : (K, D)
    cov : (K, D, D)
    n_out : int
        The first `n_out` coordinates are y.

    Returns
    -------
    whitener : (D, n_out · K)
        W with columns j·K + k: rows times it, reshaped (N, n_out, K), are the whitened residuals
        before the offset.
    whitened_mean : (n_out, K)
        h.
    half_logdet : (K,)
        ½ log|(S_yy − B S_xy)⁻¹|.
    """
    n = n_out
    B = conditional_slopes(cov, n)
    Pc, half_logdet = precision_cholesky(cov[:, :n, :n] - B @ cov[:, n:, :n], owner)
    W = np.concatenate([Pc, -np.swapaxes(B, 1, 2) @ Pc], axis=1)  # (K, D, n)
    whitener = W.transpose(1, 2, 0).reshape(W.shape[1], -1)  # columns j·K + k: (N, n, K) result slabs
    whitened_mean = np.einsum("ki,kij->jk", means[:, :n] - np.einsum("kij,kj->ki", B, means[:, n:]), Pc)
    return whitener, whitened_mean, half_logdet


def conditional_logpdf(
    ys: np.ndarray, xs: np.ndarray, whitener: np.ndarray, whitened_mean: np.ndarray, half_logdet: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Conditional squared Mahalanobis distances (N, K) and log N_k(y | x) (N, K) of rows ys (N, n_out)
    given xs (N, n_in), with the arrays of `conditional_whitener`."""
    n, K = whitened_mean.shape
    sol = (np.hstack([ys, xs]) @ whitener).reshape(len(xs), n, K)
    sol -= whitened_mean
    sol *= sol
    maha = sol.sum(axis=1)
    return maha, half_logdet[None] - 0.5 * (n * LOG_2PI + maha)


def line_scatter_cov(cov: np.ndarray, slopes: np.ndarray) -> np.ndarray:
    """Covariance (K, n_out, n_out) of y − A_k x under each joint Gaussian: the scatter of y about the
    component's slope line, S_yy − A S_xy − S_yx Aᵀ + A S_xx Aᵀ (the conditional covariance
    S_yy − S_yx S_xx⁻¹ S_xy when A is the conditional slope). Made exactly symmetric.

    Parameters
    ----------
    cov : (K, D, D)
        Joint covariances ordered z = (y, x).
    slopes : (K, n_out, n_in)
    """
    n = slopes.shape[1]
    cross = slopes @ cov[:, n:, :n]  # A S_xy
    out = cov[:, :n, :n] - cross - np.swapaxes(cross, 1, 2) + slopes @ cov[:, n:, n:] @ np.swapaxes(slopes, 1, 2)
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def mixture_cov(
    resp: np.ndarray, local: np.ndarray, mean: np.ndarray, within: np.ndarray, factor: np.ndarray | None = None
) -> np.ndarray:
    """Covariance (N, n, n) of a mixture of Gaussians per row:
    Σ_k c_k f_k S_k + Σ_k c_k (m_k − m)(m_k − m)ᵀ.

    Parameters
    ----------
    resp : (N, K)
        Weights c_k, rows summing to 1.
    local : (N, K, n)
        Component means m_k per row.
    mean : (N, n)
        The mixture mean Σ_k c_k m_k.
    within : (K, n, n)
        Component covariances S_k (the same for every row).
    factor : (N, K), optional
        Per row and component multiplier f_k of S_k (1 when None).
    """
    K, n, _ = within.shape
    dev = local - mean[:, None]
    spread = np.swapaxes(resp[:, :, None] * dev, 1, 2) @ dev  # (N, n, K) @ (N, K, n)
    c = resp if factor is None else resp * factor
    return (c @ within.reshape(K, n * n)).reshape(len(resp), n, n) + spread


def prediction_inflation(maha_x: np.ndarray, n_k: np.ndarray, n_in: int) -> np.ndarray:
    """Factor (N, K) (n_k + 1 + d²) / (n_k − n_in − 1) by which the maximum-likelihood residual covariance
    of a local linear regression on n_k (K,) samples with n_in inputs grows for a new point at squared
    Mahalanobis distance d² (N, K) from them: the classic prediction interval, n_k / (n_k − n_in − 1) for
    the unbiased noise estimate times 1 + 1/n_k + d²/n_k for the uncertainty of intercept and slope
    (the denominator is floored at 1)."""
    return (n_k[None] + 1.0 + maha_x) / np.maximum(n_k - n_in - 1.0, 1.0)[None]
