"""Where the batch jobs run: one task per file, results yielded as the tasks complete.

Three backends behind one interface (`Backend.map_unordered(fn, jobs)`):

- `InProcess`: this process, one task after another.
- `LocalPool(workers)`: `workers` processes at once on this machine: workers − 1 spawned ones, which stay
  up for every batch run through the pool, and this process.
- `DaskBackend`: a `dask.distributed` cluster: a `LocalCluster` it starts, or a running scheduler given by
  address or scheduler file (`dask[distributed]`, the optional extra `agbr-rerun[dask]`).

`open_backend` builds one from the command line's `--workers`, `--scheduler` and `--scheduler-file`.
A task function must be importable by name (module level) and return a small picklable result; the
backends only move it, its arguments and its result between processes. A task whose worker process dies
(SIGKILL, the out-of-memory killer, a crash in native code) is run again; one that kills its worker every
time, or raises, comes back as a `TaskFailure` in place of its result, and the other tasks complete.
The warnings a task raises in another process come back with its result and are raised again in this one
(`warnings.warn_explicit`, at the task's own source line), so the caller's filters and format apply to
them whichever backend ran the task.
"""

from __future__ import annotations

import functools
import importlib
import json
import logging
import multiprocessing
import os
import sys
import threading
import time
import uuid
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import threads
from .errors import AgbrError, warning_line

#: what `pip install` needs for the Dask backend
DASK_EXTRA = "agbr-rerun[dask]"
#: how long connecting to a running scheduler may take
CONNECT_TIMEOUT = "30s"
#: how often a spawned pool worker checks that the process which started it still runs, s
PARENT_POLL_SECONDS = 0.5


class SchedulerError(AgbrError):
    """The Dask backend was asked for but cannot be used (not installed, bad address, unreachable)."""


@dataclass(frozen=True)
class TaskFailure:
    """In place of a task's result: its worker process died every time it ran it (`worker_died`), or the
    task raised an exception it was not written to expect (a bug, MemoryError)."""

    reason: str
    worker_died: bool = False


def _died(tries: int) -> TaskFailure:
    times = "once" if tries == 1 else f"{tries} times"
    return TaskFailure(f"the worker process running it died {times} (killed, out of memory or crashed)", True)


def _raised(exc: BaseException) -> TaskFailure:
    return TaskFailure(f"{type(exc).__name__}: {exc}")


def _call(fn: Callable, job: tuple) -> Any:
    """fn(*job), with an exception the task did not handle itself returned as a TaskFailure (this is the
    boundary the batch reports failures at, so one bad file never stops the others)."""
    try:
        return fn(*job)
    except Exception as exc:  # noqa: BLE001 - every task's unexpected error is reported, not raised
        return _raised(exc)


@dataclass(frozen=True)
class _Warned:
    """A task's result, with the warnings it raised: (message, category, file, line, module) each."""

    result: Any
    warnings: tuple[tuple[str, type[Warning], str, int, str | None], ...]


#: the warnings of the task running on this thread of a worker (a list), while one is being recorded
_task_warnings = threading.local()
_show_lock = threading.Lock()
_shown_before: Callable | None = None  # `warnings.showwarning` as it was before `_record_or_show`


def _record_or_show(message, category, filename, lineno, file=None, line=None) -> None:
    """`warnings.showwarning` in a worker process: a warning raised on a thread running a task goes to that
    task's record (tasks on other threads of the worker keep theirs), any other is shown as before."""
    records = getattr(_task_warnings, "records", None)
    if records is None:
        _shown_before(message, category, filename, lineno, file, line)
    else:
        records.append((str(message), _portable(category), filename, lineno, _module_named_by(filename)))


