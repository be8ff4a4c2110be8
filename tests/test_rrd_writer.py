"""rrd.writer: arrays → .rrd, read back with Rerun's own reader and checked against known geometry."""
from __future__ import annotations

import os

import numpy as np
import pytest

from agbr_rerun.rrd import writer as ro
from agbr_rerun.errors import AgbrError
from agbr_rerun.evaluate import stride_displacements
from agbr_rerun.trial import Trial

from _rrd import read_rrd, scalars, verify

RATE = 100.0
VX, OMEGA = 0.3, 0.5  # constant twist: the body drives a circle of radius VX / OMEGA


def _prediction(name, trial, pose, v_true, v_pred, starts, weights):
    from agbr_rerun.pipeline import TrialPrediction

    dt = 1 / RATE
    return TrialPrediction(
        model_name=name, times=trial.times, pose=pose, v_body=v_true, phase=np.zeros(len(pose)),
        v_onestep=v_pred, stride_starts=starts, v_rollout=v_pred,
        disp_true=stride_displacements(v_true, starts, dt), disp_pred=stride_displacements(v_pred, starts, dt),
        weights=weights, guard_fired=None if weights is None else np.zeros(len(pose), bool),
    )


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    T, M = 600, 5
    t = np.arange(T) / RATE
    rng = np.random.default_rng(1)
    theta0 = 0.3
    th = theta0 + OMEGA * t
    R0 = VX / OMEGA
    pose = np.column_stack([R0 * (np.sin(th) - np.sin(theta0)), -R0 * (np.cos(th) - np.cos(theta0)), th])
    markers = pose[:, None, :2].repeat(M, 1)
    markers = np.concatenate([markers, np.full((T, M, 1), 0.1)], axis=2) + rng.normal(0, 0.01, (T, M, 3))
    markers[100:130, 2] = np.nan  # an occluded marker
    names = ["body a", "body b", "body c", "leg 1", "leg 2"]
    trial = Trial(times=t, markers=markers, marker_names=names, rate=RATE, source={"path": "/data/circle.tsv"})
    v_true = np.tile([VX, 0.0, OMEGA], (T, 1))
    v_pred = np.tile([VX * 1.2, 0.01, OMEGA * 0.8], (T, 1))  # a wrong model with a known arc
    starts = np.array([0, 100, 190, 300, 420, 599])
    w = rng.random((T, 4)) ** 3
    w /= w.sum(1, keepdims=True)
    w[:starts[0]] = np.nan
    preds = [_prediction("agbr", trial, pose, v_true, v_pred, starts, w),
             _prediction("phase", trial, pose, v_true, v_true * 0.9, starts, None)]
    out = tmp_path_factory.mktemp("rrd")
    paths = [ro.write_rrd(out / f"run{i}.rrd", trial, preds, summary="# Summary\n| model | loss |") for i in (1, 2)]
    data = read_rrd(paths[0])
    return dict(trial=trial, pose=pose, preds=preds, starts=starts, w=w, paths=paths, data=data, v_pred=v_pred)


def test_entity_paths_and_blueprint(scene):
    temporal, static, reader = scene["data"]
    expected = {"/world/markers", "/world/body", "/world/path/truth", "/world/path/agbr", "/world/path/phase",
                *(f"/velocity/{s}/{c}" for s in ("truth", "agbr", "phase") for c in ro.COORDS_V),
                *(f"/stride/{s}/{c}" for s in ("truth", "agbr", "phase") for c in ro.COORDS_D),
                *(f"/residual/{s}/{c}" for s in ("agbr", "phase") for c in ro.COORDS_D),
                "/branch/agbr/weights", "/branch/agbr/dominant", "/branch/agbr/entropy", "/branch/agbr/stride_mean"}
    assert expected <= set(temporal), expected - set(temporal)
    assert not any(e.startswith("/branch/phase") for e in temporal)  # no weights → no branch entities
    assert "/summary" in static and static["/summary"].column("TextDocument:text").to_pylist()[0][0].startswith("# Summary")
    assert [s.recording_id for s in reader.recordings()] == [ro.recording_id_for(scene["trial"])]
    assert reader.recordings()[0].application_id == ro.APP_ID
    assert len(reader.blueprints()) == 1
    assert sum(1 for _ in reader.stream(store=reader.blueprints()[0])) > 5  # views, containers, viewport


def test_rrd_verify_accepts(scene):
    res = verify(scene["paths"][0])
    assert res.returncode == 0, res.stderr


