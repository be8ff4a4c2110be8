"""Static components of many entities, sent to a recording in one call.

A recording holds ~100–200 static style components (series colours, names and widths, strip colours,
radii). Logging each with `rec.log(path, archetype, static=True)` costs an archetype construction and a
conversion per call (~0.5–1 ms each). Here they are collected as plain Arrow arrays with their component
descriptors, put into one record batch (one row, one column per entity component) and turned into one
static chunk per entity by Rerun (`rerun.chunk.Chunk.from_record_batch`), then sent with `send_chunks`.
The chunks read back exactly like the `rec.log(..., static=True)` ones.

The styles of a recording depend only on its sources (model names, component counts), not on the trial,
so the helpers here record hashable specs and the chunks of a given list of specs are built once per
process (`functools.lru_cache`) and re-sent to every recording with the same sources (a chunk can be sent
to any number of recordings; each takes the chunk into its own store).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
import pyarrow as pa
import rerun as rr
from rerun.chunk import Chunk

Color = tuple[int, int, int, int]


def _colors(colors) -> tuple[Color, ...]:
    if isinstance(colors, (list, tuple)) and all(type(c) is tuple and len(c) == 4 for c in colors):
        if all(type(v) is int and 0 <= v <= 255 for c in colors for v in c):  # a style's colours as they are
            return tuple(colors)
    return tuple(tuple(int(v) for v in c) for c in np.asarray(colors, np.uint8).reshape(-1, 4))


class StaticBatch:
    """Collects the static styles of many entities; `send(rec)` logs them all in one call. The helpers
    mirror `rr.SeriesLines(...)`, `rr.SeriesPoints(...)`, `rr.LineStrips3D.from_fields(...)`,
    `rr.Points3D.from_fields(...)` logged with `static=True`."""

    def __init__(self) -> None:
        self._specs: list[tuple] = []

    def __len__(self) -> int:
        return len(self._specs)

    def series_lines(self, path: str, colors, names: Sequence[str], widths: Sequence[float]) -> None:
        """`rr.SeriesLines(colors=, names=, widths=)` of one or several series (colours RGBA uint8)."""
        self._specs.append(("series_lines", path, _colors(colors), tuple(names), tuple(float(w) for w in widths)))

    def series_points(self, path: str, color: Color, name: str, marker_size: float) -> None:
        """`rr.SeriesPoints(colors=[color], names=[name], marker_sizes=[marker_size])`."""
        self._specs.append(("series_points", path, _colors([color]), (name,), (float(marker_size),)))

    def strips_style(self, path: str, color: Color, ui_width: float) -> None:
        """`rr.LineStrips3D.from_fields(colors=[color], radii=rr.Radius.ui_points([ui_width]))`."""
        self._specs.append(("strips", path, _colors([color]), (), (float(ui_width),)))

    def points_style(self, path: str, color: Color, radius: float) -> None:
        """`rr.Points3D.from_fields(colors=[color], radii=[radius])` (radius in scene units)."""
        self._specs.append(("points", path, _colors([color]), (), (float(radius),)))

    def chunks(self) -> tuple[Chunk, ...]:
        """One static chunk per entity path (built once per distinct list of specs)."""
        return _chunks(tuple(self._specs)) if self._specs else ()

    def send(self, rec: rr.RecordingStream) -> None:
        """Log everything collected to `rec` (one native call) and start over."""
        if self._specs:
            rec.send_chunks(self.chunks())
        self._specs.clear()


def _components(kind: str, colors, names, values) -> list[tuple[object, pa.Array]]:
    """(descriptor, plain Arrow component batch) pairs of one spec."""
    c = np.asarray(colors, np.uint32).reshape(-1, 4)
    packed = pa.array((c[:, 0] << 24) | (c[:, 1] << 16) | (c[:, 2] << 8) | c[:, 3], pa.uint32())
    f32 = pa.array(np.asarray(values, np.float32), pa.float32())
    if kind == "series_lines":
        A = rr.SeriesLines
        return [
            (A.descriptor_colors(), packed),
            (A.descriptor_names(), pa.array(names, pa.string())),
            (A.descriptor_widths(), f32),
        ]
    if kind == "series_points":
        A = rr.SeriesPoints
        return [
            (A.descriptor_colors(), packed),
            (A.descriptor_names(), pa.array(names, pa.string())),
            (A.descriptor_marker_sizes(), f32),
        ]
    if kind == "strips":  # a radius in UI points is stored as its negative
        return [
            (rr.LineStrips3D.descriptor_colors(), packed),
            (rr.LineStrips3D.descriptor_radii(), pa.array(-np.asarray(values, np.float32))),
        ]
    if kind == "points":
        return [(rr.Points3D.descriptor_colors(), packed), (rr.Points3D.descriptor_radii(), f32)]
    raise ValueError(f"unknown static spec {kind!r}")


@functools.lru_cache(maxsize=64)
def _chunks(specs: tuple[tuple, ...]) -> tuple[Chunk, ...]:
    """The static chunks of `specs` (built once per distinct tuple of specs)."""
    return chunks_of([(path, d, values) for kind, path, *args in specs for d, values in _components(kind, *args)])


def archetype_columns(path: str, archetype) -> list[tuple[str, object, pa.Array]]:
    """(path, descriptor, component batch) of every component of an archetype instance."""
    return [(path, b.component_descriptor(), b.as_arrow_array()) for b in archetype.as_component_batches()]


def chunks_of(columns, *, index: tuple[str, int] | None = None) -> tuple[Chunk, ...]:
    """Chunks of one row per entity from (entity path, component descriptor, plain Arrow component batch)
    triples, through one record batch (a column per entity component): static when `index` is None, else
    at sequence `index[1]` of timeline `index[0]`. A component given twice keeps the last value."""
    cols = {(path, d.component): (d, values) for path, d, values in columns}
    if not cols:
        return ()
    fields, arrays = [], []
    for (path, _), (d, values) in cols.items():
        meta = {"rerun:kind": "data", "rerun:entity_path": path, "rerun:component": d.component}
        if d.archetype:
            meta["rerun:archetype"] = d.archetype
        if d.component_type:
            meta["rerun:component_type"] = d.component_type
        col = pa.ListArray.from_arrays(pa.array([0, len(values)], pa.int32()), values)
        fields.append(pa.field(f"{path}:{d.component}", col.type, metadata=meta))
        arrays.append(col)
    if index is not None:
        fields.append(pa.field(index[0], pa.int64()))
        arrays.append(pa.array([index[1]], pa.int64()))
    batch = pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields))
    return tuple(Chunk.from_record_batch(batch, index=None if index is None else index[0]))
