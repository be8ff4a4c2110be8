"""Atomic file output: write to a temporary name in the same folder, fsync, then rename.

A crash or SIGKILL mid-write leaves at most a `.<name>.<random>~<host>~<pid>.tmp` file, never a file
under the final name that looks whole. The temporary name carries its writer (host name and process id),
so a later writer deletes only the leftovers of writers that are gone (`remove_leftovers`), never the
file another process is still writing: any number of processes may write the same output at once, and the
last rename wins with a complete file.

A large file that a write replaces is freed after the rename, on a thread: the rename only drops one of
its two names, and the blocks are freed by unlinking the other (`FREE_LATER_BYTES`).
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import secrets
import socket
import stat
import tempfile
import threading
import time
import warnings
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from functools import cache
from pathlib import Path

#: a temporary file whose writer runs on another host (so cannot be asked whether it is alive) counts as
#: abandoned once it has not been modified for this long, s
STALE_SECONDS = 3600.0

#: a file at least this large that a write replaces is freed on a thread after the rename: where the
#: filesystem discards freed blocks at once (ext4 mounted with `discard`, as many cloud disks are), freeing
#: takes ~0.8 ms per MB (45 ms for 56 MB here, 4 ms of it CPU), which the write need not wait for
FREE_LATER_BYTES = 1 << 20

_TMP_SUFFIX = ".tmp"
#: a temporary name: `.<name>.`, mkstemp's random part ([a-z0-9_]), then the writer's tag (absent in names
#: written before writers were tagged)
_TEMP = re.compile(r"\.(?P<name>.+)\.[a-z0-9_]+(?:~[A-Za-z0-9._-]+~\d+)?\.tmp")
_WRITER = re.compile(r"\.[a-z0-9_]+~(?P<host>[A-Za-z0-9._-]+)~(?P<pid>\d+)\.tmp$")


class TempFileLostError(FileNotFoundError):
    """The temporary file of an atomic write vanished before it could be renamed into place."""


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", socket.gethostname()) or "localhost"


def _writer_tag() -> str:
    return f"~{_host()}~{os.getpid()}"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success it is renamed to `path`, on error removed."""
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=_writer_tag() + _TMP_SUFFIX, dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    # mkstemp creates 0600; give the output the mode an ordinary open() would (0666 less the umask).
    umask = os.umask(0)
    os.umask(umask)
    try:
        os.chmod(tmp, 0o666 & ~umask)
        yield tmp
        aside = None
        try:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            aside = _set_aside(final)
            os.replace(tmp, final)
        except FileNotFoundError as exc:
            _unlink_quietly(aside)
            if tmp.exists() or not final.parent.is_dir():
                raise
            raise TempFileLostError(
                errno.ENOENT,
                f"{final}: its temporary file {tmp.name} was deleted by another "
                "process before this write could be renamed into place",
                str(tmp),
            ) from exc
        except BaseException:
            _unlink_quietly(aside)
            raise
        if aside is not None:
            _freer().submit(_unlink_quietly, aside)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _set_aside(final: Path) -> Path | None:
    """A second name (a hard link, named as this writer's temporary file) for the regular file `final` names
    now when it is at least `FREE_LATER_BYTES`, so that replacing `final` frees nothing; None otherwise (no
    file, a small one, or a filesystem without hard links)."""
    try:
        st = os.lstat(final)
        if not stat.S_ISREG(st.st_mode) or st.st_size < FREE_LATER_BYTES:
            return None
        aside = final.with_name(f".{final.name}.replaced_{secrets.token_hex(4)}{_writer_tag()}{_TMP_SUFFIX}")
        os.link(final, aside, follow_symlinks=False)
    except OSError:
        return None
    return aside


def _unlink_quietly(path: Path | None) -> None:
    """Remove a set-aside name; one that cannot be removed now is a leftover of this writer, which
    `remove_leftovers` deletes once this process has ended."""
    if path is not None:
        try:
            path.unlink(missing_ok=True)
        except OSError:
            pass


