"""Row 4b, batch conversion: 50 Qualisys 3D TSV files → MCAP (`convert_files(force=True)`, same files, calls
alternating), on the backends of `agbr_rerun.batch`:

- local pool, 2 workers (this process + 1 spawned, the pool kept open across calls) vs 1 worker (this
  process): target ≥ 1.7× faster (ratio ≤ 0.59); beside it (report) the same pool vs 1 worker kept to
  one thread as each of the pool's processes is (a spawned process started with the environment a pool
  worker gets, `AGBR_THREADS=1` and `POLARS_MAX_THREADS=1`, running the whole batch): how the pool itself
  scales, apart from the second core one worker already uses (polars' own threads, our parse batches);
- Dask LocalCluster of 2 worker processes (kept open) vs the local pool of 2 workers: target ratio ≤ 1.15.

Both sides are warmed the same way: the pool's spawned worker and the LocalCluster's workers import
`agbr_rerun.convert` before the clock starts (start-up rows), and `side_by_side` runs each side once
before timing. The LocalCluster's workers run without Dask's MALLOC_TRIM_THRESHOLD_ and profiler
(`batch.local_cluster`), so they allocate as the pool's processes do.

Beside the pool row (report), the machine's ceilings for it, in the same run: our own work with no pool
mechanics (two processes started as the pool's are, each converting half the files as one task, this
process idle) against the same 1 worker; and the peer's own work, `polars.read_csv` of the same 50 files,
through the same pool (2 workers) against this process alone (polars' threads).

Reported beside them: the same 2-vs-1 ratio when every call makes its own pool (what one `agbr convert
--workers 2` pays), the start-up of a pool and of a LocalCluster, and the per-task overhead of each
backend (no-op tasks: `os.getpid`).

Run: `python bench/bench_batch.py [--quick] [pool] [dask] [cold]` (default every row; or `make bench`).
"""

from __future__ import annotations

import importlib
import json
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_memory import _write_recording  # noqa: E402
from common import header_rows, side_by_side  # noqa: E402

from agbr_rerun import threads  # noqa: E402
from agbr_rerun.batch import DaskBackend, InProcess, LocalPool, _init_worker, local_cluster  # noqa: E402
from agbr_rerun.convert import convert_files  # noqa: E402

#: the rows: pool 2 vs 1, Dask vs pool, a new pool per call
ROWS = ("pool", "dask", "cold")


def _per_task(backend, n: int, repeats: int = 3) -> float:
    """Median seconds per no-op task over `repeats` batches of `n`."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        assert sum(1 for _ in backend.map_unordered(os.getpid, [()] * n)) == n
        times.append((time.perf_counter() - t0) / n)
    return statistics.median(times)


def _convert_all(src: str | Path, out: str | Path, n_files: int, backend=None, workers: int = 1) -> None:
    """`convert_files(force=True)` of the folder `src` into `out`; every one of its `n_files` converted
    (module level: a spawned process runs it for the one-thread row)."""
    report = convert_files([Path(src)], Path(out), workers=workers, force=True, backend=backend)
    bad = [r for r in report.results if r.status != "converted"]
    assert not bad and len(report.results) == n_files, bad[:1]


def _parse(path: str) -> int:
    """The peer's work on one file: `polars.read_csv` of its marker table → its rows (module level: the
    pool's spawned worker runs it)."""
    import polars as pl

    skip = header_rows(path)
    return pl.read_csv(path, separator="\t", skip_rows=skip, has_header=True, truncate_ragged_lines=True).height


def _started_as_pool_workers(n: int) -> ProcessPoolExecutor:
    """`n` spawned processes started as a 2-worker `LocalPool` starts its own: one thread each
    (`AGBR_THREADS` and `POLARS_MAX_THREADS`), the same initializer."""
    return ProcessPoolExecutor(
        n,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(threads.worker_environ(2), os.getpid()),
    )


def _convert_listed(files: list[str], out: str) -> None:
    """`convert_one(force=True)` of each of `files` into the folder `out`, one after another in this process
    (module level: each of the ceiling row's two processes runs it on its half of the batch)."""
    from agbr_rerun.convert import convert_one

    Path(out).mkdir(exist_ok=True)
    for f in files:
        result = convert_one(f, Path(out) / (Path(f).stem + ".mcap"), force=True)
        assert result.status == "converted", result.reason


def _parse_all(backend, files: list[Path], n_rows: int) -> None:
    rows = [r for _, r in backend.map_unordered(_parse, [(str(f),) for f in files])]
    assert rows == [n_rows] * len(files), rows[:3]


