"""The Multipod dataset's `.csv.gz` layout: reader and byte-deterministic writer.

11 header lines (documented in docs/formats.md): `MULTIPOD_CSV,1`, `trial,..`, `frequency_hz,..`,
`n_frames,..`, `n_markers,..`, `units,mm`, `marker_names,...`, `conditions,<json>`, `description,..`,
`coordinates,x,y,z`, the column row; then comma-separated x,y,z per marker (mm). Gait parameters also
come from folder and file names (`Phase_Difference_110_PI` = 1.10π rad).
"""

from __future__ import annotations

import gzip
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from ..atomic import atomic_open
from ..errors import MocapFormatError
from ..trial import Trial
from ._table import (
    check_frame_count,
    check_names,
    header_lines,
    marker_triplets,
    parse_block,
    read_bytes,
    strip_trailing_empty,
    take,
    unit_scale,
)

MULTIPOD_TAG = "MULTIPOD_CSV"
_MULTIPOD_KEYS = (
    "trial",
    "frequency_hz",
    "n_frames",
    "n_markers",
    "units",
    "marker_names",
    "conditions",
    "description",
    "coordinates",
)
# name pattern -> (condition key, converter); matched case-insensitively on every path part
_NAME_RULES = [
    (re.compile(r"Phase_Difference_(\d+)_PI", re.IGNORECASE), "phase_offset", lambda s: int(s) / 100 * math.pi),
    (
        re.compile(r"Freq(?:uency)?_(\d+(?:p\d+)?)_?Hz", re.IGNORECASE),
        "frequency",
        lambda s: float(s.replace("p", ".")),
    ),
    (re.compile(r"(\d+)_?Seg(?:ment)?s?(?![a-z])", re.IGNORECASE), "n_segments", int),
    (re.compile(r"Trial_?(\d+)", re.IGNORECASE), "trial", int),
]


def sniff(head: bytes) -> bool:
    """The (gunzipped) text starts with the `MULTIPOD_CSV,` tag."""
    return head.startswith(MULTIPOD_TAG.encode() + b",")


def conditions_from_name(path: str | Path) -> dict[str, Any]:
    """Gait parameters encoded in folder and file names (Multipod dataset convention)."""
    out: dict[str, Any] = {}
    for part in Path(path).parts:
        for rule, key, conv in _NAME_RULES:
            m = rule.search(part)
            if m:
                out[key] = conv(m.group(1))
    return out


