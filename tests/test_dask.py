"""The Dask backend on a real LocalCluster (2 worker processes, one thread each, 127.0.0.1): the same MCAP
bytes and the same recording data as this process writes, a worker SIGKILLed mid-task whose file is
converted elsewhere, a file that kills its worker every time reported while the rest completes, resume.

.rrd files carry random chunk and blueprint ids, so two writes of one annotation differ in bytes; they are
compared on the recording data read back with Rerun's RrdReader (tests/_rrd.py) instead: the temporal rows
per entity, and the static values per entity and component."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from _env import CONSOLE_ENV, child_env
from _mocap_fixtures import make_trial
from _rrd import read_rrd
from _worker_kill import worker_kill_path

from agbr_rerun.annotation import annotate_files
from agbr_rerun.cli import main
from agbr_rerun.convert import convert_files
from agbr_rerun.mcap_io import read_mcap
from agbr_rerun.pipeline import MotilityPipeline
from agbr_rerun.readers import read_trial, write_qualisys_3d

distributed = pytest.importorskip("distributed")

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings" / "bigant"
#: output names whose worker dies whenever it starts writing them (tests/_worker_kill.py)
POISON = {"poison.mcap"}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    from agbr_rerun.batch import local_cluster

    site = tmp_path_factory.mktemp("site")
    with pytest.MonkeyPatch.context() as mp:
        # the nannies (in this process) start each worker, also a restarted one, with this environment
        mp.setenv("PYTHONPATH", worker_kill_path(site, POISON))
        cluster = local_cluster(2, retries=1)
        try:
            yield cluster
        finally:
            cluster.close()


def _files(out: Path) -> set[str]:
    return {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}


@pytest.mark.slow
def test_a_folder_converted_and_annotated_on_dask_equals_the_local_result(tmp_path, cluster, capsys):
    local = convert_files([RECORDINGS], tmp_path / "local")
    dask_out = tmp_path / "dask"
    assert main(["convert", str(RECORDINGS), "-o", str(dask_out), "--scheduler", cluster.scheduler_address]) == 0
    assert "6 converted, 0 skipped, 0 failed" in capsys.readouterr().out
    assert len(local.converted) == 6 and _files(tmp_path / "local") == _files(tmp_path / "dask")
    for name in _files(tmp_path / "local"):
        assert (tmp_path / "local" / name).read_bytes() == (tmp_path / "dask" / name).read_bytes(), name

    mcaps = sorted((tmp_path / "dask" / "bigant").glob("*.mcap"))[:3]
    model = MotilityPipeline("geometric").fit([read_trial(p) for p in mcaps[:2]]).save(tmp_path / "geo.npz")
    here = annotate_files(mcaps, [str(model)], tmp_path / "rrd_local")
    # the CLI's own LocalCluster this time (`local:2`)
    assert (
        main(
            [
                "annotate",
                *map(str, mcaps),
                "--model",
                str(model),
                "-o",
                str(tmp_path / "rrd_dask"),
                "--scheduler",
                "local:2",
            ]
        )
        == 0
    )
    assert [r.status for r in here] == ["annotated"] * 3
    for r in here:
        name = Path(r.output).name
        (temporal, static, _), (temporal_d, static_d, _) = read_rrd(r.output), read_rrd(tmp_path / "rrd_dask" / name)
        assert temporal.keys() == temporal_d.keys() and static.keys() == static_d.keys() and len(temporal) > 10
        assert all(temporal[e].equals(temporal_d[e]) for e in temporal), name
        assert all(_static_values(static[e]) == _static_values(static_d[e]) for e in static), name


def _static_values(table) -> dict[str, list]:
    """A static entity's logged values per component: Rerun's batcher may put the same static rows in one
    chunk or several (it flushes on time), so the concatenated table's row order and nulls differ."""
    return {c: [v for v in table.column(c).to_pylist() if v is not None] for c in sorted(table.column_names)}


