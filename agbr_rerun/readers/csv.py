"""Generic marker tables, comma- or tab-separated: reader, exact writer, and the sniffing rule.

Layout: optional leading `# key: value` comment lines (`units`, `rate`, `conditions` as JSON), one
header row, an optional time column (`time`, `t`, `time_s`, `time (s)`, `Time`, `timestamp`; seconds),
an optional frame column (ignored), and marker columns named `<name>_x/_y/_z`, `<name> X/Y/Z` or
`<name>X/Y/Z` (the public running data: `R.ASISX`). Empty, `NaN` or `null` cells are gaps, and so is an
exact (0, 0, 0) triplet, except in files this package wrote (which write gaps as empty cells).

Units: a table rarely says them, and a wrong guess scales every value by 1000, so there is no default:
the file's `# units:` line or the caller's `units=` ("m", "cm", "mm"); neither is an error that quotes
the largest coordinate, to help choose.
"""

from __future__ import annotations

import gzip
import json
import re
from pathlib import Path

import numpy as np
import polars as pl

from ..atomic import atomic_open
from ..errors import MocapFormatError
from ..trial import Trial
from ._table import (
    MAX_COORDINATE_M,
    UNITS,
    check_increasing,
    check_names,
    check_values,
    header_lines,
    parse_block,
    read_bytes,
    stated_units,
    strip_trailing_empty,
    take,
    triplets,
    unit_name,
)

WRITER_TAG = "# agbr-rerun marker csv"
_TIME_NAMES = ("time", "t", "time_s", "time (s)", "time (seconds)", "timestamp")
_FRAME_NAMES = ("frame", "frame_number", "frame#")
_AXIS = re.compile(r"(.+?)(?:_| )([xyzXYZ])\Z")  # hip_x, hip X
_AXIS_BARE = re.compile(r"(.+?)([XYZ])\Z")  # R.ASISX (upper-case axis letter right after the name)
_RATE_TOLERANCE = 0.01  # a stated rate may differ from the time column's mean rate by 1 %


def _first_row(head: bytes) -> bytes:
    return next((ln for ln in head.split(b"\n") if ln.strip() and not ln.startswith(b"#")), b"")


def _split(row: str) -> tuple[list[str], str]:
    sep = "\t" if "\t" in row else ","
    return strip_trailing_empty(row.split(sep)), sep


def _axis(col: str) -> tuple[str, str] | None:
    m = _AXIS.match(col) or _AXIS_BARE.match(col)
    return (m.group(1), m.group(2).lower()) if m else None


def sniff(head: bytes) -> bool:
    """A comma- or tab-separated header row with a time column or marker axis columns."""
    row = _first_row(head).rstrip(b"\r").decode("utf-8", "replace")
    cells, _sep = _split(row)
    if len(cells) < 2:
        return False
    cells = [c.strip() for c in cells]
    if any(c.lower() in _TIME_NAMES for c in cells) or any(_AXIS.match(c) for c in cells):
        return True
    found: dict[str, set[str]] = {}
    for c in cells:
        if (m := _AXIS_BARE.match(c)) is not None:
            found.setdefault(m.group(1), set()).add(m.group(2))
    return any(len(axes) == 3 for axes in found.values())


