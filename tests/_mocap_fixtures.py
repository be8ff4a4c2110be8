"""Synthetic trials with known values, shared by the reader, MCAP and convert tests."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from agbr_rerun.trial import Trial


def make_trial(n_frames: int = 50, n_markers: int = 4, rate: float = 120.0, seed: int = 0,
               bodies: bool = True, gaps: bool = True) -> Trial:
    """Markers on a smooth path (metres, 1 µm grid so mm/3-decimal files hold them exactly) with gaps."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / rate
    markers = rng.uniform(-1.5, 1.5, (1, n_markers, 3)) + 0.2 * np.sin(2 * np.pi * t)[:, None, None]
    markers = np.round(markers * 1e6) / 1e6
    if gaps:
        markers[3, 1] = np.nan
        markers[10:14, -1] = np.nan
    names = ["body front", "body rear"] + [f"New {i:04d}" for i in range(n_markers - 2)]
    body = {}
    if bodies:
        rot = Rotation.from_euler("XYZ", np.c_[0.3 * t, 0.2 + 0 * t, 1.0 + t]).as_matrix()
        pose = np.zeros((n_frames, 4, 4))
        pose[:, :3, :3], pose[:, 3, 3] = rot, 1.0
        pose[:, :3, 3] = np.round(np.c_[0.3 * t, -0.1 * t, 0.05 + 0 * t] * 1e6) / 1e6
        pose[5] = np.nan
        body = {"robot": pose}
    return Trial(t, markers, names, rate, bodies=body, conditions={"robot": "bigant", "steer": 0.25})
