"""What the four models share: input checks, the declarative parameter checks, the rollout result,
and the save/load mixin."""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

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


# ---- parameter constraints ------------------------------------------------------------------------
class Options:
    """A parameter that must be one of the given strings."""

    def __init__(self, *values: str):
        self.values = values

    def accepts(self, value) -> bool:
        return isinstance(value, str) and value in self.values

    def __str__(self) -> str:
        return "one of " + ", ".join(map(repr, self.values))


class Interval:
    """A parameter that must be a finite number of `kind` (int or float; bool is neither) in the interval
    from `low` to `high` (None: unbounded), `closed` "both", "left", "right" or "neither"."""

    def __init__(self, kind: type, low: float | None, high: float | None, closed: str = "both"):
        if kind not in (int, float) or closed not in ("both", "left", "right", "neither"):
            raise TypeError(f"Interval({kind!r}, closed={closed!r}): kind int or float, closed both/left/right/neither")
        self.kind, self.low, self.high, self.closed = kind, low, high, closed

    def accepts(self, value) -> bool:
        types = numbers.Integral if self.kind is int else numbers.Real
        if isinstance(value, bool) or not isinstance(value, types) or not math.isfinite(value):
            return False
        if self.low is not None and (value < self.low or (value == self.low and self.closed in ("right", "neither"))):
            return False
        return self.high is None or not (
            value > self.high or (value == self.high and self.closed in ("left", "neither"))
        )

    def __str__(self) -> str:
        what = "an integer" if self.kind is int else "a number"
        lo_in, hi_in = self.closed in ("both", "left"), self.closed in ("both", "right")
        if self.low is not None and self.high is not None:
            return f"{what} in {'[' if lo_in else '('}{self.low}, {self.high}{']' if hi_in else ')'}"
        if self.low is not None:
            return f"{what} {'>=' if lo_in else '>'} {self.low}"
        if self.high is not None:
            return f"{what} {'<=' if hi_in else '<'} {self.high}"
        return what


class Boolean:
    """A parameter that must be True or False (numpy's bool too)."""

    def accepts(self, value) -> bool:
        return isinstance(value, (bool, np.bool_))

    def __str__(self) -> str:
        return "True or False"


class NumberArray:
    """A parameter that must be a non-empty 1-D array-like of finite numbers (`integer`: of integers; an
    empty one is allowed then); its shape against the data is checked where the data are known."""

    def __init__(self, what: str = "an array of numbers", integer: bool = False):
        self.what, self.integer = what, integer

    def accepts(self, value) -> bool:
        if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, (list, tuple, np.ndarray)):
            return False
        try:
            arr = np.asarray(value)
        except ValueError:  # ragged
            return False
        if arr.ndim != 1 or (arr.size == 0 and not self.integer):
            return False
        if self.integer:
            return arr.size == 0 or arr.dtype.kind in "iu"
        return arr.dtype.kind in "iuf" and bool(np.isfinite(arr).all())

    def __str__(self) -> str:
        return self.what


#: a constraint, or a tuple of them of which one must hold (None in the tuple allows None)
Constraint = Any
#: a rule over several parameters: (holds(params) -> bool, what it requires)
Rule = tuple[Callable[[dict[str, Any]], bool], str]


def check_params(
    owner: str, params: Mapping[str, Any], constraints: Mapping[str, Constraint], rules: tuple[Rule, ...] = ()
) -> None:
    """Check `params` against the table `constraints` {name: constraint or tuple of alternatives} and
    the cross-parameter `rules`; ModelError "<owner>: <name> must be <what>, got <value>" for the first
    parameter that breaks its constraint. Every parameter needs an entry (TypeError otherwise: a
    parameter the table forgot is a programming error)."""
    if missing := set(params) - set(constraints):
        raise TypeError(f"{owner}: no constraint for parameter(s) {sorted(missing)}")
    for name, value in params.items():
        allowed = constraints[name] if isinstance(constraints[name], tuple) else (constraints[name],)
        if value is None and None in allowed:
            continue
        if not any(c is not None and c.accepts(value) for c in allowed):
            what = " or ".join("None" if c is None else str(c) for c in allowed)
            raise ModelError(f"{owner}: {name} must be {what}, got {value!r}")
    for holds, requirement in rules:
        if not holds(params):
            raise ModelError(f"{owner}: {requirement}")


