"""The paper's illustrative example: GBR following the two branches of y² = (x−1)²(x+1)².

`python -m agbr_rerun.examples.branching [--sigma 0.05 0.15] [--seeds 5]` prints the branch-following
errors (the numbers in docs/models.md).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable

import numpy as np

from ..models import GBR, PAPER_RECIPE

X_START, X_END, N_STEPS = -0.8, 0.8, 161  # the path tested: x from -0.8 to 0.8 in steps of 0.01


def branch_values(x: np.ndarray) -> np.ndarray:
    """The two branches ±(x−1)(x+1) at x (N,) → (2, N): row 0 the plus (+(x²−1)), row 1 the minus."""
    x = np.asarray(x, dtype=np.float64)
    y = (x - 1.0) * (x + 1.0)
    return np.stack([y, -y])


def sample(n: int = 1000, sigma: float = 0.15, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n points: x ~ U[−1.5, 1.5], a branch at random (p = ½), N(0, σ²) noise on x and y. → x (n,), y (n,)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.5, 1.5, n)
    y = branch_values(x)[rng.integers(2, size=n), np.arange(n)]
    return x + rng.normal(0.0, sigma, n), y + rng.normal(0.0, sigma, n)


def fit(x: np.ndarray, y: np.ndarray, n_components: int = 12, seed: int = 0, **params) -> GBR:
    """A GBR of y on x. Defaults follow the paper: TLS slopes over all directions, no rescaling (both
    coordinates carry the same noise, which is what TLS assumes)."""
    params = {**PAPER_RECIPE, "scale": "none", **params}
    return GBR(n_components=n_components, random_state=seed, **params).fit(
        np.asarray(x)[:, None], np.asarray(y)[:, None]
    )


def follow(model: GBR, x_path: np.ndarray, y_start: float) -> np.ndarray:
    """GBR along x_path (L,) starting from y_prev = y_start: each step feeds its own prediction. → (L,)."""
    return model.rollout(np.asarray(x_path, dtype=np.float64)[None, :, None], np.array([[y_start]]))[0, :, 0]


def classic(model: GBR, x_path: np.ndarray) -> np.ndarray:
    """Classic GMR along x_path (weights from x alone) → (L,)."""
    return model.predict(np.asarray(x_path, dtype=np.float64)[:, None])[:, 0]


def branch_errors(model: GBR, x_path: np.ndarray | None = None) -> dict[str, float]:
    """Largest |prediction − branch| along the path for GBR started on each branch (`gbr_plus`,
    `gbr_minus`) and for classic GMR against each branch (`classic_plus`, `classic_minus`)."""
    x_path = np.linspace(X_START, X_END, N_STEPS) if x_path is None else np.asarray(x_path)
    truth = branch_values(x_path)
    plain = classic(model, x_path)
    out = {}
    for name, row in (("plus", truth[0]), ("minus", truth[1])):
        out[f"gbr_{name}"] = float(np.abs(follow(model, x_path, row[0]) - row).max())
        out[f"classic_{name}"] = float(np.abs(plain - row).max())
    return out


def measure(
    sigmas: Iterable[float] = (0.05, 0.15),
    seeds: Iterable[int] = range(5),
    n: int = 1000,
    n_components: int = 12,
    start: float = X_START,
    **params,
) -> list[dict]:
    """Branch errors for every (σ, seed) on the path start → −start: a list of dicts with sigma, seed
    and `branch_errors` keys. slope="eiv" scales both coordinates by σ (their known noise)."""
    rows = []
    path = np.linspace(start, -start, int(round(-2 * start / 0.01)) + 1)
    for sigma in sigmas:
        extra = {"scale": np.array([sigma, sigma])} if params.get("slope") == "eiv" else {}
        for seed in seeds:
            x, y = sample(n, sigma, seed)
            model = fit(x, y, n_components, seed, **params, **extra)
            rows.append({"sigma": sigma, "seed": seed, **branch_errors(model, path)})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sigma", type=float, nargs="+", default=[0.05, 0.15])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--components", type=int, default=12)
    p.add_argument("--start", type=float, default=X_START, help="path from x = start to x = -start")
    p.add_argument("--slope", default="tls", choices=["tls", "conditional", "eiv"])
    p.add_argument("--gamma", type=float, default=1.0)
    a = p.parse_args(argv)
    rows = measure(a.sigma, range(a.seeds), a.n, a.components, a.start, slope=a.slope, gamma=a.gamma)
    print("sigma seed  gbr_plus gbr_minus  classic_plus classic_minus")
    for r in rows:
        print(
            f"{r['sigma']:5.2f} {r['seed']:4d}  {r['gbr_plus']:8.3f} {r['gbr_minus']:9.3f}  "
            f"{r['classic_plus']:12.3f} {r['classic_minus']:13.3f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
