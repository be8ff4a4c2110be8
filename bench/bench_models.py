"""Models, rows 1–3: GBR prediction vs the `gmr` package, batched vs per-stride rollout, A-GBR fit vs one
scikit-learn GaussianMixture fit; and the rollout with per-step predictive covariances and their
propagation to the stride displacement vs the plain rollout. Also the machine's float64 matmul rate, to
judge the rollout's FLOP rate.

Run: `python bench/bench_models.py [--quick]` (or `make bench`).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
from gmr import GMM
from sklearn.mixture import GaussianMixture
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import side_by_side  # noqa: E402

from agbr_rerun.models import AGBR, GBR  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def matmul_gflops(n: int = 1500, repeats: int = 5) -> float:
    """Best-of-`repeats` float64 GFLOP/s of an n×n matmul (the machine's practical BLAS ceiling now)."""
    a, b = np.random.default_rng(0).standard_normal((2, n, n))
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def random_mixture(K: int, D: int, seed: int = 0):
    """Well-conditioned random mixture: weights (K,), means (K, D), covariances (K, D, D)."""
    rng = np.random.default_rng(seed)
    mu = rng.normal(0, 2, (K, D))
    A = rng.normal(size=(K, D, D)) / np.sqrt(D)
    S = A @ A.transpose(0, 2, 1) + 0.3 * np.eye(D)
    w = rng.random(K) + 0.2
    return w / w.sum(), mu, S


def sample(w, mu, S, N: int, seed: int = 1) -> np.ndarray:
    """N joint samples (N, D) from the mixture."""
    rng = np.random.default_rng(seed)
    k = rng.choice(len(w), size=N, p=w)
    return mu[k] + np.einsum("nij,nj->ni", np.linalg.cholesky(S)[k], rng.standard_normal(mu[k].shape))


def row_predict(quick: bool) -> list[dict]:
    K, D, n = 60, 30, 3
    N = 10_000 if quick else 100_000
    w, mu, S = random_mixture(K, D)
    Z = sample(w, mu, S, N)
    y_prev, X = Z[:, :n] + 0.1 * np.random.default_rng(2).standard_normal((N, n)), Z[:, n:]
    classic = GBR.from_gmm(w, mu, S, n, slope="conditional", branching=False, guard=None)
    branch = GBR.from_gmm(w, mu, S, n, slope="conditional", branching=True)  # default guard on
    peer = GMM(K, priors=w, means=mu, covariances=S)
    idx = np.arange(n, D)
    params = {"components": K, "dims": D, "outputs": n, "samples": N}
    diff = float(np.abs(classic.predict(X) - peer.predict(idx, X)).max())
    r1 = side_by_side(
        "GBR predict (classic weights) vs gmr",
        lambda: classic.predict(X),
        lambda: peer.predict(idx, X),
        target="ratio ≤ 0.2 (≥ 5× faster)",
        params={**params, "max_abs_diff": diff},
        repeats=3 if quick else 5,
        peer_name="gmr.GMM.predict",
    )
    r2 = side_by_side(
        "GBR predict with branching (y_p) vs without",
        lambda: branch.predict(X, y_prev),
        lambda: classic.predict(X),
        target="ratio ≤ 1.3",
        params={**params, "guard": branch.guard},
        repeats=3 if quick else 5,
        peer_name="ours, classic weights",
    )
    return [r1, r2]


def row_rollout(quick: bool, gflops: float, gflops_1: float) -> list[dict]:
    K, D, n = 60, 30, 3
    S_, L = (40, 60) if quick else (200, 120)
    w, mu, S = random_mixture(K, D)
    model = GBR.from_gmm(w, mu, S, n, slope="conditional", branching=True)  # default guard on
    Z = sample(w, mu, S, S_ * L, seed=3).reshape(S_, L, D)
    X, y0 = Z[:, :, n:], Z[:, 0, :n]

    def one_at_a_time():
        return np.stack([model.rollout(X[s : s + 1], y0[s : s + 1])[0] for s in range(S_)])

    diff = float(np.abs(model.rollout(X, y0) - one_at_a_time()).max())
    row = side_by_side(
        "GBR rollout batched over strides vs one stride at a time",
        lambda: model.rollout(X, y0),
        one_at_a_time,
        target="ratio ≤ 0.05 (≥ 20× from batching)",
        params={"strides": S_, "steps": L, "components": K, "dims": D, "max_abs_diff": diff},
        repeats=3,
        peer_name="ours, one stride per call",
    )
    d = D - n
    # multiply-adds in one step of one stride: x-marginal Mahalanobis (d²), conditional mean and
    # Mahalanobis of y_p (d·n + n²), local slopes (d·n)
    flop = 2 * K * (d * d + 2 * d * n + n * n)
    row["params"].update(
        {
            "us_per_step_per_stride": round(row["ours_s"] / (S_ * L) * 1e6, 3),
            "us_per_step_per_stride_unbatched": round(row["peer_s"] / (S_ * L) * 1e6, 3),
            "flop_per_step_per_stride": flop,
            "achieved_gflops": round(flop * S_ * L / row["ours_s"] / 1e9, 2),
            "machine_matmul_gflops": round(gflops, 2),
            "machine_matmul_gflops_1_thread": round(gflops_1, 2),
        }
    )
    # the rollout loop runs single-threaded BLAS (models/gbr.py), so the 1-thread rate is its ceiling
    row["params"]["fraction_of_matmul_rate"] = round(row["params"]["achieved_gflops"] / gflops, 3)
    row["params"]["fraction_of_1_thread_rate"] = round(row["params"]["achieved_gflops"] / gflops_1, 3)
    return [row]


def row_rollout_uncertainty(quick: bool) -> list[dict]:
    """Rollout with per-step covariances + `evaluate.stride_displacement_cov` vs the plain rollout and
    `stride_displacements`, batched, same strides (strides of different lengths, as in `predict_trial`)."""
    from agbr_rerun.evaluate import stride_displacement_cov, stride_displacements
    from agbr_rerun.se2 import stride_batch

    K, D, n = 60, 30, 3
    S_, L = (40, 60) if quick else (200, 120)
    w, mu, S = random_mixture(K, D)
    model = GBR.from_gmm(w, mu, S, n, slope="conditional", branching=True)  # default guard on
    rng = np.random.default_rng(4)
    starts = np.r_[0, np.cumsum(rng.integers(int(0.8 * L), L + 1, size=S_))]
    batch = stride_batch(starts)
    Z = sample(w, mu, S, int(starts[-1]), seed=5)
    X, y0, dt = batch.gather(Z[:, n:]), Z[starts[:-1], :n], 1 / 120

    def plain():
        v = model.rollout(X, y0)
        return stride_displacements(batch.scatter(v, int(starts[-1])), starts, dt)

    def with_cov():
        v, cov = model.rollout(X, y0, return_cov=True)
        return (
            stride_displacements(batch.scatter(v, int(starts[-1])), starts, dt),
            stride_displacement_cov(v, cov, batch.inside, dt),
        )

    diff = float(np.abs(plain() - with_cov()[0]).max())
    row = side_by_side(
        "GBR rollout + stride displacement, with covariances vs without",
        with_cov,
        plain,
        target="ratio ≤ 2.5",
        repeats=3,
        peer_name="ours, rollout without covariances",
        params={"strides": S_, "max_steps": L, "components": K, "dims": D, "max_abs_diff_mean": diff},
    )
    return [row]


def _gait_features(quick: bool):
    """(X, y) of the shipped BigANT training trials through the package's own front end (every 3rd frame)."""
    from agbr_rerun.experiments import load_manifest
    from agbr_rerun.pipeline import MotilityPipeline
    from agbr_rerun.readers import read_trial

    root = ROOT / "recordings"
    entries = [e for e in load_manifest(root) if e["experiment"] == "bigant" and e["split"] == "train"]
    trials = [read_trial(root / e["file"]) for e in entries[: 1 if quick else None]]
    pipe = MotilityPipeline("gbr").fit_layout(trials)
    kins = [pipe.kinematics(t) for t in trials]
    pipe.fit_frontend(kins)
    X, y, _ = pipe.training_arrays([pipe.features_from(k) for k in kins])
    return X[::3], y[::3]


def row_agbr_fit(quick: bool) -> list[dict]:
    X, y = _gait_features(quick)
    K = 20 if quick else 60
    model = AGBR(K)
    Zs = model._prepare(X, y)  # the scaled joint samples A-GBR's first fit sees

    def peer():
        return GaussianMixture(
            K,
            covariance_type="full",
            reg_covar=model.reg_covar,
            max_iter=model.max_iter,
            tol=model.tol,
            n_init=model.n_init,
            random_state=model.random_state,
        ).fit(Zs)

    # both sides single-threaded BLAS/OpenMP so a busy shared machine does not decide the ratio
    with threadpool_limits(limits=1):
        row = side_by_side(
            "A-GBR fit (GBR fit + augment + warm refit) vs one GaussianMixture fit",
            lambda: AGBR(K).fit(X, y),
            peer,
            target="ratio ≤ 1.6",
            params={"components": K, "samples": len(X), "dims": Zs.shape[1]},
            repeats=1 if quick else 3,
            peer_name="sklearn GaussianMixture(full).fit",
        )
        m, g = AGBR(K).fit(X, y), peer()
    row["params"].update({"augmented": m.n_augmented_, "refit_iter": m.n_iter_, "peer_iter": int(g.n_iter_)})
    return [row]


def run(quick: bool = False) -> list[dict]:
    gflops = matmul_gflops()
    with threadpool_limits(limits=1):
        gflops_1 = matmul_gflops()
    rows = [
        {
            "name": "machine: float64 matmul 1500×1500",
            "ours_s": 2 * 1500**3 / gflops / 1e9,
            "peer_s": None,
            "ratio": None,
            "target": "report",
            "peer": "",
            "params": {"gflops": round(gflops, 2), "gflops_1_thread": round(gflops_1, 2)},
        }
    ]
    rows += row_predict(quick)
    rows += row_rollout(quick, gflops, gflops_1)
    rows += row_rollout_uncertainty(quick)
    rows += row_agbr_fit(quick)
    return rows


if __name__ == "__main__":
    for r in run(quick="--quick" in sys.argv):
        print(json.dumps(r))
