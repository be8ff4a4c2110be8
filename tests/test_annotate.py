"""annotate(): per-frame / per-stride tables from real fitted pipelines on a synthetic hexapod, checked
against the simulator's ground truth, and the .rrd written from them read back with Rerun's reader."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
import rerun as rr
from _env import child_env
from _rrd import read_rrd, scalars, value_rows, verify

import agbr_rerun as ar
from agbr_rerun.errors import ModelError
from agbr_rerun.evaluate import stride_displacements
from agbr_rerun.pipeline import MotilityPipeline
from agbr_rerun.rrd.style import model_label
from agbr_rerun.synth.bigant import simulate_bigant

COORDS = ("x", "y", "theta")


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    train = [simulate_bigant(steer=0.5, seconds=10, seed=s).trial for s in (1, 2)]
    test = simulate_bigant(steer=0.3, seconds=8, seed=3)
    pipes = [
        MotilityPipeline("geometric").fit(train),
        MotilityPipeline("agbr", model_params={"n_components": 8}).fit(train),
    ]
    ann = ar.annotate(test.trial, pipes)
    out = tmp_path_factory.mktemp("ann")
    path = ann.save_rrd(out / "test.rrd")
    return dict(ann=ann, sim=test, pipes=pipes, path=path, out=out, data=read_rrd(path))


def test_strides_table_against_ground_truth(fitted):
    ann, sim = fitted["ann"], fitted["sim"]
    st = ann.strides
    assert set(st["model"].unique()) == {"geometric", "agbr"}
    S = st.filter(pl.col("model") == "agbr").height
    assert abs(S - sim.truth.n_strides) <= 2  # the estimated phase finds about the true number of cycles
    # the tables' truth is the measured body motion: compare with the simulator's true twist over the
    # same frames (differences come from marker noise and smoothing only)
    dt = 1 / sim.trial.rate
    for model in ("geometric", "agbr"):
        m = st.filter(pl.col("model") == model).drop_nulls()
        assert m.height >= S - 2 and m["valid"].all()
        true = m.select([f"true_{c}" for c in COORDS]).to_numpy()
        gt = np.concatenate(
            [stride_displacements(sim.truth.v_body, [s, e], dt) for s, e in zip(m["start_frame"], m["end_frame"])]
        )
        err = np.abs(true - gt)
        # a stride moves ~0.1–0.2 m and turns ~0.1 rad; noise-level agreement is far below that
        assert (err.max(axis=0) < np.array([0.005, 0.005, 0.01])).all(), err.max(axis=0)
        res = m.select([f"res_{c}" for c in COORDS]).to_numpy()
        pred = m.select([f"pred_{c}" for c in COORDS]).to_numpy()
        np.testing.assert_allclose(res, pred - true, atol=1e-15)
        assert (m["end_frame"] > m["start_frame"]).all()
        np.testing.assert_allclose(m["t_start"].to_numpy(), sim.trial.times[m["start_frame"].to_numpy()])


def test_losses_match_evaluate(fitted):
    from agbr_rerun.evaluate import stride_loss

    ann = fitted["ann"]
    for row in ann.losses:
        p = ann.predictions[row["model"]]
        assert row["loss"] == pytest.approx(stride_loss(p.disp_pred, p.disp_true))
        assert row["n_strides"] == int(np.isfinite(p.disp_pred).all(1).sum())
        assert f"| {model_label(row['model'])} | {row['loss']:.3f} |" in ann.summary


def test_frames_table_and_weights(fitted):
    ann, sim = fitted["ann"], fitted["sim"]
    f = ann.frames
    assert f.height == sim.trial.n_frames
    W = ann.weights["agbr"]
    ok = np.isfinite(W).all(1)
    assert ok.sum() > 0.5 * len(W)
    np.testing.assert_allclose(W[ok].sum(1), 1.0, atol=1e-9)
    dom = f["agbr_dominant"].to_numpy()
    np.testing.assert_array_equal(dom[ok], W[ok].argmax(1))
    assert f["agbr_dominant"].is_null().to_numpy()[~ok].all()
    assert "geometric_dominant" not in f.columns and "geometric" not in ann.weights
    # frames inside stride i carry stride == i
    st = ann.strides.filter(pl.col("model") == "agbr")
    s0, e0 = st["start_frame"][1], st["end_frame"][1]
    assert (f["stride"][s0:e0] == 1).all()
    # measured v_b in the table follows the true twist up to noise (v_y is smaller than the noise)
    err = np.nanmedian(np.abs(f.select(["vx", "vy", "omega"]).to_numpy() - sim.truth.v_body), axis=0)
    mean = np.abs(sim.truth.v_body).mean(0)
    assert (err < [0.1 * mean[0], 0.003, 0.2 * mean[2]]).all(), (err, mean)


def test_rrd_matches_tables(fitted):
    ann = fitted["ann"]
    temporal, static, reader = fitted["data"]
    assert verify(fitted["path"]).returncode == 0
    assert len(reader.blueprints()) == 1
    for model in ("geometric", "agbr"):
        m = ann.strides.filter(pl.col("model") == model)
        for c in COORDS:
            for kind, entity in (
                ("pred", f"/stride/{model}/{c}"),
                ("res", f"/residual/{model}/{c}"),
                ("true", f"/stride/truth/{c}"),
            ):
                rows = m.filter(pl.col(f"{kind}_{c}").is_not_null())
                t = value_rows(temporal[entity])
                assert t.column("frame").to_pylist() == rows["start_frame"].to_list()
                np.testing.assert_array_equal(scalars(t)[:, 0], rows[f"{kind}_{c}"].to_numpy())
    W = scalars(temporal["/branch/agbr/weights"])
    np.testing.assert_allclose(W.sum(1), 1.0, atol=1e-9)
    assert W.shape[1] == ann.weights["agbr"].shape[1]
    text = static["/summary"].column("TextDocument:text").to_pylist()[0][0]
    assert text == ann.summary


def test_saved_model_path_gives_same_tables(fitted):
    path = fitted["out"] / "agbr.npz"
    fitted["pipes"][1].save(path)
    again = ar.annotate(fitted["sim"].trial, [path])
    a, b = again.strides, fitted["ann"].strides.filter(pl.col("model") == "agbr")
    assert a.select("model", "stride", "start_frame", "end_frame", "valid").equals(
        b.select("model", "stride", "start_frame", "end_frame", "valid")
    )
    cols = [f"{k}_{c}" for k in ("true", "pred", "res") for c in COORDS]
    np.testing.assert_allclose(a.select(cols).to_numpy(), b.select(cols).to_numpy(), rtol=1e-9, atol=1e-12)


def test_log_to_memory_recording(fitted):
    rec = rr.RecordingStream("agbr_rerun", recording_id="mem-test", send_properties=False)
    mem = rec.memory_recording()
    fitted["ann"].log_to(rec)
    rec.flush()
    data = mem.drain_as_bytes()
    path = fitted["out"] / "mem.rrd"
    path.write_bytes(data)
    temporal, _, reader = read_rrd(path)
    assert "/residual/agbr/x" in temporal and "/world/markers" in temporal
    assert len(reader.blueprints()) == 1


def test_duplicate_names_and_empty(fitted):
    ann = ar.annotate(fitted["sim"].trial, [fitted["pipes"][1], fitted["pipes"][1]])
    assert list(ann.predictions) == ["agbr", "agbr_2"]
    with pytest.raises(ModelError):
        ar.annotate(fitted["sim"].trial, [])


def test_cli_fit_and_annotate(fitted, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from agbr_rerun.mcap_io import write_mcap
    from agbr_rerun.readers import read_trial, write_qualisys_3d

    agbr = Path(sys.executable).with_name("agbr")
    env = child_env()
    run = lambda *a: subprocess.run([str(agbr), *map(str, a)], capture_output=True, text=True, env=env, timeout=300)  # noqa: E731
    train = []
    for seed in (1, 2):
        train.append(tmp_path / f"train{seed}.tsv")
        write_qualisys_3d(simulate_bigant(steer=0.5, seconds=10, seed=seed).trial, train[-1])
    test_tsv = tmp_path / "walk.tsv"
    write_qualisys_3d(fitted["sim"].trial, test_tsv)
    write_mcap(read_trial(test_tsv), tmp_path / "walk.mcap")
    res = run("fit", *train, "--model", "geometric", "-o", tmp_path / "geo.npz")
    assert res.returncode == 0, res.stderr
    res = run("fit", *train, "--model", "agbr", "-K", "6", "--set", "max_iter=50", "-o", tmp_path / "agbr.npz")
    assert res.returncode == 0, res.stderr
    bad = run("fit", *train, "--model", "phase", "-K", "6", "-o", tmp_path / "x.npz")
    assert bad.returncode == 2 and "n_components" in bad.stderr and not (tmp_path / "x.npz").exists()
    missing = run("fit", tmp_path / "nope.tsv", "--model", "phase", "-o", tmp_path / "x.npz")
    assert missing.returncode == 2 and "nope.tsv" in missing.stderr
    res = run(
        "annotate",
        test_tsv,
        tmp_path / "walk.mcap",
        "--model",
        tmp_path / "geo.npz",
        tmp_path / "agbr.npz",
        "-o",
        tmp_path / "rrd",
    )
    assert res.returncode == 0, res.stderr
    rrds = sorted((tmp_path / "rrd").glob("*.rrd"))
    assert [p.name for p in rrds] == [f"{tmp_path.name}_walk.mcap.rrd", f"{tmp_path.name}_walk.tsv.rrd"]
    assert "rerun " in res.stdout and all(str(p) in res.stdout for p in rrds)
    a, b = (read_rrd(p)[0] for p in rrds)
    for model in ("geometric", "agbr"):
        assert verify(rrds[0]).returncode == 0
        # the MCAP holds the TSV's trial bit-exactly (only the array memory order differs, which moves
        # sums by an ulp), so both recordings carry the same residuals
        np.testing.assert_allclose(
            scalars(a[f"/residual/{model}/x"]), scalars(b[f"/residual/{model}/x"]), rtol=1e-10, atol=1e-15
        )


@pytest.mark.filterwarnings("ignore:.*no 6D body")  # the synthetic walk's body frame comes from its markers
def test_resume_redoes_a_recording_older_than_the_model_file_a_loaded_model_came_from(fitted, tmp_path):
    import os
    from pathlib import Path

    from agbr_rerun.annotation import annotate_files
    from agbr_rerun.pipeline import load_model
    from agbr_rerun.readers import write_qualisys_3d

    walk = write_qualisys_3d(fitted["sim"].trial, tmp_path / "walk.tsv")
    model_file = tmp_path / "geo.npz"
    fitted["pipes"][0].save(model_file)
    loaded = [load_model(model_file)]  # as `agbr annotate` runs in this process: models loaded once
    out = tmp_path / "rrd"
    # the same file named twice is annotated once
    first = annotate_files([walk, tmp_path / "." / "walk.tsv"], loaded, out, model_files=[model_file])
    assert [r.status for r in first] == ["annotated", "skipped"] and "the same file as" in first[1].reason
    # links of other names to one file are separate recordings
    (tmp_path / "subject2.tsv").symlink_to(walk)
    both = annotate_files([walk, tmp_path / "subject2.tsv"], loaded, tmp_path / "links", model_files=[model_file])
    assert [(r.status, Path(r.output).name) for r in both] == [("annotated", "walk.rrd"), ("annotated", "subject2.rrd")]
    again = annotate_files([walk], loaded, out, resume=True, model_files=[model_file])
    assert [r.status for r in again] == ["skipped"]
    later = (out / "walk.rrd").stat().st_mtime + 10
    os.utime(model_file, (later, later))  # the model file replaced by a newer fit
    redone = annotate_files([walk], loaded, out, resume=True, model_files=[model_file])
    assert [r.status for r in redone] == ["annotated"]
