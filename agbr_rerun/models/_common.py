"""Input checks and the save/load mixin shared by the four models."""
from __future__ import annotations

import os
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator

from ..errors import ModelError


def as_matrix(a, name: str, owner: str, *, cols: int | None = None, ndim: int = 2) -> np.ndarray:
    """`a` as a finite float64 array with `ndim` dims (and `cols` last-axis columns), else ModelError."""
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{owner}: {name} is not numeric ({exc})") from exc
    if ndim == 2 and arr.ndim == 1 and cols == 1:
        arr = arr[:, None]
    if arr.ndim != ndim:
        raise ModelError(f"{owner}: {name} must have {ndim} dimensions, got shape {arr.shape}")
    if cols is not None and arr.shape[-1] != cols:
        raise ModelError(f"{owner}: {name} has {arr.shape[-1]} columns, expected {cols}")
    bad = ~np.isfinite(arr)
    if bad.any():
        where = np.argwhere(bad)[0]
        raise ModelError(f"{owner}: {name} contains NaN or inf (first at index {tuple(int(i) for i in where)})")
    return arr


def as_phase(phase, n_rows: int | tuple, owner: str) -> np.ndarray:
    """Phase (rad) of shape `n_rows`; required by the phase-based models."""
    if phase is None:
        raise ModelError(f"{owner} needs phase (rad) for every sample")
    shape = (n_rows,) if isinstance(n_rows, int) else n_rows
    ph = as_matrix(phase, "phase", owner, ndim=len(shape))
    if ph.shape != shape:
        raise ModelError(f"{owner}: phase has shape {ph.shape}, expected {shape}")
    return ph


class ModelBase(BaseEstimator):
    """scikit-learn parameter handling plus `save(path)` / `load(path)` through `models.store`."""

    def _check_fitted(self) -> None:
        if not hasattr(self, "n_features_in_"):
            raise ModelError(f"{type(self).__name__} is not fitted: call fit() first")

    def _check_fit_xy(self, X, y) -> tuple[np.ndarray, np.ndarray]:
        owner = f"{type(self).__name__}.fit"
        X = as_matrix(X, "X", owner)
        y = as_matrix(y, "y", owner)
        if len(X) != len(y):
            raise ModelError(f"{owner}: X has {len(X)} rows but y has {len(y)}")
        return X, y

    def _check_X(self, X, method: str, ndim: int = 2) -> np.ndarray:
        self._check_fitted()
        return as_matrix(X, "X", f"{type(self).__name__}.{method}", cols=self.n_features_in_, ndim=ndim)

    def _json_params(self) -> dict[str, Any]:
        out = {}
        for k, v in self.get_params(deep=False).items():
            if isinstance(v, np.ndarray):
                v = v.tolist()
            elif isinstance(v, np.generic):
                v = v.item()
            elif isinstance(v, (list, tuple)):
                v = [x.item() if isinstance(x, np.generic) else x for x in v]
            elif v is not None and not isinstance(v, (bool, int, float, str)):
                raise ModelError(f"{type(self).__name__}: parameter {k}={v!r} cannot be saved "
                                 "(use an int random_state)")
            out[k] = v
        return out

    def save(self, path: str | os.PathLike[str], meta: dict | None = None):
        """Save this model alone (object name "model") to `path` (.npz)."""
        from .store import save_objects

        return save_objects(path, {"model": self}, meta)

    @classmethod
    def load(cls, path: str | os.PathLike[str]):
        """Load a model saved with `save`; ModelError if the file holds something else."""
        from .store import load_objects

        obj = load_objects(path).get("model")
        if not isinstance(obj, cls):
            raise ModelError(f"{path}: holds no {cls.__name__} under the name 'model'")
        return obj
