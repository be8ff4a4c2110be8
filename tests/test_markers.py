"""Marker roles: the body named or found (most rigid steady cluster), marker maps, the vertical axis and
treadmill belts — on synthetic robots with known layout and on the public runner data in ../shared/data."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from _env import child_env

from agbr_rerun.errors import MocapFormatError, ModelError
from agbr_rerun.markers import (
    MarkerRoles,
    Treadmill,
    add_belt_travel,
    choose_body,
    detect_up,
    estimate_belt,
    make_z_up,
    rigid_clusters,
)
from agbr_rerun.pipeline import MotilityPipeline, load_model
from agbr_rerun.readers import write_qualisys_3d
from agbr_rerun.synth import simulate_bigant
from agbr_rerun.trial import Trial

GAIT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "gait"
needs_gait = pytest.mark.skipif(not GAIT.is_dir(), reason="../shared/data/gait (public runner data) not present")
PELVIS = ["R.ASIS", "L.ASIS", "R.PSIS", "L.PSIS"]  # the pelvis markers the data README names


@pytest.fixture(scope="module")
def bigant():
    return simulate_bigant(steer=0.5, seconds=8, seed=3).trial


def _anonymous(trial: Trial) -> Trial:
    """The trial with its markers relabelled M00, M01, ... (no body* names), in reversed order."""
    order = list(range(len(trial.marker_names)))[::-1]
    return replace(
        trial, markers=trial.markers[:, order], marker_names=[f"M{i:02d}" for i in range(len(order))], bodies={}
    )


def _runner(speed: str) -> Trial:
    """A Fukuchi runner file read with polars directly (Time + <marker>X/Y/Z, tab-separated, mm; exact
    zero triplets and empty cells are gaps): the raw values, not our reader's."""
    df = pl.read_csv(GAIT / f"fukuchi_RBDS0041_runT{speed}.txt", separator="\t", infer_schema_length=10000)
    cols = df.columns[1:]
    X = df.select(cols).to_numpy().astype(float).reshape(len(df), -1, 3) / 1000.0
    X[(X == 0).all(axis=2)] = np.nan
    return Trial(np.arange(len(df)) / 150.0, X, [c[:-1] for c in cols[::3]], 150.0, source={"path": str(speed)})


def test_default_rule_and_named_body(bigant):
    on_body = [n for n in bigant.marker_names if n.startswith("body")]
    six = choose_body(bigant, MarkerRoles())  # the hexapod's file has one 6D body, fitted to its body* markers
    assert (six.body_name, six.body, six.on_body) == ("body", None, on_body) and six.reason == "the file's only 6D body"
    c = choose_body(replace(bigant, bodies={}), MarkerRoles())
    assert c.body == on_body and c.reason == "markers named body*"
    assert c.shape == six.shape == [n for n in bigant.marker_names if n not in on_body]
    named = choose_body(bigant, MarkerRoles(body=tuple(bigant.marker_names[:3])))
    assert named.body == bigant.marker_names[:3] and named.reason == "named"
    with pytest.raises(MocapFormatError, match=r"body markers \['nope'\] are not in the file"):
        choose_body(bigant, MarkerRoles(body=("nope", *bigant.marker_names[:2])))
    with pytest.raises(MocapFormatError, match="no 6D body 'pelvis'"):
        choose_body(bigant, MarkerRoles(body_name="pelvis"))


def test_rigid_cluster_finds_the_body_of_an_anonymous_robot(bigant):
    anon = _anonymous(bigant)
    truth = [
        f"M{len(anon.marker_names) - 1 - i:02d}" for i, n in enumerate(bigant.marker_names) if n.startswith("body")
    ]
    c = choose_body(anon, MarkerRoles())
    assert sorted(c.body) == sorted(truth)
    assert c.reason.startswith("most rigid cluster") and "--body-markers" in c.describe()
    # the four body markers are one rigid group; every foot marker moves relative to the others
    assert [sorted(g) for g in rigid_clusters(anon)] == [sorted(truth)]


def test_no_rigid_group_is_a_clear_error():
    rng = np.random.default_rng(0)
    t = Trial(np.arange(200) / 100, rng.normal(size=(200, 4, 3)), list("abcd"), 100.0, source={"path": "x.tsv"})
    with pytest.raises(MocapFormatError, match=r"x.tsv: no body: .*--body-markers"):
        choose_body(t, MarkerRoles())


def test_marker_map_toml(tmp_path, bigant):
    good = tmp_path / "map.toml"
    good.write_text(
        'body = ["front", "rear", "left"]\nup = "y"\n[rename]\nbody_front_left = "front"\n'
        'body_rear_left = "rear"\nbody_front_right = "left"\n'
    )
    roles = MarkerRoles.load(good)
    assert roles.body == ("front", "rear", "left") and roles.up == "y" and roles.rename["body_rear_left"] == "rear"
    assert MarkerRoles.from_json(roles.to_json()) == roles
    for text, problem in (
        ('body = ["a", "b"]', "needs >= 3 markers"),
        ("colour = 1", "unknown keys"),
        ('body = "abc"', "non-empty list"),
        ('up = "w"', "up axis"),
        ("body = [", "not a valid TOML"),
    ):
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(MocapFormatError, match=problem) as err:
            MarkerRoles.load(bad)
        assert str(bad) in str(err.value)
    with pytest.raises(MocapFormatError, match="cannot read the marker map"):
        MarkerRoles.load(tmp_path / "missing.toml")


