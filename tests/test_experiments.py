"""The experiment runner on the shipped recordings (reduced: BigANT-like experiment, quick mixtures)."""

import json
from pathlib import Path

import numpy as np
import pytest

from agbr_rerun.cli import main
from agbr_rerun.config import DEFAULT_COMPONENTS, PAPER_RECIPE
from agbr_rerun.errors import MocapFormatError, ModelError
from agbr_rerun.evaluate import cross_fitted_calibration, interval_coverage
from agbr_rerun.experiments import (
    CHOSEN,
    DEFAULT_MODELS,
    PROTOCOL_FILE,
    VARIANTS,
    load_manifest,
    load_protocol,
    markdown_table,
    run_experiments,
    run_options,
)
from agbr_rerun.experiments.runner import _folds, _make, experiment_recordings

ROOT = Path(__file__).resolve().parents[1] / "recordings"


@pytest.fixture(scope="module")
def quick_bigant():
    return run_experiments(ROOT, DEFAULT_MODELS, quick=True, experiments=["bigant"], held_out=True)


def test_held_out_rows_predict_each_training_trial_from_the_other(quick_bigant):
    e = quick_bigant.summary["experiments"]["bigant"]
    recs = experiment_recordings(ROOT, "bigant")
    a, b = (recs[name] for name in e["train"])
    for model in ("phase", "gbr"):
        variant = next(v for v in VARIANTS[model] if v.label == e["chosen"][model]["variant"])
        folds = []
        for fit, val in ((b, a), (a, b)):
            p = _make(model, variant, True, None).fit(None, kins=[fit.kin])
            q = p.predict_trial(feats=p.features_from(val.kin))
            folds.append((q.disp_pred, q.disp_cov, q.disp_true))
        pred, true = np.concatenate([f[0] for f in folds]), np.concatenate([f[2] for f in folds])
        row = e["held_out"][model]
        ok = np.isfinite(pred).all(axis=1) & np.isfinite(true).all(axis=1)
        assert row["n_strides"] == ok.sum() >= 55
        raw, cal, scale = cross_fitted_calibration(folds)
        np.testing.assert_allclose(raw[0.9], interval_coverage(pred, np.concatenate([f[1] for f in folds]), true)[0.9])
        for level, key in ((0.5, "50"), (0.9, "90")):
            np.testing.assert_allclose([row[f"raw_coverage_{key}_{c}"] for c in ("x", "y", "theta")], raw[level])
            np.testing.assert_allclose([row[f"coverage_{key}_{c}"] for c in ("x", "y", "theta")], cal[level])
        # the final model's intervals carry the scale fitted on every held-out stride
        np.testing.assert_allclose(row["disp_cov_scale"], scale)
        np.testing.assert_allclose(quick_bigant.pipelines[("bigant", model)].model.disp_cov_scale_, scale)
    assert set(e["held_out"]) == set(e["chosen"])
    # the test rows carry the coverage of their own predictions
    preds = [t.predictions["agbr"] for t in quick_bigant.test_sets[("bigant", "lower")]]
    cover = interval_coverage(
        *(np.concatenate([getattr(q, k) for q in preds]) for k in ("disp_pred", "disp_cov", "disp_true"))
    )
    np.testing.assert_allclose(
        [e["test_sets"]["lower"]["agbr"][f"coverage_90_{c}"] for c in ("x", "y", "theta")], cover[0.9]
    )


