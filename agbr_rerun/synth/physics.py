"""Quasi-static friction balance of a planar body on feet, and SE(2) integration.

Every function is vectorised over frames: frame n's solution depends on that frame's inputs only.
Shapes: N frames, F feet. Foot positions and velocities are in the body frame (m, m/s).
"""

from __future__ import annotations

import numpy as np


def contact_weight(height: np.ndarray, h0: float, width: float, floor: float) -> np.ndarray:
    """Smooth contact weight in [floor, 1] from foot height (m): a logistic step at `h0` of `width`."""
    z = np.clip((np.asarray(height) - h0) / width, -60.0, 60.0)
    return floor + (1.0 - floor) / (1.0 + np.exp(z))


def _lever(p: np.ndarray) -> np.ndarray:
    """(N, F, 2, 3) maps B with u = B v + pdot: slip of a foot at p from the body twist v = (vx, vy, w)."""
    B = np.zeros(p.shape[:-1] + (2, 3))
    B[..., 0, 0] = 1.0
    B[..., 1, 1] = 1.0
    B[..., 0, 2] = -p[..., 1]
    B[..., 1, 2] = p[..., 0]
    return B


def _scale(p: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """(N, F, 2) diagonal of S = diag(1, k) per foot for lateral friction ratios k (N, F) or (F,)."""
    k = np.broadcast_to(np.asarray(lateral, dtype=np.float64), p.shape[:-1])
    return np.stack([np.ones_like(k), k], axis=-1)


def _slip_maps(p: np.ndarray, pdot: np.ndarray, lateral: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(B (N, F, 2, 3), ṗ (N, F, 2)) in scaled slip coordinates S u = S B v + S ṗ, S = diag(1, k) per foot.

    With `lateral` k (or None: k = 1) the friction potential c √(|S u|² + ε²) is anisotropic: a foot
    slipping sideways (body y) meets k times the friction of one slipping fore-aft (body x).
    """
    B = _lever(p)
    if lateral is None:
        return B, pdot
    scale = _scale(p, lateral)
    return B * scale[..., None], pdot * scale


def viscous_body_velocity(
    p: np.ndarray, pdot: np.ndarray, c: np.ndarray, lateral: np.ndarray | None = None
) -> np.ndarray:
    """(N, 3) body twist of the viscous limit ε → ∞ (forces −c S²u): a weighted least-squares solve."""
    B, pdot = _slip_maps(p, pdot, lateral)
    return _viscous(B, pdot, c)


def _viscous(B: np.ndarray, pdot: np.ndarray, c: np.ndarray) -> np.ndarray:
    H = np.einsum("nf,nfai,nfaj->nij", c, B, B)
    rhs = -np.einsum("nf,nfai,nfa->ni", c, B, pdot)
    return np.linalg.solve(H, rhs[..., None])[..., 0]


def friction_forces(
    v: np.ndarray, p: np.ndarray, pdot: np.ndarray, c: np.ndarray, eps: float, lateral: np.ndarray | None = None
) -> np.ndarray:
    """(N, F, 2) regularised Coulomb forces −c S²u/√(|S u|²+ε²) (per unit normal load) on each foot.

    S = diag(1, k) with k = `lateral` (N, F) (None: isotropic, S = I); body-frame components.
    """
    B, sp = _slip_maps(p, pdot, lateral)
    su = np.einsum("nfai,ni->nfa", B, v) + sp  # S u (u itself when isotropic)
    s2u = su if lateral is None else su * _scale(p, lateral)
    if np.isinf(eps):
        return -c[..., None] * s2u
    return -c[..., None] * s2u / np.sqrt(np.sum(su * su, axis=-1, keepdims=True) + eps * eps)


def balance_residual(
    v: np.ndarray, p: np.ndarray, pdot: np.ndarray, c: np.ndarray, eps: float, lateral: np.ndarray | None = None
) -> np.ndarray:
    """(N, 3) relative residual of horizontal force and moment balance.

    Force components are divided by Σ c_i (the largest total friction possible), the moment by Σ c_i |p_i|.
    """
    F = friction_forces(v, p, pdot, c, eps, lateral)
    net = F.sum(axis=1)
    moment = np.sum(p[..., 0] * F[..., 1] - p[..., 1] * F[..., 0], axis=1)
    scale_f = c.sum(axis=1)
    scale_m = np.sum(c * np.linalg.norm(p, axis=-1), axis=1)
    return np.column_stack([net[:, 0] / scale_f, net[:, 1] / scale_f, moment / scale_m])


def solve_body_velocity(
    p: np.ndarray,
    pdot: np.ndarray,
    c: np.ndarray,
    eps: float,
    *,
    tol: float = 1e-13,
    max_iter: int = 60,
    lateral: np.ndarray | None = None,
) -> np.ndarray:
    """Body twist (N, 3) (v_x, v_y m/s; ω rad/s) at which the feet's friction forces balance.

    p, pdot: (N, F, 2) foot positions and velocities relative to the body, in the body frame.
    c: (N, F) friction coefficient × contact weight, all > 0. eps: regularising slip speed (m/s); np.inf
    gives the viscous limit. Minimises the convex Σ c_i √(|u_i|² + ε²), u_i = B_i v + ṗ_i, by Newton steps
    with a backtracking (Armijo) line search, batched over frames; its gradient is minus the net force
    and moment, so the minimiser is the balance. `lateral` (N, F) or (F,): per-foot ratio k of lateral
    (body y) to fore-aft friction; the potential is then Σ c_i √(|S_i u_i|² + ε²), S_i = diag(1, k_i).
    """
    p, pdot, c = (np.asarray(a, dtype=np.float64) for a in (p, pdot, c))
    B, pdot = _slip_maps(p, pdot, lateral)
    v = _viscous(B, pdot, c)
    if np.isinf(eps):
        return v
    e2 = eps * eps

    def objective(v_try: np.ndarray, rows) -> np.ndarray:
        u = np.einsum("nfai,ni->nfa", B[rows], v_try) + pdot[rows]
        return np.sum(c[rows] * np.sqrt(np.sum(u * u, axis=-1) + e2), axis=1)

    scale = np.column_stack([c.sum(1), c.sum(1), np.sum(c * np.linalg.norm(p, axis=-1), axis=1)])
    active = np.arange(len(v))
    for _ in range(max_iter):
        Ba, ca = B[active], c[active]
        u = np.einsum("nfai,ni->nfa", Ba, v[active]) + pdot[active]
        s = np.sqrt(np.sum(u * u, axis=-1) + e2)
        g = np.einsum("nf,nfai,nfa->ni", ca / s, Ba, u)
        done = np.all(np.abs(g) <= tol * scale[active], axis=1)
        active, u, s, g, Ba, ca = active[~done], u[~done], s[~done], g[~done], Ba[~done], ca[~done]
        if active.size == 0:
            break
        # Hessian of √(|u|²+ε²) in u: (I − u uᵀ/s²)/s, positive definite for ε > 0.
        M = (np.eye(2) - u[..., :, None] * u[..., None, :] / (s * s)[..., None, None]) / s[..., None, None]
        H = np.einsum("nf,nfai,nfab,nfbj->nij", ca, Ba, M, Ba)
        d = -np.linalg.solve(H, g[..., None])[..., 0]
        f0 = np.sum(ca * s, axis=1)
        slope = np.sum(g * d, axis=1)
        t = np.ones(active.size)
        pending = np.arange(active.size)
        for _ in range(40):
            f1 = objective(v[active[pending]] + t[pending, None] * d[pending], active[pending])
            # Near the optimum the decrease drops below rounding of f; the pure Newton step is then safe.
            ok = (f1 <= f0[pending] + 1e-4 * t[pending] * slope[pending]) | (-slope[pending] <= 1e-13 * f0[pending])
            pending = pending[~ok]
            if pending.size == 0:
                break
            t[pending] *= 0.5
        v[active] += t[:, None] * d
    return v


def integrate_se2(v_body: np.ndarray, dt: float, pose0=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(T, 3) world poses (x, y, θ) from body twists (T, 3) sampled every `dt` s.

    Each step applies the exact SE(2) exponential of the trapezoidal mean twist, so the pose is
    second-order accurate in dt.
    """
    v = np.asarray(v_body, dtype=np.float64)
    xi = 0.5 * (v[1:] + v[:-1]) * dt
    dth = xi[:, 2]
    small = np.abs(dth) < 1e-9
    safe = np.where(small, 1.0, dth)
    a = np.where(small, 1.0 - dth**2 / 6.0, np.sin(safe) / safe)  # sin θ/θ
    b = np.where(small, dth / 2.0, (1.0 - np.cos(safe)) / safe)  # (1 − cos θ)/θ
    step = np.column_stack([a * xi[:, 0] - b * xi[:, 1], b * xi[:, 0] + a * xi[:, 1]])
    theta = pose0[2] + np.concatenate([[0.0], np.cumsum(dth)])
    c, s = np.cos(theta[:-1]), np.sin(theta[:-1])
    world = np.column_stack([c * step[:, 0] - s * step[:, 1], s * step[:, 0] + c * step[:, 1]])
    xy = np.asarray(pose0[:2], dtype=np.float64) + np.vstack([[0.0, 0.0], np.cumsum(world, axis=0)])
    return np.column_stack([xy, theta])
