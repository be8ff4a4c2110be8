"""GBR / A-GBR against constructed ground truth and against the independent `gmr` package."""

from __future__ import annotations

import gmr
import numpy as np
import pytest

from agbr_rerun.errors import ModelError
from agbr_rerun.examples import motility
from agbr_rerun.models import (
    AGBR,
    GBR,
    GeometricModel,
    PhaseModel,
    conditional_slopes,
    eiv_slopes,
    noise_scale,
    tls_slopes,
)


def random_mixture(rng, K=4, D=5, spread=2.0):
    means = spread * rng.normal(size=(K, D))
    B = rng.normal(size=(K, D, D))
    covs = B @ np.swapaxes(B, 1, 2) + 0.2 * np.eye(D)
    return rng.dirichlet(np.ones(K)), means, covs


# ---- peer check against gmr ------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_classic_prediction_equals_gmr(seed):
    rng = np.random.default_rng(seed)
    w, mu, S = random_mixture(rng)
    n_out = 2
    X = rng.normal(size=(200, 3)) * 3  # includes points far from every component
    theirs = gmr.GMM(n_components=4, priors=w, means=mu, covariances=S).predict(np.arange(n_out, 5), X)
    ours = GBR.from_gmm(w, mu, S, n_out, slope="conditional", branching=False).predict(X)
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-8)
    # branching model without y_prev is the same classic GMR
    ours2 = GBR.from_gmm(w, mu, S, n_out, slope="conditional").predict(X)
    np.testing.assert_allclose(ours2, theirs, rtol=0, atol=1e-8)


def test_branch_weights_are_the_papers_joint_densities():
    """c_k = w_k N((y_p, x) | μ_k, S_k), normalised — checked with scipy's own multivariate normal."""
    from scipy.stats import multivariate_normal

    rng = np.random.default_rng(11)
    w, mu, S = random_mixture(rng, K=4, D=5, spread=1.0)
    m = GBR.from_gmm(w, mu, S, 2, evidence="current", guard=None)
    Z = mu[rng.integers(4, size=30)] + rng.normal(size=(30, 5))
    c = np.stack([w[k] * multivariate_normal(mu[k], S[k]).pdf(Z) for k in range(4)], axis=1)
    np.testing.assert_allclose(
        m.responsibilities(Z[:, 2:], y_prev=Z[:, :2]), c / c.sum(1, keepdims=True), rtol=1e-9, atol=1e-12
    )
    # evidence at the previous inputs: w_k N(x) N(y_p | x_prev) under component k
    Xp = Z[:, 2:] + 0.3 * rng.normal(size=(30, 3))
    mp = GBR.from_gmm(w, mu, S, 2, evidence="previous", guard=None)
    cx = np.stack([w[k] * multivariate_normal(mu[k, 2:], S[k, 2:, 2:]).pdf(Z[:, 2:]) for k in range(4)], 1)
    cond = np.stack(
        [
            multivariate_normal(mu[k], S[k]).pdf(np.hstack([Z[:, :2], Xp]))
            / multivariate_normal(mu[k, 2:], S[k, 2:, 2:]).pdf(Xp)
            for k in range(4)
        ],
        1,
    )
    want = cx * cond / (cx * cond).sum(1, keepdims=True)
    np.testing.assert_allclose(mp.responsibilities(Z[:, 2:], Z[:, :2], X_prev=Xp), want, rtol=1e-9, atol=1e-12)


def test_far_inputs_stay_finite_in_log_domain():
    rng = np.random.default_rng(3)
    w, mu, S = random_mixture(rng, K=3, D=3)
    m = GBR.from_gmm(w, mu, S, 1, slope="conditional", evidence="current", guard=None)
    X = np.array([[1e3, -1e3], [50.0, 50.0]])  # densities underflow to exactly 0 without log-sum-exp
    y = m.predict(X, y_prev=np.array([[1e3], [-40.0]]))
    assert np.isfinite(y).all()
    R = m.responsibilities(X, y_prev=np.array([[1e3], [-40.0]]))
    np.testing.assert_allclose(R.sum(axis=1), 1.0, atol=1e-12)


