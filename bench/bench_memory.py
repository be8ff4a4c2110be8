"""Row 6, memory: peak RSS of converting a one-hour, 50-marker, 120 Hz Qualisys 3D TSV (432 000 frames) to
MCAP, against the size of its decoded float64 marker array. Target: peak RSS ≤ 3× that array.

The conversion runs in a fresh process (`convert_one`, no workers) that reports its own high-water mark
(`VmHWM`), so the benchmark's own arrays do not count; the import baseline is reported beside it.
Run: `python bench/bench_memory.py [--quick]` (or `make bench`).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from agbr_rerun.readers import write_qualisys_3d
from agbr_rerun.trial import Trial

# VmHWM, not ru_maxrss: Linux carries ru_maxrss over fork/exec from the parent (this benchmark's own arrays)
_CHILD = """
import json, sys, time
from agbr_rerun.convert import convert_one
hwm = lambda: int(next(l for l in open("/proc/self/status") if l.startswith("VmHWM")).split()[1])
base = hwm()
t0 = time.perf_counter()
r = convert_one(sys.argv[1], sys.argv[2], force=True)
dt = time.perf_counter() - t0
print(json.dumps({"status": r.status, "reason": r.reason, "seconds": dt, "baseline_kb": base, "peak_kb": hwm()}))
"""


def _write_recording(path: Path, n_frames: int, n_markers: int, seed: int = 0) -> Path:
    """Markers on smooth loops (m) with 1 mm noise and 2 % gaps, written as a Qualisys 3D TSV."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / 120.0
    centre = rng.uniform(-1, 1, (1, n_markers, 3))
    phase = rng.uniform(0, 2 * np.pi, (1, n_markers, 1))
    markers = centre + 0.1 * np.sin(2 * np.pi * 1.5 * t[:, None, None] + phase)
    markers += rng.normal(0, 1e-3, markers.shape)
    markers[rng.random((n_frames, n_markers)) < 0.02] = np.nan
    return write_qualisys_3d(Trial(t, markers, [f"New {i:04d}" for i in range(n_markers)], 120.0), path)


def run(quick: bool = False) -> list[dict]:
    minutes, n_markers = (10, 50) if quick else (60, 50)
    n_frames = minutes * 60 * 120
    array_bytes = n_frames * n_markers * 3 * 8
    with tempfile.TemporaryDirectory(prefix="bench_memory_") as tmp:
        tsv = _write_recording(Path(tmp) / "hour.tsv", n_frames, n_markers)
        out = subprocess.run(
            [sys.executable, "-c", _CHILD, str(tsv), str(Path(tmp) / "hour.mcap")],
            capture_output=True,
            text=True,
            check=True,
        )
        m = json.loads(out.stdout.strip().splitlines()[-1])
        if m["status"] != "converted":
            raise RuntimeError(f"bench_memory: conversion failed: {m['reason']}")
        tsv_mb, mcap_mb = tsv.stat().st_size / 1e6, (Path(tmp) / "hour.mcap").stat().st_size / 1e6
    peak = m["peak_kb"] * 1024
    return [
        {
            "name": f"memory: convert {minutes} min × {n_markers} markers TSV → MCAP, peak RSS / float64 array",
            "ours_s": m["seconds"],
            "peer_s": None,
            "ratio": peak / array_bytes,
            "target": "ratio ≤ 3 (peak RSS ≤ 3× decoded float64 array)",
            "peer": "decoded float64 array size",
            "params": {
                "frames": n_frames,
                "markers": n_markers,
                "array_MB": round(array_bytes / 1e6, 1),
                "peak_rss_MB": round(peak / 1e6, 1),
                "import_baseline_MB": round(m["baseline_kb"] * 1024 / 1e6, 1),
                "peak_above_baseline_MB": round((m["peak_kb"] - m["baseline_kb"]) * 1024 / 1e6, 1),
                "tsv_MB": round(tsv_mb, 1),
                "mcap_MB": round(mcap_mb, 1),
            },
        }
    ]


if __name__ == "__main__":
    for r in run(quick="--quick" in sys.argv):
        print(json.dumps(r))
