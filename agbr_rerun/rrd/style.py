"""How each source looks in a recording: one colour, display name and line width per model (the report's
palette, `config.MODEL_COLORS`), the truth drawn as a thick neutral line, and the colours of mixture
components. Every entity of one source gets its style from here, so a model has one colour in every view."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import MODEL_COLORS, MODEL_LABELS

#: the truth in the viewer. The report's figures draw it black (`REFERENCE_COLORS["truth"]`, for white
#: paper); the viewer has a dark and a light theme (the web viewer follows the browser's), and black
#: vanishes on the dark one, so recordings use a mid grey that reads on both
TRUTH_COLOR = "#8c8c8c"
TRUTH_WIDTH = 3.0  # UI points; the truth is drawn under the models and thicker than them
MODEL_WIDTH = 1.5
#: colours for model names outside `config.MODEL_NAMES` (tab10's remaining hues, then they repeat)
EXTRA_COLORS = ("#8c564b", "#e377c2", "#bcbd22", "#17becf", "#9467bd")


@dataclass(frozen=True)
class Style:
    """Display name, colour (RGBA uint8) and line width (UI points) of one source."""

    label: str
    color: tuple[int, int, int, int]
    width: float


def rgba(hex_color: str, alpha: int = 255) -> tuple[int, int, int, int]:
    """'#rrggbb' → (r, g, b, alpha)."""
    h = hex_color.lstrip("#")
    return int(h[0:2], 16), int(h[2:4], 16), int(h[4:6], 16), alpha


def family(name: str) -> str:
    """Model family of a display name: 'agbr', 'agbr:paper', 'agbr_2' → 'agbr' (unknown names unchanged)."""
    base = name.split(":", 1)[0]
    if base not in MODEL_COLORS and "_" in base and base.rsplit("_", 1)[0] in MODEL_COLORS:
        base = base.rsplit("_", 1)[0]
    return base


def model_label(name: str) -> str:
    """Readable name: 'agbr' → 'A-GBR', 'agbr:paper' → 'A-GBR (paper)', 'agbr_2' → 'A-GBR 2'."""
    fam = family(name)
    label = MODEL_LABELS.get(fam, fam)
    rest = name[len(fam) :]
    if rest.startswith(":"):
        return f"{label} ({rest[1:]})"
    if rest.startswith("_"):
        return f"{label} {rest[1:]}"
    return label + rest


def styles(model_names: list[str] | tuple[str, ...]) -> dict[str, Style]:
    """Style of "truth" and of every model in `model_names`. A model of a known family takes the family's
    colour (a second model of one family gets the next unused extra colour, so no two share one)."""
    out = {"truth": Style("truth", rgba(TRUTH_COLOR), TRUTH_WIDTH)}
    used: set[str] = set()
    extra = iter(EXTRA_COLORS * (1 + len(model_names) // len(EXTRA_COLORS)))
    for n in model_names:
        c = MODEL_COLORS.get(family(n))
        if c is None or c in used:
            c = next(extra)
        used.add(c)
        out[n] = Style(model_label(n), rgba(c), MODEL_WIDTH)
    return out


def truth_style(name: str) -> Style:
    """Style of the truth entity `name` ("truth" or "truth_<model>" for a second stride segmentation)."""
    base = Style("truth", rgba(TRUTH_COLOR), TRUTH_WIDTH)
    if name == "truth":
        return base
    return Style(f"truth ({model_label(name.removeprefix('truth_'))} strides)", base.color, base.width)


def component_colors(K: int) -> np.ndarray:
    """(K, 4) uint8 distinct colours for mixture components k00..k{K-1}: hues around the circle in steps
    of about a third of the circle (neighbouring components differ), alternating two lightness levels."""
    k = np.arange(K)
    step = next(s for s in (7, 5, 3, 11, 13, 1) if math.gcd(s, max(K, 1)) == 1)
    hue = ((k * step) % max(K, 1)) / max(K, 1)
    light = np.where(k % 2 == 0, 0.62, 0.48)
    sat = 0.75
    # HSL → RGB, vectorised
    c = (1 - np.abs(2 * light - 1)) * sat
    h6 = hue * 6
    x = c * (1 - np.abs(h6 % 2 - 1))
    zero = np.zeros(K)
    sector = np.floor(h6).astype(int) % 6
    r = np.choose(sector, [c, x, zero, zero, x, c])
    g = np.choose(sector, [x, c, c, x, zero, zero])
    b = np.choose(sector, [zero, zero, x, c, c, x])
    m = light - c / 2
    rgb = np.column_stack([r + m, g + m, b + m])
    return np.column_stack([np.round(rgb * 255), np.full(K, 255)]).astype(np.uint8)


def component_names(K: int) -> list[str]:
    """'k00', 'k01', ... (three digits from K > 100)."""
    width = max(2, len(str(K - 1)))
    return [f"k{k:0{width}d}" for k in range(K)]
