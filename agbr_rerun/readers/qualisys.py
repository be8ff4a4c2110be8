"""Qualisys Track Manager TSV exports: 3D markers and 6D rigid bodies, reader and quirk-faithful writer.

Quirks handled (from real exports): optional FILE_VERSION, EVENT lines, TIME_STAMP with two values,
TRAJECTORY_TYPES, with or without the `Frame Time ...` column row, CRLF or LF, a trailing TAB on the
column row (and on 6D data rows), gaps as zero triplets / empty cells / `null`, millimetres,
`FREQUENCY EXT` (times from the Time column), 6D `Rot[0..8]` column-major, residual −1 = body lost.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from ..atomic import atomic_open
from ..errors import MocapFormatError
from ..trial import Trial
from ._table import check_names, header_lines, parse_block, read_bytes, strip_trailing_empty, take, triplets

_KEY = re.compile(r"[A-Z][A-Z0-9_]*\Z")
_LIST_KEYS = {"MARKER_NAMES", "TRAJECTORY_TYPES", "BODY_NAMES"}
_REPEATED_KEYS = {"EVENT"}
SIGNATURE_KEYS = ("FILE_VERSION", "NO_OF_FRAMES", "NO_OF_CAMERAS", "NO_OF_MARKERS", "NO_OF_BODIES")
_BODY_COLS = ["X", "Y", "Z", "Roll", "Pitch", "Yaw", "Residual"] + [f"Rot[{i}]" for i in range(9)]
_DEFAULT_TIME_STAMP = "2026-01-01, 00:00:00.000\t0.00000000"


def _parse_header(raw: bytes, path) -> tuple[dict[str, Any], dict[str, int], list[str] | None, int, int]:
    """→ (header, line of each key, column-row cells or None, byte offset of data, line of first row)."""
    lines, offset = header_lines(raw, path, lambda cells, _t: bool(_KEY.match(cells[0])) or cells[0] == "Frame")
    header: dict[str, Any] = {}
    where: dict[str, int] = {}
    column_row = None
    for i, cells in enumerate(lines):
        key, values = cells[0], strip_trailing_empty(cells[1:])
        if key == "Frame":
            if i != len(lines) - 1:
                raise MocapFormatError(path, "header line after the column row", line=i + 2)
            column_row = strip_trailing_empty(cells)
            break
        if key in _REPEATED_KEYS:
            header.setdefault(key, []).append(values)
        elif key in header:
            raise MocapFormatError(path, f"header key {key} repeated", line=i + 1)
        else:
            header[key] = values if key in _LIST_KEYS else "\t".join(values)
        where.setdefault(key, i + 1)
    if not any(k in header for k in SIGNATURE_KEYS):
        raise MocapFormatError(path, "no Qualisys header (NO_OF_FRAMES, NO_OF_MARKERS, ...)", line=1)
    return header, where, column_row, offset, len(lines) + 1


def _int(header, where, key, path) -> int | None:
    if key not in header:
        return None
    try:
        value = int(header[key].strip())
    except ValueError:
        raise MocapFormatError(path, f"{key} is not an integer: {header[key]!r}", line=where[key]) from None
    if value < 0:
        raise MocapFormatError(path, f"{key} is negative: {value}", line=where[key])
    return value


def _names(header, where, key, count_key, path, first_line) -> list[str]:
    if key not in header:
        raise MocapFormatError(path, f"missing {key} header", line=first_line)
    names = [n.strip() for n in header[key]]
    if not names or any(n == "" for n in names):
        raise MocapFormatError(path, f"empty name in {key}", line=where[key])
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise MocapFormatError(path, f"duplicate names in {key}: {dup}", line=where[key])
    count = _int(header, where, count_key, path)
    if count is not None and count != len(names):
        raise MocapFormatError(
            path, f"{count_key} says {count} but {key} lists {len(names)}", line=where[count_key]
        )
    return names


def _lead_columns(raw, offset, column_row, per_row, header_line, path) -> list[str]:
    """Names of the leading non-data columns (Frame, Time, both or none)."""
    if column_row is not None:
        lead = column_row[: max(len(column_row) - per_row, 0)]
        where = header_line - 1
        if len(column_row) - per_row not in (0, 1, 2) or any(c not in ("Frame", "Time") for c in lead):
            raise MocapFormatError(
                path, f"column row has {len(column_row)} columns for {per_row} data columns", line=where
            )
        return lead
    end = raw.find(b"\n", offset)
    first = raw[offset : len(raw) if end < 0 else end].rstrip(b"\r")
    n = first.count(b"\t") + 1 if first else 0
    # without a column row, the first row's cell count tells whether Frame and Time are there; empty
    # trailing cells may be gaps, so only one trailing TAB is discounted (and only if that makes sense)
    for cells in (n, n - 1) if first.endswith(b"\t") else (n,):
        if cells - per_row in (0, 2):
            return ["Frame", "Time"][: cells - per_row]
    raise MocapFormatError(path, f"row has {n} cells, expected {per_row} or {per_row + 2}", line=header_line)


def _times_rate(header, where, df, lead, n_rows, path, first_line) -> tuple[np.ndarray, float]:
    freq = str(header.get("FREQUENCY", "")).strip()
    try:
        rate = float(freq)
    except ValueError:
        rate = None
    if rate is not None:
        if not (np.isfinite(rate) and rate > 0):
            raise MocapFormatError(path, f"FREQUENCY must be positive, got {freq!r}", line=where["FREQUENCY"])
        return np.arange(n_rows) / rate, rate
    if "Time" not in lead:
        raise MocapFormatError(path, f"FREQUENCY {freq or '(missing)'} needs a Time column", line=where.get("FREQUENCY"))
    t = take(df, [lead.index("Time")])[:, 0]
    bad = np.flatnonzero(~np.isfinite(t) | np.r_[False, np.diff(t) <= 0])
    if bad.size or n_rows < 2:
        raise MocapFormatError(path, f"FREQUENCY {freq}: the Time column must increase strictly over 2+ rows",
                               line=first_line + int(bad[0]) if bad.size else first_line)
    return t - t[0], float(1.0 / np.median(np.diff(t)))


def _check_frames(header, where, n_rows, path, allow_truncated) -> None:
    n = _int(header, where, "NO_OF_FRAMES", path)
    if n is not None and n != n_rows and not (allow_truncated and n_rows < n):
        raise MocapFormatError(
            path, f"NO_OF_FRAMES says {n} but the file has {n_rows} data rows"
            + (" (truncated export?)" if n_rows < n else ""), line=where["NO_OF_FRAMES"],
        )


def read_qualisys(path: str | Path, *, allow_truncated: bool = False, merge_6d: bool = True) -> Trial:
    """Read a Qualisys 3D or 6D TSV export (chosen by DATA_INCLUDED / BODY_NAMES) → `Trial` in metres.

    allow_truncated: accept fewer rows than NO_OF_FRAMES and drop a cut-off last row.
    merge_6d: for a 3D file `X.tsv`, attach the bodies of a sibling `X_6D.tsv` when it exists.
    """
    raw = read_bytes(path)
    header, where, column_row, offset, line0 = _parse_header(raw, path)
    kind = str(header.get("DATA_INCLUDED", "6D" if "BODY_NAMES" in header else "3D")).strip()
    if kind not in ("3D", "6D"):
        raise MocapFormatError(path, f"DATA_INCLUDED {kind!r} is not supported (3D or 6D)", line=where.get("DATA_INCLUDED"))
    key, count_key, per = ("MARKER_NAMES", "NO_OF_MARKERS", 3) if kind == "3D" else ("BODY_NAMES", "NO_OF_BODIES", 16)
    names = _names(header, where, key, count_key, path, max(where.values(), default=0) + 1)
    lead = _lead_columns(raw, offset, column_row, per * len(names), line0, path)
    n_cols = len(lead) + per * len(names)
    df = parse_block(raw, offset, line0, n_cols, path, allow_truncated=allow_truncated)
    del raw  # the text is no longer needed: free it before the numeric copy
    n = df.height
    _check_frames(header, where, n, path, allow_truncated)
    times, rate = _times_rate(header, where, df, lead, n, path, line0)
    data = take(df, range(len(lead), n_cols))
    source = {"path": str(path), "format": f"qualisys-{kind.lower()}", "header": header}
    if kind == "3D":
        markers = triplets(data, 1000.0, zero_is_gap=True)
        bodies = {}
        sibling = Path(path).with_name(Path(path).stem + "_6D.tsv")
        if merge_6d and sibling.is_file():
            six = read_qualisys(sibling, allow_truncated=allow_truncated, merge_6d=False)
            if six.n_frames != n:
                raise MocapFormatError(sibling, f"{six.n_frames} frames but the 3D export {path} has {n}")
            bodies = six.bodies
            source["bodies_from"] = str(sibling)
        return Trial(times, markers, names, rate, bodies=bodies, source=source)
    bodies = {}
    for b, name in enumerate(names):
        d = data[:, 16 * b : 16 * (b + 1)]
        pose = np.zeros((n, 4, 4))
        pose[:, :3, :3] = d[:, 7:16].reshape(n, 3, 3).transpose(0, 2, 1)  # Rot[] is column-major
        pose[:, :3, 3] = d[:, 0:3] / 1000.0
        pose[:, 3, 3] = 1.0
        lost = (d[:, 6] == -1.0) | np.any(np.isnan(d[:, [0, 1, 2, 7, 8, 9, 10, 11, 12, 13, 14, 15]]), axis=1)
        pose[lost] = np.nan
        bodies[name] = pose
    return Trial(times, np.empty((n, 0, 3)), [], rate, bodies=bodies, source=source)


def _header_text(trial: Trial, kind: str, names: list[str], frequency, file_version: bool) -> list[str]:
    old = trial.source.get("header", {}) if str(trial.source.get("format", "")).startswith("qualisys") else {}
    rate = trial.rate
    freq = frequency if frequency is not None else (str(int(rate)) if rate == int(rate) else repr(rate))
    lines = [f"FILE_VERSION\t{old.get('FILE_VERSION', '2')}"] if file_version else []
    lines += [
        f"NO_OF_FRAMES\t{trial.n_frames}",
        f"NO_OF_CAMERAS\t{old.get('NO_OF_CAMERAS', '8')}",
        f"NO_OF_MARKERS\t{len(names)}" if kind == "3D" else f"NO_OF_BODIES\t{len(names)}",
        f"FREQUENCY\t{freq}",
        "NO_OF_ANALOG\t0",
        "ANALOG_FREQUENCY\t0",
        f"DESCRIPTION\t{old.get('DESCRIPTION', '--')}",
        f"TIME_STAMP\t{old.get('TIME_STAMP', _DEFAULT_TIME_STAMP)}",
        f"DATA_INCLUDED\t{kind}",
    ]
    lines += ["EVENT\t" + "\t".join(e) for e in old.get("EVENT", [])]
    if kind == "3D":
        types = old.get("TRAJECTORY_TYPES", [])
        types = types if len(types) == len(names) else ["Measured"] * len(names)
        lines += ["MARKER_NAMES\t" + "\t".join(names), "TRAJECTORY_TYPES\t" + "\t".join(types)]
    else:
        lines += ["BODY_NAMES\t" + "\t".join(names)]
    return lines


def _fmt(values: np.ndarray, decimals: int) -> np.ndarray:
    out = np.char.mod(f"%.{decimals}f", values)
    out[np.isnan(values)] = "NaN"
    return out


def _time_column(times: np.ndarray) -> pl.Series:
    return pl.Series("Time", _fmt(times, 5))


def write_qualisys_3d(
    trial: Trial,
    path: str | Path,
    *,
    gap: str = "zero",
    column_row: bool = True,
    file_version: bool = True,
    frequency: str | None = None,
    newline: str = "\r\n",
) -> Path:
    """Write `trial.markers` as a Qualisys 3D TSV (mm, 3 decimals), byte-deterministic.

    gap: how a missing marker is written, "zero" (0.000 triplet, the common export), "empty" or "null".
    column_row: write the `Frame Time <name> X ...` row (older exports have none); it ends with a TAB.
    frequency: override the FREQUENCY value (e.g. "EXT"). newline: "\\r\\n" as QTM, or "\\n".
    """
    if gap not in ("zero", "empty", "null"):
        raise ValueError(f"gap must be 'zero', 'empty' or 'null', not {gap!r}")
    names = trial.marker_names
    check_names(names, "\t", path)
    lines = _header_text(trial, "3D", names, frequency, file_version)
    if column_row:
        cols = ["Frame", "Time"] + [f"{n} {a}" for n in names for a in "XYZ"]
        lines.append("\t".join(cols) + "\t")
    mm = trial.markers.reshape(trial.n_frames, -1) * 1000.0
    missing = np.repeat(np.any(np.isnan(trial.markers), axis=2), 3, axis=1)
    mm = np.where(missing, 0.0 if gap == "zero" else np.nan, mm)
    frame = pl.DataFrame({f"c{j}": mm[:, j] for j in range(mm.shape[1])}).fill_nan(None)
    frame = frame.insert_column(0, _time_column(trial.times)).insert_column(
        0, pl.Series("Frame", np.arange(1, trial.n_frames + 1))
    )
    body = frame.write_csv(
        None, include_header=False, separator="\t", line_terminator=newline, float_precision=3,
        null_value="null" if gap == "null" else "", quote_style="never",
    )
    with atomic_open(path, "wb") as fh:
        fh.write((newline.join(lines) + newline + body).encode("utf-8"))
    return Path(path)


def write_qualisys_6d(
    trial: Trial, path: str | Path, *, column_row: bool = True, lost: str = "nan", newline: str = "\r\n"
) -> Path:
    """Write `trial.bodies` as a Qualisys 6D TSV: per body X Y Z (mm), Roll Pitch Yaw (deg), Residual,
    Rot[0..8] (column-major). A lost frame (NaN pose) gets Residual −1 and NaN (`lost="nan"`) or zero values.
    """
    names = list(trial.bodies)
    check_names(names, "\t", path, "6D bodie")
    lines = _header_text(trial, "6D", names, None, True)
    if column_row:
        cols = ["Frame", "Time"] + [name if c == "X" else c for name in names for c in _BODY_COLS]
        lines.append("\t".join(cols) + "\t")
    n = trial.n_frames
    columns = [np.char.mod("%d", np.arange(1, n + 1)), _fmt(trial.times, 5)]
    for name in names:
        pose = trial.bodies[name]
        ok = np.all(np.isfinite(pose[:, :3, :]), axis=(1, 2))
        rot = _fmt(pose[:, :3, :3].transpose(0, 2, 1).reshape(n, 9), 6)  # Rot[] is column-major
        # angles from the matrix as written, so a re-export of a read-back trial is byte-identical
        euler = np.full((n, 3), np.nan)
        if ok.any():
            from scipy.spatial.transform import Rotation  # lazy: ~0.2 s of every conversion worker's start-up

            written = rot[ok].astype(np.float64).reshape(-1, 3, 3).transpose(0, 2, 1)
            euler[ok] = Rotation.from_matrix(written).as_euler("XYZ", degrees=True)
        pos = pose[:, :3, 3] * 1000.0
        if lost == "zero":
            pos, euler = (np.where(ok[:, None], a, 0.0) for a in (pos, euler))
            rot = np.where(ok[:, None], rot, "0.000000")
        residual = np.where(ok, 0.0, -1.0)[:, None]
        columns += list(_fmt(pos, 3).T) + list(_fmt(euler, 3).T) + list(_fmt(residual, 3).T) + list(rot.T)
    columns.append(np.full(n, "", dtype=object))
    frame = pl.DataFrame({f"c{j}": c for j, c in enumerate(columns)}, schema={f"c{j}": pl.String for j in range(len(columns))})
    body = frame.write_csv(None, include_header=False, separator="\t", line_terminator=newline, quote_style="never")
    with atomic_open(path, "wb") as fh:
        fh.write((newline.join(lines) + newline + body).encode("utf-8"))
    return Path(path)