def read_multipod_csv_gz(path: str | Path, *, allow_truncated: bool = False) -> Trial:
    """Read a Multipod-layout `.csv.gz` (11 header lines, x,y,z per marker in mm) → `Trial` (metres)."""
    raw = read_bytes(path)
    lines, offset = header_lines(raw, path, lambda _c, _t: True, sep=",", max_lines=11)
    if not lines or lines[0][0].strip() != MULTIPOD_TAG:
        raise MocapFormatError(path, f"first line is not {MULTIPOD_TAG},<version>", line=1)
    if len(lines) < 11:
        raise MocapFormatError(path, f"{len(lines)} header lines, the Multipod layout has 11", line=len(lines) + 1)
    meta = {}
    for i, key in enumerate(_MULTIPOD_KEYS, start=2):
        if lines[i - 1][0].strip() != key:
            raise MocapFormatError(path, f"expected header key {key!r}, got {lines[i - 1][0]!r}", line=i)
        meta[key] = lines[i - 1][1:]

    def number(key, conv, line):
        try:
            return conv(meta[key][0])
        except (ValueError, IndexError):
            raise MocapFormatError(path, f"{key} is not a number: {meta[key]}", line=line) from None

    rate, n_frames, n_markers = (
        number("frequency_hz", float, 3),
        number("n_frames", int, 4),
        number("n_markers", int, 5),
    )
    if not meta["units"] or not meta["units"][0].strip():
        raise MocapFormatError(path, "units not declared (m, cm or mm)", line=6)
    scale = unit_scale(meta["units"][0], path, 6)
    names = [n.strip() for n in strip_trailing_empty(meta["marker_names"])]
    if len(names) != n_markers:
        raise MocapFormatError(path, f"n_markers says {n_markers} but marker_names lists {len(names)}", line=5)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup or any(n == "" for n in names):
        raise MocapFormatError(path, f"duplicate or empty marker names: {dup}", line=7)
    if not (np.isfinite(rate) and rate > 0):
        raise MocapFormatError(path, f"frequency_hz must be positive, got {rate}", line=3)
    axes = [c.strip() for c in strip_trailing_empty(meta["coordinates"])]
    if axes != ["x", "y", "z"]:
        raise MocapFormatError(path, f"coordinates must be x,y,z (the column order), got {','.join(axes)}", line=10)
    columns = [c.strip() for c in strip_trailing_empty(lines[10])]
    expected = [f"{n}_{a}" for n in names for a in "xyz"]
    if columns != expected:
        at = next((i for i, (c, e) in enumerate(zip(columns, expected)) if c != e), min(len(columns), len(expected)))
        got = repr(columns[at]) if at < len(columns) else "nothing"
        want = repr(expected[at]) if at < len(expected) else "no more columns"
        raise MocapFormatError(path, f"column {at + 1} of the column row is {got}, expected {want}", line=11)
    try:
        conditions = json.loads(",".join(meta["conditions"]) or "{}")
    except json.JSONDecodeError as exc:
        raise MocapFormatError(path, f"conditions are not JSON ({exc.msg})", line=8) from exc
    if not isinstance(conditions, dict):
        raise MocapFormatError(path, "conditions must be a JSON object", line=8)
    df = parse_block(raw, offset, 12, 3 * n_markers, path, sep=",", allow_truncated=allow_truncated)
    n = df.height
    check_frame_count(path, "n_frames", n_frames, n, 4, allow_truncated)
    data = take(df, range(3 * n_markers))
    markers = marker_triplets(
        path, data, 12, lambda c: f"column {c + 1} ({names[c // 3]!r} {'xyz'[c % 3]})", scale, zero_is_gap=False
    )
    conditions = {"robot": "multipod", **conditions_from_name(path), **conditions}
    header = {k: ",".join(v) for k, v in meta.items()}
    return Trial(
        np.arange(n) / rate,
        markers,
        names,
        rate,
        conditions=conditions,
        source={"path": str(path), "format": "multipod-csv-gz", "header": header},
    )


def write_multipod_csv_gz(trial: Trial, path: str | Path, *, decimals: int = 3) -> Path:
    """Write the Multipod `.csv.gz` layout (mm, `decimals` places, NaN gaps); gzip with mtime 0, no name."""
    check_names(trial.marker_names, ",", path)
    old = trial.source.get("header", {}) if trial.source.get("format") == "multipod-csv-gz" else {}
    stem = Path(path).name.removesuffix(".gz").removesuffix(".csv")
    lines = [
        f"{MULTIPOD_TAG},1",
        f"trial,{old.get('trial', stem)}",
        f"frequency_hz,{trial.rate!r}",
        f"n_frames,{trial.n_frames}",
        f"n_markers,{len(trial.marker_names)}",
        "units,mm",
        "marker_names," + ",".join(trial.marker_names),
        "conditions," + json.dumps(trial.conditions, sort_keys=True),
        f"description,{old.get('description', 'agbr-rerun export')}",
        "coordinates,x,y,z",
        ",".join(f"{n}_{a}" for n in trial.marker_names for a in "xyz"),
    ]
    flat = trial.markers.reshape(trial.n_frames, -1) * 1000.0
    body = pl.DataFrame({f"c{j}": flat[:, j] for j in range(flat.shape[1])}).write_csv(
        None, include_header=False, float_precision=decimals, line_terminator="\n", quote_style="never"
    )
    text = ("\n".join(lines) + "\n" + body).encode("utf-8")
    with (
        atomic_open(path, "wb") as fh,
        gzip.GzipFile(filename="", mode="wb", fileobj=fh, mtime=0, compresslevel=6) as gz,
    ):
        gz.write(text)
    return Path(path)
