"""Batch conversion of mocap recordings to MCAP: folders recursively, output tree mirrors the input,
up-to-date outputs skipped (source size + SHA-256 recorded in the MCAP metadata), atomic writes, one task
per file on a `batch` backend (this process, a local pool, Dask). A bad file is reported and never stops
the batch.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

from isal.isal_zlib import crc32  # zlib's CRC-32, several times faster (ISA-L)

from . import threads
from .atomic import remove_leftovers, remove_leftovers_of
from .batch import Backend, TaskFailure, open_backend
from .errors import AgbrError

#: file names a folder scan picks up (explicitly named files are always tried: content decides)
# suffixes a folder scan takes (the content, not the suffix, decides the reader); .txt is left out (notes,
# force tables): name such marker tables on the command line
MOCAP_SUFFIXES = (".tsv", ".csv", ".csv.gz", ".tsv.gz", ".c3d", ".trc")
#: threads checking outputs against their sources (reading metadata, checksumming sources) before submission
UP_TO_DATE_THREADS = 4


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
                    src.with_name(src.name[: -len("_6D.tsv")] + s).is_file() for s in (".tsv", "_3D.tsv")
                ):
                    continue
                pairs.append((src, out_dir / item.resolve().name / rel.parent / (_stem(src.name) + ".mcap")))
        else:
            pairs.append((item, out_dir / (_stem(item.name) + ".mcap")))
    return pairs


def _crc32(path: Path) -> str:
    """CRC-32 of the file's bytes (8 hex digits), streamed through one reused 1 MiB buffer."""
    crc, buf = 0, bytearray(1 << 20)
    view = memoryview(buf)
    with open(path, "rb", buffering=0) as fh:
        while n := fh.readinto(buf):
            crc = crc32(view[:n], crc)
    return f"{crc:08x}"


def source_fingerprint(path: str | Path) -> dict[str, str]:
    """{"source_size", "source_crc32"} of a file, plus "sibling_6d_crc32" when a Qualisys `X.tsv` has an
    `X_6D.tsv` whose bodies the reader attaches.

    A change detector, not a signature: size and CRC-32 together tell an edited or re-exported file from
    the one converted (a changed file of the same size passes with odds 2^-32). Measured on a 52 MB export:
    CRC-32 15 ms (ISA-L; zlib's 47 ms), SHA-256 351 ms (as long as parsing the file)."""
    path = Path(path)
    out = {"source_size": str(path.stat().st_size), "source_crc32": _crc32(path)}
    from .readers.qualisys import twin_6d

    sibling = twin_6d(path) if path.suffix == ".tsv" else None
    if sibling is not None:
        out["sibling_6d_crc32"] = _crc32(sibling)
    return out


def options_fingerprint(read_options: dict | None) -> dict[str, str]:
    """{"read_options": canonical JSON} of the reader options a conversion used (none: {}), so a file
    converted with other options (e.g. units) is not taken as up to date."""
    return {"read_options": json.dumps(read_options, sort_keys=True)} if read_options else {}


def is_up_to_date(
    source: str | Path,
    output: str | Path,
    fingerprint: dict[str, str] | None = None,
    read_options: dict | None = None,
    compression: str | None = None,
) -> bool:
    """True when `output` is a complete MCAP recording this exact source (size and hashes) and layout, read
    with `read_options` and (when given) written with `compression`."""
    from .mcap_io import LAYOUT_VERSION, read_mcap_head

    if not Path(output).is_file():
        return False
    try:
        meta, written_with = read_mcap_head(output)
    except AgbrError:
        return False  # damaged or foreign: convert again
    if meta.get("source_size") != str(Path(source).stat().st_size) or meta.get("layout_version") != LAYOUT_VERSION:
        return False
    fingerprint = (fingerprint or source_fingerprint(source)) | options_fingerprint(read_options)
    same = all(meta.get(k) == v for k, v in fingerprint.items()) and all(
        key in fingerprint or key not in meta for key in ("sibling_6d_crc32", "read_options")
    )
    # a file of no frames has no chunks, so no compression to differ
    return same and (compression is None or written_with in (compression, None))


def convert_one(source: str | Path, output: str | Path, force: bool = False, compression: str = "lz4") -> FileResult:
    """Convert one file (in this process) unless its output is up to date. Reader and file-system errors
    become a "failed" result."""
    t0 = time.perf_counter()
    if not force and _up_to_date(source, output, compression=compression):
        return FileResult(str(source), str(output), "skipped", "up to date", time.perf_counter() - t0)
    remove_leftovers(output)
    return convert_task(str(source), str(output), str(source), compression)


def _up_to_date(
    source: str | Path, output: str | Path, read_options: dict | None = None, compression: str | None = None
) -> bool:
    try:
        return is_up_to_date(source, output, read_options=read_options, compression=compression)
    except OSError:  # the source is missing or unreadable: the conversion reports it
        return False


