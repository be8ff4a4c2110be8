"""OpenSim TRC marker files (`PathFileType 4 (X/Y/Z)`): reader.

Layout (tab-separated): `PathFileType 4 (X/Y/Z) <file name>`; a row of keys and a row of their values
(`DataRate CameraRate NumFrames NumMarkers Units OrigDataRate OrigDataStartFrame OrigNumFrames`);
`Frame# Time <name> _ _ <name> ...` (each name over its three columns); `_ _ X1 Y1 Z1 X2 ...`; an
optional blank line; then one row per frame. Units mm or m (also cm). Gaps are empty cells, `NaN`, or an
exact (0, 0, 0) triplet. Times are frame multiples of 1 / DataRate, checked against the Time column.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import MocapFormatError
from ..trial import Trial
from ._table import (
    check_frame_count,
    check_unique,
    frame_times,
    header_lines,
    marker_triplets,
    parse_block,
    read_bytes,
    stated_units,
    strip_trailing_empty,
    take,
)

_AXIS = re.compile(r"([XYZ])(\d*)\Z")


def sniff(head: bytes) -> bool:
    """Line 1 starts `PathFileType<TAB>`."""
    return head.startswith(b"PathFileType\t")


def looks_like(head: bytes) -> str | None:
    if head.startswith(b"PathFileType") and not head.startswith(b"PathFileType\t"):
        return "an OpenSim TRC file, but not tab-separated"
    return None


def read_trc(path: str | Path, *, units: str | None = None, allow_truncated: bool = False) -> Trial:
    """Read an OpenSim TRC file → `Trial` (metres).

    units: the length units when the file's `Units` value is empty; no default.
    allow_truncated: accept fewer rows than NumFrames and drop a cut-off last row.
    """
    raw = read_bytes(path)
    lines, offset = header_lines(raw, path, lambda _c, _t: True, max_lines=5)
    if len(lines) < 5:
        raise MocapFormatError(path, f"{len(lines)} header lines, a TRC file has 5", line=len(lines) + 1)
    kind = [c.strip() for c in lines[0][1:3]]
    if kind != ["4", "(X/Y/Z)"]:
        raise MocapFormatError(path, f"PathFileType {' '.join(kind)} is not read (only 4 (X/Y/Z))", line=1)
    keys = [c.strip() for c in strip_trailing_empty(lines[1])]
    values = [c.strip() for c in lines[2]] + [""] * len(keys)
    meta = dict(zip(keys, values, strict=False))  # values padded with ""
    for need in ("DataRate", "NumFrames", "NumMarkers"):
        if need not in meta:
            raise MocapFormatError(path, f"no {need} in the header", line=2)
    try:
        rate, n_frames, n_markers = float(meta["DataRate"]), int(meta["NumFrames"]), int(meta["NumMarkers"])
    except ValueError:
        raise MocapFormatError(
            path, f"DataRate, NumFrames or NumMarkers is not a number: {values[:4]}", line=3
        ) from None
    if not (np.isfinite(rate) and rate > 0) or n_markers <= 0 or n_frames < 0:
        raise MocapFormatError(
            path, f"DataRate {meta['DataRate']}, NumMarkers {n_markers}, NumFrames {n_frames}: out of range", line=3
        )
    scale = stated_units(meta.get("Units") or None, units, path, 3)
    name_row, axis_row = lines[3], lines[4]
    if [c.strip() for c in name_row[:2]] != ["Frame#", "Time"]:
        raise MocapFormatError(path, f"expected 'Frame#  Time  <marker> ...', got {name_row[:3]}", line=4)
    names = [c.strip() for c in name_row[2::3]][:n_markers]
    gaps = [c.strip() for j, c in enumerate(name_row[2:]) if j % 3]
    if len(names) != n_markers or any(gaps) or len([c for c in name_row[2:] if c.strip()]) != n_markers:
        found = [c.strip() for c in name_row[2:] if c.strip()]
        raise MocapFormatError(
            path, f"NumMarkers says {n_markers}, the name row has {len(found)} names (one every three columns)", line=4
        )
    check_unique(names, path, "marker", 4)
    labels = [c.strip() for c in axis_row[2 : 2 + 3 * n_markers]]
    for i in range(n_markers):
        got = [_AXIS.match(c) for c in labels[3 * i : 3 * i + 3]]
        if (
            len(got) != 3
            or not all(got)
            or [m.group(1) for m in got] != ["X", "Y", "Z"]
            or len({m.group(2) for m in got}) != 1
        ):
            raise MocapFormatError(
                path,
                f"columns {3 * i + 3}-{3 * i + 5} of marker {names[i]!r} are "
                f"{labels[3 * i : 3 * i + 3]}, expected X{i + 1} Y{i + 1} Z{i + 1}",
                line=5,
            )
    line0 = 6
    while (end := raw.find(b"\n", offset)) >= 0 and not raw[offset:end].strip():  # blank lines before the data
        offset, line0 = end + 1, line0 + 1
    n_cols = 2 + 3 * n_markers
    df = parse_block(raw, offset, line0, n_cols, path, allow_truncated=allow_truncated)
    del raw
    n = df.height
    check_frame_count(path, "NumFrames", n_frames, n, 3, allow_truncated)
    times, _k0 = frame_times(path, n, rate, line0, time=take(df, [1])[:, 0], frame=take(df, [0])[:, 0])
    flat = take(df, range(2, n_cols))
    label = lambda c: f"column {c + 3} ({names[c // 3]!r} {'XYZ'[c % 3]})"  # noqa: E731
    markers = marker_triplets(path, flat, line0, label, scale, zero_is_gap=True)
    return Trial(times, markers, names, rate, source={"path": str(path), "format": "trc", "header": meta})
