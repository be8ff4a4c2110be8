"""Gaussian Branching Regression (GBR) and the augmented A-GBR of Hu & Revzen (Methods).

Joint coordinates z = (y, x): the first `n_outputs` columns are the outputs (v_b), the rest the inputs
X = (r, ṙ). All mixture quantities (`means_`, `covariances_`, `slopes_`) live in scaled coordinates
z_s = (z - center_) / scale_; inputs and outputs of the public methods are in data units.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp
from scipy.stats import chi2
from sklearn.mixture import GaussianMixture
from threadpoolctl import threadpool_limits

from ..config import DEFAULT_COMPONENTS, DEFAULT_MAX_ITER, PAPER_RECIPE
from ..errors import ModelError
from ._common import ModelBase, as_matrix
from .store import register_persistable

_LOG_2PI = math.log(2.0 * math.pi)
_CHUNK_FLOATS = 4_000_000  # rows per chunk so that (rows, K, D) temporaries stay ~32 MB




@dataclass
class RolloutResult:
    """Free-running rollout of S strides of L steps: predictions and the weights that made them."""

    y: np.ndarray  # (S, L, n_out) predicted outputs, data units
    weights: np.ndarray  # (S, L, K) branch weights (rows sum to 1)
    guard_fired: np.ndarray  # (S, L) bool: the rollout guard replaced the weights by classic ones

    @property
    def guard_rate(self) -> float:
        """Fraction of steps at which the guard fired."""
        return float(self.guard_fired.mean()) if self.guard_fired.size else 0.0


def noise_scale(Z: np.ndarray) -> np.ndarray:
    """Per-column noise std (D,) of time-ordered samples Z (N, D), from second differences.

    For white noise of std σ on a smooth signal, z[t+1] - 2 z[t] + z[t-1] has std √6 σ; the median
    absolute deviation keeps the few jumps where separate recordings were concatenated from mattering.
    Floored at 1e-3 of the column's std (noise-free columns) and 1 for constant columns.
    """
    d2 = Z[2:] - 2.0 * Z[1:-1] + Z[:-2]
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
    sigma = 1.4826 * mad / math.sqrt(6.0)
    spread = Z.std(axis=0)
    return np.where(spread > 0, np.maximum(sigma, 1e-3 * spread), 1.0)


def _chol_prec(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For covariances (K, D, D): P (K, D, D) with (z-μ)ᵀS⁻¹(z-μ) = |(z-μ)ᵀP|², and ½log|S⁻¹| (K,)."""
    try:
        L = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError as exc:
        raise ModelError(f"GBR: a component covariance is not positive definite ({exc})") from exc
    P = np.swapaxes(np.linalg.inv(L), 1, 2)
    return P, -np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)


@functools.lru_cache(maxsize=16)
def _chi2_quantile(q: float, dof: int) -> float:
    return float(chi2.ppf(q, dof))  # ~0.1 ms per call: too slow for every rollout step


def _row_lse(a: np.ndarray) -> np.ndarray:
    """Row-wise log-sum-exp (N, 1) of finite a (N, K); 3× faster than scipy's general one here."""
    m = a.max(axis=1, keepdims=True)
    return m + np.log(np.exp(a - m).sum(axis=1, keepdims=True))


def _maha_logpdf(Z, means, P, half_logdet) -> tuple[np.ndarray, np.ndarray]:
    """Squared Mahalanobis distances (N, K) and log densities (N, K) of rows Z (N, D)."""
    K, D, _ = P.shape
    # one BLAS matmul over all components ((z-μ)P = zP - μP); einsum here ran 3× slower
    sol = (Z @ P.transpose(1, 0, 2).reshape(D, K * D)).reshape(len(Z), K, D)
    sol -= np.einsum("kd,kde->ke", means, P)
    maha = np.einsum("nke,nke->nk", sol, sol)
    return maha, half_logdet[None] - 0.5 * (D * _LOG_2PI + maha)


