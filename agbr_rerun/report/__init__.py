"""Figures and a markdown report from an evaluation (`agbr report`, the end of `agbr demo`).

`evaluation`: the evaluation file (`evaluation.npz`: every test trial's predictions, true v_b and the
illustrative examples' figure data, beside the summary JSON); `data`: the numbers each figure is drawn
from; `figures`: the figures (matplotlib's object API on the Agg canvas: no display, no pyplot, the global
backend is left alone); `markdown`: the text of `report.md`; `writer`: `write_report`, which saves each
figure with its data (CSV or JSON) and writes `report.md` embedding them with captions.

May import: atomic, config, errors, evaluate, npz, pipeline (TrialPrediction), se2, experiments.tables
(the loss table). Never the simulator (`synth`) or the examples: everything it draws is in the
evaluation file.
"""

from __future__ import annotations

from .data import (
    calibration_data,
    chained_paths,
    distribution_data,
    loss_rows,
    motility_data,
    stride_table,
    stride_window,
)
from .evaluation import (
    EVALUATION_FILE,
    FORMAT_VERSION,
    EvalSet,
    Evaluation,
    experiment_summary,
    json_default,
    resolve_source,
    save_evaluation,
)
from .figures import (
    COLORS,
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
from .writer import runner_summary, write_report, write_runner_report

__all__ = [
    "COLORS",
    "EVALUATION_FILE",
    "FORMAT_VERSION",
    "EvalSet",
    "Evaluation",
    "ReportFigure",
    "branching_figure",
    "calibration_data",
    "calibration_figure",
    "chained_paths",
    "distribution_data",
    "distribution_figure",
    "experiment_summary",
    "json_default",
    "loss_figure",
    "loss_rows",
    "motility_data",
    "motility_figure",
    "report_markdown",
    "resolve_source",
    "runner_residual_figure",
    "runner_stride_length_figure",
    "runner_summary",
    "save_evaluation",
    "stride_table",
    "stride_window",
    "trajectory_figure",
    "write_report",
    "write_runner_report",
]
