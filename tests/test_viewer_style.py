"""rrd.style and rrd.summary: one look per source, readable names, distinct component colours, and a
summary panel whose tables and parameters stay short."""

from __future__ import annotations

import numpy as np
import pytest

from agbr_rerun.config import MODEL_COLORS, MODEL_LABELS
from agbr_rerun.rrd.style import component_colors, component_names, model_label, rgba, styles
from agbr_rerun.rrd.summary import loss_table, short


def test_each_model_has_the_report_colour_and_label():
    st = styles(["phase", "geometric", "gbr", "agbr"])
    for m in MODEL_COLORS:
        assert st[m].color == rgba(MODEL_COLORS[m]) and st[m].label == MODEL_LABELS[m]
    assert st["truth"].width > max(s.width for k, s in st.items() if k != "truth")
    # a variant of a family keeps the family's name; a second model of one family gets its own colour
    two = styles(["agbr", "agbr:paper", "agbr_2"])
    assert [two[m].label for m in ("agbr", "agbr:paper", "agbr_2")] == ["A-GBR", "A-GBR (paper)", "A-GBR 2"]
    assert len({two[m].color for m in ("agbr", "agbr:paper", "agbr_2")}) == 3
    assert two["agbr"].color == rgba(MODEL_COLORS["agbr"])
    assert model_label("mystery") == "mystery"


@pytest.mark.parametrize("K", [4, 20, 35, 60])
def test_component_colours_are_distinct(K):
    c = component_colors(K)
    assert c.shape == (K, 4) and c.dtype == np.uint8
    assert len({tuple(x) for x in c}) == K
    # neighbouring components are far apart in colour (≥ 50 of 255 in some channel)
    assert (np.abs(np.diff(c[:, :3].astype(int), axis=0)).max(axis=1) >= 50).all()
    names = component_names(K)
    assert names[0] == "k00" and names[-1] == f"k{K - 1:02d}" and len(set(names)) == K


def test_parameters_in_short_form():
    assert short([0.123456789] * 12) == "[12 values]"
    assert short((1, 2.5, "x")) == "[1, 2.5, x]"
    assert short(np.arange(6.0).reshape(2, 3)) == "[6 values]"
    assert short(0.000123456) == "0.0001235" and short(True) == "True" and short(None) == "None"
    assert len(short("a" * 300)) == 40
    assert short({"gamma": 1.0, "scale": list(range(9))}) == "{gamma: 1, scale: [9 values]}"


def test_loss_table_shows_ci_and_coverage_when_present():
    plain = [{"model": "agbr", "loss": 1.234, "rms_x": 0.01, "rms_y": 0.02, "rms_theta": 0.03, "n_strides": 20}]
    lines = loss_table(plain)
    assert lines[0] == "| model | loss | RMS x (m) | RMS y (m) | RMS θ (rad) | strides |"
    assert lines[2] == "| A-GBR | 1.234 | 0.010 | 0.020 | 0.030 | 20 |"
    rich = [
        {**plain[0], "loss_ci": (1.1, 1.4), "coverage_90_x": 0.874, "coverage_50_x": 0.5},
        {"model": "phase", "loss": 4.0, "rms_x": 0.1, "rms_y": 0.2, "rms_theta": 0.3, "n_strides": 20},
    ]
    lines = loss_table(rich)
    assert lines[0] == (
        "| model | loss | loss 95 % CI | RMS x (m) | RMS y (m) | RMS θ (rad) | coverage 50 x | "
        "coverage 90 x | strides |"
    )
    assert lines[2] == "| A-GBR | 1.234 | [1.100, 1.400] | 0.010 | 0.020 | 0.030 | 50 % | 87 % | 20 |"
    assert lines[3] == "| Phase | 4.000 | – | 0.100 | 0.200 | 0.300 | – | – | 20 |"
