"""Text-table machinery shared by the readers: header lines in Python, the data block in polars, and the
checks every reader applies to what it read (cell values, frame times, units, time stamps).

Cells are counted per line with NumPy (one pass over the bytes), so a row with too few or too many cells
is named by its line number without a Python loop; a cell polars cannot parse is located only after the
fast parse has failed, by parsing halves of the block until one line is left (about twice one parse).
"""

from __future__ import annotations

import contextlib
import csv as _csv
import datetime as _dt
import gzip
import io
import mmap
import os
import stat
import warnings
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import polars as pl
from polars.exceptions import PanicException, PolarsError

from .. import threads
from ..errors import MocapFormatError

GZIP_MAGIC = b"\x1f\x8b"
BOM = b"\xef\xbb\xbf"  # UTF-8 byte-order mark (Excel-saved CSV, Motive)
#: a file's text as the readers get it: a read-only memory map of the file, or bytes (gzip, a BOM, no file)
Text = bytes | mmap.mmap
NULL_VALUES = ("null", "NULL", "NaN", "nan", "")
UNITS = {"m": 1.0, "cm": 100.0, "mm": 1000.0}
# Plausibility bound of a position: a coordinate farther than 100 km from the lab origin is not a
# measurement (it is a corrupt or mis-scaled cell, e.g. `1e300`), so reading it is an error naming the cell.
MAX_COORDINATE_M = 1e5
_BATCH_BYTES = 32 << 20  # most text parsed per polars call
_MIN_BATCH_BYTES = 1 << 20  # least text parsed per polars call (smaller files are one batch)
_MIN_THREAD_ROWS = 10_000  # least rows checked and scaled per thread
_UNIT_WORDS = {
    "m": "m",
    "meter": "m",
    "meters": "m",
    "metre": "m",
    "metres": "m",
    "cm": "cm",
    "centimeter": "cm",
    "centimeters": "cm",
    "centimetres": "cm",
    "mm": "mm",
    "millimeter": "mm",
    "millimeters": "mm",
    "millimetres": "mm",
}


#: the bytes of the non-regular files (pipes) being read now, by path (`spooled`)
_SPOOLED: dict[str, bytes] = {}


@contextlib.contextmanager
def spooled(path: str | Path):
    """While active, a `path` that is not a regular file (a pipe, a shell's `<(...)`) is read once, here,
    and every look at it (the format's sniffing, then the reader) sees those bytes: a pipe read twice is
    empty the second time. Anything else is left to be opened as usual. Yields whether it spooled."""
    key = os.fspath(path)
    try:
        plain = stat.S_ISREG(os.stat(key).st_mode) or key in _SPOOLED
    except OSError:
        plain = True  # missing or unreadable: the reader says so
    if plain:
        yield False
        return
    try:
        with open(key, "rb") as fh:
            _SPOOLED[key] = fh.read()
    except OSError as exc:
        raise MocapFormatError(path, f"cannot read file: {exc.strerror or exc}") from exc
    try:
        yield True
    finally:
        _SPOOLED.pop(key, None)


def opened(path: str | Path):
    """A binary file object of `path`: its spooled bytes while `spooled`, else the file."""
    data = _SPOOLED.get(os.fspath(path))
    return open(path, "rb") if data is None else io.BytesIO(data)


def read_bytes(path: str | Path) -> Text:
    """The file's text: a read-only memory map of a plain regular file (the parse reads the page cache, as
    polars does with the files it opens, instead of a copy), bytes when it is gzip (gunzipped), starts with
    a byte-order mark (dropped) or is not a regular file. OS and gzip failures become `MocapFormatError`.

    A mapped file that another program truncates while it is being read ends the reading process (SIGBUS),
    as with any memory-mapped reader (polars reading a path included); docs/formats.md says what a batch
    does then."""
    try:
        with opened(path) as fh:
            raw = _mapped(fh) or fh.read()
    except OSError as exc:
        raise MocapFormatError(path, f"cannot read file: {exc.strerror or exc}") from exc
    if raw[:2] == GZIP_MAGIC:
        try:
            raw = gzip.decompress(raw)
        except (EOFError, OSError, zlib.error) as exc:
            raise MocapFormatError(path, f"gzip stream cut short or corrupt ({exc})") from exc
    if raw[: len(BOM)] == BOM:
        raw = raw[len(BOM) :]
    if not raw or _blank(raw):
        raise MocapFormatError(path, "empty file", line=1)
    if b"\x00" in raw[:65536]:
        raise MocapFormatError(path, "binary content (NUL bytes), not a text mocap file", line=1)
    return raw


