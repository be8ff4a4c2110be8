"""CSV mocap layouts: a generic marker CSV and the Multipod dataset's `.csv.gz`, readers and writers.

Generic CSV: optional leading `# key: value` comment lines (`units`, `rate`, `conditions` as JSON), one
header row, one time column (`time`, `t`, `time_s`, `Time`; or a given rate) and marker columns named
`<name>_x/_y/_z` or `<name> X/Y/Z`. Empty, `NaN` or `null` cells are gaps.

Multipod `.csv.gz` (11 header lines, documented in docs/formats.md): `MULTIPOD_CSV,1`, `trial,..`,
`frequency_hz,..`, `n_frames,..`, `n_markers,..`, `units,mm`, `marker_names,...`, `conditions,<json>`,
`description,..`, `coordinates,x,y,z`, the column row; then comma-separated x,y,z per marker (mm).
Gait parameters also come from folder and file names (`Phase_Difference_110_PI` = 1.10π rad).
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
from ._table import check_names, header_lines, parse_block, read_bytes, strip_trailing_empty, take, triplets

UNITS = {"m": 1.0, "cm": 100.0, "mm": 1000.0}
MULTIPOD_TAG = "MULTIPOD_CSV"
_TIME_NAMES = ("time", "t", "time_s", "time (s)", "timestamp")
_AXIS = re.compile(r"(.+?)(?:_| )([xyzXYZ])\Z")
_MULTIPOD_KEYS = ("trial", "frequency_hz", "n_frames", "n_markers", "units", "marker_names",
                  "conditions", "description", "coordinates")
# name pattern -> (condition key, converter); matched case-insensitively on every path part
_NAME_RULES = [
    (re.compile(r"Phase_Difference_(\d+)_PI", re.I), "phase_offset", lambda s: int(s) / 100 * math.pi),
    (re.compile(r"Freq(?:uency)?_(\d+(?:p\d+)?)_?Hz", re.I), "frequency", lambda s: float(s.replace("p", "."))),
    (re.compile(r"(\d+)_?Seg(?:ment)?s?(?![a-z])", re.I), "n_segments", int),
    (re.compile(r"Trial_?(\d+)", re.I), "trial", int),
]


def _scale(units: str | None, path, line=None) -> float:
    if units is None:
        raise MocapFormatError(path, "units not declared in the file: pass units='m', 'cm' or 'mm'", line=line)
    if units.strip().lower() not in UNITS:
        raise MocapFormatError(path, f"unknown units {units!r} (m, cm or mm)", line=line)
    return UNITS[units.strip().lower()]


def _group_markers(columns: list[str], skip: set[int], path, line) -> tuple[list[str], list[int]]:
    """Marker names and, per name, the column indices of x, y, z in that order."""
    found: dict[str, dict[str, int]] = {}
    for j, col in enumerate(columns):
        if j in skip:
            continue
        m = _AXIS.match(col.strip())
        if m is None:
            raise MocapFormatError(path, f"column {col!r} is neither time nor <marker>_x/_y/_z", line=line)
        axes = found.setdefault(m.group(1), {})
        if m.group(2).lower() in axes:
            raise MocapFormatError(path, f"duplicate column {col!r}", line=line)
        axes[m.group(2).lower()] = j
    missing = [f"{n}_{a}" for n, ax in found.items() for a in "xyz" if a not in ax]
    if missing:
        raise MocapFormatError(path, f"incomplete marker columns, missing {missing}", line=line)
    if not found:
        raise MocapFormatError(path, "no marker columns", line=line)
    return list(found), [found[n][a] for n in found for a in "xyz"]


def read_csv(
    path: str | Path,
    *,
    rate: float | None = None,
    units: str | None = None,
    time_column: str | None = None,
    allow_truncated: bool = False,
) -> Trial:
    """Read a generic marker CSV → `Trial` (metres). Times from the time column, else from `rate` (Hz)."""
    raw = read_bytes(path)
    comments, offset = header_lines(raw, path, lambda _c, text: text.startswith("#"), sep=",")
    meta: dict[str, str] = {}
    for cells in comments:
        key, _, value = ",".join(cells).lstrip("#").partition(":")
        if value:
            meta[key.strip().lower()] = value.strip()
    head, data_at = header_lines(raw, path, lambda _c, _t: True, sep=",", max_lines=1, start=offset)
    if not head:
        raise MocapFormatError(path, "no header row", line=len(comments) + 1)
    hline = len(comments) + 1
    columns = strip_trailing_empty(head[0])
    lower = [c.strip().lower() for c in columns]
    t_idx = None
    if time_column is not None:
        if time_column not in columns:
            raise MocapFormatError(path, f"no time column {time_column!r}", line=hline)
        t_idx = columns.index(time_column)
    else:
        t_idx = next((lower.index(n) for n in _TIME_NAMES if n in lower), None)
    skip = {t_idx} if t_idx is not None else set()
    skip |= {j for j, c in enumerate(lower) if c in ("frame", "frame_number")}
    names, idx = _group_markers(columns, skip, path, hline)
    df = parse_block(raw, data_at, hline + 1, len(columns), path, sep=",", allow_truncated=allow_truncated)
    n = df.height
    scale = _scale(units or meta.get("units"), path, None if units else hline)
    try:
        rate = float(rate if rate is not None else meta["rate"]) if (rate is not None or "rate" in meta) else None
    except ValueError:
        raise MocapFormatError(path, f"rate is not a number: {meta.get('rate')!r}", line=1) from None
    if t_idx is not None:
        t = take(df, [t_idx])[:, 0]
        bad = np.flatnonzero(~np.isfinite(t) | np.r_[False, np.diff(t) <= 0])
        if bad.size:
            raise MocapFormatError(path, "time column must be finite and increase strictly", line=hline + 1 + int(bad[0]))
        times = t - t[0] if n else t
        if rate is None:
            if n < 2:
                raise MocapFormatError(path, "cannot infer a rate from fewer than 2 rows; pass rate=")
            rate = float(1.0 / np.median(np.diff(t)))
    elif rate is None:
        raise MocapFormatError(path, "no time column and no rate: pass rate= (Hz)", line=hline)
    else:
        times = np.arange(n) / rate
    if not (np.isfinite(rate) and rate > 0):
        raise MocapFormatError(path, f"rate must be positive, got {rate}")
    markers = triplets(take(df, idx), scale, zero_is_gap=False)
    try:
        conditions = json.loads(meta["conditions"]) if "conditions" in meta else {}
    except json.JSONDecodeError as exc:
        raise MocapFormatError(path, f"conditions comment is not JSON ({exc.msg})") from exc
    source = {"path": str(path), "format": "csv", "header": {"comments": meta, "columns": columns}}
    return Trial(times, markers, names, rate, conditions=conditions if isinstance(conditions, dict) else {}, source=source)


def write_csv(trial: Trial, path: str | Path, *, units: str = "m") -> Path:
    """Write `trial.markers` as a generic CSV (`time,<name>_x,...`), full float precision, empty = gap."""
    scale = UNITS[units]
    check_names(trial.marker_names, ",", path)
    lines = ["# agbr-rerun marker csv", f"# units: {units}", f"# rate: {trial.rate!r}",
             f"# conditions: {json.dumps(trial.conditions, sort_keys=True)}"]
    cols = {"time": trial.times}
    flat = trial.markers.reshape(trial.n_frames, -1) * scale
    cols |= {f"{n}_{a}": flat[:, 3 * i + k] for i, n in enumerate(trial.marker_names) for k, a in enumerate("xyz")}
    body = pl.DataFrame(cols).fill_nan(None).write_csv(None, null_value="", line_terminator="\n", quote_style="never")
    with atomic_open(path, "wb") as fh:
        fh.write(("\n".join(lines) + "\n" + body).encode("utf-8"))
    return Path(path)


def has_marker_columns(path: str | Path) -> bool:
    """True when the first row that is not a `#` comment (of a plain or gzipped CSV) names at least one
    `<name>_x/_y/_z` or `<name> X/Y/Z` column: the viewer importer claims only such CSV files."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536)
        if head[:2] == b"\x1f\x8b":
            with gzip.open(path, "rb") as gz:
                head = gz.read(65536)
    except (OSError, EOFError) as exc:  # gzip.BadGzipFile is an OSError
        raise MocapFormatError(path, f"cannot read file: {exc}") from exc
    row = next((ln for ln in head.removeprefix(b"\xef\xbb\xbf").split(b"\n") if ln.strip() and not ln.startswith(b"#")), b"")
    return any(_AXIS.match(c.strip()) for c in row.decode("utf-8", "replace").split(","))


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

    rate, n_frames, n_markers = number("frequency_hz", float, 3), number("n_frames", int, 4), number("n_markers", int, 5)
    scale = _scale(meta["units"][0] if meta["units"] else None, path, 6)
    names = [n.strip() for n in strip_trailing_empty(meta["marker_names"])]
    if len(names) != n_markers:
        raise MocapFormatError(path, f"n_markers says {n_markers} but marker_names lists {len(names)}", line=5)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup or any(n == "" for n in names):
        raise MocapFormatError(path, f"duplicate or empty marker names: {dup}", line=7)
    if not (np.isfinite(rate) and rate > 0):
        raise MocapFormatError(path, f"frequency_hz must be positive, got {rate}", line=3)
    try:
        conditions = json.loads(",".join(meta["conditions"]) or "{}")
    except json.JSONDecodeError as exc:
        raise MocapFormatError(path, f"conditions are not JSON ({exc.msg})", line=8) from exc
    if not isinstance(conditions, dict):
        raise MocapFormatError(path, "conditions must be a JSON object", line=8)
    df = parse_block(raw, offset, 12, 3 * n_markers, path, sep=",", allow_truncated=allow_truncated)
    n = df.height
    if n != n_frames and not (allow_truncated and n < n_frames):
        raise MocapFormatError(path, f"n_frames says {n_frames} but the file has {n} data rows", line=4)
    markers = triplets(take(df, range(3 * n_markers)), scale, zero_is_gap=False)
    conditions = {"robot": "multipod", **conditions_from_name(path), **conditions}
    header = {k: ",".join(v) for k, v in meta.items()}
    return Trial(np.arange(n) / rate, markers, names, rate, conditions=conditions,
                 source={"path": str(path), "format": "multipod-csv-gz", "header": header})


