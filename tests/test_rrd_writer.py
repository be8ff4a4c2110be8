"""rrd.writer: arrays → .rrd, read back with Rerun's own reader and checked against known geometry."""

from __future__ import annotations

import os

import numpy as np
import pytest
from _rrd import break_frames, read_rrd, scalars, value_rows, verify

from agbr_rerun.config import MODEL_COLORS
from agbr_rerun.errors import AgbrError
from agbr_rerun.evaluate import stride_displacements
from agbr_rerun.rrd import writer as ro
from agbr_rerun.rrd.skeleton import skeleton_edges
from agbr_rerun.rrd.style import TRUTH_COLOR, rgba
from agbr_rerun.trial import Trial

GAP = slice(250, 262)  # frames where the data are missing (a marker gap the pipeline could not bridge)

RATE = 100.0
VX, OMEGA = 0.3, 0.5  # constant twist: the body drives a circle of radius VX / OMEGA


def _prediction(name, trial, pose, v_true, v_pred, starts, weights):
    from agbr_rerun.pipeline import TrialPrediction

    dt = 1 / RATE
    return TrialPrediction(
        model_name=name,
        times=trial.times,
        pose=pose,
        v_body=v_true,
        phase=np.zeros(len(pose)),
        v_onestep=v_pred,
        stride_starts=starts,
        v_rollout=v_pred,
        disp_true=stride_displacements(v_true, starts, dt),
        disp_pred=stride_displacements(v_pred, starts, dt),
        weights=weights,
        guard_fired=None if weights is None else np.zeros(len(pose), bool),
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
    w[: starts[0]] = np.nan
    gapped, w_gapped = v_pred.copy(), w.copy()
    gapped[GAP], w_gapped[GAP] = np.nan, np.nan
    agbr = _prediction("agbr", trial, pose, v_true, v_pred, starts, w)
    agbr.v_rollout, agbr.weights = gapped, w_gapped  # the rollout and weights stop over the gap
    agbr.disp_pred[2], agbr.disp_true[2] = np.nan, np.nan  # stride 2 spans the gap: no displacement
    # a per-stride displacement covariance (x, y, θ) in the stride-start frame, as a model would give it
    S = len(starts) - 1
    A = rng.normal(0, 0.01, (S, 3, 3))
    agbr.disp_cov = A @ np.swapaxes(A, 1, 2) + 1e-5 * np.eye(3)
    preds = [agbr, _prediction("phase", trial, pose, v_true, v_true * 0.9, starts, None)]
    out = tmp_path_factory.mktemp("rrd")
    paths = [ro.write_rrd(out / f"run{i}.rrd", trial, preds, summary="# Summary\n| model | loss |") for i in (1, 2)]
    data = read_rrd(paths[0])
    return dict(trial=trial, pose=pose, preds=preds, starts=starts, w=w_gapped, paths=paths, data=data, v_pred=v_pred)


def test_entity_paths_and_blueprint(scene):
    temporal, static, reader = scene["data"]
    expected = {
        "/world/markers",
        "/world/body",
        "/world/path/truth",
        "/world/path/agbr",
        "/world/path/phase",
        "/world/skeleton",
        "/world/stride_start",
        "/world/uncertainty/agbr",
        *(f"/velocity/{s}/{c}" for s in ("truth", "agbr", "phase") for c in ro.COORDS_V),
        *(f"/stride/{s}/{c}" for s in ("truth", "agbr", "phase") for c in ro.COORDS_D),
        *(f"/residual/{s}/{c}" for s in ("agbr", "phase") for c in ro.COORDS_D),
        "/branch/agbr/weights",
        "/branch/agbr/dominant",
        "/branch/agbr/entropy",
        "/branch/agbr/stride_mean",
    }
    assert expected <= set(temporal), expected - set(temporal)
    assert not any(e.startswith("/branch/phase") for e in temporal)  # no weights → no branch entities
    assert "/world/uncertainty/phase" not in temporal  # no covariance → no ellipses
    assert not any("stride" in t.column_names for t in temporal.values())  # the stride timeline is gone
    assert "/summary" in static and static["/summary"].column("TextDocument:text").to_pylist()[0][0].startswith(
        "# Summary"
    )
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
    ok = np.isfinite(scene["preds"][0].disp_true[:, 0])  # the first model's segmentation is the truth's
    for p in scene["preds"]:
        good = np.isfinite(p.disp_pred[:, 0])
        for j, c in enumerate(ro.COORDS_D):
            truth = temporal[f"/stride/truth/{c}"]
            assert value_rows(truth).column("frame").to_pylist() == starts[:-1][ok].tolist()
            np.testing.assert_allclose(scalars(truth)[:, 0], p.disp_true[ok, j], rtol=0, atol=1e-12)
            np.testing.assert_allclose(
                scalars(temporal[f"/stride/{p.model_name}/{c}"])[:, 0], p.disp_pred[good, j], atol=1e-12
            )
            np.testing.assert_allclose(
                scalars(temporal[f"/residual/{p.model_name}/{c}"])[:, 0],
                p.disp_pred[good, j] - p.disp_true[good, j],
                atol=1e-12,
            )
    # the truth displacement of a constant twist is a chord of the circle: θ = ω L dt
    L = np.diff(starts) / RATE
    np.testing.assert_allclose(scalars(temporal["/stride/truth/theta"])[:, 0], OMEGA * L[ok], rtol=1e-9)


def test_predicted_paths_start_at_true_pose_and_follow_the_arc(scene):
    temporal = scene["data"][0]
    pose, starts, (vx, vy, om) = scene["pose"], scene["starts"], scene["v_pred"][0]
    strips = temporal["/world/path/agbr"].column("LineStrips3D:strips").to_pylist()
    assert len(strips) == len(starts) - 1
    for i, (s, e) in enumerate(zip(starts[:-1], starts[1:])):
        pts = np.array(strips[i][0])
        if i == 2:  # the rollout stops at the gap: the path ends where the data do
            assert pts.shape == (GAP.start - s + 1, 3)
            continue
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
    np.testing.assert_allclose(last[:, :2], pose[starts[-2] : starts[-1] + 1, :2], atol=2e-6)


def test_branch_weights(scene):
    temporal = scene["data"][0]
    W = scalars(temporal["/branch/agbr/weights"])
    w = scene["w"]
    ok = np.isfinite(w).all(1)
    w = w[ok]
    assert W.shape == (len(w), 4)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(scalars(temporal["/branch/agbr/dominant"])[:, 0], w.argmax(1))
    ent = scalars(temporal["/branch/agbr/entropy"])[:, 0]
    np.testing.assert_allclose(ent, -(w * np.log(w)).sum(1), rtol=1e-9)
    assert (ent >= 0).all() and (ent <= np.log(4) + 1e-12).all()
    sm = scalars(temporal["/branch/agbr/stride_mean"])
    s = scene["starts"]
    np.testing.assert_allclose(sm[1], scene["w"][s[1] : s[2]].mean(0), atol=1e-12)
    np.testing.assert_allclose(sm.sum(1), 1.0, atol=1e-12)
    static = scene["data"][1]
    names = static["/branch/agbr/weights"].column("SeriesLines:names").to_pylist()[0]
    assert names == ["k00", "k01", "k02", "k03"]
    assert static["/branch/agbr/stride_mean"].column("SeriesLines:names").to_pylist()[0] == names
    colors = static["/branch/agbr/weights"].column("SeriesLines:colors").to_pylist()[0]
    assert len(set(colors)) == 4  # every component its own colour


def test_markers_body_and_gaps(scene):
    temporal = scene["data"][0]
    trial, pose = scene["trial"], scene["pose"]
    mk = temporal["/world/markers"]
    pos = mk.column("Points3D:positions").to_pylist()
    ids = mk.column("Points3D:class_ids").to_pylist()
    assert len(pos) == trial.n_frames
    assert len(pos[110]) == 4 and 2 not in ids[110] and len(pos[0]) == 5
    np.testing.assert_allclose(np.array(pos[110]), trial.markers[110][[0, 1, 3, 4]], atol=1e-6)
    ctx = next(filter(None, scene["data"][1]["/world/markers"].column("AnnotationContext:context").to_pylist()))[0]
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
        if "VisibleTimeRanges:ranges" in names:
            v["ranges"] = b.column("VisibleTimeRanges:ranges").to_pylist()[-1]
    return views


def ranges_of(views, name):
    return next(v for v in views.values() if v.get("name") == name)["ranges"]


def test_blueprint_views_point_at_logged_entities(scene):
    temporal, static, reader = scene["data"]
    entities = set(temporal) | set(static)
    views = _views(reader)
    names = {v["name"] for v in views.values()}
    assert {
        "velocity vx (m/s)",
        "velocity omega (rad/s)",
        "residual theta (rad)",
        "stride y (m)",
        "A-GBR branch weights (current strides)",
        "A-GBR mean weight per stride (all strides)",
        "A-GBR dominant branch",
        "A-GBR weight entropy (nats)",
        "summary",
        "legend",
        "3D (current stride)",
        "paths (all strides, from above)",
    } <= names
    assert not any("Phase" in n and "weight" in n for n in names)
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
    assert series["velocity vx (m/s)"] == ["+ $origin/truth/vx", "+ $origin/agbr/vx", "+ $origin/phase/vx"]
    origins = {v["name"]: v["origin"] for v in views.values()}
    assert origins["A-GBR mean weight per stride (all strides)"] == "/branch/agbr/stride_mean"
    assert origins["A-GBR dominant branch"] != origins["A-GBR weight entropy (nats)"]  # separate axes
    assert origins["3D (current stride)"] == "/world/body"  # the camera moves with the robot
    # time series follow the cursor with a window of a few strides; per-stride plots show every stride
    stride_s = np.median(np.diff(scene["starts"])) / RATE
    for name in ("velocity vx (m/s)", "A-GBR branch weights (current strides)", "A-GBR weight entropy (nats)"):
        ((start, end),) = [
            (r["range"]["start"], r["range"]["end"]) for r in ranges_of(views, name) if r["timeline"] == "time"
        ]
        # the boundary union reads back as its value: a cursor offset in ns (Infinite reads as None)
        assert (start, end) == (-round(2 * stride_s * 1e9), round(stride_s * 1e9)), name
    for name in ("stride x (m)", "residual y (m)", "A-GBR mean weight per stride (all strides)"):
        for r in ranges_of(views, name):
            assert r["range"]["start"] is None and r["range"]["end"] is None, name


def test_each_distinct_segmentation_logs_its_truth_once(scene, tmp_path):
    trial, pose = scene["trial"], scene["pose"]
    v = np.tile([VX, 0.0, OMEGA], (len(pose), 1))
    other = np.array([0, 150, 300, 450, 599])
    preds = [
        _prediction("a", trial, pose, v, v, scene["starts"], None),
        _prediction("b", trial, pose, v, v, other, None),
        _prediction("c", trial, pose, v, v, other, None),
    ]
    temporal, _, _ = read_rrd(ro.write_rrd(tmp_path / "seg.rrd", trial, preds))
    truths = sorted(e for e in temporal if e.startswith("/stride/truth"))
    assert truths == [
        "/stride/truth/theta",
        "/stride/truth/x",
        "/stride/truth/y",
        "/stride/truth_b/theta",
        "/stride/truth_b/x",
        "/stride/truth_b/y",
    ]


def _static_color(static, entity, archetype):
    return static[entity].column(f"{archetype}:colors").to_pylist()[0]


def test_one_colour_per_model_on_every_entity(scene):
    static = scene["data"][1]
    red, blue = rgba(MODEL_COLORS["agbr"]), rgba(MODEL_COLORS["phase"])
    packed = {
        name: int.from_bytes(bytes(c), "big")
        for name, c in (("agbr", red), ("phase", blue), ("truth", rgba(TRUTH_COLOR)))
    }
    for model in ("agbr", "phase", "truth"):
        series = [
            e for e in static if e.split("/")[1] in ("velocity", "stride", "residual") and e.split("/")[2] == model
        ]
        assert len(series) == (6 if model == "truth" else 9), series
        for e in series:
            assert _static_color(static, e, "SeriesLines") == [packed[model]], e
            label = {"agbr": "A-GBR", "phase": "Phase", "truth": "truth"}[model]
            assert static[e].column("SeriesLines:names").to_pylist()[0] == [label], e
        assert _static_color(static, f"/world/path/{model}", "LineStrips3D") == [packed[model]]
    assert _static_color(static, "/world/uncertainty/agbr", "LineStrips3D") == [packed["agbr"]]
    assert _static_color(static, "/branch/agbr/entropy", "SeriesLines") == [packed["agbr"]]
    assert _static_color(static, "/branch/agbr/dominant", "SeriesPoints") == [packed["agbr"]]
    # the legend of the 3D views lists each source in its colour
    labels = static["/legend/labels"].column("Points2D:labels").to_pylist()[0]
    assert labels == ["truth", "A-GBR", "Phase"]
    assert _static_color(static, "/legend", "LineStrips2D") == [packed[k] for k in ("truth", "agbr", "phase")]
    # the truth is the thick line
    widths = {m: static[f"/velocity/{m}/vx"].column("SeriesLines:widths").to_pylist()[0][0] for m in packed}
    assert widths["truth"] > widths["agbr"] == widths["phase"]


def test_lines_break_at_data_gaps(scene):
    temporal = scene["data"][0]
    T = scene["trial"].n_frames
    vx = temporal["/velocity/agbr/vx"]
    # one empty row at the first missing frame of the gap, and none anywhere else
    assert break_frames(vx) == [GAP.start]
    frames = value_rows(vx).column("frame").to_pylist()
    assert frames == [f for f in range(T) if not GAP.start <= f < GAP.stop]
    for e in ("/branch/agbr/weights", "/branch/agbr/dominant", "/branch/agbr/entropy"):
        assert break_frames(temporal[e]) == [GAP.start], e
    # the weights start after frame 0 (NaN before the first stride) and end at the last frame: no break there
    assert value_rows(temporal["/branch/agbr/weights"]).column("frame").to_pylist()[0] == scene["starts"][0]
    # a stride without a displacement breaks the per-stride lines at its start frame
    s = scene["starts"]
    for e in ("/stride/agbr/x", "/residual/agbr/theta", "/stride/truth/y"):
        assert break_frames(temporal[e]) == [s[2]], e
    assert break_frames(temporal["/stride/phase/x"]) == [] and break_frames(temporal["/velocity/truth/vx"]) == []


def test_uncertainty_ellipses_are_the_90_percent_region(scene):
    temporal = scene["data"][0]
    p, pose, starts = scene["preds"][0], scene["pose"], scene["starts"]
    strips = temporal["/world/uncertainty/agbr"].column("LineStrips3D:strips").to_pylist()
    assert len(strips) == len(starts) - 1
    assert strips[2] == [[]]  # the stride across the gap has no prediction
    for i in (0, 1, 3, 4):
        pts = np.array(strips[i][0])
        assert pts.shape == (ro.ELLIPSE_POINTS, 3)
        # back into the stride-start frame (rotate by −θ0 about the start position)
        x0, y0, th = pose[starts[i]]
        d = pts[:, :2] - [x0, y0]
        local = np.column_stack(
            [np.cos(th) * d[:, 0] + np.sin(th) * d[:, 1], -np.sin(th) * d[:, 0] + np.cos(th) * d[:, 1]]
        )
        r = local - p.disp_pred[i, :2]
        m2 = np.einsum("ni,ij,nj->n", r, np.linalg.inv(p.disp_cov[i, :2, :2]), r)
        np.testing.assert_allclose(m2, 4.605170185988091, rtol=2e-4)  # chi2(2).ppf(0.9), points stored as float32


def test_skeleton_from_marker_roles():
    # a square body and four feet, each near one corner, plus a middle foot hanging on a segment marker
    T = 50
    t = np.linspace(0, 1, T)[:, None]
    corners = np.array([[0.2, 0.1], [0.2, -0.1], [-0.2, -0.1], [-0.2, 0.1]])
    feet = corners * 1.6
    seg = np.array([[0.0, 0.3]])
    tip = np.array([[0.0, 0.45]])
    xy = np.concatenate([corners, feet, seg, tip])[None] + 0.01 * np.sin(6 * t)[..., None]
    markers = np.concatenate([xy, np.zeros((T, len(xy[0]), 1))], axis=2)
    names = ["body_a", "body_b", "body_c", "body_d", "foot1", "foot2", "foot3", "foot4", "seg", "tip"]
    edges = {tuple(sorted(e)) for e in skeleton_edges(markers, names).tolist()}
    ring = {(0, 1), (1, 2), (2, 3), (0, 3)}
    assert ring <= edges
    assert {(0, 4), (1, 5), (2, 6), (3, 7)} <= edges  # each foot on its corner
    assert {(8, 9)} <= edges and len(edges) == 10  # the tip hangs on the segment marker, not on a foot
    seen = skeleton_edges(markers, names)
    assert seen.shape == (10, 2)
    markers[:, 9] = np.nan  # a marker never seen gets no segment
    assert len(skeleton_edges(markers, names)) == 9


def test_skeleton_segments_skip_missing_markers(scene):
    temporal = scene["data"][0]
    trial = scene["trial"]
    strips = temporal["/world/skeleton"].column("LineStrips3D:strips").to_pylist()
    edges = skeleton_edges(trial.markers, trial.marker_names)
    assert len(strips) == trial.n_frames
    assert len(strips[0]) == len(edges)
    touching = int((edges == 2).any(axis=1).sum())  # marker 2 is missing over frames 100–129
    assert len(strips[110]) == len(edges) - touching
    # each segment joins its two markers of that frame, in edge order (float32 positions)
    for t in (0, 110, 599):
        kept = [e for e in edges if np.isfinite(trial.markers[t, e]).all()]
        want = [trial.markers[t, e].astype(np.float32).tolist() for e in kept]
        assert np.array(strips[t], np.float32).tolist() == want, t


def _tables(path, store=None):
    """{entity: (is_static, {column: values})} of a file's recording (or `store`), RowIds left out."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    out = {}
    for ch in reader.stream(**({"store": store(reader)} if store else {})):
        batch = ch.to_record_batch()
        # the row ids, and the wall-clock log_time that a blueprint stream stamps on its rows, differ per run
        cols = batch.select([c for c in batch.column_names if c not in ("rerun.controls.RowId", "log_time")])
        cols = cols.to_pydict()
        out.setdefault(ch.entity_path, []).append((ch.is_static, cols))
    return out


def test_static_batch_reads_back_like_static_logs(tmp_path):
    import rerun as rr

    from agbr_rerun.rrd.statics import StaticBatch

    c1, c2 = (10, 20, 30, 255), (200, 100, 0, 128)
    rec = rr.RecordingStream("agbr_test", recording_id="statics", send_properties=False)
    rec.save(str(tmp_path / "s.rrd"))
    st = StaticBatch()
    st.series_lines("/batch/lines", [c1, c2], ["a", "b"], [1.5, 3.0])
    st.series_points("/batch/points", c1, "dominant", 2.5)
    st.strips_style("/batch/strips", c2, 1.5)
    st.points_style("/batch/dots", c1, 0.04)
    st.series_lines("/batch/twice", [c1], ["first"], [1.0])
    st.series_lines("/batch/twice", [c2], ["second"], [2.0])  # the last value wins, as with two logs
    st.axes("/batch/axes", 0.1)
    st.legend("/batch/legend", [c1, c2], ["truth", "A-GBR"], [3.0, 1.5], 4.0, 0.3)
    st.annotated_points("/batch/markers", ["body a", "leg 1"], [c1, c2], 0.125)
    st.text("/batch/summary", "# Summary\n| a |", "text/markdown")
    st.send(rec)
    assert len(st) == 0  # sent and cleared
    rec.log("/log/lines", rr.SeriesLines(colors=[c1, c2], names=["a", "b"], widths=[1.5, 3.0]), static=True)
    rec.log("/log/points", rr.SeriesPoints(colors=[c1], names=["dominant"], marker_sizes=[2.5]), static=True)
    rec.log("/log/strips", rr.LineStrips3D.from_fields(colors=[c2], radii=rr.Radius.ui_points([1.5])), static=True)
    rec.log("/log/dots", rr.Points3D.from_fields(colors=[c1], radii=[0.04]), static=True)
    rec.log("/log/twice", rr.SeriesLines(colors=[c2], names=["second"], widths=[2.0]), static=True)
    rec.log("/log/axes", rr.TransformAxes3D(0.1), static=True)
    rec.log(
        "/log/legend",
        rr.LineStrips2D([[[0, 0], [1, 0]], [[4, 0], [5, 0]]], colors=[c1, c2], radii=rr.Radius.ui_points([6.0, 3.0])),
        static=True,
    )
    rec.log(
        "/log/legend/labels",
        rr.Points2D([[0.5, 0.3], [4.5, 0.3]], radii=[0.001], labels=["truth", "A-GBR"], colors=[c1, c2]),
        static=True,
    )
    ctx = [
        rr.ClassDescription(info=rr.AnnotationInfo(id=i, label=n, color=c))
        for i, (n, c) in enumerate([("body a", c1), ("leg 1", c2)])
    ]
    rec.log(
        "/log/markers",
        rr.AnnotationContext(ctx),
        rr.Points3D.from_fields(radii=[0.125], show_labels=False),
        static=True,
    )
    rec.log("/log/summary", rr.TextDocument("# Summary\n| a |", media_type=rr.MediaType.MARKDOWN), static=True)
    rec.flush()
    rec.disconnect()
    got = _tables(tmp_path / "s.rrd")
    names = ("lines", "points", "strips", "dots", "twice", "axes", "legend", "legend/labels", "markers", "summary")
    for name in names:
        assert got[f"/batch/{name}"] == got[f"/log/{name}"], name
    assert got["/batch/markers"][0][1]["Points3D:radii"] == [[0.125]]
    assert got["/batch/summary"][0][1]["TextDocument:text"] == [["# Summary\n| a |"]]
    assert got["/batch/lines"] == [
        (
            True,
            {
                "SeriesLines:colors": [[0x0A141EFF, 0xC8640080]],
                "SeriesLines:names": [["a", "b"]],
                "SeriesLines:widths": [[1.5, 3.0]],
            },
        )
    ]
    # the same specs give the same (cached) chunks: nothing is rebuilt for the next recording
    again = StaticBatch()
    again.series_points("/batch/points", c1, "dominant", 2.5)
    one = StaticBatch()
    one.series_points("/batch/points", c1, "dominant", 2.5)
    assert again.chunks() is one.chunks()


def test_cached_layout_logs_what_the_blueprint_logs(scene, tmp_path, monkeypatch):
    """`FramedBlueprint` (what write_rrd embeds) gives the layout of `blueprint(...)` component for
    component (on the `blueprint` timeline; it stamps no wall-clock `log_time`); view ids are made
    deterministic so both build the same ids."""
    import importlib
    import itertools
    import uuid

    import rerun as rr

    bpm = importlib.import_module("agbr_rerun.rrd.blueprint")  # the module (the package exports a function)

    trial, preds = scene["trial"], {p.model_name: p for p in scene["preds"]}
    frame = ro.framing(trial, preds)
    names, weights = list(preds), [n for n, p in preds.items() if p.weights is not None]

    def write(bp, name):
        counter = itertools.count()
        monkeypatch.setattr(uuid, "uuid4", lambda: uuid.UUID(int=next(counter)))
        bpm._layout_chunks.cache_clear()
        rec = rr.RecordingStream(ro.APP_ID, recording_id="layout", send_properties=False)
        rec.save(str(tmp_path / name), default_blueprint=bp())
        rec.flush()
        rec.disconnect()
        return _tables(tmp_path / name, store=lambda r: r.blueprints()[0])

    ref = write(lambda: bpm.blueprint(names, weights, framing=frame), "ref.rrd")
    fast = write(lambda: bpm.FramedBlueprint(names, weights, framing=frame), "fast.rrd")
    assert len(ref) > 50
    assert {e: sorted(map(str, v)) for e, v in ref.items()} == {e: sorted(map(str, v)) for e, v in fast.items()}
    # only the cursor windows (velocity, and weights, dominant, entropy of the one mixture) and the two
    # cameras depend on the trial
    props = bpm.framed_properties(bpm.FramedBlueprint(names, weights, framing=frame).layout, frame)
    assert sorted(n for _, n, _ in props) == ["EyeControls3D"] * 2 + ["VisibleTimeRanges"] * 6
    bpm._layout_chunks.cache_clear()


def test_body_extent_is_the_median_largest_horizontal_span():
    T = 6
    markers = np.zeros((T, 3, 3))
    markers[:, 1, 0] = np.arange(T) + 1.0  # x span 1..6 between markers 0 and 1
    markers[:, 2, 1] = 2.5  # y span 2.5
    markers[0, 1] = np.nan  # frame 0: x span 0, y span 2.5
    markers[1, 1:] = np.nan  # frame 1: one marker only, left out
    # spans per frame: 2.5, -, 3, 4, 5, 6 → median 4
    assert ro.body_extent(markers) == 4.0


def test_quaternions_are_scipys():
    """The fast path (orthonormal matrices) and the checked one (rounded, non-orthonormal matrices) give
    exactly `Rotation.from_matrix(R).as_quat()`; a reflection is refused as scipy refuses it."""
    from scipy.spatial.transform import Rotation

    R = Rotation.random(500, random_state=3).as_matrix()
    assert np.array_equal(ro.quaternions(R), Rotation.from_matrix(R).as_quat())
    rounded = np.round(R, 4)  # a text export's 4 decimals: not orthonormal, scipy orthogonalises
    assert np.array_equal(ro.quaternions(rounded), Rotation.from_matrix(rounded).as_quat())
    assert ro.quaternions(np.zeros((0, 3, 3))).shape == (0, 4)
    with pytest.raises(ValueError, match="determinant"):
        ro.quaternions(-R[:3])


def test_nanmedian_rows_is_numpys():
    from agbr_rerun.rrd.skeleton import _nanmedian_rows

    rng = np.random.default_rng(5)
    for F in (1, 2, 7, 120, 121):
        a = rng.normal(size=(9, F))
        a[rng.random(a.shape) < 0.3] = np.nan
        a[:, 0] = rng.normal(size=9)  # every row keeps a value
        a[1, 1:] = np.nan  # a row with one value
        assert np.array_equal(_nanmedian_rows(a), np.nanmedian(a, axis=1))
        full = rng.normal(size=(4, F))
        assert np.array_equal(_nanmedian_rows(full), np.median(full, axis=1))


def test_columns_are_the_archetypes_columns():
    """The Arrow columns the writer builds equal those of the archetypes' own `columns(...).partition(...)`."""
    import rerun as rr

    rng = np.random.default_rng(2)
    v = rng.normal(size=12)
    lengths = np.array([1, 0, 3, 1, 0, 7])
    ours = ro.scalars_column(v, np.r_[0, np.cumsum(lengths)].astype(np.int32))
    theirs = list(rr.Scalars.columns(scalars=v).partition(lengths))[0]
    assert ours.component_descriptor() == theirs.component_descriptor()
    assert ours.as_arrow_array().equals(theirs.as_arrow_array())
    pts, q = rng.normal(size=(5, 3)), rng.normal(size=(5, 4))
    for mine, ref in zip(ro._transform_columns(pts, q), rr.Transform3D.columns(translation=pts, quaternion=q)):
        assert mine.component_descriptor() == ref.component_descriptor()
        assert mine.as_arrow_array().equals(ref.as_arrow_array())


def test_flat_paths_are_the_per_stride_paths():
    """The paths gathered as one flat array are each stride's slice of the pose / of the rollout."""
    rng = np.random.default_rng(4)
    T = 300
    pose, v = rng.normal(size=(T, 3)), rng.normal(size=(T, 3))
    starts = np.array([0, 40, 41, 170, 300])  # a one-frame stride, the last ends at the last frame
    true = ro.true_paths(pose, starts).split()
    assert [len(q) for q in true] == [41, 2, 130, 130]
    for q, a, b in zip(true, starts[:-1], starts[1:]):
        assert np.array_equal(q, pose[a : min(b + 1, T)])
    pred = ro.predicted_paths(pose, v, starts, 0.01).split()
    assert [len(q) for q in pred] == list(np.diff(starts) + 1)
    for q, a in zip(pred, starts[:-1]):
        assert np.array_equal(q[0], pose[a])  # each starts at its true start pose


def test_recording_id_follows_the_content(scene):
    trial = scene["trial"]
    assert ro.recording_id_for(trial) == ro.recording_id_for(trial)
    moved = trial.markers.copy()
    moved[10, 0, 0] += 1e-9
    other = Trial(
        times=trial.times, markers=moved, marker_names=trial.marker_names, rate=trial.rate, source=trial.source
    )
    assert ro.recording_id_for(other) != ro.recording_id_for(trial)


def test_a_6d_export_read_alone_writes_its_bodies_without_markers(tmp_path):
    # bodies and no markers (M = 0): the marker and skeleton entities are left out, the bodies written
    from _mocap_fixtures import make_trial

    from agbr_rerun import read_trial
    from agbr_rerun.readers import write_qualisys_6d

    source = make_trial(n_frames=20)
    trial = read_trial(write_qualisys_6d(source, tmp_path / "walk_6D.tsv"))
    assert trial.markers.shape == (20, 0, 3) and trial.bodies
    temporal, _, _ = read_rrd(ro.write_rrd(tmp_path / "walk_6D.rrd", trial))
    name, pose = next(iter(trial.bodies.items()))
    body = temporal[f"/world/bodies/{name}"]
    tracked = np.isfinite(pose[:, 0, 3])
    tr = np.array([r[0] for r in body.column("Transform3D:translation").to_pylist()])
    np.testing.assert_allclose(tr, pose[tracked, :3, 3], atol=1e-6)
    assert "/world/markers" not in temporal and verify(tmp_path / "walk_6D.rrd").returncode == 0


@pytest.mark.parametrize("bad", [np.nan, 1e10])
def test_frame_times_rerun_cannot_index_are_an_error_not_an_empty_recording(tmp_path, bad):
    times = np.arange(5) / 100.0
    times[-1] = bad
    trial = Trial(times, np.zeros((5, 2, 3)), ["a", "b"], 100.0)
    with pytest.raises(AgbrError, match=r"finite frame times within 2\^63 ns"):
        ro.write_rrd(tmp_path / "bad.rrd", trial)
    assert not (tmp_path / "bad.rrd").exists()
