"""Synthetic robots: a 60 s trial against its real-time length (target ≤ 5 s on 2 cores), and the batched
Newton friction balance against scipy.optimize.minimize (BFGS) frame by frame on the same frames."""

from __future__ import annotations

import sys

import numpy as np
from common import median_time, side_by_side
from scipy.optimize import minimize

from agbr_rerun.synth import simulate_bigant, simulate_multipod
from agbr_rerun.synth.physics import solve_body_velocity


def _per_frame_minimize(p, pdot, c, eps):
    out = np.empty((len(p), 3))
    for n in range(len(p)):  # the peer: one generic solve per frame

        def f(x, n=n):
            u = np.stack([x[0] - x[2] * p[n, :, 1], x[1] + x[2] * p[n, :, 0]], -1) + pdot[n]
            s = np.sqrt(np.sum(u * u, -1) + eps * eps)
            g = np.einsum("f,fa->a", c[n] / s, u)
            return np.sum(c[n] * s), np.array(
                [g[0], g[1], np.sum(c[n] / s * (p[n, :, 0] * u[:, 1] - p[n, :, 1] * u[:, 0]))]
            )

        out[n] = minimize(f, np.zeros(3), jac=True, method="BFGS", options={"gtol": 1e-10}).x
    return out


def run(quick: bool = False) -> list[dict]:
    seconds = 10.0 if quick else 60.0
    repeats = 1 if quick else 3
    rows = []
    for name, sim in (("bigant", simulate_bigant), ("multipod", simulate_multipod)):
        ours = median_time(lambda sim=sim: sim(seconds=seconds, seed=1), repeats, warmup=False)
        rows.append(
            {
                "name": f"synth: simulate {name} {seconds:g} s trial",
                "ours_s": ours,
                "peer_s": seconds,
                "ratio": ours / seconds,
                "target": f"ours ≤ 5 s for 60 s (ratio ≤ {5 / 60:.3f})",
                "peer": "real-time length of the trial",
                "params": {"seconds": seconds, "rate": 120, "oversample": 4, "repeats": repeats},
            }
        )
    s = simulate_bigant(seconds=4.0, seed=2)
    n = 60 if quick else 240
    p, pdot, c = s.robot.balance_inputs(s.truth.shape[:n], s.truth.shape_vel[:n], s.truth.friction[:n])
    eps = s.robot.eps
    row = side_by_side(
        "synth: friction balance, batched Newton vs per-frame BFGS",
        lambda: solve_body_velocity(p, pdot, c, eps),
        lambda: _per_frame_minimize(p, pdot, c, eps),
        target="ratio ≤ 0.05",
        params={"frames": n, "feet": 6, "eps": eps},
        repeats=1 if quick else 3,
        peer_name="scipy.optimize.minimize BFGS per frame",
    )
    v_ours, v_peer = solve_body_velocity(p, pdot, c, eps), _per_frame_minimize(p, pdot, c, eps)
    row["params"]["max_abs_diff"] = float(np.abs(v_ours - v_peer).max())
    rows.append(row)
    return rows


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    for r in run(quick=quick):
        print(
            f"{r['name']}: ours {r['ours_s']:.3f} s, peer {r['peer_s']:.3f} s ({r['peer']}), "
            f"ratio {r['ratio']:.4f}, target {r['target']}, params {r['params']}"
        )
