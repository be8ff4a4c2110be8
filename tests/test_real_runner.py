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

    # the fast rows; the mixture rows are the script's and tests/test_results.py's
    return run_real_runner(GAIT, rows=["phase", "geometric"], random_states=[0], n_boot=400)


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
        assert abs(runner["test_speeds"][s]["train_mean"]["captured"]) < 0.05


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


@needs_gait
def test_bootstrap_intervals_and_paired_differences(runner):
    from agbr_rerun.evaluate import stride_loss
    from agbr_rerun.experiments.real_runner import block_indices, bootstrap_speed

    base = runner["train_stride_length"]
    for s in runner["tests"]:
        for name, r in runner["test_speeds"][s].items():
            lo, hi = r["loss_ci"]
            assert lo < r["loss"] < hi, (s, name, r)
            clo, chi = r["captured_ci"]
            assert clo <= r["captured"] <= chi
        # the per-stride numbers are the table's: the loss recomputed from them
        st = runner["strides"][s]
        T = np.asarray(st["geometric"]["true"])
        for name in ("phase", "geometric", "train_mean", "ridge"):
            P = np.asarray(st[name]["pred"])
            assert np.allclose(np.asarray(st[name]["true"]), T)
            assert stride_loss(P, T) == pytest.approx(runner["test_speeds"][s][name]["loss"], rel=1e-12)
        # a difference of a row with itself is exactly 0 in every resample
        P = {n: np.asarray(st[n]["pred"]) for n in ("geometric", "train_mean")}
        P["agbr"] = P["geometric"]
        d = bootstrap_speed(P, T, base, n_boot=200)["differences"]["agbr − geometric"]
        assert d["loss"] == 0 and d["loss_ci"] == [0.0, 0.0] and d["captured_ci"] == [0.0, 0.0]
        # Geometric is worse than the training mean stride at both speeds, the interval excludes 0
        d = bootstrap_speed(P, T, base, n_boot=400)["differences"]["agbr − train_mean"]
        assert d["loss_ci"][0] > 0
    idx = block_indices(12, 5, 50, np.random.default_rng(0))
    assert idx.shape == (50, 12) and idx.min() >= 0 and idx.max() <= 11
    # blocks of 5 consecutive strides: within a block each index is the previous + 1
    assert (np.diff(idx[:, :5], axis=1) == 1).all() and (np.diff(idx[:, 5:10], axis=1) == 1).all()


@needs_gait
def test_runner_report_figures(runner, tmp_path):
    import json

    (tmp_path / "runner.json").write_text(json.dumps(runner))
    res = run_agbr("report", tmp_path / "runner.json", "-o", tmp_path / "rep")
    assert res.returncode == 0 and "wrote 2 figures" in res.stdout, res.stderr
    index = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert [f["name"] for f in index] == ["runner_stride_length", "runner_residuals"]
    for f in index:
        assert (tmp_path / "rep" / f["png"]).stat().st_size > 30_000
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| 2.5 m/s | Geometric |" in md and "runner_residuals.png" in md
    lengths = json.loads((tmp_path / "rep" / "runner_stride_length.json").read_text())
    for s in ("2.5", "3.5", "4.5"):
        true = np.hypot(*np.asarray(runner["strides"][s]["geometric"]["true"])[:, :2].T)
        np.testing.assert_allclose(lengths["rows"]["geometric"][s]["true"], true)
    mean_pred = np.mean(lengths["rows"]["geometric"]["4.5"]["pred"])
    assert mean_pred == pytest.approx(runner["test_speeds"]["4.5"]["geometric"]["stride_length_pred"], rel=1e-12)
    # a runner summary without the per-stride numbers is a one-line error, not a traceback
    bare = {k: v for k, v in runner.items() if k != "strides"}
    (tmp_path / "bare.json").write_text(json.dumps(bare))
    res = run_agbr("report", tmp_path / "bare.json", "-o", tmp_path / "rep2")
    assert res.returncode == 2 and "strides" in res.stderr and "Traceback" not in res.stderr
