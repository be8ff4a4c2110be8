"""Ground truth for the two mechanisms of the paper: speed (a principally kinematic robot at other stride
frequencies) and a multi-valued map (the patchy-ground hexapod); replicate seeds for fresh trials."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sklearn.neighbors import KNeighborsClassifier, KNeighborsRegressor

from agbr_rerun import read_trial
from agbr_rerun.cli import main
from agbr_rerun.errors import MocapFormatError
from agbr_rerun.synth import GroundTruth, robot_from_truth, simulate_bigant, simulate_patchant
from agbr_rerun.synth.patchant import PatchLayout
from agbr_rerun.synth.physics import balance_residual, integrate_se2
from agbr_rerun.synth.recordings import bigant_name, recording_plan, simulate_command, truth_path, write_simulation
from agbr_rerun.synth.replicates import replicate_seeds, reserved_seeds, simulate_replicates

RMS = lambda a: np.sqrt(np.mean(np.square(a), axis=0))  # noqa: E731
SHIPPED = __import__("pathlib").Path(__file__).resolve().parents[1] / "recordings"
JITTER_FREE = dict(freq_jitter=0.0, sweep_jitter=0.0, phase_jitter=0.0, friction_jitter=0.0)


def _strides(truth) -> np.ndarray:
    """(S, 3) per-stride displacement (x, y, θ) in the stride-start body frame."""
    dt = truth.times[1] - truth.times[0]
    s = truth.stride_starts
    return np.array([integrate_se2(truth.v_body[a : b + 1], dt)[-1] for a, b in zip(s[:-1], s[1:])])


# --- speed: the same gait at other stride frequencies ----------------------------------------------


@pytest.fixture(scope="module")
def speed_runs():
    """BigANT-like s = 0.5 at 0.6×, 1× and 1.6× the stride frequency; seconds·f fixed, so the same strides."""
    return {b: simulate_bigant(steer=0.5, seconds=20.0 / b, seed=5001, stride_freq=b) for b in (0.6, 1.0, 1.6)}


def test_stride_length_is_independent_of_stride_frequency(speed_runs):
    """Principally kinematic: v_b(r, βṙ) = β v_b(r, ṙ), so a stride covers the same ground at any speed.

    Measured (seed 5001, 19 strides): mean stride length 0.2452 / 0.2453 / 0.2453 m at 0.6 / 1 / 1.6 Hz;
    stride by stride the displacements differ from 1 Hz by ≤ 1.3 mm and 1.6 mrad RMS; speed 0.146 /
    0.243 / 0.389 m/s.
    """
    d = {b: _strides(sim.truth) for b, sim in speed_runs.items()}
    assert len({len(x) for x in d.values()}) == 1 and len(d[1.0]) >= 18
    length = {b: np.linalg.norm(x[:, :2], axis=1).mean() for b, x in d.items()}
    assert 0.23 < length[1.0] < 0.26, length
    for b in (0.6, 1.6):
        assert abs(length[b] / length[1.0] - 1) < 0.005, length
        diff = RMS(d[b] - d[1.0])
        assert diff[0] < 3e-3 and diff[1] < 1e-3 and diff[2] < 5e-3, (b, diff)
        speed = speed_runs[b].truth.v_body[:, 0].mean() / speed_runs[1.0].truth.v_body[:, 0].mean()
        assert speed == pytest.approx(b, rel=0.02)


def test_map_scales_with_shape_velocity_at_every_frequency(speed_runs):
    """v_b(r, ṙ) = β v_b(r, ṙ/β) on the truth of the β-speed trials (regularised Coulomb: within 1 %)."""
    for b, sim in speed_runs.items():
        t = sim.truth
        scaled = b * sim.robot.body_velocity(t.shape, t.shape_vel / b, t.friction)
        tips = np.array([1.0, 1.0, sim.robot.body_length / 2])
        assert np.linalg.norm((scaled - t.v_body) * tips) / np.linalg.norm(t.v_body * tips) < 0.01, b
        assert RMS(scaled - t.v_body)[0] / RMS(t.v_body)[0] < 0.01


def test_stride_frequency_is_recorded_only_when_not_nominal(speed_runs):
    assert "stride_freq" not in speed_runs[1.0].trial.conditions  # the shipped set's conditions stay as they were
    assert speed_runs[0.6].trial.conditions["stride_freq"] == 0.6
    assert speed_runs[1.6].truth.meta["gait"]["stride_freq"] == 1.6
    assert bigant_name(0.5, 9) == "bigant/bigant_steer_050_seed_9.tsv"
    assert bigant_name(0.5, 9, 0.6) == "bigant/bigant_steer_050_freq_0p6_seed_9.tsv"
    assert simulate_command("bigant", 0.5, 9, 55.0, 0.6).endswith("--seconds 55 --stride-freq 0.6 --seed 9")
    assert "--stride-freq" not in simulate_command("bigant", 0.5, 9, 33.0)
    with pytest.raises(ValueError, match="stride_freq"):
        simulate_bigant(seconds=1.0, stride_freq=0.0)


# --- the patchy-ground hexapod: a multi-valued map ------------------------------------------------


@pytest.fixture(scope="module")
def patch_runs():
    """Two default trials (stride-to-stride jitter on) of the patchy-ground hexapod, s = 0.5."""
    return [simulate_patchant(steer=0.5, seconds=33.0, seed=s) for s in (1, 2)]


@pytest.fixture(scope="module")
def twin_runs():
    """Two jitter-free trials: the gait repeats exactly, so every frame has near-twins in (r, ṙ)."""
    return [simulate_patchant(steer=0.5, seconds=20.0, seed=s, **JITTER_FREE) for s in (21, 22)]


def _pure(truth) -> tuple[np.ndarray, np.ndarray]:
    """(frames on one patch only, their label: True = patch B)."""
    return (truth.patch < 0.01) | (truth.patch > 0.99), truth.patch > 0.5


def _features(truth) -> np.ndarray:
    """(r, ṙ) as nearest-neighbour features: crank angles on the circle, rates scaled to a similar size."""
    return np.hstack([np.cos(truth.shape), np.sin(truth.shape), truth.shape_vel / 3.0])


def test_patchant_on_uniform_ground_is_the_bigant():
    """Same seed, patch B made isotropic too: the very same trial as `simulate_bigant` (gait, noise, truth)."""
    a = simulate_bigant(steer=0.5, seconds=5.0, seed=4)
    b = simulate_patchant(steer=0.5, seconds=5.0, seed=4, lateral_b=1.0)
    np.testing.assert_array_equal(a.truth.v_body, b.truth.v_body)
    np.testing.assert_array_equal(a.trial.markers, b.trial.markers)
    assert b.trial.marker_names == a.trial.marker_names and b.truth.patch is not None


def test_patchant_truth_is_self_consistent(patch_runs):
    for sim in patch_runs:
        t = sim.truth
        assert t.lateral.shape == t.friction.shape and t.patch.shape == t.times.shape
        assert set(np.unique(np.round(t.lateral[(t.patch == 0) | (t.patch == 1)], 9))) <= {1.0, 2.0}
        np.testing.assert_allclose(
            sim.robot.body_velocity(t.shape, t.shape_vel, t.friction, t.lateral), t.v_body, atol=1e-10
        )
        p, pdot, c = sim.robot.balance_inputs(t.shape, t.shape_vel, t.friction)
        assert np.abs(balance_residual(t.v_body, p, pdot, c, sim.robot.eps, t.lateral)).max() <= 1e-9
        # every stance foot keeps its ground: a foot's ground only changes while it is (nearly) lifted
        changing = np.abs(np.diff(t.lateral, axis=0)) > 1e-6
        assert changing.any() and np.all(t.contact[1:][changing] < 0.01)
        # the robot stays on one patch for several strides at a time, and visits both
        pure, label = _pure(t)
        assert 0.65 < pure.mean() and 0.2 < label[pure].mean() < 0.8, (pure.mean(), label[pure].mean())
        runs = np.split(np.arange(len(pure)), np.flatnonzero(np.diff(pure)) + 1)
        inner = [r for r in runs if pure[r[0]] and r[0] > 0 and r[-1] < len(pure) - 1]
        assert inner and min(len(r) for r in inner) / 120.0 > 3.0, [len(r) for r in inner]  # > 3 strides at 1 Hz


def test_patch_map_is_multi_valued_at_the_same_shape_motion(patch_runs):
    """The true map at the very same (r, ṙ, μ): patch B turns about 6× less than patch A.

    Measured (seed 1): RMS |v_A − v_B| = 0.71 / 0.86 / 1.59 standard deviations of (v_x, v_y, ω); mean
    ω 0.135 vs 0.023 rad/s. The only other hidden input, the friction jitter, moves v_b by 0.12 / 0.21 /
    0.12 sd. Per stride the heading changes by 0.089–0.182 rad on A, 0.018–0.035 rad on B.
    """
    sim = patch_runs[0]
    t, robot = sim.truth, sim.robot
    v_a = robot.body_velocity(t.shape, t.shape_vel, t.friction, np.ones_like(t.friction))
    v_b = robot.body_velocity(t.shape, t.shape_vel, t.friction, np.full_like(t.friction, 2.0))
    sd = t.v_body.std(axis=0)
    gap = RMS(v_a - v_b) / sd
    assert gap[0] > 0.6 and gap[2] > 1.2, gap
    assert v_a[:, 2].mean() > 4 * v_b[:, 2].mean() > 0, (v_a[:, 2].mean(), v_b[:, 2].mean())
    jitter = RMS(robot.body_velocity(t.shape, t.shape_vel, None, t.lateral) - t.v_body) / sd
    assert np.all(jitter < 0.3) and np.all(gap > 3 * jitter), (gap, jitter)
    # per stride: turning on one patch and on the other do not overlap
    d = _strides(t)
    pure, label = _pure(t)
    s = t.stride_starts
    kind = np.array(
        [label[a] if pure[a:b].all() and (label[a:b] == label[a]).all() else -1 for a, b in zip(s[:-1], s[1:])],
        dtype=int,
    )
    on_a, on_b = d[kind == 0, 2], d[kind == 1, 2]
    assert len(on_a) >= 5 and len(on_b) >= 5 and on_b.max() < on_a.min(), (on_a, on_b)


def test_same_shape_motion_different_body_velocity_in_the_data(twin_runs):
    """From data only: frames of another trial with nearly the same (r, ṙ) predict v_b well only on the
    same patch. Nearest-neighbour regression of v_b on (r, ṙ), trial 21 → trial 22, pure frames.

    Measured: residual / sd (v_x, v_y, ω) 0.76 / 0.72 / 1.16 without the patch label, 0.12 / 0.13 / 0.14
    with it (one neighbour, per patch); the twin on the other patch is 2.2 sd away (median).
    """
    train, test = (r.truth for r in twin_runs)
    ptr, ltr = _pure(train)
    pte, lte = _pure(test)
    X, Y, Xt, Yt = _features(train)[ptr], train.v_body[ptr], _features(test)[pte], test.v_body[pte]
    ltr, lte = ltr[ptr], lte[pte]
    sd = Y.std(axis=0)
    blind = RMS(KNeighborsRegressor(1).fit(X, Y).predict(Xt) - Yt) / sd
    per = [KNeighborsRegressor(1).fit(X[ltr == k], Y[ltr == k]).predict(Xt) for k in (0, 1)]
    own, other = np.where(lte[:, None], per[1], per[0]), np.where(lte[:, None], per[0], per[1])
    labelled = RMS(own - Yt) / sd
    assert np.all(labelled < 0.25) and blind[0] > 0.5 and blind[2] > 0.9, (blind, labelled)
    assert np.all(blind > 4 * labelled), (blind, labelled)
    twin_gap = np.sqrt(np.sum(((own - other) / sd) ** 2, axis=1))
    assert np.median(twin_gap) > 1.5 and (twin_gap > 1.0).mean() > 0.5


def _branch_distance(maps: list[np.ndarray], v_prev: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """(2, N) squared sd-scaled distance of the previous output from each patch's map value."""
    return np.stack([np.sum(((f - v_prev) / sd) ** 2, axis=1) for f in maps])