def _mapped(fh) -> mmap.mmap | None:
    """A read-only map of the open file, or None when it is not a non-empty regular file (or no file at all)
    or its filesystem cannot map it (some FUSE and network filesystems: then it is read)."""
    try:
        info = os.fstat(fh.fileno())
    except OSError:  # no file behind it (the bytes of a pipe, `spooled`): io.UnsupportedOperation
        return None
    if not (stat.S_ISREG(info.st_mode) and info.st_size > 0):
        return None
    try:
        return mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError):
        return None


def _blank(raw: Text) -> bool:
    """Whether `raw` is only whitespace (a look at its start decides for any real file)."""
    return raw[:4096].isspace() and (len(raw) <= 4096 or bytes(raw).isspace())


def header_lines(
    raw: Text, path, is_header, *, sep: str = "\t", max_lines: int = 100_000, start: int = 0, first_line: int = 1
) -> tuple[list[list[str]], int]:
    """Split lines from byte `start` while `is_header(cells, text)` holds: ([cells per line], byte offset
    after them). `first_line` is the line number of the line at `start` (for errors)."""
    out: list[list[str]] = []
    pos = start
    while pos < len(raw) and len(out) < max_lines:
        end = raw.find(b"\n", pos)
        end = len(raw) if end < 0 else end
        try:
            text = raw[pos:end].rstrip(b"\r").decode("utf-8")
        except UnicodeDecodeError as exc:
            raise MocapFormatError(path, f"not UTF-8 text ({exc.reason})", line=first_line + len(out)) from exc
        cells = text.split(sep)
        if not is_header(cells, text):
            break
        out.append(cells)
        pos = end + 1
    return out, pos


def csv_cells(text: str, path, line: int) -> list[str]:
    """Cells of one comma-separated header line, with quoted cells (`"RigidBody:Marker1"`) unquoted."""
    try:
        return next(_csv.reader(io.StringIO(text)), [])
    except _csv.Error as exc:
        raise MocapFormatError(path, f"not a CSV line ({exc})", line=line) from None


def line_at(raw: Text, offset: int) -> int:
    """1-based line number of byte `offset` of `raw`."""
    return int(np.count_nonzero(np.frombuffer(raw, np.uint8, count=offset) == 10)) + 1


def check_names(names: list[str], forbidden: str, path, what: str = "marker") -> None:
    """Writers refuse names the format cannot hold (separators, line breaks) instead of corrupting it."""
    if not names:
        raise MocapFormatError(path, f"no {what}s to write")
    bad = [n for n in names if not n.strip() or any(c in n for c in forbidden + "\r\n")]
    if bad:
        raise MocapFormatError(path, f"{what} names {bad} cannot be written (empty, line break or {forbidden!r})")


def check_unique(names: Sequence[str], path, what: str, line: int | None) -> None:
    """Raise when `names` has an empty or a repeated entry."""
    if any(not n for n in names):
        raise MocapFormatError(path, f"empty {what} name", line=line)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise MocapFormatError(path, f"duplicate {what} names: {dup}", line=line)


def strip_trailing_empty(cells: list[str]) -> list[str]:
    while cells and cells[-1].strip() == "":
        cells = cells[:-1]
    return cells


def unit_name(scale: float) -> str:
    """ "m", "cm" or "mm" for a scale of `UNITS`."""
    return next(k for k, v in UNITS.items() if v == scale)


def unit_scale(units: str, path, line=None) -> float:
    """File units per metre for a unit word ("mm", "Millimeters", "m", ...); `MocapFormatError` otherwise."""
    word = _UNIT_WORDS.get(str(units).strip().lower())
    if word is None:
        raise MocapFormatError(path, f"unknown length units {units!r} (m, cm or mm)", line=line)
    return UNITS[word]


def stated_units(in_file: str | None, given: str | None, path, line=None) -> float:
    """Scale (file units per metre) from the units the file states or, when it states none, the `units=`
    the caller gives. There is no default: neither → error; both and different → error."""
    if in_file is not None and given is not None and unit_scale(in_file, path, line) != unit_scale(given, path):
        raise MocapFormatError(path, f"the file states units {in_file!r} but units={given!r} was given", line=line)
    if in_file is not None:
        return unit_scale(in_file, path, line)
    if given is None:
        raise MocapFormatError(path, "units not declared in the file: pass units='m', 'cm' or 'mm'", line=line)
    return unit_scale(given, path)


