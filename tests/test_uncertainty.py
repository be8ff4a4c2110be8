"""Predictive covariances of the four models, their propagation to the stride displacement, and the
calibration helpers, against cases with a known answer."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from agbr_rerun.errors import ModelError
from agbr_rerun.evaluate import (
    fit_disp_cov_scale,
    interval_coverage,
    standard_errors,
    stride_displacement_cov,
    stride_displacements,
)
from agbr_rerun.models import AGBR, GBR, GeometricModel, PhaseModel, load_objects, save_objects
from agbr_rerun.se2 import integrate_body_velocity, stride_batch


def random_mixture(rng, K=4, D=5, spread=1.0):
    means = spread * rng.normal(size=(K, D))
    B = rng.normal(size=(K, D, D))
    return rng.dirichlet(np.ones(K)), means, B @ np.swapaxes(B, 1, 2) + 0.2 * np.eye(D)


def conditional_mixture(w, mu, S, n, x):
    """The exact conditional p(y | x) of a joint mixture: weights (K,), means (K, n), covariances (K, n, n),
    written out component by component with explicit inverses and scipy's normal density."""
    c, m, C = [], [], []
    for k in range(len(w)):
        Sxx_inv = np.linalg.inv(S[k, n:, n:])
        c.append(w[k] * multivariate_normal(mu[k, n:], S[k, n:, n:]).pdf(x))
        m.append(mu[k, :n] + S[k, :n, n:] @ Sxx_inv @ (x - mu[k, n:]))
        C.append(S[k, :n, :n] - S[k, :n, n:] @ Sxx_inv @ S[k, n:, :n])
    c = np.array(c) / np.sum(c)
    return c, np.array(m), np.array(C)


# ---- mixture models ------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_gbr_predictive_moments_are_those_of_the_conditional_mixture(seed):
    """Classic weights and conditional slopes: the prediction is the conditional p(y | x) of the joint
    mixture, whose mean is Σ c_k m_k and covariance Σ c_k (C_k + m_k m_kᵀ) − m mᵀ."""
    rng = np.random.default_rng(seed)
    w, mu, S = random_mixture(rng)
    n = 2
    model = GBR.from_gmm(w, mu, S, n, slope="conditional", branching=False)
    X = 1.5 * rng.normal(size=(25, 3))
    mean, cov = model.predict(X, return_cov=True)
    for i, x in enumerate(X):
        c, m, C = conditional_mixture(w, mu, S, n, x)
        want_mean = c @ m
        want_cov = np.einsum("k,kij->ij", c, C + np.einsum("ki,kj->kij", m, m)) - np.outer(want_mean, want_mean)
        np.testing.assert_allclose(mean[i], want_mean, atol=1e-10)
        np.testing.assert_allclose(cov[i], want_cov, atol=1e-10)
    assert (np.linalg.eigvalsh(cov) > 0).all()
    np.testing.assert_array_equal(model.predict(X), mean)  # the mean does not depend on return_cov


def test_branching_weights_and_other_slopes_use_the_scatter_about_each_slope_line():
    """With y_prev the branch weights change; the covariance is still the mixture, with these weights, of
    the covariance of y − A_k x in each component (for TLS slopes, not the conditional covariance)."""
    rng = np.random.default_rng(3)
    w, mu, S = random_mixture(rng, K=3, D=4)
    n = 1
    model = GBR.from_gmm(w, mu, S, n, slope="tls", guard=None)
    X, yp = rng.normal(size=(10, 3)), rng.normal(size=(10, 1))
    mean, cov = model.predict(X, y_prev=yp, return_cov=True)
    resp, A = model.responsibilities(X, y_prev=yp), model.slopes_
    for i in range(10):
        m = mu[:, :n] + np.einsum("kij,kj->ki", A, X[i] - mu[:, n:])
        # y − A x for (y, x) ~ N(μ_k, S_k): the linear map [I, −A_k] of the joint covariance
        T = np.concatenate([np.broadcast_to(np.eye(n), (3, n, n)), -A], axis=2)
        C = T @ S @ np.swapaxes(T, 1, 2)
        want = np.einsum("k,kij->ij", resp[i], C + np.einsum("ki,kj->kij", m - mean[i], m - mean[i]))
        np.testing.assert_allclose(cov[i], want, atol=1e-10)


