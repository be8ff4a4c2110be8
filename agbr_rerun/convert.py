"""Batch conversion of mocap recordings to MCAP: folders recursively, output tree mirrors the input,
up-to-date outputs skipped (source size + SHA-256 recorded in the MCAP metadata), atomic writes,
optional process pool. A bad file is reported and never stops the batch.
"""
from __future__ import annotations

import hashlib
import multiprocessing
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from .atomic import atomic_path, remove_leftovers
from .errors import AgbrError

#: file names a folder scan picks up (explicitly named files are always tried: content decides)
MOCAP_SUFFIXES = (".tsv", ".csv", ".csv.gz", ".tsv.gz")
#: test hook: file names whose pool worker dies mid-write (see _pool_convert)
WORKER_DIES_ENV = "AGBR_TEST_WORKER_DIES"


@dataclass(frozen=True)
class FileResult:
    """Outcome for one input: status is "converted", "skipped" (output up to date) or "failed"."""

    source: str
    output: str
    status: str
    reason: str = ""
    seconds: float = 0.0


@dataclass
class ConversionReport:
    results: list[FileResult] = field(default_factory=list)

    def by_status(self, status: str) -> list[FileResult]:
        return [r for r in self.results if r.status == status]

    @property
    def converted(self) -> list[FileResult]:
        return self.by_status("converted")

    @property
    def skipped(self) -> list[FileResult]:
        return self.by_status("skipped")

    @property
    def failed(self) -> list[FileResult]:
        return self.by_status("failed")

    @property
    def ok(self) -> bool:
        return not self.failed


def _stem(name: str) -> str:
    for suffix in sorted(MOCAP_SUFFIXES + (".gz", ".txt"), key=len, reverse=True):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


def plan(inputs: Iterable[str | Path], out_dir: str | Path) -> list[tuple[Path, Path]]:
    """(source, output) pairs. A folder contributes its mocap files recursively under `out_dir/<folder
    name>/...`; a file goes to `out_dir/<stem>.mcap`. In a folder, `X_6D.tsv` beside `X.tsv` (or `X_3D.tsv`)
    is not converted on its own: the 3D reader attaches its bodies to that file's MCAP."""
    out_dir = Path(out_dir)
    pairs: list[tuple[Path, Path]] = []
    for item in map(Path, inputs):
        if item.is_dir():
            for src in sorted(p for p in item.rglob("*") if p.is_file()):
                rel = src.relative_to(item)
                if any(part.startswith(".") for part in rel.parts) or not src.name.lower().endswith(MOCAP_SUFFIXES):
                    continue
                if src.name.endswith("_6D.tsv") and any(
                        src.with_name(src.name[: -len("_6D.tsv")] + s).is_file() for s in (".tsv", "_3D.tsv")):
                    continue
                pairs.append((src, out_dir / item.resolve().name / rel.parent / (_stem(src.name) + ".mcap")))
        else:
            pairs.append((item, out_dir / (_stem(item.name) + ".mcap")))
    return pairs


def _sha256(path: Path) -> str:
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def source_fingerprint(path: str | Path) -> dict[str, str]:
    """{"source_size", "source_sha256"} of a file (streamed), plus "sibling_6d_sha256" when a Qualisys
    `X.tsv` has an `X_6D.tsv` whose bodies the reader attaches."""
    path = Path(path)
    out = {"source_size": str(path.stat().st_size), "source_sha256": _sha256(path)}
    from .readers.qualisys import twin_6d

    sibling = twin_6d(path) if path.suffix == ".tsv" else None
    if sibling is not None:
        out["sibling_6d_sha256"] = _sha256(sibling)
    return out


def is_up_to_date(source: str | Path, output: str | Path, fingerprint: dict[str, str] | None = None) -> bool:
    """True when `output` is a complete MCAP recording this exact source (size and hashes) and layout."""
    from .mcap_io import LAYOUT_VERSION, read_mcap_metadata

    if not Path(output).is_file():
        return False
    try:
        meta = read_mcap_metadata(output)
    except AgbrError:
        return False  # damaged or foreign: convert again
    if meta.get("source_size") != str(Path(source).stat().st_size) or meta.get("layout_version") != LAYOUT_VERSION:
        return False
    fingerprint = fingerprint or source_fingerprint(source)
    return all(meta.get(k) == v for k, v in fingerprint.items()) and (
        "sibling_6d_sha256" in fingerprint or "sibling_6d_sha256" not in meta)


def convert_one(source: str | Path, output: str | Path, force: bool = False, compression: str = "lz4") -> FileResult:
    """Convert one file (in this process). Reader and file-system errors become a "failed" result."""
    from ._version import __version__
    from .mcap_io import write_mcap
    from .readers import read_trial

    t0 = time.perf_counter()
    try:
        remove_leftovers(output)  # temp files of an earlier conversion that was killed mid-write
        fingerprint = source_fingerprint(source)
        if not force and is_up_to_date(source, output, fingerprint):
            return FileResult(str(source), str(output), "skipped", "up to date", time.perf_counter() - t0)
        trial = read_trial(source)
        write_mcap(trial, output, {**fingerprint, "source_path": str(source), "converter": f"agbr-rerun {__version__}"},
                   compression=compression)
    except AgbrError as exc:
        return FileResult(str(source), str(output), "failed", str(exc), time.perf_counter() - t0)
    except OSError as exc:
        return FileResult(str(source), str(output), "failed", f"{source}: {exc.strerror or exc}", time.perf_counter() - t0)
    return FileResult(str(source), str(output), "converted", "", time.perf_counter() - t0)