def test_summary_has_every_model_and_reference_rows(quick_bigant):
    s = quick_bigant.summary
    json.dumps(s)  # JSON-able as is
    e = s["experiments"]["bigant"]
    assert e["train_conditions"] == [0.5] and e["test_conditions"] == {"lower": [0.25], "higher": [0.75]}
    for ts in ("lower", "higher"):
        rows = e["test_sets"][ts]
        assert set(rows) == {"phase", "geometric", "gbr", "agbr", "gbr:paper", "train_mean", "ridge", "mean", "oracle"}
        n = {m: r["n_strides"] for m, r in rows.items()}
        assert len(set(n.values())) == 1 and n["mean"] >= 55  # same strides for every row: 2 trials × ~30
        # the mean row is 3/√2 by construction; the oracle (true v_b, measured strides) sits near 0
        assert abs(rows["mean"]["loss"] - 3 / np.sqrt(2)) < 1e-9
        assert rows["oracle"]["loss"] < 0.2
        for m in ("phase", "geometric", "gbr", "agbr"):
            assert np.isfinite(rows[m]["loss"]) and rows[m]["loss"] > rows["oracle"]["loss"]
            assert 0 < rows[m]["map_error"] < 3
        # every row names its real configuration; the paper's GBR is branching with TLS slopes
        assert rows["gbr"]["config"].startswith("classic GMR, slope conditional")
        assert rows["gbr:paper"]["config"].startswith("branching, slope tls")
        assert rows["mean"]["config"] == "test-set mean (uses test data)"
        assert rows["train_mean"]["config"] == "training mean stride"
        # the fair references see only training strides: finite, not the test-set identity
        for ref in ("train_mean", "ridge"):
            assert np.isfinite(rows[ref]["loss"]) and rows[ref]["loss"] != rows["mean"]["loss"]
    assert "guard_rate" in e["test_sets"]["lower"]["gbr"]
    assert set(e["chosen"]) == {"phase", "geometric", "gbr", "agbr", "gbr:paper"}
    table = markdown_table(s)
    assert table.count("\n") == 1 + 2 * 9 and "| test-set mean (uses test data) |" in table


def test_predictions_and_pipelines_match_the_manifest(quick_bigant):
    entries = [e for e in load_manifest(ROOT) if e["experiment"] == "bigant" and e["split"] == "test"]
    assert list(quick_bigant.test_sets) == [("bigant", "lower"), ("bigant", "higher")]
    for ts in ("lower", "higher"):
        mine = [e for e in entries if e["test_set"] == ts]
        trials = quick_bigant.test_sets[("bigant", ts)]
        # every prediction keeps its trial's identity: the manifest entry it was made for
        assert [t.entry for t in trials] == mine and [t.name for t in trials] == [e["file"] for e in mine]
        for t, e in zip(trials, mine):
            assert list(t.predictions) == ["phase", "geometric", "gbr", "agbr", "gbr:paper"]
            with np.load(ROOT / e["truth"]) as z:
                assert t.truth_v_body.shape == z["v_body"].shape
            for p in t.predictions.values():
                assert len(p.times) == e["n_frames"]
                assert abs((len(p.stride_starts) - 1) - e["n_strides"]) <= 1
        assert [t.predictions["agbr"] for t in trials] == quick_bigant.predictions[("bigant", ts, "agbr")]
    assert quick_bigant.pipelines[("bigant", "gbr")].model.n_components == 20
    assert quick_bigant.examples == {}  # the branching example only when asked for


def test_paper_variant_is_the_papers_recipe():
    # the data file names the recipe; the runner expands it from config.PAPER_RECIPE and adds the paper's K
    data = json.loads(PROTOCOL_FILE.read_text(encoding="utf-8"))
    for family, extra in (("gbr", {}), ("agbr", {"warm_start": False})):
        (raw,) = [v for v in data["variants"][family] if v["label"] == "paper"]
        assert raw["recipe"] == "paper" and raw["params"] == {"n_components": 60, **extra} and "pipeline" not in raw
        (variant,) = [v for v in VARIANTS[family] if v.label == "paper"]
        assert variant.pipeline == {}
        assert variant.params == {**PAPER_RECIPE, "n_components": DEFAULT_COMPONENTS, **extra}
        model = _make(family, variant, quick=False, n_components=None).model.get_params()
        assert {k: model[k] for k in PAPER_RECIPE} == PAPER_RECIPE, family
        assert model["n_components"] == 60 == DEFAULT_COMPONENTS and model["tls_max_gain"] is None
        if family == "agbr":
            assert model["warm_start"] is False and (model["alpha"], model["beta"], model["c"]) == (1.0, 1.2, 5)