def _recording_warnings(fn: Callable, *args: Any, raising: bool = False) -> _Warned:
    """fn(*args) in a worker process, the warnings its filters let through (the command line's -W options,
    which spawned workers inherit; an "error" filter fails the task there, as in this process) recorded
    instead of printed to the worker's own stderr: those raised on the thread running it, not on threads it
    starts. An exception fn raises comes back as a TaskFailure with the warnings before it, unless
    `raising` (Dask, which re-runs a task that raised)."""
    global _shown_before
    with _show_lock:  # once per process (again if someone put theirs in its place); never around itself
        if warnings.showwarning is not _record_or_show:
            _shown_before, warnings.showwarning = warnings.showwarning, _record_or_show
    _task_warnings.records = records = []
    try:
        result = fn(*args) if raising else _call(fn, args)
    finally:
        _task_warnings.records = None
    return _Warned(result, tuple(records))


def _module_named_by(filename: str) -> str | None:
    """The name of the imported module whose source is `filename`, None if none is."""
    for name, module in list(sys.modules.items()):
        try:
            if getattr(module, "__file__", None) == filename:
                return name
        except Exception:  # noqa: BLE001, S112 - a lazy module's __getattr__ may raise anything: not this one
            continue
    return None


def _portable(category: type[Warning]) -> type[Warning]:
    """The category itself when the caller can find it by its module and name (as pickle sends a class:
    builtin or importable), else UserWarning: a warning must never make its task's result fail to reach
    the caller."""
    found = sys.modules.get(category.__module__)
    for part in category.__qualname__.split("."):
        found = getattr(found, part, None)
    return category if found is category else UserWarning


#: which re-raised warnings this process has shown, per source file, as each module's `__warningregistry__`
#: records its own: under the default filters the same warning from the same line is shown once, as if every
#: task had run here
_REGISTRIES: dict[str, dict] = {}


def _reraised(value: Any) -> Any:
    """A worker's result in this process: its recorded warnings raised here, at their own source lines. A
    warning this process's filters turn into an error fails the task (its result a TaskFailure), not the
    batch."""
    if not isinstance(value, _Warned):
        return value
    for message, category, filename, lineno, module in value.warnings:
        try:
            warnings.warn_explicit(
                message, category, filename, lineno, module=module, registry=_REGISTRIES.setdefault(filename, {})
            )
        except Warning as exc:
            return _raised(exc)
    return value.result


def _init_worker(environ: dict[str, str], parent: int) -> None:
    os.environ.update(environ)
    warnings.formatwarning = warning_line  # a warning outside a task (an import) as the caller prints one
    threading.Thread(target=_exit_with_parent, args=(parent,), name="agbr-parent-watch", daemon=True).start()


def _exit_with_parent(parent: int) -> None:
    """End this spawned worker once the process that started it is gone (its parent process id changes):
    `concurrent.futures` workers otherwise live on as orphans when the CLI is killed (SIGKILL, OOM killer)."""
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_SECONDS)
    os._exit(1)


def _preload(modules: Sequence[str]) -> None:
    for name in modules:
        importlib.import_module(name)