def test_stride_values_and_residuals(scene):
    temporal = scene["data"][0]
    starts = scene["starts"]
    for p in scene["preds"]:
        for j, c in enumerate(ro.COORDS_D):
            truth = temporal[f"/stride/truth/{c}"]
            assert truth.column("stride").to_pylist() == list(range(len(starts) - 1))
            assert truth.column("frame").to_pylist() == starts[:-1].tolist()
            np.testing.assert_allclose(scalars(truth)[:, 0], p.disp_true[:, j], rtol=0, atol=1e-12)
            np.testing.assert_allclose(scalars(temporal[f"/stride/{p.model_name}/{c}"])[:, 0], p.disp_pred[:, j], atol=1e-12)
            np.testing.assert_allclose(scalars(temporal[f"/residual/{p.model_name}/{c}"])[:, 0],
                                       p.disp_pred[:, j] - p.disp_true[:, j], atol=1e-12)
    # the truth displacement of a constant twist is a chord of the circle: θ = ω L dt
    L = np.diff(starts) / RATE
    np.testing.assert_allclose(scalars(temporal["/stride/truth/theta"])[:, 0], OMEGA * L, rtol=1e-9)


def test_predicted_paths_start_at_true_pose_and_follow_the_arc(scene):
    temporal = scene["data"][0]
    pose, starts, (vx, vy, om) = scene["pose"], scene["starts"], scene["v_pred"][0]
    strips = temporal["/world/path/agbr"].column("LineStrips3D:strips").to_pylist()
    assert len(strips) == len(starts) - 1
    for i, (s, e) in enumerate(zip(starts[:-1], starts[1:])):
        pts = np.array(strips[i][0])
        assert pts.shape == (e - s + 1, 3)
        x0, y0, th0 = pose[s]
        # analytic motion under the constant predicted twist (vx, vy, ω) from the true start pose
        t = np.arange(e - s + 1) / RATE
        th = th0 + om * t
        x = x0 + (vx * (np.sin(th) - np.sin(th0)) + vy * (np.cos(th) - np.cos(th0))) / om
        y = y0 + (-vx * (np.cos(th) - np.cos(th0)) + vy * (np.sin(th) - np.sin(th0))) / om
        np.testing.assert_allclose(pts[:, 0], x, atol=2e-6)
        np.testing.assert_allclose(pts[:, 1], y, atol=2e-6)
    truth = temporal["/world/path/truth"].column("LineStrips3D:strips").to_pylist()
    last = np.array(truth[-1][0])
    assert len(last) == starts[-1] - starts[-2] + 1
    np.testing.assert_allclose(last[:, :2], pose[starts[-2]:starts[-1] + 1, :2], atol=2e-6)


def test_branch_weights(scene):
    temporal = scene["data"][0]
    W = scalars(temporal["/branch/agbr/weights"])
    w = scene["w"]
    assert W.shape == (len(w), 4)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(scalars(temporal["/branch/agbr/dominant"])[:, 0], w.argmax(1))
    ent = scalars(temporal["/branch/agbr/entropy"])[:, 0]
    np.testing.assert_allclose(ent, -(w * np.log(w)).sum(1), rtol=1e-9)
    assert (ent >= 0).all() and (ent <= np.log(4) + 1e-12).all()
    sm = scalars(temporal["/branch/agbr/stride_mean"])
    s = scene["starts"]
    np.testing.assert_allclose(sm[1], w[s[1]:s[2]].mean(0), atol=1e-12)
    np.testing.assert_allclose(sm.sum(1), 1.0, atol=1e-12)
    names = scene["data"][1]["/branch/agbr/weights"].column("SeriesLines:names").to_pylist()[0]
    assert names == ["k00", "k01", "k02", "k03"]


def test_markers_body_and_gaps(scene):
    temporal = scene["data"][0]
    trial, pose = scene["trial"], scene["pose"]
    mk = temporal["/world/markers"]
    pos = mk.column("Points3D:positions").to_pylist()
    ids = mk.column("Points3D:class_ids").to_pylist()
    assert len(pos) == trial.n_frames
    assert len(pos[110]) == 4 and 2 not in ids[110] and len(pos[0]) == 5
    np.testing.assert_allclose(np.array(pos[110]), trial.markers[110][[0, 1, 3, 4]], atol=1e-6)
    ctx = scene["data"][1]["/world/markers"].column("AnnotationContext:context").to_pylist()[0][0]
    assert [c["class_description"]["info"]["label"] for c in ctx] == trial.marker_names
    body = temporal["/world/body"]
    tr = np.array([r[0] for r in body.column("Transform3D:translation").to_pylist()])
    np.testing.assert_allclose(tr[:, :2], pose[:, :2], atol=1e-5)
    times = body.column("time").to_numpy().astype("timedelta64[ns]").astype(np.int64) / 1e9
    np.testing.assert_allclose(times, trial.times, atol=1e-9)