def convert_task(
    source: str, output: str, source_label: str, compression: str = "lz4", read_options: dict | None = None
) -> FileResult:
    """Convert `source` to `output` (the batch task, run by a worker): read (with `read_options` for
    `read_trial`, e.g. units), write atomically. `source_label` is the source as the user named it
    (recorded as `source_path`, so every backend writes the same bytes)."""
    from ._version import __version__
    from .mcap_io import write_mcap
    from .readers import read_trial

    t0 = time.perf_counter()

    def failed(reason: str) -> FileResult:
        return FileResult(source_label, output, "failed", reason, time.perf_counter() - t0)

    try:
        if not Path(source).is_file() and Path(source).exists():
            return failed(
                f"{source_label}: not a regular file (a pipe?): convert reads a source twice, to checksum it "
                "and to parse it; save it to a file first"
            )
        hashing = threads.background(source_fingerprint, source)  # while it is parsed (ISA-L frees the GIL)
        try:
            trial = read_trial(source, **(read_options or {}))
        finally:  # the fingerprint's error first, as when it ran before the parse
            fingerprint = hashing.result() | options_fingerprint(read_options)
    except AgbrError as exc:
        return failed(str(exc))
    except OSError as exc:
        return failed(f"{exc.filename or source}: {exc.strerror or exc}")
    try:
        meta = {**fingerprint, "source_path": source_label, "converter": f"agbr-rerun {__version__}"}
        write_mcap(trial, output, meta, compression=compression)
    except AgbrError as exc:
        return failed(str(exc))
    except OSError as exc:
        return failed(f"writing {output}: {exc.strerror or exc}")
    return FileResult(source_label, output, "converted", "", time.perf_counter() - t0)


def convert_files(
    inputs: Iterable[str | Path],
    out_dir: str | Path,
    workers: int = 1,
    force: bool = False,
    progress: Callable[[int, int, FileResult | None], None] | None = None,
    compression: str = "lz4",
    *,
    backend: Backend | None = None,
    retries: int = 1,
    read_options: dict | None = None,
) -> ConversionReport:
    """Convert files and folders to MCAP under `out_dir`; `progress(done, total, result)` after each file
    (first called with result None once the plan is known). Outputs are written atomically; up-to-date
    ones are skipped (checked here, before any task is submitted) unless `force`.

    workers:     processes converting at once on this machine, this one included (workers − 1 are spawned);
                 ignored when `backend` is given.
    compression: MCAP chunk compression, "lz4" (default), "zstd" (smallest, slowest) or "none".
    backend:     where the conversions run (`agbr_rerun.batch`: a LocalPool kept for several batches, a Dask
                 cluster); by default this process, or a LocalPool of `workers` made for this call.
    retries:     more runs of a file whose worker process died, for the backend made here.
    read_options: options for `read_trial` (units, merge_6d, ...), recorded in each output's metadata.
    """
    if backend is None and workers < 1:  # before the folders are listed and the sources checksummed
        raise AgbrError(f"--workers must be at least 1, got {workers}")
    pairs = plan(inputs, out_dir)
    report = ConversionReport()
    seen: dict[Path, Path] = {}
    jobs = []
    for src, out in pairs:
        if out in seen and os.path.realpath(src) == os.path.realpath(seen[out]):
            continue  # the same file named twice: converted once
        if out in seen:
            report.results.append(FileResult(str(src), str(out), "failed", f"output name collides with {seen[out]}"))
        else:
            seen[out] = src
            jobs.append((src, out))
    total = len(jobs) + len(report.results)
    notify = progress or (lambda *_: None)
    notify(len(report.results), total, None)

    def record(result: FileResult) -> None:
        report.results.append(result)
        notify(len(report.results), total, result)

    todo = jobs
    if not force and jobs:
        todo = []
        with ThreadPoolExecutor(min(UP_TO_DATE_THREADS, len(jobs))) as checkers:  # checksumming frees the GIL
            checks = checkers.map(lambda j: _timed_check(*j, read_options, compression), jobs)
            for (src, out), (fresh, seconds) in zip(jobs, checks):
                if fresh:
                    record(FileResult(str(src), str(out), "skipped", "up to date", seconds))
                else:
                    todo.append((src, out))
    own = backend is None
    if own:
        backend = open_backend(min(workers, len(todo)) or 1, retries=retries, preload=(__name__,))
    try:
        tasks = [
            (backend.task_path(src), backend.task_path(out), str(src), compression, read_options) for src, out in todo
        ]
        for i, result in backend.map_unordered(convert_task, tasks):
            src, out = todo[i]
            if isinstance(result, TaskFailure):
                result = FileResult(str(src), str(out), "failed", f"{src}: {result.reason}")
            else:
                result = replace(result, source=str(src), output=str(out))
            record(result)
    finally:
        if own:
            backend.close()
        # the temporary files of writers that are gone (workers that died in this run, killed earlier runs),
        # one listing per folder
        remove_leftovers_of(out for _src, out in jobs)
    order = {str(src): i for i, (src, _out) in enumerate(pairs)}
    report.results.sort(key=lambda r: order.get(r.source, len(order)))
    return report


def _timed_check(src: Path, out: Path, read_options: dict | None, compression: str) -> tuple[bool, float]:
    t0 = time.perf_counter()
    return _up_to_date(src, out, read_options, compression), time.perf_counter() - t0


def report_table(report: ConversionReport, max_rows: int = 30):
    """A rich Table: one row per file (only the failed ones, with their reason, beyond `max_rows` files)
    and the counts as caption."""
    from rich.table import Table
    from rich.text import Text

    table = Table(title="agbr convert", show_lines=False)
    for col in ("status", "file", "output / reason"):
        table.add_column(col, overflow="fold")
    style = {"converted": "green", "skipped": "cyan", "failed": "red"}
    rows = report.results if len(report.results) <= max_rows else report.failed
    for r in rows:
        # names and reasons as text, not markup: a file may be called "[b]walk.tsv"
        table.add_row(
            Text(r.status, style=style[r.status]), Text(r.source), Text(r.reason if r.status == "failed" else r.output)
        )
    table.caption = f"{len(report.converted)} converted, {len(report.skipped)} skipped, {len(report.failed)} failed"
    return table
