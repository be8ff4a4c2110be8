"""Planar rigid-body geometry and stride batching: SE(2) poses (x, y, θ), body velocities (v_x, v_y, ω),
the rigid fit of markers to a layout, and the padding of strides of different lengths into one batch.

Poses and velocities are arrays whose last axis holds (x, y, θ) or (v_x, v_y, ω); every function
broadcasts over the leading axes.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .errors import ModelError


def compose(g: np.ndarray, d: np.ndarray) -> np.ndarray:
    """SE(2) products g ∘ d (..., 3): the poses `d` given in the frames `g`, expressed in the world."""
    c, s = np.cos(g[..., 2]), np.sin(g[..., 2])
    return np.stack(
        [g[..., 0] + c * d[..., 0] - s * d[..., 1], g[..., 1] + s * d[..., 0] + c * d[..., 1], g[..., 2] + d[..., 2]],
        axis=-1,
    )


def integrate_body_velocity(v: np.ndarray, dt: float) -> np.ndarray:
    """Poses (..., L+1, 3) = (x, y, θ) from the identity, integrating body velocities v (..., L, 3)
    (v_x, v_y m/s, ω rad/s), each held constant over its step of `dt` seconds (exact SE(2) exponential,
    so a constant twist traces an exact circular arc)."""
    v = np.asarray(v, float)
    a = v[..., 2] * dt
    small = np.abs(a) < 1e-8
    a_safe = np.where(small, 1.0, a)
    s = np.where(small, 1 - a**2 / 6, np.sin(a_safe) / a_safe)
    c = np.where(small, a / 2, (1 - np.cos(a_safe)) / a_safe)
    # step displacement in the frame at the start of the step
    dx = (s * v[..., 0] - c * v[..., 1]) * dt
    dy = (c * v[..., 0] + s * v[..., 1]) * dt
    zero = np.zeros(v.shape[:-2] + (1,))
    theta = np.concatenate([zero, np.cumsum(a, axis=-1)], axis=-1)
    ct, st = np.cos(theta[..., :-1]), np.sin(theta[..., :-1])
    x = np.concatenate([zero, np.cumsum(ct * dx - st * dy, axis=-1)], axis=-1)
    y = np.concatenate([zero, np.cumsum(st * dx + ct * dy, axis=-1)], axis=-1)
    return np.stack([x, y, theta], axis=-1)


def world_to_body(rates: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """World-frame pose rates (N, 3) (ẋ, ẏ, θ̇) → body velocities (v_x, v_y, ω) at headings theta (N,)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.column_stack([c * rates[:, 0] + s * rates[:, 1], -s * rates[:, 0] + c * rates[:, 1], rates[:, 2]])


def rigid_offset(pose: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Fixed planar offset h = (x, y, δ) (m, m, rad) with pose ≈ reference · h, least squares over the
    frames where both (T, 3) poses are finite: δ the circular mean heading difference, (x, y) the mean of
    the position difference in the reference body frame."""
    ok = np.isfinite(pose).all(axis=1) & np.isfinite(reference).all(axis=1)
    if not ok.any():
        raise ModelError("rigid_offset: no frame where both poses are known")
    p, q = pose[ok], reference[ok]
    delta = np.angle(np.mean(np.exp(1j * (p[:, 2] - q[:, 2]))))
    c, s = np.cos(q[:, 2]), np.sin(q[:, 2])
    d = p[:, :2] - q[:, :2]
    return np.r_[np.mean(c * d[:, 0] + s * d[:, 1]), np.mean(-s * d[:, 0] + c * d[:, 1]), delta]


def change_body_frame(v: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Body velocities (..., 3) of frame g expressed in the frame g·h, h = `offset` (x, y, δ):
    Ad_{h⁻¹} v = (R(−δ)(v_xy + ω·(−h_y, h_x)), ω)."""
    v = np.asarray(v, float)
    hx, hy, d = offset
    ux, uy = v[..., 0] - v[..., 2] * hy, v[..., 1] + v[..., 2] * hx
    c, s = np.cos(d), np.sin(d)
    return np.stack([c * ux + s * uy, -s * ux + c * uy, v[..., 2]], axis=-1)


def reexpress(v: np.ndarray, reference_pose: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Body velocities v (T, 3) of the frame with poses `reference_pose` (T, 3), expressed in a frame
    rigidly attached to it whose poses are `pose` (T, 3) (the fixed offset fitted by `rigid_offset`).

    A marker-based body frame sits at a fixed offset from a simulator's body frame; this gives the true
    velocity in the measured frame."""
    return change_body_frame(v, rigid_offset(pose, reference_pose))


def kabsch(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Rigid poses (T, 4, 4) that best map `reference` (B, 3) onto `points` (T, B, 3) (NaN = missing).

    Least squares over the markers present in each frame; NaN poses where fewer than 3 are present.
    """
    w = np.isfinite(points).all(axis=2).astype(float)  # (T, B)
    n = w.sum(axis=1)
    p = np.where(w[..., None] > 0, points, 0.0)
    safe_n = np.maximum(n, 1)[:, None]
    cp = p.sum(axis=1) / safe_n  # (T, 3)
    cq = (w @ reference) / safe_n
    P = (p - cp[:, None]) * w[..., None]
    Q = (reference[None] - cq[:, None]) * w[..., None]
    H = np.einsum("tbi,tbj->tij", Q, P)  # reference → points
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("tij,tjk->tik", U, Vt)))
    D = np.zeros((len(d), 3, 3))
    D[:, 0, 0] = 1
    D[:, 1, 1] = 1
    D[:, 2, 2] = np.where(d == 0, 1, d)
    R = np.einsum("tji,tjk,tlk->til", Vt, D, U)  # V D Uᵀ
    g = np.zeros((len(n), 4, 4))
    g[:, :3, :3] = R
    g[:, :3, 3] = cp - np.einsum("tij,tj->ti", R, cq)
    g[:, 3, 3] = 1
    g[n < 3] = np.nan
    return g


