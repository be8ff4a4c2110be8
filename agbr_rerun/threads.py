"""The threads a process gives its work that runs without the GIL (polars parsing a text block, lz4 /
zstandard / zlib on an MCAP chunk): one shared pool, and a budget of how many of them one task may keep
busy at once.

The budget is the cores this process may run on (at most `MAX_THREADS`), or `$AGBR_THREADS` when set.
A batch backend that runs several tasks on the same cores gives each task its share (`budget`), so the
tasks do not compete for cores with each other's threads. With a budget of 1 the work runs inline.
`background` runs one piece of work beside the calling thread, budget or not.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from functools import cache
from typing import Any, TypeVar

ENV_VAR = "AGBR_THREADS"
MAX_THREADS = 4
_T = TypeVar("_T")
_override: int | None = None


def cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def count() -> int:
    """Threads one task may keep busy: the `budget` in force, else `$AGBR_THREADS`, else `cores()` (≤ 4)."""
    if _override is not None:
        return _override
    env = os.environ.get(ENV_VAR, "").strip()
    if env.isdigit() and int(env) > 0:
        return min(int(env), MAX_THREADS)
    return max(1, min(MAX_THREADS, cores()))


def share(workers: int) -> int:
    """The budget of each of `workers` tasks running at once on this machine's cores: cores // workers."""
    return max(1, cores() // max(1, workers))


def worker_environ(workers: int) -> dict[str, str]:
    """The environment of a worker process started to run one of `workers` tasks at once on this machine:
    its thread budget, and polars' own thread pool sized to match (fixed when polars is imported)."""
    n = str(share(workers))
    return {ENV_VAR: n, "POLARS_MAX_THREADS": n}


@contextlib.contextmanager
def budget(n: int) -> Iterator[None]:
    """Within the block, `count()` is `n` (for the work this process does while it runs a batch)."""
    global _override
    before, _override = _override, max(1, int(n))
    try:
        yield
    finally:
        _override = before


@cache
def _pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=MAX_THREADS, thread_name_prefix="agbr")


os.register_at_fork(after_in_child=_pool.cache_clear)  # a forked child has none of the parent's threads


@cache
def _background() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=2, thread_name_prefix="agbr-background")


os.register_at_fork(after_in_child=_background.cache_clear)


def background(fn: Callable[..., _T], *args: Any) -> Future:
    """`fn(*args)` on a thread of its own whatever the budget: for one piece of work that overlaps what
    this thread does meanwhile (a source's checksum while it is parsed), not work split across cores."""
    return _background().submit(fn, *args)


def submit(fn: Callable[..., _T], *args: Any) -> Future:
    """`fn(*args)` on the shared pool, or at once in this thread when the budget is 1 (a finished Future)."""
    if count() > 1:
        return _pool().submit(fn, *args)
    done: Future = Future()
    try:
        done.set_result(fn(*args))
    except Exception as exc:  # the Future carries it to whoever asks for the result, as the pool's would
        done.set_exception(exc)
    return done


def map_ordered(fn: Callable[[Any], _T], items: Iterable[Any]) -> list[_T]:
    """[fn(x) for x in items], on up to `count()` threads at once (in order; the first error is raised)."""
    items = list(items)
    n = count()
    if n == 1 or len(items) < 2:
        return [fn(x) for x in items]
    results: list[_T] = []
    pending: list[Future] = []
    for x in items:  # at most n in flight: each holds its text block and its parse
        pending.append(_pool().submit(fn, x))
        if len(pending) >= n:
            results.append(pending.pop(0).result())
    results.extend(f.result() for f in pending)
    return results