def test_coverage_of_a_mixture_with_a_gaussian_answer_matches_the_nominal_level():
    """Three components far apart in x: at every x one component holds the conditional, so p(y | x) is
    Gaussian and the nominal central intervals must cover their level of fresh samples."""
    rng = np.random.default_rng(7)
    mu = np.array([[0.0, 1.0, -12.0], [2.0, -1.0, 0.0], [-1.0, 0.5, 12.0]])  # (y1, y2, x)
    S = np.array(
        [
            [[0.5, 0.1, 0.3], [0.1, 0.2, -0.2], [0.3, -0.2, 1.0]],
            [[0.3, -0.05, -0.4], [-0.05, 0.6, 0.5], [-0.4, 0.5, 1.0]],
            [[1.0, 0.2, 0.6], [0.2, 0.4, 0.1], [0.6, 0.1, 1.0]],
        ]
    )
    w = np.array([0.3, 0.4, 0.3])
    N = 20000
    k = rng.choice(3, size=N, p=w)
    Z = mu[k] + np.einsum("nij,nj->ni", np.linalg.cholesky(S)[k], rng.standard_normal((N, 3)))
    model = GBR.from_gmm(w, mu, S, 2, slope="conditional", branching=False)
    pred, cov = model.predict(Z[:, 2:], return_cov=True)
    got = interval_coverage(pred, cov, Z[:, :2], levels=(0.5, 0.9))
    for level, frac in got.items():
        se = np.sqrt(level * (1 - level) / N)
        np.testing.assert_allclose(frac, level, atol=4 * se)
    z = standard_errors(pred, cov, Z[:, :2])
    np.testing.assert_allclose(z.std(axis=0), 1.0, atol=0.02)


def linear_data(N, seed, x_std=1.0):
    """y (N, 1) = 2 x1 − x2 + N(0, 0.5²) on x ~ N(0, x_std² I) (N, 2)."""
    rng = np.random.default_rng(seed)
    X = x_std * rng.normal(size=(N, 2))
    return X, (X @ [2.0, -1.0] + 0.5 * rng.normal(size=N))[:, None]


def test_predicted_std_is_positive_and_shrinks_with_more_training_data():
    """Averaged over refits on independent data, the predictive variance at points 3σ out is larger
    from 40 samples than from 4000: the prediction-interval factor (N + 1 + d²)/(N − 3) of the one
    component (≈ 1.35 at N = 40; the noise estimate's own scatter over 12 refits is ~6 %), and it
    approaches the noise variance 0.25."""
    x = np.array([[2.0, -2.0], [3.0, 0.0]])
    var = {}
    for N in (40, 4000):
        vs = []
        for seed in range(12):
            X, y = linear_data(N, seed)
            m = GBR(n_components=1, slope="conditional", branching=False, scale="std").fit(X, y)
            _, cov = m.predict(x, return_cov=True)
            assert (cov[:, 0, 0] > 0).all()
            vs.append(cov[:, 0, 0])
        var[N] = np.mean(vs, axis=0)
    assert (var[40] > 1.2 * var[4000]).all()
    np.testing.assert_allclose(var[4000], 0.25 * (4001 + np.array([8.0, 9.0])) / 3997, rtol=0.02)


def phase_data(N, seed, varying=True):
    """x on a noisy circle, y (N, 2) a function of phase plus noise of covariance L Lᵀ that differs
    between the two phase halves (the same in both when not `varying`)."""
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 2 * np.pi, N)
    X = np.c_[np.cos(ph), np.sin(ph)] + 0.1 * rng.normal(size=(N, 2))
    L0, L1 = np.array([[0.2, 0.0], [0.1, 0.1]]), np.array([[0.05, 0.0], [-0.02, 0.3]])
    L = np.where((ph < np.pi)[:, None, None] | (not varying), L0, L1)
    y = np.c_[np.cos(ph), 0.5 * np.sin(2 * ph)] + np.einsum("nij,nj->ni", L, rng.normal(size=(N, 2)))
    return X, y, ph, L0, L1


@pytest.mark.parametrize("cls", [PhaseModel, GeometricModel])
def test_phase_models_predict_their_residual_covariance_per_phase_bin(cls):
    """Noise whose covariance depends on the phase half: each half's covariance is found (12 and 20
    bins both split at π; with 40 000 samples the leverage term is negligible). The residuals include
    the mean's own misfit inside a bin (Geometric: ~0.003 on the smallest variance, 0.05²)."""
    X, y, ph, L0, L1 = phase_data(40000, 0)
    kw = {"n_bins": 12, "n_harmonics": 3, "ridge": 1e-6} if cls is GeometricModel else {"n_harmonics": 3}
    m = cls(**kw).fit(X, y, phase=ph)
    test_ph = np.array([1.0, 2.0, 4.0, 5.5])
    mean, cov = m.predict(np.c_[np.cos(test_ph), np.sin(test_ph)], phase=test_ph, return_cov=True)
    np.testing.assert_array_equal(mean, m.predict(np.c_[np.cos(test_ph), np.sin(test_ph)], phase=test_ph))
    want = np.array([L0 @ L0.T] * 2 + [L1 @ L1.T] * 2)
    np.testing.assert_allclose(cov, want, rtol=0.1, atol=4e-3)


