"""Motility-map models on arrays: GBR, A-GBR, Phase, Geometric; and their persistence.

Common interface: `fit(X, y, phase=None)`, `predict(X, y_prev=None, phase=None)`,
`rollout(X (S, L, 2d), y0 (S, n_out), phase=None)`, `get_state()` / `from_state()`, `save` / `load`.

Modules: `gaussian` (Gaussian kernels), `slopes` (slope estimators), `scaling` (column scalings), `gbr`
(the GBR estimator), `agbr` (A-GBR), `baselines` (Phase, Geometric), `store` (persistence), `_common`
(input and parameter checks, `RolloutResult`, the save/load mixin).
"""

from __future__ import annotations

from ..config import MODEL_NAMES, PAPER_RECIPE
from ._common import RolloutResult
from .agbr import AGBR
from .baselines import GeometricModel, PhaseModel, fourier_basis
from .gbr import GBR
from .scaling import noise_scale
from .slopes import conditional_slopes, eiv_slopes, tls_slopes
from .store import load_objects, read_header, register_persistable, save_objects

_CLASSES = {"phase": PhaseModel, "geometric": GeometricModel, "gbr": GBR, "agbr": AGBR}
#: model name (`config.MODEL_NAMES`, in that order) → class
MODELS = {name: _CLASSES[name] for name in MODEL_NAMES}

__all__ = [
    "AGBR",
    "GBR",
    "MODELS",
    "PAPER_RECIPE",
    "GeometricModel",
    "PhaseModel",
    "RolloutResult",
    "conditional_slopes",
    "eiv_slopes",
    "fourier_basis",
    "load_objects",
    "noise_scale",
    "read_header",
    "register_persistable",
    "save_objects",
    "tls_slopes",
]