def test_previous_output_identifies_the_patch(twin_runs, patch_runs):
    """The branch is told by the previous output v_{t−1}, not by (r, ṙ).

    Data (jitter-free twins, trial 21 → 22; per-patch nearest-neighbour maps f_A, f_B; the patch is
    the one whose map value is closer to v_{t−1}). Measured: with the previous input (f(r_{t−1}, ṙ_{t−1}))
    accuracy 0.963 on all frames; with the current input (GBR's evidence) 0.957 where the branches
    differ by > 0.5 sd (76 % of frames), 0.885 on all; from (r, ṙ) alone 0.499 (majority 0.521).
    One-step v_b from the branch so chosen: residual 0.19 / 0.23 / 0.27 sd (v_x, v_y, ω), against 0.12 /
    0.13 / 0.15 with the true label and 0.75 / 0.72 / 1.14 without any.
    Truth (default jitter, seed 2, the true map of each patch): previous input 1.000; current input
    0.967 where the branches differ by > 0.5 sd, 0.926 on all.
    """
    train, test = (r.truth for r in twin_runs)
    ptr, ltr = _pure(train)
    X, Y, L = _features(train)[ptr], train.v_body[ptr], ltr[ptr]
    sd = Y.std(axis=0)
    keep = ((test.patch[1:] < 0.01) | (test.patch[1:] > 0.99)) & (np.abs(test.patch[1:] - test.patch[:-1]) < 1e-9)
    lab, v_prev, y = (test.patch[1:] > 0.5)[keep], test.v_body[:-1][keep], test.v_body[1:][keep]
    fits = [KNeighborsRegressor(1).fit(X[L == k], Y[L == k]) for k in (0, 1)]
    prev_in = [f.predict(_features(test)[:-1][keep]) for f in fits]
    now_in = [f.predict(_features(test)[1:][keep]) for f in fits]
    by_prev_input = _branch_distance(prev_in, v_prev, sd).argmin(axis=0) == lab
    choice = _branch_distance(now_in, v_prev, sd).argmin(axis=0)
    by_input = choice == lab
    distinct = np.sqrt(np.sum(((now_in[0] - now_in[1]) / sd) ** 2, axis=1)) > 0.5
    assert by_prev_input.mean() >= 0.95, by_prev_input.mean()
    assert distinct.mean() > 0.6 and by_input[distinct].mean() >= 0.94 and by_input.mean() >= 0.85, (
        distinct.mean(),
        by_input[distinct].mean(),
        by_input.mean(),
    )
    blind = KNeighborsClassifier(5).fit(X, L).predict(_features(test)[1:][keep]) == lab
    chance = max(lab.mean(), 1 - lab.mean())
    assert blind.mean() < chance + 0.05 and by_input.mean() > blind.mean() + 0.3, (blind.mean(), chance)
    # what choosing the branch buys a one-step prediction
    chosen = RMS(np.where(choice[:, None] == 1, now_in[1], now_in[0]) - y) / sd
    labelled = RMS(np.where(lab[:, None], now_in[1], now_in[0]) - y) / sd
    unlabelled = RMS(KNeighborsRegressor(1).fit(X, Y).predict(_features(test)[1:][keep]) - y) / sd
    assert np.all(chosen < 2 * labelled) and np.all(chosen < 0.4 * unlabelled), (chosen, labelled, unlabelled)

    sim = patch_runs[1]
    t, robot = sim.truth, sim.robot
    branch = [robot.body_velocity(t.shape, t.shape_vel, t.friction, np.full_like(t.friction, k)) for k in (1.0, 2.0)]
    sd = t.v_body.std(axis=0)
    keep = ((t.patch[1:] < 0.01) | (t.patch[1:] > 0.99)) & (np.abs(t.patch[1:] - t.patch[:-1]) < 1e-9)
    lab, v_prev = (t.patch[1:] > 0.5)[keep], t.v_body[:-1][keep]
    by_prev_input = _branch_distance([f[:-1][keep] for f in branch], v_prev, sd).argmin(axis=0) == lab
    by_input = _branch_distance([f[1:][keep] for f in branch], v_prev, sd).argmin(axis=0) == lab
    distinct = np.sqrt(np.sum(((branch[0] - branch[1])[1:][keep] / sd) ** 2, axis=1)) > 0.5
    assert by_prev_input.mean() >= 0.99 and by_input[distinct].mean() >= 0.95, (
        by_prev_input.mean(),
        by_input[distinct].mean(),
        by_input.mean(),
    )


