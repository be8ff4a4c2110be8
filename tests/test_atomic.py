import os
import socket
import stat
import subprocess
import sys
import threading
import time

import pytest

from agbr_rerun.atomic import (
    FREE_LATER_BYTES,
    TempFileLostError,
    _freer,
    atomic_open,
    atomic_path,
    remove_leftovers,
    remove_leftovers_of,
    temp_files,
    writer_gone,
)


def test_success_renames_and_uses_umask_mode(tmp_path):
    target = tmp_path / "sub" / "out.bin"
    old = os.umask(0o022)
    try:
        with atomic_open(target) as fh:
            fh.write(b"abc")
    finally:
        os.umask(old)
    assert target.read_bytes() == b"abc"
    assert stat.S_IMODE(target.stat().st_mode) == 0o644
    assert [p.name for p in target.parent.iterdir()] == ["out.bin"]


def test_error_leaves_no_file_and_keeps_the_old_one(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash mid-write")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_temp_names_carry_their_writer(tmp_path):
    target = tmp_path / "x.mcap"
    with atomic_path(target) as tmp:
        assert tmp.name.startswith(".x.mcap.") and tmp.name.endswith(f"~{socket.gethostname()}~{os.getpid()}.tmp")
        assert temp_files(target) == [tmp] and not writer_gone(tmp)
        assert remove_leftovers(target) == [] and tmp.exists()  # this process is alive: its file stays
        tmp.write_bytes(b"data")
    assert target.read_bytes() == b"data" and temp_files(target) == []


def test_remove_leftovers_takes_only_this_outputs_files_whose_writer_is_gone(tmp_path):
    target = tmp_path / "a[1].mcap"  # glob metacharacters in the name must not widen the match
    host = socket.gethostname()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        dead = [
            tmp_path / f".a[1].mcap.x1y2~{host}~{_dead_pid()}.tmp",  # killed writer on this host
            tmp_path / ".a[1].mcap.q9~far.example.org~12.tmp",  # other host, untouched for 2 h
            tmp_path / ".a[1].mcap.zz.tmp",
        ]  # untagged (an older writer), untouched for 2 h
        alive = [
            tmp_path / f".a[1].mcap.k3~{host}~{sleeper.pid}.tmp",  # a writer still running
            tmp_path / f".a[1].mcap.k4~{host}~{os.getpid()}.tmp",  # this process (another thread)
            tmp_path / ".a[1].mcap.q8~far.example.org~12.tmp",  # other host, written just now
            tmp_path / ".a[1].mcap.zy.tmp",
        ]
        others = [
            tmp_path / ".b.mcap.q.tmp",
            tmp_path / "a[1].mcap",
            tmp_path / ".a1.mcap.q.tmp",
            tmp_path / ".a[1].mcap.x.y.tmp",
        ]  # a temp of `a[1].mcap.x`, not of `a[1].mcap`
        for p in dead + alive + others:
            p.write_bytes(b"x")
        old = time.time() - 7200
        for p in dead[1:]:
            os.utime(p, (old, old))
        assert sorted(remove_leftovers(target)) == sorted(dead)
        assert sorted(tmp_path.iterdir()) == sorted(alive + others)
    finally:
        sleeper.kill()
        sleeper.wait()
    assert remove_leftovers(target) == [alive[0]]  # gone now (and reaped)
    other = tmp_path / f".b.mcap.r5~{host}~{_dead_pid()}.tmp"
    other.write_bytes(b"x")
    assert remove_leftovers_of([target, tmp_path / "b.mcap"]) == [other]  # one folder listing for both


def test_a_temp_file_deleted_under_a_writer_is_named_in_the_error(tmp_path):
    target = tmp_path / "out.mcap"
    with pytest.raises(TempFileLostError, match="deleted by another process") as info, atomic_path(target) as tmp:
        tmp.write_bytes(b"data")
        tmp.unlink()
    assert info.value.filename == str(tmp) and not target.exists()


def test_write_back_syncs_and_reports_its_error(tmp_path):
    from agbr_rerun.atomic import WriteBack, writing_back

    path = tmp_path / "data.bin"
    with open(path, "wb") as fh:
        fh.write(b"x" * 100_000)
        fh.flush()
        back = WriteBack(fh.fileno())
        back.start()
        back.start()  # while one runs, no second one
        back.wait()
    with writing_back(path):
        path.write_bytes(b"y" * 10)
    assert path.read_bytes() == b"y" * 10
    read_end, write_end = os.pipe()  # a pipe cannot be synced: the sync's error comes out of wait()
    try:
        back = WriteBack(write_end)
        back.start()
        with pytest.raises(OSError):
            back.wait()
    finally:
        os.close(read_end)
        os.close(write_end)


@pytest.mark.parametrize("size", [FREE_LATER_BYTES, FREE_LATER_BYTES - 1])
def test_a_large_replaced_file_is_freed_after_the_rename(tmp_path, size):
    """Replacing a large file renames over a second name of it, which the freeing thread then unlinks; a small
    one is replaced (and freed) by the rename itself. Either way only the new file is left."""
    target = tmp_path / "big.bin"
    target.write_bytes(b"o" * size)
    hold = threading.Event()
    _freer().submit(hold.wait)  # the frees queue behind this until it is set
    try:
        with atomic_open(target) as fh:
            fh.write(b"new")
        assert target.read_bytes() == b"new"
        aside = temp_files(target)
        if size >= FREE_LATER_BYTES:
            assert len(aside) == 1 and aside[0].name.startswith(".big.bin.replaced_")
            assert aside[0].read_bytes() == b"o" * size and not writer_gone(aside[0])
        else:
            assert aside == []
    finally:
        hold.set()
    _freer().submit(int).result()  # one thread: every free queued before this one is done
    assert sorted(p.name for p in tmp_path.iterdir()) == ["big.bin"]


def test_a_leftover_that_cannot_be_removed_is_warned_about_and_the_write_goes_on(tmp_path):
    # an immutable file (chattr +i: not even root may unlink it) stands for one on a read-only mount or
    # another user's in a sticky folder: the cleanup warns instead of failing the batch
    import shutil

    from _mocap_fixtures import make_trial

    from agbr_rerun.convert import convert_files
    from agbr_rerun.readers import write_qualisys_3d

    src = write_qualisys_3d(make_trial(n_frames=30, bodies=False), tmp_path / "in" / "walk.tsv")
    out = tmp_path / "out"
    out.mkdir()
    stuck = out / f".walk.mcap.ab12~{socket.gethostname()}~{_dead_pid()}.tmp"
    stuck.write_bytes(b"x")
    if shutil.which("chattr") is None or subprocess.run(["chattr", "+i", str(stuck)]).returncode != 0:
        pytest.skip("chattr +i is not available here (needs root and a filesystem with the attribute)")
    try:
        with pytest.warns(UserWarning, match=r"walk\.mcap\.ab12.*a leftover temporary file not removed"):
            report = convert_files([src], out)
        assert [r.status for r in report.results] == ["converted"] and (out / "walk.mcap").is_file()
        assert stuck.exists()
    finally:
        subprocess.run(["chattr", "-i", str(stuck)])
