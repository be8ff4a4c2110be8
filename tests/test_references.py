"""The fair references (training mean stride, per-stride ridge) and the paired cluster bootstrap."""

from __future__ import annotations

import numpy as np
import pytest

from agbr_rerun.errors import ModelError
from agbr_rerun.evaluate import stride_loss
from agbr_rerun.references import StrideRidge, paired_bootstrap, stride_features, training_mean


def test_stride_features_by_hand():
    # two strides of 2 and 3 frames; d = 1 (one shape coordinate, one velocity)
    X = np.array([[1.0, 3.0], [3.0, -4.0], [10.0, 1.0], [20.0, 1.0], [np.nan, np.nan]])
    F = stride_features(X, np.array([0, 2, 5]), dt=0.5)
    np.testing.assert_allclose(F[0], [2.0, np.sqrt((9 + 16) / 2), 1.0])
    np.testing.assert_allclose(F[1], [15.0, 1.0, 1.5])  # the NaN row is left out of the means
    with pytest.raises(ModelError, match=r"\(T, 2d\)"):
        stride_features(np.zeros((4, 3)), np.array([0, 4]), 0.1)


def test_training_mean_and_ridge_recover_what_they_should():
    rng = np.random.default_rng(1)
    F = rng.normal(size=(200, 3))
    W = np.array([[0.5, 0.0, 0.1], [0.0, -0.2, 0.0], [0.3, 0.0, 0.0]])
    Y = F @ W + np.array([1.0, 0.0, 0.2])
    np.testing.assert_allclose(training_mean(Y, 4), np.tile(Y.mean(axis=0), (4, 1)))
    ridge = StrideRidge(alpha=1e-9).fit(F, Y)
    np.testing.assert_allclose(ridge.predict(F[:5]), Y[:5], atol=1e-6)
    assert np.isnan(ridge.predict(np.full((1, 3), np.nan))).all()
    with pytest.raises(ModelError, match="not fitted"):
        StrideRidge().predict(F)
    with pytest.raises(ModelError, match="no finite training stride"):
        training_mean(np.full((3, 3), np.nan), 2)


def _trials(rng, k, n, noise_a, noise_b, shared=0.0):
    truth = [rng.normal(size=(n, 3)) for _ in range(k)]
    common = [shared * rng.normal(size=(n, 3)) for _ in range(k)]
    a = [t + c + noise_a * rng.normal(size=t.shape) for t, c in zip(truth, common)]
    b = [t + c + noise_b * rng.normal(size=t.shape) for t, c in zip(truth, common)]
    return a, b, truth


def test_paired_bootstrap_separates_a_better_model_and_not_equal_ones():
    rng = np.random.default_rng(2)
    a, b, t = _trials(rng, 12, 30, 0.3, 0.6)
    res = paired_bootstrap(stride_loss, a, b, t, n_boot=500, seed=3)
    assert res["diff"] < 0 and res["hi"] < 0 and res["lo"] < res["diff"] < res["hi"]
    same = paired_bootstrap(stride_loss, a, a, t, n_boot=200)
    assert same["diff"] == same["lo"] == same["hi"] == 0.0
    # equally good models: the interval covers 0 in most replicate experiments (nominal 95 %)
    covered = 0
    for s in range(40):
        a, b, t = _trials(np.random.default_rng(100 + s), 10, 20, 0.5, 0.5, shared=0.5)
        r = paired_bootstrap(stride_loss, a, b, t, n_boot=300, seed=s)
        covered += r["lo"] <= 0.0 <= r["hi"]
    assert covered >= 33  # 40 × 0.95 = 38 expected; cluster bootstraps with 10 clusters run a little narrow


def test_paired_bootstrap_checks_its_inputs():
    t = [np.zeros((3, 3))] * 3
    with pytest.raises(ModelError, match="same >= 2 trials"):
        paired_bootstrap(stride_loss, t[:2], t, t)
    with pytest.raises(ModelError, match="trial 1"):
        paired_bootstrap(stride_loss, [t[0], np.zeros((2, 3)), t[2]], t, t)