def test_branch_weights_follow_y_prev():
    # two components with the same x distribution and outputs ±1: only y_prev can tell them apart
    mu = np.array([[1.0, 0.0], [-1.0, 0.0]])
    S = np.array([[[0.01, 0.0], [0.0, 1.0]]] * 2)
    m = GBR.from_gmm([0.5, 0.5], mu, S, 1, evidence="current")
    x = np.zeros((2, 1))
    R = m.responsibilities(x, y_prev=np.array([[0.9], [-0.9]]))
    assert R[0, 0] > 0.999 and R[1, 1] > 0.999
    # judged at the previous inputs instead: same here, since x did not move
    mp = GBR.from_gmm([0.5, 0.5], mu, S, 1, evidence="previous")
    np.testing.assert_allclose(mp.responsibilities(x, np.array([[0.9], [-0.9]]), X_prev=x), R, atol=1e-12)
    with pytest.raises(ModelError, match="X_prev"):
        mp.predict(x, y_prev=np.array([[0.9], [-0.9]]))
    np.testing.assert_allclose(m.predict(x, y_prev=np.array([[0.9], [-0.9]]))[:, 0], [1, -1], atol=1e-3)
    np.testing.assert_allclose(m.predict(x)[:, 0], 0.0, atol=1e-12)  # classic GMR averages branches
    # gamma tempers between the two: gamma = 0 is classic
    m0 = GBR.from_gmm([0.5, 0.5], mu, S, 1, gamma=0.0, evidence="current")
    np.testing.assert_allclose(m0.predict(x, y_prev=np.array([[0.9], [-0.9]])), 0.0, atol=1e-12)


# ---- slopes ----------------------------------------------------------------------------------
def population_cov(A, Sigma_x, noise):
    n, d = A.shape
    S = np.zeros((n + d, n + d))
    S[:n, :n] = A @ Sigma_x @ A.T
    S[:n, n:] = A @ Sigma_x
    S[n:, :n] = S[:n, n:].T
    S[n:, n:] = Sigma_x
    return S + noise * np.eye(n + d)


def test_tls_recovers_slope_from_isotropic_noise_covariance():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 4))
    B = rng.normal(size=(4, 4))
    S = population_cov(A, B @ B.T + np.eye(4), 0.05)
    for floor in (None, 1e-3):
        got, fb = tls_slopes(S[None], 3, rank_floor=floor)
        np.testing.assert_allclose(got[0], A, atol=1e-9)
        assert not fb.any()
    # the conditional slope is biased towards zero by input noise (attenuation), TLS is not
    cond = conditional_slopes(S[None], 3)[0]
    assert np.abs(cond - A).max() > 1e-3


def test_tls_gain_limit_catches_output_scatter_larger_than_input_noise():
    # what the hexapod recordings do under noise scaling: v_b scatters about the local linear map far
    # more than the inputs' noise, so TLS tilts the fit towards the outputs and the slope explodes
    A = np.array([[0.5, -0.2]])
    Sigma = np.diag([4.0, 2.0])
    for resid, explodes in ((100.0, True), (1.0, False)):
        S = population_cov(A, Sigma, 0.0)
        S[1:, 1:] += np.eye(2)  # unit input noise
        S[0, 0] += resid
        free, _ = tls_slopes(S[None], 1, rank_floor=1e-3)
        cond = conditional_slopes(S[None], 1)
        limited, fb = tls_slopes(S[None], 1, rank_floor=1e-3, max_gain=3.0)
        gain = np.linalg.norm(free) / np.linalg.norm(cond)
        assert (gain > 3.0) == explodes and bool(fb[0]) == explodes
        np.testing.assert_allclose(limited, cond if explodes else free, atol=1e-12)
    np.testing.assert_allclose(free[0], A, atol=1e-9)  # equal noise: TLS is exact


def test_eiv_slope_undoes_attenuation_by_unit_input_noise():
    rng = np.random.default_rng(5)
    A = rng.normal(size=(2, 3))
    B = rng.normal(size=(3, 3))
    Sigma = 4 * (B @ B.T) + 3 * np.eye(3)  # every direction has more signal than noise (λ ≥ 2)
    S = population_cov(A, Sigma, 0.0)
    S[2:, 2:] += np.eye(3)  # unit input noise, as in noise-scaled coordinates
    S[:2, :2] += 0.3 * np.eye(2)  # output noise does not bias any slope
    np.testing.assert_allclose(eiv_slopes(S[None], 2)[0], A, atol=1e-10)
    cond = conditional_slopes(S[None], 2)[0]
    np.testing.assert_allclose(cond, A @ Sigma @ np.linalg.inv(Sigma + np.eye(3)), atol=1e-10)


