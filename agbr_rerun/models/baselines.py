"""The paper's phase-based reference models: Phase (Fourier series of v_b in φ) and Geometric
(Bittner et al. 2018: per phase bin a mean and a first-order correction in (r, ṙ), Fourier-interpolated).

Both predict a covariance too: the second moment of their training residuals per phase bin, times the
classic prediction-interval factor 1 + h of the least-squares fit (h the leverage of the new point)."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from ..errors import ModelError
from ._common import Interval, ModelBase, as_matrix, as_phase
from .store import register_persistable

#: phase bins of PhaseModel's residual covariance (GeometricModel uses its own `n_bins`)
RESIDUAL_BINS = 20
#: prior weight (in samples) that pulls a bin's residual covariance towards the pooled one, so sparse
#: bins stay positive definite
RESIDUAL_PRIOR = 5


def phase_bins(phase: np.ndarray, n_bins: int) -> np.ndarray:
    """Index (N,) in 0 … n_bins − 1 of the equal phase bin that holds each phase (N,) rad."""
    ph = np.mod(phase, 2 * np.pi)
    return np.minimum((ph / (2 * np.pi) * n_bins).astype(int), n_bins - 1)


def binned_second_moment(res: np.ndarray, bins: np.ndarray, n_bins: int, n_params: int) -> np.ndarray:
    """Per-bin residual covariance (n_bins, n, n): E[r rᵀ] in each bin of residuals res (N, n).

    A bin's moment is shrunk towards the pooled one with `RESIDUAL_PRIOR` samples of weight (empty bins
    get the pooled moment), and everything is scaled by N / (N − n_params) for the coefficients the fit
    spent per output (in-sample residuals are smaller than new ones by about that much)."""
    N = len(res)
    outer = res[:, :, None] * res[:, None, :]
    onehot = bins[:, None] == np.arange(n_bins)[None]
    sums = np.einsum("nb,nij->bij", onehot.astype(float), outer)
    pooled = outer.mean(axis=0)
    counts = onehot.sum(axis=0)[:, None, None]
    cov = (sums + RESIDUAL_PRIOR * pooled) / (counts + RESIDUAL_PRIOR)
    return cov * (N / max(N - n_params, 1))


def fourier_basis(phase: np.ndarray, n_harmonics: int) -> np.ndarray:
    """[1, cos φ, sin φ, …, cos Hφ, sin Hφ] for phases (N,) rad → (N, 2H+1)."""
    h = np.arange(1, n_harmonics + 1)
    arg = np.asarray(phase, dtype=np.float64)[:, None] * h[None]
    out = np.empty((arg.shape[0], 2 * n_harmonics + 1))
    out[:, 0] = 1.0
    out[:, 1::2], out[:, 2::2] = np.cos(arg), np.sin(arg)
    return out


class _PhaseBase(ModelBase):
    def _check_H(self, n_points: int, what: str) -> None:
        if n_points < 2 * self.n_harmonics + 1:
            raise ModelError(
                f"{type(self).__name__}.fit: {n_points} {what} are too few for "
                f"{self.n_harmonics} harmonics (need {2 * self.n_harmonics + 1})"
            )

    # the predictive covariance's arrays: optional, files saved before they existed lack them
    _optional_arrays: ClassVar[tuple[str, ...]] = ("resid_cov_",)

    def _residual_bins(self) -> int:
        return RESIDUAL_BINS

    @property
    def can_predict_cov(self) -> bool:
        """Whether `predict`/`rollout` can return covariances (False for a model saved without them)."""
        return all(hasattr(self, k) for k in self._optional_arrays)

    def _fit_residual_cov(self, X: np.ndarray, y: np.ndarray, phase: np.ndarray, n_params: int) -> None:
        """`resid_cov_` from the residuals of this fit on its own training samples."""
        res = y - self.predict(X, phase=phase)
        nb = self._residual_bins()
        self.resid_cov_ = binned_second_moment(res, phase_bins(phase, nb), nb, n_params)

    def _cov_at(self, X: np.ndarray, phase: np.ndarray, method: str) -> np.ndarray:
        """Predictive covariances (N, n_out, n_out) at inputs X (N, n_in) and phases (N,)."""
        if not self.can_predict_cov:
            raise ModelError(
                f"{type(self).__name__}.{method}: this model was saved without residual "
                "covariances (a file from before they existed); refit it to predict covariances"
            )
        lev = self._leverage(X, phase)
        return self.resid_cov_[phase_bins(phase, self._residual_bins())] * (1.0 + lev)[:, None, None]

    def _mean_and_cov(self, X, phase, return_cov: bool, method: str):
        X = self._check_X(X, method)
        ph = as_phase(phase, len(X), f"{type(self).__name__}.{method}")
        y = self._mean(X, ph)
        return (y, self._cov_at(X, ph, method)) if return_cov else y

    def predict(self, X, y_prev=None, phase=None, X_prev=None, return_cov: bool = False):
        """(N, n_out) from X (N, n_in) and phase (N,) rad; y_prev and X_prev are not used.
        return_cov: also the predictive covariance (N, n_out, n_out), as `(mean, cov)`: the residual
        second moment of the phase bin times 1 + the leverage of the point in the fit."""
        return self._mean_and_cov(X, phase, return_cov, "predict")

    def rollout(self, X, y0, phase=None, return_weights: bool = False, x0=None, return_cov: bool = False):
        """X (S, L, n_in), phase (S, L) → (S, L, n_out) [and with return_cov the covariances (S, L, n_out,
        n_out), as `(y, cov)`]. No feedback from y, so y0 is only checked (x0 and return_weights are
        accepted for interface parity with GBR and ignored)."""
        X = self._check_X(X, "rollout", ndim=3)
        S, L, d = X.shape
        y0 = as_matrix(y0, "y0", f"{type(self).__name__}.rollout", cols=self.n_outputs_)
        if len(y0) != S:
            raise ModelError(f"{type(self).__name__}.rollout: y0 has {len(y0)} rows for {S} strides")
        ph = as_phase(phase, (S, L), f"{type(self).__name__}.rollout")
        if S * L == 0:  # no strides (or no steps): nothing to predict, as GBR
            n = self.n_outputs_
            empty = np.zeros((S, L, n))
            return (empty, np.zeros((S, L, n, n))) if return_cov else empty
        out = self._mean_and_cov(X.reshape(S * L, d), ph.ravel(), return_cov, "rollout")
        if not return_cov:
            return out.reshape(S, L, -1)
        n = self.n_outputs_
        return out[0].reshape(S, L, n), out[1].reshape(S, L, n, n)

    def get_state(self):
        self._check_fitted()
        keys = self._arrays + tuple(k for k in self._optional_arrays if hasattr(self, k))
        arrays = {k.rstrip("_"): getattr(self, k) for k in keys} | self._calibration_arrays()
        return arrays, {
            "params": self.json_params(),
            "n_outputs": self.n_outputs_,
            "n_features_in": self.n_features_in_,
        }

    @classmethod
    def from_state(cls, arrays, meta):
        model = cls(**meta["params"])
        model.n_outputs_, model.n_features_in_ = int(meta["n_outputs"]), int(meta["n_features_in"])
        for k in cls._arrays + tuple(k for k in cls._optional_arrays if k.rstrip("_") in arrays):
            setattr(model, k, np.asarray(arrays[k.rstrip("_")]))
        model._set_calibration(arrays)
        return model


@register_persistable
class PhaseModel(_PhaseBase):
    """v_b(φ) as a Fourier series with `n_harmonics` harmonics, least squares (ridge `ridge` per sample)."""

    _arrays = ("coef_",)
    _optional_arrays = ("resid_cov_", "gram_inv_")
    _parameter_constraints: ClassVar[dict[str, Any]] = {
        "n_harmonics": Interval(int, 0, None),
        "ridge": Interval(float, 0, None),
    }

    def __init__(self, n_harmonics: int = 5, ridge: float = 1e-6):
        self.n_harmonics = n_harmonics
        self.ridge = ridge

    def fit(self, X, y, phase=None):
        """X (N, n_in) (only its width is used), y (N, n_out), phase (N,) rad. Returns self."""
        self._validate_params()
        X, y = self._check_fit_xy(X, y)
        ph = as_phase(phase, len(X), "PhaseModel.fit")
        self._check_H(len(X), "samples")
        F = fourier_basis(ph, self.n_harmonics)
        self.coef_ = np.linalg.solve(F.T @ F + self.ridge * len(F) * np.eye(F.shape[1]), F.T @ y)
        self.n_outputs_, self.n_features_in_ = y.shape[1], X.shape[1]
        self.gram_inv_ = np.linalg.inv(F.T @ F + self.ridge * len(F) * np.eye(F.shape[1]))
        self._fit_residual_cov(X, y, ph, n_params=F.shape[1])
        return self

    def _leverage(self, X: np.ndarray, phase: np.ndarray) -> np.ndarray:
        """f(φ)ᵀ (FᵀF + ridge)⁻¹ f(φ) (N,) of the Fourier least squares."""
        F = fourier_basis(phase, self.n_harmonics)
        return np.einsum("ni,ij,nj->n", F, self.gram_inv_, F)

    def _mean(self, X: np.ndarray, phase: np.ndarray) -> np.ndarray:
        """(N, n_out) phase-averaged v_b at `phase` (N,); X's values are not used."""
        return fourier_basis(phase, self.n_harmonics) @ self.coef_


