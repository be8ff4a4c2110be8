"""Row 4b, batch conversion: 50 Qualisys 3D TSV files → MCAP with `convert_files(workers=2)` against the same
call with `workers=1` (both `force=True`, same files, alternating). Target: ≥ 1.7× faster on 2 cores
(ratio ≤ 1/1.7 ≈ 0.59). The process-pool start-up (spawned workers import the package) is included.

Run: `python bench/bench_batch.py [--quick]` (or `make bench`).
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_memory import _write_recording  # noqa: E402
from common import side_by_side  # noqa: E402

from agbr_rerun.convert import convert_files  # noqa: E402


def run(quick: bool = False) -> list[dict]:
    n_files, seconds, n_markers = (10, 20, 20) if quick else (50, 60, 20)
    with tempfile.TemporaryDirectory(prefix="bench_batch_") as tmp:
        src = Path(tmp) / "trials"
        src.mkdir()
        files = [_write_recording(src / f"trial_{i:03d}.tsv", int(seconds * 120), n_markers, seed=i)
                 for i in range(n_files)]

        def convert(workers: int):
            report = convert_files([src], Path(tmp) / f"out{workers}", workers=workers, force=True)
            bad = [r for r in report.results if r.status != "converted"]
            assert not bad and len(report.results) == n_files, bad[:1]

        row = side_by_side(f"batch convert {n_files} TSV → MCAP, --workers 2 vs 1", lambda: convert(2),
                           lambda: convert(1), target="ratio ≤ 0.59 (≥ 1.7× faster)",
                           params={"files": n_files, "frames_per_file": int(seconds * 120), "markers": n_markers,
                                   "total_tsv_MB": round(sum(f.stat().st_size for f in files) / 1e6, 1)},
                           repeats=1 if quick else 3, peer_name="convert_files(workers=1)")
        # fixed cost of the pool: 2 one-frame files, so nearly all of it is spawning and importing workers
        tiny = Path(tmp) / "tiny"
        tiny.mkdir()
        for i in range(2):
            _write_recording(tiny / f"t{i}.tsv", 2, 2, seed=i)
        t0 = time.perf_counter()
        convert_files([tiny], Path(tmp) / "tiny_out", workers=2, force=True)
        startup = time.perf_counter() - t0
    row["params"].update({"speedup": round(1 / row["ratio"], 2), "pool_startup_s": round(startup, 3),
                          "serial_s_per_file": round(row["peer_s"] / n_files, 4)})
    return [row]


if __name__ == "__main__":
    for r in run(quick="--quick" in sys.argv):
        print(json.dumps(r))