def test_rank_aware_tls_when_inputs_span_a_subspace():
    # gait-like: inside a component the inputs vary along 2 of 4 directions; the other two carry less
    # variance than the output noise, so plain TLS takes them for the "noise" directions
    rng = np.random.default_rng(1)
    A = rng.normal(size=(3, 4))
    Q = np.linalg.qr(rng.normal(size=(4, 4)))[0]
    S = population_cov(A, Q @ np.diag([4.0, 2.0, 1e-5, 1e-5]) @ Q.T, 0.0)
    S += np.diag([1e-4] * 3 + [1e-6] * 4)
    P = Q[:, :2] @ Q[:, :2].T  # projector on the spanned directions
    offset = 1e-2  # test inputs sit slightly off the spanned plane, as noisy samples do
    x = Q[:, :2] @ rng.normal(size=(2, 50)) + offset * Q[:, 2:] @ rng.normal(size=(2, 50))
    rank, _ = tls_slopes(S[None], 3, rank_floor=1e-2)
    np.testing.assert_allclose(rank[0] @ P, A @ P, atol=1e-4)
    err_rank = np.abs(rank[0] @ x - A @ x).max()
    assert err_rank < 4 * offset * np.abs(A).sum(axis=1).max()  # only the ignored off-plane part
    plain, _ = tls_slopes(S[None], 3, rank_floor=None)
    assert np.abs(plain[0]).max() > 10 * np.abs(A).max()  # exploding slopes
    assert np.abs(plain[0] @ x - A @ x).max() > 10 * err_rank


def test_noise_scale_estimates_white_noise_on_smooth_signal():
    rng = np.random.default_rng(2)
    t = np.linspace(0, 20, 4000)
    sig = np.c_[np.sin(2 * np.pi * 0.5 * t), 10 * np.cos(2 * np.pi * 0.3 * t), np.ones_like(t)]
    sd = np.array([0.01, 0.5, 0.0])
    est = noise_scale(sig + rng.normal(size=sig.shape) * sd)
    np.testing.assert_allclose(est[:2], sd[:2], rtol=0.1)
    assert est[2] == 1.0  # constant column


# ---- a known motility map (agbr_rerun.examples.motility: v = A(r) ṙ on a jittered limit cycle) ----
def gait(n_strides, freq=1.0, seed=0):
    """Measured X = (r, ṙ), measured v, true v; in time order at 100 Hz."""
    X, y, v, _ = motility.gait(n_strides, freq=freq, seed=seed)
    return X, y, v


NOISE = motility.NOISE  # on r; 6× that on ṙ and v


def previous(y):
    return np.vstack([y[:1], y[:-1]])


def rms(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))


@pytest.fixture(scope="module")
def gait_data():
    return gait(40, seed=1), gait(10, seed=2)


@pytest.mark.parametrize("slope", ["tls", "conditional", "eiv"])
def test_gbr_recovers_known_motility_map_on_held_out_strides(gait_data, slope):
    (Xtr, ytr, _), (Xte, yte, vte) = gait_data
    m = GBR(n_components=30, slope=slope).fit(Xtr, ytr)
    # output noise is 0.06; the inputs' noise propagated through |A| ≈ 1 adds about as much again,
    # so 3 × the output noise is the tolerance; the signal std is 3.4–4.8.
    for y_prev in (None, previous(yte)):
        assert rms(m.predict(Xte, y_prev), vte) < 3 * 6 * NOISE
    assert m.n_slope_fallbacks_ == 0


def test_rollout_batched_equals_one_stride_at_a_time(gait_data):
    (Xtr, ytr, _), (Xte, yte, vte) = gait_data
    m = GBR(n_components=20, guard=0.999).fit(Xtr, ytr)
    L = 100
    Xs = Xte[: 3 * L].reshape(3, L, 4)
    y0 = yte[[0, L, 2 * L]]
    res = m.rollout(Xs, y0, return_weights=True)
    assert res.y.shape == (3, L, 3) and res.weights.shape == (3, L, 20)
    np.testing.assert_allclose(res.weights.sum(axis=-1), 1.0, atol=1e-12)
    for s in range(3):
        one = m.rollout(Xs[s : s + 1], y0[s : s + 1])[0]
        np.testing.assert_allclose(one, res.y[s], atol=1e-10)
        seq, yp = [], y0[s : s + 1]  # the definition: feed each prediction back as y_prev
        for t in range(L):
            yp = m.predict(Xs[s, t : t + 1], yp)
            seq.append(yp[0])
        np.testing.assert_allclose(np.array(seq), res.y[s], atol=1e-10)
    assert rms(res.y.reshape(-1, 3), vte[: 3 * L]) < 3 * 6 * NOISE