def test_patch_layout_alternates_with_smooth_edges():
    layout = PatchLayout(edges=np.array([1.0, 3.0, 4.5]), first=0, edge_width=0.1)
    s = np.array([-5.0, 0.9, 0.95, 1.0, 1.05, 2.0, 3.0, 4.0, 4.6, 9.0])
    np.testing.assert_allclose(layout.b_share(s), [0, 0, 0, 0.5, 1, 1, 0.5, 0, 1, 1], atol=1e-12)
    x = np.linspace(0.5, 5.0, 9001)
    b = layout.b_share(x)
    assert np.all((b >= 0) & (b <= 1)) and np.abs(np.diff(b)).max() < 0.01  # continuous
    layout = PatchLayout.random(20.0, (1.5, 3.0), 0.05, np.random.default_rng(0))
    sizes = np.diff(layout.edges)
    assert np.all((sizes >= 1.5) & (sizes <= 3.0)) and 0 < layout.edges[0] <= 3.0 and layout.edges[-1] > 20.0
    with pytest.raises(ValueError, match="patch_lengths"):
        simulate_patchant(seconds=1.0, patch_lengths=(2.0, 1.0))


def test_patchant_files_read_back_and_old_truth_files_still_load(tmp_path):
    sim = simulate_patchant(steer=0.5, seconds=4.0, seed=6)
    files = write_simulation(sim, tmp_path / "patchant" / "p.tsv")
    back = read_trial(files[0])
    assert back.marker_names == sim.trial.marker_names and "body" in back.bodies
    truth = GroundTruth.load(truth_path(files[0]))
    assert truth == GroundTruth.load(truth_path(files[0])) and truth.meta["robot"] == "patchant"
    np.testing.assert_allclose(truth.patch, sim.truth.patch, atol=1e-6)
    np.testing.assert_allclose(truth.lateral, sim.truth.lateral, atol=1e-6)
    robot = robot_from_truth(truth)
    assert robot.name == "patchant"
    v = robot.body_velocity(truth.shape, truth.shape_vel, truth.friction, truth.lateral)
    assert RMS(v - truth.v_body).max() < 1e-4 * RMS(truth.v_body).max()
    # a robot on isotropic ground writes no lateral/patch members; such files load with None
    plain = write_simulation(simulate_bigant(seconds=2.0, seed=6), tmp_path / "bigant" / "b.tsv")[-1]
    with np.load(plain) as z:
        assert "lateral" not in z.files and "patch" not in z.files
    old = GroundTruth.load(plain)
    assert old.lateral is None and old.patch is None
    shipped = sorted(SHIPPED.glob("bigant/*.truth.npz"))
    if shipped:  # the committed recordings, written before these fields existed
        t = GroundTruth.load(shipped[0])
        assert t.lateral is None and t.patch is None and t.n_strides >= 30


