import os
import stat

import pytest

from agbr_rerun.atomic import atomic_open, atomic_path, remove_leftovers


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


def test_remove_leftovers_takes_only_this_outputs_temp_files(tmp_path):
    target = tmp_path / "a[1].mcap"  # glob metacharacters in the name must not widen the match
    mine = [tmp_path / ".a[1].mcap.x1y2.tmp", tmp_path / ".a[1].mcap.zz.tmp"]
    others = [tmp_path / ".b.mcap.q.tmp", tmp_path / "a[1].mcap", tmp_path / ".a1.mcap.q.tmp"]
    for p in mine + others:
        p.write_bytes(b"x")
    assert sorted(remove_leftovers(target)) == sorted(mine)
    assert sorted(tmp_path.iterdir()) == sorted(others)
