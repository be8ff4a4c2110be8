"""Every `agbr` command on every kind of bad input ends with one line naming the file and an exit status
(2: unusable input, 1: a batch with failures) — never a Python traceback."""

from __future__ import annotations

import gzip
import subprocess
import sys
from pathlib import Path

import pytest
from _env import CONSOLE_ENV, child_env, run_agbr
from _mocap_fixtures import make_trial

from agbr_rerun.cli import main
from agbr_rerun.pipeline import MotilityPipeline
from agbr_rerun.readers import write_qualisys_3d
from agbr_rerun.synth import simulate_bigant

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def _bad_inputs(d: Path) -> dict[str, Path]:
    """name → a file that no reader can use, each bad in another way."""
    good = write_qualisys_3d(make_trial(n_frames=40, bodies=False), d / "good.tsv")
    text = good.read_text()
    files = {
        "empty": "",
        "binary": b"\x00\x01\x02garbage\xff" * 50,
        "truncated": text[: len(text) // 2],
        "bad_cell": text.replace("\n1\t", "\n1\tnot-a-number\t", 1),
        "unknown_csv": "alpha,beta\n1,2\n",
        "infinite": "\n".join(text.splitlines()[:-1] + ["\t".join(["40", "0.33"] + ["1e999"] * 3 * 6)]) + "\n",
        "gzip_cut": gzip.compress(b"MULTIPOD_CSV,v1\n" + b"1,2,3\n" * 500)[:200],
        "c3d_cut": b"\x02\x50" + b"\x00" * 510 + b"\x01\x50\x00\x54",
    }
    out = {}
    for name, content in files.items():
        p = d / f"{name}{'.c3d' if name.startswith('c3d') else '.csv.gz' if name.startswith('gzip') else '.tsv'}"
        (p.write_bytes if isinstance(content, bytes) else p.write_text)(content)
        out[name] = p
    if (REAL / "reiv_angle_q1.tsv").is_file():
        out["qtm_angle"] = REAL / "reiv_angle_q1.tsv"  # a QTM export type the project does not read
    out["missing"] = d / "does_not_exist.tsv"
    return out


@pytest.fixture(scope="module")
def bad(tmp_path_factory) -> dict[str, Path]:
    return _bad_inputs(tmp_path_factory.mktemp("bad"))


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("model")
    path = d / "phase.npz"
    MotilityPipeline("phase", shape_dims=3).fit([simulate_bigant(steer=0.5, seconds=8, seed=5).trial]).save(path)
    return path


def _run(capsys, argv) -> tuple[int, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out + out.err


NAMES = [
    "empty",
    "binary",
    "truncated",
    "bad_cell",
    "unknown_csv",
    "infinite",
    "gzip_cut",
    "c3d_cut",
    "qtm_angle",
    "missing",
]


@pytest.mark.parametrize("name", NAMES)
def test_every_command_on_a_bad_file(name, bad, model, tmp_path, capsys, monkeypatch):
    for var in CONSOLE_ENV:  # pytest-xdist exports COLUMNS=80, which folds long file names in tables
        monkeypatch.delenv(var, raising=False)
    if name not in bad:
        pytest.skip("../shared/data/real not present")
    path = bad[name]
    code, text = _run(capsys, ["convert", path, "-o", tmp_path / "mcap"])
    assert code == 1 and path.name in text and "Traceback" not in text, text
    code, text = _run(capsys, ["fit", path, "--model", "phase", "-o", tmp_path / "m.npz"])
    assert code == 2 and path.name in text and "Traceback" not in text, text
    assert not (tmp_path / "m.npz").exists()
    code, text = _run(capsys, ["annotate", path, "--model", model, "-o", tmp_path / "rrd"])  # a batch of one
    assert code == 1 and path.name in text and "Traceback" not in text, text
    # the same file where a model file is expected
    code, text = _run(capsys, ["annotate", path, "--model", path, "-o", tmp_path / "rrd"])
    assert code == 2 and path.name in text and "Traceback" not in text, text
    code, text = _run(capsys, ["report", path, "-o", tmp_path / "report"])
    assert code == 2 and path.name in text and "Traceback" not in text, text


def test_evaluate_on_a_bad_recordings_folder(tmp_path, capsys):
    (tmp_path / "manifest.json").write_text('[{"file": "x.tsv"}]')
    code, text = _run(capsys, ["evaluate", "--recordings", tmp_path, "-o", tmp_path / "o.json"])
    assert code == 2 and "manifest.json" in text and "Traceback" not in text, text
    code, text = _run(capsys, ["evaluate", "--recordings", tmp_path / "nowhere", "-o", tmp_path / "o.json"])
    assert code == 2 and "nowhere" in text and "Traceback" not in text, text


def test_the_installed_command_prints_one_line(bad, tmp_path):
    """As a user runs it: a subprocess, stderr one line, exit 2."""
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "agbr_rerun.cli",
            "fit",
            str(bad["binary"]),
            "--model",
            "phase",
            "-o",
            str(tmp_path / "m.npz"),
        ],
        capture_output=True,
        text=True,
        stdin=subprocess.DEVNULL,
        env=child_env(*CONSOLE_ENV),
        timeout=120,
    )
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("agbr fit: error: ") and bad["binary"].name in lines[0], res.stderr


