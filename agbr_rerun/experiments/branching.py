"""The paper's illustrative example (`examples.branching`) as figure data: the report draws it from the
evaluation file, so it never runs the example itself."""

from __future__ import annotations

from typing import Any

import numpy as np

#: the example's settings in the report: σ, samples, seed and K of docs/models.md
BRANCHING_PARAMS = {"n": 1000, "sigma": 0.05, "seed": 0, "n_components": 12}


def branching_example(
    n: int = BRANCHING_PARAMS["n"],
    sigma: float = BRANCHING_PARAMS["sigma"],
    seed: int = BRANCHING_PARAMS["seed"],
    n_components: int = BRANCHING_PARAMS["n_components"],
) -> dict[str, Any]:
    """Samples of y² = (x−1)²(x+1)², the fitted mixture in data coordinates (means (K, 2) and
    covariances (K, 2, 2) of (x, y)), GBR followed from each branch and classic GMR along
    x ∈ [-0.8, 0.8], and the largest branch errors; JSON-able (lists and floats)."""
    from ..examples import branching as br

    x, y = br.sample(n, sigma, seed)
    model = br.fit(x, y, n_components, seed)
    order = [1, 0]  # the mixture lives in (y, x); show (x, y)
    S = np.diag(model.scale_[order])
    means = model.center_[order] + model.means_[:, order] * model.scale_[order]
    covs = S @ model.covariances_[:, order][:, :, order] @ S
    xp = np.linspace(br.X_START, br.X_END, br.N_STEPS)
    truth = br.branch_values(xp)
    return {
        "params": {"n": n, "sigma": sigma, "seed": seed, "n_components": n_components},
        "samples": {"x": x.tolist(), "y": y.tolist()},
        "weights": model.weights_.tolist(),
        "means": means.tolist(),
        "covariances": covs.tolist(),
        "x_path": xp.tolist(),
        "branch_plus": truth[0].tolist(),
        "branch_minus": truth[1].tolist(),
        "gbr_plus": br.follow(model, xp, truth[0, 0]).tolist(),
        "gbr_minus": br.follow(model, xp, truth[1, 0]).tolist(),
        "classic": br.classic(model, xp).tolist(),
        "errors": br.branch_errors(model, xp),
    }
