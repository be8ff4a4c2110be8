"""A stick figure of a robot from its marker roles only: the body markers (`config.is_body_marker`) joined
as a closed polygon, and every other marker joined to its nearest marker nearer the body centre (body →
segment → foot). No robot-specific names are used."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..config import is_body_marker


def _median_distances(markers: np.ndarray, max_frames: int = 120) -> np.ndarray:
    """(M, M) median over frames of the distance between markers (NaN where never both seen)."""
    T = len(markers)
    sub = markers[:: max(1, T // max_frames)]
    d = np.linalg.norm(sub[:, :, None, :] - sub[:, None, :, :], axis=-1)
    seen = np.isfinite(d).any(axis=0)
    out = np.full(d.shape[1:], np.nan)
    if seen.any():
        out[seen] = np.nanmedian(d[:, seen], axis=0)  # every column has a finite value: no warning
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
    seen = np.isfinite(markers).all(axis=2).any(axis=0)
    body = [i for i, n in enumerate(names) if is_body_marker(n) and seen[i]]
    edges: list[tuple[int, int]] = []
    if len(body) >= 2:
        xy = np.nanmedian(markers[:, body, :2], axis=0)  # each body marker is seen at least once
        order = np.argsort(np.arctan2(*(xy - xy.mean(axis=0)).T[::-1]))
        ring = [body[i] for i in order]
        edges += list(zip(ring, ring[1:] + ring[:1])) if len(ring) > 2 else [(ring[0], ring[1])]
    # distance of every marker from the body centre, per frame, then its median
    centre = np.nanmean(markers[:, body or np.flatnonzero(seen)], axis=1, keepdims=True)
    ok = np.isfinite(centre).all(axis=2)[:, 0]
    r = np.linalg.norm(markers[ok] - centre[ok], axis=2)
    radial = np.array([np.nanmedian(r[:, i]) if seen[i] and np.isfinite(r[:, i]).any() else np.inf for i in range(M)])
    body_set = set(body)
    for i in np.argsort(radial, kind="stable"):
        if i in body_set or not seen[i]:
            continue
        parents = [j for j in range(M) if j != i and seen[j] and (j in body_set or radial[j] < radial[i])]
        cand = [j for j in parents if np.isfinite(med[i, j])]
        if cand:
            edges.append((min(cand, key=lambda j: med[i, j]), int(i)))
    return np.array(edges, np.int64).reshape(-1, 2)


def body_extent(markers: np.ndarray) -> float:
    """Typical size (m) of the marker cloud: the median over frames of its largest horizontal span."""
    xy = markers[..., :2]
    ok = np.isfinite(xy).all(axis=2)
    lo = np.where(ok[..., None], xy, np.inf).min(axis=1)
    hi = np.where(ok[..., None], xy, -np.inf).max(axis=1)
    s = (hi - lo).max(axis=1)[ok.sum(axis=1) >= 2]
    return float(np.median(s)) if s.size else 0.1
