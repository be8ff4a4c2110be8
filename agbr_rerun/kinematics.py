"""Kinematics of one trial: body frame, planar pose, body velocity v_b in se(2), shape r and ṙ.

Marker convention (docs/architecture.md): markers whose name starts with ``body`` are rigid with the
body; every other marker is shape. A 6D body in the trial, when present, defines the body frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from math import comb

import numpy as np
from scipy.signal import savgol_coeffs, savgol_filter
from sklearn.decomposition import PCA

from .config import default_body_markers
from .errors import MocapFormatError, ModelError
from .markers import BodyChoice, Treadmill
from .se2 import kabsch, planar_pose, world_to_body
from .trial import Trial


@dataclass
class Kinematics:
    """Per-frame kinematic quantities of one trial (T frames, NaN where unknown).

    pose (T, 3): planar body pose (x m, y m, θ rad, θ unwrapped) in the world.
    v_body (T, 3): body velocity (v_x, v_y m/s, ω rad/s) in the body frame.
    shape (T, D), shape_vel (T, D): shape markers in the body frame (m, m/s), flattened marker-major.
    valid (T,): frames inside a segment; segments: list of (start, stop) frame ranges, never bridged.
    noise: measurement-noise std left in the smoothed outputs, from a robust white-noise estimate of the
      raw signals (`noise_std`) and the filter gains: "v_body" (3,), "shape" (D,), "shape_vel" (D,).
    """

    times: np.ndarray
    rate: float
    pose: np.ndarray
    v_body: np.ndarray
    shape: np.ndarray
    shape_vel: np.ndarray
    valid: np.ndarray
    segments: list[tuple[int, int]]
    shape_names: list[str]
    noise: dict[str, np.ndarray] | None = None
    layout: np.ndarray | None = None  # body-marker layout of the rigid fit (None with a 6D body)
    windows: dict[str, int] | None = None  # Savitzky–Golay windows (frames): v_x, v_y, omega, shape
    body: BodyChoice | None = None  # the body and shape markers used, and why (pipelines set it)
    up: str | None = None  # the file's axis made vertical (pipelines set it)
    belt: Treadmill | None = None  # treadmill belt motion added to the markers (pipelines set it)


def savgol_window(rate: float, seconds: float, polyorder: int) -> int:
    """Odd Savitzky–Golay window (frames) closest to `seconds`, at least polyorder + 2."""
    w = max(int(round(seconds * rate)) | 1, (polyorder + 2) | 1)
    return w


def fill_gaps(a: np.ndarray, max_gap: int) -> np.ndarray:
    """Linearly interpolate NaN runs of at most `max_gap` frames in each column of `a` (T, D).

    Runs touching either end and longer runs stay NaN.
    """
    a = np.array(a, dtype=float, copy=True)
    flat = a.reshape(a.shape[0], -1)
    t = np.arange(flat.shape[0])
    for j in range(flat.shape[1]):  # columns, not samples: each column is one vectorised interp
        col = flat[:, j]
        bad = ~np.isfinite(col)
        if not bad.any() or bad.all():
            continue
        run_id = np.cumsum(np.r_[True, bad[1:] != bad[:-1]])
        lengths = np.bincount(run_id)[run_id]
        inner = (t >= np.argmax(~bad)) & (t <= len(col) - 1 - np.argmax(~bad[::-1]))
        fill = bad & inner & (lengths <= max_gap)
        if fill.any():
            col[fill] = np.interp(t[fill], t[~bad], col[~bad])
    return a


def runs(mask: np.ndarray, min_length: int = 1) -> list[tuple[int, int]]:
    """(start, stop) ranges of consecutive True values in `mask` at least `min_length` long."""
    m = np.r_[False, np.asarray(mask, bool), False]
    edges = np.flatnonzero(m[1:] != m[:-1])
    return [(int(s), int(e)) for s, e in zip(edges[::2], edges[1::2]) if e - s >= min_length]


def _mean_config(points: np.ndarray, path) -> tuple[np.ndarray, np.ndarray]:
    """Mean body-marker configuration (B, 3), centred, in the frame of a world-aligned snapshot (z up),
    and the summed horizontal body-frame displacement (2,) m of the trial in that frame."""
    complete = np.flatnonzero(np.isfinite(points).all(axis=(1, 2)))
    if len(complete) == 0:
        raise MocapFormatError(path, "no frame shows every body marker; cannot build a body frame")
    ref = points[complete[len(complete) // 2]]
    ref = ref - ref.mean(axis=0)
    g = kabsch(points[complete], ref)
    inv = np.linalg.inv(g)
    aligned = np.einsum("tij,tbj->tbi", inv[:, :3, :3], points[complete] - g[:, None, :3, 3])
    mean = aligned.mean(axis=0)
    mean -= mean.mean(axis=0)
    vel = np.einsum("tji,tj->ti", g[1:, :3, :3], np.diff(g[:, :3, 3], axis=0))[np.diff(complete) == 1]
    return mean, vel[:, :2].sum(axis=0)


def _along(mean: np.ndarray, travel: np.ndarray, path) -> np.ndarray:
    """`mean` (B, 3) rotated about z so that x points along `travel` (2,)."""
    if not np.linalg.norm(travel) > 0:
        raise MocapFormatError(path, "the body does not move; cannot orient a marker-based body frame")
    ax = travel / np.linalg.norm(travel)
    rot = np.array([[ax[0], ax[1], 0], [-ax[1], ax[0], 0], [0, 0, 1]])
    return mean @ rot.T


def _reference_config(points: np.ndarray, path) -> np.ndarray:
    """Mean body-marker configuration (B, 3) in a body frame: origin at the centroid, z up, x along the
    trial's net direction of travel (a marker layout has no intrinsic forward axis; principal axes of a
    few markers are arbitrary: they tilt with the layout)."""
    return _along(*_mean_config(points, path), path)


def body_layout(trials: Sequence[Trial], body_markers: list[str] | None = None) -> np.ndarray:
    """Body-marker layout (B, 3), m, in a body frame shared by all `trials`: x along their summed
    body-frame displacement (each trial weighted by the distance it travelled, so a gait that barely
    moves cannot set the axis). Fit once on training trials and pass as `compute_kinematics(...,
    layout=...)` to every trial, so all trials use the same body frame."""
    means, travel = [], np.zeros(2)
    for t in trials:
        names = body_markers or default_body_markers(t.marker_names)
        mean, disp = _mean_config(t.markers[:, [t.marker_names.index(n) for n in names]], t.path)
        if means:  # express this trial's layout and travel in the first trial's snapshot frame
            g = kabsch(mean[None], means[0])[0]
            mean, disp = (mean - g[:3, 3]) @ g[:3, :3], (g[:3, :3].T @ np.r_[disp, 0.0])[:2]
        means.append(mean)
        travel += disp
    return _along(np.mean(means, axis=0), travel, trials[0].path if trials else None)


def _poses(trial, body, body_markers, layout) -> tuple[np.ndarray, np.ndarray | None]:
    if body is None and len(trial.bodies) == 1 and body_markers is None:
        body = next(iter(trial.bodies))
    if body is not None:
        if body not in trial.bodies:
            raise MocapFormatError(trial.path, f"no 6D body {body!r} (have {sorted(trial.bodies)})")
        return trial.bodies[body], None
    names = body_markers or default_body_markers(trial.marker_names)
    if len(names) < 3:
        raise MocapFormatError(trial.path, f"need >= 3 body markers for a rigid fit, found {names}")
    idx = [trial.marker_names.index(n) for n in names]
    pts = trial.markers[:, idx]
    if layout is not None and np.shape(layout) != (len(idx), 3):
        raise MocapFormatError(trial.path, f"body layout has shape {np.shape(layout)}, expected ({len(idx)}, 3)")
    layout = _reference_config(pts, trial.path) if layout is None else np.asarray(layout, float)
    return kabsch(pts, layout), layout


AUTO_RANGE_S = (0.05, 1.0)  # candidate windows of smooth_s="auto", s (the top bounds the frames lost at gaps)
SHAPE_SMOOTH_S = 0.12  # window of r, ṙ under smooth_s="auto": model inputs keep one filter across trials


def noise_std(
    a: np.ndarray, order: int, raw_ok: np.ndarray | None = None, heading: np.ndarray | None = None
) -> np.ndarray:
    """Robust white-noise std (C,) of each column of `a` (T, C) from its `order`-th differences, which
    annihilate the local polynomials a Savitzky–Golay fit of degree order − 1 keeps: var Δᵏa = C(2k, k)σ².
    Differences that touch a NaN or a frame not in `raw_ok` (T, C) (interpolated) are left out. With
    `heading` (T,) rad, columns 0, 1 are world x, y and their differences are rotated into the body frame
    first: a marker fit's position noise is anisotropic in the body frame (lever arms of the layout)."""
    d = np.diff(a, order, axis=0)
    if raw_ok is not None:
        win = np.lib.stride_tricks.sliding_window_view(np.asarray(raw_ok, bool), order + 1, axis=0)
        d = np.where(win.all(axis=-1), d, np.nan)
    if heading is not None:
        th = heading[order // 2 : len(heading) - (order + 1) // 2]
        d = np.column_stack([world_to_body(d[:, :3], th), d[:, 3:]])
    mad = np.nanmedian(np.abs(d - np.nanmedian(d, axis=0)), axis=0)
    return 1.4826 * mad / np.sqrt(comb(2 * order, order))


def auto_windows(
    pose: np.ndarray,
    segments: list[tuple[int, int]],
    rate: float,
    polyorder: int,
    sigma: np.ndarray,
    range_s: tuple[float, float] = AUTO_RANGE_S,
) -> np.ndarray:
    """Savitzky–Golay windows (3,) frames for (v_x, v_y, ω) that minimise an estimate of each
    derivative's mean squared error, never looking at any truth.

    For a window w the body velocity V_w (degree `polyorder`) is compared with V⁺_w, the same window at
    degree polyorder + 2, whose bias is of higher order in w. With white pose noise of std `sigma` (3,)
    (body-frame x, y and θ, see `noise_std`) and derivative filters h_w, h⁺_w:
    E mean (V_w − V⁺_w)² = (b_w − b⁺_w)² + σ²‖h_w − h⁺_w‖², so
    R(w) = mean (V_w − V⁺_w)² − σ²‖h_w − h⁺_w‖² + σ²‖h_w‖² estimates bias² + variance of V_w, unbiased
    while b⁺_w ≪ b_w. Candidate windows are log-spaced in `range_s` (s) and capped by the longest
    segment; R is averaged over the interior frames of every segment that holds the longest window.
    Known failure (docs/validation.md §1): when the window spans a fast oscillation, both fits flatten it,
    b⁺_w ≈ b_w and R misses the bias (Multipod ω picks the longest window). A reference of half the
    window avoids that but needs σ to within a few per cent (its noise is ~16× that of V_w).
    `pose` (T, 3) raw planar pose (x, y m, θ rad), gaps filled; `segments` finite (start, stop) ranges."""
    dt = 1.0 / rate
    lo = savgol_window(rate, range_s[0], polyorder + 2)
    hi = min(savgol_window(rate, range_s[1], polyorder), max(e - s for s, e in segments))
    hi -= 1 - hi % 2
    if hi <= lo:
        return np.full(3, max(hi, (polyorder + 2) | 1))
    grid = np.unique(np.round(np.geomspace(lo, hi, 24)).astype(int) | 1)
    grid = grid[(grid >= lo) & (grid <= hi)]
    half = grid[-1] // 2
    use = [(s, e) for s, e in segments if e - s >= grid[-1]]
    s2 = sigma**2
    risk = np.empty((len(grid), 3))
    for i, w in enumerate(grid):  # windows × segments, each a vectorised filter over its frames
        diff = []
        for s, e in use:
            d = [
                savgol_filter(pose[s:e], w, q, deriv=1, delta=dt, axis=0)[half : e - s - half]
                for q in (polyorder, polyorder + 2)
            ]
            diff.append(world_to_body(d[0] - d[1], pose[s + half : e - half, 2]))
        h = savgol_coeffs(w, polyorder, deriv=1, delta=dt)
        hp = savgol_coeffs(w, polyorder + 2, deriv=1, delta=dt)
        risk[i] = np.mean(np.concatenate(diff) ** 2, axis=0) + s2 * (h @ h - (h - hp) @ (h - hp))
    return grid[np.argmin(risk, axis=0)]


def compute_kinematics(
    trial: Trial,
    *,
    body: str | None = None,
    body_markers: list[str] | None = None,
    layout: np.ndarray | None = None,
    max_gap: int = 12,
    smooth_s: float | str = 0.12,
    polyorder: int = 3,
) -> Kinematics:
    """Body frame, planar pose, v_b, shape and ṙ of one trial.

    `layout`: body-marker layout for the rigid fit (see `body_layout`); ignored with a 6D body.
    Gaps of at most `max_gap` frames are interpolated; longer gaps split segments. Derivatives come from
    a Savitzky–Golay filter of degree `polyorder`, applied per segment, of window ≈ `smooth_s` seconds;
    `smooth_s="auto"` picks the window of each of v_x, v_y, ω per trial from the data (`auto_windows`)
    and smooths r, ṙ with `SHAPE_SMOOTH_S`. The windows used are in `Kinematics.windows`.
    """
    auto = isinstance(smooth_s, str)
    if auto and smooth_s != "auto":
        raise ModelError(f"smooth_s must be a number of seconds or 'auto', got {smooth_s!r}")
    if trial.n_frames < polyorder + 2:  # the noise estimate takes differences of order polyorder + 1
        raise MocapFormatError(
            trial.path,
            f"{trial.n_frames} frames: the kinematics need at least {polyorder + 2} (polyorder {polyorder} + 2)",
        )
    names = body_markers or default_body_markers(trial.marker_names)
    shape_idx = [i for i, n in enumerate(trial.marker_names) if n not in names]
    if not shape_idx:
        raise MocapFormatError(trial.path, "no shape markers (every marker is a body marker)")
    g, layout = _poses(trial, body, body_markers, layout)
    raw_pose = planar_pose(g)
    pose = fill_gaps(raw_pose, max_gap)
    # shape uses the full 3D pose, so body roll/pitch does not leak into r
    gi = np.linalg.inv(np.where(np.isfinite(g), g, np.eye(4)))
    gi[~np.isfinite(g).all(axis=(1, 2))] = np.nan
    local = np.einsum("tij,tmj->tmi", gi[:, :3, :3], trial.markers[:, shape_idx]) + gi[:, None, :3, 3]
    local = local.reshape(len(local), -1)
    # interpolate in the body frame, where shape changes slowly; a lost body pose is filled the same way
    shape = fill_gaps(local, max_gap)
    valid0 = np.isfinite(pose).all(axis=1) & np.isfinite(shape).all(axis=1)
    w_shape = savgol_window(trial.rate, SHAPE_SMOOTH_S if auto else smooth_s, polyorder)
    sp = noise_std(np.where(valid0[:, None], pose, np.nan), polyorder + 1, np.isfinite(raw_pose), pose[:, 2])
    if auto:
        runs0 = runs(valid0, savgol_window(trial.rate, AUTO_RANGE_S[0], polyorder + 2))
        w_v = auto_windows(pose, runs0, trial.rate, polyorder, sp) if runs0 else np.full(3, w_shape)
    else:
        w_v = np.full(3, w_shape)
    segments = runs(valid0, max(w_v.max(), w_shape))
    dt = 1.0 / trial.rate
    T = trial.n_frames
    v = np.full((T, 3), np.nan)
    r = np.full_like(shape, np.nan)
    rd = np.full_like(shape, np.nan)
    valid = np.zeros(T, bool)
    for s, e in segments:  # segments, not samples
        # the world-frame rates mix into v_x and v_y, so each body axis is rotated from its own window
        rate_w = {
            w: world_to_body(savgol_filter(pose[s:e], w, polyorder, deriv=1, delta=dt, axis=0), pose[s:e, 2])
            for w in set(w_v.tolist())
        }
        v[s:e] = np.column_stack([rate_w[w][:, c] for c, w in enumerate(w_v.tolist())])
        r[s:e] = savgol_filter(shape[s:e], w_shape, polyorder, axis=0)
        rd[s:e] = savgol_filter(shape[s:e], w_shape, polyorder, deriv=1, delta=dt, axis=0)
        valid[s:e] = True
    pose[~valid] = np.nan
    shape_names = [f"{trial.marker_names[i]}.{a}" for i in shape_idx for a in "xyz"]
    noise = None
    if segments:
        # white noise σ through a linear filter h: output std σ‖h‖
        gain = lambda w, k: np.linalg.norm(savgol_coeffs(w, polyorder, deriv=k, delta=dt))  # noqa: E731
        ss = noise_std(np.where(valid[:, None], shape, np.nan), polyorder + 1, np.isfinite(local))
        noise = {
            "v_body": sp * np.array([gain(w, 1) for w in w_v]),
            "shape": ss * gain(w_shape, 0),
            "shape_vel": ss * gain(w_shape, 1),
        }
    windows = {"v_x": int(w_v[0]), "v_y": int(w_v[1]), "omega": int(w_v[2]), "shape": int(w_shape)}
    return Kinematics(trial.times, trial.rate, pose, v, r, rd, valid, segments, shape_names, noise, layout, windows)


class ShapeReducer:
    """PCA of the shape coordinates to their intrinsic dimension (scikit-learn PCA, fitted on training
    frames): the smallest number of components explaining `variance` of the variance, at most
    `max_components`. ṙ maps through the same basis without centring."""

    def __init__(self, variance: float = 0.99, max_components: int | None = 8):
        self.variance = variance
        self.max_components = max_components

    def fit(self, shape: np.ndarray) -> ShapeReducer:
        """shape (N, D) of finite training frames."""
        shape = np.asarray(shape, float)
        if shape.ndim != 2 or not np.isfinite(shape).all():
            raise ModelError(f"shape must be a finite (N, D) array, got {shape.shape}")
        if shape.shape[0] < 2:
            raise ModelError(f"need at least 2 frames to fit a shape basis, got {shape.shape[0]}")
        pca = PCA(n_components=self.variance if self.variance < 1 else None).fit(shape)
        k = pca.n_components_ if self.max_components is None else min(pca.n_components_, self.max_components)
        self.mean_ = pca.mean_
        self.components_ = np.ascontiguousarray(pca.components_[:k])  # same BLAS path after a reload
        self.explained_variance_ratio_ = pca.explained_variance_ratio_[:k]
        self.n_components_ = int(k)
        return self

    def transform(self, shape: np.ndarray) -> np.ndarray:
        """(N, D) shape → (N, k) reduced shape r."""
        return self._check(shape) @ self.components_.T - self.mean_ @ self.components_.T

    def transform_velocity(self, shape_vel: np.ndarray) -> np.ndarray:
        """(N, D) shape velocity → (N, k) ṙ."""
        return self._check(shape_vel) @ self.components_.T

    def _check(self, a: np.ndarray) -> np.ndarray:
        if not hasattr(self, "components_"):
            raise ModelError("ShapeReducer is not fitted")
        if a.shape[-1] != self.components_.shape[1]:
            raise ModelError(f"shape has {a.shape[-1]} coordinates, the basis expects {self.components_.shape[1]}")
        return a

    def get_state(self):
        return (
            {"mean": self.mean_, "components": self.components_, "evr": self.explained_variance_ratio_},
            {"variance": self.variance, "max_components": self.max_components},
        )

    @classmethod
    def from_state(cls, arrays, meta) -> ShapeReducer:
        self = cls(meta["variance"], meta["max_components"])
        self.mean_, self.components_ = arrays["mean"], arrays["components"]
        self.explained_variance_ratio_ = arrays["evr"]
        self.n_components_ = int(self.components_.shape[0])
        return self