def parse_block(
    raw: Text,
    offset: int,
    first_line: int,
    n_cols: int,
    path,
    *,
    sep: str = "\t",
    allow_truncated: bool = False,
    end: int | None = None,
) -> pl.DataFrame:
    """Parse `raw[offset:end]` as rows of exactly `n_cols` numeric cells → Float64 frame `c0..c{n-1}`.

    One trailing separator at the end of a row is accepted (Qualisys writes one). `first_line` is the
    1-based line number of the first row, used in errors. With `allow_truncated`, a short last row (an
    export cut mid-row) is dropped instead of raising.
    """
    end = len(raw) if end is None else end
    while end > offset and raw[end - 1] in b"\r\n":
        end -= 1
    if end <= offset:
        return _empty(n_cols)
    sep_byte = sep.encode()
    # Fast path: parse with the schema the first row implies (one trailing separator or none), in line-aligned
    # batches on the shared threads, each counting its own lines and separators. The totals fitting "every
    # row that many cells" is exact: a row with more cells than the schema makes polars fail, so no short
    # row can hide. Batches are bounded, so no file-sized copy of the text exists.
    first_end = raw.find(b"\n", offset, end)
    first = raw[offset : end if first_end < 0 else first_end].rstrip(b"\r")
    n_schema = n_cols + (first.count(sep_byte) == n_cols)
    schema = {f"c{j}": pl.Float64 for j in range(n_schema)}
    try:
        parts = threads.map_ordered(
            lambda span: _parse_counted(raw, span, schema, sep), _batch_spans(raw, offset, end, threads.count())
        )
    except (PolarsError, PanicException):
        parts = None
    if parts is not None:
        n_lines = sum(p[1] for p in parts) + 1
        n_sep = sum(p[2] for p in parts)
        df = pl.concat([p[0] for p in parts], rechunk=False)
        if (
            n_sep == n_lines * (n_schema - 1)
            and df.height == n_lines
            and (n_schema == n_cols or df[f"c{n_cols}"].null_count() == df.height)
        ):
            return df.select(schema_cols(n_cols))
    # Slow path: count the cells of every line (raises naming the first bad row), then parse the checked text.
    data, n_lines, n_schema = _check_cells(raw[offset:end], first_line, n_cols, path, sep, allow_truncated)
    if not data:
        return _empty(n_cols)
    schema = {f"c{j}": pl.Float64 for j in range(n_schema)}
    try:
        df = _read_nulls_last(data, schema, sep)
    except (PolarsError, PanicException) as exc:
        raise _locate_bad_cell(data, schema, first_line, path, sep, exc) from exc
    if df.height != n_lines or (n_schema > n_cols and df[f"c{n_cols}"].null_count() != df.height):
        raise MocapFormatError(path, f"parsed {df.height} rows from {n_lines} lines", line=first_line)
    return df.select(schema_cols(n_cols))


