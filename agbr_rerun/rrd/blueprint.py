"""The default layout of an annotated recording (docs/viewer.md): views, tabs and what each shows."""
from __future__ import annotations

import functools
from collections.abc import Sequence

import rerun.blueprint as rrb

COORDS_V = ("vx", "vy", "omega")
COORDS_D = ("x", "y", "theta")


def prefixed(prefix: str, path: str) -> str:
    """Entity `path` under an optional `prefix` (the importer's `--entity-path-prefix`)."""
    return (prefix.rstrip("/") + path) if prefix else path


def blueprint(model_names: Sequence[str] = (), weight_models: Sequence[str] = (), *, prefix: str = "") -> rrb.Blueprint:
    """3D view (markers, body, current stride's paths), all strides' paths, velocity / per-stride /
    residual plots, branch weights per model, and the summary."""
    P = lambda s: prefixed(prefix, s)  # noqa: E731
    all_time = [rrb.VisibleTimeRange(t, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative())
                for t in ("stride", "frame", "time")]
    # query expressions support `/**` only as a suffix, so every series is listed explicitly
    def series(root: str, sources: Sequence[str], c: str, title: str):
        return rrb.TimeSeriesView(origin=P(root), contents=[f"+ $origin/{s}/{c}" for s in sources], name=f"{title} {c}")

    sources = ["truth", *model_names]
    plots = [series("/velocity", sources, c, "velocity") for c in COORDS_V]
    strides = [series("/stride", sources, c, "stride") for c in COORDS_D]
    resid = [series("/residual", model_names, c, "residual") for c in COORDS_D]
    branch = [rrb.Vertical(rrb.TimeSeriesView(origin=P(f"/branch/{m}/weights"), name=f"{m} weights"),
                           rrb.TimeSeriesView(origin=P(f"/branch/{m}"), contents=["$origin/dominant", "$origin/entropy"],
                                              name=f"{m} dominant / entropy"),
                           name=f"{m} branches")
              for m in weight_models]
    spatial = rrb.Vertical(
        rrb.Spatial3DView(origin=P("/world"), name="3D (current stride)"),
        rrb.Spatial3DView(origin=P("/world"), contents=["$origin/path/**", "$origin/body/**"],
                          name="paths (all strides)", time_ranges=all_time),
    )
    right = rrb.Tabs(
        rrb.Vertical(*plots, name="velocity"),
        *([rrb.Vertical(*resid, name="residuals")] if model_names else []),
        rrb.Vertical(*strides, name="strides"),
        *branch,
        rrb.TextDocumentView(origin=P("/summary"), name="summary"),
    )
    return rrb.Blueprint(rrb.Horizontal(spatial, right, column_shares=[1, 1]), collapse_panels=False)


@functools.lru_cache(maxsize=8)
def shared_blueprint(model_names: tuple[str, ...], weight_models: tuple[str, ...]) -> rrb.Blueprint:
    # a batch of files with the same models shares one (never mutated) blueprint: building it is ~0.6 ms
    return blueprint(model_names, weight_models)