def _kill_the_writer_of(folder: Path, name: str, killed: list[int], stop: threading.Event) -> None:
    """SIGKILL the process whose temporary file for `name` appears in `folder` (its pid is in the name)."""
    pattern = re.compile(re.escape(f".{name}.") + r"[a-z0-9_]+~" + re.escape(socket.gethostname()) + r"~(\d+)\.tmp")
    while not stop.is_set() and not killed:
        for p in folder.glob(f".{name}.*.tmp") if folder.is_dir() else ():
            m = pattern.fullmatch(p.name)
            if m:
                killed.append(int(m[1]))
                os.kill(killed[0], signal.SIGKILL)
                break
        time.sleep(0.002)


@pytest.mark.slow
def test_a_worker_killed_mid_task_its_file_is_converted_elsewhere_and_resume_skips_finished_files(
    tmp_path, cluster, capsys
):
    src = tmp_path / "trials"
    for i in range(5):
        write_qualisys_3d(make_trial(n_frames=200, seed=i, bodies=False), src / f"t{i}.tsv")
    write_qualisys_3d(make_trial(n_frames=60_000, n_markers=12, seed=9, bodies=False), src / "big.tsv")
    out = tmp_path / "out"
    killed: list[int] = []
    stop = threading.Event()
    watcher = threading.Thread(target=_kill_the_writer_of, args=(out / "trials", "big.mcap", killed, stop))
    watcher.start()
    try:
        status = main(["convert", str(src), "-o", str(out), "--scheduler", cluster.scheduler_address])
    finally:
        stop.set()
        watcher.join()
    printed = capsys.readouterr().out
    assert killed, "the big file was converted before its worker could be killed"
    assert status == 0 and "6 converted, 0 skipped, 0 failed" in printed, printed
    assert _files(out) == {f"trials/t{i}.mcap" for i in range(5)} | {"trials/big.mcap"}  # no temporary file
    assert read_mcap(out / "trials" / "big.mcap").n_frames == 60_000
    assert all(read_mcap(out / "trials" / f"t{i}.mcap").n_frames == 200 for i in range(5))

    (out / "trials" / "t1.mcap").unlink()
    (out / "trials" / "t3.mcap").write_bytes(b"\x89MCAP0\r\n cut short")
    assert main(["convert", str(src), "-o", str(out), "--scheduler", cluster.scheduler_address]) == 0
    assert "2 converted, 4 skipped, 0 failed" in capsys.readouterr().out
    assert read_mcap(out / "trials" / "t3.mcap").n_frames == 200


@pytest.mark.slow
def test_a_file_that_kills_its_worker_every_time_is_reported_and_the_rest_completes(
    tmp_path, cluster, capsys, monkeypatch
):
    for var in CONSOLE_ENV:  # pytest-xdist exports COLUMNS=80, which folds the table's rows
        monkeypatch.delenv(var, raising=False)
    src = tmp_path / "trials"
    for i in range(4):
        write_qualisys_3d(make_trial(n_frames=200, seed=i, bodies=False), src / f"t{i}.tsv")
    write_qualisys_3d(make_trial(n_frames=200, seed=7, bodies=False), src / "poison.tsv")
    out = tmp_path / "out"
    status = main(["convert", str(src), "-o", str(out), "--scheduler", cluster.scheduler_address])
    printed = capsys.readouterr().out
    assert status == 1 and "4 converted, 0 skipped, 1 failed" in printed, printed
    row = next(line for line in printed.splitlines() if "poison.tsv" in line)
    assert "failed" in row and "died 2 times" in row  # allowed-failures 1: two workers died running it
    assert _files(out) == {f"trials/t{i}.mcap" for i in range(4)}  # its partial temporary file removed too


