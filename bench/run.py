"""`make bench`: run every bench/bench_*.py module's `run(quick)` and print one table.

Writes bench/results.json: name -> {ours_s, peer_s, ratio, target, met, peer, params}; `met` is the ratio
checked against the target's "ratio ≤ X" (or leading "≤ X"), None for report-only rows.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import re
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from agbr_rerun.atomic import atomic_open  # noqa: E402


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module  # importable by name, so its functions pickle for spawned processes
    spec.loader.exec_module(module)
    return module


def cpu_model() -> str:
    """CPU model name from /proc/cpuinfo (Linux), else the platform's machine type."""
    try:
        with open("/proc/cpuinfo") as fh:
            return next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), platform.machine())
    except OSError:
        return platform.machine()


def target_met(row: dict) -> bool | None:
    """Whether row["ratio"] meets row["target"] ("... ratio ≤ X ..." or "≤ X×"); None if there is no bound."""
    found = re.search(r"ratio\s*(?:≤|<=)\s*([0-9.]+)", row["target"]) or re.match(
        r"\s*(?:≤|<=)\s*([0-9.]+)", row["target"]
    )
    if found is None or row.get("ratio") is None:
        return None
    return bool(row["ratio"] <= float(found.group(1).rstrip(".")))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="smaller inputs, for a smoke run")
    parser.add_argument("--only", nargs="*", default=None, help="module names to run (e.g. bench_convert)")
    args = parser.parse_args(argv)
    rows: list[dict] = []
    for path in sorted(HERE.glob("bench_*.py")):
        if args.only and path.stem not in args.only:
            continue
        print(f"running {path.stem} ...", flush=True)
        rows.extend(_load(path).run(quick=args.quick))
    table = Table(title=f"agbr-rerun benchmarks ({cpu_model()}, {os.cpu_count()} cores)")
    for col in ("benchmark", "ours (s)", "peer (s)", "ratio", "target", "met", "peer"):
        table.add_column(col)
    for r in rows:
        r["met"] = target_met(r)
        peer_s = "" if r.get("peer_s") is None else f"{r['peer_s']:.4g}"
        ratio = "" if r.get("ratio") is None else f"{r['ratio']:.3g}"
        met = {True: "yes", False: "NO", None: ""}[r["met"]]
        table.add_row(r["name"], f"{r['ours_s']:.4g}", peer_s, ratio, str(r["target"]), met, r.get("peer", ""))
    Console(width=None if sys.stdout.isatty() else 220).print(table)  # logs: no squeezed columns
    out = HERE / ("results.quick.json" if args.quick else "results.json")
    with atomic_open(out, "w") as fh:
        json.dump({r["name"]: {k: v for k, v in r.items() if k != "name"} for r in rows}, fh, indent=2)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