def tls_slopes(cov: np.ndarray, n_out: int, *, rank_floor: float | None = 1e-3,
               max_gain: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-component TLS slopes A (K, n_out, n_in) of y on x from joint covariances (K, D, D) ordered (y, x).

    `rank_floor=None`: the paper's eq. (TLS), A = -U_yy⁻¹ U_yx from the eigenvectors of the n_out
    smallest eigenvalues. Otherwise rank-aware: only input directions whose S_xx eigenvalue is at least
    `rank_floor` × the largest one enter the TLS; the slope is zero along the others. Components where
    U_yy is singular fall back to the conditional slope, and so do those whose TLS slope is more than
    `max_gain` × the conditional one (Frobenius norms): undoing input-noise attenuation cannot
    legitimately amplify that much, it means the output's scatter exceeds the inputs' (TLS assumes
    equal noise). Returns (A, fell_back (K,) bool).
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


def conditional_slopes(cov: np.ndarray, n_out: int) -> np.ndarray:
    """Classic GMR slopes S_yx S_xx⁻¹ (K, n_out, n_in) from joint covariances (K, D, D) ordered (y, x)."""
    return np.swapaxes(np.linalg.solve(cov[:, n_out:, n_out:], cov[:, n_out:, :n_out]), 1, 2)


@register_persistable
class GBR(ModelBase):
    """Gaussian Branching Regression of y = v_b (N, n_out) on X = (r, ṙ) (N, n_in).

    n_components: K, mixture components (sklearn `GaussianMixture`, full covariances).
    slope:        "tls" (the paper), "conditional" (S_yx S_xx⁻¹, classic GMR) or "eiv" (conditional
                  slope corrected for input noise; needs scale="noise" or a noise-std array).
    branching:    weights from (y_prev, x) (the paper); False: classic GMR weights from x alone.
    tls:          "rank" (rank-aware TLS, input directions with S_xx eigenvalue >= tls_floor × largest)
                  or "plain" (the paper's eq. TLS over all directions).
    tls_max_gain: components whose TLS slope exceeds this × the conditional slope (norms) use the
                  conditional one (None: never); counted in `n_slope_fallbacks_`.
    scale:        "noise" (per-column noise std from second differences; rows must be in time order),
                  "std", "none", or an array (D,) for the columns (y, X).
    gamma:        weight tempering, log c = log c(x) + γ (log c(y_p, x) - log c(x)); 1 = the paper.
    guard:        None (the paper) or a probability q: when y_prev is atypical (conditional Mahalanobis²
                  given x above the χ²(n_out) q-quantile) for every component that explains x
                  (classic responsibility >= 1e-3), that step uses the classic weights from x.
    evidence:     where y_prev is compared with each component: "current" (the paper,
                  N((y_p, x_t))) or "previous" (N(y_p | x_{t-1}) × N(x_t): y_p is judged against
                  the inputs it belongs to, so fast-changing outputs do not bias the weights).
    `GBR(**PAPER_RECIPE)` is the paper's method exactly; the defaults add the remedies of
    docs/models.md (rank-aware TLS, noise scaling, rollout guard); evidence="previous" (with X_prev /
    x0) is the further remedy for fast-changing outputs.
    """

    def __init__(self, n_components: int = DEFAULT_COMPONENTS, slope: str = "tls", branching: bool = True, *,
                 tls: str = "rank", tls_floor: float = 1e-3, tls_max_gain: float | None = 3.0,
                 scale="noise", gamma: float = 1.0, guard: float | None = 0.999, evidence: str = "current",
                 reg_covar: float = 1e-6, n_init: int = 1, max_iter: int = DEFAULT_MAX_ITER, tol: float = 1e-3,
                 random_state: int | None = 0):
        self.n_components = n_components
        self.slope = slope
        self.branching = branching
        self.tls = tls
        self.tls_floor = tls_floor
        self.tls_max_gain = tls_max_gain
        self.scale = scale
        self.gamma = gamma
        self.guard = guard
        self.evidence = evidence
        self.reg_covar = reg_covar
        self.n_init = n_init
        self.max_iter = max_iter
        self.tol = tol
        self.random_state = random_state

    # ---- fitting ------------------------------------------------------------------------------
    def _check_fitted(self) -> None:
        if not hasattr(self, "_P"):  # a failed fit leaves the layout set but no mixture
            raise ModelError(f"{type(self).__name__} is not fitted: call fit() first")

    def _check_params(self) -> None:
        name = type(self).__name__
        if self.slope not in ("tls", "conditional", "eiv"):
            raise ModelError(f"{name}: slope must be 'tls', 'conditional' or 'eiv', got {self.slope!r}")
        if self.slope == "eiv" and isinstance(self.scale, str) and self.scale != "noise":
            raise ModelError(f"{name}: slope='eiv' needs noise-scaled coordinates (scale='noise' or an "
                             "array of per-column noise std)")
        if self.tls not in ("rank", "plain"):
            raise ModelError(f"{name}: tls must be 'rank' or 'plain', got {self.tls!r}")
        if not (isinstance(self.n_components, (int, np.integer)) and self.n_components >= 1):
            raise ModelError(f"{name}: n_components must be a positive integer")
        if self.evidence not in ("current", "previous"):
            raise ModelError(f"{name}: evidence must be 'current' or 'previous', got {self.evidence!r}")
        if self.guard is not None and not 0.0 < self.guard < 1.0:
            raise ModelError(f"{name}: guard must be None or a probability in (0, 1)")

    def _prepare(self, X, y) -> np.ndarray:
        """Check inputs, set layout and scaling; return scaled joint samples (N, D)."""
        self._check_params()
        X, y = self._check_fit_xy(X, y)
        Z = np.hstack([y, X])
        N, D = Z.shape
        need = self.n_components * (D + 1)
        if N < need:
            raise ModelError(f"{type(self).__name__}.fit: {N} samples are too few for {self.n_components} "
                             f"full-covariance components in {D} dimensions (need at least {need})")
        if isinstance(self.scale, str):
            if self.scale == "noise":
                scale = noise_scale(Z)
            elif self.scale == "std":
                sd = Z.std(axis=0)
                scale = np.where(sd > 0, sd, 1.0)
            elif self.scale == "none":
                scale = np.ones(D)
            else:
                raise ModelError(f"{type(self).__name__}: scale must be 'noise', 'std', 'none' or an array")
            center = Z.mean(axis=0) if self.scale != "none" else np.zeros(D)
        else:
            scale = as_matrix(self.scale, "scale", type(self).__name__, ndim=1)
            if scale.shape != (D,) or (scale <= 0).any():
                raise ModelError(f"{type(self).__name__}: scale array must be ({D},) positive")
            center = Z.mean(axis=0)
        self.n_outputs_, self.n_features_in_ = y.shape[1], X.shape[1]
        self.center_, self.scale_ = center, scale
        return (Z - center) / scale

    def _fit_mixture(self, Zs: np.ndarray, n_components: int | None = None, **init) -> None:
        gm = GaussianMixture(n_components or self.n_components, covariance_type="full", reg_covar=self.reg_covar,
                             n_init=self.n_init, max_iter=self.max_iter, tol=self.tol,
                             random_state=self.random_state, **init)
        # EM works on D×D blocks: threads (BLAS, OpenMP k-means) only add contention, up to 10× slower
        with threadpool_limits(limits=1):
            try:
                gm.fit(Zs)
            except ValueError as exc:  # sklearn: collapsed components (duplicate or degenerate samples)
                raise ModelError(f"{type(self).__name__}.fit: the mixture fit failed ({exc})") from exc
        self.converged_, self.n_iter_ = bool(gm.converged_), int(gm.n_iter_)
        self._set_mixture(gm.weights_, gm.means_, gm.covariances_)

    def _set_mixture(self, weights, means, covariances) -> None:
        """Store the mixture (scaled coordinates) and precompute slopes and Cholesky factors."""
        with threadpool_limits(limits=1):  # many tiny factorisations
            self._precompute(weights, means, covariances)

    def _precompute(self, weights, means, covariances) -> None:
        n = self.n_outputs_
        self.weights_ = np.asarray(weights, dtype=np.float64)
        self.means_ = np.asarray(means, dtype=np.float64)
        self.covariances_ = np.asarray(covariances, dtype=np.float64)
        self._check_params()
        if self.slope == "tls":
            floor = self.tls_floor if self.tls == "rank" else None
            self.slopes_, fb = tls_slopes(self.covariances_, n, rank_floor=floor, max_gain=self.tls_max_gain)
            self.n_slope_fallbacks_ = int(fb.sum())
        elif self.slope == "eiv":
            self.slopes_, self.n_slope_fallbacks_ = eiv_slopes(self.covariances_, n), 0
        else:
            self.slopes_, self.n_slope_fallbacks_ = conditional_slopes(self.covariances_, n), 0
        self._log_w = np.log(self.weights_)
        self._P, self._hld = _chol_prec(self.covariances_)
        self._Px, self._hldx = _chol_prec(self.covariances_[:, n:, n:])
        # N(y, x) = N(x) N(y | x): the branch evidence needs only the n×n conditional, not the D×D joint
        S = self.covariances_
        B = conditional_slopes(S, n)
        Pc, self._hldc = _chol_prec(S[:, :n, :n] - B @ S[:, n:, :n])
        # whitened residual (y - Bx - b)Pc = (y, x) W - h: one matmul over all components
        W = np.concatenate([Pc, -np.swapaxes(B, 1, 2) @ Pc], axis=1)  # (K, D, n)
        self._Wc = W.transpose(1, 2, 0).reshape(W.shape[1], -1)  # columns j·K + k: (N, n, K) result slabs
        self._hc = np.einsum("ki,kij->jk", self.means_[:, :n] - np.einsum("kij,kj->ki", B, self.means_[:, n:]), Pc)

    def fit(self, X, y, phase=None):
        """Fit the mixture to (y, X); X (N, n_in), y (N, n_out). `phase` is ignored. Returns self."""
        self._fit_mixture(self._prepare(X, y))
        return self

    @classmethod
    def from_gmm(cls, weights, means, covariances, n_outputs: int, **params) -> "GBR":
        """A GBR from a given mixture (K,), (K, D), (K, D, D) whose first `n_outputs` coordinates are
        the outputs, in data units (no scaling)."""
        w = as_matrix(weights, "weights", f"{cls.__name__}.from_gmm", ndim=1)
        mu = as_matrix(means, "means", f"{cls.__name__}.from_gmm")
        S = as_matrix(covariances, "covariances", f"{cls.__name__}.from_gmm", ndim=3)
        K, D = mu.shape
        if w.shape != (K,) or S.shape != (K, D, D) or not 0 < n_outputs < D or (w <= 0).any():
            raise ModelError(f"{cls.__name__}.from_gmm: need positive weights (K,), means (K, D), "
                             f"covariances (K, D, D) and 0 < n_outputs < D; got {w.shape}, {mu.shape}, "
                             f"{S.shape}, n_outputs={n_outputs}")
        model = cls(n_components=K, **params)
        model.n_outputs_, model.n_features_in_ = n_outputs, D - n_outputs
        model.center_, model.scale_ = np.zeros(D), np.ones(D)
        model.converged_, model.n_iter_ = True, 0
        model._set_mixture(w / w.sum(), mu, S)
        return model

    # ---- prediction ---------------------------------------------------------------------------
    def _cond_logpdf(self, ys: np.ndarray, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Conditional Mahalanobis² (N, K) and log N_k(y | x) (N, K) for scaled ys (N, n_out), xs (N, n_in)."""
        n, K = self._hc.shape
        sol = (np.hstack([ys, xs]) @ self._Wc).reshape(len(xs), n, K)
        sol -= self._hc
        sol *= sol
        maha = sol.sum(axis=1)
        return maha, self._hldc[None] - 0.5 * (n * _LOG_2PI + maha)

    def _step(self, xs: np.ndarray, ys_prev: np.ndarray | None, xs_prev: np.ndarray | None = None):
        """Scaled inputs (N, n_in) [and previous outputs (N, n_out), previous inputs (N, n_in)] →
        scaled predictions (N, n_out), weights (N, K), guard flags (N,)."""
        n = self.n_outputs_
        mu_x = self.means_[:, n:]
        lx = _maha_logpdf(xs, mu_x, self._Px, self._hldx)[1] + self._log_w
        fired = np.zeros(len(xs), dtype=bool)
        if ys_prev is None or not self.branching:
            logc = lx
        else:
            # branch evidence log N_k(y_p | x_e): x_e = x (the paper) or the previous input
            xe = xs if xs_prev is None else xs_prev
            maha_c, lc = self._cond_logpdf(ys_prev, xe)  # = joint minus x-marginal, exactly
            logc = lx + self.gamma * lc
            if self.guard is not None:
                lxe = lx if xs_prev is None else _maha_logpdf(xe, mu_x, self._Px, self._hldx)[1] + self._log_w
                explains_x = lxe - _row_lse(lxe) >= math.log(1e-3)
                typical = (maha_c <= _chi2_quantile(self.guard, n)) & explains_x
                fired = ~typical.any(axis=1)
                logc = np.where(fired[:, None], lx, logc)
        resp = np.exp(logc - logc.max(axis=1, keepdims=True))
        resp /= resp.sum(axis=1, keepdims=True)  # log-sum-exp normalisation: the max term is exp(0) = 1
        K, d = self.slopes_.shape[0], xs.shape[1]
        local = (xs @ self.slopes_.transpose(2, 0, 1).reshape(d, K * n)).reshape(len(xs), K, n)
        local += self.means_[:, :n] - np.einsum("kij,kj->ki", self.slopes_, mu_x)
        return np.einsum("nk,nki->ni", resp, local), resp, fired

    def _scaled_x(self, X, method: str, ndim: int = 2) -> np.ndarray:
        X = self._check_X(X, method, ndim)
        return (X - self.center_[self.n_outputs_:]) / self.scale_[self.n_outputs_:]

    def _scaled_y(self, y, name: str, method: str, rows: int) -> np.ndarray:
        y = as_matrix(y, name, f"{type(self).__name__}.{method}", cols=self.n_outputs_)
        if y.shape[0] != rows:
            raise ModelError(f"{type(self).__name__}.{method}: {name} has {y.shape[0]} rows, expected {rows}")
        return (y - self.center_[: self.n_outputs_]) / self.scale_[: self.n_outputs_]

    def _predict_all(self, X, y_prev, X_prev, method):
        xs = self._scaled_x(X, method)
        yps = None if y_prev is None else self._scaled_y(y_prev, "y_prev", method, len(xs))
        xps = None
        if yps is not None and self.evidence == "previous":
            if X_prev is None:
                raise ModelError(f"{type(self).__name__}.{method}: evidence='previous' needs X_prev "
                                 "(the inputs at the time of y_prev)")
            xps = self._scaled_x(X_prev, method)
            if xps.shape != xs.shape:
                raise ModelError(f"{type(self).__name__}.{method}: X_prev has shape {xps.shape}, X {xs.shape}")
        rows = max(1, _CHUNK_FLOATS // self.means_.size)  # the mixture's K (A-GBR may refit another)
        cut = lambda a, i: None if a is None else a[i:i + rows]  # noqa: E731
        with threadpool_limits(limits=1):
            parts = [self._step(xs[i:i + rows], cut(yps, i), cut(xps, i)) for i in range(0, len(xs), rows)]
        if not parts:
            K = self.means_.shape[0]
            return np.empty((0, self.n_outputs_)), np.empty((0, K)), np.empty(0, dtype=bool)
        ys, resp, fired = (np.concatenate(p) for p in zip(*parts))
        return ys * self.scale_[: self.n_outputs_] + self.center_[: self.n_outputs_], resp, fired

    def predict(self, X, y_prev=None, phase=None, X_prev=None) -> np.ndarray:
        """One-step prediction (N, n_out) from X (N, n_in) and the previous output y_prev (N, n_out).

        y_prev=None (or branching=False) gives classic GMR with weights from X alone. With
        evidence="previous", X_prev (N, n_in) are the inputs at the time of y_prev."""
        return self._predict_all(X, y_prev, X_prev, "predict")[0]

    def responsibilities(self, X, y_prev=None, X_prev=None) -> np.ndarray:
        """Branch weights c_k / Σ c_k (N, K) used by `predict`."""
        return self._predict_all(X, y_prev, X_prev, "responsibilities")[1]

    def rollout(self, X, y0, phase=None, return_weights: bool = False, x0=None):
        """Free-running prediction of S strides at once: X (S, L, n_in), y0 (S, n_out) the observed
        output before each stride; step t uses the model's own prediction at t-1 as y_prev.
        x0 (S, n_in): inputs at the time of y0 (evidence="previous"; default X[:, 0]).
        Returns (S, L, n_out), or a `RolloutResult` with weights and guard flags."""
        xs = self._scaled_x(X, "rollout", ndim=3)
        S, L, _ = xs.shape
        yp = self._scaled_y(y0, "y0", "rollout", S)
        n, K = self.n_outputs_, self.means_.shape[0]
        if not self.branching:  # no dependence on y_prev: all steps at once
            y, w, g = self._predict_all(np.reshape(X, (S * L, -1)), None, None, "predict")
            y, w, g = y.reshape(S, L, n), w.reshape(S, L, K), g.reshape(S, L)
        else:
            xp = None
            if self.evidence == "previous":
                xp = xs[:, 0] if x0 is None else self._scaled_x(x0, "rollout")
                if xp.shape != xs[:, 0].shape:
                    raise ModelError(f"{type(self).__name__}.rollout: x0 has shape {xp.shape}, "
                                     f"expected {xs[:, 0].shape}")
            ys, w, g = np.empty((S, L, n)), np.empty((S, L, K)), np.zeros((S, L), dtype=bool)
            with threadpool_limits(limits=1):
                for t in range(L):  # sequential in time by definition; vectorised over strides
                    ys[:, t], w[:, t], g[:, t] = self._step(xs[:, t], yp, xp)
                    yp = ys[:, t]
                    xp = None if xp is None else xs[:, t]
            y = ys * self.scale_[:n] + self.center_[:n]
        return RolloutResult(y, w, g) if return_weights else y

    def score_samples(self, X, y) -> np.ndarray:
        """Log density (N,) of the joint samples (y, X) under the mixture, in scaled coordinates."""
        xs = self._scaled_x(X, "score_samples")
        ys = self._scaled_y(y, "y", "score_samples", len(xs))
        _, lj = _maha_logpdf(np.hstack([ys, xs]), self.means_, self._P, self._hld)
        return logsumexp(lj + self._log_w, axis=1)

    # ---- persistence --------------------------------------------------------------------------
    def get_state(self):
        self._check_fitted()
        arrays = {"weights": self.weights_, "means": self.means_, "covariances": self.covariances_,
                  "center": self.center_, "scale": self.scale_}
        meta = {"params": self._json_params(), "n_outputs": self.n_outputs_,
                "n_features_in": self.n_features_in_, "converged": self.converged_, "n_iter": self.n_iter_,
                "layout": "z = (y, X) scaled as (z - center) / scale; X = (r, r_dot)"}
        return arrays, meta

    @classmethod
    def from_state(cls, arrays, meta):
        model = cls(**meta["params"])
        model.n_outputs_, model.n_features_in_ = int(meta["n_outputs"]), int(meta["n_features_in"])
        model.converged_, model.n_iter_ = bool(meta["converged"]), int(meta["n_iter"])
        model.center_, model.scale_ = np.asarray(arrays["center"]), np.asarray(arrays["scale"])
        model._set_mixture(arrays["weights"], arrays["means"], arrays["covariances"])
        return model


@register_persistable
class AGBR(GBR):
    """Augmented GBR: fit a GBR, add the paper's augmenting set (steps 1–5), refit.

    alpha, beta, c:    the paper's meta-parameters (⌈αN_k⌉ points per component from c members,
                       v_b and ṙ extrapolated by β, r not); components with N_k < c add nothing.
    velocity_columns:  indices into X of the ṙ columns (default: the second half of X).
    extrapolate:       how a member combination d = Σ b_i (z_i − μ_k) is stretched:
                       "paper": v_b and ṙ parts × β, r not. If v_b − μ_v = A_r Δr + A_ṙ Δṙ in the
                       component, the new points follow A_ṙ but β A_r (and β × the scatter);
                       "all": every coordinate × β (keeps the whole affine relation, widens r too);
                       "linear": ṙ × β, r not, v_b moved along the component's own slope,
                       v̂ = μ_v + d_v + (β − 1) A_ṙ,k d_ṙ (the relation and the scatter unchanged).
    warm_start:        start the refit from the first mixture (sklearn means/weights/precisions_init;
                       precisions from the Cholesky factors, symmetric positive definite); False
                       refits from scratch as the first fit did (the paper: "recompute the GBR").
    refit_components:  K of the refit (None: n_components, as in the paper); another K refits from
                       scratch. The fitted mixture then has refit_components components.
    Other parameters as in `GBR`. Learned: `n_augmented_`, `augmented_per_component_` (n_components,:
    counted on the first mixture, before a refit with refit_components).
    """

    def __init__(self, n_components: int = DEFAULT_COMPONENTS, slope: str = "tls", branching: bool = True, *,
                 alpha: float = 1.0, beta: float = 1.2, c: int = 5, velocity_columns=None,
                 extrapolate: str = "paper", warm_start: bool = True, refit_components: int | None = None,
                 tls: str = "rank", tls_floor: float = 1e-3,
                 tls_max_gain: float | None = 3.0, scale="noise", gamma: float = 1.0,
                 guard: float | None = 0.999, evidence: str = "current", reg_covar: float = 1e-6,
                 n_init: int = 1, max_iter: int = DEFAULT_MAX_ITER, tol: float = 1e-3, random_state: int | None = 0):
        super().__init__(n_components, slope, branching, tls=tls, tls_floor=tls_floor,
                         tls_max_gain=tls_max_gain, scale=scale,
                         gamma=gamma, guard=guard, evidence=evidence, reg_covar=reg_covar, n_init=n_init,
                         max_iter=max_iter, tol=tol, random_state=random_state)
        self.alpha = alpha
        self.beta = beta
        self.c = c
        self.velocity_columns = velocity_columns
        self.extrapolate = extrapolate
        self.warm_start = warm_start
        self.refit_components = refit_components

    def _velocity_columns(self) -> np.ndarray:
        """Indices into X of the ṙ columns."""
        d = self.n_features_in_
        if self.velocity_columns is None:
            if d % 2:
                raise ModelError(f"AGBR: X has {d} columns; X = (r, ṙ) needs an even count "
                                 "or explicit velocity_columns")
            vel = np.arange(d // 2, d)
        else:
            vel = np.asarray(self.velocity_columns, dtype=int).ravel()
            if vel.size and (vel.min() < 0 or vel.max() >= d):
                raise ModelError(f"AGBR: velocity_columns {vel.tolist()} out of range for {d} inputs")
        return vel

    def _check_extrapolate(self) -> None:
        if self.extrapolate not in ("paper", "all", "linear"):
            raise ModelError(f"AGBR: extrapolate must be 'paper', 'all' or 'linear', got {self.extrapolate!r}")

    def members(self, Zs: np.ndarray) -> np.ndarray:
        """Step 3: C_k membership (N, K) bool of scaled joint samples Zs (N, D), m_k = maha²/D ≤ 1, for the
        mixture fitted last (K its components)."""
        if not hasattr(self, "means_"):
            raise ModelError("AGBR.members: the model is not fitted")
        K, D = self.means_.shape
        if np.ndim(Zs) != 2 or np.shape(Zs)[1] != D:
            raise ModelError(f"AGBR.members: Zs must be (N, {D}) scaled joint samples, got {np.shape(Zs)}")
        rows = max(1, _CHUNK_FLOATS // (K * D))
        return np.concatenate([_maha_logpdf(Zs[i:i + rows], self.means_, self._P, self._hld)[0] / D <= 1.0
                               for i in range(0, len(Zs), rows)])

    def augment(self, Zs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The paper's steps 3–4 on scaled joint samples Zs (N, D) with the current mixture:
        returns the augmenting set (M, D) and the count added per component (K,)."""
        self._check_extrapolate()
        K, D = self.means_.shape
        n, vel = self.n_outputs_, self._velocity_columns()
        factor = np.ones(D)
        factor[np.r_[np.arange(n), n + vel] if self.extrapolate == "paper" else
               (slice(None) if self.extrapolate == "all" else n + vel)] = self.beta
        member = self.members(Zs)
        out, counts = [], np.zeros(K, dtype=int)
        for k in range(K):  # per component, vectorised over its new points
            idx = np.flatnonzero(member[:, k])
            if len(idx) < self.c:
                continue
            m = math.ceil(self.alpha * len(idx))
            pick = idx[rng.integers(len(idx), size=(m, self.c))]
            b = rng.standard_normal((m, self.c))
            b /= np.linalg.norm(b, axis=1, keepdims=True)
            dev = np.einsum("mc,mcd->md", b, Zs[pick] - self.means_[k])
            new = factor * dev
            if self.extrapolate == "linear":  # the extra (β − 1) d_ṙ carries v_b along the slope
                new[:, :n] += (self.beta - 1.0) * dev[:, n + vel] @ self.slopes_[k][:, vel].T
            out.append(self.means_[k] + new)
            counts[k] = m
        return (np.concatenate(out) if out else np.empty((0, D))), counts

    def fit(self, X, y, phase=None):
        """Fit GBR on (y, X), augment (paper steps 1–5) and refit on original + augmenting set."""
        if not (self.alpha > 0 and self.beta > 0 and int(self.c) == self.c and self.c > 0):
            raise ModelError("AGBR: need alpha > 0, beta > 0 and a positive integer c")
        self._check_extrapolate()
        K2 = self.n_components if self.refit_components is None else self.refit_components
        if not (isinstance(K2, (int, np.integer)) and not isinstance(K2, bool) and K2 >= 1):
            raise ModelError("AGBR: refit_components must be None or a positive integer")
        Zs = self._prepare(X, y)
        self._velocity_columns()
        self._fit_mixture(Zs)
        aug, self.augmented_per_component_ = self.augment(Zs, np.random.default_rng(self.random_state))
        self.n_augmented_ = len(aug)
        if len(Zs) + len(aug) < K2 * (Zs.shape[1] + 1):
            raise ModelError(f"AGBR.fit: {len(Zs) + len(aug)} samples (with the augmenting set) are too few "
                             f"for a refit with {K2} components in {Zs.shape[1]} dimensions")
        init = {}
        if self.warm_start and K2 == self.n_components:
            # S⁻¹ = P Pᵀ from the Cholesky factor, made exactly symmetric: np.linalg.inv(S) of near-singular
            # EIV-scaled covariances (entries ~1e6) came out asymmetric by ~0.5 and indefinite, and sklearn
            # rejected it
            prec = self._P @ np.swapaxes(self._P, 1, 2)
            init = dict(weights_init=self.weights_, means_init=self.means_,
                        precisions_init=0.5 * (prec + np.swapaxes(prec, 1, 2)))
        self._fit_mixture(np.vstack([Zs, aug]), K2, **init)
        return self

    def get_state(self):
        arrays, meta = super().get_state()
        meta["n_augmented"] = int(getattr(self, "n_augmented_", 0))
        if hasattr(self, "augmented_per_component_"):
            arrays["augmented_per_component"] = self.augmented_per_component_
        return arrays, meta

    @classmethod
    def from_state(cls, arrays, meta):
        model = super().from_state(arrays, meta)
        model.n_augmented_ = int(meta.get("n_augmented", 0))
        if "augmented_per_component" in arrays:
            model.augmented_per_component_ = np.asarray(arrays["augmented_per_component"])
        return model