def test_protocol_file_is_the_tables_and_is_checked(tmp_path):
    proto = load_protocol()
    assert proto.variants == VARIANTS and proto.chosen == CHOSEN and proto.path == PROTOCOL_FILE
    assert set(CHOSEN) == {"bigant", "multipod"}
    assert CHOSEN["multipod"] == {
        "geometric": "d12",
        "gbr": "cond-eiv-K10-classic-d12",
        "agbr": "cond-eiv-K10-classic-d12-linear-b1.5",
    }
    assert {f: len(v) for f, v in VARIANTS.items()} == {"phase": 1, "geometric": 3, "gbr": 35, "agbr": 52}
    assert {f: len(proto.candidates(f)) for f in VARIANTS} == {"phase": 1, "geometric": 3, "gbr": 35, "agbr": 51}
    label, opts, params = proto.variant("agbr", "cond-eiv-K10-classic-d8-refitK20")  # still a 3-tuple
    assert opts == {"feature_scale": "eiv", "shape_dims": 8}
    assert params == {"slope": "conditional", "n_components": 10, "branching": False, "refit_components": 20}
    data = json.loads(PROTOCOL_FILE.read_text(encoding="utf-8"))
    bad = {
        "format": ({**data, "version": 99}, "version 1"),
        "recipe": (
            {**data, "variants": {**data["variants"], "gbr": [{"label": "x", "recipe": "nope"}]}},
            "unknown recipe 'nope'",
        ),
        "dup": (
            {**data, "variants": {**data["variants"], "phase": [{"label": "a"}, {"label": "a"}]}},
            "duplicate phase variant labels",
        ),
        "chosen": ({**data, "experiments": {"bigant": {"chosen": {"gbr": "nope"}}}}, "gbr has no variant 'nope'"),
        "key": ({**data, "variants": {"phase": [{"label": "a", "parms": {}}]}}, "unknown variant keys"),
        "family": ({**data, "variants": {"gpr": [{"label": "a"}]}}, "unknown model family 'gpr'"),
        "type": ({**data, "variants": {"phase": [{"label": "a", "params": [1]}]}}, "params must be an object"),
    }
    for name, (obj, msg) in bad.items():
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(obj))
        with pytest.raises(MocapFormatError, match=msg) as err:
            load_protocol(path)
        assert str(path) in str(err.value)


def test_validation_folds_never_use_test_trials_and_selection_picks_lowest():
    class R:
        def __init__(self, c, i):
            self.entry = {"conditions": {"phase_offset": c}, "i": i}

    one = [R(0.5, 0), R(0.5, 1)]
    assert [([f.entry["i"] for f in a], [v.entry["i"] for v in b]) for a, b in _folds(one)] == [([1], [0]), ([0], [1])]
    three = [R(1.05, 0), R(1.1, 1), R(1.15, 2)]
    folds = [([f.entry["i"] for f in a], [v.entry["i"] for v in b]) for a, b in _folds(three)]
    assert folds == [([1, 2], [0]), ([0, 1], [2])]
    # a real selection on the training trials: a 0-harmonic Phase model (a constant v_b) against 5 harmonics
    variants = {"phase": [("h0", {}, {"n_harmonics": 0}), ("h5", {}, {"n_harmonics": 5})]}
    res = run_experiments(ROOT, models=["phase"], experiments=["bigant"], select=True, variants=variants)
    scores = res.summary["experiments"]["bigant"]["variants"]["phase"]
    assert set(scores) == {"h0", "h5"}
    assert res.summary["experiments"]["bigant"]["chosen"]["phase"]["variant"] == min(scores, key=scores.get)


