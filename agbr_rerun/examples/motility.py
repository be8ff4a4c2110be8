"""A known motility map v = A(r) ṙ on a noisy limit cycle, to check the models against ground truth.

`python -m agbr_rerun.examples.motility` prints the one-step, rollout and extrapolation errors of
GBR / A-GBR variants, Phase and Geometric (the table in docs/models.md).
"""

from __future__ import annotations

import argparse

import numpy as np

NOISE = 0.01  # noise std on r; 6× that on ṙ and v (derivatives are noisier)


def motility_map(r: np.ndarray) -> np.ndarray:
    """A(r) (..., 3, 2) for shapes r (..., 2): smooth, shape-dependent, full rank."""
    r1, r2 = r[..., 0], r[..., 1]
    A = np.empty(r.shape[:-1] + (3, 2))
    A[..., 0, 0], A[..., 0, 1] = 1 + 0.5 * r1, 0.3
    A[..., 1, 0], A[..., 1, 1] = 0.2 * r2, 0.8
    A[..., 2, 0], A[..., 2, 1] = 0.4, -0.6 + 0.3 * r1
    return A


def gait(n_strides: int, freq: float = 1.0, rate: float = 100.0, seed: int = 0, noise: float = NOISE):
    """Shape r (2-D) on a limit cycle with stride-to-stride amplitude, asymmetry and frequency jitter.

    Returns X (T, 4) = measured (r, ṙ), y (T, 3) measured v, v (T, 3) true v = A(r) ṙ, phase (T,) rad;
    all in time order at `rate` Hz."""
    rng = np.random.default_rng(seed)
    knots = np.arange(n_strides + 1)
    amp, asym = 1 + 0.15 * rng.standard_normal(n_strides + 1), 0.2 * rng.standard_normal(n_strides + 1)
    f = freq * (1 + 0.1 * rng.standard_normal(n_strides + 1))
    s = np.arange(int(n_strides / freq * rate)) / rate * freq
    a, b, ff = (np.interp(s, knots, k) for k in (amp, asym, f))
    phi = 2 * np.pi * np.cumsum(ff) / rate
    r = np.c_[a * np.cos(phi), a * np.sin(phi) + b * np.sin(2 * phi)]
    rd = np.gradient(r, 1 / rate, axis=0)
    v = np.einsum("tij,tj->ti", motility_map(r), rd)
    X = np.hstack([r, rd]) + noise * rng.standard_normal((len(r), 4)) * np.r_[1, 1, 6, 6]
    return X, v + 6 * noise * rng.standard_normal(v.shape), v, np.mod(phi, 2 * np.pi)


def _rms(a, b) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


def measure(seeds=range(3), n_components: int = 30, stride: int = 100) -> dict[str, dict[str, float]]:
    """Mean over datasets of: one-step error (held-out strides, same frequency, observed y_prev),
    free-running rollout error per stride, extrapolation error at 1.4× stride frequency, guard rate."""
    from ..models import AGBR, GBR, PAPER_RECIPE, GeometricModel, PhaseModel

    variants = {
        "GBR paper recipe": (GBR, PAPER_RECIPE),
        "GBR defaults": (GBR, {}),
        "GBR evidence=previous": (GBR, {"evidence": "previous"}),
        "GBR previous, no guard": (GBR, {"evidence": "previous", "guard": None}),
        "GBR classic (branching=False)": (GBR, {"branching": False}),
        "GBR conditional slope": (GBR, {"slope": "conditional", "evidence": "previous"}),
        "GBR eiv slope": (GBR, {"slope": "eiv", "evidence": "previous"}),
        "A-GBR paper recipe": (AGBR, PAPER_RECIPE),
        "A-GBR defaults": (AGBR, {}),
        "A-GBR evidence=previous": (AGBR, {"evidence": "previous"}),
        "A-GBR classic": (AGBR, {"branching": False}),
        "Phase": (PhaseModel, None),
        "Geometric": (GeometricModel, None),
    }
    out: dict[str, dict[str, list]] = {k: {} for k in variants}
    for seed in seeds:
        Xtr, ytr, _, ptr = gait(40, seed=10 + seed)
        Xte, yte, vte, pte = gait(10, seed=30 + seed)
        Xhi, yhi, vhi, phi_ = gait(10, freq=1.4, seed=20 + seed)
        S = len(Xte) // stride
        for name, (cls, params) in variants.items():
            if params is None:
                m = cls().fit(Xtr, ytr, phase=ptr)
                one = lambda X, y, ph, m=m: m.predict(X, phase=ph)  # noqa: E731
                ro = m.rollout(
                    Xte[: S * stride].reshape(S, stride, 4), yte[:S], phase=pte[: S * stride].reshape(S, stride)
                )
                guard = 0.0
            else:
                m = cls(n_components=n_components, random_state=seed, **params).fit(Xtr, ytr)
                prev = lambda a: np.vstack([a[:1], a[:-1]])  # noqa: E731
                one = lambda X, y, ph, m=m, prev=prev: m.predict(X, prev(y), X_prev=prev(X))  # noqa: E731
                # each stride starts from the observed sample just before it
                starts = np.arange(S) * stride
                res = m.rollout(
                    Xte[: S * stride].reshape(S, stride, 4),
                    yte[np.maximum(starts - 1, 0)],
                    x0=Xte[np.maximum(starts - 1, 0)],
                    return_weights=True,
                )
                ro, guard = res.y, res.guard_rate
            rec = out[name]
            rec.setdefault("one-step", []).append(_rms(one(Xte, yte, pte), vte))
            rec.setdefault("rollout", []).append(_rms(ro.reshape(-1, 3), vte[: S * stride]))
            rec.setdefault("extrapolation x1.4", []).append(_rms(one(Xhi, yhi, phi_), vhi))
            rec.setdefault("guard rate", []).append(guard)
    return {k: {c: float(np.mean(v)) for c, v in rec.items()} for k, rec in out.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--components", type=int, default=30)
    a = p.parse_args(argv)
    table = measure(range(a.seeds), a.components)
    cols = list(next(iter(table.values())))
    print(f"| model | {' | '.join(cols)} |\n|---|{'---|' * len(cols)}")
    for name, rec in table.items():
        print(f"| {name} | " + " | ".join(f"{rec[c]:.3f}" for c in cols) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