def test_z_up_is_a_rotation_and_belt_travel_is_exact(bigant):
    for up in "xyz":
        t = make_z_up(bigant, up)
        # distances between markers are unchanged and the file's `up` coordinate became z
        np.testing.assert_array_equal(t.markers[..., 2], bigant.markers[..., "xyz".index(up)])
        d0 = np.linalg.norm(bigant.markers[:, 0] - bigant.markers[:, 1], axis=-1)
        np.testing.assert_allclose(np.linalg.norm(t.markers[:, 0] - t.markers[:, 1], axis=-1), d0, rtol=1e-12)
        for g in t.bodies.values():
            R = g[np.isfinite(g).all(axis=(1, 2)), :3, :3]
            np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    assert detect_up(bigant, [n for n in bigant.marker_names if n.startswith("body")]) == "z"
    moved = add_belt_travel(bigant, Treadmill(2.0, "y"))
    travel = np.broadcast_to(2.0 * (bigant.times - bigant.times[0])[:, None], moved.markers.shape[:2])
    seen = np.isfinite(bigant.markers[..., 1])
    np.testing.assert_allclose((moved.markers[..., 1] - bigant.markers[..., 1])[seen], travel[seen], atol=1e-12)
    assert Treadmill.parse("auto") == "auto" and Treadmill.parse("3.5") == Treadmill(3.5, "x")
    assert Treadmill.parse("2.5, y") == Treadmill(2.5, "y")
    with pytest.raises(ValueError, match="SPEED,AXIS"):
        Treadmill.parse("fast")


@needs_gait
@pytest.mark.parametrize("speed, nominal", [("25", 2.5), ("35", 3.5), ("45", 4.5)])
def test_real_runner_body_up_axis_and_belt(speed, nominal):
    trial = _runner(speed)
    c = choose_body(trial, MarkerRoles())
    assert set(PELVIS) <= set(c.body) <= set(PELVIS) | {"R.Iliac.Crest", "L.Iliac.Crest"}
    assert "steadiest" in c.reason
    assert detect_up(trial, c.body) == "y"  # the data README: Y up, X = treadmill fore-aft
    belt = estimate_belt(trial, c.body, "y")
    assert belt.axis == "x" and abs(belt.speed - nominal) < 0.1, belt


def test_pipeline_saves_the_choice_and_names_missing_markers(tmp_path, bigant):
    anon = _anonymous(bigant)
    p = MotilityPipeline("phase", shape_dims=3).fit([anon])
    choice = p.body_choice_
    assert choice["up"] == "z" and len(choice["body"]) == 4 and choice["reason"].startswith("most rigid")
    p.save(tmp_path / "m.npz")
    q = load_model(tmp_path / "m.npz")
    assert q.body_choice_ == choice
    np.testing.assert_array_equal(q.predict_trial(anon).v_rollout, p.predict_trial(anon).v_rollout)
    lacking = replace(anon, marker_names=[("X" if n == choice["body"][0] else n) for n in anon.marker_names])
    with pytest.raises(ModelError, match=rf"body markers \['{choice['body'][0]}'\] are not in the file"):
        q.predict_trial(lacking)


def test_cli_fit_names_the_body_and_never_tracebacks(tmp_path, bigant):
    agbr = Path(sys.executable).with_name("agbr")
    tsv = tmp_path / "anon.tsv"
    write_qualisys_3d(_anonymous(bigant), tsv)

    def run(*a):
        return subprocess.run(
            [str(agbr), *map(str, a)],
            capture_output=True,
            text=True,  # noqa: E731
            env=child_env(),
            timeout=300,
        )

    res = run("fit", tsv, "--model", "phase", "-o", tmp_path / "m.npz")
    assert res.returncode == 0, res.stderr
    assert "body: " in res.stdout and "(most rigid cluster; pass --body-markers to choose)" in res.stdout
    res = run("fit", tsv, "--model", "phase", "--body-markers", "M00,M01,nope", "-o", tmp_path / "x.npz")
    assert res.returncode == 2 and "['nope'] are not in the file" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "x.npz").exists()
    res = run("fit", tsv, "--model", "phase", "--treadmill", "fast", "-o", tmp_path / "x.npz")
    assert res.returncode == 2 and "SPEED,AXIS" in res.stderr and "Traceback" not in res.stderr
    bad_map = tmp_path / "map.toml"
    bad_map.write_text("body = 3\n")
    res = run("fit", tsv, "--model", "phase", "--markers", bad_map, "-o", tmp_path / "x.npz")
    assert res.returncode == 2 and str(bad_map) in res.stderr and "Traceback" not in res.stderr