@pytest.mark.parametrize(
    ("cls", "kw", "N"), [(PhaseModel, {"n_harmonics": 3}, 25), (GeometricModel, {"n_bins": 8, "n_harmonics": 2}, 40)]
)
def test_phase_models_predicted_std_is_positive_and_shrinks_with_more_training_data(cls, kw, N):
    """Constant noise: averaged over 20 refits, the predictive variance from N samples exceeds the one
    from 100 N by the leverage term (f(φ)ᵀ(FᵀF)⁻¹f(φ) ≈ 7/25 for Phase, (1 + d²)/n_b ≈ 3/5 for Geometric);
    the residual moments are corrected for the coefficients spent, so both estimate the same noise."""
    Xt, _, pt, _, _ = phase_data(6, 99)
    tr = {}
    for n in (N, 100 * N):
        covs = []
        for seed in range(20):
            X, y, ph, _, _ = phase_data(n, seed, varying=False)
            covs.append(cls(**kw).fit(X, y, phase=ph).predict(Xt, phase=pt, return_cov=True)[1])
        assert (np.linalg.eigvalsh(np.array(covs)) > 0).all()
        tr[n] = np.trace(np.mean(covs, axis=0), axis1=-2, axis2=-1)
    assert (tr[N] > 1.1 * tr[100 * N]).all()
    np.testing.assert_allclose(tr[100 * N], 0.2**2 + 0.1**2 + 0.1**2, rtol=0.1)


# ---- rollouts -------------------------------------------------------------------------------------
def gait_fit(cls=GBR, **kw):
    from agbr_rerun.examples import motility

    X, y, _, _ = motility.gait(20, seed=4)
    return cls(n_components=10, **kw).fit(X, y), X, y


@pytest.mark.parametrize("kw", [{"evidence": "previous"}, {"branching": False}, {"guard": None}])
def test_rollout_covariance_is_each_steps_predictive_covariance(kw):
    """Batched over strides, the rollout's covariance at step t is `predict(..., return_cov=True)` given
    the rollout's own prediction at t − 1; the means are those of the rollout without covariances."""
    m, X, y = gait_fit(**kw)
    S, L = 3, 60
    Xs, y0, x0 = X[: S * L].reshape(S, L, 4), y[: S * L : L], X[: S * L : L]
    res = m.rollout(Xs, y0, x0=x0, return_weights=True, return_cov=True)
    ys, cov = m.rollout(Xs, y0, x0=x0, return_cov=True)
    np.testing.assert_array_equal(ys, res.y)
    np.testing.assert_array_equal(cov, res.cov)
    np.testing.assert_array_equal(m.rollout(Xs, y0, x0=x0), ys)
    assert m.rollout(Xs, y0, x0=x0, return_weights=True).cov is None
    for s in range(S):
        yp, xp = y0[s : s + 1], x0[s : s + 1]
        for t in range(L):
            mean, c = m.predict(Xs[s, t : t + 1], yp, X_prev=xp if m.evidence == "previous" else None, return_cov=True)
            np.testing.assert_allclose(mean[0], ys[s, t], atol=1e-10)
            np.testing.assert_allclose(c[0], cov[s, t], rtol=1e-10, atol=1e-14)
            yp, xp = mean, Xs[s, t : t + 1]


def test_phase_model_rollout_covariance_and_old_files(tmp_path):
    X, y = np.random.default_rng(0).normal(size=(2, 600, 2))
    ph = np.linspace(0, 12 * np.pi, 600)
    m = PhaseModel(n_harmonics=2).fit(X, y, phase=ph)
    yr, cov = m.rollout(X.reshape(6, 100, 2), y[::100], phase=ph.reshape(6, 100), return_cov=True)
    mean, c1 = m.predict(X, phase=ph, return_cov=True)
    np.testing.assert_array_equal(yr.reshape(-1, 2), mean)
    np.testing.assert_array_equal(cov.reshape(-1, 2, 2), c1)
    # a model saved without residual covariances loads, predicts, and refuses return_cov by name
    arrays, meta = m.get_state()
    old = PhaseModel.from_state({"coef": arrays["coef"]}, meta)
    assert not old.can_predict_cov and m.can_predict_cov
    np.testing.assert_array_equal(old.predict(X, phase=ph), mean)
    with pytest.raises(ModelError, match="PhaseModel.predict: this model was saved without residual covariances"):
        old.predict(X, phase=ph, return_cov=True)


