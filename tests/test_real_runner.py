"""The real runner experiment and the real-file smoke checks (`agbr fit`, `agbr annotate` on C3D and TRC).

The files are read from ../shared/data (never copied); without it these tests are skipped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _env import run_agbr

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
GAIT = DATA / "gait"
needs_gait = pytest.mark.skipif(
    not (GAIT / "fukuchi_RBDS0041_runT35.txt").exists(), reason=f"the public gait data are not at {GAIT}"
)


@pytest.fixture(scope="module")
def runner():
    from agbr_rerun.experiments.real_runner import run_real_runner

    # the fast rows; the mixture rows are the script's (docs/real-data.md has their numbers)
    return run_real_runner(GAIT, rows=["geometric"])


@needs_gait
def test_belt_and_phase_quality(runner):
    # the data README: belts 2.53 / 3.53 / 4.50 m/s (stance foot), ~38–42 strides per 30 s trial
    for speed, belt in (("2.5", 2.53), ("3.5", 3.53), ("4.5", 4.50)):
        t = runner["trials"][speed]
        assert t["belt"]["axis"] == "x" and abs(abs(t["belt"]["speed"]) - belt) < 0.1, t["belt"]
        assert 36 <= t["strides"] <= 44 and t["stride_duration_cv"] < 0.05
    # faster running: shorter strides in time, longer in space
    d = [runner["trials"][s]["stride_duration_s"] for s in ("2.5", "3.5", "4.5")]
    length = [runner["trials"][s]["stride_length_true"] for s in ("2.5", "3.5", "4.5")]
    assert d[0] > d[1] > d[2] and length[0] < length[1] < length[2]
    # stride length ≈ belt speed × stride duration
    for s in ("2.5", "3.5", "4.5"):
        t = runner["trials"][s]
        assert abs(t["stride_length_true"] - abs(t["belt"]["speed"]) * t["stride_duration_s"]) < 0.1


@needs_gait
def test_fraction_captured_is_the_stated_ratio(runner):
    base = runner["train_stride_length"]
    for s in runner["tests"]:
        for r in runner["test_speeds"][s].values():
            assert np.isclose(r["captured"], (r["stride_length_pred"] - base) / (r["stride_length_true"] - base))
        # the training mean stride predicts the training stride: it captures nothing of the change
        assert abs(runner["test_speeds"][s]["training mean"]["captured"]) < 0.05


@needs_gait
@pytest.mark.parametrize("name", ["fukuchi2018_WBDS01_walkT01.c3d", "opensim_subject02_running.trc"])
def test_fit_and_annotate_real_files(name, tmp_path):
    path = GAIT / name
    model = tmp_path / "m.npz"
    fit = run_agbr("fit", path, "--model", "geometric", "--treadmill", "auto", "-o", model)
    # both files work (the walk: 8 pelvis/hip markers as the most rigid cluster; the TRC: R.ASIS, L.ASIS,
    # V.Sacral), so both must fit; a file that could not would end with one line and exit status 2
    assert fit.returncode == 0 and "Traceback" not in fit.stderr, fit.stderr
    assert fit.stdout.count("body: ") == 1, fit.stdout
    ann = run_agbr("annotate", path, "--model", model, "-o", tmp_path / "rrd")
    assert ann.returncode == 0 and "Traceback" not in ann.stderr, ann.stderr
    rrds = list((tmp_path / "rrd").glob("*.rrd"))
    assert len(rrds) == 1 and rrds[0].stat().st_size > 10_000
