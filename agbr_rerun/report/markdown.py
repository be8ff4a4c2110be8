"""`report.md`: the report's text, embedding every figure with its caption and a link to its data."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..experiments.tables import markdown_table
from .evaluation import EVALUATION_FILE


@dataclass
class ReportFigure:
    """One figure of the report: PNG path, data path (CSV/JSON), section and caption."""

    name: str
    png: Path
    data: Path
    section: str
    caption: str


def report_markdown(summary: Mapping, figs: Sequence[ReportFigure], no_eval: bool) -> str:
    """The markdown of `report.md`: a header naming the run, then per section its figures (the Loss
    section also has the loss table); `no_eval` says that only the loss figure could be drawn."""
    run = (
        f"Recordings: `{summary.get('recordings', '?')}`; quick run: {summary.get('quick', '?')}; "
        f"variant selection: {summary.get('select', '?')}."
    )
    lines = ["# agbr evaluation report", "", run, ""]
    if no_eval:
        lines += [
            (
                f"Only the loss table is drawn: no `{EVALUATION_FILE}` was found beside the summary "
                "(it holds the per-stride and per-frame arrays the other figures need)."
            ),
            "",
        ]
    section = None
    for f in figs:
        if f.section != section:
            section = f.section
            lines += [f"## {section}", ""]
            if section == "Loss":
                lines += [markdown_table(summary), ""]
        lines += [f"![{f.name}]({f.png.name})", "", f"*{f.caption}* Data: [`{f.data.name}`]({f.data.name}).", ""]
    return "\n".join(lines)
