"""The paper's illustrative example: GBR follows each branch of y² = (x−1)²(x+1)², classic GMR cannot."""

from __future__ import annotations

import numpy as np
import pytest

from agbr_rerun.examples import branching


def test_sample_matches_the_stated_distribution():
    x, y = branching.sample(20000, sigma=0.05, seed=0)
    assert -1.5 - 0.25 < x.min() < -1.45 and 1.45 < x.max() < 1.5 + 0.25
    # distance to the nearer branch is the noise (about σ·√(1 + slope²), slopes |2x| ≤ 3)
    resid = np.abs(branch_residual(x, y))
    assert 0.04 < np.median(resid) < 0.12
    above = y > 0  # half the points on each branch away from the crossings at x = ±1
    mid = np.abs(x) < 0.7
    assert abs(above[mid].mean() - 0.5) < 0.02


def branch_residual(x, y):
    b = branching.branch_values(x)
    return np.min(np.abs(y[None] - b), axis=0)


@pytest.mark.parametrize("seed", range(5))
def test_gbr_follows_each_branch_where_classic_gmr_cannot(seed):
    x, y = branching.sample(1000, sigma=0.05, seed=seed)
    model = branching.fit(x, y, n_components=12, seed=seed)
    err = branching.branch_errors(model)  # path x = -0.8 → 0.8 in steps of 0.01
    assert err["gbr_plus"] < 0.15 and err["gbr_minus"] < 0.15
    assert max(err["classic_plus"], err["classic_minus"]) > 0.5


def test_follow_is_the_step_by_step_feedback_loop():
    x, y = branching.sample(1000, sigma=0.05, seed=7)
    model = branching.fit(x, y, n_components=12, seed=7)
    path = np.linspace(-0.8, 0.8, 33)
    got = branching.follow(model, path, 0.36)
    yp = np.array([[0.36]])
    for i, xi in enumerate(path):
        yp = model.predict(np.array([[xi]]), y_prev=yp)
        assert got[i] == pytest.approx(yp[0, 0], abs=1e-12)
