"""Atomic file output: write to a temporary name in the same folder, fsync, then rename.

A crash or SIGKILL mid-write leaves at most a `.<name>.<random>.tmp` file, never a file under the final
name that looks whole.
"""
from __future__ import annotations

import contextlib
import glob
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success it is renamed to `path`, on error removed."""
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    # mkstemp creates 0600; give the output the mode an ordinary open() would (0666 less the umask).
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "wb", **kwargs) -> Iterator:
    """Open a temporary file for writing; it replaces `path` only when the block ends without error."""
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as fh:
        yield fh


def remove_leftovers(path: str | os.PathLike[str]) -> list[Path]:
    """Delete the temporary files that interrupted writes to `path` left beside it; return them.

    Only for a caller that is the sole writer of `path` (e.g. a conversion about to rewrite it).
    """
    final = Path(path)
    stale = [Path(p) for p in glob.glob(os.path.join(glob.escape(str(final.parent)), f".{glob.escape(final.name)}.*.tmp"))]
    for tmp in stale:
        tmp.unlink(missing_ok=True)
    return stale