def convert_files(
    inputs: Iterable[str | Path],
    out_dir: str | Path,
    workers: int = 1,
    force: bool = False,
    progress: Callable[[int, int, FileResult | None], None] | None = None,
    compression: str = "lz4",
) -> ConversionReport:
    """Convert files and folders to MCAP under `out_dir`; `progress(done, total, result)` after each file
    (first called with result None once the plan is known). Outputs are written atomically.
    workers: processes converting at once, this one included (workers − 1 are spawned).
    compression: MCAP chunk compression, "lz4" (default), "zstd" (smallest, slowest) or "none"."""
    pairs = plan(inputs, out_dir)
    report = ConversionReport()
    seen: dict[Path, Path] = {}
    jobs = []
    for src, out in pairs:
        if out in seen:
            report.results.append(FileResult(str(src), str(out), "failed", f"output name collides with {seen[out]}"))
        else:
            seen[out] = src
            jobs.append((src, out))
    total = len(pairs)
    notify = progress or (lambda *_: None)
    notify(len(report.results), total, None)
    if workers <= 1 or len(jobs) <= 1:
        for src, out in jobs:
            report.results.append(convert_one(src, out, force, compression))
            notify(len(report.results), total, report.results[-1])
    else:
        _convert_in_pool(jobs, workers, force, compression, report, lambda r: notify(len(report.results), total, r))
    order = {str(src): i for i, (src, _out) in enumerate(pairs)}
    report.results.sort(key=lambda r: order.get(r.source, len(order)))
    return report


def _pool_convert(source: Path, output: Path, force: bool, compression: str) -> FileResult:
    """convert_one as a pool job. Test hook: a worker whose source file name is listed (comma-separated) in
    the environment variable AGBR_TEST_WORKER_DIES dies halfway through writing its output, as a SIGKILL or
    the out-of-memory killer would end it. Only pool jobs read it, so this process never obeys it."""
    if Path(source).name in os.environ.get(WORKER_DIES_ENV, "").split(","):
        with atomic_path(output) as tmp:
            tmp.write_bytes(b"partial")
            os._exit(70)
    return convert_one(source, output, force, compression)


def _convert_in_pool(jobs, workers: int, force: bool, compression: str, report: ConversionReport, notify) -> None:
    """`workers` processes at once: workers − 1 spawned ones take jobs from the front, this process takes
    them from the back, so it works while the pool starts (~0.3–0.6 s of interpreter start-up and imports
    per spawned worker, against ~70 ms of work per 60 s recording).

    A worker that dies (killed, out of memory, a crash) breaks the whole pool: every job in it fails with
    BrokenProcessPool, whoever's fault it was. Those jobs go to a fresh pool one at a time; one that kills
    its worker alone is reported failed (its temp files removed), the others are converted."""
    front, back, broken = 0, len(jobs), False
    inflight: dict = {}  # future -> job index
    suspects: list[int] = []  # jobs that were in a pool when it broke
    solo = None  # the suspect now running alone
    # spawn, not fork: polars' thread pool does not survive a fork
    new_pool = partial(ProcessPoolExecutor, workers - 1, mp_context=multiprocessing.get_context("spawn"))
    pool = new_pool()

    def record(result: FileResult) -> None:
        report.results.append(result)
        notify(result)

    def submit(i: int) -> bool:
        nonlocal broken
        try:
            inflight[pool.submit(_pool_convert, *jobs[i], force, compression)] = i
        except BrokenProcessPool:  # broke since we last looked
            broken = True
        return not broken

    try:
        while front < back or inflight or suspects:
            if suspects and not inflight and submit(suspects[0]):
                solo = suspects.pop(0)
            # two queued jobs per worker keep it busy between ours and leave at most one for the tail
            while solo is None and not suspects and front < back and len(inflight) < 2 * (workers - 1) \
                    and submit(front):
                front += 1
            if front < back:
                back -= 1
                record(convert_one(*jobs[back], force, compression))
            elif inflight:
                wait(inflight, return_when=FIRST_COMPLETED)
            done = [f for f in inflight if f.done()]
            if broken or any(isinstance(f.exception(), BrokenProcessPool) for f in done):
                done = list(inflight)
                wait(done)  # a broken pool fails all its futures at once
                pool.shutdown(wait=True)  # its workers are gone before anything is written again
                pool, broken = new_pool(), False
            for fut in done:
                i = inflight.pop(fut)
                if not isinstance(fut.exception(), BrokenProcessPool):
                    record(fut.result())
                elif i == solo:
                    src, out = jobs[i]
                    remove_leftovers(out)
                    record(FileResult(str(src), str(out), "failed", f"{src}: the worker process converting it "
                                      "died (killed, out of memory or crashed), also when converting it alone"))
                else:
                    suspects.append(i)
                if i == solo:
                    solo = None
    finally:
        pool.shutdown(wait=True)


def report_table(report: ConversionReport, max_rows: int = 30):
    """A rich Table: one row per file (only the failed ones, with their reason, beyond `max_rows` files)
    and the counts as caption."""
    from rich.table import Table

    table = Table(title="agbr convert", show_lines=False)
    for col in ("status", "file", "output / reason"):
        table.add_column(col, overflow="fold")
    style = {"converted": "green", "skipped": "cyan", "failed": "red"}
    rows = report.results if len(report.results) <= max_rows else report.failed
    for r in rows:
        table.add_row(f"[{style[r.status]}]{r.status}[/]", r.source, r.reason if r.status == "failed" else r.output)
    table.caption = (f"{len(report.converted)} converted, {len(report.skipped)} skipped, "
                     f"{len(report.failed)} failed")
    return table
