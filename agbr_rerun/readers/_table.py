"""Text-table machinery shared by the readers: header lines in Python, the data block in polars.

Cells are counted per line with NumPy (one pass over the bytes), so a row with too few or too many cells
is named by its line number without a Python loop; a cell polars cannot parse is located only after the
fast parse has failed.
"""
from __future__ import annotations

import gzip
import zlib
from pathlib import Path

import numpy as np
import polars as pl
from polars.exceptions import PanicException, PolarsError

from ..errors import MocapFormatError

GZIP_MAGIC = b"\x1f\x8b"
NULL_VALUES = ("null", "NULL", "NaN", "nan", "")
_BATCH_BYTES = 32 << 20  # text parsed per polars call


def read_bytes(path: str | Path) -> bytes:
    """The file's bytes, gunzipped when it is gzip; OS and gzip failures become `MocapFormatError`."""
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise MocapFormatError(path, f"cannot read file: {exc.strerror or exc}") from exc
    if raw[:2] == GZIP_MAGIC:
        try:
            raw = gzip.decompress(raw)
        except (EOFError, OSError, zlib.error) as exc:
            raise MocapFormatError(path, f"gzip stream cut short or corrupt ({exc})") from exc
    if raw.startswith(b"\xef\xbb\xbf"):  # UTF-8 byte-order mark (Excel-saved CSV)
        raw = raw[3:]
    if not raw or raw.isspace():
        raise MocapFormatError(path, "empty file", line=1)
    if b"\x00" in raw[:65536]:
        raise MocapFormatError(path, "binary content (NUL bytes), not a text mocap file", line=1)
    return raw


def header_lines(
    raw: bytes, path, is_header, *, sep: str = "\t", max_lines: int = 100_000, start: int = 0
) -> tuple[list[list[str]], int]:
    """Split lines from byte `start` while `is_header(cells, text)` holds: ([cells per line], byte offset
    after them)."""
    out: list[list[str]] = []
    pos = start
    while pos < len(raw) and len(out) < max_lines:
        end = raw.find(b"\n", pos)
        end = len(raw) if end < 0 else end
        try:
            text = raw[pos:end].rstrip(b"\r").decode("utf-8")
        except UnicodeDecodeError as exc:
            raise MocapFormatError(path, f"not UTF-8 text ({exc.reason})", line=len(out) + 1) from exc
        cells = text.split(sep)
        if not is_header(cells, text):
            break
        out.append(cells)
        pos = end + 1
    return out, pos


def check_names(names: list[str], forbidden: str, path, what: str = "marker") -> None:
    """Writers refuse names the format cannot hold (separators, line breaks) instead of corrupting it."""
    if not names:
        raise MocapFormatError(path, f"no {what}s to write")
    bad = [n for n in names if not n.strip() or any(c in n for c in forbidden + "\r\n")]
    if bad:
        raise MocapFormatError(path, f"{what} names {bad} cannot be written (empty, line break or {forbidden!r})")


def strip_trailing_empty(cells: list[str]) -> list[str]:
    while cells and cells[-1].strip() == "":
        cells = cells[:-1]
    return cells


