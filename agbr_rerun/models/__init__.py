"""Motility-map models on arrays: GBR, A-GBR, Phase, Geometric; and their persistence.

Common interface: `fit(X, y, phase=None)`, `predict(X, y_prev=None, phase=None)`,
`rollout(X (S, L, 2d), y0 (S, n_out), phase=None)`, `get_state()` / `from_state()`, `save` / `load`.
"""
from __future__ import annotations

from .baselines import GeometricModel, PhaseModel, fourier_basis
from .gbr import AGBR, GBR, PAPER_RECIPE, RolloutResult, conditional_slopes, eiv_slopes, noise_scale, tls_slopes
from .store import load_objects, read_header, register_persistable, save_objects

MODELS = {"phase": PhaseModel, "geometric": GeometricModel, "gbr": GBR, "agbr": AGBR}

__all__ = ["AGBR", "GBR", "MODELS", "PAPER_RECIPE", "GeometricModel", "PhaseModel", "RolloutResult",
           "conditional_slopes", "eiv_slopes", "fourier_basis", "load_objects", "noise_scale", "read_header",
           "register_persistable", "save_objects", "tls_slopes"]