def test_guard_fires_on_absurd_start_and_recovers(gait_data):
    (Xtr, ytr, _), (Xte, _, vte) = gait_data
    Xs, v = Xte[:100][None], vte[:100]
    y0 = v[:1] + 200.0  # far from every component's conditional
    guarded = GBR(n_components=20, guard=0.999, evidence="previous").fit(Xtr, ytr).rollout(Xs, y0, return_weights=True)
    assert guarded.guard_fired[0, 0] and 0 < guarded.guard_rate < 0.2
    assert rms(guarded.y[0, 5:], v[5:]) < 3 * 6 * NOISE
    plain = GBR(n_components=20, guard=None, evidence="previous").fit(Xtr, ytr).rollout(Xs, y0, return_weights=True)
    assert not plain.guard_fired.any()


def test_free_running_rollouts_of_held_out_strides(gait_data):
    """Ten held-out strides run free from the observed v before each. The defaults (evidence at the
    previous inputs + guard) stay at the one-step accuracy; the paper's weights are reported too."""
    (Xtr, ytr, _), (Xte, yte, vte) = gait_data
    S, L = 10, 100
    Xs, v = Xte[: S * L].reshape(S, L, 4), vte[: S * L]
    y0, x0 = yte[: S * L : L], Xte[: S * L : L]  # stand-ins for the samples just before each stride
    m = GBR(n_components=30, evidence="previous").fit(Xtr, ytr)
    res = m.rollout(Xs, y0, x0=x0, return_weights=True)
    assert rms(res.y.reshape(-1, 3), v) < 3 * 6 * NOISE
    assert res.guard_rate < 0.1
    # the paper's branch evidence (y_prev against the current inputs) with no guard drifts away
    paper = GBR(n_components=30, evidence="current", guard=None).fit(Xtr, ytr)
    assert rms(paper.rollout(Xs, y0).reshape(-1, 3), v) > 5 * rms(res.y.reshape(-1, 3), v)


def test_agbr_augmentation_follows_paper_steps():
    rng = np.random.default_rng(4)
    N = 4000
    r = rng.normal(size=(N, 1))
    rd = rng.normal(size=(N, 1))
    v = 2 * rd + 0.1 * rng.normal(size=(N, 1))
    X = np.hstack([r, rd])
    m = AGBR(n_components=1, beta=1.5, c=5, alpha=1.0, scale="none").fit(X, v)
    # refit on data + augmenting set: one component, so the augmenting set is ⌈N_1⌉ points with
    # N_1 = #{m_1 ≤ 1}; for a 3-D Gaussian, P(χ²₃/3 ≤ 1) = 0.608
    frac = m.n_augmented_ / N
    assert abs(frac - 0.6084) < 0.03
    gb = GBR(n_components=1, scale="none").fit(X, v)
    Z = np.hstack([v, X])
    first = AGBR.from_gmm(gb.weights_, gb.means_, gb.covariances_, 1, beta=1.5, c=5)
    aug, counts = first.augment(Z, np.random.default_rng(0))
    # The unit-sphere weights keep each member's covariance; v and ṙ deviations are scaled by β,
    # r not. Members (m ≤ 1) are a truncated Gaussian: compare with the members' own spread.
    members = Z[
        np.einsum("nd,de,ne->n", Z - gb.means_[0], np.linalg.inv(gb.covariances_[0]), Z - gb.means_[0]) / 3 <= 1
    ]
    ratio = aug.std(axis=0) / members.std(axis=0)
    np.testing.assert_allclose(ratio, [1.5, 1.0, 1.5], rtol=0.06)
    assert counts.sum() == len(aug)