class Backend:
    """Runs tasks; a context manager (closing it stops what it started)."""

    #: processes running tasks at once
    workers: int = 1
    #: whether the tasks run in this process (they may take and return objects that do not pickle)
    in_process: bool = True
    #: whether the tasks see this process's working directory (so relative paths mean the same there)
    same_cwd: bool = True

    def map_unordered(self, fn: Callable, jobs: Sequence[tuple]) -> Iterator[tuple[int, Any]]:
        """Run `fn(*jobs[i])` once for every i; yield `(i, result)` as each completes, the result being
        fn's return value or a `TaskFailure`."""
        raise NotImplementedError

    def task_path(self, path: str | os.PathLike[str]) -> str:
        """`path` as a task should be given it: as it is when the tasks share this working directory,
        absolute otherwise."""
        return str(path) if self.same_cwd else os.path.abspath(path)

    def close(self) -> None:
        """Stop what this backend started (worker processes, a local cluster)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class InProcess(Backend):
    """Every task in this process, in order."""

    def map_unordered(self, fn, jobs):
        for i, job in enumerate(jobs):
            yield i, _call(fn, job)


class LocalPool(Backend):
    """`workers` processes at once: workers − 1 spawned ones take tasks from the front of each batch and
    this process takes them from the back, so it works while the pool starts (interpreter start-up and
    imports take ~0.2–0.3 s per spawned process on an idle machine). The spawned processes are started when
    the pool is made (importing `preload`) and reused by every `map_unordered` until `close`.

    A worker that dies breaks the whole pool (`concurrent.futures`): every task in it fails, whoever's fault
    it was. Those tasks go to a fresh pool one at a time; one that kills its worker alone `retries` times
    (at least once) comes back as a TaskFailure, the others are run normally.
    """

    in_process = False

    def __init__(self, workers: int, *, retries: int = 1, preload: Sequence[str] = ()) -> None:
        if workers < 2:
            raise ValueError(f"a LocalPool needs at least 2 workers (this process and one spawned), got {workers}")
        self.workers = workers
        self.retries = max(1, retries)
        self.preload = tuple(preload)
        self._pool = self._new_pool()

    def _new_pool(self) -> ProcessPoolExecutor:
        # spawn, not fork: polars' thread pool does not survive a fork
        # each process gets its share of the cores for its threads (`threads.budget`), before any import
        pool = ProcessPoolExecutor(
            self.workers - 1,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(threads.worker_environ(self.workers), os.getpid()),
        )
        for _ in range(self.workers - 1):  # one task per process starts them all now
            pool.submit(_preload, self.preload)
        return pool

    def _replace_pool(self) -> None:
        self._pool.shutdown(wait=True)  # its workers are gone before anything is written again
        self._pool = self._new_pool()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def map_unordered(self, fn, jobs):
        jobs = list(jobs)
        spawned = self.workers - 1
        front, back = 0, len(jobs)
        inflight: dict[Future, int] = {}
        suspects: list[int] = []  # tasks that were in a pool when it broke
        deaths: dict[int, int] = {}  # task -> times its worker died while it ran alone
        solo: int | None = None  # the suspect now running alone
        broken = False

        def submit(i: int) -> bool:
            nonlocal broken
            try:
                inflight[self._pool.submit(_recording_warnings, fn, *jobs[i])] = i
            except BrokenProcessPool:  # broke since we last looked
                broken = True
            return not broken

        try:
            while front < back or inflight or suspects:
                if suspects and not inflight and submit(suspects[0]):
                    solo = suspects.pop(0)
                # two queued tasks per worker keep it busy between ours and leave at most one for the tail
                while solo is None and not suspects and front < back and len(inflight) < 2 * spawned and submit(front):
                    front += 1
                if front < back:
                    back -= 1
                    with threads.budget(threads.share(self.workers)):  # this process's share, as a worker's
                        result = _call(fn, jobs[back])
                    yield back, result
                elif inflight:
                    wait(inflight, return_when=FIRST_COMPLETED)
                done = [f for f in inflight if f.done()]
                if broken or any(isinstance(f.exception(), BrokenProcessPool) for f in done):
                    done = list(inflight)
                    wait(done)  # a broken pool fails all its futures at once
                    self._replace_pool()
                    broken = False
                for fut in done:
                    i = inflight.pop(fut)
                    exc = fut.exception()
                    if not isinstance(exc, BrokenProcessPool):
                        yield i, _reraised(fut.result()) if exc is None else _raised(exc)
                    elif i == solo:
                        deaths[i] = deaths.get(i, 0) + 1
                        if deaths[i] >= self.retries:
                            yield i, _died(deaths[i] + 1)  # + the pool it broke first
                        else:
                            suspects.insert(0, i)
                    else:
                        suspects.append(i)
                    if i == solo:
                        solo = None
        finally:
            for fut in inflight:  # an abandoned batch: do not start what it left queued
                fut.cancel()


class DaskBackend(Backend):
    """Tasks on a `dask.distributed` cluster through `client`: all submitted at once (`Client.map`, one task
    per job, `retries` re-runs of a task that raises), results taken with `as_completed`. A task running on
    a worker that dies is rescheduled by the scheduler, on another worker when there is one, until it has
    been on `distributed.scheduler.allowed-failures` + 1 dying workers (the scheduler's setting: `open_backend`
    sets it to `retries` on the LocalCluster it starts); then it comes back as a TaskFailure.

    `cluster`, when given, is closed with the client. `same_cwd`: whether the workers run on this machine in
    this working directory (a LocalCluster); paths given to tasks are made absolute otherwise.
    """

    in_process = False

    def __init__(self, client, *, retries: int = 1, cluster=None, same_cwd: bool = False) -> None:
        self.client = client
        self.cluster = cluster
        self.retries = retries
        self.same_cwd = same_cwd
        self.workers = sum(client.nthreads().values())

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def map_unordered(self, fn, jobs):
        from distributed import KilledWorker, as_completed

        jobs = list(jobs)
        if not jobs:
            return
        batch = uuid.uuid4().hex
        name = fn.__name__.strip("_").replace("_", "-")
        keys = [f"agbr-{name}-{batch}-{i}" for i in range(len(jobs))]
        columns = [list(col) for col in zip(*jobs)]
        task = functools.partial(_recording_warnings, fn, raising=True)
        if columns:
            futures = self.client.map(task, *columns, key=keys, pure=False, retries=self.retries)
        else:  # tasks without arguments
            futures = [self.client.submit(task, key=k, pure=False, retries=self.retries) for k in keys]
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            # with_results: the results come with the futures, gathered on the client's event loop (one
            # result() call per future would cost a round trip to that loop each)
            for fut, value in as_completed(futures, loop=self.client.loop, with_results=True, raise_errors=False):
                if fut.status == "finished":
                    result = _reraised(value)
                elif fut.status == "error":
                    exc = value[1]
                    result = _died(exc.allowed_failures + 1) if isinstance(exc, KilledWorker) else _raised(exc)
                else:
                    result = TaskFailure("cancelled: the scheduler lost it or was shut down")
                fut.release()
                yield index[fut.key], result
        finally:
            pending = [f for f in futures if not f.done()]
            if pending:  # an abandoned batch
                self.client.cancel(pending)


def _distributed():
    try:
        import distributed
    except ImportError as exc:
        raise SchedulerError(
            f"the Dask backend needs dask[distributed], which is not installed ({exc}); "
            f"install it with: pip install '{DASK_EXTRA}'"
        ) from None
    return distributed


#: the environment Dask's nannies give the worker processes they start, without Dask's default
#: MALLOC_TRIM_THRESHOLD_=65536: that fixed threshold turns off glibc's adaptive mmap threshold, so every
#: array over 64 KiB is a fresh mmap and page-faulted again (measured: +20-30 % CPU time and 3x the page
#: faults converting the bench's TSV files); the local pool's processes run with glibc's default
WORKER_ENVIRON = {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1}


def local_cluster(n_workers: int, *, retries: int = 1):
    """A `distributed.LocalCluster` of `n_workers` worker processes with one thread each, on 127.0.0.1, no
    dashboard. Its scheduler gives each worker one task at a time (`worker-saturation` 1.0: a task queued
    behind one that kills its worker is not blamed for the death) and fails a task after `retries` + 1
    workers died running it (`allowed-failures`). The workers start with `WORKER_ENVIRON` and without
    Dask's statistical profiler (it samples every running task's stack every 10 ms)."""
    import dask

    distributed = _distributed()
    with dask.config.set(
        {
            "distributed.scheduler.allowed-failures": retries,
            "distributed.scheduler.worker-saturation": 1.0,
            "distributed.nanny.pre-spawn-environ": WORKER_ENVIRON | threads.worker_environ(n_workers),
            "distributed.worker.profile.enabled": False,
        }
    ):
        # the scheduler's HTTP routes (health, metrics) on a free loopback port, not the shared default 8787
        return distributed.LocalCluster(
            n_workers=n_workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            silence_logs=logging.CRITICAL,
            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
        )


#: the transports of `distributed.comm` a client can reach another process by
_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")


def _is_address(address: str) -> bool:
    """Whether `address` is SCHEME://HOST:PORT (checked here: a Client given a malformed one raises, and then
    its half-built self takes a minute to give up while it is garbage-collected)."""
    scheme, sep, rest = address.partition("://")
    host, _, port = rest.rpartition(":")
    return bool(sep) and scheme in _SCHEMES and bool(host) and port.isdigit() and 0 < int(port) < 65536


def _check_scheduler_file(path: Path) -> None:
    """A scheduler file is JSON with the scheduler's "address" (Dask waits a minute for one that is not)."""
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SchedulerError(f"{path}: no such scheduler file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SchedulerError(f"{path}: not a Dask scheduler file ({exc})") from None
    address = info.get("address") if isinstance(info, dict) else None
    if not isinstance(address, str) or not _is_address(address):
        raise SchedulerError(f"{path}: not a Dask scheduler file (no scheduler address such as tcp://HOST:PORT in it)")


def open_backend(
    workers: int = 1,
    *,
    scheduler: str | None = None,
    scheduler_file: str | os.PathLike[str] | None = None,
    retries: int = 1,
    preload: Sequence[str] = (),
) -> Backend:
    """The backend the command line asks for.

    scheduler:      None (this machine: `InProcess` for 1 worker, else a `LocalPool`), "local" or "local:N"
                    (a Dask LocalCluster of N worker processes; N defaults to `workers` when > 1, else the
                    CPU count), or a running scheduler's address ("tcp://HOST:PORT").
    scheduler_file: a running scheduler's file (`dask scheduler --scheduler-file FILE`, dask-jobqueue).
    retries:        more runs of a task whose worker died (or, on Dask, that raised).
    preload:        modules the local pool's spawned processes import as they start.
    """
    if scheduler is None and scheduler_file is None:
        if workers < 1:
            raise AgbrError(f"--workers must be at least 1, got {workers}")
        return InProcess() if workers == 1 else LocalPool(workers, retries=retries, preload=preload)
    if scheduler is not None and scheduler_file is not None:
        raise SchedulerError("give --scheduler or --scheduler-file, not both")
    distributed = _distributed()
    if scheduler is not None and (scheduler == "local" or scheduler.startswith("local:")):
        count = scheduler.partition(":")[2]
        if count and not (count.isdigit() and int(count) > 0):
            raise SchedulerError(f"--scheduler {scheduler}: N in local:N must be a positive whole number")
        n = int(count) if count else (workers if workers > 1 else os.cpu_count() or 1)
        cluster = local_cluster(n, retries=retries)
        return DaskBackend(
            distributed.Client(cluster, set_as_default=False), retries=retries, cluster=cluster, same_cwd=True
        )
    if scheduler is not None and not _is_address(scheduler):
        raise SchedulerError(f"--scheduler {scheduler}: expected local, local:N or an address such as tcp://HOST:PORT")
    where = scheduler if scheduler is not None else f"the scheduler file {scheduler_file}"
    if scheduler_file is not None:
        _check_scheduler_file(Path(scheduler_file))
    try:
        client = distributed.Client(
            scheduler,
            scheduler_file=None if scheduler_file is None else str(scheduler_file),
            timeout=CONNECT_TIMEOUT,
            set_as_default=False,
        )
    except (OSError, TimeoutError, ValueError) as exc:
        raise SchedulerError(f"cannot reach the Dask scheduler at {where}: {exc}") from None
    return DaskBackend(client, retries=retries)
