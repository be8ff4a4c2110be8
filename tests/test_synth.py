"""Synthetic robots: physics properties, ground truth consistency, real-format files read back."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest
from scipy.optimize import minimize

from agbr_rerun import read_trial
from agbr_rerun.cli import main
from agbr_rerun.errors import AgbrError, MocapFormatError
from agbr_rerun.synth import GroundTruth, robot_from_truth, simulate_bigant, simulate_multipod
from agbr_rerun.synth.bigant import buehler_clock
from agbr_rerun.synth.physics import balance_residual, friction_forces, integrate_se2, solve_body_velocity
from agbr_rerun.synth.recordings import build_recordings, truth_path, write_simulation

RMS = lambda a: np.sqrt(np.mean(np.square(a), axis=0))  # noqa: E731


@pytest.fixture(scope="module")
def bigant_runs():
    return {s: simulate_bigant(steer=s, seconds=16.0, seed=11) for s in (0.0, 0.25, 0.5, 0.75)}


@pytest.fixture(scope="module")
def multipod_runs():
    return {r: simulate_multipod(phase_offset=r * math.pi, seconds=16.0, seed=7) for r in (0.85, 1.0, 1.15, 1.3)}


def _stride_displacements(truth):
    dt = truth.times[1] - truth.times[0]
    s = truth.stride_starts
    return np.array([integrate_se2(truth.v_body[a : b + 1], dt)[-1] for a, b in zip(s[:-1], s[1:])])


# --- physics --------------------------------------------------------------------------------------


def test_balance_residual_tiny_on_every_frame(bigant_runs, multipod_runs):
    for sim in [*bigant_runs.values(), *multipod_runs.values()]:
        t = sim.truth
        p, pdot, c = sim.robot.balance_inputs(t.shape, t.shape_vel, t.friction)
        res = balance_residual(t.v_body, p, pdot, c, sim.robot.eps)
        assert np.all(np.isfinite(res))
        assert np.abs(res).max() <= 1e-9


def test_newton_matches_a_generic_minimiser():
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.3, 0.3, (5, 6, 2))
    pdot = rng.normal(0, 0.2, (5, 6, 2))
    c = rng.uniform(0.01, 1.0, (5, 6))
    eps = 0.01
    v = solve_body_velocity(p, pdot, c, eps)
    for n in range(5):

        def f(x, n=n):
            u = np.stack([x[0] - x[2] * p[n, :, 1], x[1] + x[2] * p[n, :, 0]], -1) + pdot[n]
            return np.sum(c[n] * np.sqrt(np.sum(u * u, -1) + eps**2))

        ref = minimize(
            f,
            np.zeros(3),
            method="Nelder-Mead",
            options={"xatol": 1e-11, "fatol": 1e-14, "maxiter": 20000, "maxfev": 40000},
        )
        assert f(v[n]) <= ref.fun + 1e-12
        np.testing.assert_allclose(v[n], ref.x, atol=1e-5)
    # the gradient of the objective is minus the net force and moment: both vanish
    F = friction_forces(v, p, pdot, c, eps)
    assert np.abs(F.sum(1)).max() < 1e-12


def test_doubling_shape_velocity_doubles_body_velocity(bigant_runs, multipod_runs):
    """Principally kinematic: v_b(r, 2ṙ) = 2 v_b(r, ṙ), within 2 % for regularised Coulomb friction."""
    for s, sim in bigant_runs.items():
        t = sim.truth
        v2 = sim.robot.body_velocity(t.shape, 2 * t.shape_vel, t.friction)
        d, ref = v2 - 2 * t.v_body, 2 * t.v_body
        tips = np.array([1.0, 1.0, sim.robot.body_length / 2])  # ω as the speed it gives the body's ends
        assert np.linalg.norm(d * tips) / np.linalg.norm(ref * tips) < 0.02, s
        assert RMS(d[:, 0]) / RMS(ref[:, 0]) < 0.02, s
        if s > 0:  # at s = 0 ω is only the small tripod yaw sway
            assert RMS(d[:, 2]) / RMS(ref[:, 2]) < 0.02, s
    for sim in multipod_runs.values():
        t = sim.truth
        d = sim.robot.body_velocity(t.shape, 2 * t.shape_vel, t.friction) - 2 * t.v_body
        assert np.all(RMS(d) / RMS(2 * t.v_body) < 0.02)


def test_viscous_limit_is_exactly_linear(bigant_runs):
    sim = bigant_runs[0.5]
    t = sim.truth
    robot = type(sim.robot)(**{**sim.robot.get_params(), "eps": np.inf})
    v1 = robot.body_velocity(t.shape, t.shape_vel, t.friction)
    v2 = robot.body_velocity(t.shape, 2 * t.shape_vel, t.friction)
    v3 = robot.body_velocity(t.shape, -0.5 * t.shape_vel, t.friction)
    assert np.abs(v2 - 2 * v1).max() <= 1e-12 * np.abs(v1).max()
    assert np.abs(v3 + 0.5 * v1).max() <= 1e-12 * np.abs(v1).max()
    assert np.abs(robot.body_velocity(t.shape[:50], 0 * t.shape_vel[:50])).max() == 0.0


def test_body_still_when_shape_is_still(bigant_runs):
    t = bigant_runs[0.5].truth
    assert np.abs(bigant_runs[0.5].robot.body_velocity(t.shape[:200], np.zeros_like(t.shape[:200]))).max() < 1e-12


# --- robots -------------------------------------------------------------------------------------


def test_bigant_turning_rate_increases_with_steering(bigant_runs):
    rates = []
    for s in (0.0, 0.25, 0.5, 0.75):
        t = bigant_runs[s].truth
        a, b = t.stride_starts[0], t.stride_starts[-1]
        rates.append((t.pose[b, 2] - t.pose[a, 2]) / (t.times[b] - t.times[a]))
    assert np.all(np.diff(rates) > 0), rates
    # s = 0: no net turning beyond the stride-to-stride random walk of the jittered gait ...
    dtheta = _stride_displacements(bigant_runs[0.0].truth)[:, 2]
    assert abs(dtheta.mean()) < 3 * dtheta.std(ddof=1) / np.sqrt(len(dtheta)), dtheta
    # ... and none at all for the perfectly symmetric (jitter-free) gait
    still = simulate_bigant(
        steer=0.0, seconds=6.0, seed=1, sweep_jitter=0, phase_jitter=0, freq_jitter=0, friction_jitter=0
    ).truth
    assert abs(_stride_displacements(still)[:, 2]).max() < 1e-3 * rates[1]
    fwd = [bigant_runs[s].truth.v_body[:, 0].mean() for s in (0.0, 0.25, 0.5, 0.75)]
    assert all(0.15 < v < 0.35 for v in fwd), fwd  # walks forward at about 0.2 m/s


def test_multipod_forward_displacement_increases_with_phase_offset(multipod_runs):
    """Quantity checked: mean forward displacement per stride (in the stride-start frame), by Δφ.

    It rises from walking backwards (Δφ < π) to forwards (Δφ > π): strictly over 0.85π, 1.0π, 1.15π,
    1.3π without jitter (it levels off between 1.3π and 1.4π). With the default jitter and 16 s trials
    each step of 0.15π is more than 2 standard errors, 0.85π → 1.3π more than 5.
    """
    clean = dict(freq_jitter=0, amplitude_jitter=0, phase_jitter=0, friction_jitter=0, seconds=4.2, seed=0)
    fwd = [
        _stride_displacements(simulate_multipod(phase_offset=r * math.pi, **clean).truth)[:, 0].mean()
        for r in (0.85, 1.0, 1.15, 1.3)
    ]
    assert np.all(np.diff(fwd) > 0.02) and fwd[0] < 0 < fwd[2], fwd
    means, ses = [], []
    for r in (0.85, 1.0, 1.15, 1.3):
        d = _stride_displacements(multipod_runs[r].truth)[:, 0]
        means.append(d.mean())
        ses.append(d.std(ddof=1) / np.sqrt(len(d)))
    assert np.all(np.diff(means) > 2 * np.hypot(ses[1:], ses[:-1])), (means, ses)
    assert means[-1] - means[0] > 5 * np.hypot(ses[-1], ses[0]), (means, ses)


def test_variability_is_mostly_observable(bigant_runs, multipod_runs):
    """Hidden friction jitter explains only a small part of stride-to-stride displacement variance."""
    for sim in (bigant_runs[0.5], multipod_runs[1.15]):
        t = sim.truth
        dt = t.times[1] - t.times[0]
        nominal = sim.robot.body_velocity(t.shape, t.shape_vel, None)
        s = t.stride_starts
        d_true = _stride_displacements(t)
        d_nom = np.array([integrate_se2(nominal[a : b + 1], dt)[-1] for a, b in zip(s[:-1], s[1:])])
        hidden = np.var(d_true - d_nom, axis=0) / np.var(d_true, axis=0)
        assert np.all(hidden < 0.25), hidden
        assert np.all(np.std(d_true, axis=0) > 0)  # strides do differ


def test_truth_is_self_consistent(bigant_runs):
    sim = bigant_runs[0.25]
    t = sim.truth
    dt = t.times[1] - t.times[0]
    # body-frame velocity from central differences of the pose agrees with v_body
    dp = (t.pose[2:] - t.pose[:-2]) / (2 * dt)
    th = t.pose[1:-1, 2]
    vb = np.column_stack(
        [np.cos(th) * dp[:, 0] + np.sin(th) * dp[:, 1], -np.sin(th) * dp[:, 0] + np.cos(th) * dp[:, 1], dp[:, 2]]
    )
    assert RMS(vb - t.v_body[1:-1]).max() < 0.02 * RMS(t.v_body).max()
    # shape_vel is the derivative of shape
    q = np.unwrap(t.shape, axis=0)
    dq = (q[2:] - q[:-2]) / (2 * dt)
    assert RMS(dq - t.shape_vel[1:-1]).max() < 0.01 * RMS(t.shape_vel).max()
    # strides: the phase wraps exactly at the stride starts; 16 s at about 1 Hz
    wraps = np.flatnonzero(np.diff(t.phase) < -np.pi) + 1
    np.testing.assert_array_equal(wraps, t.stride_starts)
    assert 13 <= t.n_strides <= 17 and np.all((t.phase >= 0) & (t.phase < 2 * np.pi))
    # the true map reproduces the simulated v_body
    np.testing.assert_allclose(sim.robot.body_velocity(t.shape, t.shape_vel, t.friction), t.v_body, atol=1e-10)


def test_buehler_clock_sweeps_stance_in_half_a_cycle():
    a = np.array([0.3, 0.6, 0.9])
    q, dq, dqa = buehler_clock(np.full(3, np.pi / 2), a)
    np.testing.assert_allclose(q, a, atol=1e-12)
    psi = np.linspace(-7, 7, 2001)
    q, dq, dqa = buehler_clock(psi, np.full_like(psi, 0.5))
    assert np.all(np.diff(q) > 0)  # the crank never reverses
    np.testing.assert_allclose(np.gradient(q, psi)[1:-1], dq[1:-1], rtol=1e-3, atol=1e-4)
    h = 1e-6
    up, down = buehler_clock(psi, np.full_like(psi, 0.5 + h))[0], buehler_clock(psi, np.full_like(psi, 0.5 - h))[0]
    fd = (up - down) / (2 * h)
    np.testing.assert_allclose(fd, dqa, atol=1e-6)


# --- mocap and files ------------------------------------------------------------------------------


def test_markers_follow_the_truth_within_noise(bigant_runs):
    sim = bigant_runs[0.5]
    trial, t = sim.trial, sim.truth
    names, local = sim.robot.marker_layout(t.shape)
    from agbr_rerun.synth.mocap import to_world

    clean = to_world(t.pose, local, sim.robot.body_height)
    err = trial.markers - clean
    ok = np.isfinite(err)
    assert 0.25e-3 < np.std(err[ok]) < 0.35e-3  # 0.3 mm marker noise
    gaps = np.isnan(trial.markers).any(-1)
    assert gaps.any() and not gaps[:, [n.startswith("body") for n in trial.marker_names]].any()
    # the 6D body: fitted to noisy markers, close to the true pose
    pose = trial.bodies["body"]
    assert np.abs(pose[:, 0, 3] - t.pose[:, 0]).max() < 2e-3
    heading = np.arctan2(pose[:, 1, 0], pose[:, 0, 0])
    assert np.abs(np.angle(np.exp(1j * (heading - t.pose[:, 2])))).max() < 0.01


def test_files_read_back_through_read_trial(tmp_path):
    for sim, name in [
        (simulate_bigant(steer=0.5, seconds=4.0, seed=5), "b/trial.tsv"),
        (
            simulate_multipod(phase_offset=1.1 * math.pi, seconds=4.0, seed=5, gaps_per_minute=30.0),
            "m/Multipod_3_Segments_Phase_Difference_110_PI_Trial_5.csv.gz",
        ),
    ]:
        files = write_simulation(sim, tmp_path / name)
        back = read_trial(files[0])
        assert back.marker_names == sim.trial.marker_names and back.rate == 120.0
        gaps = np.isnan(sim.trial.markers)
        assert gaps.any()
        np.testing.assert_array_equal(np.isnan(back.markers), gaps)
        assert np.nanmax(np.abs(back.markers - sim.trial.markers)) <= 0.5e-6 + 1e-12  # 3 decimals in mm
        if sim.trial.bodies:
            np.testing.assert_allclose(back.bodies["body"], sim.trial.bodies["body"], atol=1e-6)
        else:
            assert back.conditions["phase_offset"] == pytest.approx(1.1 * math.pi)
        truth = GroundTruth.load(truth_path(files[0]))
        np.testing.assert_array_equal(truth.v_body, sim.truth.v_body)
        np.testing.assert_array_equal(truth.stride_starts, sim.truth.stride_starts)
        np.testing.assert_allclose(truth.shape, sim.truth.shape, atol=1e-6)
        robot = robot_from_truth(truth)
        v = robot.body_velocity(truth.shape, truth.shape_vel, truth.friction)
        assert RMS(v - truth.v_body).max() < 1e-4 * RMS(truth.v_body).max()


def test_regeneration_is_byte_identical(tmp_path):
    plan = [
        {
            "robot": "bigant",
            "condition": 0.5,
            "seed": 3,
            "seconds": 3.0,
            "file": "bigant/a.tsv",
            "split": "train",
            "experiment": "bigant",
            "test_set": None,
        },
        {
            "robot": "multipod",
            "condition": 1.2,
            "seed": 4,
            "seconds": 3.0,
            "file": "multipod/Phase_Difference_120_PI/b.csv.gz",
            "split": "test",
            "experiment": "multipod",
            "test_set": "higher",
        },
    ]
    import agbr_rerun.synth.recordings as rec

    old = dict(rec.MIN_STRIDES)
    rec.MIN_STRIDES.update(bigant=1, multipod=1)
    try:
        digests = []
        for run in ("one", "two"):
            build_recordings(tmp_path / run, plan)
            files = sorted(p for p in (tmp_path / run).rglob("*") if p.is_file())
            digests.append(
                {str(p.relative_to(tmp_path / run)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}
            )
    finally:
        rec.MIN_STRIDES.clear()
        rec.MIN_STRIDES.update(old)
    assert digests[0] == digests[1] and len(digests[0]) == 6  # 3D, 6D, 2 truths, csv.gz, manifest
    manifest = json.loads((tmp_path / "one" / "manifest.json").read_text())
    assert [m["split"] for m in manifest] == ["train", "test"]
    assert manifest[0]["bodies_file"] == "bigant/a_6D.tsv" and manifest[1]["truth"].endswith("b.truth.npz")


def test_bad_truth_file_is_a_typed_error(tmp_path):
    bad = tmp_path / "x.truth.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(MocapFormatError, match="x.truth.npz.*not an .npz archive") as err:
        GroundTruth.load(bad)
    assert "pickle" not in str(err.value)  # numpy's hint to unpickle must not reach the user
    np.savez(tmp_path / "y.truth.npz", times=np.arange(3.0))
    with pytest.raises(MocapFormatError, match="lacks"):
        GroundTruth.load(tmp_path / "y.truth.npz")


def test_cli_simulate_writes_readable_files(tmp_path, capsys):
    assert (
        main(["simulate", "bigant", "--out", str(tmp_path), "--steer", "0.25", "0.75", "--seconds", "3", "--seed", "9"])
        == 0
    )
    files = sorted((tmp_path / "bigant").glob("*.tsv"))
    assert [f.name for f in files] == [
        "bigant_steer_025_seed_9.tsv",
        "bigant_steer_025_seed_9_6D.tsv",
        "bigant_steer_075_seed_9.tsv",
        "bigant_steer_075_seed_9_6D.tsv",
    ]
    assert read_trial(files[0]).n_frames == 360
    assert (
        main(
            [
                "simulate",
                "multipod",
                "--out",
                str(tmp_path),
                "--phase-offset",
                "0.97",
                "--seconds",
                "2",
                "--trials",
                "2",
            ]
        )
        == 0
    )
    gz = sorted((tmp_path / "multipod").rglob("*.csv.gz"))
    assert len(gz) == 2 and "Phase_Difference_097_PI" in str(gz[0])
    assert read_trial(gz[1]).conditions["phase_offset"] == pytest.approx(0.97 * math.pi)
    assert issubclass(MocapFormatError, AgbrError)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="steer"):
        simulate_bigant(steer=1.5, seconds=1.0)
    with pytest.raises(ValueError, match="phase_offset"):
        simulate_multipod(phase_offset=7.0, seconds=1.0)
    robot = simulate_bigant(seconds=0.5).robot
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        robot.body_velocity(np.zeros((3, 5)), np.zeros((3, 5)))
    with pytest.raises(ValueError, match="tsv"):
        write_simulation(simulate_bigant(seconds=0.5), "/tmp/x.json")
