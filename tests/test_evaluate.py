"""Evaluation against closed-form cases."""

import numpy as np
import pytest

from agbr_rerun.errors import ModelError
from agbr_rerun.evaluate import loss_table, stride_displacements, stride_loss
from agbr_rerun.se2 import integrate_body_velocity


def test_constant_twist_traces_circular_arc():
    v, w, T, dt = 0.4, 0.8, 250, 0.01
    poses = integrate_body_velocity(np.tile([v, 0.0, w], (T, 1)), dt)
    R, th = v / w, w * dt * np.arange(T + 1)
    np.testing.assert_allclose(poses[:, 2], th, atol=1e-12)
    np.testing.assert_allclose(poses[:, 0], R * np.sin(th), atol=1e-12)
    np.testing.assert_allclose(poses[:, 1], R * (1 - np.cos(th)), atol=1e-12)


def test_sideways_straight_line_and_batching():
    v = np.zeros((2, 10, 3))
    v[0, :, 1] = 0.5  # pure sideways
    v[1, :, 0] = 1.0
    p = integrate_body_velocity(v, 0.1)
    assert p.shape == (2, 11, 3)
    np.testing.assert_allclose(p[0, -1], [0, 0.5, 0], atol=1e-12)
    np.testing.assert_allclose(p[1, -1], [1.0, 0, 0], atol=1e-12)


def test_stride_displacements_in_stride_start_frame():
    # turn in place by π/2 over stride 0, then walk straight: stride 1's x is along its own heading
    v = np.zeros((30, 3))
    v[:10, 2] = (np.pi / 2) / (10 * 0.1)
    v[10:, 0] = 0.2
    d = stride_displacements(v, np.array([0, 10, 30]), 0.1)
    np.testing.assert_allclose(d[0], [0, 0, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(d[1], [0.2 * 20 * 0.1, 0, 0], atol=1e-12)
    v[15, 0] = np.nan
    assert np.isnan(stride_displacements(v, np.array([0, 10, 30]), 0.1)[1]).all()
    with pytest.raises(ModelError):
        stride_displacements(v, np.array([0, 10, 5]), 0.1)


def test_loss_calibration_permutation_mean_perfect():
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(20000, 3)) * [0.1, 0.02, 0.3] + [0.5, 0, 0.1]
    assert stride_loss(truth, truth) == 0.0
    assert abs(stride_loss(truth[rng.permutation(len(truth))], truth) - 3.0) < 0.05
    mean = np.broadcast_to(truth.mean(axis=0), truth.shape)
    assert abs(stride_loss(mean, truth) - 3 / np.sqrt(2)) < 1e-9
    rows = loss_table({("s", "mean"): (mean, truth)})
    assert rows[0]["n_strides"] == 20000 and abs(rows[0]["rms_x"] - truth[:, 0].std()) < 1e-12
    with pytest.raises(ModelError):
        stride_loss(truth[:, :2], truth[:, :2])
