"""MotilityPipeline on the shipped BigANT-like recordings (ground truth from the .truth.npz files)."""

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from agbr_rerun import read_trial
from agbr_rerun.errors import ModelError
from agbr_rerun.evaluate import stride_displacement_cov, stride_displacements
from agbr_rerun.pipeline import MotilityPipeline, TrialPrediction, load_model
from agbr_rerun.se2 import stride_batch

ROOT = Path(__file__).resolve().parents[1] / "recordings"


def _entries(**match):
    entries = json.loads((ROOT / "manifest.json").read_text())
    return [e for e in entries if all(e.get(k) == v for k, v in match.items())]


def _load(entry):
    trial = read_trial(ROOT / entry["file"])
    if entry.get("bodies_file"):
        trial.bodies = read_trial(ROOT / entry["bodies_file"]).bodies
    with np.load(ROOT / entry["truth"], allow_pickle=False) as z:
        return trial, z["v_body"]


@pytest.fixture(scope="module")
def hexapod():
    train = _entries(experiment="bigant", split="train")
    assert len(train) >= 2
    return [_load(e) for e in train]


def _map_error(pred, v_true):
    ok = np.isfinite(pred).all(axis=1)
    return float(np.mean(np.sqrt(np.mean((pred[ok] - v_true[ok]) ** 2, axis=0)) / v_true[ok].std(axis=0)))


@pytest.fixture(scope="module")
def fitted(hexapod):
    (tr, _), (held, held_v) = hexapod[0], hexapod[1]
    out = {}
    for name, params in [("phase", {}), ("gbr", {"n_components": 20, "slope": "conditional", "max_iter": 100})]:
        p = MotilityPipeline(name, model_params=params, feature_scale="eiv" if name == "gbr" else "model")
        out[name] = p.fit([tr])
    return out, held, held_v


def test_gbr_beats_phase_model_on_held_out_frames_of_the_training_condition(fitted):
    pipes, held, held_v = fitted
    err = {name: _map_error(p.predict_trial(held).v_onestep, held_v) for name, p in pipes.items()}
    # measured: phase 0.73, geometric 0.76, GBR 0.58 (mean over v_x, v_y, ω of RMS error / std of the true v_b)
    assert err["gbr"] < err["phase"] - 0.05, err
    assert err["gbr"] < 0.8


def test_prediction_record_is_consistent(fitted):
    pipes, held, held_v = fitted
    pr = pipes["gbr"].predict_trial(held)
    assert isinstance(pr, TrialPrediction) and pr.model_name == "gbr"
    T, S = held.n_frames, len(pr.stride_starts) - 1
    assert pr.pose.shape == pr.v_body.shape == pr.v_onestep.shape == pr.v_rollout.shape == (T, 3)
    assert pr.disp_true.shape == pr.disp_pred.shape == (S, 3) and pr.stride_valid.shape == (S,)
    assert S >= 25 and pr.stride_valid.sum() >= S - 3
    inside = np.zeros(T, bool)
    for i in np.flatnonzero(pr.stride_valid):
        inside[pr.stride_starts[i] : pr.stride_starts[i + 1]] = True
    assert np.isfinite(pr.v_rollout[inside]).all() and np.isnan(pr.v_rollout[~inside]).all()
    np.testing.assert_allclose(pr.weights[inside].sum(axis=1), 1.0, atol=1e-9)
    assert pr.guard_fired.dtype == bool and pr.guard_fired.shape == (T,)
    # disp_true is the measured v_b integrated over each stride from the stride's start frame
    np.testing.assert_allclose(
        pr.disp_true[pr.stride_valid], stride_displacements(pr.v_body, pr.stride_starts, 1 / held.rate)[pr.stride_valid]
    )
    # the measured stride displacement agrees with the true v_b integrated over the same frames
    truth_disp = stride_displacements(held_v, pr.stride_starts, 1 / held.rate)[pr.stride_valid]
    assert np.abs(truth_disp - pr.disp_true[pr.stride_valid]).max(axis=0)[0] < 0.01  # m, per stride
    assert np.isnan(pr.disp_pred[~pr.stride_valid]).all()


def test_prediction_record_carries_the_stride_covariances(fitted):
    """disp_cov (S, 3, 3): the rollout's per-step covariances propagated over each valid stride (NaN for
    the others), positive definite, and scaled by the model's calibration when it has one."""
    pipes, held, _ = fitted
    for p in pipes.values():
        pr = p.predict_trial(held)
        S, ok = len(pr.stride_starts) - 1, pr.stride_valid
        assert pr.disp_cov.shape == (S, 3, 3) and np.isnan(pr.disp_cov[~ok]).all()
        assert (np.linalg.eigvalsh(pr.disp_cov[ok]) > 0).all()
        f = p.features(held)
        batch = stride_batch(pr.stride_starts, np.flatnonzero(ok))
        y, cov = p.model.rollout(
            batch.gather(f.X), pr.v_body[pr.stride_starts[:-1][ok] - 1], phase=batch.gather(f.phase), return_cov=True
        )
        np.testing.assert_allclose(
            pr.disp_cov[ok], stride_displacement_cov(y, cov, batch.inside, 1 / held.rate), rtol=1e-12, atol=0
        )
        white = p.predict_trial(held, correlation=0.0)
        np.testing.assert_array_equal(white.disp_pred, pr.disp_pred)
        assert (
            np.diagonal(white.disp_cov[ok], axis1=1, axis2=2) < np.diagonal(pr.disp_cov[ok], axis1=1, axis2=2)
        ).all()
        try:
            p.model.set_disp_cov_scale([2.0, 1.0, 0.5])
            scaled = p.predict_trial(held)
        finally:
            p.model.set_disp_cov_scale(None)
        np.testing.assert_allclose(scaled.disp_cov[ok], pr.disp_cov[ok] * np.outer([2.0, 1.0, 0.5], [2.0, 1.0, 0.5]))


