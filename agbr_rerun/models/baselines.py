"""The paper's phase-based reference models: Phase (Fourier series of v_b in φ) and Geometric
(Bittner et al. 2018: per phase bin a mean and a first-order correction in (r, ṙ), Fourier-interpolated)."""
from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from ..errors import ModelError
from ._common import Interval, ModelBase, as_matrix, as_phase
from .store import register_persistable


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
            raise ModelError(f"{type(self).__name__}.fit: {n_points} {what} are too few for "
                             f"{self.n_harmonics} harmonics (need {2 * self.n_harmonics + 1})")

    def rollout(self, X, y0, phase=None, return_weights: bool = False, x0=None):
        """X (S, L, n_in), phase (S, L) → (S, L, n_out). No feedback from y, so y0 is only checked
        (x0 and return_weights are accepted for interface parity with GBR and ignored)."""
        X = self._check_X(X, "rollout", ndim=3)
        S, L, d = X.shape
        as_matrix(y0, "y0", f"{type(self).__name__}.rollout", cols=self.n_outputs_)
        ph = as_phase(phase, (S, L), f"{type(self).__name__}.rollout")
        return self.predict(X.reshape(S * L, d), phase=ph.ravel()).reshape(S, L, -1)

    def get_state(self):
        self._check_fitted()
        arrays = {k.rstrip("_"): getattr(self, k) for k in self._arrays}
        return arrays, {"params": self._json_params(), "n_outputs": self.n_outputs_,
                        "n_features_in": self.n_features_in_}

    @classmethod
    def from_state(cls, arrays, meta):
        model = cls(**meta["params"])
        model.n_outputs_, model.n_features_in_ = int(meta["n_outputs"]), int(meta["n_features_in"])
        for k in cls._arrays:
            setattr(model, k, np.asarray(arrays[k.rstrip("_")]))
        return model


@register_persistable
class PhaseModel(_PhaseBase):
    """v_b(φ) as a Fourier series with `n_harmonics` harmonics, least squares (ridge `ridge` per sample)."""

    _arrays = ("coef_",)
    _parameter_constraints: ClassVar[dict[str, Any]] = {"n_harmonics": Interval(int, 0, None), "ridge": Interval(float, 0, None)}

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
        return self

    def predict(self, X, y_prev=None, phase=None, X_prev=None) -> np.ndarray:
        """(N, n_out) phase-averaged v_b at `phase` (N,); X's values, y_prev and X_prev are not used."""
        X = self._check_X(X, "predict")
        return fourier_basis(as_phase(phase, len(X), "PhaseModel.predict"), self.n_harmonics) @ self.coef_


@register_persistable
class GeometricModel(_PhaseBase):
    """v_b ≈ v̄(φ) + B(φ) ((x - x̄(φ)) / x_scale), x = (r, ṙ): per phase bin the mean and a ridge
    regression on the deviation from the bin mean; bin values Fourier-interpolated in φ (weighted by
    bin counts). `ridge` is per sample on inputs scaled by their overall std."""

    _arrays = ("coef_", "x_scale_")
    _parameter_constraints: ClassVar[dict[str, Any]] = {"n_bins": Interval(int, 1, None), "n_harmonics": Interval(int, 0, None),
                              "ridge": Interval(float, 0, None)}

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
        for j, k in enumerate(used):  # one small regression per bin
            xb, yb = Xs[b == k], y[b == k]
            xm, ym = xb.mean(axis=0), yb.mean(axis=0)
            xc = xb - xm
            B = np.linalg.solve(xc.T @ xc + self.ridge * len(xb) * np.eye(d), xc.T @ (yb - ym))
            params[j] = np.concatenate([ym, xm, B.ravel()])
        centres = (used + 0.5) * 2 * np.pi / self.n_bins
        w = np.sqrt(counts[used])[:, None]
        F = fourier_basis(centres, self.n_harmonics)
        self.coef_ = np.linalg.lstsq(F * w, params * w, rcond=None)[0]
        self.n_outputs_, self.n_features_in_ = n, d
        return self

    def predict(self, X, y_prev=None, phase=None, X_prev=None) -> np.ndarray:
        """(N, n_out) from X (N, n_in) and phase (N,) rad; y_prev and X_prev are not used."""
        X = self._check_X(X, "predict")
        n, d = self.n_outputs_, self.n_features_in_
        P = fourier_basis(as_phase(phase, len(X), "GeometricModel.predict"), self.n_harmonics) @ self.coef_
        ym, xm, B = P[:, :n], P[:, n:n + d], P[:, n + d:].reshape(-1, d, n)
        return ym + np.einsum("nd,ndo->no", X / self.x_scale_ - xm, B)
