"""Mocap synthesis: markers in the world from body pose and body-frame points, noise, gaps, 6D bodies."""

from __future__ import annotations

import numpy as np


def to_world(pose: np.ndarray, local: np.ndarray, body_height: float) -> np.ndarray:
    """(T, M, 3) world points from planar poses (T, 3) and body-frame points (T, M, 3) or (M, 3), m.

    The body frame sits `body_height` above the ground, its z axis vertical.
    """
    local = np.broadcast_to(local, (pose.shape[0],) + np.shape(local)[-2:])
    c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
    out = np.empty(local.shape)
    out[..., 0] = pose[:, 0:1] + c * local[..., 0] - s * local[..., 1]
    out[..., 1] = pose[:, 1:2] + s * local[..., 0] + c * local[..., 1]
    out[..., 2] = body_height + local[..., 2]
    return out


def add_gaps(
    markers: np.ndarray,
    candidates: np.ndarray,
    rng: np.random.Generator,
    *,
    rate: float,
    per_minute: float,
    mean_frames: float,
    max_frames: int,
) -> np.ndarray:
    """Copy of `markers` (T, M, 3) with occlusion gaps (NaN) on the marker columns `candidates`.

    Gaps start as a Poisson process (`per_minute` per marker) and last 1 + geometric frames
    (mean `mean_frames`, at most `max_frames`); the first and last frame are never lost.
    """
    out = markers.copy()
    T = markers.shape[0]
    expected = per_minute * T / rate / 60.0
    for m in candidates:  # a handful of markers, not a per-sample loop
        n = rng.poisson(expected)
        starts = rng.integers(1, max(T - 1, 2), size=n)
        lengths = np.minimum(rng.geometric(1.0 / mean_frames, size=n), max_frames)
        frames = (starts[:, None] + np.arange(max_frames)[None, :])[np.arange(max_frames)[None, :] < lengths[:, None]]
        out[np.clip(frames, 1, T - 2), m] = np.nan
    return out


def rigid_body_poses(measured: np.ndarray, layout: np.ndarray) -> np.ndarray:
    """(T, 4, 4) least-squares rigid poses (Kabsch) mapping `layout` (M, 3) onto `measured` (T, M, 3).

    What a Qualisys 6D body export computes from its markers; frames with a missing marker are NaN.
    """
    ok = np.all(np.isfinite(measured), axis=(1, 2))
    mu_l = layout.mean(axis=0)
    mu_m = measured.mean(axis=1)
    H = np.einsum("mi,tmj->tij", layout - mu_l, measured - mu_m[:, None, :])
    H[~ok] = np.eye(3)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("tji,tkj->tik", Vt, U)))
    D = np.zeros_like(H)
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    R = np.einsum("tji,tjk,tlk->til", Vt, D, U)  # V D Uᵀ
    poses = np.zeros((measured.shape[0], 4, 4))
    poses[:, :3, :3] = R
    poses[:, :3, 3] = mu_m - np.einsum("tij,j->ti", R, mu_l)
    poses[:, 3, 3] = 1.0
    poses[~ok] = np.nan
    return poses