def test_save_and_load_keep_the_predictive_covariance_identical(tmp_path):
    m_gbr, X, y = gait_fit(evidence="previous")
    m_agbr, _, _ = gait_fit(AGBR, slope="conditional")
    ph = np.mod(np.arange(len(X)) * 0.07, 2 * np.pi)
    models = {
        "gbr": m_gbr,
        "agbr": m_agbr,
        "phase": PhaseModel(n_harmonics=3).fit(X, y, phase=ph),
        "geometric": GeometricModel(n_bins=10, n_harmonics=3).fit(X, y, phase=ph),
    }
    models["agbr"].set_disp_cov_scale([0.5, 2.0, 1.5])
    loaded = load_objects(save_objects(tmp_path / "m.npz", models))
    yp, Xp = np.vstack([y[:1], y[:-1]]), np.vstack([X[:1], X[:-1]])
    Xs, y0 = X[:400].reshape(4, 100, 4), y[:400:100]
    for name, m in models.items():
        b = loaded[name]
        for got, want in zip(
            b.predict(X, yp, phase=ph, X_prev=Xp, return_cov=True),
            m.predict(X, yp, phase=ph, X_prev=Xp, return_cov=True),
        ):
            np.testing.assert_array_equal(got, want)
        for got, want in zip(
            b.rollout(Xs, y0, phase=ph[:400].reshape(4, 100), return_cov=True),
            m.rollout(Xs, y0, phase=ph[:400].reshape(4, 100), return_cov=True),
        ):
            np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(loaded["agbr"].disp_cov_scale_, [0.5, 2.0, 1.5])
    assert not hasattr(loaded["gbr"], "disp_cov_scale_")
    assert loaded["gbr"].n_fit_samples_ == m_gbr.n_fit_samples_ == len(X)
    with pytest.raises(ModelError, match="need 3 positive scales"):
        m_gbr.set_disp_cov_scale([1.0, 0.0, 1.0])


# ---- stride displacement -------------------------------------------------------------------------
def test_constant_velocity_stride_covariance_is_the_first_order_answer():
    """Straight strides at v = (v_x, 0, 0) for L steps with a constant velocity covariance Σ. To first
    order the end moves by M e with, for an error e that persists over the stride (ρ = 1),
    M = [[T, 0, 0], [0, T, v_x T²/2], [0, 0, T]] (T = L dt; a heading-rate error turns the path into an
    arc), and for independent steps (ρ = 0) Σ_t J_t Σ J_tᵀ with J_t = dt [[1, 0, 0], [0, 1, a_t],
    [0, 0, 1]] and the lever arm a_t = v_x (L − t − ½) dt from the middle of step t to the end."""
    L, dt, vx = 50, 0.01, 0.8
    Sigma = 1e-8 * np.array([[4.0, 1.0, 0.5], [1.0, 2.0, -0.3], [0.5, -0.3, 3.0]])
    v = np.tile([vx, 0.0, 0.0], (2, L, 1))
    cov = np.broadcast_to(Sigma, (2, L, 3, 3))
    inside = np.ones((2, L), bool)
    T = L * dt
    M = np.array([[T, 0, 0], [0, T, vx * T**2 / 2], [0, 0, T]])
    np.testing.assert_allclose(
        stride_displacement_cov(v, cov, inside, dt, correlation=1.0)[0], M @ Sigma @ M.T, rtol=1e-5
    )
    arm = vx * (L - 0.5 - np.arange(L)) * dt
    J = np.zeros((L, 3, 3))
    J[:, 0, 0] = J[:, 1, 1] = J[:, 2, 2] = dt
    J[:, 1, 2] = arm * dt
    white = np.einsum("tij,jk,tlk->il", J, Sigma, J)
    np.testing.assert_allclose(stride_displacement_cov(v, cov, inside, dt, correlation=0.0)[0], white, rtol=1e-9)
    mixed = stride_displacement_cov(v, cov, inside, dt, correlation=0.3)[1]
    np.testing.assert_allclose(mixed, 0.3 * M @ Sigma @ M.T + 0.7 * white, rtol=1e-5)


