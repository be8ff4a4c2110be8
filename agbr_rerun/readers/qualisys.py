"""Qualisys Track Manager TSV exports: 3D markers and 6D rigid bodies, reader and quirk-faithful writer.

Quirks handled (from real exports): optional FILE_VERSION, EVENT lines, TIME_STAMP with one or two
values, TRAJECTORY_TYPES, header keys in any case and blank lines among them, with or without the
`Frame Time ...` column row, CRLF or LF, a trailing TAB on the column row (and on 6D data rows), gaps as
zero triplets / empty cells / `null`, millimetres, `FREQUENCY EXT` (times from the Time column), 6D
`Rot[0..8]` column-major, residual −1 = body lost, the 2010 6D layout (one 16-name column row without
body names and an empty cell between bodies), the `X.tsv` / `X_3D.tsv` + `X_6D.tsv` twins.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from ..atomic import atomic_open
from ..errors import MocapFormatError
from ..trial import Event, Trial
from ._table import (
    MAX_COORDINATE_M,
    check_frame_count,
    check_increasing,
    check_names,
    check_values,
    frame_times,
    header_lines,
    marker_triplets,
    parse_block,
    parse_local_time,
    read_bytes,
    strip_trailing_empty,
    take,
)

_KEY = re.compile(r"[A-Za-z][A-Za-z0-9_]*\Z")
_NOT_KEYS = {"null", "nan", "inf", "infinity"}  # cells polars reads as numbers or gaps: data, not header keys
_LIST_KEYS = {"MARKER_NAMES", "TRAJECTORY_TYPES", "BODY_NAMES"}
_REPEATED_KEYS = {"EVENT"}
SIGNATURE_KEYS = ("FILE_VERSION", "NO_OF_FRAMES", "NO_OF_CAMERAS", "NO_OF_MARKERS", "NO_OF_BODIES")
SUPPORTED_TYPES = ("3D", "6D")
_BODY_COLS = ["X", "Y", "Z", "Roll", "Pitch", "Yaw", "Residual"] + [f"Rot[{i}]" for i in range(9)]
_ANGLES = {"Roll", "Pitch", "Yaw"}
_DEFAULT_TIME_STAMP = "2026-01-01, 00:00:00.000\t0.00000000"
_STAMP_FORMATS = ("%Y-%m-%d, %H:%M:%S.%f", "%Y-%m-%d, %H:%M:%S", "%Y-%m-%d %H:%M:%S.%f", "%Y-%m-%d %H:%M:%S")
_ROT_TOLERANCE = 1e-2  # |RᵀR − I| allowed in Rot[] written with 5–6 decimals


def sniff(head: bytes) -> bool:
    """The first non-blank line starts with a QTM header key (any case) followed by a TAB."""
    first = next((ln for ln in head.split(b"\n") if ln.strip()), b"")
    key, tab, _ = first.partition(b"\t")
    return bool(tab) and key.strip().upper() in {k.encode() for k in SIGNATURE_KEYS}


def _body_columns(cells: list[str]) -> bool:
    """True when 16 stripped cells are one 6D body's columns (X Y Z, three angles, Residual, Rot[0..8])."""
    return (
        len(cells) == 16 and cells[:3] == ["X", "Y", "Z"] and set(cells[3:6]) == _ANGLES and cells[6:] == _BODY_COLS[6:]
    )


def _is_column_row(cells: list[str]) -> bool:
    return cells[0].strip() in ("Frame", "Time") or _body_columns([c.strip() for c in strip_trailing_empty(cells)])


def _is_header(cells: list[str], text: str) -> bool:
    if not text.strip():  # a blank line; one of empty cells is a data row (every marker a gap, no Frame/Time)
        return "\t" not in text
    first = cells[0].strip()
    return _is_column_row(cells) or (bool(_KEY.match(first)) and first.lower() not in _NOT_KEYS)