@register_persistable
class GeometricModel(_PhaseBase):
    """v_b ≈ v̄(φ) + B(φ) ((x - x̄(φ)) / x_scale), x = (r, ṙ): per phase bin the mean and a ridge
    regression on the deviation from the bin mean; bin values Fourier-interpolated in φ (weighted by
    bin counts). `ridge` is per sample on inputs scaled by their overall std."""

    _arrays = ("coef_", "x_scale_")
    _optional_arrays = ("resid_cov_", "bin_x_prec_", "bin_counts_")
    _parameter_constraints: ClassVar[dict[str, Any]] = {
        "n_bins": Interval(int, 1, None),
        "n_harmonics": Interval(int, 0, None),
        "ridge": Interval(float, 0, None),
    }

    def __init__(self, n_bins: int = 20, n_harmonics: int = 4, ridge: float = 1e-2):
        self.n_bins = n_bins
        self.n_harmonics = n_harmonics
        self.ridge = ridge

    def fit(self, X, y, phase=None):
        """X (N, n_in), y (N, n_out), phase (N,) rad. Returns self."""
        self._validate_params()
        X, y = self._check_fit_xy(X, y)
        ph = np.mod(as_phase(phase, len(X), "GeometricModel.fit"), 2 * np.pi)
        d, n = X.shape[1], y.shape[1]
        sd = X.std(axis=0)
        self.x_scale_ = np.where(sd > 0, sd, 1.0)
        Xs = X / self.x_scale_
        b = np.minimum((ph / (2 * np.pi) * self.n_bins).astype(int), self.n_bins - 1)
        counts = np.bincount(b, minlength=self.n_bins)
        used = np.flatnonzero(counts >= 2)
        self._check_H(len(used), "occupied phase bins")
        params = np.empty((len(used), n + d + d * n))
        # per bin: (X_cᵀX_c / n_b + ridge)⁻¹ for the leverage of new points; unused bins: unit precision
        self.bin_x_prec_ = np.broadcast_to(np.eye(d), (self.n_bins, d, d)).copy()
        self.bin_counts_ = counts
        for j, k in enumerate(used):  # one small regression per bin
            xb, yb = Xs[b == k], y[b == k]
            xm, ym = xb.mean(axis=0), yb.mean(axis=0)
            xc = xb - xm
            G = xc.T @ xc + self.ridge * len(xb) * np.eye(d)
            try:
                B = np.linalg.solve(G, xc.T @ (yb - ym))
                self.bin_x_prec_[k] = np.linalg.inv(G / len(xb))
            except np.linalg.LinAlgError:  # ridge 0 and an input that does not vary within the bin
                raise ModelError(
                    f"{type(self).__name__}.fit: the inputs of phase bin {k} do not span their {d} dimensions "
                    f"(a constant or collinear input); use ridge > 0 (now {self.ridge})"
                ) from None
            params[j] = np.concatenate([ym, xm, B.ravel()])
        centres = (used + 0.5) * 2 * np.pi / self.n_bins
        w = np.sqrt(counts[used])[:, None]
        F = fourier_basis(centres, self.n_harmonics)
        self.coef_ = np.linalg.lstsq(F * w, params * w, rcond=None)[0]
        self.n_outputs_, self.n_features_in_ = n, d
        # per output: an intercept and d slopes, each a Fourier series of 2H+1 coefficients
        self._fit_residual_cov(X, y, ph, n_params=F.shape[1] * (1 + d))
        return self

    def _residual_bins(self) -> int:
        return self.n_bins

    def _leverage(self, X: np.ndarray, phase: np.ndarray) -> np.ndarray:
        """(1 + d²) / n_b (N,) of the bin regression: n_b the bin's samples, d² the Mahalanobis distance
        of the scaled input from the bin mean x̄(φ) under the bin's (ridge-regularised) input covariance.
        The Fourier interpolation across bins, which averages neighbouring bins, is not credited."""
        n, d = self.n_outputs_, self.n_features_in_
        b = phase_bins(phase, self.n_bins)
        xm = fourier_basis(phase, self.n_harmonics) @ self.coef_[:, n : n + d]
        dx = X / self.x_scale_ - xm
        d2 = np.einsum("nd,nde,ne->n", dx, self.bin_x_prec_[b], dx, optimize=True)
        return (1.0 + d2) / np.maximum(self.bin_counts_[b], 1)

    def _mean(self, X: np.ndarray, phase: np.ndarray) -> np.ndarray:
        """(N, n_out) from X (N, n_in) and phase (N,) rad."""
        n, d = self.n_outputs_, self.n_features_in_
        P = fourier_basis(phase, self.n_harmonics) @ self.coef_
        ym, xm, B = P[:, :n], P[:, n : n + d], P[:, n + d :].reshape(-1, d, n)
        return ym + np.einsum("nd,ndo->no", X / self.x_scale_ - xm, B)