def test_agbr_extrapolates_to_faster_strides_better_than_gbr():
    """Trained at stride frequency 1, tested at 1.4 (ṙ and v 40 % larger, r the same): the augmented
    model's error is lower on average over datasets, for classic and for branching weights."""
    errs = {}
    for seed in range(3):
        Xtr, ytr, _ = gait(40, seed=10 + seed)
        Xhi, yhi, vhi = gait(10, freq=1.4, seed=20 + seed)
        for name, cls in (("gbr", GBR), ("agbr", AGBR)):
            m = cls(n_components=30, evidence="previous", random_state=seed).fit(Xtr, ytr)
            errs.setdefault((name, "classic"), []).append(rms(m.predict(Xhi), vhi))
            errs.setdefault((name, "branching"), []).append(
                rms(m.predict(Xhi, previous(yhi), X_prev=previous(Xhi)), vhi)
            )
    for weights in ("classic", "branching"):
        assert np.mean(errs["agbr", weights]) < np.mean(errs["gbr", weights])
        assert np.mean(errs["agbr", weights]) < 5 * 6 * NOISE  # still a usable model out of range


# ---- A-GBR augmentation: the paper's recipe pinned, and the relation-keeping variants -----------
def two_linear_components(n=8000, seed=7):
    """Two well separated components, each with v (2) = μ_v + A_r Δr + A_ṙ ṙ + noise 0.1, r and ṙ
    correlated (as along a gait orbit). Returns Z = (v, r, ṙ) (2n, 4), labels, true slopes (2, 2, 2)."""
    rng = np.random.default_rng(seed)
    A = np.array([[[1.5, 2.0], [-0.5, 1.0]], [[-1.0, 0.5], [2.0, -1.5]]])  # [k] = (A_r | A_ṙ) rows v
    Z, lab = [], []
    for k, (r0, v0) in enumerate(((-8.0, [1.0, -2.0]), (8.0, [-3.0, 0.5]))):
        dr = rng.normal(size=n)
        rd = 0.8 * dr + 0.6 * rng.normal(size=n) + (1.0 if k else -1.0)
        v = np.array(v0) + np.outer(dr, A[k][:, 0]) + np.outer(rd, A[k][:, 1]) + 0.1 * rng.normal(size=(n, 2))
        Z.append(np.column_stack([v, r0 + dr, rd]))
        lab.append(np.full(n, k))
    return np.vstack(Z), np.concatenate(lab), A


def mixture_of(Z, lab):
    ks = np.unique(lab)
    return (
        np.array([np.mean(lab == k) for k in ks]),
        np.array([Z[lab == k].mean(0) for k in ks]),
        np.array([np.cov(Z[lab == k].T) for k in ks]),
    )


def ols_slopes(Z, n_out=2):
    X1 = np.column_stack([Z[:, n_out:], np.ones(len(Z))])
    B, *_ = np.linalg.lstsq(X1, Z[:, :n_out], rcond=None)
    return B[:-1].T, Z[:, :n_out] - X1 @ B


@pytest.mark.parametrize("mode", ["paper", "all", "linear"])
def test_agbr_augmented_points_follow_each_components_linear_relation(mode):
    """Known per-component slopes (A_r, A_ṙ). With β = 1.5 the augmenting set of each component has
    ṙ spread β × its members'; "paper" (v_b and ṙ × β, r not) keeps A_ṙ but turns A_r into β A_r and
    scales the scatter by β; "all" keeps both slopes (scatter × β); "linear" keeps both slopes and the
    scatter."""
    Z, lab, A = two_linear_components()
    beta = 1.5
    m = AGBR.from_gmm(*mixture_of(Z, lab), 2, slope="conditional", beta=beta, c=5, extrapolate=mode)
    aug, counts = m.augment(Z, np.random.default_rng(1))
    member = m.members(Z)
    off = np.r_[0, np.cumsum(counts)]
    for k in range(2):
        mem, new = Z[member[:, k]], aug[off[k] : off[k + 1]]
        assert len(new) == len(mem) == counts[k] and (lab[member[:, k]] == k).all()
        B, res = ols_slopes(new)
        want_r = beta * A[k][:, 0] if mode == "paper" else A[k][:, 0]
        np.testing.assert_allclose(B[:, 0], want_r, atol=0.05)
        np.testing.assert_allclose(B[:, 1], A[k][:, 1], atol=0.05)
        _, res_mem = ols_slopes(mem)
        np.testing.assert_allclose(res.std(0) / res_mem.std(0), 1.0 if mode == "linear" else beta, rtol=0.06)
        spread = new.std(0) / mem.std(0)
        np.testing.assert_allclose(spread[3], beta, rtol=0.05)  # ṙ
        np.testing.assert_allclose(spread[2], beta if mode == "all" else 1.0, rtol=0.05)  # r


