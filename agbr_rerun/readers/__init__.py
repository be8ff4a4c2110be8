"""Mocap readers and writers; `read_trial` picks the reader by sniffing the content, not the suffix."""
from __future__ import annotations

import gzip
import zlib
from pathlib import Path

from ..errors import MocapFormatError
from ..trial import Trial
from .csv import MULTIPOD_TAG, read_csv, read_multipod_csv_gz, write_csv, write_multipod_csv_gz
from .qualisys import SIGNATURE_KEYS, read_qualisys, write_qualisys_3d, write_qualisys_6d

MCAP_MAGIC = b"\x89MCAP0\r\n"

__all__ = ["read_trial", "sniff_format", "read_qualisys", "read_csv", "read_multipod_csv_gz",
           "write_qualisys_3d", "write_qualisys_6d", "write_csv", "write_multipod_csv_gz"]


def sniff_format(path: str | Path) -> str:
    """"qualisys", "multipod", "csv" or "mcap" from the first bytes; `MocapFormatError` otherwise."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536)
    except OSError as exc:
        raise MocapFormatError(path, f"cannot read file: {exc.strerror or exc}") from exc
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head[:2] == b"\x1f\x8b":
        try:
            with gzip.open(path, "rb") as gz:
                head = gz.read(65536)
        except (EOFError, OSError, zlib.error) as exc:
            raise MocapFormatError(path, f"gzip stream cut short or corrupt ({exc})") from exc
        if head.startswith(MULTIPOD_TAG.encode()):
            return "multipod"
    head = head.removeprefix(b"\xef\xbb\xbf")
    if not head.strip():
        raise MocapFormatError(path, "empty file", line=1)
    if b"\x00" in head:
        raise MocapFormatError(path, "binary content (NUL bytes): not Qualisys TSV, CSV, csv.gz or MCAP", line=1)
    first = head.split(b"\n", 1)[0]
    if first.split(b"\t", 1)[0].strip() in {k.encode() for k in SIGNATURE_KEYS}:
        return "qualisys"
    lines = [ln for ln in head.split(b"\n")[:50] if ln.strip() and not ln.startswith(b"#")]
    if lines and b"," in lines[0]:
        return "csv"
    raise MocapFormatError(path, "unknown format: not Qualisys TSV, CSV, Multipod csv.gz or MCAP", line=1)


def read_trial(path: str | Path, **options) -> Trial:
    """Read one recording → `Trial`; `options` go to the chosen reader (e.g. allow_truncated, rate, units)."""
    kind = sniff_format(path)
    if kind == "mcap":
        from ..mcap_io import read_mcap

        return read_mcap(path, **options)
    reader = {"qualisys": read_qualisys, "multipod": read_multipod_csv_gz, "csv": read_csv}[kind]
    return reader(path, **options)
