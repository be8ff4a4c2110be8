"""A stick figure of a robot from its marker roles only: the body markers (`config.is_body_marker`) joined
as a closed polygon, and every other marker joined to its nearest marker nearer the body centre (body →
segment → foot). No robot-specific names are used."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..config import is_body_marker


def _by_marker(markers: np.ndarray) -> np.ndarray:
    """(3, M, T) contiguous copy of `markers` (T, M, 3): reductions over markers then run along contiguous
    frames (over the short marker or coordinate axis of (T, M, 3) they are ~100x slower)."""
    return np.ascontiguousarray(np.asarray(markers, float).transpose(2, 1, 0))


def _nanmedian_rows(a: np.ndarray) -> np.ndarray:
    """Median of each row of `a` (N, F) ignoring NaN (each row has a finite value): the values of
    `np.nanmedian(a, axis=1)`. `np.median` when there is no NaN at all; otherwise one sort (NaN last) and
    the middle one or two of each row's n values (`np.nanmedian` goes through masked arrays, ~5x slower)."""
    nan = np.isnan(a)
    if not nan.any():
        return np.median(a, axis=1)
    s = np.sort(a, axis=1)
    n = a.shape[1] - np.count_nonzero(nan, axis=1)
    r = np.arange(len(a))
    lo, hi = s[r, (n - 1) // 2], s[r, n // 2]
    return np.where(n % 2 == 1, lo, (lo + hi) / 2)  # the mean of the two middle values, as np.median


def _median_distances(markers: np.ndarray, max_frames: int = 120) -> np.ndarray:
    """(M, M) median over frames of the distance between markers (NaN where never both seen)."""
    T = len(markers)
    sub = _by_marker(markers[:: max(1, T // max_frames)])  # (3, M, F)
    dx, dy, dz = (c[:, None, :] - c[None, :, :] for c in sub)  # (M, M, F) each
    d = np.sqrt(dx * dx + dy * dy + dz * dz)
    M = d.shape[0]
    out = np.full((M, M), np.nan)
    seen = np.isfinite(d).any(axis=2)
    if seen.any():
        out[seen] = _nanmedian_rows(d[seen])  # every row has a finite value: no warning
    return out


def skeleton_edges(markers: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """(E, 2) marker index pairs of the stick figure of `markers` (T, M, 3) named `names`.

    The body polygon visits the body markers in the order of their angle around their centroid (in the
    horizontal plane, median positions). Every other marker hangs on its nearest marker (median distance
    over time) among the body markers and the markers closer to the body centre than itself, so a chain
    grows outwards (body → segment → foot) and a foot never hangs on a foot further out. With no body
    marker, all markers count as body for the centre. Markers never seen are left out."""
    M = len(names)
    if M < 2:
        return np.zeros((0, 2), np.int64)
    med = _median_distances(markers)
    np.fill_diagonal(med, np.nan)
    mt = _by_marker(markers)  # (3, M, T)
    fin = np.isfinite(mt)
    seen = (fin[0] & fin[1] & fin[2]).any(axis=1)
    is_body = np.array([is_body_marker(n) for n in names]) & seen
    body = np.flatnonzero(is_body)
    edges: list[tuple[int, int]] = []
    if len(body) >= 2:
        xy = np.stack(
            [_nanmedian_rows(mt[0, body]), _nanmedian_rows(mt[1, body])], axis=1
        )  # (B, 2); each body marker is seen at least once
        order = np.argsort(np.arctan2(*(xy - xy.mean(axis=0)).T[::-1]))
        ring = [int(body[i]) for i in order]
        edges += list(zip(ring, ring[1:] + ring[:1])) if len(ring) > 2 else [(ring[0], ring[1])]
    # distance of every marker from the body centre, per frame, then its median
    with np.errstate(invalid="ignore"):
        centre = np.nanmean(mt[:, body if len(body) else np.flatnonzero(seen)], axis=1)  # (3, T)
    dev = mt - centre[:, None, :]  # NaN where the centre is unknown: left out of the medians
    r = np.sqrt(dev[0] ** 2 + dev[1] ** 2 + dev[2] ** 2)  # (M, T)
    has_r = seen & np.isfinite(r).any(axis=1)
    radial = np.full(M, np.inf)
    if has_r.any():
        radial[has_r] = _nanmedian_rows(r[has_r])
    # parent of marker i: the nearest seen marker j ≠ i that is body or nearer the centre (first on ties)
    cand = seen[None, :] & (is_body[None, :] | (radial[None, :] < radial[:, None])) & np.isfinite(med)
    dist = np.where(cand, med, np.inf)
    parent = dist.argmin(axis=1)
    for i in np.argsort(radial, kind="stable"):
        if not is_body[i] and seen[i] and cand[i].any():
            edges.append((int(parent[i]), int(i)))
    return np.array(edges, np.int64).reshape(-1, 2)


def body_extent(markers: np.ndarray) -> float:
    """Typical size (m) of the marker cloud: the median over frames of its largest horizontal span (0.1
    without two markers in any frame, e.g. a 6D export's bodies alone)."""
    if markers.shape[1] < 2:
        return 0.1
    mt = _by_marker(markers[..., :2])  # (2, M, T)
    ok = np.isfinite(mt[0]) & np.isfinite(mt[1])
    x, y = np.where(ok, mt[0], np.nan), np.where(ok, mt[1], np.nan)
    span = np.maximum(
        np.fmax.reduce(x, axis=0) - np.fmin.reduce(x, axis=0), np.fmax.reduce(y, axis=0) - np.fmin.reduce(y, axis=0)
    )
    s = span[np.count_nonzero(ok, axis=0) >= 2]
    return float(np.median(s)) if s.size else 0.1