def test_evaluate_names_missing_body_markers(tmp_path, capsys):
    from agbr_rerun.cli import _default_recordings

    code, text = _run(
        capsys,
        [
            "evaluate",
            "--recordings",
            _default_recordings(),
            "--experiments",
            "bigant",
            "--quick",
            "--body-markers",
            "nope,body_front_left,body_rear_left",
            "-o",
            tmp_path / "o.json",
        ],
    )
    assert code == 2 and "['nope'] are not in the file" in text and "Traceback" not in text, text


@pytest.mark.skipif(not (REAL.parent / "gait" / "ric_20140515T133244_run.c3d").is_file(), reason="needs ../shared/data")
@pytest.mark.parametrize("backend", [["--workers", "1"], ["--workers", "2"], ["--scheduler", "local:2"]])
def test_a_warning_prints_as_one_line_naming_the_file(tmp_path, backend):
    """A reader's warning (this C3D's empty POINT:UNITS) reaches the user as one line, from this process, a
    pool worker or a Dask worker alike: no warning class, no source line of ours."""
    if backend[0] == "--scheduler":
        pytest.importorskip("distributed")
    src = tmp_path / "in"
    src.mkdir()
    for name in ("ric_20140515T133244_run.c3d", "fukuchi2018_WBDS01_walkT01.c3d"):
        (src / name).symlink_to(REAL.parent / "gait" / name)
    res = run_agbr("convert", src, "-o", tmp_path / "out", *backend)
    assert res.returncode == 0, res.stderr
    warned = [ln for ln in res.stderr.splitlines() if "POINT:UNITS" in ln]
    ric = src / "ric_20140515T133244_run.c3d"
    assert warned == [f"warning: {ric}: POINT:UNITS is empty; reading the positions as mm"], res.stderr
    assert "UserWarning" not in res.stderr and "return reader(" not in res.stderr, res.stderr


def test_ctrl_c_mid_batch_prints_one_line_and_a_rerun_finishes_the_rest(tmp_path):
    import signal
    import time

    src = tmp_path / "in"
    for i in range(24):
        write_qualisys_3d(make_trial(n_frames=3000, n_markers=20, seed=i, bodies=False), src / f"t{i:02d}.tsv")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "agbr_rerun.cli", "convert", str(src), "-o", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=child_env(*CONSOLE_ENV))
    deadline = time.monotonic() + 60
    while not list(out.rglob("*.mcap")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    done = sorted(out.rglob("*.mcap"))
    if proc.returncode == 0:  # it finished before the signal reached it
        pytest.skip("the batch ended before SIGINT arrived")
    assert proc.returncode == 130 and "Traceback" not in err.decode(), err.decode()[-2000:]
    assert "agbr convert: interrupted (finished outputs are kept" in err.decode()
    assert 0 < len(done) < 24 and not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    again = run_agbr("convert", src, "-o", out)
    assert again.returncode == 0 and f"{24 - len(done)} converted, {len(done)} skipped, 0 failed" in again.stdout


def test_evaluate_refuses_outputs_it_cannot_write_before_it_runs(tmp_path, capsys):
    from test_protocol import ROOT

    (tmp_path / "a_folder").mkdir()
    (tmp_path / "a_file").write_text("x")
    for args, problem in (
        (["-o", str(tmp_path / "a_folder")], "a_folder: a folder, not a file"),
        (["-o", str(tmp_path / "a_file" / "e.json")], "e.json: cannot make its folder"),
        (["-o", str(tmp_path / "e.json"), "--markdown", str(tmp_path / "a_file" / "x.md")], "cannot make its folder"),
    ):
        assert main(["evaluate", "--recordings", str(ROOT), "--quick", *args]) == 2
        err = capsys.readouterr().err
        assert f"agbr evaluate: error: {args[-2]} " in err and problem in err, err
    assert not (tmp_path / "e.json").exists()  # nothing was run, nothing written


@pytest.mark.parametrize("url", ["junk", "http://127.0.0.1:9876/proxy", "rerun+http://"])
def test_annotate_refuses_a_viewer_url_rerun_cannot_connect_to_before_any_file(model, tmp_path, capsys, url):
    # Rerun checks the URL only when it connects, after the first recording is written: every file was then
    # reported failed while its .rrd stayed, and a later --resume skipped them
    walk = write_qualisys_3d(simulate_bigant(steer=0.5, seconds=4, seed=1).trial, tmp_path / "walk.tsv")
    code = main(["annotate", str(walk), "--model", str(model), "-o", str(tmp_path / "rrd"), "--connect", url])
    assert code == 2 and f"--connect {url}: expected a viewer's URL" in capsys.readouterr().err
    assert not list(tmp_path.rglob("*.rrd"))


def test_fit_takes_agbr_c_as_a_whole_number_and_refuses_bad_front_end_options(tmp_path, capsys):
    from agbr_rerun import load_model

    walk = write_qualisys_3d(simulate_bigant(steer=0.5, seconds=8, seed=1).trial, tmp_path / "walk.tsv")
    base = ["fit", str(walk), "--model", "agbr", "-K", "3", "--set", "max_iter=20", "-o", str(tmp_path / "m.npz")]
    assert main([*base, "-c", "5"]) == 0, capsys.readouterr().err  # was "c must be an integer >= 1, got 5.0"
    assert load_model(tmp_path / "m.npz").model.c == 5
    code = main(["fit", str(walk), "--model", "phase", "--shape-dims", "0", "-o", str(tmp_path / "p.npz")])
    err = capsys.readouterr().err
    assert code == 2 and "shape_dims must be None or a whole number ≥ 1, got 0" in err and "Traceback" not in err