def test_agbr_membership_and_counts_match_a_direct_computation():
    """C_k = {z : (z − μ_k)ᵀ S_k⁻¹ (z − μ_k) / D ≤ 1} on the first mixture, ⌈α N_k⌉ points for N_k ≥ c,
    none below; recomputed here with explicit inverses from an identical first GBR fit."""
    rng = np.random.default_rng(3)
    sizes, centres = (900, 700, 60), (-8.0, 0.0, 30.0)
    X = np.vstack([np.column_stack([c0 + rng.normal(size=s), rng.normal(size=s)]) for s, c0 in zip(sizes, centres)])
    y = (X @ [1.0, 2.0] + 0.1 * rng.normal(size=len(X)))[:, None]
    alpha, c = 0.7, 40
    a = AGBR(n_components=3, scale="std", slope="conditional", alpha=alpha, c=c).fit(X, y)
    g = GBR(n_components=3, scale="std", slope="conditional").fit(X, y)  # = A-GBR's first fit
    Zs = (np.hstack([y, X]) - g.center_) / g.scale_
    D = Zs.shape[1]
    N = np.array(
        [
            sum((z - g.means_[k]) @ np.linalg.inv(g.covariances_[k]) @ (z - g.means_[k]) / D <= 1 for z in Zs)
            for k in range(3)
        ]
    )
    want = np.where(N >= c, np.ceil(alpha * N), 0).astype(int)
    assert (N < c).any() and (N >= c).any()  # both branches of the N_k ≥ c rule are exercised
    np.testing.assert_array_equal(a.augmented_per_component_, want)
    assert a.n_augmented_ == want.sum()
    b = AGBR.from_state(*a.get_state())
    assert b.extrapolate == "paper" and b.n_augmented_ == a.n_augmented_


def test_agbr_paper_recipe_is_the_papers_steps_3_and_4():
    """The default augmentation equals a literal transcription of the paper's steps 3–4 (loops,
    explicit inverses, m_k divided by n_tot), drawing members and sphere weights in the same order."""
    Z, lab, _ = two_linear_components(n=400, seed=11)
    w, mu, S = mixture_of(Z, lab)
    alpha, beta, c, n_v = 1.3, 1.2, 5, 2
    m = AGBR.from_gmm(w, mu, S, n_v, alpha=alpha, beta=beta, c=c)
    assert m.extrapolate == "paper"
    got, _ = m.augment(Z, np.random.default_rng(5))
    rng, ref = np.random.default_rng(5), []
    n_r, n_tot = 1, n_v + 2 * 1
    for k in range(len(w)):
        Sinv = np.linalg.inv(S[k])
        Ck = np.array([z for z in Z if (z - mu[k]) @ Sinv @ (z - mu[k]) / n_tot <= 1])
        if len(Ck) < c:
            continue
        M = int(np.ceil(alpha * len(Ck)))
        picks, bt = rng.integers(len(Ck), size=(M, c)), rng.standard_normal((M, c))
        for j in range(M):
            b = bt[j] / np.sqrt(np.sum(bt[j] ** 2))
            pts = Ck[picks[j]]
            v = mu[k, :n_v] + beta * sum(b[i] * (pts[i, :n_v] - mu[k, :n_v]) for i in range(c))
            r = mu[k, n_v : n_v + n_r] + sum(
                b[i] * (pts[i, n_v : n_v + n_r] - mu[k, n_v : n_v + n_r]) for i in range(c)
            )
            rd = mu[k, n_v + n_r :] + beta * sum(b[i] * (pts[i, n_v + n_r :] - mu[k, n_v + n_r :]) for i in range(c))
            ref.append(np.r_[v, r, rd])
    np.testing.assert_allclose(got, np.array(ref), rtol=0, atol=1e-10)
    from agbr_rerun.experiments import VARIANTS

    ((_, opts, params),) = [v for v in VARIANTS["agbr"] if v[0] == "paper"]
    paper = AGBR(**params)
    assert opts == {} and paper.n_components == 60 and (paper.alpha, paper.beta, paper.c) == (1.0, 1.2, 5)
    assert (paper.slope, paper.tls, paper.scale, paper.guard, paper.gamma) == ("tls", "plain", "std", None, 1.0)
    assert paper.extrapolate == "paper" and paper.warm_start is False  # "recompute the GBR": a fresh refit