def _parse_header(raw: bytes, path) -> tuple[dict[str, Any], dict[str, int], list[str] | None, int, int, int]:
    """→ (header, line of each key, column-row cells or None, its line, byte offset of data, line of first row)."""
    lines, offset = header_lines(raw, path, _is_header)
    header: dict[str, Any] = {}
    where: dict[str, int] = {}
    column_row, column_line = None, 0
    for i, cells in enumerate(lines):
        if not "".join(cells).strip():
            continue
        if column_row is not None:
            raise MocapFormatError(path, "header line after the column row", line=i + 1)
        if _is_column_row(cells):
            column_row, column_line = strip_trailing_empty(cells), i + 1
            continue
        key, values = cells[0].strip().upper(), strip_trailing_empty(cells[1:])
        if key in _REPEATED_KEYS:
            header.setdefault(key, []).append(values)
            where[f"{key}#{len(header[key]) - 1}"] = i + 1
        elif key in header:
            raise MocapFormatError(path, f"header key {key} repeated", line=i + 1)
        else:
            header[key] = values if key in _LIST_KEYS else "\t".join(values)
        where.setdefault(key, i + 1)
    if not any(k in header for k in SIGNATURE_KEYS):
        raise MocapFormatError(path, "no Qualisys header (NO_OF_FRAMES, NO_OF_MARKERS, ...)", line=1)
    return header, where, column_row, column_line, offset, len(lines) + 1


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
        raise MocapFormatError(path, f"{count_key} says {count} but {key} lists {len(names)}", line=where[count_key])
    return names


def _first_row_cells(raw: bytes, offset: int) -> tuple[list[bytes], bool]:
    end = raw.find(b"\n", offset)
    first = raw[offset : len(raw) if end < 0 else end].rstrip(b"\r")
    return (first.split(b"\t") if first else []), first.endswith(b"\t")


def _lead_3d(raw, offset, column_row, column_line, names, first_line, path) -> list[str]:
    """Names of the leading non-data columns (Frame, Time, both or none) of a 3D export."""
    per_row = 3 * len(names)
    if column_row is not None:
        cells = [c.strip() for c in column_row]
        n_lead = len(cells) - per_row
        lead = cells[: max(n_lead, 0)]
        if n_lead not in (0, 1, 2) or any(c not in ("Frame", "Time") for c in lead):
            raise MocapFormatError(
                path, f"column row has {len(cells)} columns for {per_row} data columns", line=column_line
            )
        want = [f"{m} {a}" for m in names for a in "XYZ"]
        bad = next((j for j, (got, w) in enumerate(zip(cells[n_lead:], want, strict=True)) if got != w), None)
        if bad is not None:
            raise MocapFormatError(
                path,
                f"column {n_lead + bad + 1} of the column row is {cells[n_lead + bad]!r}, "
                f"MARKER_NAMES says {want[bad]!r}",
                line=column_line,
            )
        return lead
    cells, trailing = _first_row_cells(raw, offset)
    n = len(cells)
    if n == 0 and not raw[offset:].strip():  # no rows at all (NO_OF_FRAMES 0): nothing to lay out
        return []
    # without a column row, the first row's cell count tells whether Frame and Time are there; empty
    # trailing cells may be gaps, so only one trailing TAB is discounted (and only if that makes sense)
    for count in (n, n - 1) if trailing else (n,):
        if count - per_row in (0, 2):
            return ["Frame", "Time"][: count - per_row]
    raise MocapFormatError(path, f"row has {n} cells, expected {per_row} or {per_row + 2}", line=first_line)


