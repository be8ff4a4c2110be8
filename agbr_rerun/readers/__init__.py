"""Mocap readers and writers; `read_trial` picks the reader by sniffing the content, not the suffix.

One module per format: `c3d` (C3D, with ezc3d), `qualisys` (QTM TSV 3D/6D), `motive` (OptiTrack Motive
CSV), `vicon` (Vicon Nexus CSV), `trc` (OpenSim TRC), `multipod` (the Multipod dataset's csv.gz), `csv`
(generic marker tables, comma- or tab-separated); `_table` holds what they share. MCAP is read by `mcap_io`.
"""

from __future__ import annotations

import gzip
import inspect
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..errors import MocapFormatError
from ..trial import Trial
from . import c3d, motive, multipod, qualisys, trc, vicon
from . import csv as _csv
from ._table import opened, spooled
from .c3d import read_c3d
from .csv import read_csv, write_csv
from .motive import read_motive
from .multipod import MULTIPOD_TAG, read_multipod_csv_gz, write_multipod_csv_gz
from .qualisys import read_qualisys, write_qualisys_3d, write_qualisys_6d
from .trc import read_trc
from .vicon import read_vicon

MCAP_MAGIC = b"\x89MCAP0\r\n"
_HEAD_BYTES = 65536

__all__ = [
    "MULTIPOD_TAG",
    "Format",
    "read_c3d",
    "read_csv",
    "read_motive",
    "read_multipod_csv_gz",
    "read_qualisys",
    "read_trc",
    "read_trial",
    "read_vicon",
    "sniff_format",
    "write_csv",
    "write_multipod_csv_gz",
    "write_qualisys_3d",
    "write_qualisys_6d",
]


@dataclass(frozen=True)
class Format:
    """One readable format: `sniff(head)` claims a file from its first 64 KiB (raw bytes for a binary
    format; for a text format gunzipped and without a byte-order mark); `read(path, **options)` reads it;
    `looks_like(head)` may describe a near miss for the unknown-format error ("an OptiTrack Motive CSV,
    format version 1.1 ...")."""

    kind: str
    title: str
    sniff: Callable[[bytes], bool]
    read: Callable[..., Trial]
    binary: bool = False
    looks_like: Callable[[bytes], str | None] | None = None


def _read_mcap(path, **options) -> Trial:
    from ..mcap_io import read_mcap  # lazy: the mcap/protobuf imports cost start-up time

    return read_mcap(path, **options)


# Sniffed in this order; the first format that claims a file reads it. Binary formats are tried on the
# raw bytes first, then text formats on the (gunzipped) text; the generic table comes last.
_SNIFFERS: list[Format] = [
    Format("mcap", "MCAP (this package's store)", lambda head: head.startswith(MCAP_MAGIC), _read_mcap, binary=True),
    Format("c3d", "C3D (ezc3d)", c3d.looks_like_c3d, c3d.read_c3d, binary=True),
    Format("multipod", "Multipod csv.gz", multipod.sniff, read_multipod_csv_gz),
    Format("qualisys", "Qualisys TSV (3D, 6D)", qualisys.sniff, read_qualisys),
    Format(
        "motive",
        f"OptiTrack Motive CSV (format {motive.MIN_VERSION}+)",
        motive.sniff,
        read_motive,
        looks_like=motive.looks_like,
    ),
    Format("vicon", "Vicon Nexus CSV (Trajectories)", vicon.sniff, read_vicon),
    Format("trc", "OpenSim TRC", trc.sniff, read_trc, looks_like=trc.looks_like),
    Format("csv", "marker table (CSV or TSV: time, <marker>_x/_y/_z)", _csv.sniff, read_csv),
]

# What else a file can be, to say so in the unknown-format error: (test on the first bytes, description).
_OTHER_FILES: list[tuple[Callable[[bytes], bool], str]] = [
    (lambda h: len(h) >= 512 and h[1:2] == b"\x50", "a C3D file (no C3D reader is installed)"),
    (lambda h: h.startswith(b"PK\x03\x04"), "a zip archive (an Excel workbook?): export it as CSV"),
    (lambda h: h.startswith(b"\x89HDF"), "an HDF5 file"),
    (lambda h: h.lstrip().startswith((b"{", b"[")), "JSON"),
    (lambda h: h.lstrip().lower().startswith((b"<?xml", b"<!doctype html", b"<html")), "XML or HTML"),
]