def write_multipod_csv_gz(trial: Trial, path: str | Path, *, decimals: int = 3) -> Path:
    """Write the Multipod `.csv.gz` layout (mm, `decimals` places, NaN gaps); gzip with mtime 0, no name."""
    check_names(trial.marker_names, ",", path)
    old = trial.source.get("header", {}) if trial.source.get("format") == "multipod-csv-gz" else {}
    stem = Path(path).name.removesuffix(".gz").removesuffix(".csv")
    lines = [
        f"{MULTIPOD_TAG},1", f"trial,{old.get('trial', stem)}", f"frequency_hz,{trial.rate!r}",
        f"n_frames,{trial.n_frames}", f"n_markers,{len(trial.marker_names)}", "units,mm",
        "marker_names," + ",".join(trial.marker_names),
        "conditions," + json.dumps(trial.conditions, sort_keys=True),
        f"description,{old.get('description', 'agbr-rerun export')}", "coordinates,x,y,z",
        ",".join(f"{n}_{a}" for n in trial.marker_names for a in "xyz"),
    ]
    flat = trial.markers.reshape(trial.n_frames, -1) * 1000.0
    body = pl.DataFrame({f"c{j}": flat[:, j] for j in range(flat.shape[1])}).write_csv(
        None, include_header=False, float_precision=decimals, line_terminator="\n", quote_style="never"
    )
    text = ("\n".join(lines) + "\n" + body).encode("utf-8")
    with atomic_open(path, "wb") as fh, gzip.GzipFile(filename="", mode="wb", fileobj=fh, mtime=0, compresslevel=6) as gz:
        gz.write(text)
    return Path(path)
