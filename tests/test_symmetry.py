"""A-GBR's symmetry mode (augmenting set (βv_b, r, βṙ), one fit) and the protocol's fixed rows: variants
reported as rows of their own that selection never picks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agbr_rerun.errors import MocapFormatError, ModelError
from agbr_rerun.experiments import PROTOCOL, PROTOCOL_FILE, load_protocol
from agbr_rerun.experiments.runner import _check_models, model_config
from agbr_rerun.models import AGBR, GBR
from agbr_rerun.models.store import load_objects, save_objects
from agbr_rerun.selection import candidates


def _kinematic(n: int = 1500, seed: int = 3, spread: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """X = (r, ṙ) (n, 4), y = v_b (n, 2) with v_b = A(r) ṙ: exactly principally kinematic; ṙ has a
    relative `spread` around 1 (small: the ṙ-dependence is hardly identifiable, as on a treadmill)."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(-1, 1, size=(n, 2))
    rdot = rng.normal(1.0, spread, size=(n, 2))
    y = np.c_[(1 + 0.5 * np.sin(r[:, 0])) * rdot[:, 0], 0.3 * r[:, 1] * rdot[:, 1] + 0.2 * rdot[:, 0]]
    return np.c_[r, rdot], y


def _symmetry(**kw) -> AGBR:
    return AGBR(n_components=4, slope="conditional", branching=False, extrapolate="symmetry", **kw)


def test_symmetry_copies_scale_velocities_and_outputs_by_one_beta_per_row():
    X, y = _kinematic()
    m = _symmetry(alpha=0.5, beta_range=(0.7, 1.4), random_state=5)
    Xa, ya = m.symmetry_copies(X, y)
    assert len(Xa) == len(ya) == 750  # ⌈αN⌉
    row_of = {tuple(r): i for i, r in enumerate(X[:, :2])}
    src = np.array([row_of[tuple(r)] for r in Xa[:, :2]])  # r is copied unchanged from a training row
    beta = Xa[:, 2] / X[src, 2]
    np.testing.assert_allclose(Xa[:, 2:], X[src, 2:] * beta[:, None], rtol=1e-12)
    np.testing.assert_allclose(ya, y[src] * beta[:, None], rtol=1e-12)
    assert 0.7 <= beta.min() and beta.max() <= 1.4 and beta.max() / beta.min() > 1.8
    Xb, yb = m.symmetry_copies(X, y)  # random_state fixes the set
    np.testing.assert_array_equal(Xa, Xb)


def test_symmetry_mode_is_one_gbr_fit_on_the_training_and_copied_rows():
    X, y = _kinematic()
    m = _symmetry().fit(X, y)
    Xa, ya = m.symmetry_copies(X, y)
    g = GBR(n_components=4, slope="conditional", branching=False).fit(np.vstack([X, Xa]), np.vstack([y, ya]))
    np.testing.assert_array_equal(m.predict(X[:300]), g.predict(X[:300]))
    assert m.n_augmented_ == len(X)


def test_symmetry_extrapolates_a_kinematic_map_to_faster_shape_motion():
    # ṙ nearly constant in training: a plain GBR cannot tell v_b ∝ ṙ from v_b = const; the copies can
    X, y = _kinematic(spread=0.01)
    Xt, yt = _kinematic(400, seed=9, spread=0.01)
    Xt[:, 2:] *= 1.5  # 1.5× the training shape velocity: v_b scales exactly by 1.5
    yt *= 1.5
    gbr = GBR(n_components=4, slope="conditional", branching=False).fit(X, y)
    plain = np.sqrt(np.mean((gbr.predict(Xt) - yt) ** 2))
    sym = np.sqrt(np.mean((_symmetry().fit(X, y).predict(Xt) - yt) ** 2))
    assert sym < 0.5 * plain, (sym, plain)


def test_symmetry_model_saves_and_loads_with_its_predictive_covariance(tmp_path):
    X, y = _kinematic()
    m = _symmetry(beta_range=[0.8, 1.3]).fit(X, y)
    save_objects(tmp_path / "m.npz", {"m": m})
    back = load_objects(tmp_path / "m.npz")["m"]
    assert back.get_params() == m.get_params() and back.n_augmented_ == m.n_augmented_
    for a, b in zip(m.predict(X[:200], return_cov=True), back.predict(X[:200], return_cov=True)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("bad", [(1.6, 0.6), (0.0, 1.0), (0.5, 1.0, 2.0), "wide"])
def test_a_bad_beta_range_is_a_model_error(bad):
    X, y = _kinematic(200)
    with pytest.raises(ModelError, match="beta_range must be"):
        _symmetry(beta_range=bad).fit(X, y)


def test_the_symmetry_row_is_fixed_never_a_selection_candidate():
    assert "symmetry" in {v.label for v in PROTOCOL.variants["agbr"]}
    assert "symmetry" in PROTOCOL.fixed["agbr"]
    assert "symmetry" not in {v.label for v in PROTOCOL.candidates("agbr")}
    assert "symmetry" not in {v.label for v in candidates("agbr")}
    _check_models(["agbr:symmetry"], PROTOCOL.variants)  # a row the evaluation accepts
    v = PROTOCOL.variant("agbr", "symmetry")
    assert model_config("agbr", v.pipeline, v.params) == (
        "classic GMR, slope conditional, K=10, scale eiv, aug symmetry β 0.6–1.6 α=1.0, d=8"
    )


@pytest.mark.parametrize(
    "change, msg",
    [
        (lambda d: d["variants"]["agbr"][0].update(candidate="no"), "candidate must be true or false"),
        (
            lambda d: d["variants"]["phase"][0].update(candidate=False),
            "every variant has candidate false",
        ),
        (
            lambda d: d["experiments"]["bigant"]["chosen"].update(agbr="symmetry"),
            "agbr:symmetry is a fixed row",
        ),
    ],
)
def test_fixed_rows_are_checked_in_the_data_file(tmp_path, change, msg):
    data = json.loads(PROTOCOL_FILE.read_text(encoding="utf-8"))
    change(data)
    path = tmp_path / "v.json"
    path.write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(MocapFormatError, match=msg):
        load_protocol(path)
