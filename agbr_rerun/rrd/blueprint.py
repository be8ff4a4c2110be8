"""The default layout of an annotated recording (docs/viewer.md): views, tabs, what each shows, its time
window and its camera."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import rerun.blueprint as rrb

from .statics import archetype_columns, chunks_of
from .style import model_label

COORDS_V = ("vx", "vy", "omega")
COORDS_D = ("x", "y", "theta")
UNITS = {"vx": "m/s", "vy": "m/s", "omega": "rad/s", "x": "m", "y": "m", "theta": "rad"}
TIMELINES = ("time", "frame")
#: the time-series window around the cursor, in strides: this many before it and `WINDOW_AFTER` after
WINDOW_BEFORE, WINDOW_AFTER = 2.0, 1.0
DEFAULT_STRIDE_S = 1.0  # when a recording has no strides
#: a blueprint stream logs its layout at sequence 0 of its `blueprint` timeline (`rerun.blueprint.api`)
BLUEPRINT_INDEX = ("blueprint", 0)
#: heights of the left column's views: 3D (current stride), paths (all strides, from above), legend
LEFT_SHARES = (5.0, 5.0, 1.5)
#: the legend (`writer.log_legend`): source i is a line from x = LEGEND_STEP·i to LEGEND_STEP·i + 1 at y = 0,
#: labelled below it at y = LEGEND_LABEL_Y
LEGEND_STEP, LEGEND_LABEL_Y = 4.0, 0.3


@dataclass(frozen=True)
class Framing:
    """What the layout frames: the robot's size `extent` (m) and body height (m), the frame `rate` (Hz), the
    median stride duration `stride_s` (s), the bounds of the body path (x, y) and where the body starts
    (x, y, z). None where a recording has no body pose or no strides."""

    extent: float = 0.3
    height: float = 0.0
    rate: float = 100.0
    stride_s: float | None = None
    path_lo: tuple[float, float] | None = None
    path_hi: tuple[float, float] | None = None
    body_start: tuple[float, float, float] | None = None


def prefixed(prefix: str, path: str) -> str:
    """Entity `path` under an optional `prefix` (the importer's `--entity-path-prefix`)."""
    return (prefix.rstrip("/") + path) if prefix else path


def cursor_window(f: Framing) -> list[rrb.VisibleTimeRange]:
    """A few strides around the time cursor, on the `time` and `frame` timelines."""
    s = f.stride_s or DEFAULT_STRIDE_S
    before, after = WINDOW_BEFORE * s, WINDOW_AFTER * s
    return [
        rrb.VisibleTimeRange(
            "time",
            start=rrb.TimeRangeBoundary.cursor_relative(seconds=-before),
            end=rrb.TimeRangeBoundary.cursor_relative(seconds=after),
        ),
        rrb.VisibleTimeRange(
            "frame",
            start=rrb.TimeRangeBoundary.cursor_relative(seq=-round(before * f.rate)),
            end=rrb.TimeRangeBoundary.cursor_relative(seq=round(after * f.rate)),
        ),
    ]


def legend_bounds(n_sources: int) -> rrb.VisualBounds2D:
    """The legend's lines and the labels under them, with a margin (the viewer's automatic bounds cut the
    labels off)."""
    return rrb.VisualBounds2D(
        x_range=(-0.8, LEGEND_STEP * max(n_sources - 1, 0) + 1.8), y_range=(-0.8, LEGEND_LABEL_Y + 1.3)
    )


def everything() -> list[rrb.VisibleTimeRange]:
    """The whole recording, whatever the cursor."""
    return [
        rrb.VisibleTimeRange(t, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
        for t in TIMELINES
    ]


def up_to_cursor() -> list[rrb.VisibleTimeRange]:
    """From the start of the recording to the cursor."""
    return [
        rrb.VisibleTimeRange(t, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative())
        for t in TIMELINES
    ]


def body_camera(f: Framing) -> rrb.EyeControls3D:
    """An orbit camera in the body frame (the view's origin is `/world/body`, so it moves with the robot):
    about two robot sizes behind, beside and above the body, looking at its centre."""
    d = 1.2 * f.extent
    return rrb.EyeControls3D(
        kind=rrb.Eye3DKind.Orbital,
        position=(-d, -0.7 * d, 0.9 * d),
        look_target=(0.0, 0.0, 0.0),
        eye_up=(0.0, 0.0, 1.0),
    )


def top_down_camera(f: Framing) -> rrb.EyeControls3D | None:
    """Looking straight down on the centre of the whole path, high enough to see all of it."""
    if f.path_lo is None or f.path_hi is None:
        return None
    (x0, y0), (x1, y1) = f.path_lo, f.path_hi
    size = max(x1 - x0, y1 - y0, f.extent) + 2 * f.extent
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    # the default vertical field of view is about 55°, so a height h shows ~1.04 h from top to bottom; the
    # view is wider than high, so the height must take in the whole size
    return rrb.EyeControls3D(
        kind=rrb.Eye3DKind.Orbital,
        position=(cx, cy - 1e-3 * size, f.height + 1.25 * size),
        look_target=(cx, cy, f.height),
        eye_up=(0.0, 1.0, 0.0),
    )


@dataclass(frozen=True)
class _Layout:
    """The views and tabs of a recording's layout without its trial-dependent properties (time windows and
    cameras), and the views that take them."""

    bp: rrb.Blueprint
    windowed: tuple[rrb.View, ...]  # time-series views that follow the cursor with a window of strides
    body_view: rrb.View | None  # the 3D view in the body frame (orbit camera)
    top_view: rrb.View | None  # the paths view from above (top-down camera)


def _layout(
    model_names: tuple[str, ...],
    weight_models: tuple[str, ...],
    prefix: str,
    has_body: bool,
    active_tab: int | str | None,
) -> _Layout:
    P = lambda s: prefixed(prefix, s)  # noqa: E731
    whole = everything()
    windowed: list[rrb.View] = []

    def series(root: str, sources: Sequence[str], c: str, title: str, ranges):
        return rrb.TimeSeriesView(
            origin=P(root),
            contents=[f"+ $origin/{s}/{c}" for s in sources],
            name=f"{title} {c} ({UNITS[c]})",
            time_ranges=ranges,
            plot_legend=rrb.PlotLegend(corner="RightTop", visible=True),
        )

    def window(view: rrb.View) -> rrb.View:
        windowed.append(view)
        return view

    sources = ["truth", *model_names]
    plots = [window(series("/velocity", sources, c, "velocity", None)) for c in COORDS_V]
    strides = [series("/stride", sources, c, "stride", whole) for c in COORDS_D]
    resid = [series("/residual", model_names, c, "residual", whole) for c in COORDS_D]
    branch = []
    for m in weight_models:
        root, label = P(f"/branch/{m}"), model_label(m)
        branch.append(
            rrb.Vertical(
                window(
                    rrb.TimeSeriesView(
                        origin=f"{root}/weights",
                        name=f"{label} branch weights (current strides)",
                        axis_y=rrb.ScalarAxis(range=(0.0, 1.0)),
                        plot_legend=rrb.PlotLegend(corner="RightTop", visible=True),
                    )
                ),
                rrb.TimeSeriesView(
                    origin=f"{root}/stride_mean",
                    name=f"{label} mean weight per stride (all strides)",
                    time_ranges=whole,  # y autoscaled: a mean over a stride's phases is far below 1
                    plot_legend=rrb.PlotLegend(visible=False),
                ),
                rrb.Horizontal(
                    window(
                        rrb.TimeSeriesView(
                            origin=f"{root}/dominant",
                            name=f"{label} dominant branch",
                            plot_legend=rrb.PlotLegend(visible=False),
                        )
                    ),
                    window(
                        rrb.TimeSeriesView(
                            origin=f"{root}/entropy",
                            name=f"{label} weight entropy (nats)",
                            plot_legend=rrb.PlotLegend(visible=False),
                        )
                    ),
                ),
                row_shares=[3, 2, 2],
                name=f"{label} branches",
            )
        )
    # seen from the body frame: the robot stays in the middle of the view while it walks
    body_view = (
        rrb.Spatial3DView(origin=P("/world/body"), contents=[P("/world/**")], name="3D (current stride)")
        if has_body
        else rrb.Spatial3DView(origin=P("/world"), name="3D (current stride)")
    )
    top_view = rrb.Spatial3DView(
        origin=P("/world"),
        name="paths (all strides, from above)",
        contents=["$origin/path/**", "$origin/uncertainty/**", "$origin/stride_start/**", "$origin/body/**"],
        time_ranges=up_to_cursor(),
    )
    legend = rrb.Spatial2DView(origin=P("/legend"), name="legend", visual_bounds=legend_bounds(len(sources)))
    spatial = rrb.Vertical(body_view, top_view, legend, row_shares=list(LEFT_SHARES))
    tabs = [
        rrb.Vertical(*plots, name="velocity"),
        *([rrb.Vertical(*resid, name="residuals")] if model_names else []),
        rrb.Vertical(*strides, name="strides"),
        *branch,
        rrb.TextDocumentView(origin=P("/summary"), name="summary"),
    ]
    right = rrb.Tabs(*tabs, active_tab=active_tab)
    # the views get the width of the window; the time panel stays, to move the cursor
    bp = rrb.Blueprint(
        rrb.Horizontal(spatial, right, column_shares=[1, 1]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="time", state="expanded"),
    )
    return _Layout(bp, tuple(windowed), body_view if has_body else None, top_view)


def framed_properties(layout: _Layout, f: Framing) -> list[tuple[rrb.View, str, object]]:
    """(view, property name, archetype) of the trial-dependent properties: the cursor window of the
    windowed time series, the orbit camera of the body view and the top-down camera of the paths view."""
    from rerun.blueprint.archetypes import VisibleTimeRanges

    win = VisibleTimeRanges(cursor_window(f))
    out = [(v, "VisibleTimeRanges", win) for v in layout.windowed]
    if layout.body_view is not None:
        out.append((layout.body_view, "EyeControls3D", body_camera(f)))
    top = top_down_camera(f)
    if top is not None:
        out.append((layout.top_view, "EyeControls3D", top))
    return out


def blueprint(
    model_names: Sequence[str] = (),
    weight_models: Sequence[str] = (),
    *,
    prefix: str = "",
    framing: Framing | None = None,
    active_tab: int | str | None = None,
) -> rrb.Blueprint:
    """Left: the 3D view of the current stride (markers, stick figure, body, the stride's true and predicted
    paths, uncertainty, stride start), all strides' paths from above, and the legend. Right, in tabs:
    velocity (a window of a few strides around the cursor), residuals and strides (all strides), one tab
    per branching model (weights of the current strides, mean weights per stride, dominant branch and
    entropy on their own axes), and the summary. `active_tab` (index or name) opens on that tab."""
    f = framing or Framing()
    layout = _layout(tuple(model_names), tuple(weight_models), prefix, f.body_start is not None, active_tab)
    for view, name, arch in framed_properties(layout, f):
        view.properties[name] = arch
    return layout.bp


class _Capture:
    """Stands in for a blueprint stream while a layout logs itself (`rrb.Blueprint._log_to_stream`): keeps
    every component it logs as (entity path, descriptor, Arrow array)."""

    def __init__(self) -> None:
        self.columns: list = []

    def log(self, path: str, entity, static: bool = False) -> None:
        if static:  # only a TimePanel's play state is logged static; this layout sets none
            raise ValueError(f"static blueprint component at {path}: not supported by the cached layout")
        self.columns += archetype_columns(path, entity)


@functools.lru_cache(maxsize=32)
def _layout_chunks(
    model_names: tuple[str, ...], weight_models: tuple[str, ...], prefix: str, has_body: bool, active_tab
) -> tuple[_Layout, tuple]:
    layout = _layout(model_names, weight_models, prefix, has_body, active_tab)
    cap = _Capture()
    layout.bp._log_to_stream(cap)
    return layout, chunks_of(cap.columns, index=BLUEPRINT_INDEX)


class FramedBlueprint:
    """The layout of `blueprint(...)` in a form that is quick to log (for `rec.save(path,
    default_blueprint=...)`): the trial-independent part (views, tabs, contents, shares, axes, legends) is
    built and turned into Rerun chunks once per set of sources, and each recording adds only its time
    windows and cameras (a few components in one chunk batch). The view ids are therefore the same in
    every recording written by one process."""

    def __init__(
        self,
        model_names: Sequence[str] = (),
        weight_models: Sequence[str] = (),
        *,
        prefix: str = "",
        framing: Framing | None = None,
        active_tab: int | str | None = None,
    ) -> None:
        f = framing or Framing()
        self.layout, self._chunks = _layout_chunks(
            tuple(model_names), tuple(weight_models), prefix, f.body_start is not None, active_tab
        )
        self.framing = f

    def to_blueprint(self) -> FramedBlueprint:
        return self

    def _log_to_stream(self, stream) -> None:
        """What `rrb.Blueprint._log_to_stream` does, as two chunk sends."""
        cols = [
            c
            for view, name, arch in framed_properties(self.layout, self.framing)
            for c in archetype_columns(f"{view.blueprint_path()}/{name}", arch)
        ]
        stream.send_chunks([*self._chunks, *chunks_of(cols, index=BLUEPRINT_INDEX)])


def tab_names(model_names: Sequence[str] = (), weight_models: Sequence[str] = ()) -> list[str]:
    """The titles of the right-hand tabs, in order (as `blueprint` builds them)."""
    return [
        "velocity",
        *(["residuals"] if model_names else []),
        "strides",
        *(f"{model_label(m)} branches" for m in weight_models),
        "summary",
    ]
