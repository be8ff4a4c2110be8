"""Row 7, end to end: `agbr demo` (shipped recordings → MCAP, four models fitted and evaluated, annotated
.rrd files, summary.json) wall time and peak RSS, run as the user runs it, in a fresh process.

Peak RSS is the largest single process (the demo or one of its conversion workers: `ru_maxrss` of the
children), read by a small wrapper process so nothing else this benchmark ran counts.
Run: `python bench/bench_demo.py [--quick]` (or `make bench`).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

_WRAPPER = """
import json, resource, subprocess, sys, time
t0 = time.perf_counter()
proc = subprocess.run(sys.argv[1:], capture_output=True, text=True)
dt = time.perf_counter() - t0
print(json.dumps({"rc": proc.returncode, "seconds": dt, "stderr": proc.stderr[-2000:],
                  "peak_kb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}))
"""


def run(quick: bool = False) -> list[dict]:
    agbr = shutil.which("agbr", path=str(Path(sys.executable).parent)) or shutil.which("agbr")
    if agbr is None:
        raise RuntimeError("bench_demo: the `agbr` console script is not installed (pip install -e .)")
    with tempfile.TemporaryDirectory(prefix="bench_demo_") as tmp:
        cmd = [agbr, "demo", "--out", str(Path(tmp) / "out")] + (["--quick"] if quick else [])
        out = subprocess.run([sys.executable, "-c", _WRAPPER, *cmd], capture_output=True, text=True, check=True)
        m = json.loads(out.stdout.strip().splitlines()[-1])
        if m["rc"] != 0:
            raise RuntimeError(f"bench_demo: agbr demo exited {m['rc']}: {m['stderr']}")
        summary = json.loads((Path(tmp) / "out" / "summary.json").read_text())
        n_rrd = len(list((Path(tmp) / "out").rglob("*.rrd")))
    return [
        {
            "name": "end to end: agbr demo" + (" --quick" if quick else ""),
            "ours_s": m["seconds"],
            "peer_s": None,
            "ratio": None,
            "target": "report (wall time, peak RSS)",
            "peer": "",
            "params": {
                "peak_rss_MB": round(m["peak_kb"] * 1024 / 1e6, 1),
                "rrd_files": n_rrd,
                "demo_reported_s": summary.get("seconds"),
                "quick": quick,
            },
        }
    ]


if __name__ == "__main__":
    for r in run(quick="--quick" in sys.argv):
        print(json.dumps(r))