def test_cli_simulates_patchant_and_other_frequencies(tmp_path):
    assert main(["simulate", "patchant", "--out", str(tmp_path), "--seconds", "3", "--seed", "2"]) == 0
    assert (
        main(["simulate", "bigant", "--out", str(tmp_path), "--seconds", "3", "--stride-freq", "1.6", "--seed", "2"])
        == 0
    )
    names = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file())
    assert names == [
        "bigant/bigant_steer_050_freq_1p6_seed_2.truth.npz",
        "bigant/bigant_steer_050_freq_1p6_seed_2.tsv",
        "bigant/bigant_steer_050_freq_1p6_seed_2_6D.tsv",
        "patchant/patchant_steer_050_seed_2.truth.npz",
        "patchant/patchant_steer_050_seed_2.tsv",
        "patchant/patchant_steer_050_seed_2_6D.tsv",
    ]
    fast = GroundTruth.load(tmp_path / "bigant/bigant_steer_050_freq_1p6_seed_2.truth.npz")
    assert fast.meta["gait"]["stride_freq"] == 1.6 and fast.n_strides >= 3
    assert main(["simulate", "bigant", "--out", str(tmp_path), "--seconds", "3", "--stride-freq", "-1"]) == 2


# --- replicate seeds ---------------------------------------------------------------------------------


