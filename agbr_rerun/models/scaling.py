"""Per-column centring and scaling of joint samples z = (y, x) before a mixture fit: by the noise level
(from second differences), by the spread, not at all, or by given scales. Pure functions on arrays."""

from __future__ import annotations

import math

import numpy as np

from ..errors import ModelError
from ._common import as_matrix

#: the named scalings `column_scaling` accepts (besides an array of scales)
SCALINGS = ("noise", "std", "none")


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


def column_scaling(Z: np.ndarray, scale, owner: str) -> tuple[np.ndarray, np.ndarray]:
    """Centre (D,) and scale (D,) of the columns of Z (N, D) so that (Z − center) / scale is the
    coordinates a mixture is fitted in.

    scale: "noise" (`noise_scale`; rows in time order), "std" (the column spread, 1 for constant
    columns), "none" (no centring, unit scale) or an array (D,) of positive scales (centred by the mean).
    Raises ModelError (naming `owner`) for an array of the wrong shape or with non-positive entries.
    """
    D = Z.shape[1]
    if isinstance(scale, str):
        if scale == "noise":
            out = noise_scale(Z)
        elif scale == "std":
            sd = Z.std(axis=0)
            out = np.where(sd > 0, sd, 1.0)
        elif scale == "none":
            out = np.ones(D)
        else:
            raise ModelError(
                f"{owner}: scale must be one of {', '.join(map(repr, SCALINGS))} or an array, got {scale!r}"
            )
        return (Z.mean(axis=0) if scale != "none" else np.zeros(D)), out
    out = as_matrix(scale, "scale", owner, ndim=1)
    if out.shape != (D,) or (out <= 0).any():
        raise ModelError(f"{owner}: scale array must be ({D},) positive")
    return Z.mean(axis=0), out