def test_save_load_gives_identical_predictions(fitted, tmp_path):
    pipes, held, _ = fitted
    for name, p in pipes.items():
        path = p.save(tmp_path / f"{name}.npz")
        q = load_model(path)
        a, b = p.predict_trial(held), q.predict_trial(held)
        for field in ("v_onestep", "v_rollout", "disp_pred", "phase", "disp_cov"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    # a model file that is not a pipeline, and a tampered pipeline file
    pipes["gbr"].model.save(tmp_path / "bare.npz")
    with pytest.raises(ModelError, match="MotilityPipeline"):
        load_model(tmp_path / "bare.npz")
    raw = bytearray((tmp_path / "phase.npz").read_bytes())
    # one byte of the model's coefficients (a byte of a zip timestamp would change nothing that is loaded)
    with zipfile.ZipFile(tmp_path / "phase.npz") as zf:
        info = max(zf.infolist(), key=lambda i: i.file_size)
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    raw[start + info.compress_size // 2] ^= 0xFF
    (tmp_path / "bad.npz").write_bytes(bytes(raw))
    with pytest.raises(ModelError):
        load_model(tmp_path / "bad.npz")


def test_marker_only_pipeline_shares_one_body_layout(hexapod):
    trials = [t for t, _ in hexapod]
    for t in trials:
        t.bodies = {}
    try:
        p = MotilityPipeline("geometric").fit(trials[:1])
        assert p.body_layout_.shape == (4, 3)
        k = p.kinematics(trials[1])
        np.testing.assert_array_equal(k.layout, p.body_layout_)
        ok = k.valid
        assert np.corrcoef(k.v_body[ok, 0], hexapod[1][1][ok, 0])[0, 1] > 0.98
    finally:
        for (t, _), e in zip(hexapod, _entries(experiment="bigant", split="train")):
            t.bodies = read_trial(ROOT / e["bodies_file"]).bodies


def test_bad_inputs(hexapod):
    with pytest.raises(ModelError, match="unknown model"):
        MotilityPipeline("nope")
    with pytest.raises(ModelError, match="not fitted"):
        MotilityPipeline("phase").predict_trial(hexapod[0][0])
    with pytest.raises(ModelError, match="at least one"):
        MotilityPipeline("phase").fit([])
    with pytest.raises(ModelError, match="feature_scale"):
        MotilityPipeline("gbr", feature_scale="bogus")


def test_agbr_warm_start_on_eiv_scaled_features(hexapod):
    """The refit warm-started from the first mixture works on EIV-scaled data (sklearn used to reject
    the inverted covariances as precisions_init) and predicts as well as a cold refit."""
    (tr, _), (held, held_v) = hexapod[0], hexapod[1]
    params = {"n_components": 30, "slope": "conditional", "branching": False}
    err, iters = {}, {}
    for warm in (True, False):
        p = MotilityPipeline(
            "agbr", model_params={**params, "warm_start": warm}, feature_scale="eiv", shape_dims=8
        ).fit([tr])
        err[warm], iters[warm] = _map_error(p.predict_trial(held).v_onestep, held_v), p.model.n_iter_
        assert p.model.n_augmented_ > 0 and p.model.converged_
    # measured: map error 0.487 (warm) vs 0.664 (cold); refit EM iterations 12 vs 24
    assert err[True] < 0.8 and err[True] < 1.1 * err[False], err
    assert iters[True] < iters[False], iters


def test_pipeline_state_accepts_only_its_own_options(fitted):
    pipes, _, _ = fitted
    arrays, meta = pipes["phase"].get_state()
    assert MotilityPipeline.from_state(arrays, meta).shape_dims == pipes["phase"].shape_dims
    with pytest.raises(ModelError, match="unknown \\['predict_trial'\\]"):
        MotilityPipeline.from_state(arrays, meta | {"predict_trial": 1})
    with pytest.raises(ModelError, match="missing \\['smooth_s'\\]"):
        MotilityPipeline.from_state(arrays, {k: v for k, v in meta.items() if k != "smooth_s"})


def test_trial_with_other_markers_names_file_and_model(fitted):
    from agbr_rerun.trial import Trial

    pipes, held, _ = fitted
    keep = [i for i, n in enumerate(held.marker_names) if n != held.marker_names[-1]]  # drop one foot marker
    fewer = Trial(
        held.times,
        held.markers[:, keep],
        [held.marker_names[i] for i in keep],
        held.rate,
        held.bodies,
        held.conditions,
        {**held.source, "path": "/lab/fewer.tsv"},
    )
    with pytest.raises(
        ModelError,
        match=r"/lab/fewer\.tsv: shape markers \['\w+'\] are not in the file, but model "
        r"'phase' was fitted on them",
    ):
        pipes["phase"].predict_trial(fewer)


@pytest.mark.parametrize(
    "option,value",
    [
        ("shape_dims", 0),
        ("phase_signals", 0),
        ("train_every", 0),
        ("shape_variance", 0.0),
        ("polyorder", -1),
        ("treadmill", "fast"),
        ("smooth_s", float("nan")),
        ("max_gap", 1.5),
        ("feature_scale", "none"),
    ],
)
def test_front_end_options_are_checked_when_the_pipeline_is_made(option, value):
    # each was an IndexError / ValueError / sklearn error deep in fit, or a CLI traceback
    with pytest.raises(ModelError, match=rf"^{option} must be "):
        MotilityPipeline("phase", **{option: value})
    with pytest.raises(ModelError, match=r"^phase: .*unexpected keyword argument 'K'"):
        MotilityPipeline("phase", model_params={"K": 3})
    assert MotilityPipeline("phase", smooth_s="auto").smooth_s == "auto"  # compute_kinematics' own choice


def test_trials_shorter_than_the_kinematics_need_name_their_file():
    from agbr_rerun.errors import MocapFormatError
    from agbr_rerun.synth import simulate_bigant
    from agbr_rerun.trial import Trial

    tr = simulate_bigant(steer=0.5, seconds=8, seed=1).trial
    p = MotilityPipeline("phase").fit([tr])
    short = Trial(tr.times[:3], tr.markers[:3], tr.marker_names, tr.rate, {k: v[:3] for k, v in tr.bodies.items()})
    short.source["path"] = "three_frames.tsv"
    for call in (lambda: p.predict_trial(short), lambda: MotilityPipeline("phase").fit([short])):
        with pytest.raises(MocapFormatError, match=r"three_frames.tsv: 3 frames: the kinematics need at least 5"):
            call()


@pytest.mark.filterwarnings("ignore:All-NaN slice")
def test_a_shape_marker_with_no_data_is_an_error_not_an_all_nan_prediction():
    from agbr_rerun.synth import simulate_bigant
    from agbr_rerun.trial import Trial

    tr = simulate_bigant(steer=0.5, seconds=8, seed=1).trial
    p = MotilityPipeline("phase").fit([tr])
    lost = tr.markers.copy()
    lost[:, tr.marker_names.index("foot_L1")] = np.nan
    t = Trial(tr.times, lost, tr.marker_names, tr.rate, tr.bodies, source={"path": "lost_L1.tsv"})
    with pytest.raises(ModelError, match=r"lost_L1.tsv: no frame has the body .*\['foot_L1'\] have no data at all"):
        p.predict_trial(t)


def test_a_pipeline_whose_gbr_compares_the_previous_input_predicts():
    # evidence="previous" needs the previous step's inputs, which the one-step prediction now passes
    from agbr_rerun.synth import simulate_bigant

    tr = simulate_bigant(steer=0.5, seconds=8, seed=1).trial
    params = {"n_components": 3, "max_iter": 50, "random_state": 0}
    prev = MotilityPipeline("gbr", model_params={**params, "evidence": "previous"}).fit([tr]).predict_trial(tr)
    current = MotilityPipeline("gbr", model_params=params).fit([tr]).predict_trial(tr)
    ok = np.isfinite(prev.v_onestep).all(axis=1)
    assert ok.mean() > 0.9 and not np.allclose(prev.v_onestep[ok], current.v_onestep[ok])


def test_a_refit_that_fails_leaves_the_model_unfitted_not_half_refitted():
    from agbr_rerun.models import GBR

    rng = np.random.default_rng(0)
    X, y = rng.normal(size=(400, 2)), rng.normal(size=(400, 1))
    m = GBR(n_components=3, max_iter=50, random_state=0).fit(X, y)
    with pytest.raises(ModelError, match="too few"):
        m.fit(X[:10] * 1000, y[:10])  # new scaling, then the mixture refuses: the old mixture must not stay
    with pytest.raises(ModelError, match="is not fitted"):
        m.predict(X[:5])


def test_training_trials_at_several_frame_rates_are_refused():
    from agbr_rerun.synth import simulate_bigant
    from agbr_rerun.trial import Trial

    fast = simulate_bigant(steer=0.5, seconds=8, seed=1).trial
    half = Trial(
        fast.times[::2],
        fast.markers[::2],
        fast.marker_names,
        fast.rate / 2,
        {k: v[::2] for k, v in fast.bodies.items()},
    )
    with pytest.raises(ModelError, match=r"training trials at several frame rates \(60, 120 Hz\)"):
        MotilityPipeline("phase").fit([fast, half])