def test_cli_evaluate_writes_summary(tmp_path, capsys):
    out = tmp_path / "e.json"
    md = tmp_path / "e.md"
    # a --config with a variant in the data file's form: Phase with 0 harmonics (a constant v_b)
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"variants": {"phase": [{"label": "h0", "params": {"n_harmonics": 0}}]}, "examples": []}))
    rc = main(
        [
            "evaluate",
            "--recordings",
            str(ROOT),
            "--models",
            "phase",
            "geometric",
            "--config",
            str(cfg),
            "--experiments",
            "bigant",
            "-o",
            str(out),
            "--markdown",
            str(md),
        ]
    )
    assert rc == 0
    s = json.loads(out.read_text())
    rows = s["experiments"]["bigant"]["test_sets"]["higher"]
    assert set(rows) == {"phase", "geometric", "train_mean", "ridge", "mean", "oracle"}
    chosen = s["experiments"]["bigant"]["chosen"]
    assert chosen["phase"]["variant"] == "h0" and chosen["phase"]["params"]["n_harmonics"] == 0
    assert chosen["geometric"]["variant"] == CHOSEN["bigant"]["geometric"]  # the protocol's choice
    assert "| bigant | higher | geometric |" in md.read_text()
    from agbr_rerun.report import Evaluation

    ev = Evaluation.load(tmp_path / "evaluation.npz")
    es = ev.sets[("bigant", "higher")]
    assert es.trials == [
        e["file"]
        for e in load_manifest(ROOT)
        if e["split"] == "test" and e["test_set"] == "higher" and e["experiment"] == "bigant"
    ]
    assert ev.examples == {} and ev.summary == s
    assert "wrote" in capsys.readouterr().out


def test_run_options_merge_the_config_and_reject_bad_keys(tmp_path, capsys):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"models": ["gbr"], "quick": True, "seeds": 3}))
    assert run_options(cfg, models=None, seeds=5, quick=False, select=False) == {
        "models": ["gbr"],
        "quick": True,
        "seeds": 5,
        "select": False,
        "examples": ["branching"],
    }
    for text, msg in (
        ('{"model": ["gbr"]}', "unknown keys \\['model'\\]"),
        ("[1]", "must be a JSON object"),
        ('{"variants": {"phase": [["a", {}]]}}', "\\[label, pipeline options, params\\]"),
        ("{", "cannot read"),
        ('{"models": 5}', "models must be a list of model names, got 5"),
        ('{"models": [5]}', "models must be a list of model names, got \\[5\\]"),
        (
            '{"experiments": "bigant"}',
            "experiments must be a list of experiment names \\(or null: all\\), got 'bigant'",
        ),
        ('{"seeds": 0}', "seeds must be a whole number ≥ 1, got 0"),
        ('{"quick": "yes"}', "quick must be true or false"),
    ):
        cfg.write_text(text)
        with pytest.raises(MocapFormatError, match=msg):
            run_options(cfg)
        assert main(["evaluate", "--recordings", str(ROOT), "--config", str(cfg), "-o", str(tmp_path / "o.json")]) == 2
        err = capsys.readouterr().err
        assert "agbr evaluate: error:" in err and "cfg.json" in err
    assert not (tmp_path / "o.json").exists()
    cfg.write_text('{"experiments": null, "n_components": null}')  # the defaults of run_experiments
    assert run_options(cfg)["experiments"] is None
    with pytest.raises(ValueError, match="n_components must be a whole number of mixture components ≥ 1, got 0"):
        run_options(None, n_components=0)  # was run with the default K
    assert main(["evaluate", "--recordings", str(ROOT), "-K", "0", "-o", str(tmp_path / "o.json")]) == 2
    assert "n_components must be" in capsys.readouterr().err