def has_marker_columns(path: str | Path) -> bool:
    """True when the first row that is not a `#` comment (of a plain or gzipped table) names at least one
    complete marker: the viewer importer claims only such tables."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536)
        if head[:2] == b"\x1f\x8b":
            with gzip.open(path, "rb") as gz:
                head = gz.read(65536)
    except (OSError, EOFError) as exc:  # gzip.BadGzipFile is an OSError
        raise MocapFormatError(path, f"cannot read file: {exc}") from exc
    cells, _sep = _split(_first_row(head.removeprefix(b"\xef\xbb\xbf")).rstrip(b"\r").decode("utf-8", "replace"))
    found: dict[str, set[str]] = {}
    for c in cells:
        if (axis := _axis(c.strip())) is not None:
            found.setdefault(axis[0], set()).add(axis[1])
    return any(len(axes) == 3 for axes in found.values())


def _group_markers(columns: list[str], skip: set[int], path, line) -> tuple[list[str], list[int]]:
    """Marker names and, per name, the column indices of x, y, z in that order."""
    found: dict[str, dict[str, int]] = {}
    for j, col in enumerate(columns):
        if j in skip:
            continue
        axis = _axis(col.strip())
        if axis is None:
            raise MocapFormatError(path, f"column {col!r} is neither time nor <marker>_x/_y/_z", line=line)
        axes = found.setdefault(axis[0], {})
        if axis[1] in axes:
            raise MocapFormatError(path, f"duplicate column {col!r}", line=line)
        axes[axis[1]] = j
    missing = [f"{n}_{a}" for n, ax in found.items() for a in "xyz" if a not in ax]
    if missing:
        raise MocapFormatError(path, f"incomplete marker columns, missing {missing}", line=line)
    if not found:
        raise MocapFormatError(path, "no marker columns", line=line)
    return list(found), [found[n][a] for n in found for a in "xyz"]


def _units_hint(flat: np.ndarray) -> str:
    finite = np.abs(flat[np.isfinite(flat)])
    if not finite.size:
        return ""
    top = float(finite.max())
    likely = " (mm is likely)" if top > 100 else " (m is likely)" if top < 20 else ""
    return f"; the largest |coordinate| is {top:.6g}{likely}"


def read_csv(
    path: str | Path,
    *,
    rate: float | None = None,
    units: str | None = None,
    time_column: str | None = None,
    zero_is_gap: bool | None = None,
    allow_truncated: bool = False,
) -> Trial:
    """Read a generic marker table (CSV or tab-separated) → `Trial` (metres).

    rate: frames per second, when the file has no `# rate:` line; without either, the time column's mean
        rate (n − 1) / (t_last − t_first), which is exact for a Time column rounded to a few decimals
        (the median step is not). A stated rate that differs from the time column's by more than 1 % is
        an error.
    units: "m", "cm" or "mm", when the file has no `# units:` line (no default; see the module doc).
    time_column: the time column's name when it is not one of the usual names.
    zero_is_gap: an exact (0, 0, 0) triplet is a gap (default: yes, except in files `write_csv` wrote).
    Times are the time column's values (seconds, as written), else `arange(T) / rate`.
    """
    raw = read_bytes(path)
    comments, offset = header_lines(raw, path, lambda _c, text: text.startswith("#"), sep=",")
    meta: dict[str, str] = {}
    meta_line: dict[str, int] = {}  # the line of each comment field, for errors
    for i, cells in enumerate(comments, start=1):
        key, _, value = ",".join(cells).lstrip("#").partition(":")
        if value:
            key = key.strip().lower()
            meta[key], meta_line[key] = value.strip(), i
    hline = len(comments) + 1
    head, data_at = header_lines(
        raw, path, lambda _c, _t: True, sep="\u0000", max_lines=1, start=offset, first_line=hline
    )
    if not head:
        raise MocapFormatError(path, "no header row", line=hline)
    columns, sep = _split(head[0][0])
    lower = [c.strip().lower() for c in columns]
    if time_column is not None:
        if time_column not in columns:
            raise MocapFormatError(path, f"no time column {time_column!r}", line=hline)
        t_idx = columns.index(time_column)
    else:
        t_idx = next((lower.index(n) for n in _TIME_NAMES if n in lower), None)
    skip = {t_idx} if t_idx is not None else set()
    skip |= {j for j, c in enumerate(lower) if c in _FRAME_NAMES}
    names, idx = _group_markers(columns, skip, path, hline)
    df = parse_block(raw, data_at, hline + 1, len(columns), path, sep=sep, allow_truncated=allow_truncated)
    n = df.height
    flat = take(df, idx)
    try:
        scale = stated_units(meta.get("units"), units, path, meta_line.get("units", None if units else hline))
    except MocapFormatError as exc:
        if "not declared" not in exc.problem:
            raise
        raise MocapFormatError(path, exc.problem + _units_hint(flat), line=exc.line) from None
    check_values(
        path,
        flat,
        hline + 1,
        lambda c: f"column {idx[c] + 1} ({names[c // 3]!r} {'xyz'[c % 3]})",
        limit=MAX_COORDINATE_M * scale,
        what="coordinate",
        unit=unit_name(scale),
    )
    try:
        given = float(rate if rate is not None else meta["rate"]) if (rate is not None or "rate" in meta) else None
    except ValueError:
        raise MocapFormatError(
            path, f"rate is not a number: {meta.get('rate')!r}", line=meta_line.get("rate")
        ) from None
    if given is not None and not (np.isfinite(given) and given > 0):
        line = meta_line.get("rate") if rate is None else None  # the comment's, not an argument's
        raise MocapFormatError(path, f"rate must be positive, got {given}", line=line)
    if t_idx is not None:
        times = take(df, [t_idx])[:, 0]
        check_increasing(path, times, hline + 1)
        mean_rate = float((n - 1) / (times[-1] - times[0])) if n >= 2 else None
        if given is None and mean_rate is None:
            raise MocapFormatError(path, "cannot infer a rate from fewer than 2 rows; pass rate=")
        if given is not None and mean_rate is not None and abs(mean_rate / given - 1) > _RATE_TOLERANCE:
            raise MocapFormatError(
                path,
                f"rate {given:g} Hz, but the time column advances at {mean_rate:.6g} Hz "
                "on average (leave out rate= to use the time column's)",
                line=hline,
            )
        rate = given if given is not None else mean_rate
    elif given is None:
        raise MocapFormatError(path, "no time column and no rate: pass rate= (Hz)", line=hline)
    else:
        rate, times = given, np.arange(n) / given
    if zero_is_gap is None:
        tag = WRITER_TAG.encode()
        zero_is_gap = raw[: len(tag)] != tag
    markers = triplets(flat, scale, zero_is_gap=zero_is_gap)
    try:
        conditions = json.loads(meta["conditions"]) if "conditions" in meta else {}
    except json.JSONDecodeError as exc:
        raise MocapFormatError(
            path, f"conditions comment is not JSON ({exc.msg})", line=meta_line["conditions"]
        ) from exc
    if not isinstance(conditions, dict):
        raise MocapFormatError(path, "conditions comment must be a JSON object", line=meta_line["conditions"])
    empty = [m for i, m in enumerate(names) if n and np.isnan(markers[:, i, 0]).all()]
    source = {
        "path": str(path),
        "format": "csv",
        "header": {"comments": meta, "columns": columns},
        "empty_markers": empty,
    }
    return Trial(times, markers, names, rate, conditions=conditions, source=source)


def write_csv(trial: Trial, path: str | Path, *, units: str = "m") -> Path:
    """Write `trial.markers` as a generic CSV (`time,<name>_x,...`), full float precision, empty = gap."""
    scale = UNITS[units]
    check_names(trial.marker_names, ",", path)
    lines = [
        WRITER_TAG,
        f"# units: {units}",
        f"# rate: {trial.rate!r}",
        f"# conditions: {json.dumps(trial.conditions, sort_keys=True)}",
    ]
    cols = {"time": trial.times}
    flat = trial.markers.reshape(trial.n_frames, -1) * scale
    cols |= {f"{n}_{a}": flat[:, 3 * i + k] for i, n in enumerate(trial.marker_names) for k, a in enumerate("xyz")}
    body = pl.DataFrame(cols).fill_nan(None).write_csv(None, null_value="", line_terminator="\n", quote_style="never")
    with atomic_open(path, "wb") as fh:
        fh.write(("\n".join(lines) + "\n" + body).encode("utf-8"))
    return Path(path)
