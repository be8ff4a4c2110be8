"""Phase estimation against the known leg phase of hand-built walkers (and shipped recordings when present)."""

import numpy as np
import pytest
from _kin_helpers import rigid_walker

from agbr_rerun.errors import ModelError
from agbr_rerun.kinematics import ShapeReducer, compute_kinematics
from agbr_rerun.phase import PhaseEstimator, stride_starts


def circ_rms_after_offset(est, true):
    ok = np.isfinite(est) & np.isfinite(true)
    d = np.exp(1j * (est[ok] - true[ok]))
    return float(np.sqrt(np.mean(np.angle(d * np.conj(d.mean() / abs(d.mean()))) ** 2)))


def _true_stride_count(phase):
    return int(np.sum(np.diff(np.floor(np.maximum.accumulate(np.unwrap(phase)) / (2 * np.pi))) > 0)) - 1


@pytest.fixture(scope="module")
def fitted():
    train = [compute_kinematics(rigid_walker(seed=s, seconds=10)[0]) for s in (0, 1)]
    red = ShapeReducer().fit(np.concatenate([k.shape[k.valid] for k in train]))
    pe = PhaseEstimator().fit([red.transform(k.shape[s:e]) for k in train for s, e in k.segments], 120.0)
    return red, pe


@pytest.mark.parametrize("chirp,freq", [(0.0, 1.3), (0.01, 1.3), (0.0, 1.6)])
def test_phase_accuracy_on_unseen_trials(fitted, chirp, freq):
    red, pe = fitted
    trial, truth = rigid_walker(seed=7, seconds=10, chirp=chirp, freq=freq)
    k = compute_kinematics(trial)
    ph = pe.transform(red.transform(k.shape), k.segments)
    assert np.isfinite(ph).all() and (ph >= 0).all() and (ph < 2 * np.pi).all()
    assert circ_rms_after_offset(ph, truth["phase"]) < 0.15
    starts, valid = stride_starts(ph, k.segments)
    assert abs((len(starts) - 1) - _true_stride_count(truth["phase"])) <= 1 and valid.all()
    # strides are cycles: consecutive starts one period apart (±20 %)
    period = np.diff(starts) / trial.rate
    f_inst = freq * (1 + 2 * chirp * trial.times[starts[:-1]])
    np.testing.assert_allclose(period * f_inst, 1.0, rtol=0.2)


def test_gap_splits_strides_and_state_roundtrip(fitted):
    red, pe = fitted
    trial, truth = rigid_walker(seed=3, seconds=10)
    trial.markers[500:560, :3] = np.nan  # body lost for 0.5 s: two segments
    k = compute_kinematics(trial)
    ph = pe.transform(red.transform(k.shape), k.segments)
    assert np.isnan(ph[500:560]).all()
    starts, valid = stride_starts(ph, k.segments)
    spans_gap = (starts[:-1] < 500) & (starts[1:] >= 560)
    assert spans_gap.sum() == 1 and not valid[spans_gap].any() and valid[~spans_gap].all()
    assert circ_rms_after_offset(ph, truth["phase"]) < 0.15
    back = PhaseEstimator.from_state(*pe.get_state())
    np.testing.assert_array_equal(back.transform(red.transform(k.shape), k.segments), ph)


def test_jitter_at_section_does_not_add_strides():
    ph = np.mod(np.r_[np.linspace(0, 6.2, 50), [6.27, 0.01, 6.27, 0.02], np.linspace(0.1, 6.2, 50)], 2 * np.pi)
    starts, _ = stride_starts(ph, [(0, len(ph))])
    assert len(starts) == 1  # one cycle boundary, not three


def test_bad_inputs():
    with pytest.raises(ModelError, match="cycles"):
        PhaseEstimator().fit(
            [np.random.default_rng(0).normal(size=(10, 3)).cumsum(0) * 0 + np.arange(10)[:, None]], 120
        )
    with pytest.raises(ModelError):
        PhaseEstimator().fit([np.full((100, 2), np.nan)], 120)
    with pytest.raises(ModelError, match="not fitted"):
        PhaseEstimator().transform_segment(np.zeros((10, 2)))


def _shipped(experiment):
    import json
    from pathlib import Path

    from agbr_rerun import read_trial
    from agbr_rerun.pipeline import MotilityPipeline

    root = Path(__file__).resolve().parents[1] / "recordings"
    entries = [e for e in json.loads((root / "manifest.json").read_text()) if e["experiment"] == experiment]
    trials = []
    for e in entries:
        t = read_trial(root / e["file"])
        if e.get("bodies_file"):
            t.bodies = read_trial(root / e["bodies_file"]).bodies
        trials.append(t)
    train = [t for t, e in zip(trials, entries) if e["split"] == "train"]
    p = MotilityPipeline("phase").fit(train)  # phase estimator fitted on the training trials only
    out = []
    for t, e in zip(trials, entries):
        f = p.features(t)
        with np.load(root / e["truth"], allow_pickle=False) as z:
            out.append(
                (
                    e["file"],
                    circ_rms_after_offset(f.phase, z["phase"]),
                    len(f.stride_starts) - 1,
                    len(z["stride_starts"]) - 1,
                )
            )
    return out


@pytest.fixture(scope="module", params=["bigant", "multipod"])
def shipped(request):
    return request.param, _shipped(request.param)


def test_shipped_recordings_stride_count(shipped):
    _, rows = shipped
    for name, _, n_est, n_true in rows:
        assert abs(n_est - n_true) <= 1, name


def test_shipped_recordings_phase_error(shipped):
    experiment, rows = shipped
    errs = np.array([r[1] for r in rows])
    # Measured against the synthetic gait clock, one constant offset removed: BigANT-like 0.075–0.132 rad,
    # Multipod-like 0.076–0.126 rad (per-joint phase jitter 0.15 rad; at 0.3 rad it was 0.126–0.220, see
    # docs/synthetic-robots.md).
    assert errs.max() <= 0.15, errs