def _layout_6d(raw, offset, column_row, column_line, names, first_line, path) -> tuple[list[str], int]:
    """(leading columns, columns per body) of a 6D export: 16 columns per body, or 17 in the 2010 layout,
    whose bodies are separated by an empty cell (and whose one column row names no body)."""
    nb = len(names)
    if column_row is not None:
        cells = [c.strip() for c in column_row]
        if _body_columns(cells):  # 2010: one body's 16 names stand for every body
            candidates = [([], 17), ([], 16)]
        else:
            n_lead = next((j for j, c in enumerate(cells) if c not in ("Frame", "Time")), len(cells))
            lead, rest = cells[:n_lead], cells[n_lead:]
            if n_lead > 2 or len(rest) != 16 * nb:
                raise MocapFormatError(
                    path, f"column row has {len(cells)} columns for {nb} bodies of 16", line=column_line
                )
            for b, name in enumerate(names):
                got = rest[16 * b : 16 * (b + 1)]
                if got[0] not in (name, f"{name} X") or not _body_columns(["X"] + got[1:]):
                    raise MocapFormatError(
                        path,
                        f"column row: the columns of body {b + 1} ({name!r}) are {got}, "
                        f"expected '{name} X' Y Z Roll Pitch Yaw Residual Rot[0..8]",
                        line=column_line,
                    )
            candidates = [(lead, 16)]
    else:
        candidates = [([], 16), (["Frame", "Time"], 16), ([], 17), (["Frame", "Time"], 17)]
    cells, trailing = _first_row_cells(raw, offset)
    n = len(cells)
    fits = []
    for lead, stride in candidates:
        n_cols = len(lead) + stride * nb - (stride == 17)
        if n != n_cols and not (trailing and n == n_cols + 1):
            continue
        if stride == 17 and any(cells[17 * b + 16].strip() for b in range(nb - 1)):
            continue  # the 2010 layout has an empty cell between bodies
        if lead and not re.fullmatch(rb"\s*\d+\s*", cells[0]):
            continue  # the Frame column holds frame numbers
        fits.append((lead, stride))
    if not fits and column_row is None and n == 0:
        return [], 16  # no data rows at all
    if not fits:
        want = sorted({len(lead) + stride * nb - (stride == 17) for lead, stride in candidates})
        raise MocapFormatError(
            path, f"row has {n} cells, expected {' or '.join(map(str, want))} for {nb} bodies", line=first_line
        )
    return fits[0]


def _times_rate(header, where, df, lead, n_rows, path, first_line) -> tuple[np.ndarray, float, int | None]:
    """(times, rate, frame index of the first row or None when the rate is not stated)."""
    freq = str(header.get("FREQUENCY", "")).strip()
    try:
        rate = float(freq)
    except ValueError:
        rate = None
    frame = take(df, [lead.index("Frame")])[:, 0] if "Frame" in lead else None
    time = take(df, [lead.index("Time")])[:, 0] if "Time" in lead else None
    if rate is not None:
        if not (np.isfinite(rate) and rate > 0):
            raise MocapFormatError(path, f"FREQUENCY must be positive, got {freq!r}", line=where["FREQUENCY"])
        times, k0 = frame_times(path, n_rows, rate, first_line, time=time, frame=frame, frame_origin=1)
        return times, rate, k0
    if time is None:
        raise MocapFormatError(
            path, f"FREQUENCY {freq or '(missing)'} needs a Time column", line=where.get("FREQUENCY")
        )
    check_increasing(path, time, first_line, "the Time column")
    if n_rows < 2:
        raise MocapFormatError(
            path, f"FREQUENCY {freq}: the Time column must increase strictly over 2+ rows", line=first_line
        )
    if frame is not None:
        frame_times(path, n_rows, 1.0, first_line, frame=frame)  # the frame-number checks only
    return time.copy(), float((n_rows - 1) / (time[-1] - time[0])), None


def _check_frames(header, where, n_rows, path, allow_truncated) -> None:
    n = _int(header, where, "NO_OF_FRAMES", path)
    check_frame_count(path, "NO_OF_FRAMES", n, n_rows, where.get("NO_OF_FRAMES", 1), allow_truncated)


def _start_time(header, where, path) -> float | None:
    """POSIX seconds (UTC) of TIME_STAMP's date and time: QTM writes local time without a zone; it is
    read as UTC (so it is off by the lab's UTC offset, but the same on every machine)."""
    if "TIME_STAMP" not in header:
        return None
    text = header["TIME_STAMP"].split("\t")[0]
    stamp = parse_local_time(text, _STAMP_FORMATS)
    if stamp is None:
        warnings.warn(
            f"{path}:{where['TIME_STAMP']}: TIME_STAMP {text!r} is not a date and time; the start time is unknown",
            stacklevel=3,
        )
    return stamp


