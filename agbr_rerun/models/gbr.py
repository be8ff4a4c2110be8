"""Gaussian Branching Regression (GBR) of Hu & Revzen (Methods): the estimator.

Joint coordinates z = (y, x): the first `n_outputs` columns are the outputs (v_b), the rest the inputs
X = (r, ṙ). All mixture quantities (`means_`, `covariances_`, `slopes_`) live in scaled coordinates
z_s = (z - center_) / scale_; inputs and outputs of the public methods are in data units. The Gaussian
kernels are in `gaussian.py`, the slope estimators in `slopes.py`, the column scalings in `scaling.py`.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from scipy.special import logsumexp
from sklearn.mixture import GaussianMixture
from threadpoolctl import threadpool_limits

from ..config import DEFAULT_COMPONENTS, DEFAULT_MAX_ITER
from ..errors import ModelError
from . import gaussian as gauss
from ._common import Boolean, Interval, ModelBase, NumberArray, Options, RolloutResult, Rule, as_matrix
from .scaling import SCALINGS, column_scaling
from .slopes import conditional_slopes, eiv_slopes, tls_slopes
from .store import register_persistable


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

    def __init__(
        self,
        n_components: int = DEFAULT_COMPONENTS,
        slope: str = "tls",
        branching: bool = True,
        *,
        tls: str = "rank",
        tls_floor: float = 1e-3,
        tls_max_gain: float | None = 3.0,
        scale="noise",
        gamma: float = 1.0,
        guard: float | None = 0.999,
        evidence: str = "current",
        reg_covar: float = 1e-6,
        n_init: int = 1,
        max_iter: int = DEFAULT_MAX_ITER,
        tol: float = 1e-3,
        random_state: int | None = 0,
    ):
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

    _parameter_constraints: ClassVar[dict[str, Any]] = {
        "n_components": Interval(int, 1, None),
        "slope": Options("tls", "conditional", "eiv"),
        "branching": Boolean(),
        "tls": Options("rank", "plain"),
        "tls_floor": Interval(float, 0, 1),
        "tls_max_gain": (None, Interval(float, 0, None, closed="neither")),
        "scale": (Options(*SCALINGS), NumberArray("an array (D,) of positive column scales")),
        "gamma": Interval(float, 0, None),
        "guard": (None, Interval(float, 0, 1, closed="neither")),
        "evidence": Options("current", "previous"),
        "reg_covar": Interval(float, 0, None),
        "n_init": Interval(int, 1, None),
        "max_iter": Interval(int, 1, None),
        "tol": Interval(float, 0, None),
        "random_state": (None, Interval(int, 0, None)),
    }
    _parameter_rules: ClassVar[tuple[Rule, ...]] = (
        (
            lambda p: p["slope"] != "eiv" or not isinstance(p["scale"], str) or p["scale"] == "noise",
            "slope='eiv' needs noise-scaled coordinates (scale='noise' or an array of per-column noise std)",
        ),
    )

    can_predict_cov = True  # `predict`/`rollout` can return covariances

    # ---- fitting ------------------------------------------------------------------------------
    def _check_fitted(self) -> None:
        if not hasattr(self, "_joint_prec_chol"):  # a failed fit leaves the layout set but no mixture
            raise ModelError(f"{type(self).__name__} is not fitted: call fit() first")

    def _prepare(self, X, y) -> np.ndarray:
        """Check inputs, set layout and scaling; return scaled joint samples (N, D). A previous fit is
        forgotten first, so a fit that fails leaves the model unfitted, not half refitted."""
        for learned in [k for k in vars(self) if k not in self._parameter_constraints]:
            delattr(self, learned)
        self._validate_params()
        X, y = self._check_fit_xy(X, y)
        Z = np.hstack([y, X])
        N, D = Z.shape
        need = self.n_components * (D + 1)
        if N < need:
            raise ModelError(
                f"{type(self).__name__}.fit: {N} samples are too few for {self.n_components} "
                f"full-covariance components in {D} dimensions (need at least {need})"
            )
        center, scale = column_scaling(Z, self.scale, type(self).__name__)
        self.n_outputs_, self.n_features_in_ = y.shape[1], X.shape[1]
        self.center_, self.scale_ = center, scale
        self.n_fit_samples_ = N
        return (Z - center) / scale

    def _fit_mixture(self, Zs: np.ndarray, n_components: int | None = None, **init) -> None:
        gm = GaussianMixture(
            n_components or self.n_components,
            covariance_type="full",
            reg_covar=self.reg_covar,
            n_init=self.n_init,
            max_iter=self.max_iter,
            tol=self.tol,
            random_state=self.random_state,
            **init,
        )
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
        self._validate_params()
        if self.slope == "tls":
            floor = self.tls_floor if self.tls == "rank" else None
            self.slopes_, fb = tls_slopes(self.covariances_, n, rank_floor=floor, max_gain=self.tls_max_gain)
            self.n_slope_fallbacks_ = int(fb.sum())
        elif self.slope == "eiv":
            self.slopes_, self.n_slope_fallbacks_ = eiv_slopes(self.covariances_, n), 0
        else:
            self.slopes_, self.n_slope_fallbacks_ = conditional_slopes(self.covariances_, n), 0
        owner = type(self).__name__
        self._log_weights = np.log(self.weights_)
        self._joint_prec_chol, self._joint_half_logdet = gauss.precision_cholesky(self.covariances_, owner)
        self._input_prec_chol, self._input_half_logdet = gauss.precision_cholesky(self.covariances_[:, n:, n:], owner)
        # N(y, x) = N(x) N(y | x): the branch evidence needs only the n×n conditional, not the D×D joint
        self._cond_whitener, self._cond_whitened_mean, self._cond_half_logdet = gauss.conditional_whitener(
            self.means_, self.covariances_, n, owner
        )
        # each component's scatter of y about its own slope line: the within-component predictive covariance
        self._line_scatter_cov = gauss.line_scatter_cov(self.covariances_, self.slopes_)

    def fit(self, X, y, phase=None):
        """Fit the mixture to (y, X); X (N, n_in), y (N, n_out). `phase` is ignored. Returns self."""
        self._fit_mixture(self._prepare(X, y))
        return self

    @classmethod
    def from_gmm(cls, weights, means, covariances, n_outputs: int, **params) -> GBR:
        """A GBR from a given mixture (K,), (K, D), (K, D, D) whose first `n_outputs` coordinates are
        the outputs, in data units (no scaling)."""
        w = as_matrix(weights, "weights", f"{cls.__name__}.from_gmm", ndim=1)
        mu = as_matrix(means, "means", f"{cls.__name__}.from_gmm")
        S = as_matrix(covariances, "covariances", f"{cls.__name__}.from_gmm", ndim=3)
        K, D = mu.shape
        if w.shape != (K,) or S.shape != (K, D, D) or not 0 < n_outputs < D or (w <= 0).any():
            raise ModelError(
                f"{cls.__name__}.from_gmm: need positive weights (K,), means (K, D), "
                f"covariances (K, D, D) and 0 < n_outputs < D; got {w.shape}, {mu.shape}, "
                f"{S.shape}, n_outputs={n_outputs}"
            )
        model = cls(n_components=K, **params)
        model.n_outputs_, model.n_features_in_ = n_outputs, D - n_outputs
        model.center_, model.scale_ = np.zeros(D), np.ones(D)
        model.converged_, model.n_iter_ = True, 0
        model.n_fit_samples_ = None
        model._set_mixture(w / w.sum(), mu, S)
        return model

    # ---- prediction ---------------------------------------------------------------------------
    def _step(
        self, xs: np.ndarray, ys_prev: np.ndarray | None, xs_prev: np.ndarray | None = None, want_cov: bool = False
    ):
        """Scaled inputs (N, n_in) [and previous outputs (N, n_out), previous inputs (N, n_in)] →
        scaled predictions (N, n_out), weights (N, K), guard flags (N,), and with `want_cov` the
        predictive covariances (N, n_out, n_out) in scaled units (else None)."""
        n = self.n_outputs_
        mu_x = self.means_[:, n:]
        prec_x, hld_x, log_w = self._input_prec_chol, self._input_half_logdet, self._log_weights
        maha_x, lx = gauss.mahalanobis_logpdf(xs, mu_x, prec_x, hld_x)
        lx = lx + log_w
        fired = np.zeros(len(xs), dtype=bool)
        if ys_prev is None or not self.branching:
            logc = lx
        else:
            # branch evidence log N_k(y_p | x_e): x_e = x (the paper) or the previous input
            xe = xs if xs_prev is None else xs_prev
            # = joint minus x-marginal, exactly
            maha_c, lc = gauss.conditional_logpdf(
                ys_prev, xe, self._cond_whitener, self._cond_whitened_mean, self._cond_half_logdet
            )
            logc = lx + self.gamma * lc
            if self.guard is not None:
                lxe = lx if xs_prev is None else gauss.mahalanobis_logpdf(xe, mu_x, prec_x, hld_x)[1] + log_w
                explains_x = lxe - gauss.row_logsumexp(lxe) >= math.log(1e-3)
                typical = (maha_c <= gauss.chi2_quantile(self.guard, n)) & explains_x
                fired = ~typical.any(axis=1)
                logc = np.where(fired[:, None], lx, logc)
        resp = np.exp(logc - logc.max(axis=1, keepdims=True))
        resp /= resp.sum(axis=1, keepdims=True)  # log-sum-exp normalisation: the max term is exp(0) = 1
        K, d = self.slopes_.shape[0], xs.shape[1]
        local = (xs @ self.slopes_.transpose(2, 0, 1).reshape(d, K * n)).reshape(len(xs), K, n)
        local += self.means_[:, :n] - np.einsum("kij,kj->ki", self.slopes_, mu_x)
        mean = np.einsum("nk,nki->ni", resp, local)
        cov = None
        if want_cov:
            n_k = self._component_samples()
            factor = None if n_k is None else gauss.prediction_inflation(maha_x, n_k, xs.shape[1])
            cov = gauss.mixture_cov(resp, local, mean, self._line_scatter_cov, factor)
        return mean, resp, fired, cov

    def _component_samples(self) -> np.ndarray | None:
        """Samples each component was fitted on (K,), w_k × n_fit_samples_; None when unknown (`from_gmm`)."""
        n = getattr(self, "n_fit_samples_", None)
        return None if n is None else np.maximum(self.weights_ * n, 1.0)

    def _scaled_x(self, X, method: str, ndim: int = 2) -> np.ndarray:
        X = self._check_X(X, method, ndim)
        return (X - self.center_[self.n_outputs_ :]) / self.scale_[self.n_outputs_ :]

    def _scaled_y(self, y, name: str, method: str, rows: int) -> np.ndarray:
        y = as_matrix(y, name, f"{type(self).__name__}.{method}", cols=self.n_outputs_)
        if y.shape[0] != rows:
            raise ModelError(f"{type(self).__name__}.{method}: {name} has {y.shape[0]} rows, expected {rows}")
        return (y - self.center_[: self.n_outputs_]) / self.scale_[: self.n_outputs_]

    def _to_data_cov(self, cov: np.ndarray) -> np.ndarray:
        """Output covariances (..., n_out, n_out) from scaled to data units."""
        s = self.scale_[: self.n_outputs_]
        return cov * (s[:, None] * s[None, :])

    def _predict_all(self, X, y_prev, X_prev, method, want_cov: bool = False):
        """(y (N, n_out), weights (N, K), guard flags (N,), covariances (N, n_out, n_out) or None), data units."""
        xs = self._scaled_x(X, method)
        yps = None if y_prev is None else self._scaled_y(y_prev, "y_prev", method, len(xs))
        xps = None
        if yps is not None and self.evidence == "previous":
            if X_prev is None:
                raise ModelError(
                    f"{type(self).__name__}.{method}: evidence='previous' needs X_prev "
                    "(the inputs at the time of y_prev)"
                )
            xps = self._scaled_x(X_prev, method)
            if xps.shape != xs.shape:
                raise ModelError(f"{type(self).__name__}.{method}: X_prev has shape {xps.shape}, X {xs.shape}")
        rows = max(1, gauss.CHUNK_FLOATS // self.means_.size)  # the mixture's K (A-GBR may refit another)
        cut = lambda a, i: None if a is None else a[i : i + rows]  # noqa: E731
        with threadpool_limits(limits=1):
            parts = [self._step(xs[i : i + rows], cut(yps, i), cut(xps, i), want_cov) for i in range(0, len(xs), rows)]
        n, K = self.n_outputs_, self.means_.shape[0]
        if not parts:
            return (
                np.empty((0, n)),
                np.empty((0, K)),
                np.empty(0, dtype=bool),
                np.empty((0, n, n)) if want_cov else None,
            )
        ys, resp, fired = (np.concatenate(p) for p in list(zip(*parts))[:3])
        cov = self._to_data_cov(np.concatenate([p[3] for p in parts])) if want_cov else None
        return ys * self.scale_[:n] + self.center_[:n], resp, fired, cov

    def predict(self, X, y_prev=None, phase=None, X_prev=None, return_cov: bool = False):
        """One-step prediction (N, n_out) from X (N, n_in) and the previous output y_prev (N, n_out).

        y_prev=None (or branching=False) gives classic GMR with weights from X alone. With
        evidence="previous", X_prev (N, n_in) are the inputs at the time of y_prev.
        return_cov: also return the predictive covariances (N, n_out, n_out) in data units, as
        `(mean, cov)`: the mixture, with these branch weights, of each component's Gaussian about its
        slope line, Σ_k c_k f_k C_k + Σ_k c_k (m_k − m)(m_k − m)ᵀ, with C_k the scatter of y about the
        line (`gaussian.line_scatter_cov`) and f_k = (N_k + 1 + d_k²) / (N_k − n_in − 1) the
        prediction-interval factor of a linear regression on the N_k = w_k N samples of the component
        (`gaussian.prediction_inflation`; d_k² the Mahalanobis distance of x; f_k = 1 for a model built
        by `from_gmm`, whose mixture is taken as exact)."""
        y, _, _, cov = self._predict_all(X, y_prev, X_prev, "predict", return_cov)
        return (y, cov) if return_cov else y

    def responsibilities(self, X, y_prev=None, X_prev=None) -> np.ndarray:
        """Branch weights c_k / Σ c_k (N, K) used by `predict`."""
        return self._predict_all(X, y_prev, X_prev, "responsibilities")[1]

    def rollout(self, X, y0, phase=None, return_weights: bool = False, x0=None, return_cov: bool = False):
        """Free-running prediction of S strides at once: X (S, L, n_in), y0 (S, n_out) the observed
        output before each stride; step t uses the model's own prediction at t-1 as y_prev.
        x0 (S, n_in): inputs at the time of y0 (evidence="previous"; default X[:, 0]).
        Returns (S, L, n_out); with return_cov also each step's predictive covariance (S, L, n_out,
        n_out) (as in `predict`, given the rollout's own previous prediction) as `(y, cov)`; with
        return_weights a `RolloutResult` with weights, guard flags and `cov` (None without return_cov)."""
        xs = self._scaled_x(X, "rollout", ndim=3)
        S, L, _ = xs.shape
        yp = self._scaled_y(y0, "y0", "rollout", S)
        n, K = self.n_outputs_, self.means_.shape[0]
        cov = None
        if not self.branching:  # no dependence on y_prev: all steps at once
            y, w, g, cov = self._predict_all(np.reshape(X, (S * L, -1)), None, None, "predict", return_cov)
            y, w, g = y.reshape(S, L, n), w.reshape(S, L, K), g.reshape(S, L)
            cov = None if cov is None else cov.reshape(S, L, n, n)
        else:
            xp = None
            if self.evidence == "previous":
                xp = xs[:, 0] if x0 is None else self._scaled_x(x0, "rollout")
                if xp.shape != xs[:, 0].shape:
                    raise ModelError(
                        f"{type(self).__name__}.rollout: x0 has shape {xp.shape}, expected {xs[:, 0].shape}"
                    )
            ys, w, g = np.empty((S, L, n)), np.empty((S, L, K)), np.zeros((S, L), dtype=bool)
            cs = np.empty((S, L, n, n)) if return_cov else None
            with threadpool_limits(limits=1):
                for t in range(L):  # sequential in time by definition; vectorised over strides
                    ys[:, t], w[:, t], g[:, t], c = self._step(xs[:, t], yp, xp, return_cov)
                    if return_cov:
                        cs[:, t] = c
                    yp = ys[:, t]
                    xp = None if xp is None else xs[:, t]
            y = ys * self.scale_[:n] + self.center_[:n]
            cov = None if cs is None else self._to_data_cov(cs)
        if return_weights:
            return RolloutResult(y, w, g, cov)
        return (y, cov) if return_cov else y

    def score_samples(self, X, y) -> np.ndarray:
        """Log density (N,) of the joint samples (y, X) under the mixture, in scaled coordinates."""
        xs = self._scaled_x(X, "score_samples")
        ys = self._scaled_y(y, "y", "score_samples", len(xs))
        _, lj = gauss.mahalanobis_logpdf(
            np.hstack([ys, xs]), self.means_, self._joint_prec_chol, self._joint_half_logdet
        )
        return logsumexp(lj + self._log_weights, axis=1)

    # ---- persistence --------------------------------------------------------------------------
    def get_state(self):
        self._check_fitted()
        arrays = {
            "weights": self.weights_,
            "means": self.means_,
            "covariances": self.covariances_,
            "center": self.center_,
            "scale": self.scale_,
            **self._calibration_arrays(),
        }
        meta = {
            "params": self.json_params(),
            "n_outputs": self.n_outputs_,
            "n_features_in": self.n_features_in_,
            "converged": self.converged_,
            "n_iter": self.n_iter_,
            "n_fit_samples": getattr(self, "n_fit_samples_", None),
            "layout": "z = (y, X) scaled as (z - center) / scale; X = (r, r_dot)",
        }
        return arrays, meta

    @classmethod
    def from_state(cls, arrays, meta):
        model = cls(**meta["params"])
        model.n_outputs_, model.n_features_in_ = int(meta["n_outputs"]), int(meta["n_features_in"])
        model.converged_, model.n_iter_ = bool(meta["converged"]), int(meta["n_iter"])
        n_fit = meta.get("n_fit_samples")  # absent in files from before predictive covariances
        model.n_fit_samples_ = None if n_fit is None else int(n_fit)
        model.center_, model.scale_ = np.asarray(arrays["center"]), np.asarray(arrays["scale"])
        model._set_mixture(arrays["weights"], arrays["means"], arrays["covariances"])
        model._set_calibration(arrays)
        return model
