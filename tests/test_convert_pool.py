"""convert_files with a pool: this process converts from the back while the spawned worker takes the front;
a worker that really dies (SIGKILLed mid-write, injected by tests/_worker_kill.py) fails only its file; a
pool kept open serves several batches with the same workers."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
from _env import CONSOLE_ENV, child_env
from _mocap_fixtures import make_trial
from _worker_kill import worker_kill_path

from agbr_rerun.batch import LocalPool, TaskFailure, _portable
from agbr_rerun.convert import convert_files
from agbr_rerun.readers import write_qualisys_3d


def test_pool_and_parent_convert_every_file_once_with_progress(tmp_path):
    src = tmp_path / "trials"
    for i in range(9):
        write_qualisys_3d(make_trial(n_frames=40, seed=i, bodies=False), src / f"t{i}.tsv")
    good = (src / "t0.tsv").read_bytes()
    (src / "t4.tsv").write_bytes(good[: len(good) // 2])  # cut short: fails, the batch goes on
    calls = []
    two = convert_files([src], tmp_path / "w2", workers=2, progress=lambda d, n, r: calls.append((d, n, r)))
    one = convert_files([src], tmp_path / "w1", workers=1)
    assert [c[0] for c in calls] == list(range(10)) and {c[1] for c in calls} == {9}
    assert sorted(Path(c[2].source).name for c in calls[1:]) == sorted(f"t{i}.tsv" for i in range(9))

    def names(rep):
        return [(r.status, Path(r.source).name) for r in rep.results]

    assert names(two) == names(one)
    assert [Path(r.source).name for r in two.failed] == ["t4.tsv"]
    for r in one.converted:
        rel = Path(r.output).relative_to(tmp_path / "w1")
        assert (tmp_path / "w2" / rel).read_bytes() == Path(r.output).read_bytes()


def _files(out: Path) -> set[str]:
    return {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}


def test_a_dying_worker_fails_only_its_file_and_the_rest_is_converted(tmp_path, monkeypatch):
    src = tmp_path / "trials"
    for i in range(6):
        write_qualisys_3d(make_trial(n_frames=40, seed=i, bodies=False), src / f"t{i}.tsv")
    one = convert_files([src], tmp_path / "w1", workers=1)
    # the spawned worker takes t0 and t1 from the front (this process converts t5..t2 from the back), dies
    # writing t0, and the broken pool fails t1 too: t1 must be converted again, t0 reported
    monkeypatch.setenv("PYTHONPATH", worker_kill_path(tmp_path / "site", {"t0.mcap"}))  # read by spawned workers
    calls = []
    two = convert_files([src], tmp_path / "w2", workers=2, progress=lambda d, n, r: calls.append(r))
    assert [(r.status, Path(r.source).name) for r in two.results] == [("failed", "t0.tsv")] + [
        ("converted", f"t{i}.tsv") for i in range(1, 6)
    ]
    assert str(src / "t0.tsv") in two.failed[0].reason and "died 2 times" in two.failed[0].reason
    assert sorted(Path(r.source).name for r in calls[1:]) == [f"t{i}.tsv" for i in range(6)]  # each once
    assert _files(tmp_path / "w2") == {f"trials/t{i}.mcap" for i in range(1, 6)}  # no t0, no temp file
    for i in range(1, 6):
        rel = f"trials/t{i}.mcap"
        assert (tmp_path / "w2" / rel).read_bytes() == (tmp_path / "w1" / rel).read_bytes()
    assert one.ok


def test_cli_exits_1_naming_every_file_whose_worker_died(tmp_path):
    src = tmp_path / "trials"
    for i in range(4):
        write_qualisys_3d(make_trial(n_frames=40, seed=i, bodies=False), src / f"t{i}.tsv")
    # a table folded at 80 columns breaks rows
    env = child_env(*CONSOLE_ENV, PYTHONPATH=worker_kill_path(tmp_path / "site", {"t0.mcap", "t1.mcap"}))
    proc = subprocess.run(
        [sys.executable, "-m", "agbr_rerun.cli", "convert", str(src), "-o", str(tmp_path / "o"), "--workers", "2"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 1, proc.stderr
    rows = [line for line in proc.stdout.splitlines() if "failed" in line and ".tsv" in line]
    assert len(rows) == 2 and all("died" in row for row in rows), proc.stdout
    assert {name for name in ("t0.tsv", "t1.tsv") if any(name in row for row in rows)} == {"t0.tsv", "t1.tsv"}
    assert "2 converted, 0 skipped, 2 failed" in proc.stdout
    assert _files(tmp_path / "o") == {"trials/t2.mcap", "trials/t3.mcap"}


def test_a_pool_kept_open_serves_several_batches_with_the_same_workers(tmp_path):
    src = tmp_path / "trials"
    for i in range(4):
        write_qualisys_3d(make_trial(n_frames=40, seed=i, bodies=False), src / f"t{i}.tsv")
    with LocalPool(2, preload=["agbr_rerun.convert"]) as pool:
        pids = {pid for _i, pid in pool.map_unordered(os.getpid, [()] * 3)}
        first = convert_files([src], tmp_path / "a", backend=pool)
        second = convert_files([src], tmp_path / "b", backend=pool, force=True)
        pids |= {pid for _i, pid in pool.map_unordered(os.getpid, [()] * 3)}
    assert len(pids) == 2 and os.getpid() in pids  # this process and one spawned worker, the same each time
    assert len(first.converted) == len(second.converted) == 4
    for i in range(4):
        name = f"trials/t{i}.mcap"
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_pool_workers_end_with_a_killed_parent(tmp_path):
    """SIGKILL of the process that owns a pool (the CLI killed by the user or the OOM killer) leaves no
    worker process behind."""
    import signal
    import time

    script = tmp_path / "owner.py"
    script.write_text(
        "import os, time\n"
        "from agbr_rerun.batch import LocalPool\n"
        "if __name__ == '__main__':\n"
        "    pool = LocalPool(2)\n"
        "    pids = {r for _, r in pool.map_unordered(os.getpid, [()] * 4)} - {os.getpid()}\n"
        "    print(*pids, flush=True)\n"
        "    time.sleep(120)\n"
    )
    owner = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env=child_env())
    try:
        worker = int(owner.stdout.readline())
        os.kill(worker, 0)  # it runs
        owner.send_signal(signal.SIGKILL)
        owner.wait(timeout=10)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                os.kill(worker, 0)
            except ProcessLookupError:
                break
            with open(f"/proc/{worker}/stat", "rb") as fh:  # reaped by init once it exits
                if fh.read().rsplit(b")", 1)[1].split()[0] == b"Z":
                    break
            time.sleep(0.1)
        else:
            os.kill(worker, signal.SIGKILL)
            raise AssertionError(f"pool worker {worker} outlived its parent by 10 s")
    finally:
        owner.kill()
        owner.stdout.close()


def _warn_and_tell_pid(text: str) -> int:
    """A task that warns (module level: the pool's spawned worker imports it by name)."""
    warnings.warn(text, RuntimeWarning, stacklevel=1)
    return os.getpid()


WARN_LINE = _warn_and_tell_pid.__code__.co_firstlineno + 2


def test_a_workers_warnings_are_raised_again_in_the_caller_at_their_own_line():
    with LocalPool(2) as pool, pytest.warns(RuntimeWarning) as caught:
        pids = [pid for _, pid in pool.map_unordered(_warn_and_tell_pid, [(f"task {i}",) for i in range(8)])]
    assert os.getpid() in pids and len(set(pids)) == 2  # this process and the spawned worker both ran tasks
    ours = sorted((str(w.message), w.category, Path(w.filename).name, w.lineno) for w in caught)
    assert ours == sorted((f"task {i}", RuntimeWarning, Path(__file__).name, WARN_LINE) for i in range(8))


def test_a_warning_category_that_cannot_travel_becomes_a_user_warning():
    class Local(UserWarning):  # defined in a function: pickle cannot find it by name
        pass

    assert _portable(Local) is UserWarning and _portable(RuntimeWarning) is RuntimeWarning
    assert _portable(pytest.PytestWarning) is pytest.PytestWarning


def _warn_then_fail(text: str) -> None:
    warnings.warn(text, RuntimeWarning, stacklevel=1)
    raise ValueError(f"failed after {text}")


def test_a_task_that_warns_then_raises_fails_alone_and_its_warning_still_arrives():
    with LocalPool(2) as pool, pytest.warns(RuntimeWarning) as caught:
        results = [r for _, r in pool.map_unordered(_warn_then_fail, [(f"task {i}",) for i in range(6)])]
    assert all(isinstance(r, TaskFailure) and r.reason.startswith("ValueError: failed after task") for r in results)
    assert sorted(str(w.message) for w in caught) == [f"task {i}" for i in range(6)]


def test_warnings_the_caller_makes_errors_fail_their_tasks_not_the_batch():
    with LocalPool(2) as pool, warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        results = [r for _, r in pool.map_unordered(_warn_and_tell_pid, [(f"task {i}",) for i in range(8)])]
    assert len(results) == 8  # every task reported: none lost with the rest of the batch
    assert sorted(r.reason for r in results if isinstance(r, TaskFailure)) == sorted(
        f"RuntimeWarning: task {i}" for i in range(8)
    )


def test_the_callers_module_filters_apply_to_a_workers_warnings():
    with LocalPool(2) as pool, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        warnings.filterwarnings("ignore", module=__name__)
        pids = [pid for _, pid in pool.map_unordered(_warn_and_tell_pid, [(f"task {i}",) for i in range(8)])]
    assert len(set(pids)) == 2 and not [w for w in caught if str(w.message).startswith("task ")]


def _warn_often(name: str, together) -> str:
    together.wait()  # every task is running before any warns
    for k in range(200):
        warnings.warn(f"{name} {k}", UserWarning, stacklevel=1)
        time.sleep(0)  # let the other tasks' threads in between
    return name


def test_tasks_on_threads_of_one_worker_each_keep_their_own_warnings():
    """A Dask worker may run several tasks at once on its threads: each task's record holds its warnings
    and no other's."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from agbr_rerun.batch import _recording_warnings

    together = threading.Barrier(4)
    with warnings.catch_warnings():  # puts back this process's warning display afterwards
        warnings.simplefilter("always")
        with ThreadPoolExecutor(4) as pool:
            done = list(pool.map(lambda name: _recording_warnings(_warn_often, name, together), "abcd"))
    for record, name in zip(done, "abcd"):
        assert record.result == name
        assert [w[0] for w in record.warnings] == [f"{name} {k}" for k in range(200)]