def test_asking_for_dask_without_it_installed_is_a_clear_error(tmp_path):
    fake = tmp_path / "site" / "distributed"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('No module named distributed')\n")
    env = child_env(*CONSOLE_ENV, PYTHONPATH=str(tmp_path / "site"))
    write_qualisys_3d(make_trial(n_frames=20, bodies=False), tmp_path / "t.tsv")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "agbr_rerun.cli",
            "convert",
            str(tmp_path / "t.tsv"),
            "-o",
            str(tmp_path / "o"),
            "--scheduler",
            "local:2",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert "dask[distributed]" in proc.stderr and "pip install 'agbr-rerun[dask]'" in proc.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--scheduler", "local:0"], "positive whole number"),
        (["--scheduler", "somewhere:8786"], "expected local, local:N or an address"),
        (["--scheduler-file", "no/such/scheduler.json"], "no such scheduler file"),
        # refused before a Client is made: a Client given these raises, then takes a minute to be collected
        (["--scheduler", "foo://bar:1"], "expected local, local:N or an address"),
        (["--scheduler", "tcp://"], "expected local, local:N or an address"),
        (["--scheduler", "tcp://127.0.0.1:notaport"], "expected local, local:N or an address"),
        (["--scheduler-file", "{tmp}/garbage.json"], "garbage.json: not a Dask scheduler file (Expecting value"),
        (["--scheduler-file", "{tmp}/empty.json"], "empty.json: not a Dask scheduler file (no scheduler address"),
    ],
)
def test_bad_scheduler_arguments_are_named(tmp_path, capsys, args, message):
    (tmp_path / "garbage.json").write_text("not json")
    (tmp_path / "empty.json").write_text("{}")  # Dask waits for an address to appear in it
    args = [a.format(tmp=tmp_path) for a in args]
    assert main(["convert", str(tmp_path), "-o", str(tmp_path / "o"), *args]) == 2  # unusable input
    assert message in capsys.readouterr().err


@pytest.mark.slow
def test_evaluate_selection_seeds_and_replicates_on_dask_equal_the_serial_run(cluster):
    from test_experiments import _tiny_selection
    from test_protocol import ROOT as RECORDINGS_ROOT
    from test_protocol import tiny_replicate_protocol, without_seconds

    from agbr_rerun.batch import DaskBackend
    from agbr_rerun.experiments.replicates import run_replicates

    proto = tiny_replicate_protocol()
    serial = (_tiny_selection().summary, run_replicates(2, RECORDINGS_ROOT, protocol=proto, n_boot=50))
    with DaskBackend(distributed.Client(cluster, set_as_default=False), same_cwd=True) as dask:
        on_dask = (
            _tiny_selection(dask).summary,
            run_replicates(2, RECORDINGS_ROOT, protocol=proto, n_boot=50, backend=dask),
        )
    assert without_seconds(on_dask[0]) == without_seconds(serial[0])
    assert without_seconds(on_dask[1]) == without_seconds(serial[1])


REAL_C3D = Path(__file__).resolve().parents[2] / "shared" / "data" / "gait" / "ric_20140515T133244_run.c3d"


@pytest.mark.skipif(not REAL_C3D.is_file(), reason="needs ../shared/data")
def test_a_dask_workers_warning_is_raised_again_in_the_caller(tmp_path, cluster):
    """The worker sends the reader's warning (this real C3D's empty POINT:UNITS) back with the file's
    result; it is raised here, as from the reader's own line, instead of printed in the worker's log."""
    from agbr_rerun.batch import DaskBackend

    src = tmp_path / "in"
    src.mkdir()
    (src / REAL_C3D.name).symlink_to(REAL_C3D)
    with (
        DaskBackend(distributed.Client(cluster.scheduler_address, set_as_default=False)) as backend,
        pytest.warns(UserWarning, match="POINT:UNITS is empty") as caught,
    ):
        report = convert_files([src], tmp_path / "out", backend=backend)
    assert len(report.converted) == 1
    [warned] = [w for w in caught if "POINT:UNITS" in str(w.message)]
    assert str(warned.message) == f"{src / REAL_C3D.name}: POINT:UNITS is empty; reading the positions as mm"
    assert Path(warned.filename).parts[-2:] == ("readers", "__init__.py")
