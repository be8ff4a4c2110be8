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
to any number of recordings; each takes the chunk into its own store). The few static components that
depend on the trial (marker radius, stride-start radius, the summary text) are kept apart as plain
columns (`per_recording`): their chunks are built for each send, so they never spoil the cached ones.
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
        self._columns: list[tuple[str, object, pa.Array]] = []  # trial-dependent: not cached

    def __len__(self) -> int:
        return len(self._specs) + len(self._columns)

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
        """`rr.Points3D.from_fields(colors=[color], radii=[radius])` (radius in scene units). The radius usually
        depends on the trial (the robot's size), so it is a per-recording column, not a cached spec."""
        c = _colors([color])[0]
        packed = pa.array([(c[0] << 24) | (c[1] << 16) | (c[2] << 8) | c[3]], pa.uint32())
        self._columns += [
            (path, rr.Points3D.descriptor_colors(), packed),
            (path, rr.Points3D.descriptor_radii(), pa.array([radius], pa.float32())),
        ]

    def axes(self, path: str, axis_length: float) -> None:
        """`rr.TransformAxes3D(axis_length)`."""
        self._specs.append(("axes", path, (), (), (float(axis_length),)))

    def legend(self, path: str, colors, labels: Sequence[str], widths: Sequence[float], step: float, label_y: float):
        """The legend of `writer.log_legend`: at `path` one short line per source (`rr.LineStrips2D` from
        x = step·i to step·i + 1 at y = 0, coloured, radius 2·width UI points), at `<path>/labels` its label
        below it (`rr.Points2D` at (step·i + 0.5, label_y), radius 0.001, coloured)."""
        args = (_colors(colors), tuple(labels), (*(float(w) for w in widths), float(step), float(label_y)))
        self._specs += [("legend_lines", path, *args), ("legend_labels", f"{path}/labels", *args)]

    def annotated_points(self, path: str, labels: Sequence[str], colors, radius: float) -> None:
        """`rr.AnnotationContext` of class i = (label i, colour i) and `rr.Points3D.from_fields(radii=[radius],
        show_labels=False)`, as one static chunk of `path` (the context depends only on the labels and
        colours: its Arrow array is built once per distinct pair)."""
        self._columns += [
            (path, rr.AnnotationContext.descriptor_context(), _annotation_context(tuple(labels), _colors(colors))),
            (path, rr.Points3D.descriptor_radii(), pa.array([radius], pa.float32())),
            (path, rr.Points3D.descriptor_show_labels(), pa.array([False], pa.bool_())),
        ]

    def text(self, path: str, text: str, media_type: str) -> None:
        """`rr.TextDocument(text, media_type=media_type)` (a per-recording column: the text is the trial's)."""
        self._columns += [
            (path, rr.TextDocument.descriptor_text(), pa.array([text], pa.string())),
            (path, rr.TextDocument.descriptor_media_type(), pa.array([media_type], pa.string())),
        ]

    def chunks(self) -> tuple[Chunk, ...]:
        """One static chunk per entity path: the specs' built once per distinct list of specs, then those
        of the per-recording columns (built now)."""
        cached = _chunks(tuple(self._specs)) if self._specs else ()
        return cached + chunks_of(self._columns) if self._columns else cached

    def send(self, rec: rr.RecordingStream) -> None:
        """Log everything collected to `rec` (one native call) and start over."""
        if self._specs or self._columns:
            rec.send_chunks(self.chunks())
        self._specs.clear()
        self._columns.clear()


@functools.lru_cache(maxsize=16)
def _annotation_context(labels: tuple[str, ...], colors: tuple[Color, ...]) -> pa.Array:
    """The Arrow array of `rr.AnnotationContext` with class i = (id i, labels[i], colors[i])."""
    ctx = rr.AnnotationContext(
        [
            rr.ClassDescription(info=rr.AnnotationInfo(id=i, label=n, color=c))
            for i, (n, c) in enumerate(zip(labels, colors, strict=True))
        ]
    )
    (batch,) = ctx.as_component_batches()
    return batch.as_arrow_array()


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
    if kind == "axes":
        return [(rr.TransformAxes3D.descriptor_axis_length(), f32)]
    if kind in ("legend_lines", "legend_labels"):  # built once per distinct legend, through the archetypes
        *widths, step, label_y = values
        x = step * np.arange(len(names))
        if kind == "legend_lines":
            strips = [np.array([[xi, 0.0], [xi + 1.0, 0.0]]) for xi in x]
            arch = rr.LineStrips2D(strips, colors=list(colors), radii=rr.Radius.ui_points([2 * w for w in widths]))
        else:
            xy = np.column_stack([x + 0.5, np.full(len(names), label_y)])
            arch = rr.Points2D(xy, radii=[0.001], labels=list(names), colors=list(colors))
        return [(b.component_descriptor(), b.as_arrow_array()) for b in arch.as_component_batches()]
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