def test_bad_inputs(tmp_path):
    with pytest.raises(ModelError, match="unknown models"):
        run_experiments(ROOT, models=["nope"])
    with pytest.raises(ModelError, match="seeds must be a positive integer"):
        run_experiments(ROOT, seeds=0)
    with pytest.raises(MocapFormatError, match="manifest"):
        run_experiments(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps([{"file": "x.tsv"}]))
    with pytest.raises(MocapFormatError, match="lacks"):
        run_experiments(tmp_path)
    assert main(["evaluate", "--recordings", str(tmp_path), "-o", str(tmp_path / "o.json")]) == 2


def test_recordings_without_ground_truth(tmp_path):
    # recorded data have no truth: no map error and no oracle row, the rest as usual; the evaluation
    # file keeps the missing truth as None
    from agbr_rerun.report import Evaluation, motility_data

    entries = [
        dict(e, truth=None, file=str(ROOT / e["file"]), bodies_file=str(ROOT / e["bodies_file"]))
        for e in load_manifest(ROOT)
        if e["experiment"] == "bigant" and e["seed"] % 10 == 1
    ]
    (tmp_path / "manifest.json").write_text(json.dumps(entries))
    res = run_experiments(tmp_path, models=["phase"])
    rows = res.summary["experiments"]["bigant"]["test_sets"]["lower"]
    assert set(rows) == {"phase", "train_mean", "ridge", "mean"}
    assert "map_error" not in rows["phase"] and rows["phase"]["n_strides"] > 25
    assert abs(rows["mean"]["loss"] - 3 / np.sqrt(2)) < 1e-9
    assert all(t.truth_v_body is None for ts in res.test_sets.values() for t in ts)
    ev = Evaluation.from_result(res)
    ev = Evaluation.load(ev.save(tmp_path / "evaluation.npz"))
    assert ev.sets[("bigant", "lower")].truth_v_body == [None] and motility_data(ev.sets[("bigant", "lower")]) is None


def test_fixed_variant_rows_and_unknown_variant():
    res = run_experiments(ROOT, models=["geometric", "gbr:paper"], experiments=["bigant"], quick=True)
    rows = res.summary["experiments"]["bigant"]["test_sets"]["lower"]
    assert "gbr:paper" in rows and res.summary["experiments"]["bigant"]["chosen"]["gbr:paper"]["variant"] == "paper"
    assert res.pipelines[("bigant", "gbr:paper")].model.get_params()["tls"] == "plain"
    with pytest.raises(ModelError, match="unknown models"):
        run_experiments(ROOT, models=["gbr:nope"])
    with pytest.raises(ModelError, match="variant phase:h: .*n_harm"):  # a parameter the model does not take
        run_experiments(ROOT, models=["phase"], experiments=["bigant"], variants={"phase": [("h", {}, {"n_harm": 1})]})


def test_bigant_extrapolation_ordering_of_the_paper(quick_bigant):
    # The paper's claim on BigANT: A-GBR better than Geometric, Geometric better than Phase, on both
    # extrapolation sets. Measured (quick, K = 20): lower phase 6.37, geometric 2.92, gbr 1.09, agbr 1.17;
    # higher 4.29, 2.27, 1.10, 0.76. (The Multipod is tested below.)
    for ts in ("lower", "higher"):
        r = {m: v["loss"] for m, v in quick_bigant.summary["experiments"]["bigant"]["test_sets"][ts].items()}
        assert r["agbr"] < r["geometric"] < r["phase"], (ts, r)
        assert r["gbr"] < r["geometric"], (ts, r)


