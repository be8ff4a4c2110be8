"""Batch conversion: mirrored tree, typed failures that never stop the batch, skip-if-up-to-date,
process pool, and a SIGKILL mid-write that leaves nothing looking complete."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from _env import CONSOLE_ENV, child_env
from _mocap_fixtures import make_trial

from agbr_rerun import read_trial
from agbr_rerun.cli import main
from agbr_rerun.convert import convert_files, plan
from agbr_rerun.mcap_io import read_mcap, read_mcap_metadata
from agbr_rerun.readers import write_csv, write_multipod_csv_gz, write_qualisys_3d, write_qualisys_6d


@pytest.fixture
def lab(tmp_path):
    root = tmp_path / "lab"
    t = make_trial()
    write_qualisys_3d(t, root / "day1" / "walk.tsv")
    write_qualisys_6d(t, root / "day1" / "walk_6D.tsv")
    write_csv(make_trial(seed=1, bodies=False), root / "day1" / "side.csv")
    write_multipod_csv_gz(make_trial(seed=2, bodies=False), root / "day2" / "Phase_Difference_110_PI" / "t1.csv.gz")
    good = write_qualisys_3d(make_trial(seed=3, bodies=False), root / "day2" / "run.tsv").read_bytes()
    (root / "day2" / "broken.tsv").write_bytes(good[: len(good) * 2 // 3])  # an export cut short
    (root / "notes.txt").write_text("not mocap")  # not a mocap suffix: ignored by the folder scan
    return root


def _outputs(out: Path) -> set[str]:
    return {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}


def test_batch_with_a_corrupt_file(tmp_path, lab, capsys):
    out = tmp_path / "out"
    status = main(["convert", str(lab), "-o", str(out)])
    assert status == 1
    assert _outputs(out) == {
        "lab/day1/walk.mcap",
        "lab/day1/side.mcap",
        "lab/day2/run.mcap",
        "lab/day2/Phase_Difference_110_PI/t1.mcap",
    }  # no broken.mcap, no temp files
    for src, mcap in [
        ("day1/walk.tsv", "lab/day1/walk.mcap"),
        ("day1/side.csv", "lab/day1/side.mcap"),
        ("day2/Phase_Difference_110_PI/t1.csv.gz", "lab/day2/Phase_Difference_110_PI/t1.mcap"),
    ]:
        want, got = read_trial(lab / src), read_mcap(out / mcap)
        assert np.array_equal(got.markers, want.markers, equal_nan=True) and got.conditions == want.conditions
    assert list(read_mcap(out / "lab/day1/walk.mcap").bodies) == ["robot"]  # from walk_6D.tsv
    printed = capsys.readouterr().out
    assert "broken.tsv" in printed and "truncated" in printed and "4 converted, 0 skipped, 1 failed" in printed


def test_up_to_date_outputs_are_skipped_until_the_source_changes(tmp_path, lab):
    out = tmp_path / "out"
    first = convert_files([lab / "day1"], out)
    assert len(first.converted) == 2 and first.ok
    second = convert_files([lab / "day1"], out)
    assert len(second.skipped) == 2 and not second.converted
    meta = read_mcap_metadata(out / "day1" / "walk.mcap")
    source = (lab / "day1" / "walk.tsv").read_bytes()
    assert meta["source_size"] == str(len(source)) and meta["source_crc32"] == f"{zlib.crc32(source):08x}"
    t = make_trial()
    t.bodies["robot"][:, 0, 3] += 0.001
    write_qualisys_6d(t, lab / "day1" / "walk_6D.tsv")  # the 3D file is unchanged, its bodies are not
    third = convert_files([lab / "day1"], out)
    assert [Path(r.source).name for r in third.converted] == ["walk.tsv"]
    (out / "day1" / "side.mcap").write_bytes(b"\x89MCAP0\r\n garbage")  # damaged output: redo it
    assert [Path(r.source).name for r in convert_files([lab / "day1"], out).converted] == ["side.csv"]
    assert len(convert_files([lab / "day1"], out, force=True).converted) == 2


def test_plan_mirrors_tree_and_explicit_files(tmp_path, lab):
    pairs = plan([lab, lab / "day1" / "walk_6D.tsv"], tmp_path / "o")
    rel = [str(o.relative_to(tmp_path / "o")) for _s, o in pairs]
    assert rel == [
        "lab/day1/side.mcap",
        "lab/day1/walk.mcap",
        "lab/day2/Phase_Difference_110_PI/t1.mcap",
        "lab/day2/broken.mcap",
        "lab/day2/run.mcap",
        "walk_6D.mcap",
    ]
    (lab / "day1" / "side.tsv").write_bytes((lab / "day2" / "run.tsv").read_bytes())
    report = convert_files([lab / "day1"], tmp_path / "o2")
    assert len(report.failed) == 1 and "collides" in report.failed[0].reason


def test_process_pool_gives_the_same_files(tmp_path, lab):
    one = convert_files([lab], tmp_path / "w1", workers=1)
    two = convert_files([lab], tmp_path / "w2", workers=2)
    assert [(r.status, Path(r.source).name) for r in one.results] == [
        (r.status, Path(r.source).name) for r in two.results
    ]
    for name in _outputs(tmp_path / "w1"):
        assert (tmp_path / "w1" / name).read_bytes() == (tmp_path / "w2" / name).read_bytes()
    assert "broken.tsv" in two.failed[0].reason


def _size(path: Path) -> int:
    try:  # the writer may rename its temporary file between the glob and the stat
        return path.stat().st_size
    except FileNotFoundError:
        return 0


def test_sigkill_mid_write_leaves_no_complete_looking_output(tmp_path):
    src = tmp_path / "in"
    write_qualisys_3d(make_trial(n_frames=200, seed=4, bodies=False), src / "small.tsv")
    write_qualisys_3d(make_trial(n_frames=60_000, n_markers=12, seed=5, bodies=False), src / "zbig.tsv")
    out = tmp_path / "out"
    env = child_env()
    cmd = [
        sys.executable,
        "-c",
        "import sys; from agbr_rerun.cli import main; sys.exit(main(sys.argv[1:]))",
        "convert",
        str(src),
        "-o",
        str(out),
    ]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    big_tmp = None
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        big_tmp = (
            next((p for p in (out / "in").glob(".zbig.mcap.*.tmp") if _size(p) > 0), None)
            if (out / "in").is_dir()
            else None
        )
        if big_tmp:
            break
        time.sleep(0.002)
    assert big_tmp is not None, "the conversion finished before it could be killed mid-write"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert not (out / "in" / "zbig.mcap").exists()
    assert read_mcap(out / "in" / "small.mcap").n_frames == 200
    rerun = convert_files([src], out)
    assert [(Path(r.source).name, r.status) for r in rerun.results] == [
        ("small.tsv", "skipped"),
        ("zbig.tsv", "converted"),
    ]
    assert read_mcap(out / "in" / "zbig.mcap").n_frames == 60_000
    assert not list((out / "in").glob(".*.tmp")), "the killed write's temporary file was left behind"


def test_summary_table_of_a_large_batch_lists_only_failures(tmp_path, lab):
    from rich.console import Console

    from agbr_rerun.convert import report_table

    report = convert_files([lab], tmp_path / "o")
    console = Console(record=True, width=200)
    console.print(report_table(report, max_rows=3))
    text = console.export_text()
    assert "broken.tsv" in text and "walk.tsv" not in text and "4 converted, 0 skipped, 1 failed" in text


def test_concurrent_runs_writing_the_same_outputs_never_break_each_other(tmp_path):
    src = tmp_path / "in"
    for i in range(6):
        write_qualisys_3d(make_trial(n_frames=4000, n_markers=8, seed=i, bodies=False), src / f"t{i}.tsv")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "agbr_rerun.cli", "convert", str(src), "-o", str(out), "--force"]
    env = child_env(*CONSOLE_ENV)
    procs = [
        subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(3)
    ]
    runs = [(p.wait(timeout=120), *p.communicate()) for p in procs]
    assert [code for code, _out, _err in runs] == [0, 0, 0], runs
    assert all("6 converted, 0 skipped, 0 failed" in stdout for _code, stdout, _err in runs), runs
    assert _outputs(out) == {f"in/t{i}.mcap" for i in range(6)}  # and no temporary file left
    for i in range(6):
        assert read_mcap(out / "in" / f"t{i}.mcap").n_frames == 4000


def test_an_output_written_with_another_compression_is_converted_again(tmp_path):
    from mcap.reader import make_reader

    src = write_qualisys_3d(make_trial(n_frames=40, bodies=False), tmp_path / "walk.tsv")
    out = tmp_path / "out"

    def chunk_kinds() -> set[str]:
        with open(out / "walk.mcap", "rb") as fh:  # what the official reader's chunk indexes say
            return {c.compression for c in make_reader(fh).get_summary().chunk_indexes}

    assert [r.status for r in convert_files([src], out).results] == ["converted"] and chunk_kinds() == {"lz4"}
    assert [r.status for r in convert_files([src], out, compression="zstd").results] == ["converted"]
    assert chunk_kinds() == {"zstd"}
    assert [r.status for r in convert_files([src], out, compression="zstd").results] == ["skipped"]
    assert [r.status for r in convert_files([src], out, compression="none").results] == ["converted"]
    assert chunk_kinds() == {""}  # MCAP's name for no compression


@pytest.mark.parametrize("workers", ["0", "-1"])
def test_convert_refuses_a_worker_count_below_one_before_reading_anything(tmp_path, capsys, workers):
    src = write_qualisys_3d(make_trial(n_frames=20, bodies=False), tmp_path / "walk.tsv")
    assert main(["convert", str(src), "-o", str(tmp_path / "out"), "--workers", workers]) == 2
    assert f"--workers must be at least 1, got {workers}" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_file_named_twice_is_converted_once(tmp_path, capsys):
    src = write_qualisys_3d(make_trial(n_frames=20, bodies=False), tmp_path / "walk.tsv")
    report = convert_files([src, tmp_path / "." / "walk.tsv"], tmp_path / "out")
    assert [(r.status, Path(r.output).name) for r in report.results] == [("converted", "walk.mcap")]
    assert main(["convert", str(src), str(src), "-o", str(tmp_path / "out")]) == 0
    assert "0 converted, 1 skipped, 0 failed" in capsys.readouterr().out


def test_a_trial_of_no_frames_is_up_to_date_on_the_next_run(tmp_path):
    # no frames, no chunks: no compression to compare with the one asked for
    src = tmp_path / "empty.csv"
    src.write_text("# units: m\n# rate: 100\ntime,a_x,a_y,a_z\n")
    assert [r.status for r in convert_files([src], tmp_path / "out").results] == ["converted"]
    assert [r.status for r in convert_files([src], tmp_path / "out").results] == ["skipped"]
