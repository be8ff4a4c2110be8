"""`agbr report` on a quick run of the BigANT experiment (one trial per condition): every figure is a
real PNG, the report references it, and each figure's saved data is recomputed here from the evaluation
objects (`run_experiments`' predictions, the `.truth.npz` files, the branching example). The report
draws from the evaluation file alone: it never imports the simulator or the examples."""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from _env import child_env
from scipy.stats import gaussian_kde

from agbr_rerun import report
from agbr_rerun.errors import MocapFormatError
from agbr_rerun.experiments import run_experiments
from agbr_rerun.se2 import change_body_frame, rigid_offset
from agbr_rerun.synth.recordings import build_recordings, recording_plan

AGBR = Path(sys.executable).with_name("agbr")
MODELS = ("phase", "geometric", "gbr", "agbr")
SETS = ("lower", "higher")


def _env():
    return child_env("DISPLAY", "WAYLAND_DISPLAY", "MPLBACKEND")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    base = tmp_path_factory.mktemp("report")
    plan = [p for p in recording_plan() if p["robot"] == "bigant" and p["seed"] % 10 == 1]
    build_recordings(base / "rec", plan)
    result = run_experiments(base / "rec", quick=True, examples=["branching"])
    ev_dir = base / "eval"
    report.save_evaluation(result, ev_dir / "summary.json")
    # `agbr report` in a fresh interpreter, which then lists the package modules it imported
    code = (
        "import sys; from agbr_rerun.cli import main; rc = main(sys.argv[1:]); "
        "print('MODULES', sorted(m for m in sys.modules if m.startswith('agbr_rerun'))); sys.exit(rc)"
    )
    res = subprocess.run(
        [sys.executable, "-c", code, "report", str(ev_dir), "-o", str(base / "out")],
        capture_output=True,
        text=True,
        env=_env(),
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    index = json.loads((base / "out" / "report.json").read_text())
    manifest = json.loads((base / "rec" / "manifest.json").read_text())
    return dict(base=base, out=base / "out", result=result, index=index, manifest=manifest, ev=ev_dir, res=res)


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR", path
    return struct.unpack(">II", head[16:24])


def _preds(run, ts, model):
    return run["result"].predictions[("bigant", ts, model)]


def test_every_figure_is_a_sensible_png(run):
    names = {f["name"] for f in run["index"]}
    want = {f"{kind}_bigant_{ts}" for kind in ("trajectories", "distributions", "motility") for ts in SETS}
    assert names == want | {"loss", "branching", "calibration"}
    for f in run["index"]:
        png = run["out"] / f["png"]
        w, h = _png_size(png)
        assert 500 <= w <= 3000 and 300 <= h <= 3000, (f["png"], w, h)
        assert png.stat().st_size > 20_000  # a drawn figure, not an empty canvas
        assert (run["out"] / f["data"]).stat().st_size > 100
    assert "wrote 9 figures" in run["res"].stdout


def test_the_report_needs_neither_the_simulator_nor_the_examples(run):
    modules = json.loads(run["res"].stdout.split("MODULES ", 1)[1].replace("'", '"'))
    assert "agbr_rerun.report.figures" in modules
    assert not [m for m in modules if m.startswith(("agbr_rerun.synth", "agbr_rerun.examples"))], modules


def test_report_references_every_figure_and_its_data(run):
    md = (run["out"] / "report.md").read_text()
    for f in run["index"]:
        assert f"]({f['png']})" in md and f"]({f['data']})" in md
        assert f["caption"][:60] in md
    assert md.count("![") == len(run["index"])
    assert "| bigant | lower | agbr |" in md  # the loss table itself


def _se2(p):
    c, s = np.cos(p[2]), np.sin(p[2])
    return np.array([[c, -s, p[0]], [s, c, p[1]], [0, 0, 1.0]])


def _pose(G):
    return np.array([G[0, 2], G[1, 2], math.atan2(G[1, 0], G[0, 0])])


@pytest.mark.parametrize("ts", SETS)
def test_trajectory_data_matches_the_predictions(run, ts):
    d = pl.read_csv(run["out"] / f"trajectories_bigant_{ts}.csv")
    for model in MODELS:
        (p,) = _preds(run, ts, model)
        rows = d.filter(pl.col("model") == model).sort("stride")
        good = np.flatnonzero(np.isfinite(p.disp_pred).all(1) & np.isfinite(p.disp_true).all(1))
        np.testing.assert_array_equal(rows["stride"].to_numpy(), good)
        s = rows["stride"].to_numpy()
        starts = p.stride_starts[s]
        np.testing.assert_allclose(rows.select("true_x", "true_y", "true_theta").to_numpy(), p.disp_true[s], rtol=1e-12)
        np.testing.assert_allclose(rows.select("pred_x", "pred_y", "pred_theta").to_numpy(), p.disp_pred[s], rtol=1e-12)
        np.testing.assert_allclose(
            rows.select("start_x", "start_y", "start_theta").to_numpy(), p.pose[starts], rtol=1e-12
        )
        ends = np.array([_pose(_se2(p.pose[a]) @ _se2(dp)) for a, dp in zip(starts, p.disp_pred[s])])
        got = rows.select("end_x", "end_y", "end_theta").to_numpy()
        np.testing.assert_allclose(got[:, :2], ends[:, :2], atol=1e-9)
        np.testing.assert_allclose(np.angle(np.exp(1j * (got[:, 2] - ends[:, 2]))), 0, atol=1e-9)
        # markers sit at the same phase of every cycle: stride starts are section crossings
        ph = rows["phase_start"].to_numpy()
        assert np.abs(np.angle(np.exp(1j * ph))).max() < 0.3
        # the plotted window: 6 consecutive strides dead-reckoned from the measured start
        win = rows.filter(pl.col("chain_x").is_not_nan())
        w = win["stride"].to_numpy()
        assert len(w) == 6 and (np.diff(w) == 1).all()
        G = _se2(p.pose[p.stride_starts[w[0]]])
        for k, si in enumerate(w):
            G = G @ _se2(p.disp_pred[si])
            np.testing.assert_allclose(win.select("chain_x", "chain_y").to_numpy()[k], _pose(G)[:2], atol=1e-9)


@pytest.mark.parametrize("ts", SETS)
def test_distribution_data_is_the_kde_of_the_strides(run, ts):
    d = json.loads((run["out"] / f"distributions_bigant_{ts}.json").read_text())
    for k, c in enumerate(("x", "y", "theta")):
        block = d["coords"][c]
        for key, make in (("values", lambda t, q: (t, q)), ("residuals", lambda t, q: (t - t.mean(), q - t))):
            grid = np.asarray(block[key]["grid"])
            for model in MODELS:
                (p,) = _preds(run, ts, model)
                ok = np.isfinite(p.disp_pred).all(1) & np.isfinite(p.disp_true).all(1)
                t, q = make(p.disp_true[ok, k], p.disp_pred[ok, k])
                src = block[key]["sources"]
                kde = gaussian_kde(q)
                np.testing.assert_allclose(src[model]["density"], kde(grid), rtol=1e-9, atol=1e-12)
                assert src[model]["median"] == pytest.approx(np.median(q), rel=1e-12)
                assert src[model]["bandwidth"] == pytest.approx(np.sqrt(kde.covariance[0, 0]), rel=1e-12)
                truth = src["truth" if key == "values" else "truth - mean"]
                np.testing.assert_allclose(truth["density"], gaussian_kde(t)(grid), rtol=1e-9, atol=1e-12)
            # the truth's density mass lies on the plotted grid
            dens = np.asarray(block[key]["sources"]["truth" if key == "values" else "truth - mean"]["density"])
            assert 0.9 < np.trapezoid(dens, grid) < 1.01
        (p,) = _preds(run, ts, "agbr")
        finite = p.disp_pred[np.isfinite(p.disp_pred).all(1), k]
        assert sorted(block["observed"]["agbr"]) == pytest.approx(sorted(finite))


def test_loss_data_matches_the_evaluation(run):
    d = pl.read_csv(run["out"] / "loss.csv")
    summary = run["result"].summary["experiments"]["bigant"]["test_sets"]
    assert d.height == sum(len(v) for v in summary.values())
    for ts in SETS:
        for model in MODELS:
            row = d.filter((pl.col("test_set") == ts) & (pl.col("model") == model)).row(0, named=True)
            assert row["loss"] == pytest.approx(summary[ts][model]["loss"], rel=1e-12)
            (p,) = _preds(run, ts, model)
            ok = np.isfinite(p.disp_pred).all(1) & np.isfinite(p.disp_true).all(1)
            res, tr = p.disp_pred[ok] - p.disp_true[ok], p.disp_true[ok]
            loss = sum(np.sqrt(np.mean(res[:, k] ** 2)) / (math.sqrt(2) * tr[:, k].std()) for k in range(3))
            assert row["loss"] == pytest.approx(loss, rel=1e-9)
            assert row["n_strides"] == ok.sum()
        mean = d.filter((pl.col("test_set") == ts) & (pl.col("model") == "mean"))["loss"][0]
        assert mean == pytest.approx(3 / math.sqrt(2), rel=1e-6)


def test_branching_data_matches_the_example(run):
    from agbr_rerun.examples import branching as br

    d = json.loads((run["out"] / "branching.json").read_text())
    assert d == run["result"].examples["branching"]  # computed by the runner, carried by the evaluation file
    prm = d["params"]
    x, y = br.sample(prm["n"], prm["sigma"], prm["seed"])
    np.testing.assert_array_equal(d["samples"]["x"], x)
    model = br.fit(x, y, prm["n_components"], prm["seed"])
    xp = np.asarray(d["x_path"])
    plus, minus = br.branch_values(xp)
    np.testing.assert_allclose(d["gbr_plus"], br.follow(model, xp, plus[0]), atol=1e-9)
    np.testing.assert_allclose(d["gbr_minus"], br.follow(model, xp, minus[0]), atol=1e-9)
    np.testing.assert_allclose(d["classic"], br.classic(model, xp), atol=1e-9)
    assert d["errors"]["gbr_plus"] == pytest.approx(np.abs(np.asarray(d["gbr_plus"]) - plus).max())
    assert max(d["errors"]["gbr_plus"], d["errors"]["gbr_minus"]) < 0.15 < 0.5 < d["errors"]["classic_plus"]
    # the ellipses are in data coordinates (x, y): after EM, the mixture's mean and total covariance
    # are the samples' own
    w, mu, S = np.asarray(d["weights"]), np.asarray(d["means"]), np.asarray(d["covariances"])
    XY = np.c_[x, y]
    np.testing.assert_allclose(w @ mu, XY.mean(0), atol=1e-6)
    total = np.einsum("k,kij->ij", w, S + mu[:, :, None] * mu[:, None, :]) - np.outer(w @ mu, w @ mu)
    np.testing.assert_allclose(total, np.cov(XY.T, bias=True), atol=1e-4)


@pytest.mark.parametrize("ts", SETS)
def test_motility_data_matches_the_true_motility_map(run, ts):
    d = json.loads((run["out"] / f"motility_bigant_{ts}.json").read_text())
    (entry,) = [e for e in run["manifest"] if e["split"] == "test" and e["test_set"] == ts]
    with np.load(run["base"] / "rec" / entry["truth"]) as z:
        v_true, pose_true = z["v_body"], z["pose"]
    summary = run["result"].summary["experiments"]["bigant"]["test_sets"][ts]
    for model in MODELS:
        (p,) = _preds(run, ts, model)
        # the true v_b in the measured body frame (fixed offset fitted on the poses), as the summary scores it
        tv = change_body_frame(v_true, rigid_offset(p.pose, pose_true))
        ok = np.isfinite(p.v_onestep).all(1)
        err = np.sqrt(np.mean((p.v_onestep[ok] - tv[ok]) ** 2, 0)) / tv[ok].std(0)
        got = d["models"][model]
        np.testing.assert_allclose(got["error"], err, rtol=1e-9)
        assert got["n_frames"] == ok.sum() > 0.8 * len(tv)
        np.testing.assert_allclose(
            got["error"], [summary[model][f"map_error_{c}"] for c in ("x", "y", "theta")], rtol=1e-9
        )


def test_evaluation_file_round_trips(run):
    ev = report.Evaluation.load(run["ev"] / report.EVALUATION_FILE)
    assert ev.examples == run["result"].examples and set(ev.examples) == {"branching"}
    assert ev.summary == json.loads((run["ev"] / "summary.json").read_text()) == run["result"].summary
    for (exp, ts), trials in run["result"].test_sets.items():
        es = ev.sets[(exp, ts)]
        assert es.trials == [t.name for t in trials] == [t.entry["file"] for t in trials]
        for got, t in zip(es.truth_v_body, trials, strict=True):
            np.testing.assert_array_equal(got, t.truth_v_body)
    for (exp, ts, model), preds in run["result"].predictions.items():
        (q,) = ev.sets[(exp, ts)].predictions[model]
        for name in (
            "disp_cov",
            "times",
            "pose",
            "v_body",
            "phase",
            "v_onestep",
            "v_rollout",
            "stride_starts",
            "disp_true",
            "disp_pred",
            "stride_valid",
        ):
            np.testing.assert_array_equal(getattr(q, name), getattr(preds[0], name), err_msg=name)
        if model in ("gbr", "agbr"):
            np.testing.assert_array_equal(q.guard_fired, preds[0].guard_fired)
        else:
            assert q.guard_fired is None and preds[0].guard_fired is None
    assert (
        ev.summary["experiments"]["bigant"]["test_sets"]["lower"]["agbr"]["loss"]
        == run["result"].summary["experiments"]["bigant"]["test_sets"]["lower"]["agbr"]["loss"]
    )


def test_bad_sources_are_typed_errors(tmp_path):
    np.savez(tmp_path / "evaluation.npz", x=np.arange(3))
    with pytest.raises(MocapFormatError, match="evaluation.npz"):
        report.write_report(tmp_path, tmp_path / "out")
    (tmp_path / "text").mkdir()
    (tmp_path / "text" / "evaluation.npz").write_text("name,age\nbob,3\n")
    with pytest.raises(MocapFormatError, match="not an .npz archive") as err:
        report.Evaluation.load(tmp_path / "text" / "evaluation.npz")
    assert "pickle" not in str(err.value)
    (tmp_path / "s.json").write_text('{"experiments": 3}')
    with pytest.raises(MocapFormatError, match="s.json"):
        report.write_report(tmp_path / "s.json", tmp_path / "out")
    res = subprocess.run(
        [str(AGBR), "report", str(tmp_path / "missing.json"), "-o", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        env=_env(),
        timeout=60,
    )
    assert res.returncode == 2 and "missing.json" in res.stderr and "Traceback" not in res.stderr


def test_summary_alone_gives_the_loss_figure_without_a_display(run, tmp_path):
    (tmp_path / "summary.json").write_text((run["ev"] / "summary.json").read_text())
    code = (
        "import sys; from agbr_rerun.report import write_report; "
        f"f = write_report({str(tmp_path / 'summary.json')!r}, {str(tmp_path / 'out')!r}); "
        "assert 'matplotlib.pyplot' not in sys.modules; print([x.name for x in f])"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(), timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() == "['loss']"
    assert "no `evaluation.npz`" in (tmp_path / "out" / "report.md").read_text()
    assert pl.read_csv(tmp_path / "out" / "loss.csv").equals(pl.read_csv(run["out"] / "loss.csv"))


def test_no_branching_and_an_evaluation_without_the_example(run, tmp_path):
    ev = report.Evaluation.load(run["ev"] / report.EVALUATION_FILE)
    ev.sets = {}
    assert [f.name for f in report.write_report(ev, tmp_path / "a", branching=False)] == ["loss"]
    ev.examples = {}
    assert [f.name for f in report.write_report(ev, tmp_path / "b")] == ["loss"]


def test_a_model_without_predictions_leaves_the_others_drawn(run):
    import dataclasses

    ev = report.Evaluation.load(run["ev"] / report.EVALUATION_FILE)
    es = ev.sets[("bigant", "lower")]
    es.predictions["agbr"] = [
        dataclasses.replace(p, disp_pred=np.full_like(p.disp_pred, np.nan), v_rollout=np.full_like(p.v_rollout, np.nan))
        for p in es.predictions["agbr"]
    ]
    d = report.distribution_data(es)
    assert d["coords"]["theta"]["values"]["sources"]["agbr"]["n"] == 0
    assert d["coords"]["theta"]["values"]["sources"]["agbr"]["density"] is None
    assert d["coords"]["theta"]["values"]["sources"]["gbr"]["n"] > 20
    fig, rows = report.trajectory_figure(es)
    assert {r["model"] for r in rows} == {"phase", "geometric", "gbr"}
    assert len(report.stride_window(es, 0, 6)) == 6
    assert len(fig.axes[0].lines) == 2 + 2 * 3  # measured path + its markers, path + markers per model
    report.distribution_figure(es)


def test_calibration_data_is_the_coverage_of_the_stride_covariances(run):
    from scipy.stats import norm

    d = json.loads((run["out"] / "calibration.json").read_text())
    assert d["levels"] == [0.5, 0.9] and d["coords"] == ["x", "y", "theta"]
    panels = {(p["experiment"], p["set"]): p for p in d["panels"]}
    assert set(panels) == {("bigant", ts) for ts in SETS}  # no held-out rows in this summary
    for ts in SETS:
        for model in MODELS:
            (p,) = _preds(run, ts, model)
            ok = np.isfinite(p.disp_pred).all(1) & np.isfinite(p.disp_true).all(1)
            sd = np.sqrt(np.diagonal(p.disp_cov[ok], axis1=1, axis2=2))
            z = np.abs(p.disp_true[ok] - p.disp_pred[ok]) / sd
            got = panels[("bigant", ts)]["models"][model]
            assert got["n_strides"] == ok.sum() > 20
            for level in (0.5, 0.9):
                want = (z <= norm.ppf(0.5 + level / 2)).mean(axis=0)
                np.testing.assert_allclose(got["coverage"][f"{int(100 * level)}"], want, rtol=1e-12)


def test_held_out_coverage_from_the_summary_is_a_panel_of_its_own(run):
    from agbr_rerun.report.data import calibration_data

    ev = report.Evaluation.load(run["ev"] / report.EVALUATION_FILE)
    summary = json.loads(json.dumps(ev.summary))
    row = {f"coverage_{lv}_{c}": 0.1 * i for i, (lv, c) in enumerate((a, b) for a in (50, 90) for b in "xy")}
    row |= {"coverage_50_theta": 0.5, "coverage_90_theta": 0.9, "n_strides": 40}
    summary["experiments"]["bigant"]["held_out"] = {"gbr": row, "phase": {"n_strides": 3}}  # phase: no coverage
    d = calibration_data(summary, list(ev.sets.values()))
    held = d["panels"][0]
    assert held["kind"] == "held-out" and held["experiment"] == "bigant" and list(held["models"]) == ["gbr"]
    assert held["models"]["gbr"]["coverage"] == {"50": [0.0, 0.1, 0.5], "90": [0.2, 0.30000000000000004, 0.9]}
    fig, _ = report.figures.calibration_figure(summary, list(ev.sets.values()))
    assert len(fig.axes) == 2 * (1 + len(SETS))


def test_references_are_lines_not_bars(run):
    from agbr_rerun.config import REFERENCE_COLORS

    fig, rows = report.loss_figure(run["result"].summary)
    ax = fig.axes[0]
    bar_labels = {c.get_label() for c in ax.containers}
    assert bar_labels == {"Phase", "Geometric", "GBR", "A-GBR"}
    refs = {r["model"] for r in rows} - set(MODELS)
    assert refs == {"train_mean", "ridge", "mean", "oracle"}
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    lines = {lc.get_label(): lc for lc in ax.collections}
    for ref, uses_test in (("train_mean", False), ("ridge", False), ("mean", True), ("oracle", True)):
        (label,) = [t for t in legend if t == report.figures.REFERENCE_STYLE[ref][1]]
        assert ("uses test data" in label) is uses_test
        color = lines[label].get_colors()[0]
        np.testing.assert_allclose(color[:3], matplotlib_rgb(REFERENCE_COLORS[ref]))
    assert len(set(REFERENCE_COLORS.values())) == len(REFERENCE_COLORS)


def matplotlib_rgb(hex_color):
    from matplotlib.colors import to_rgb

    return to_rgb(hex_color)


def test_an_evaluation_file_of_version_3_reads_without_covariances(run, tmp_path):
    with np.load(run["ev"] / report.EVALUATION_FILE) as z:
        arrays = {k: z[k] for k in z.files if not k.endswith("disp_cov")}
    meta = json.loads(str(arrays["__meta__"]))
    meta["version"] = 3
    arrays["__meta__"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "evaluation.npz", **arrays)
    ev = report.Evaluation.load(tmp_path / "evaluation.npz")
    (p,) = ev.sets[("bigant", "lower")].predictions["gbr"]
    assert p.disp_cov is None and p.disp_pred.shape[1] == 3
    assert [f.name for f in report.write_report(ev, tmp_path / "out", branching=False) if f.name == "calibration"] == []
