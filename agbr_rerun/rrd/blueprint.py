"""The default layout of an annotated recording (docs/viewer.md): views, tabs, what each shows, its time
window and its camera."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import rerun.blueprint as rrb

from .style import model_label

COORDS_V = ("vx", "vy", "omega")
COORDS_D = ("x", "y", "theta")
UNITS = {"vx": "m/s", "vy": "m/s", "omega": "rad/s", "x": "m", "y": "m", "theta": "rad"}
TIMELINES = ("time", "frame")
#: the time-series window around the cursor, in strides: this many before it and `WINDOW_AFTER` after
WINDOW_BEFORE, WINDOW_AFTER = 2.0, 1.0
DEFAULT_STRIDE_S = 1.0  # when a recording has no strides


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
    # the default vertical field of view is about 55°: a height of ~1 size shows the whole path
    return rrb.EyeControls3D(
        kind=rrb.Eye3DKind.Orbital,
        position=(cx, cy - 1e-3 * size, f.height + 0.8 * size),
        look_target=(cx, cy, f.height),
        eye_up=(0.0, 1.0, 0.0),
    )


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
    P = lambda s: prefixed(prefix, s)  # noqa: E731
    f = framing or Framing()
    window, whole = cursor_window(f), everything()

    def series(root: str, sources: Sequence[str], c: str, title: str, ranges):
        return rrb.TimeSeriesView(
            origin=P(root),
            contents=[f"+ $origin/{s}/{c}" for s in sources],
            name=f"{title} {c} ({UNITS[c]})",
            time_ranges=ranges,
            plot_legend=rrb.PlotLegend(corner="RightTop", visible=True),
        )

    sources = ["truth", *model_names]
    plots = [series("/velocity", sources, c, "velocity", window) for c in COORDS_V]
    strides = [series("/stride", sources, c, "stride", whole) for c in COORDS_D]
    resid = [series("/residual", model_names, c, "residual", whole) for c in COORDS_D]
    branch = []
    for m in weight_models:
        root, label = P(f"/branch/{m}"), model_label(m)
        branch.append(
            rrb.Vertical(
                rrb.TimeSeriesView(
                    origin=f"{root}/weights",
                    name=f"{label} branch weights (current strides)",
                    time_ranges=window,
                    axis_y=rrb.ScalarAxis(range=(0.0, 1.0)),
                    plot_legend=rrb.PlotLegend(corner="RightTop", visible=True),
                ),
                rrb.TimeSeriesView(
                    origin=f"{root}/stride_mean",
                    name=f"{label} mean weight per stride (all strides)",
                    time_ranges=whole,
                    axis_y=rrb.ScalarAxis(range=(0.0, 1.0)),
                    plot_legend=rrb.PlotLegend(visible=False),
                ),
                rrb.Horizontal(
                    rrb.TimeSeriesView(
                        origin=f"{root}/dominant",
                        name=f"{label} dominant branch",
                        time_ranges=window,
                        plot_legend=rrb.PlotLegend(visible=False),
                    ),
                    rrb.TimeSeriesView(
                        origin=f"{root}/entropy",
                        name=f"{label} weight entropy (nats)",
                        time_ranges=window,
                        plot_legend=rrb.PlotLegend(visible=False),
                    ),
                ),
                row_shares=[3, 2, 2],
                name=f"{label} branches",
            )
        )
    spatial = rrb.Vertical(
        # seen from the body frame: the robot stays in the middle of the view while it walks
        rrb.Spatial3DView(
            origin=P("/world/body"), contents=[P("/world/**")], name="3D (current stride)", eye_controls=body_camera(f)
        )
        if f.body_start is not None
        else rrb.Spatial3DView(origin=P("/world"), name="3D (current stride)"),
        rrb.Spatial3DView(
            origin=P("/world"),
            name="paths (all strides, from above)",
            contents=["$origin/path/**", "$origin/uncertainty/**", "$origin/stride_start/**", "$origin/body/**"],
            time_ranges=up_to_cursor(),
            eye_controls=top_down_camera(f),
        ),
        rrb.Spatial2DView(origin=P("/legend"), name="legend"),
        row_shares=[5, 5, 1],
    )
    tabs = [
        rrb.Vertical(*plots, name="velocity"),
        *([rrb.Vertical(*resid, name="residuals")] if model_names else []),
        rrb.Vertical(*strides, name="strides"),
        *branch,
        rrb.TextDocumentView(origin=P("/summary"), name="summary"),
    ]
    right = rrb.Tabs(*tabs, active_tab=active_tab)
    # the views get the width of the window; the time panel stays, to move the cursor
    return rrb.Blueprint(
        rrb.Horizontal(spatial, right, column_shares=[1, 1]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="time", state="expanded"),
    )


def tab_names(model_names: Sequence[str] = (), weight_models: Sequence[str] = ()) -> list[str]:
    """The titles of the right-hand tabs, in order (as `blueprint` builds them)."""
    return [
        "velocity",
        *(["residuals"] if model_names else []),
        "strides",
        *(f"{model_label(m)} branches" for m in weight_models),
        "summary",
    ]