@pytest.mark.parametrize("mode", ["paper", "all", "linear"])
def test_agbr_augmentation_is_the_same_in_scaled_and_data_units(mode):
    """β acts on deviations from the component mean coordinate by coordinate, so augmenting in
    scaled coordinates and mapping back equals augmenting in data units."""
    Z, lab, _ = two_linear_components(n=500, seed=2)
    w, mu, S = mixture_of(Z, lab)
    s, c0 = np.array([0.01, 3.0, 250.0, 0.2]), np.array([1.0, -2.0, 5.0, 0.0])
    aug = []
    for sc, ce in ((np.ones(4), np.zeros(4)), (s, c0)):
        m = AGBR.from_gmm(w, (mu - ce) / sc, S / np.outer(sc, sc), 2, slope="conditional", beta=1.4, extrapolate=mode)
        aug.append(m.augment((Z - ce) / sc, np.random.default_rng(0))[0] * sc + ce)
    np.testing.assert_allclose(aug[1], aug[0], rtol=1e-9, atol=1e-9)


def test_agbr_refit_with_more_components(gait_data):
    """refit_components: the first fit (and its augmentation) uses n_components, the refit another K;
    prediction, rollout weights and persistence follow the refitted mixture, and the model still fits
    the known map."""
    (Xtr, ytr, _), (Xte, yte, vte) = gait_data
    m = AGBR(n_components=10, refit_components=25, slope="conditional").fit(Xtr, ytr)
    assert m.weights_.shape == (25,) and m.augmented_per_component_.shape == (10,) and m.n_augmented_ > 0
    assert m.responsibilities(Xte[:50], previous(yte)[:50]).shape == (50, 25)
    assert m.rollout(Xte[:200].reshape(2, 100, 4), yte[[0, 100]], return_weights=True).weights.shape == (2, 100, 25)
    assert rms(m.predict(Xte), vte) < 3 * 6 * NOISE
    b = AGBR.from_state(*m.get_state())
    np.testing.assert_array_equal(b.predict(Xte), m.predict(Xte))
    with pytest.raises(ModelError, match="too few for a refit with 1000"):
        AGBR(n_components=5, refit_components=1000, c=5).fit(Xtr[:2000], ytr[:2000])
    for bad in (2.5, 0, True):  # 0 is not "same K", True is not 1
        with pytest.raises(ModelError, match="refit_components"):
            AGBR(n_components=5, refit_components=bad).fit(Xtr, ytr)
    with pytest.raises(ModelError, match="not fitted"):
        AGBR().members(np.zeros((3, 7)))
    with pytest.raises(ModelError, match="Zs must be"):
        m.members(np.zeros((3, 2)))


# ---- bad inputs ------------------------------------------------------------------------------
def test_bad_inputs_raise_model_errors(gait_data):
    (Xtr, ytr, _), _ = gait_data
    m = GBR(n_components=5)
    with pytest.raises(ModelError, match="not fitted"):
        m.predict(Xtr)
    bad = Xtr.copy()
    bad[17, 2] = np.nan
    with pytest.raises(ModelError, match=r"NaN.*\(17, 2\)"):
        m.fit(bad, ytr)
    with pytest.raises(ModelError, match="rows"):
        m.fit(Xtr, ytr[:-1])
    with pytest.raises(ModelError, match="too few"):
        GBR(n_components=60).fit(Xtr[:400], ytr[:400])
    m.fit(Xtr, ytr)
    with pytest.raises(ModelError, match="3 columns, expected 4"):
        m.predict(Xtr[:, :3])
    with pytest.raises(ModelError, match="y_prev"):
        m.predict(Xtr, ytr[:, :2])
    with pytest.raises(ModelError, match="NaN"):
        m.predict(np.full((2, 4), np.inf))
    with pytest.raises(ModelError, match="slope"):
        GBR(slope="ols").fit(Xtr, ytr)
    with pytest.raises(ModelError, match="eiv"):
        GBR(slope="eiv", scale="std").fit(Xtr, ytr)
    with pytest.raises(ModelError, match="even"):
        AGBR(n_components=5).fit(Xtr[:, :3], ytr)
    with pytest.raises(ModelError, match="extrapolate"):
        AGBR(n_components=5, extrapolate="r").fit(Xtr, ytr)
    collapsed = np.zeros((500, 2))
    collapsed[:10] = np.arange(20).reshape(10, 2)
    with pytest.raises(ModelError, match="mixture fit failed"):
        failed = GBR(n_components=5, scale="none", reg_covar=0.0)
        failed.fit(collapsed, np.zeros((500, 1)))
    with pytest.raises(ModelError, match="not fitted"):
        failed.predict(collapsed)
    with pytest.raises(ModelError, match="positive definite"):
        GBR.from_gmm([1.0], [[0.0, 0.0]], [[[1.0, 2.0], [2.0, 1.0]]], 1)