def _batch_spans(raw: Text, offset: int, end: int, n_threads: int) -> list[tuple[int, int]]:
    """Line-aligned byte ranges covering raw[offset:end]: one per thread (at least _MIN_BATCH_BYTES each, at
    most _BATCH_BYTES), so every thread parses at once and no batch is a file-sized copy."""
    size = max(_MIN_BATCH_BYTES, min(_BATCH_BYTES, -(-(end - offset) // n_threads)))
    spans, a = [], offset
    while a < end:
        b = raw.find(b"\n", min(a + size, end), end)
        b = end if b < 0 else b + 1
        spans.append((a, b))
        a = b
    return spans


def _parse_counted(raw: Text, span: tuple[int, int], schema: dict, sep: str) -> tuple[pl.DataFrame, int, int]:
    """(the rows of raw[a:b], its line breaks, its separators)."""
    a, b = span
    text = np.frombuffer(raw, np.uint8, count=b - a, offset=a)
    return _read_nulls_last(raw[a:b], schema, sep), *_count_bytes(text, (10, ord(sep)))


def _count_bytes(text: np.ndarray, values: tuple[int, ...], block: int = 1 << 18) -> list[int]:
    """How many bytes of `text` (uint8) equal each of `values`, compared a cache-sized block at a time."""
    counts = [0] * len(values)
    hits = np.empty(min(block, text.size), bool)
    for s in range(0, text.size, block):
        part = text[s : s + block]
        for i, v in enumerate(values):
            counts[i] += int(np.count_nonzero(np.equal(part, v, out=hits[: part.size])))
    return counts


def _read_nulls_last(data: bytes, schema: dict, sep: str) -> pl.DataFrame:
    """`_read` without null tokens first, with them only when that fails: matching every cell against them
    costs ~70 % of the parse, and only some Qualisys exports write `null` (empty cells are null and NaN is
    NaN either way)."""
    try:
        return _read(data, schema, sep, nulls=False)
    except (PolarsError, PanicException):
        return _read(data, schema, sep, nulls=True)


def _read(data: bytes, schema: dict, sep: str, nulls: bool = True) -> pl.DataFrame:
    """Float64 columns of `schema`; empty cells are null, `NaN` is NaN, and with `nulls` `null`/`NULL` too."""
    return pl.read_csv(
        data,
        has_header=False,
        separator=sep,
        schema=schema,
        quote_char=None,
        null_values=list(NULL_VALUES) if nulls else None,
        eol_char="\n",
    )


def _empty(n_cols: int) -> pl.DataFrame:
    return pl.DataFrame(schema={f"c{j}": pl.Float64 for j in range(n_cols)})


def take(df: pl.DataFrame, cols) -> np.ndarray:
    """(R, len(cols)) float64 array of the given column indices, NaN for nulls, writeable."""
    out = df.select([f"c{j}" for j in cols]).to_numpy()
    return out if out.flags.writeable and out.dtype == np.float64 else np.array(out, dtype=np.float64)


def _check_cells(data: bytes, first_line: int, n_cols: int, path, sep: str, allow_truncated: bool):
    """Count cells per line (NumPy); raise at the first bad row → (data, n_lines, n_schema) otherwise."""
    buf = np.frombuffer(data, np.uint8)
    nl = np.flatnonzero(buf == 10)
    ends = np.append(nl, buf.size)
    starts = np.concatenate(([0], nl + 1))
    eff = ends - (buf[np.maximum(ends - 1, 0)] == 13) * (ends > starts)
    length = eff - starts
    n_sep = np.diff(np.searchsorted(np.flatnonzero(buf == ord(sep)), ends), prepend=0)
    # Rows end in one separator more than their cells need (Qualisys, OpenSim's TRC) or they do not, the
    # same in every row of a file: the convention most rows follow. In a file of trailing separators a row
    # one cell short also ends in a separator, so deciding row by row would read it as a gap.
    ends_in_sep = (length > 0) & (buf[np.maximum(eff - 1, 0)] == ord(sep))
    trailing = np.count_nonzero(ends_in_sep & (n_sep == n_cols)) > np.count_nonzero(
        (length > 0) & (n_sep == n_cols - 1)
    )
    cells = np.where(length > 0, n_sep + 1 - (ends_in_sep & trailing), 0)
    bad = np.flatnonzero(cells != n_cols)
    if bad.size and allow_truncated and bad[0] == cells.size - 1 and cells[-1] < n_cols:
        warnings.warn(
            f"{path}: line {first_line + cells.size - 1}: the last row has {cells[-1]} of {n_cols} cells "
            "(truncated export?): dropped",
            stacklevel=4,
        )
        cut = int(starts[-1])
        while cut > 0 and data[cut - 1] in b"\r\n":
            cut -= 1
        data, cells, bad = data[:cut], cells[:-1], bad[:0]
    if bad.size:
        i = int(bad[0])
        what = "an empty line" if cells[i] == 0 else f"{cells[i]} cells"
        hint = " (truncated export?)" if i == cells.size - 1 and cells[i] < n_cols else ""
        raise MocapFormatError(path, f"row has {what}, expected {n_cols}{hint}", line=first_line + i)
    return data, cells.size, n_cols + int(trailing)


def marker_view(flat: np.ndarray) -> np.ndarray:
    """(T, 3M) cells → the (T, M, 3) view of the same memory: a reshape of C-ordered cells, a strided view
    of column-major ones (polars' `to_numpy` gives those; no transposing copy), a copy otherwise."""
    n, width = flat.shape
    if flat.flags.c_contiguous:
        return flat.reshape(n, width // 3, 3)
    if not flat.flags.f_contiguous:
        flat = np.asfortranarray(flat)
    return flat.T.reshape(width // 3, 3, n).transpose(2, 0, 1)


def triplets(flat: np.ndarray, scale: float, zero_is_gap: bool) -> np.ndarray:
    """(T, 3M) x,y,z cells → divided by `scale` in place, a triplet with any NaN (or, with `zero_is_gap`,
    all three exactly zero) set to NaN; returned as the (T, M, 3) `marker_view` of them."""
    _scale_triplets(flat, scale, zero_is_gap)
    return marker_view(flat)


def _scale_triplets(flat: np.ndarray, scale: float, zero_is_gap: bool) -> None:
    nan = np.isnan(flat)  # column slices of polars' column-major cells are contiguous: cheap passes
    gap = nan[:, 0::3] | nan[:, 1::3] | nan[:, 2::3]
    if zero_is_gap:
        zero = flat == 0.0
        gap |= zero[:, 0::3] & zero[:, 1::3] & zero[:, 2::3]
    if scale != 1.0:  # cells already in metres (Vicon after its per-marker units) need no pass
        np.divide(flat, scale, out=flat)
    rows, markers = np.nonzero(gap)
    flat[rows[:, None], 3 * markers[:, None] + np.arange(3)] = np.nan


def marker_triplets(path, flat: np.ndarray, first_line: int, label, scale: float, zero_is_gap: bool) -> np.ndarray:
    """`check_values` of (T, 3M) marker cells as coordinates in file units (`scale` per metre), then
    `triplets` → (T, M, 3) metres, in place; both over row spans on the shared threads (NumPy frees the
    GIL), the first bad cell in file order raised."""
    n = flat.shape[0]
    if not (flat.flags.c_contiguous or flat.flags.f_contiguous):
        flat = np.asfortranarray(flat)
    k = threads.count() if n >= 2 * _MIN_THREAD_ROWS else 1
    cuts = [n * i // k for i in range(k + 1)]

    def span(rows: tuple[int, int]) -> None:
        a, b = rows
        check_values(
            path,
            flat[a:b],
            first_line + a,
            label,
            limit=MAX_COORDINATE_M * scale,
            what="coordinate",
            unit=unit_name(scale),
        )
        _scale_triplets(flat[a:b], scale, zero_is_gap)

    threads.map_ordered(span, list(zip(cuts[:-1], cuts[1:])))
    return marker_view(flat)


def schema_cols(n: int) -> list[str]:
    return [f"c{j}" for j in range(n)]


def check_values(
    path, values: np.ndarray, first_line: int, label, *, limit: float | None = None, what: str = "value", unit: str = ""
) -> None:
    """Raise `MocapFormatError` at the first cell (in file order) that is infinite or, with `limit`,
    farther than `limit` from 0. NaN is a gap and passes.

    values: (R, C) as read, in file units; row r is line `first_line + r`. label(c) → str names column c
    for the message, e.g. "column 5 (marker 'hip' Y)".
    """
    if values.size == 0:
        return
    bound = np.inf if limit is None else limit
    if -bound < np.fmin.reduce(values, axis=None) and np.fmax.reduce(values, axis=None) < bound:
        return  # the common case, in two passes without temporaries (fmin/fmax skip NaN)
    if np.isnan(values).all():
        return
    bad = np.abs(values) > limit if limit is not None else np.isinf(values)
    r, c = np.unravel_index(int(np.argmax(bad)), bad.shape)
    v = float(values[r, c])
    if np.isinf(v):
        why, beyond = "infinite", ""
    elif what == "coordinate":
        why, beyond = "implausible", f" (farther than {MAX_COORDINATE_M:g} m from the origin)"
    else:
        why, beyond = "out-of-range", ""
    raise MocapFormatError(
        path, f"{why} {what} {v:g}{' ' + unit if unit else ''} in {label(int(c))}{beyond}", line=first_line + int(r)
    )


def check_frame_count(path, what: str, announced: int | None, n_rows: int, line: int, allow_truncated: bool) -> None:
    """The frame count a header announces (`what`, on `line`) against the data rows read: equal, or fewer
    with `allow_truncated` (a warning that says so); a `MocapFormatError` otherwise."""
    if announced is None or announced == n_rows:
        return
    problem = f"{what} says {announced} but the file has {n_rows} data rows"
    if n_rows < announced and allow_truncated:
        warnings.warn(f"{path}: {problem} (truncated export?): reading those", stacklevel=3)
        return
    raise MocapFormatError(path, problem + (" (truncated export?)" if n_rows < announced else ""), line=line)


def check_increasing(path, t: np.ndarray, first_line: int, what: str = "the time column") -> None:
    """Raise at the first row whose value is not finite or does not increase strictly."""
    bad = np.flatnonzero(~np.isfinite(t) | np.r_[False, np.diff(t) <= 0])
    if bad.size:
        raise MocapFormatError(path, f"{what} must be finite and increase strictly", line=first_line + int(bad[0]))


def frame_times(
    path,
    n: int,
    rate: float,
    first_line: int,
    *,
    time: np.ndarray | None = None,
    frame: np.ndarray | None = None,
    frame_origin: int = 1,
    time_label: str = "Time",
) -> tuple[np.ndarray, int]:
    """Frame times of an export with a stated frame rate → (times (n,), frame index of the first row).

    times = (k0 + arange(n)) / rate: exact multiples of the frame period, from the capture's frame 0.
    The first row's frame index k0 comes from the first Time value (rounded to the nearest frame), else
    from the first Frame number minus `frame_origin` (the number of the capture's first frame), else 0.
    Checks, each an error naming the line: Frame numbers are whole and increase by exactly 1 (a jump is
    a dropped frame, which the uniform `times` cannot hold); each Time value lies within half a frame
    period (or 0.5 ms, the rounding of a 3-decimal Time column) of its frame's time.
    """
    if frame is not None and n:
        bad = np.flatnonzero(~np.isfinite(frame) | (frame != np.round(frame)) | np.r_[False, np.diff(frame) != 1])
        if bad.size:
            i = int(bad[0])
            prev = f" after {frame[i - 1]:g}" if i else ""
            raise MocapFormatError(
                path,
                f"frame number {frame[i]:g}{prev}: frame numbers must be whole and "
                "increase by 1 (a dropped or repeated frame?)",
                line=first_line + i,
            )
    if time is not None and n:
        if not np.isfinite(time[0]):
            raise MocapFormatError(path, f"{time_label} is not a finite number", line=first_line)
        k0 = int(np.round(time[0] * rate))
    elif frame is not None and n:
        k0 = int(frame[0]) - frame_origin
    else:
        k0 = 0
    times = (k0 + np.arange(n)) / rate
    if time is not None and n:
        off = ~(np.abs(time - times) <= max(0.5 / rate, 5e-4) + 1e-9)
        if off.any():
            i = int(np.argmax(off))
            raise MocapFormatError(
                path,
                f"{time_label} {time[i]:g} s does not match frame {k0 + i} at {rate:g} Hz ({times[i]:g} s)",
                line=first_line + i,
            )
    return times, k0


def parse_local_time(text: str, formats: Sequence[str]) -> float | None:
    """POSIX seconds of a wall-clock time stamp written without a time zone, read as UTC (the exporters
    write the lab computer's local time and do not say which zone that is); None when no format fits."""
    text = text.strip()
    for fmt in formats:
        try:
            stamp = _dt.datetime.strptime(text, fmt)
        except ValueError:
            continue
        return stamp.replace(tzinfo=_dt.UTC).timestamp()
    return None


def _locate_bad_cell(data: bytes, schema: dict, first_line: int, path, sep: str, exc) -> MocapFormatError:
    """The first line polars cannot parse, and in it the first cell (slow path, only after the fast parse
    failed): halve the block, keep the half that fails, until one line is left."""
    buf = np.frombuffer(data, np.uint8)
    starts = np.concatenate(([0], np.flatnonzero(buf == 10) + 1))
    starts = starts[starts < len(data)]
    bounds = np.append(starts, len(data))

    def fails(a: int, b: int) -> bool:
        try:
            _read(data[bounds[a] : bounds[b]], schema, sep)
        except (PolarsError, PanicException):
            return True
        return False

    lo, hi = 0, len(starts)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if fails(lo, mid):
            hi = mid
        else:
            lo = mid
    line = first_line + lo
    cells = data[bounds[lo] : bounds[lo + 1]].rstrip(b"\r\n").split(sep.encode())
    for j, cell in enumerate(cells):
        if cell.strip(b"\r").decode("utf-8", "replace") in NULL_VALUES:
            continue
        try:
            _read(cell + b"\n", {"c0": pl.Float64}, sep)
        except (PolarsError, PanicException):
            text = cell.decode("utf-8", "replace")
            return MocapFormatError(path, f"non-numeric cell {text[:40]!r} in column {j + 1}", line=line)
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return MocapFormatError(path, f"unparseable data ({first[:200]})", line=line)