def formats() -> list[Format]:
    """The readable formats, in sniffing order."""
    return list(_SNIFFERS)


def _unknown(path, text_head: bytes | None, raw_head: bytes, problem: str) -> MocapFormatError:
    hints = [f.looks_like(text_head) for f in _SNIFFERS if f.looks_like is not None and text_head is not None]
    kinds = {f.kind for f in _SNIFFERS}
    hints += [desc for test, desc in _OTHER_FILES if test(raw_head) and not ("C3D" in desc and "c3d" in kinds)]
    hint = next((h for h in hints if h), None)
    supported = "; ".join(f.title for f in _SNIFFERS)
    said = f"{problem}; it looks like {hint}" if hint else problem
    return MocapFormatError(path, f"{said}. Formats read: {supported}", line=1)


def sniff_format(path: str | Path) -> str:
    """The `kind` of the format that claims the file ("qualisys", "motive", "vicon", "trc", "multipod",
    "csv", "mcap", ...); `MocapFormatError` naming the formats read (and what the file looks like, when
    that can be told) otherwise."""
    try:
        with opened(path) as fh:
            raw = fh.read(_HEAD_BYTES)
    except OSError as exc:
        raise MocapFormatError(path, f"cannot read file: {exc.strerror or exc}") from exc
    for f in _SNIFFERS:
        if f.binary and f.sniff(raw):
            return f.kind
    head = raw
    if head[:2] == b"\x1f\x8b":
        try:
            with opened(path) as fh, gzip.open(fh, "rb") as gz:
                head = gz.read(_HEAD_BYTES)
        except (EOFError, OSError, zlib.error) as exc:
            raise MocapFormatError(path, f"gzip stream cut short or corrupt ({exc})") from exc
    head = head.removeprefix(b"\xef\xbb\xbf")
    if not head.strip():
        raise MocapFormatError(path, "empty file", line=1)
    if b"\x00" in head:
        raise _unknown(path, None, raw, "unknown format: binary content (NUL bytes)")
    for f in _SNIFFERS:
        if not f.binary and f.sniff(head):
            return f.kind
    raise _unknown(path, head, raw, "unknown format")


def _parameters(fn: Callable) -> set[str]:
    return {p.name for p in inspect.signature(fn).parameters.values() if p.kind is p.KEYWORD_ONLY}


def read_trial(
    path: str | Path,
    *,
    allow_truncated: bool = False,
    merge_6d: bool = True,
    units: str | None = None,
    rate: float | None = None,
    time_column: str | None = None,
    zero_is_gap: bool | None = None,
    constraint_markers: bool = True,
) -> Trial:
    """Read one recording → `Trial`, with the reader of the format its content shows.

    allow_truncated: accept a file cut short (fewer frames than announced; a last row cut mid-line is
        dropped) with a warning, where the format announces its length.
    merge_6d: Qualisys 3D — add the rigid bodies of the `_6D` twin export.
    units: the length unit ("mm", "cm", "m") where the file does not state it (marker tables, TRC, Vicon,
        Motive, C3D with empty POINT:UNITS); never a silent default.
    rate, time_column, zero_is_gap: marker tables (`readers.csv.read_csv`).
    constraint_markers: Motive — also read the rigid bodies' constraint (expected) markers.
    An option the chosen format does not use is ignored: the file states that itself (a Qualisys TSV its
    rate and units).
    """
    given = {
        "allow_truncated": allow_truncated,
        "merge_6d": merge_6d,
        "units": units,
        "rate": rate,
        "time_column": time_column,
        "zero_is_gap": zero_is_gap,
        "constraint_markers": constraint_markers,
    }
    with spooled(path) as piped:  # a pipe: read once, then sniffed and parsed from memory
        kind = sniff_format(path)
        if piped and kind in ("mcap", "c3d"):  # their readers seek in the file itself
            raise MocapFormatError(path, f"a {kind.upper()} file is read from a file, not a pipe: save it first")
        if kind == "mcap":
            from ..mcap_io import read_mcap

            return read_mcap(path)
        reader = next(f.read for f in _SNIFFERS if f.kind == kind)
        takes = _parameters(reader)
        return reader(path, **{k: v for k, v in given.items() if k in takes})
