"""Side-by-side timing: ours and a named peer on identical inputs, alternating, median of repeats; and
where a Qualisys 3D table starts, for the peers that parse one."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def header_rows(tsv) -> int:
    """Lines before the column-name row (`Frame`, `Time`, ...) of a Qualisys 3D TSV: `skip_rows` for
    `polars.read_csv` of its table, the peer's work in the conversion benches."""
    lines = Path(tsv).read_bytes()[:65536].split(b"\n")
    return next(i for i, line in enumerate(lines) if line.startswith(b"Frame\t"))


def median_time(fn: Callable[[], Any], repeats: int, *, warmup: bool = True) -> float:
    """Median wall time (s) of `repeats` calls of `fn`, after one untimed call when `warmup`."""
    if warmup:
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def side_by_side(
    name: str,
    ours: Callable[[], Any],
    peer: Callable[[], Any],
    *,
    target: str,
    params: dict[str, Any],
    repeats: int = 5,
    peer_name: str = "",
) -> dict[str, Any]:
    """Time `ours` and `peer` alternately `repeats` times; ratio = median(ours) / median(peer)."""
    ours(), peer()  # warm caches, imports and JIT-like first-call costs out of the measurement
    t_ours, t_peer = [], []
    for _ in range(repeats):
        for fn, acc in ((ours, t_ours), (peer, t_peer)):
            t0 = time.perf_counter()
            fn()
            acc.append(time.perf_counter() - t0)
    ours_s, peer_s = statistics.median(t_ours), statistics.median(t_peer)
    return {
        "name": name,
        "ours_s": ours_s,
        "peer_s": peer_s,
        "ratio": ours_s / peer_s,
        "target": target,
        "peer": peer_name,
        "params": params,
    }
