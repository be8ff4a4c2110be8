"""The summary panel of a recording (`/summary`, markdown): the loss table of this trial (with confidence
intervals and interval coverage when the loss rows carry them), each model's parameters in a short form,
and the data's provenance."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..trial import Trial
from .style import model_label

#: loss-row keys shown as columns when present: key → (header, kind)
OPTIONAL_COLUMNS = {"loss_ci": ("loss 95 % CI", "interval"), "loss_se": ("± SE", "number")}
MAX_TEXT = 40


def short(v: Any) -> str:
    """A parameter value in a few characters: numbers to 4 significant digits, sequences longer than three
    as their length, long strings cut."""
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.4g}"
    if isinstance(v, (list, tuple, np.ndarray)):
        a = np.asarray(v, dtype=object).ravel()
        if a.size <= 3 and all(isinstance(x, (bool, int, float, str, np.number, type(None))) for x in a):
            return "[" + ", ".join(short(x) for x in a) + "]"
        return f"[{a.size} values]"
    if isinstance(v, Mapping):
        text = "{" + ", ".join(f"{k}: {short(x)}" for k, x in v.items()) + "}"
    else:
        text = str(v)
    return text if len(text) <= MAX_TEXT else text[: MAX_TEXT - 1] + "…"


def _number(v: Any) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{float(v):.3f}"


def _cell(v: Any, kind: str) -> str:
    if kind == "interval":
        lo, hi = v
        return f"[{_number(lo)}, {_number(hi)}]"
    if kind == "percent":
        return "–" if v is None or not math.isfinite(float(v)) else f"{100 * float(v):.0f} %"
    return _number(v)


def loss_columns(losses: Sequence[Mapping[str, Any]]) -> list[tuple[str, str, str]]:
    """(key, header, kind) of the table's columns: loss, the optional CI / SE, RMS per coordinate, every
    `coverage*` key of the rows (as percentages, e.g. `coverage_90_x`), and the number of strides."""
    keys = {k for r in losses for k in r}
    cols = [("loss", "loss", "number")]
    cols += [(k, h, kind) for k, (h, kind) in OPTIONAL_COLUMNS.items() if k in keys]
    cols += [("rms_x", "RMS x (m)", "number"), ("rms_y", "RMS y (m)", "number"), ("rms_theta", "RMS θ (rad)", "number")]
    cov = sorted(k for k in keys if k.startswith("coverage"))
    cols += [(k, k.replace("coverage_", "coverage ").replace("_", " "), "percent") for k in cov]
    return cols


def loss_table(losses: Sequence[Mapping[str, Any]]) -> list[str]:
    """Markdown lines of the per-model loss table."""
    cols = loss_columns(losses)
    head = "| model | " + " | ".join(h for _, h, _ in cols) + " | strides |"
    lines = [head, "|---|" + "---|" * (len(cols) + 1)]
    for r in losses:
        cells = [_cell(r[k], kind) if k in r else "–" for k, _, kind in cols]
        lines.append(f"| {model_label(str(r['model']))} | " + " | ".join(cells) + f" | {r.get('n_strides', '–')} |")
    return lines


def summary_markdown(trial: Trial, losses: Sequence[Mapping[str, Any]], params: Mapping[str, Mapping[str, Any]]) -> str:
    """Markdown: per-model loss table, model parameters (short form) and the trial's provenance."""
    from .._version import __version__

    src = trial.source or {}
    lines = [
        f"# {Path(str(trial.export_path or 'trial')).name}",
        "",
        "## Loss per model (this trial)",
        "",
        "Loss = Σ_c RMS(residual_c) / (√2 · std(truth_c)); 0 perfect, ≈ 2.12 predicting the mean, → 3 random.",
        "",
    ]
    lines += loss_table(losses) if losses else ["(no model)"]
    lines += ["", "## Models", ""]
    for name, p in params.items():
        text = ", ".join(f"`{k}={short(v)}`" for k, v in p.items()) or "(no parameters exposed)"
        lines.append(f"- **{model_label(name)}** (`{name}`): {text}")
    header = src.get("header") or {}
    lines += [
        "",
        "## Data",
        "",
        f"- source: `{src.get('path', '?')}` ({src.get('format', '?')})",
        f"- {trial.n_frames} frames at {trial.rate:g} Hz, {len(trial.marker_names)} markers, "
        f"bodies: {', '.join(trial.bodies) or 'none'}",
        f"- conditions: `{json.dumps(trial.conditions, sort_keys=True)}`",
    ]
    if header:
        lines.append("- header: " + ", ".join(f"`{k}`: {short(v)}" for k, v in list(header.items())[:12]))
    lines.append(f"- written by agbr-rerun {__version__}")
    return "\n".join(lines) + "\n"