@dataclass
class RolloutResult:
    """Free-running rollout of S strides of L steps: predictions and the weights that made them."""

    y: np.ndarray  # (S, L, n_out) predicted outputs, data units
    weights: np.ndarray  # (S, L, K) branch weights (rows sum to 1)
    guard_fired: np.ndarray  # (S, L) bool: the rollout guard replaced the weights by classic ones
    cov: np.ndarray | None = None  # (S, L, n_out, n_out) predictive covariance of each step, data units

    @property
    def guard_rate(self) -> float:
        """Fraction of steps at which the guard fired."""
        return float(self.guard_fired.mean()) if self.guard_fired.size else 0.0


class ModelBase(BaseEstimator):
    """scikit-learn parameter handling, the parameter table check, and `save(path)` / `load(path)` through
    `models.store`.

    Subclasses declare `_parameter_constraints` {parameter: constraint} (see `check_params`) and may add
    `_parameter_rules` for conditions over several parameters.
    """

    _parameter_constraints: ClassVar[dict[str, Constraint]] = {}
    _parameter_rules: ClassVar[tuple[Rule, ...]] = ()

    def _validate_params(self) -> None:
        """ModelError unless every parameter satisfies the class's table."""
        check_params(
            type(self).__name__, self.get_params(deep=False), self._parameter_constraints, self._parameter_rules
        )

    def _check_fitted(self) -> None:
        if not hasattr(self, "n_features_in_"):
            raise ModelError(f"{type(self).__name__} is not fitted: call fit() first")

    def _check_fit_xy(self, X, y) -> tuple[np.ndarray, np.ndarray]:
        owner = f"{type(self).__name__}.fit"
        X = as_matrix(X, "X", owner)
        y = as_matrix(y, "y", owner)
        if len(X) != len(y):
            raise ModelError(f"{owner}: X has {len(X)} rows but y has {len(y)}")
        if not (X.shape[1] and y.shape[1]):
            raise ModelError(f"{owner}: X and y need a column each, got shapes {X.shape} and {y.shape}")
        return X, y

    def _check_X(self, X, method: str, ndim: int = 2) -> np.ndarray:
        self._check_fitted()
        return as_matrix(X, "X", f"{type(self).__name__}.{method}", cols=self.n_features_in_, ndim=ndim)

    def set_disp_cov_scale(self, scale) -> ModelBase:
        """Calibrate the stride-displacement covariances this model's rollouts give (`TrialPrediction.disp_cov`):
        `scale` (3,) multiplies the standard deviations of (x, y, θ) (cov → diag(s) cov diag(s)); fit it on
        held-out strides of the training trials (`evaluate.fit_disp_cov_scale`), never on test sets.
        Saved with the model. None removes it. Returns self."""
        if scale is None:
            self.__dict__.pop("disp_cov_scale_", None)
            return self
        s = as_matrix(scale, "scale", f"{type(self).__name__}.set_disp_cov_scale", ndim=1)
        if s.shape != (3,) or (s <= 0).any():
            raise ModelError(f"{type(self).__name__}.set_disp_cov_scale: need 3 positive scales, got {s.tolist()}")
        self.disp_cov_scale_ = s
        return self

    def _calibration_arrays(self) -> dict[str, np.ndarray]:
        return {"disp_cov_scale": self.disp_cov_scale_} if hasattr(self, "disp_cov_scale_") else {}

    def _set_calibration(self, arrays: Mapping[str, np.ndarray]) -> None:
        if "disp_cov_scale" in arrays:
            self.disp_cov_scale_ = np.asarray(arrays["disp_cov_scale"])

    def json_params(self) -> dict[str, Any]:
        """`get_params()` as JSON holds them (arrays and tuples as lists, NumPy scalars as numbers), as the
        model file stores them; ModelError for a parameter JSON cannot hold."""
        out = {}
        for k, v in self.get_params(deep=False).items():
            if isinstance(v, np.ndarray):
                v = v.tolist()
            elif isinstance(v, np.generic):
                v = v.item()
            elif isinstance(v, (list, tuple)):
                v = [x.item() if isinstance(x, np.generic) else x for x in v]
            elif v is not None and not isinstance(v, (bool, int, float, str)):
                raise ModelError(
                    f"{type(self).__name__}: parameter {k}={v!r} cannot be saved (use an int random_state)"
                )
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