def _events(header, where, times, rate, k0, path) -> list[Event]:
    """EVENT lines (name, QTM frame number from 1, time in s) → `Event`s with the 0-based index of that
    frame in this file (the nearest frame when the event lies outside the exported range)."""
    out = []
    for i, cells in enumerate(header.get("EVENT", [])):
        line = where[f"EVENT#{i}"]
        try:
            name, number, time = cells[0], int(cells[1]), float(cells[2])
        except (IndexError, ValueError):
            raise MocapFormatError(
                path, f"EVENT line needs a name, a frame number and a time, got {cells}", line=line
            ) from None
        if not np.isfinite(time):
            raise MocapFormatError(path, f"EVENT {name!r}: time {cells[2]!r} is not finite", line=line)
        if k0 is not None:
            if abs(time - (number - 1) / rate) > max(0.5 / rate, 5e-4) + 1e-9:
                raise MocapFormatError(
                    path,
                    f"EVENT {name!r}: frame {number} is at {(number - 1) / rate:g} s "
                    f"at {rate:g} Hz, but its time says {time:g} s",
                    line=line,
                )
            index = number - 1 - k0
        else:
            index = int(np.argmin(np.abs(times - time))) if len(times) else 0
        out.append(Event(name, time, int(np.clip(index, 0, max(len(times) - 1, 0)))))
    return out


def twin_6d(path: str | Path) -> Path | None:
    """The 6D export that QTM wrote beside a 3D export, when it exists: `X_6D.tsv` for `X.tsv` or `X_3D.tsv`."""
    p = Path(path)
    stem = p.stem
    if stem.lower().endswith("_6d"):
        return None
    base = stem[:-3] if stem.lower().endswith("_3d") else stem
    twin = p.with_name(f"{base}_6D{p.suffix}")
    return twin if twin.is_file() else None


def read_qualisys(path: str | Path, *, allow_truncated: bool = False, merge_6d: bool = True) -> Trial:
    """Read a Qualisys 3D or 6D TSV export (chosen by DATA_INCLUDED / BODY_NAMES) → `Trial` in metres.

    allow_truncated: accept fewer rows than NO_OF_FRAMES and drop a cut-off last row.
    merge_6d: for a 3D file `X.tsv` (or `X_3D.tsv`), attach the bodies of its twin `X_6D.tsv` when it
    exists. A twin that cannot be read (or covers other frames) is left out with a warning naming it
    and the reason; the 3D file is still read.
    """
    raw = read_bytes(path)
    header, where, column_row, column_line, offset, line0 = _parse_header(raw, path)
    kind = str(header.get("DATA_INCLUDED", "6D" if "BODY_NAMES" in header else "3D")).strip()
    if kind.upper() not in SUPPORTED_TYPES:
        raise MocapFormatError(
            path,
            f"QTM export of type {kind or '(empty)'} is not supported (supported: {', '.join(SUPPORTED_TYPES)})",
            line=where.get("DATA_INCLUDED"),
        )
    kind = kind.upper()
    key, count_key = ("MARKER_NAMES", "NO_OF_MARKERS") if kind == "3D" else ("BODY_NAMES", "NO_OF_BODIES")
    names = _names(header, where, key, count_key, path, max(where.values(), default=0) + 1)
    if kind == "3D":
        lead, stride = _lead_3d(raw, offset, column_row, column_line, names, line0, path), 3
        n_cols = len(lead) + 3 * len(names)
    else:
        lead, stride = _layout_6d(raw, offset, column_row, column_line, names, line0, path)
        n_cols = len(lead) + stride * len(names) - (stride == 17)
    df = parse_block(raw, offset, line0, n_cols, path, allow_truncated=allow_truncated)
    del raw  # the text is no longer needed: free it before the numeric copy
    n = df.height
    _check_frames(header, where, n, path, allow_truncated)
    times, rate, k0 = _times_rate(header, where, df, lead, n, path, line0)
    source = {"path": str(path), "format": f"qualisys-{kind.lower()}", "header": header}
    common = {
        "source": source,
        "start_time": _start_time(header, where, path),
        "events": _events(header, where, times, rate, k0, path),
    }
    if kind == "3D":
        data = take(df, range(len(lead), n_cols))
        label = lambda c: f"column {len(lead) + c + 1} ({names[c // 3]!r} {'XYZ'[c % 3]})"  # noqa: E731
        markers = marker_triplets(path, data, line0, label, 1000.0, zero_is_gap=True)
        bodies = {}
        twin = twin_6d(path) if merge_6d else None
        if twin is not None:
            try:
                six = read_qualisys(twin, allow_truncated=allow_truncated, merge_6d=False)
                if six.n_frames != n or not np.array_equal(six.times, times):
                    raise MocapFormatError(
                        twin,
                        f"{six.n_frames} frames from {six.times[0] if len(six.times) else 0:g} s, "
                        f"the 3D export has {n} from {times[0] if n else 0:g} s",
                    )
                bodies = six.bodies
                source["bodies_from"] = str(twin)
            except MocapFormatError as exc:
                warnings.warn(f"{path}: the bodies of its 6D twin are left out: {exc}", stacklevel=2)
                source["twin_6d_error"] = str(exc)
        return Trial(times, markers, names, rate, bodies=bodies, **common)
    return Trial(times, np.empty((n, 0, 3)), [], rate, bodies=_bodies(df, lead, stride, names, line0, path), **common)