def parse_block(
    raw: bytes,
    offset: int,
    first_line: int,
    n_cols: int,
    path,
    *,
    sep: str = "\t",
    allow_truncated: bool = False,
) -> pl.DataFrame:
    """Parse `raw[offset:]` as rows of exactly `n_cols` numeric cells → Float64 frame `c0..c{n-1}`.

    One trailing separator at the end of a row is accepted (Qualisys writes one). `first_line` is the
    1-based line number of the first row, used in errors. With `allow_truncated`, a short last row (an
    export cut mid-row) is dropped instead of raising.
    """
    end = len(raw)
    while end > offset and raw[end - 1] in b"\r\n":
        end -= 1
    if end <= offset:
        return _empty(n_cols)
    # Fast path: separator and line totals fit "every row n_cols cells" (± one trailing separator each).
    # That is exact: any row with more cells than the schema makes polars fail, so no short row can hide.
    # Counted and parsed in row batches straight from `raw`, so no second copy of the text and no
    # file-sized temporaries exist (peak memory of a one-hour recording).
    buf = np.frombuffer(raw, np.uint8, count=end - offset, offset=offset)
    n_lines, n_sep = 1, 0
    for i in range(0, buf.size, _BATCH_BYTES):
        n_lines += np.count_nonzero(buf[i:i + _BATCH_BYTES] == 10)
        n_sep += np.count_nonzero(buf[i:i + _BATCH_BYTES] == ord(sep))
    if n_sep == n_lines * (n_cols - 1):
        n_schema, data = n_cols, None
    elif n_sep == n_lines * n_cols:
        n_schema, data = n_cols + 1, None
    else:
        data, n_lines, n_schema = _check_cells(raw[offset:end], first_line, n_cols, path, sep, allow_truncated)
        if not data:
            return _empty(n_cols)
    schema = {f"c{j}": pl.Float64 for j in range(n_schema)}
    try:
        if data is not None:
            df = pl.read_csv(data, has_header=False, separator=sep, schema=schema, quote_char=None,
                             null_values=list(NULL_VALUES), eol_char="\n")
        else:
            parts, a = [], offset
            while a < end:
                b = raw.find(b"\n", min(a + _BATCH_BYTES, end))
                b = end if b < 0 or b >= end else b + 1
                parts.append(pl.read_csv(raw[a:b], has_header=False, separator=sep, schema=schema, quote_char=None,
                                         null_values=list(NULL_VALUES), eol_char="\n"))
                a = b
            df = pl.concat(parts, rechunk=False)
    except (PolarsError, PanicException) as exc:
        data = raw[offset:end] if data is None else data
        _check_cells(data, first_line, n_cols, path, sep, False)
        raise _locate_bad_cell(data, n_schema, first_line, path, sep, exc) from exc
    if df.height != n_lines or (n_schema > n_cols and df[f"c{n_cols}"].null_count() != df.height):
        _check_cells(raw[offset:end] if data is None else data, first_line, n_cols, path, sep, False)
        raise MocapFormatError(path, f"parsed {df.height} rows from {n_lines} lines", line=first_line)
    return df.select(schema_cols(n_cols))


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
    # one extra cell is fine when it is empty: the trailing separator Qualisys writes
    trailing = (length > 0) & (buf[np.maximum(eff - 1, 0)] == ord(sep)) & (n_sep == n_cols)
    cells = np.where(length > 0, n_sep + 1 - trailing, 0)
    bad = np.flatnonzero(cells != n_cols)
    if bad.size and allow_truncated and bad[0] == cells.size - 1 and cells[-1] < n_cols:
        cut = int(starts[-1])
        while cut > 0 and data[cut - 1] in b"\r\n":
            cut -= 1
        data, cells, trailing, bad = data[:cut], cells[:-1], trailing[:-1], bad[:0]
    if bad.size:
        i = int(bad[0])
        what = "an empty line" if cells[i] == 0 else f"{cells[i]} cells"
        hint = " (truncated export?)" if i == cells.size - 1 and cells[i] < n_cols else ""
        raise MocapFormatError(path, f"row has {what}, expected {n_cols}{hint}", line=first_line + i)
    return data, cells.size, n_cols + int(trailing.any())


def triplets(flat: np.ndarray, scale: float, zero_is_gap: bool) -> np.ndarray:
    """(T, 3M) x,y,z cells → (T, M, 3) divided by `scale`, in place; a triplet with any NaN (or, for
    Qualisys, all three zero) → NaN."""
    shape = (flat.shape[0], flat.shape[1] // 3, 3)
    nan = np.isnan(flat).reshape(shape)
    gap = nan[..., 0] | nan[..., 1] | nan[..., 2]
    if zero_is_gap:
        zero = (flat == 0.0).reshape(shape)
        gap |= zero[..., 0] & zero[..., 1] & zero[..., 2]
    out = np.divide(flat, scale, out=flat).reshape(shape)
    out[gap] = np.nan
    return out


def schema_cols(n: int) -> list[str]:
    return [f"c{j}" for j in range(n)]


def _locate_bad_cell(data: bytes, n_schema: int, first_line: int, path, sep: str, exc) -> MocapFormatError:
    """Find the first cell that is not a number (slow path, only after the fast parse failed)."""
    try:
        df = pl.read_csv(
            data, has_header=False, separator=sep, quote_char=None, eol_char="\n",
            schema={f"c{j}": pl.String for j in range(n_schema)},
        )
        best = None
        for j, name in enumerate(df.columns):
            s = df[name].str.strip_chars("\r")
            bad = s.is_not_null() & ~s.is_in(list(NULL_VALUES)) & s.cast(pl.Float64, strict=False).is_null()
            idx = bad.arg_true()
            if idx.len() and (best is None or idx[0] < best[0]):
                best = (int(idx[0]), j, s[int(idx[0])])
    except (PolarsError, PanicException):
        best = None
    if best is None:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return MocapFormatError(path, f"unparseable data ({first})", line=first_line)
    row, col, text = best
    return MocapFormatError(
        path, f"non-numeric cell {text[:40]!r} in column {col + 1}", line=first_line + row
    )
