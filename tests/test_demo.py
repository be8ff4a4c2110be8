"""`agbr demo --quick` end to end on a reduced recordings set (BigANT-like, one trial per condition):
summary.json, models, MCAP and .rrd files cross-checked against each other, and the README example."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _env import child_env
from _rrd import read_rrd, scalars, verify

from agbr_rerun.synth.recordings import build_recordings, recording_plan

AGBR = Path(sys.executable).with_name("agbr")
README = Path(__file__).resolve().parent.parent / "README.md"


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    base = tmp_path_factory.mktemp("demo")
    plan = [p for p in recording_plan() if p["robot"] == "bigant" and p["seed"] % 10 == 1]
    assert sorted(p["split"] for p in plan) == ["test", "test", "train"]
    build_recordings(base / "rec", plan)
    env = child_env()
    res = subprocess.run(
        [str(AGBR), "demo", "--out", str(base / "out"), "--recordings", str(base / "rec"), "--quick"],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((base / "out" / "summary.json").read_text())
    return dict(base=base, out=base / "out", rec=base / "rec", res=res, summary=summary, plan=plan)


def test_summary_json(demo):
    s = demo["summary"]
    sets = s["experiments"]["bigant"]
    assert set(sets) == {"lower", "higher"}
    for ts, rows in sets.items():
        assert {"phase", "geometric", "gbr", "agbr", "mean", "oracle"} <= set(rows)
        for model, r in rows.items():
            assert r["n_strides"] >= 25, (ts, model, r)  # 33 s at ~1 Hz, minus strides cut by gaps/edges
            assert all(math.isfinite(r[k]) and r[k] >= 0 for k in ("loss", "rms_x", "rms_y", "rms_theta"))
        # the mean reference is 3/√2 by construction; the oracle sits far below it
        assert rows["mean"]["loss"] == pytest.approx(3 / math.sqrt(2), rel=1e-6)
        assert rows["oracle"]["loss"] < 0.5 * rows["mean"]["loss"]
    paths = s["paths"]
    assert len(paths["models"]) == 4 and len(paths["rrd"]) == 2
    assert all(Path(p).is_file() for key in ("models", "rrd", "mcap", "figures") for p in paths[key])
    assert len(paths["mcap"]) >= 3
    # the report, drawn from the evaluation file: 3 figures per test set, the loss, the calibration and the
    # branching example
    assert Path(paths["report"]) == demo["out"] / "report" / "report.md" and Path(paths["report"]).is_file()
    assert sorted(Path(p).name for p in paths["figures"]) == sorted(
        [f"{kind}_bigant_{ts}.png" for kind in ("trajectories", "distributions", "motility") for ts in sets]
        + ["loss.png", "calibration.png", "branching.png"]
    )
    assert f"report: {paths['report']} (9 figures)" in demo["res"].stdout


def test_stdout_has_table_and_exact_rerun_command(demo):
    out = demo["res"].stdout
    assert "agbr" in out and "oracle" in out
    cmd = next(line.strip() for line in out.splitlines() if line.strip().startswith("rerun "))
    files = cmd.split()[1:]
    assert sorted(files) == sorted(demo["summary"]["paths"]["rrd"])


def test_rrd_residuals_match_summary(demo):
    """One trial per test set: the RMS of the residuals stored in each .rrd equals summary.json's, and
    each .rrd is named after its own trial."""
    manifest = json.loads((demo["rec"] / "manifest.json").read_text())
    assert [Path(p).name for p in demo["summary"]["paths"]["rrd"]] == [
        Path(e["file"]).name.removesuffix(".tsv") + ".rrd" for e in manifest if e["split"] == "test"
    ]
    for entry in (e for e in manifest if e["split"] == "test"):
        rrd = demo["out"] / "rrd" / (Path(entry["file"]).name.removesuffix(".tsv") + ".rrd")
        assert verify(rrd).returncode == 0
        temporal, static, reader = read_rrd(rrd)
        assert len(reader.blueprints()) == 1 and "/summary" in static
        rows = demo["summary"]["experiments"]["bigant"][entry["test_set"]]
        for model in ("phase", "geometric", "gbr", "agbr"):
            for c in ("x", "y", "theta"):
                res = scalars(temporal[f"/residual/{model}/{c}"])[:, 0]
                assert len(res) == rows[model]["n_strides"]
                assert np.sqrt(np.mean(res**2)) == pytest.approx(rows[model][f"rms_{c}"], rel=1e-9)
        for model in ("gbr", "agbr"):
            W = scalars(temporal[f"/branch/{model}/weights"])
            np.testing.assert_allclose(W.sum(1), 1.0, atol=1e-9)


def test_saved_models_reproduce_the_recordings(demo):
    import agbr_rerun as ar

    manifest = json.loads((demo["rec"] / "manifest.json").read_text())
    entry = next(e for e in manifest if e["split"] == "test")
    trial = ar.read_trial(demo["rec"] / entry["file"])
    trial.bodies = ar.read_trial(demo["rec"] / entry["bodies_file"]).bodies
    ann = ar.annotate(trial, [ar.load_model(demo["out"] / "models" / "bigant_agbr.npz")])
    temporal, _, _ = read_rrd(demo["out"] / "rrd" / (Path(entry["file"]).name.removesuffix(".tsv") + ".rrd"))
    stored = scalars(temporal["/residual/agbr/x"])[:, 0]
    np.testing.assert_allclose(ann.strides.drop_nulls()["res_x"].to_numpy(), stored, rtol=1e-9, atol=1e-12)


def test_mcap_files_hold_the_trials(demo):
    import agbr_rerun as ar

    entry = demo["plan"][0]
    mcaps = [Path(p) for p in demo["summary"]["paths"]["mcap"]]
    stem = Path(entry["file"]).name.removesuffix(".tsv")
    mine = [p for p in mcaps if p.name == stem + ".mcap"]
    assert len(mine) == 1
    a, b = ar.read_trial(mine[0]), ar.read_trial(demo["rec"] / entry["file"])
    np.testing.assert_array_equal(a.markers, b.markers)


def test_readme_example_runs(demo, tmp_path, monkeypatch):
    block = re.search(r"## Python API.*?```python\n(.*?)```", README.read_text(), re.S).group(1)
    code = block.split("import rerun as rr")[0]  # the rest spawns a viewer
    manifest = json.loads((demo["rec"] / "manifest.json").read_text())
    test_file = next(e["file"] for e in manifest if e["split"] == "test" and e["test_set"] == "lower")
    code = re.sub(r'ar\.read_trial\("recordings/[^"]+"\)', f"ar.read_trial({str(demo['rec'] / test_file)!r})", code)
    code = code.replace('"out/models/', f'"{demo["out"]}/models/')
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)
    ann = ns["ann"]
    assert (tmp_path / "trial.rrd").is_file()
    assert set(ann.strides["model"].unique()) == {"agbr"} and ann.strides.height >= 25