def planar_pose(g: np.ndarray) -> np.ndarray:
    """SE(2) projection (T, 3) = (x, y, θ) of poses (T, 4, 4); θ of the rotation about z closest to the
    pose's rotation (least squares over its x-y block), unwrapped over the finite frames."""
    theta = np.arctan2(g[:, 1, 0] - g[:, 0, 1], g[:, 0, 0] + g[:, 1, 1])  # closest planar rotation
    ok = np.isfinite(theta)
    theta[ok] = np.unwrap(theta[ok])
    return np.column_stack([g[:, 0, 3], g[:, 1, 3], theta])


class StrideBatch(NamedTuple):
    """Strides of different lengths as one (S, L) batch, L the longest stride.

    rows (S, L): frame index of each step; past a stride's end it repeats the stride's last frame, so
    gathered inputs stay finite and a causal model's padded steps change nothing inside the stride.
    inside (S, L): True on a stride's own steps. lengths (S,): frames per stride.
    """

    rows: np.ndarray
    inside: np.ndarray
    lengths: np.ndarray

    def gather(self, a: np.ndarray, fill: float | None = None) -> np.ndarray:
        """a[rows] (S, L, ...) of per-frame values a (T, ...); padded steps set to `fill` when given
        (0 for velocities, which then integrate to nothing)."""
        out = a[self.rows]
        if fill is not None:
            out = np.where(self.inside.reshape(self.inside.shape + (1,) * (out.ndim - 2)), out, fill)
        return out

    def scatter(self, values: np.ndarray, T: int, fill: float = np.nan) -> np.ndarray:
        """Per-frame array (T, ...) holding the strides' own steps of `values` (S, L, ...), `fill` elsewhere."""
        out = np.full((T,) + values.shape[2:], fill, dtype=np.result_type(values, type(fill)))
        out[self.rows[self.inside]] = values[self.inside]
        return out


def stride_batch(stride_starts: np.ndarray, which: np.ndarray | None = None) -> StrideBatch:
    """Batch of the strides [starts[i], starts[i+1]) (those listed in `which`, default all).

    Raises ModelError unless the starts increase."""
    starts = np.asarray(stride_starts, np.int64)
    lengths = np.diff(starts)
    if (lengths <= 0).any() or (len(starts) and starts[0] < 0):
        raise ModelError(f"stride starts must increase from 0 or later, got {starts.tolist()}")
    first = starts[:-1]
    if which is not None:
        first, lengths = first[which], lengths[which]
    L = int(lengths.max()) if len(lengths) else 0
    steps = np.arange(L)[None]
    rows = first[:, None] + np.minimum(steps, lengths[:, None] - 1)
    return StrideBatch(rows, steps < lengths[:, None], lengths)
