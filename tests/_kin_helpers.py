"""Hand-built trials with known kinematics for the kinematics / phase / pipeline tests."""

import numpy as np

from agbr_rerun.trial import Trial

BODY = np.array([[0.2, 0.06, 0.05], [0.2, -0.06, 0.05], [-0.2, 0.06, 0.05], [-0.2, -0.06, 0.08]])
LEG_BASE = np.array([[0.15, 0.15, 0.0], [0.0, -0.15, 0.0], [-0.15, 0.15, 0.0]])


def rigid_walker(seconds=12.0, rate=120.0, freq=1.3, noise=0.0003, seed=0, six_d=False, chirp=0.0):
    """A body on a known SE(2) path with three periodically moving 'leg' markers.

    Returns (trial, truth) with truth = dict(v_body (T,3), phase (T,), pose (T,3)).
    The leg phase ψ(t) = 2π f t (1 + chirp·t) plus a slow wobble, so phase is not trivially linear.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate)) / rate
    x, xd = 0.3 * t + 0.03 * np.sin(2 * np.pi * 0.4 * t), 0.3 + 0.03 * 2 * np.pi * 0.4 * np.cos(2 * np.pi * 0.4 * t)
    y, yd = 0.2 * np.sin(0.5 * t), 0.1 * np.cos(0.5 * t)
    th, thd = 0.6 * np.sin(0.7 * t) + 0.15 * t, 0.42 * np.cos(0.7 * t) + 0.15
    c, s = np.cos(th), np.sin(th)
    v_body = np.column_stack([c * xd + s * yd, -s * xd + c * yd, thd])
    psi = 2 * np.pi * freq * t * (1 + chirp * t) + 0.3 * np.sin(2 * np.pi * 0.1 * t)
    offs = np.array([0.0, np.pi, 0.0]) + np.array([0, 0, 0.2])
    a = psi[:, None] + offs[None]
    legs = LEG_BASE[None] + np.stack([0.06 * np.cos(a), 0.01 * np.sin(2 * a), 0.03 * np.clip(np.sin(a), 0, None)], -1)
    local = np.concatenate([np.broadcast_to(BODY, (len(t),) + BODY.shape), legs], axis=1)
    R = np.zeros((len(t), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1
    pos = np.column_stack([x, y, np.full_like(x, 0.1)])
    world = np.einsum("tij,tmj->tmi", R, local) + pos[:, None]
    world += rng.normal(scale=noise, size=world.shape)
    names = [f"body {i}" for i in range(len(BODY))] + [f"leg {i}" for i in range(len(LEG_BASE))]
    bodies = {}
    if six_d:
        g = np.tile(np.eye(4), (len(t), 1, 1))
        g[:, :3, :3], g[:, :3, 3] = R, pos
        bodies["robot"] = g
    trial = Trial(t, world, names, rate, bodies=bodies, conditions={"robot": "test"})
    return trial, {"v_body": v_body, "phase": np.mod(psi, 2 * np.pi), "pose": np.column_stack([x, y, th])}