def test_replicate_seeds_are_deterministic_distinct_and_never_shipped():
    a = replicate_seeds(2024, "bigant", 0.25, 30)
    assert a == replicate_seeds(2024, "bigant", 0.25, 30) and len(set(a)) == 30
    assert replicate_seeds(2024, "bigant", 0.25, 10) == a[:10]  # trial j's seed does not depend on N
    others = [
        replicate_seeds(2024, "bigant", 0.75, 30),
        replicate_seeds(2024, "bigant", 0.25, 30, freq_factor=1.6),
        replicate_seeds(2025, "bigant", 0.25, 30),
        replicate_seeds(2024, "patchant", 0.25, 30),
    ]
    assert all(not set(a) & set(o) for o in others)
    shipped = {e["seed"] for e in recording_plan()}
    assert shipped <= reserved_seeds() and not set(a) & shipped
    assert all(0 <= s < 2**53 for s in a)
    # a reserved candidate is skipped and the next one taken
    assert replicate_seeds(2024, "bigant", 0.25, 3, reserved={a[0]}) == a[1:4]
    if (SHIPPED / "manifest.json").is_file():
        manifest = json.loads((SHIPPED / "manifest.json").read_text())
        assert {e["seed"] for e in manifest} <= reserved_seeds([SHIPPED])
    with pytest.raises(ValueError, match="unknown robot"):
        replicate_seeds(1, "hexapod", 0.5, 3)


