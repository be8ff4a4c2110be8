"""Read a .rrd back with Rerun's own reader (`rerun.chunk.RrdReader`) into plain per-entity tables."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader

ROW_ID = "rerun.controls.RowId"
RERUN_BIN = Path(sys.executable).with_name("rerun")


def read_rrd(path) -> tuple[dict[str, pa.Table], dict[str, pa.Table], RrdReader]:
    """(temporal, static, reader): per entity path one table (RowId dropped), temporal rows sorted by
    frame (by stride where a recording has that timeline)."""
    reader = RrdReader(str(path))
    temporal: dict[str, list[pa.Table]] = {}
    static: dict[str, list[pa.Table]] = {}
    for ch in reader.stream():
        t = pa.Table.from_batches([ch.to_record_batch()]).drop_columns([ROW_ID])
        (static if ch.is_static else temporal).setdefault(ch.entity_path, []).append(t)
    out = {}
    for e, ts in temporal.items():
        t = pa.concat_tables(ts, promote_options="default")
        key = "stride" if "stride" in t.column_names else "frame"
        out[e] = t.sort_by(key)
    st = {e: pa.concat_tables(ts, promote_options="default") for e, ts in static.items()}
    return out, st, reader


def value_rows(table: pa.Table) -> pa.Table:
    """The rows of a Scalars entity that hold values: without the empty rows the writer puts at the first
    missing frame of each data gap (they break the plotted line, docs/viewer.md)."""
    import pyarrow.compute as pc

    return table.filter(pc.greater(pc.list_value_length(table.column("Scalars:scalars")), 0))


def break_frames(table: pa.Table) -> list[int]:
    """The frames of a Scalars entity's empty rows (line breaks at data gaps)."""
    import pyarrow.compute as pc

    empty = pc.equal(pc.list_value_length(table.column("Scalars:scalars")), 0)
    return table.filter(empty).column("frame").to_pylist()


def scalars(table: pa.Table) -> np.ndarray:
    """(N, K) array of the values of a `Scalars:scalars` column (gap-break rows left out, see `value_rows`)."""
    return np.array(value_rows(table).column("Scalars:scalars").to_pylist(), dtype=float)


def verify(path) -> subprocess.CompletedProcess:
    """`rerun rrd verify PATH` from the installed wheel."""
    return subprocess.run([str(RERUN_BIN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
