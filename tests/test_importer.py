"""rerun-importer-agbr: run as the viewer runs it (path + flags, RRD on stdout) and through
`rec.log_file_from_path`, then read what it produced with Rerun's own reader."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from _env import child_env
from _rrd import read_rrd, scalars

from agbr_rerun.readers import write_qualisys_3d
from agbr_rerun.synth.bigant import simulate_bigant

BIN = Path(sys.executable).with_name("rerun-importer-agbr")


def _env(**extra):
    return child_env("AGBR_MODEL", PATH=f"{BIN.parent}{os.pathsep}{os.environ.get('PATH', '')}", **extra)


def _run(path, *flags, **env):
    return subprocess.run([str(BIN), str(path), *flags], capture_output=True, env=_env(**env), timeout=120)


@pytest.fixture(scope="module")
def tsv(tmp_path_factory):
    d = tmp_path_factory.mktemp("imp")
    sim = simulate_bigant(steer=0.5, seconds=6, seed=7)
    path = d / "walk.tsv"
    write_qualisys_3d(sim.trial, path)
    return dict(path=path, sim=sim, dir=d)


def test_tsv_markers_pose_and_velocity_on_stdout(tsv):
    res = _run(tsv["path"], "--application-id", "viewer_app", "--recording-id", "rec-42")
    assert res.returncode == 0, res.stderr.decode()
    out = tsv["dir"] / "stdout.rrd"
    out.write_bytes(res.stdout)
    temporal, static, reader = read_rrd(out)
    assert [(s.application_id, s.recording_id) for s in reader.recordings()] == [("viewer_app", "rec-42")]
    trial = tsv["sim"].trial
    pos = temporal["/world/markers"].column("Points3D:positions").to_pylist()
    assert len(pos) == trial.n_frames
    f = int(np.flatnonzero(np.isfinite(trial.markers).all(axis=(1, 2)))[0])
    # the TSV holds mm with 3 decimals: metres agree to 1e-6 (float32 in the recording)
    np.testing.assert_allclose(np.array(pos[f]), trial.markers[f], atol=2e-6)
    names = [
        c["class_description"]["info"]["label"]
        for c in next(filter(None, static["/world/markers"].column("AnnotationContext:context").to_pylist()))[0]
    ]
    assert names == trial.marker_names
    # body velocity from the file follows the simulator's true twist
    truth = tsv["sim"].truth.v_body
    vx = temporal["/velocity/truth/vx"]
    frames = np.array(vx.column("frame").to_pylist())
    assert np.median(np.abs(scalars(vx)[:, 0] - truth[frames, 0])) < 0.02 * np.abs(truth[:, 0]).mean() + 1e-3
    assert "/world/body" in temporal and "/summary" in static


def test_unrelated_files_exit_66(tsv):
    other = tsv["dir"] / "notes.tsv"
    other.write_text("just\tsome\ttext\nnot mocap\n")
    binary = tsv["dir"] / "image.png"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    for p in (other, binary, tsv["dir"]):
        res = _run(p)
        assert res.returncode == rr.EXTERNAL_IMPORTER_INCOMPATIBLE_EXIT_CODE == 66, (p, res.stderr)
        assert res.stdout == b""


def test_only_csv_files_with_marker_columns_are_claimed(tsv):
    import gzip

    from agbr_rerun.readers import write_csv

    people = tsv["dir"] / "people.csv"  # a CSV, but not mocap: the viewer must get 66, not an error
    people.write_text("name,age\nbob,3\nalice,4\n")
    zipped = tsv["dir"] / "people.csv.gz"
    zipped.write_bytes(gzip.compress(people.read_bytes()))
    for p in (people, zipped):
        res = _run(p)
        assert res.returncode == 66 and res.stdout == b"", (p, res.stderr)
    trial = tsv["sim"].trial
    marker_csv = write_csv(trial, tsv["dir"] / "walk.csv")
    res = _run(marker_csv)
    assert res.returncode == 0, res.stderr.decode()
    out = tsv["dir"] / "csv.rrd"
    out.write_bytes(res.stdout)
    pos = read_rrd(out)[0]["/world/markers"].column("Points3D:positions").to_pylist()
    assert len(pos) == trial.n_frames


def test_rerun_off_is_a_message_not_a_traceback(tsv):
    res = _run(tsv["path"], RERUN="off")
    err = res.stderr.decode()
    assert res.returncode == 1 and res.stdout == b""
    assert "RERUN=off" in err and "Traceback" not in err


def test_broken_mocap_is_an_error_naming_file_and_line(tsv):
    text = tsv["path"].read_text()
    lines = text.splitlines(keepends=True)
    bad = tsv["dir"] / "broken.tsv"
    lines[40] = "1\tnot-a-number\t" + lines[40].split("\t", 2)[2]
    bad.write_text("".join(lines))
    res = _run(bad)
    assert res.returncode == 1
    assert res.stdout == b""
    assert "broken.tsv" in res.stderr.decode() and ":" in res.stderr.decode()


def test_log_file_from_path_runs_the_importer(tsv, monkeypatch):
    monkeypatch.delenv("RERUN", raising=False)
    monkeypatch.setenv("PATH", _env()["PATH"])
    rec = rr.RecordingStream("agbr_rerun", recording_id="lffp", send_properties=False)
    out = tsv["dir"] / "lffp.rrd"
    rec.save(str(out))
    rec.log_file_from_path(tsv["path"], entity_path_prefix="/imported")
    rec.flush()
    rec.disconnect()
    temporal, _, _ = read_rrd(out)
    pos = temporal["/imported/world/markers"].column("Points3D:positions").to_pylist()
    assert len(pos) == tsv["sim"].trial.n_frames


def test_with_model_adds_predictions(tsv):
    from agbr_rerun.pipeline import MotilityPipeline

    train = [simulate_bigant(steer=0.5, seconds=8, seed=s).trial for s in (1, 2)]
    model = tsv["dir"] / "agbr.npz"
    MotilityPipeline("agbr", model_params={"n_components": 6}).fit(train).save(model)
    res = _run(tsv["path"], AGBR_MODEL=str(model))
    assert res.returncode == 0, res.stderr.decode()
    out = tsv["dir"] / "model.rrd"
    out.write_bytes(res.stdout)
    temporal, static, reader = read_rrd(out)
    assert {"/residual/agbr/x", "/world/path/agbr", "/branch/agbr/weights"} <= set(temporal)
    np.testing.assert_allclose(scalars(temporal["/branch/agbr/weights"]).sum(1), 1.0, atol=1e-9)
    assert len(reader.blueprints()) == 1
    bad = _run(tsv["path"], AGBR_MODEL=str(tsv["path"]))  # not a model file
    assert bad.returncode == 1 and bad.stdout == b"" and "walk.tsv" in bad.stderr.decode()
