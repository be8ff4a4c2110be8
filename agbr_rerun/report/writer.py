"""`write_report`: every figure as PNG with its data (CSV or JSON), `report.md` and the figure index
`report.json`, all written atomically."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

from matplotlib.figure import Figure

from ..atomic import atomic_open, atomic_path
from ..errors import MocapFormatError
from .evaluation import json_default, resolve_source
from .figures import (
    branching_figure,
    calibration_figure,
    distribution_figure,
    loss_figure,
    motility_figure,
    runner_residual_figure,
    runner_stride_length_figure,
    trajectory_figure,
)
from .markdown import ReportFigure, report_markdown


def _save_png(fig: Figure, path: Path, dpi: int) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)


def _save_json(obj, path: Path) -> None:
    with atomic_open(path, "w", encoding="utf-8") as fh:
        json.dump(obj, fh, default=json_default)


def _save_csv(rows: Sequence[dict], path: Path) -> None:
    import polars as pl

    with atomic_open(path, "wb") as fh:
        pl.DataFrame(list(rows), infer_schema_length=None).write_csv(fh)


def _branching_caption(params: dict) -> str:
    return (
        f"The paper's illustrative example y² = (x−1)²(x+1)² (σ = {params['sigma']:g}, {params['n']} samples, "
        f"K = {params['n_components']}): GBR fed its own previous output follows the branch it starts on; "
        "classic GMR averages the two branches."
    )


def write_report(
    source,
    out_dir: str | os.PathLike[str],
    *,
    max_trials: int = 2,
    n_strides: int = 6,
    dpi: int = 110,
    branching: bool = True,
) -> list[ReportFigure]:
    """Draw every figure into `out_dir` (PNG + its data as CSV/JSON) and write `out_dir/report.md` and
    `out_dir/report.json` (the figure index). `source`: see `evaluation.resolve_source`. The branching
    example is drawn when the evaluation carries its data and `branching` is set; without an evaluation
    only the loss figure is drawn (the report says so). Returns the figures."""
    runner = runner_summary(source)
    if runner is not None:
        return write_runner_report(runner, out_dir, dpi=dpi)
    summary, ev = resolve_source(source)
    out = Path(out_dir)
    figs: list[ReportFigure] = []

    def add(name, fig_data, ext, section, caption):
        fig, data = fig_data
        png, dpath = out / f"{name}.png", out / f"{name}.{ext}"
        _save_png(fig, png, dpi)
        (_save_csv if ext == "csv" else _save_json)(data, dpath)
        figs.append(ReportFigure(name, png, dpath, section, caption))

    sets = list(ev.sets.values()) if ev is not None else []
    for es in sets:
        add(
            f"trajectories_{es.experiment}_{es.test_set}",
            trajectory_figure(es, max_trials, n_strides),
            "csv",
            "Trajectories",
            f"{es.experiment}, test set {es.test_set}: measured body path over {n_strides} consecutive strides "
            "(thick black, triangles at every stride start, i.e. the same phase of each cycle) and each model's "
            "stride-by-stride prediction chained from the measured start (each stride's free-running path "
            "begins where the model's previous stride ended; open markers at the predicted stride ends); "
            f"first {min(max_trials, len(es.trials))} of {len(es.trials)} test trials. The CSV has one row per "
            "model and stride: displacements, the end pose from the measured start and the chained pose.",
        )
    for es in sets:
        add(
            f"distributions_{es.experiment}_{es.test_set}",
            distribution_figure(es),
            "json",
            "Per-stride distributions",
            f"{es.experiment}, test set {es.test_set}: gaussian_kde densities (Scott's rule) of the per-stride "
            "displacement x, y, θ in the stride-start frame — truth grey, models in colour (top) — and of each "
            "model's residual next to the truth minus its mean, the spread a model must beat (bottom). θ: ticks "
            "are the observed values (truth first row, then each model), dashed lines the medians, the bar the "
            "truth's kernel width.",
        )
    add(
        "loss",
        loss_figure(summary),
        "csv",
        "Loss",
        "Per-stride loss Σ_c RMS(residual_c)/(√2·std(truth_c)) per experiment, test set and model (bars); the "
        "references as lines: the fair training mean stride (solid) and per-stride ridge (dash-dot), which see "
        "only training strides, and two that use test data: the test-set mean (dashed, 3/√2 ≈ 2.12 by "
        "construction) and the oracle (dotted: the true motility map, the measurement-noise floor).",
    )
    cal = calibration_figure(summary, sets)
    if cal is not None:
        add(
            "calibration",
            cal,
            "json",
            "Calibration",
            "Coverage of the nominal 50 % (top) and 90 % (bottom) central intervals pred ± z·σ of each stride's "
            "displacement, per coordinate and model (σ from the propagated predictive covariance, `disp_cov`); "
            "one column per set: held-out strides of the training condition where the run computed them, then "
            "every extrapolation test set. Dashed: the nominal level; grey: ±5 points of it.",
        )
    example = ev.examples.get("branching") if ev is not None else None
    if branching and example is not None:
        add("branching", branching_figure(example), "json", "Branching example", _branching_caption(example["params"]))
    for es in sets:
        fd = motility_figure(es)
        if fd is not None:
            add(
                f"motility_{es.experiment}_{es.test_set}",
                fd,
                "json",
                "Motility map vs truth",
                f"{es.experiment}, test set {es.test_set}: one-step v_b predicted from observed shape, shape "
                "velocity and previous v_b vs the simulator's true v_b on every test frame; panel titles give "
                "RMS error / std of the truth (the summary's map error).",
            )
    with atomic_open(out / "report.md", "w", encoding="utf-8") as fh:
        fh.write(report_markdown(summary, figs, ev is None))
    _save_json(
        [
            {"name": f.name, "png": f.png.name, "data": f.data.name, "section": f.section, "caption": f.caption}
            for f in figs
        ],
        out / "report.json",
    )
    return figs


def runner_summary(source) -> dict | None:
    """The real runner's summary (`experiments.real_runner`) when `source` is one (a dict or a JSON file
    with `test_speeds` and `strides`), else None."""
    if isinstance(source, dict):
        obj = source
    elif isinstance(source, (str, os.PathLike)) and Path(source).suffix == ".json" and Path(source).is_file():
        try:
            obj = json.loads(Path(source).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return None  # resolve_source names the problem
    else:
        return None
    if not isinstance(obj, dict) or "test_speeds" not in obj:
        return None
    if not isinstance(obj.get("strides"), dict) or obj.get("train") not in obj["strides"]:
        raise MocapFormatError(
            str(source) if not isinstance(source, dict) else "runner summary",
            "a real-runner summary without per-stride numbers (`strides`): rerun experiments.real_runner",
        )
    return obj


def write_runner_report(summary: dict, out_dir: str | os.PathLike[str], *, dpi: int = 110) -> list[ReportFigure]:
    """The real runner's figures (stride length predicted vs true, per-stride residuals) with their data,
    `report.md` (the runner's tables and the figures) and `report.json` in `out_dir`."""
    from ..experiments.real_runner import table

    out = Path(out_dir)
    figs: list[ReportFigure] = []
    train, tests = summary["train"], " and ".join(f"{s}" for s in summary["tests"])
    for name, draw, section, caption in (
        (
            "runner_stride_length",
            runner_stride_length_figure,
            "Stride length",
            f"Each stride's predicted vs measured stride length |(x, y)|, trained at {train} m/s and tested at "
            f"{tests} m/s, one panel per model (big markers: the means per speed); black: identity; brown: the "
            "training mean stride length, what a model that ignores speed predicts. Titles: the fraction of the "
            "speed change captured with its 95 % stride-block bootstrap interval.",
        ),
        (
            "runner_residuals",
            runner_residual_figure,
            "Per-stride residuals",
            "Per-stride residuals (prediction − measured displacement in the stride-start frame) of x, y, θ "
            "against the stride's start time at each speed; the training mean stride (the fair reference) "
            "dashed. The training trial's residuals are in-sample.",
        ),
    ):
        fig, data = draw(summary)
        png, dpath = out / f"{name}.png", out / f"{name}.json"
        _save_png(fig, png, dpi)
        _save_json(data, dpath)
        figs.append(ReportFigure(name, png, dpath, section, caption))
    lines = ["# Real runner", "", f"Data: `{summary.get('data', '?')}`.", "", table(summary), ""]
    section = None
    for f in figs:
        if f.section != section:
            section = f.section
            lines += [f"## {section}", ""]
        lines += [f"![{f.name}]({f.png.name})", "", f"*{f.caption}* Data: [`{f.data.name}`]({f.data.name}).", ""]
    with atomic_open(out / "report.md", "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines))
    _save_json(
        [
            {"name": f.name, "png": f.png.name, "data": f.data.name, "section": f.section, "caption": f.caption}
            for f in figs
        ],
        out / "report.json",
    )
    return figs