def test_two_runs_give_identical_data(scene):
    a, sa, _ = scene["data"]
    b, sb, _ = read_rrd(scene["paths"][1])
    assert set(a) == set(b) and set(sa) == set(sb)
    for e in a:
        assert a[e].equals(b[e]), e
    for e in sa:
        assert sa[e].equals(sb[e]), e


def test_rerun_off_is_an_error(scene, tmp_path, monkeypatch):
    monkeypatch.setenv("RERUN", "off")
    with pytest.raises(AgbrError, match="RERUN=off"):
        ro.write_rrd(tmp_path / "x.rrd", scene["trial"], scene["preds"])
    assert not list(tmp_path.iterdir())


def test_failed_write_leaves_no_file(scene, tmp_path):
    bad = scene["preds"][0]
    from dataclasses import replace

    broken = replace(bad, disp_pred=bad.disp_pred[:2])  # wrong stride count
    with pytest.raises(AgbrError, match=r"'agbr'.*disp_pred \(2, 3\) \(expected \(5, 3\)\)"):
        ro.write_rrd(tmp_path / "x.rrd", scene["trial"], [broken])
    assert not os.listdir(tmp_path)
    with pytest.raises(AgbrError, match="weights"):
        ro.write_rrd(tmp_path / "x.rrd", scene["trial"], [replace(bad, weights=bad.weights[:10])])
    assert not os.listdir(tmp_path)


def _views(reader):
    """{view entity: {"origin", "name", "kind", "queries"}} from the blueprint store."""
    views: dict[str, dict] = {}
    for ch in reader.stream(store=reader.blueprints()[0]):
        b = ch.to_record_batch()
        names = b.schema.names
        base = "/".join(ch.entity_path.split("/")[:3])  # /view/<id>[/ViewContents | /VisibleTimeRanges]
        if not base.startswith("/view/"):
            continue
        v = views.setdefault(base, {})
        if "ViewContents:query" in names:
            v["queries"] = b.column("ViewContents:query").to_pylist()[-1]
        if "ViewBlueprint:space_origin" in names:
            v["origin"] = b.column("ViewBlueprint:space_origin").to_pylist()[-1][0]
            v["kind"] = b.column("ViewBlueprint:class_identifier").to_pylist()[-1][0]
        if "ViewBlueprint:display_name" in names:
            v["name"] = b.column("ViewBlueprint:display_name").to_pylist()[-1][0]
    return views


def test_blueprint_views_point_at_logged_entities(scene):
    temporal, static, reader = scene["data"]
    entities = set(temporal) | set(static)
    views = _views(reader)
    names = {v["name"] for v in views.values()}
    assert {"velocity vx", "residual theta", "stride y", "agbr weights", "agbr dominant / entropy", "summary",
            "3D (current stride)", "paths (all strides)"} <= names
    assert not any("phase" in n and "weights" in n for n in names)
    for v in views.values():
        assert v["queries"], v
        for q in v["queries"]:
            path = q.removeprefix("+ ").replace("$origin", v["origin"])
            # Rerun supports `**` only as a `/**` suffix: anything else silently matches nothing
            assert "*" not in path.removesuffix("/**"), (v["name"], q)
            if path.endswith("/**"):
                root = path.removesuffix("/**")
                assert any(e == root or e.startswith(root + "/") for e in entities), (v["name"], q)
            else:
                assert path in entities, (v["name"], q)
    series = {v["name"]: v["queries"] for v in views.values()}
    assert series["velocity vx"] == ["+ $origin/truth/vx", "+ $origin/agbr/vx", "+ $origin/phase/vx"]


def test_each_distinct_segmentation_logs_its_truth_once(scene, tmp_path):
    trial, pose = scene["trial"], scene["pose"]
    v = np.tile([VX, 0.0, OMEGA], (len(pose), 1))
    other = np.array([0, 150, 300, 450, 599])
    preds = [_prediction("a", trial, pose, v, v, scene["starts"], None),
             _prediction("b", trial, pose, v, v, other, None),
             _prediction("c", trial, pose, v, v, other, None)]
    temporal, _, _ = read_rrd(ro.write_rrd(tmp_path / "seg.rrd", trial, preds))
    truths = sorted(e for e in temporal if e.startswith("/stride/truth"))
    assert truths == ["/stride/truth/theta", "/stride/truth/x", "/stride/truth/y",
                      "/stride/truth_b/theta", "/stride/truth_b/x", "/stride/truth_b/y"]