def run(quick: bool = False, only: tuple[str, ...] = ROWS) -> list[dict]:
    """The rows named in `only` (of `ROWS`)."""
    import distributed

    n_files, seconds, n_markers = (10, 20, 20) if quick else (50, 60, 20)
    repeats = 1 if quick else 3
    with tempfile.TemporaryDirectory(prefix="bench_batch_") as tmp:
        src = Path(tmp) / "trials"
        src.mkdir()
        files = [
            _write_recording(src / f"trial_{i:03d}.tsv", int(seconds * 120), n_markers, seed=i) for i in range(n_files)
        ]
        params = {
            "files": n_files,
            "frames_per_file": int(seconds * 120),
            "markers": n_markers,
            "total_tsv_MB": round(sum(f.stat().st_size for f in files) / 1e6, 1),
        }

        def convert(backend=None, workers: int = 1, out: str = "out"):
            _convert_all(src, Path(tmp) / out, n_files, backend, workers)

        def speedup_row(name: str, ours, peer, *, target: str, peer_name: str) -> dict:
            """A `side_by_side` row with its speedup (peer / ours), added to `rows`."""
            row = side_by_side(
                name, ours, peer, target=target, params=dict(params), repeats=repeats, peer_name=peer_name
            )
            row["params"]["speedup"] = round(1 / row["ratio"], 2)
            rows.append(row)
            return row

        t0 = time.perf_counter()
        pool = LocalPool(2, preload=["agbr_rerun.convert"])
        assert sum(1 for _ in pool.map_unordered(os.getpid, [()] * 4)) == 4  # every worker up
        pool_startup = time.perf_counter() - t0
        t0 = time.perf_counter()
        cluster = local_cluster(2)
        client = distributed.Client(cluster, set_as_default=False)
        client.wait_for_workers(2)
        client.run(importlib.import_module, "agbr_rerun.convert")  # as the pool's preload: start-ups compare
        dask = DaskBackend(client, cluster=cluster, same_cwd=True)
        cluster_startup = time.perf_counter() - t0
        rows: list[dict] = []
        try:
            if "pool" in only:
                row = speedup_row(
                    f"batch convert {n_files} TSV → MCAP, local pool --workers 2 vs 1 (pool kept open)",
                    lambda: convert(pool, out="pool2"),
                    lambda: convert(InProcess(), out="serial"),
                    target="ratio ≤ 0.59 (≥ 1.7× faster)",
                    peer_name="convert_files(workers=1)",
                )
                row["params"]["pool_startup_s"] = round(pool_startup, 3)
                row["params"]["serial_s_per_file"] = round(row["peer_s"] / n_files, 4)
                # diagnostic: the same pool against one worker kept to one thread as each of the pool's
                # processes is, which separates the pool's own scaling from the second core a single
                # conversion already uses; `threads.budget(1)` alone would leave polars' own pool two threads
                with _started_as_pool_workers(1) as solo:
                    speedup_row(
                        f"batch convert {n_files} TSV → MCAP, local pool --workers 2 vs 1 worker kept to one thread",
                        lambda: convert(pool, out="pool2"),
                        lambda: solo.submit(_convert_all, src, Path(tmp) / "serial1", n_files, InProcess()).result(),
                        target="report",
                        peer_name="convert_files(workers=1) in a process with AGBR_THREADS=1, POLARS_MAX_THREADS=1",
                    )
                # the ceiling for our own work: two processes started as the pool's are, each given half the
                # files as one task (no per-file scheduling, this process idle), against this process alone
                names = [str(f) for f in files]
                with _started_as_pool_workers(2) as halves:

                    def two_halves():
                        for job in [halves.submit(_convert_listed, names[k::2], f"{tmp}/half{k}") for k in (0, 1)]:
                            job.result()

                    speedup_row(
                        f"batch convert {n_files} TSV → MCAP, two processes given half the files each vs 1 worker",
                        two_halves,
                        lambda: convert(InProcess(), out="serial"),
                        target="report (the ceiling of the pool row for this work on this machine)",
                        peer_name="convert_files(workers=1)",
                    )
                # the ceiling for the peer's work: its parse alone through the same pool, against this process alone
                frames = params["frames_per_file"]
                speedup_row(
                    f"polars.read_csv of the same {n_files} files, local pool 2 workers vs this process alone",
                    lambda: _parse_all(pool, files, frames),
                    lambda: _parse_all(InProcess(), files, frames),
                    target="report (the ceiling of the pool row on this machine)",
                    peer_name="polars.read_csv, one file after another in this process (polars' own threads)",
                )
            if "dask" in only:
                row = side_by_side(
                    f"batch convert {n_files} TSV → MCAP, Dask LocalCluster 2 workers vs local pool 2",
                    lambda: convert(dask, out="dask2"),
                    lambda: convert(pool, out="pool2"),
                    target="ratio ≤ 1.15",
                    params=dict(params),
                    repeats=repeats,
                    peer_name="local pool, 2 workers (kept open)",
                )
                row["params"].update(
                    {
                        "cluster_startup_s": round(cluster_startup, 3),
                        "pool_task_ms": round(_per_task(pool, 200) * 1e3, 3),
                        "dask_task_ms": round(_per_task(dask, 1000 if not quick else 200) * 1e3, 3),
                        "extra_ms_per_file": round((row["ours_s"] - row["peer_s"]) / n_files * 1e3, 2),
                    }
                )
                rows.append(row)
            if "cold" in only:
                speedup_row(
                    f"batch convert {n_files} TSV → MCAP, --workers 2 vs 1, a new pool per call",
                    lambda: convert(workers=2, out="cold2"),
                    lambda: convert(InProcess(), out="serial"),
                    target="report",
                    peer_name="convert_files(workers=1)",
                )
        finally:
            pool.close()
            dask.close()
    for row in rows:
        row["params"]["load_average"] = [round(x, 2) for x in os.getloadavg()]
    return rows


if __name__ == "__main__":
    picked = tuple(a for a in sys.argv[1:] if a in ROWS) or ROWS
    for r in run(quick="--quick" in sys.argv, only=picked):
        print(json.dumps(r))