def test_reserved_seeds_reads_extra_manifests(tmp_path):
    (tmp_path / "manifest.json").write_text(json.dumps([{"seed": 77, "conditions": {"seed": 77}}]))
    assert 77 in reserved_seeds([tmp_path])
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(MocapFormatError, match="bad.json"):
        reserved_seeds([tmp_path / "bad.json"])
    (tmp_path / "noseed.json").write_text(json.dumps([{"file": "x"}]))
    with pytest.raises(MocapFormatError, match="entry 0"):
        reserved_seeds([tmp_path / "noseed.json"])


def test_simulate_replicates_in_memory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sims = simulate_replicates(7, "bigant", 0.5, 2, freq_factor=1.6, seconds=3.0)
    seeds = replicate_seeds(7, "bigant", 0.5, 2, freq_factor=1.6)
    assert [s.trial.conditions["seed"] for s in sims] == seeds
    assert [s.trial.conditions["replicate"] for s in sims] == [0, 1]
    assert sims[0].trial.conditions["stride_freq"] == 1.6 and sims[0].truth.meta["replicate"]["protocol_seed"] == 7
    assert sims[0].truth.n_strides >= 3 and not any(tmp_path.iterdir())  # nothing written
    fast = simulate_replicates(7, "patchant", 0.5, 1, freq_factor=4.0, seconds=None, patch_lengths=(1.0, 1.2))[0]
    assert fast.truth.times[-1] == pytest.approx(33.0 / 4.0 - 1 / 120) and 30 <= fast.truth.n_strides <= 35
    assert fast.truth.meta["ground"]["patch_lengths"] == [1.0, 1.2]
    m = simulate_replicates(7, "multipod", 1.1, 1, seconds=2.0)[0]
    assert m.trial.conditions["phase_offset_pi"] == pytest.approx(1.1)