@cache
def _freer() -> ThreadPoolExecutor:
    """The thread that frees replaced files (joined when the interpreter exits, so none is left behind)."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix="agbr-free")


os.register_at_fork(after_in_child=_freer.cache_clear)  # a forked child has none of the parent's threads


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "wb", **kwargs) -> Iterator:
    """Open a temporary file for writing; it replaces `path` only when the block ends without error."""
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as fh:
        yield fh


class WriteBack:
    """Has the OS write an open file's data to the disk (`fdatasync`, on a thread) while its writer goes on,
    so the fsync that ends an atomic write waits only for what was written since. One sync at a time.
    `wait` joins it and raises its error: an error one fdatasync saw need not be reported to a later fsync."""

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._thread: threading.Thread | None = None
        self._error: OSError | None = None

    def start(self) -> None:
        """Start a sync of what is written so far, unless one is still running."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._thread = threading.Thread(target=self._sync, name="agbr-writeback", daemon=True)
        self._thread.start()

    def _sync(self) -> None:
        try:
            getattr(os, "fdatasync", os.fsync)(self._fd)  # macOS has no fdatasync
        except OSError as exc:
            self._error = self._error or exc

    def wait(self) -> None:
        """Wait for the sync running (if any); raise the first error a sync met."""
        if self._thread is not None:
            self._thread.join()
        if self._error is not None:
            raise self._error


@contextlib.contextmanager
def writing_back(path: str | os.PathLike[str]) -> Iterator[None]:
    """A `WriteBack` of the file at `path` started on entry and waited for on exit, for a file another
    writer (a library's file sink) is finishing inside the block."""
    fd = os.open(path, os.O_RDONLY)
    back = WriteBack(fd)
    back.start()
    try:
        yield
    finally:
        try:
            back.wait()
        finally:
            os.close(fd)  # never under a running sync


def _pid_alive(pid: int) -> bool:
    """Whether process `pid` of this host runs (a zombie, dead but not yet reaped, does not)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            return fh.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except (OSError, IndexError):  # no /proc (not Linux), or it ended just now
        return True


def temp_files(path: str | os.PathLike[str]) -> list[Path]:
    """The temporary files of atomic writes to `path` that exist beside it now (finished or not)."""
    return _temp_files_of([path])


def _temp_files_of(paths: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """The temporary files of atomic writes to any of `paths`, listing each folder once."""
    names: dict[Path, set[str]] = {}
    for p in map(Path, paths):
        names.setdefault(p.parent, set()).add(p.name)
    found = []
    for folder, wanted in names.items():
        try:
            entries = os.scandir(folder)
        except (FileNotFoundError, NotADirectoryError):
            continue
        with entries:
            for entry in entries:
                m = _TEMP.fullmatch(entry.name)
                if m is not None and m["name"] in wanted:
                    found.append(folder / entry.name)
    return sorted(found)


def writer_gone(tmp: str | os.PathLike[str], *, stale_seconds: float = STALE_SECONDS) -> bool:
    """Whether the process that wrote temporary file `tmp` has ended: for a writer on this host, its
    process id no longer runs; for one on another host (or an untagged name), the file has not been
    modified for `stale_seconds`."""
    tmp = Path(tmp)
    m = _WRITER.search(tmp.name)
    if m is not None and m["host"] == _host():
        return not _pid_alive(int(m["pid"]))
    try:
        return time.time() - tmp.stat().st_mtime > stale_seconds
    except FileNotFoundError:
        return True


def remove_leftovers(path: str | os.PathLike[str], *, stale_seconds: float = STALE_SECONDS) -> list[Path]:
    """Delete the temporary files that interrupted writes to `path` left beside it; return them.

    Only files whose writer is gone (`writer_gone`) are deleted, so this is safe while other processes
    write `path` at the same time.
    """
    return remove_leftovers_of([path], stale_seconds=stale_seconds)


def remove_leftovers_of(paths: Iterable[str | os.PathLike[str]], *, stale_seconds: float = STALE_SECONDS) -> list[Path]:
    """`remove_leftovers` for many outputs, listing each of their folders once (a batch's outputs share a
    few folders: one listing per folder instead of one per file keeps a 10 000-file folder cheap)."""
    removed = []
    for tmp in _temp_files_of(paths):
        if writer_gone(tmp, stale_seconds=stale_seconds):
            try:
                tmp.unlink(missing_ok=True)
            except OSError as exc:  # a read-only folder, another user's file: left, the batch goes on
                warnings.warn(f"{tmp}: a leftover temporary file not removed ({exc.strerror or exc})", stacklevel=2)
                continue
            removed.append(tmp)
    return removed