def test_every_parameter_has_a_constraint():
    for cls in (GBR, AGBR, PhaseModel, GeometricModel):
        assert set(cls._parameter_constraints) == set(cls().get_params()), cls.__name__


@pytest.mark.parametrize(
    ("model", "message"),
    [
        (GBR(slope="x"), "GBR: slope must be one of 'tls', 'conditional', 'eiv', got 'x'"),
        (GBR(n_components=0), "GBR: n_components must be an integer >= 1, got 0"),
        (GBR(n_components=2.0), "GBR: n_components must be an integer >= 1, got 2.0"),
        (GBR(guard=1.0), "GBR: guard must be None or a number in (0, 1), got 1.0"),
        (
            GBR(scale="mad"),
            ("GBR: scale must be one of 'noise', 'std', 'none' or an array (D,) of positive column scales, got 'mad'"),
        ),
        (GBR(branching="yes"), "GBR: branching must be True or False, got 'yes'"),
        (GBR(tls_max_gain=0), "GBR: tls_max_gain must be None or a number > 0, got 0"),
        (GBR(evidence="next"), "GBR: evidence must be one of 'current', 'previous', got 'next'"),
        (GBR(slope="eiv", scale="none"), "GBR: slope='eiv' needs noise-scaled coordinates"),
        (AGBR(alpha=0), "AGBR: alpha must be a number > 0, got 0"),
        (AGBR(c=2.5), "AGBR: c must be an integer >= 1, got 2.5"),
        (AGBR(extrapolate="r"), "AGBR: extrapolate must be one of 'paper', 'all', 'linear', 'symmetry', got 'r'"),
        (AGBR(velocity_columns=[1.5]), "AGBR: velocity_columns must be None or an array of column indices into X"),
        (AGBR(slope="ols"), "AGBR: slope must be one of"),
        (PhaseModel(n_harmonics=-1), "PhaseModel: n_harmonics must be an integer >= 0, got -1"),
        (GeometricModel(n_bins=0), "GeometricModel: n_bins must be an integer >= 1, got 0"),
        (GeometricModel(ridge=float("nan")), "GeometricModel: ridge must be a number >= 0, got nan"),
    ],
)
def test_bad_parameters_are_named_before_any_work(model, message):
    X, y = np.zeros((5, 4)), np.zeros((5, 3))  # far too few rows: the parameters are checked first
    with pytest.raises(ModelError) as err:
        model.fit(X, y, phase=np.zeros(5))
    assert str(err.value).startswith(message)


@pytest.mark.parametrize("scale", ["std", "noise"])
def test_predictions_are_equivariant_to_units(gait_data, scale):
    """Changing units (mm instead of m, an offset) must not change the model: the scaling removes them."""
    (Xtr, ytr, _), (Xte, yte, _) = gait_data
    a, b = np.array([1000.0, 0.5, 2.0, 3.0]), np.array([5.0, -1.0, 0.0, 2.0])
    c, d = np.array([10.0, 0.1, 1.0]), np.array([1.0, 0.0, -3.0])
    m1 = GBR(n_components=10, scale=scale).fit(Xtr, ytr)
    m2 = GBR(n_components=10, scale=scale).fit(Xtr * a + b, ytr * c + d)
    p1 = m1.predict(Xte, previous(yte))
    p2 = m2.predict(Xte * a + b, previous(yte) * c + d)
    np.testing.assert_allclose((p2 - d) / c, p1, rtol=0, atol=1e-6 * np.abs(p1).max())
