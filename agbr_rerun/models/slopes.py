"""Per-component slope estimators of y on x from joint covariances (K, D, D) ordered z = (y, x): total
least squares (the paper), the classic conditional slope, and the errors-in-variables slope. Pure
functions on arrays."""

from __future__ import annotations

import numpy as np


def conditional_slopes(cov: np.ndarray, n_out: int) -> np.ndarray:
    """Classic GMR slopes S_yx S_xx⁻¹ (K, n_out, n_in) from joint covariances (K, D, D) ordered (y, x):
    the slopes of the conditional means E[y | x]."""
    return np.swapaxes(np.linalg.solve(cov[:, n_out:, n_out:], cov[:, n_out:, :n_out]), 1, 2)


def tls_slopes(
    cov: np.ndarray, n_out: int, *, rank_floor: float | None = 1e-3, max_gain: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-component TLS slopes A (K, n_out, n_in) of y on x from joint covariances (K, D, D) ordered (y, x).

    `rank_floor=None`: the paper's eq. (TLS), A = -U_yy⁻¹ U_yx from the eigenvectors of the n_out
    smallest eigenvalues. Otherwise rank-aware: only input directions whose S_xx eigenvalue is at least
    `rank_floor` × the largest one enter the TLS; the slope is zero along the others. Components where
    U_yy is singular fall back to the conditional slope, and so do those whose TLS slope is more than
    `max_gain` × the conditional one (Frobenius norms): undoing input-noise attenuation cannot
    legitimately amplify that much, it means the output's scatter exceeds the inputs' (TLS assumes
    equal noise).

    Returns
    -------
    slopes : (K, n_out, n_in)
    fell_back : (K,) bool
        Components that use the conditional slope instead.
    """
    K, D, _ = cov.shape
    A = np.zeros((K, n_out, D - n_out))
    fell_back = np.zeros(K, dtype=bool)
    for k in range(K):
        S = cov[k]
        if rank_floor is None:
            Q = np.eye(D - n_out)
        else:
            lam, vec = np.linalg.eigh(S[n_out:, n_out:])
            Q = vec[:, lam >= rank_floor * lam[-1]]
        T = np.zeros((D, n_out + Q.shape[1]))
        T[:n_out, :n_out] = np.eye(n_out)
        T[n_out:, n_out:] = Q
        _, U = np.linalg.eigh(T.T @ S @ T)  # ascending eigenvalues
        V = U[:, :n_out]
        Uyy, Uyx = V[:n_out].T, V[n_out:].T
        if np.linalg.cond(Uyy) > 1e10:
            fell_back[k] = True
            A[k] = np.linalg.solve(S[n_out:, n_out:], S[n_out:, :n_out]).T
        else:
            A[k] = -np.linalg.solve(Uyy, Uyx) @ Q.T
    if max_gain is not None:
        cond = conditional_slopes(cov, n_out)
        big = np.linalg.norm(A, axis=(1, 2)) > max_gain * np.linalg.norm(cond, axis=(1, 2))
        A[big], fell_back = cond[big], fell_back | big
    return A, fell_back


def eiv_slopes(cov: np.ndarray, n_out: int) -> np.ndarray:
    """Errors-in-variables slopes S_yx (S_xx − I)⁻¹ (K, n_out, n_in) for coordinates scaled so that the
    input noise covariance is I: the conditional slope with the attenuation by input noise undone.
    Along S_xx eigen-directions with less signal than noise the correction is capped at 2× (the
    deconvolved variance max(λ − 1, λ/2)), so near-empty directions are not amplified."""
    lam, Q = np.linalg.eigh(cov[:, n_out:, n_out:])
    inv = Q / np.maximum(lam - 1.0, 0.5 * lam)[:, None, :] @ np.swapaxes(Q, 1, 2)
    return cov[:, :n_out, n_out:] @ inv