@pytest.mark.parametrize("rho", [0.0, 0.6, 1.0])
def test_stride_covariance_matches_monte_carlo_on_curved_strides(rho):
    """Turning strides with time-varying means and covariances: the sigma-point / first-order result
    equals the covariance of 40 000 sampled error sequences e_t = Σ_t^½ (√ρ ξ + √(1 − ρ) η_t), each
    integrated exactly."""
    rng = np.random.default_rng(1)
    L, dt = 40, 0.02
    t = np.arange(L) * dt
    v = np.stack([np.c_[0.6 + 0.2 * np.sin(4 * t), 0.1 * np.cos(3 * t), 1.5 + 0.5 * np.sin(2 * t)]])
    B = rng.normal(size=(1, L, 3, 3)) * 0.02
    cov = B @ np.swapaxes(B, -1, -2) + 1e-4 * np.eye(3)
    got = stride_displacement_cov(v, cov, np.ones((1, L), bool), dt, correlation=rho)[0]
    lam, Q = np.linalg.eigh(cov[0])
    root = (Q * np.sqrt(lam)[:, None, :]) @ np.swapaxes(Q, -1, -2)  # (L, 3, 3)
    M = 40000
    e = np.sqrt(rho) * rng.standard_normal((M, 1, 3)) + np.sqrt(1 - rho) * rng.standard_normal((M, L, 3))
    ends = integrate_body_velocity(v[0] + np.einsum("lij,mlj->mli", root, e), dt)[:, -1]
    want = np.cov(ends.T)
    se = np.sqrt((np.outer(np.diag(want), np.diag(want)) + want**2) / M)  # sampling error of each entry
    assert (np.abs(got - want) < 5 * se + 1e-3 * np.abs(want).max()).all()


def test_stride_covariance_is_batched_over_strides_of_different_lengths():
    """Padded steps add nothing: each stride of a padded batch gets the covariance it has alone."""
    rng = np.random.default_rng(2)
    starts = np.array([0, 30, 75, 95])
    T = starts[-1]
    v = np.c_[0.5 + 0.1 * rng.normal(size=T), 0.05 * rng.normal(size=T), rng.normal(size=T)]
    B = 0.01 * rng.normal(size=(T, 3, 3))
    cov = B @ np.swapaxes(B, 1, 2)
    batch = stride_batch(starts)
    got = stride_displacement_cov(batch.gather(v), batch.gather(cov), batch.inside, 0.01, correlation=0.5)
    for s in range(3):
        seg = slice(starts[s], starts[s + 1])
        one = stride_displacement_cov(
            v[None, seg], cov[None, seg], np.ones((1, starts[s + 1] - starts[s]), bool), 0.01, correlation=0.5
        )
        np.testing.assert_allclose(got[s], one[0], rtol=1e-10, atol=1e-18)
    with pytest.raises(ModelError, match="correlation"):
        stride_displacement_cov(batch.gather(v), batch.gather(cov), batch.inside, 0.01, correlation=1.5)
    np.testing.assert_array_equal(
        stride_displacements(v, starts, 0.01), integrate_body_velocity(batch.gather(v, fill=0.0), 0.01)[:, -1]
    )


# ---- calibration helpers -------------------------------------------------------------------------
def test_interval_coverage_and_scale_on_gaussian_errors():
    rng = np.random.default_rng(5)
    N = 40000
    sd = np.array([0.1, 0.02, 0.3])
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    cov = np.broadcast_to(np.diag(sd**2), (N, 3, 3)).copy()
    cov[:, :2, :2] = R[:2, :2] @ cov[:, :2, :2] @ R[:2, :2].T  # off-diagonal terms do not enter
    pred = rng.normal(size=(N, 3))
    truth = pred + rng.standard_normal((N, 3)) * np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    got = interval_coverage(pred, cov, truth, levels=(0.5, 0.68, 0.9))
    for level, frac in got.items():
        np.testing.assert_allclose(frac, level, atol=4 * np.sqrt(level * (1 - level) / N))
    # intervals twice too wide: the fitted scale halves them back
    np.testing.assert_allclose(fit_disp_cov_scale(pred, 4 * cov, truth), 0.5, rtol=0.03)
    truth[:10] = np.nan  # rows with NaN are dropped
    assert interval_coverage(pred, cov, truth)[0.9].shape == (3,)
    with pytest.raises(ModelError, match="levels"):
        interval_coverage(pred, cov, truth, levels=(1.0,))
    with pytest.raises(ModelError, match="need pred"):
        interval_coverage(pred, cov[:, :2], truth)
