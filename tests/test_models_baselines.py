"""Phase and Geometric models against constructed ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from agbr_rerun.errors import ModelError
from agbr_rerun.models import GeometricModel, PhaseModel, fourier_basis


def v0(phi):  # phase-averaged body velocity (3 outputs)
    return np.c_[1 + 0.5 * np.cos(phi) + 0.2 * np.sin(2 * phi), 0.3 * np.sin(phi), -0.4 * np.cos(2 * phi + 1)]


def xbar(phi):  # mean shape and shape velocity on the cycle (d = 4)
    return np.c_[np.cos(phi), np.sin(phi), -np.sin(phi), np.cos(phi)]


def B(phi):  # first-order correction, (N, 4, 3)
    base = np.arange(12).reshape(4, 3) / 12.0 - 0.4
    return base[None] * (1 + 0.5 * np.cos(phi))[:, None, None] + 0.2 * np.sin(phi)[:, None, None]


def gait(n, seed, dev=0.2, noise=0.02):
    rng = np.random.default_rng(seed)
    phi = rng.uniform(0, 2 * np.pi, n)
    X = xbar(phi) + dev * rng.standard_normal((n, 4))
    v = v0(phi) + np.einsum("nd,ndo->no", X - xbar(phi), B(phi))
    return X, v + noise * rng.standard_normal(v.shape), v, phi


def rms(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))


def test_fourier_basis_layout():
    phi = np.array([0.0, np.pi / 2])
    np.testing.assert_allclose(fourier_basis(phi, 2), [[1, 1, 0, 1, 0], [1, 0, 1, -1, 0]], atol=1e-15)


def test_phase_model_recovers_phase_average():
    X, y, _, phi = gait(6000, 0)
    Xt, _, _, pt = gait(2000, 1)
    m = PhaseModel(n_harmonics=3).fit(X, y, phase=phi)
    # deviations average out over phase: the model must find v0; coefficient error ~ spread·√(7/N)
    spread = np.std(y - v0(phi))
    assert rms(m.predict(Xt, phase=pt), v0(pt)) < 4 * spread * np.sqrt(7 / 6000)


def test_geometric_model_recovers_first_order_map_and_beats_phase():
    X, y, _, phi = gait(8000, 2)
    Xt, _, vt, pt = gait(2000, 3)
    geo = GeometricModel(n_bins=24, n_harmonics=3, ridge=1e-4).fit(X, y, phase=phi)
    ph = PhaseModel(n_harmonics=3).fit(X, y, phase=phi)
    e_geo, e_ph = rms(geo.predict(Xt, phase=pt), vt), rms(ph.predict(Xt, phase=pt), vt)
    corr = rms(vt, v0(pt))  # what the first-order term carries
    # Phase cannot see the correction; Geometric must explain nearly all of it, limited by phase
    # binning (bin width 0.26 rad) and the 0.02 output noise
    assert e_ph > 0.9 * corr
    assert e_geo < 0.15 * corr
    # and rollout = predict for a model without feedback
    S, L = 4, 500
    ro = geo.rollout(Xt.reshape(S, L, 4), np.zeros((S, 3)), phase=pt.reshape(S, L))
    np.testing.assert_array_equal(ro.reshape(-1, 3), geo.predict(Xt, phase=pt))


def test_phase_models_reject_bad_inputs():
    X, y, _, phi = gait(500, 4)
    with pytest.raises(ModelError, match="needs phase"):
        PhaseModel().fit(X, y)
    with pytest.raises(ModelError, match="shape"):
        PhaseModel().fit(X, y, phase=phi[:-1])
    with pytest.raises(ModelError, match="too few"):
        GeometricModel(n_bins=6, n_harmonics=4).fit(X, y, phase=phi)
    with pytest.raises(ModelError, match="too few"):
        PhaseModel(n_harmonics=3).fit(X[:5], y[:5], phase=phi[:5])
    m = GeometricModel(n_bins=12, n_harmonics=3).fit(X, y, phase=phi)
    with pytest.raises(ModelError, match="columns"):
        m.predict(X[:, :3], phase=phi)
    bad = phi.copy()
    bad[3] = np.nan
    with pytest.raises(ModelError, match="NaN"):
        m.predict(X, phase=bad)
    with pytest.raises(ModelError, match="not fitted"):
        PhaseModel().predict(X, phase=phi)
    with pytest.raises(ModelError, match="phase"):
        m.rollout(X[:100].reshape(1, 100, 4), y[:1])


@pytest.mark.parametrize("cls", [PhaseModel, GeometricModel])
def test_rollout_of_no_strides_is_empty_and_y0_must_have_a_row_per_stride(cls):
    rng = np.random.default_rng(0)
    X, ph = rng.normal(size=(300, 4)), rng.uniform(0, 2 * np.pi, 300)
    m = cls().fit(X, X[:, :3], phase=ph)
    assert m.rollout(np.empty((0, 5, 4)), np.empty((0, 3)), phase=np.empty((0, 5))).shape == (0, 5, 3)
    with pytest.raises(ModelError, match=r"rollout: y0 has 7 rows for 1 strides"):
        m.rollout(X[None, :5], np.zeros((7, 3)), phase=ph[None, :5])


def test_geometric_model_without_ridge_on_a_constant_input_says_what_to_do():
    rng = np.random.default_rng(0)
    X, ph = rng.normal(size=(300, 4)), rng.uniform(0, 2 * np.pi, 300)
    X[:, 3] = 1.0
    with pytest.raises(ModelError, match=r"do not span their 4 dimensions .*use ridge > 0 \(now 0.0\)"):
        GeometricModel(ridge=0.0).fit(X, X[:, :3], phase=ph)
    GeometricModel().fit(X, X[:, :3], phase=ph)  # the default ridge copes


@pytest.mark.parametrize("name", ["phase", "geometric", "gbr", "agbr"])
def test_a_fit_without_input_columns_is_refused(name):
    from agbr_rerun.models import MODELS

    X = np.random.default_rng(0).normal(size=(300, 3))
    with pytest.raises(ModelError, match=r"fit: X and y need a column each, got shapes \(300, 0\) and \(300, 3\)"):
        MODELS[name]().fit(X[:, :0], X, phase=np.zeros(300))