def _bodies(
    df: pl.DataFrame, lead: list[str], stride: int, names: list[str], line0: int, path
) -> dict[str, np.ndarray]:
    n = df.height
    if stride == 17:
        for b in range(len(names) - 1):
            col = df[f"c{17 * b + 16}"]
            if col.null_count() != n:
                row = int(col.is_not_null().arg_true()[0])
                raise MocapFormatError(
                    path,
                    f"column {17 * b + 17} should be the empty cell between bodies {names[b]!r} and {names[b + 1]!r}",
                    line=line0 + row,
                )
    bodies = {}
    for b, name in enumerate(names):
        c0 = len(lead) + stride * b
        d = take(df, range(c0, c0 + 16))

        def label(c, c0=c0, name=name):
            return f"column {c0 + c + 1} (body {name!r} {_BODY_COLS[c] if c not in (3, 4, 5) else 'angle'})"

        check_values(path, d[:, :3], line0, label, limit=MAX_COORDINATE_M * 1000.0, what="coordinate", unit="mm")
        check_values(path, d[:, 3:], line0, lambda c, label=label: label(c + 3))
        rot = d[:, 7:16].reshape(n, 3, 3).transpose(0, 2, 1)  # Rot[] is column-major
        lost = (d[:, 6] == -1.0) | np.any(np.isnan(d[:, [0, 1, 2, 7, 8, 9, 10, 11, 12, 13, 14, 15]]), axis=1)
        lost |= np.all(d[:, 7:16] == 0.0, axis=1)  # a zero matrix is no rotation: the body was not tracked
        ok = np.flatnonzero(~lost)
        if ok.size:
            r = rot[ok]
            err = np.abs(np.einsum("tji,tjk->tik", r, r) - np.eye(3)).max(axis=(1, 2))
            bad = np.flatnonzero((err > _ROT_TOLERANCE) | (np.linalg.det(r) < 0))
            if bad.size:
                i = int(ok[bad[0]])
                raise MocapFormatError(
                    path,
                    f"body {name!r}: Rot[0..8] is not a rotation matrix (columns {c0 + 8}-{c0 + 16})",
                    line=line0 + i,
                )
        pose = np.zeros((n, 4, 4))
        pose[:, :3, :3] = rot
        pose[:, :3, 3] = d[:, 0:3] / 1000.0
        pose[:, 3, 3] = 1.0
        pose[lost] = np.nan
        bodies[name] = pose
    return bodies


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
        None,
        include_header=False,
        separator="\t",
        line_terminator=newline,
        float_precision=3,
        null_value="null" if gap == "null" else "",
        quote_style="never",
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
    frame = pl.DataFrame(
        {f"c{j}": c for j, c in enumerate(columns)}, schema={f"c{j}": pl.String for j in range(len(columns))}
    )
    body = frame.write_csv(None, include_header=False, separator="\t", line_terminator=newline, quote_style="never")
    with atomic_open(path, "wb") as fh:
        fh.write((newline.join(lines) + newline + body).encode("utf-8"))
    return Path(path)