@pytest.mark.parametrize("exp", ["bigant", "multipod"])
def test_oracle_is_the_noise_floor_on_both_robots(exp):
    from agbr_rerun.evaluate import stride_displacements, stride_loss
    from agbr_rerun.experiments import load_recordings, oracle_velocity
    from agbr_rerun.pipeline import MotilityPipeline

    recs = load_recordings(ROOT, [e for e in load_manifest(ROOT) if e["experiment"] == exp], MotilityPipeline("phase"))
    meas, orc, raw = [], [], []
    for r in recs:
        starts, dt = r.truth["stride_starts"], 1.0 / r.kin.rate
        meas.append(stride_displacements(r.kin.v_body, starts, dt))
        orc.append(stride_displacements(oracle_velocity(r.kin, r.truth), starts, dt))
        np.testing.assert_array_equal(r.truth_v_body, oracle_velocity(r.kin, r.truth))
        raw.append(stride_displacements(r.truth["v_body"], starts, dt))
    meas, orc, raw = map(np.concatenate, (meas, orc, raw))
    # 0.3 mm marker noise through the Savitzky–Golay derivative: measured 0.03–0.05 (BigANT, 6D body)
    # and 0.117 (Multipod, marker-only frame; 0.08–0.10 on session 1's recordings); a model-free bound
    # well below any model (≥ 0.7)
    assert stride_loss(orc, meas) < 0.15
    if exp == "multipod":  # the marker frame's origin is the markers' centroid, not the simulator's
        assert stride_loss(raw, meas) > 1.5 * stride_loss(orc, meas)


def test_multipod_extrapolation_over_seeds():
    # The full Multipod experiment with the recorded validation choice (`CHOSEN`, no test trial in it),
    # the mixtures refitted with random_state 0–4. What holds over seeds, not just for seed 0 (session 2):
    # A-GBR beats GBR on both sets (mean −0.06 lower, −0.38 higher); on the lower set the paper's ordering
    # holds on the seed mean (A-GBR 1.96 ± 0.10, GBR 2.03 ± 0.12, Geometric 2.25, Phase 2.95). On the higher
    # set A-GBR only ties Geometric (2.57 ± 0.26 vs 2.68) and no model beats the mean row (2.12): not asserted.
    res = run_experiments(ROOT, experiments=["multipod"], seeds=5)
    assert res.summary["seeds"] == 5
    for ts in ("lower", "higher"):
        r = res.summary["experiments"]["multipod"]["test_sets"][ts]
        a, g = np.array(r["agbr"]["seed_losses"]), np.array(r["gbr"]["seed_losses"])
        assert len(a) == len(g) == 5 and a[0] == r["agbr"]["loss"], (ts, r["agbr"])
        assert abs(r["agbr"]["loss_mean"] - a.mean()) < 1e-12 and r["agbr"]["loss_se"] > 0
        assert (a - g).mean() < 0 and (a < g).sum() >= 4, (ts, a, g)
        assert r["geometric"]["loss"] < r["phase"]["loss"] and "seed_losses" not in r["geometric"], (ts, r)
    low = res.summary["experiments"]["multipod"]["test_sets"]["lower"]
    assert low["agbr"]["loss_mean"] < low["geometric"]["loss"] < low["phase"]["loss"], low
    assert "loss, 5 seeds" in markdown_table(res.summary)


def _tiny_selection(backend=None):
    mix = {"slope": "conditional", "branching": False, "max_iter": 15}
    variants = {"gbr": [("a", {"train_every": 6}, mix), ("b", {"train_every": 6, "shape_dims": 8}, mix)]}
    return run_experiments(
        ROOT,
        ["phase", "gbr"],
        quick=True,
        experiments=["bigant"],
        select=True,
        select_seeds=2,
        seeds=2,
        n_components=3,
        variants=variants,
        backend=backend,
    )


@pytest.mark.slow
def test_selection_and_seeds_on_a_local_pool_of_2_workers_equal_the_serial_run():
    from test_protocol import without_seconds

    from agbr_rerun.batch import LocalPool

    serial = _tiny_selection()
    with LocalPool(2) as pool:
        pooled = _tiny_selection(pool)
    assert without_seconds(pooled.summary) == without_seconds(serial.summary)
    e = serial.summary["experiments"]["bigant"]
    assert set(e["variants"]["gbr"]) == {"a", "b"} and len(e["test_sets"]["lower"]["gbr"]["seed_losses"]) == 2
