"""Conversion speed: a large Qualisys 3D TSV → MCAP, against polars.read_csv of the same file alone
(the parse floor), target ≤ 2.0×; MCAP → Trial against the write (`write_mcap` of the same trial), target
≤ 2.0×. Also the TSV reader alone and a single-threaded floor: polars.read_csv, the float64 array, lz4
of it in 4 MiB chunks and writing the result to a file (what any converter must do, with no MCAP work).

Run: `python bench/bench_convert.py [--quick]` (or `make bench`).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
import polars as pl

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import header_rows, side_by_side  # noqa: E402

from agbr_rerun.convert import convert_one  # noqa: E402
from agbr_rerun.mcap_io import CHUNK_SIZE, read_mcap, write_mcap  # noqa: E402
from agbr_rerun.readers import read_trial, write_qualisys_3d  # noqa: E402
from agbr_rerun.trial import Trial  # noqa: E402


def _recording(n_frames: int, n_markers: int, seed: int = 0) -> Trial:
    """Markers on smooth loops (metres) with 1 mm noise and 2 % occlusion gaps, as a robot walk looks."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / 120.0
    centre = rng.uniform(-1, 1, (1, n_markers, 3))
    phase = rng.uniform(0, 2 * np.pi, (1, n_markers, 1))
    markers = (
        centre
        + 0.1 * np.sin(2 * np.pi * 1.5 * t[:, None, None] + phase)
        + rng.normal(0, 1e-3, (n_frames, n_markers, 3))
    )
    markers[rng.random((n_frames, n_markers)) < 0.02] = np.nan
    return Trial(t, markers, [f"New {i:04d}" for i in range(n_markers)], 120.0)


def run(quick: bool = False) -> list[dict]:
    n_frames, n_markers = (10_000, 20) if quick else (100_000, 20)
    repeats = 3 if quick else 7  # the host steals CPU in bursts: a median of 7 alternating calls a side
    with tempfile.TemporaryDirectory() as tmp:
        tsv = write_qualisys_3d(_recording(n_frames, n_markers), Path(tmp) / "large.tsv")
        skip = header_rows(tsv)

        def floor():
            return pl.read_csv(tsv, separator="\t", skip_rows=skip, has_header=True)

        params = {"frames": n_frames, "markers": n_markers, "tsv_MB": round(tsv.stat().st_size / 1e6, 1)}
        rows = []
        for compression in ("lz4", "zstd", "none"):
            out = Path(tmp) / f"large.{compression}.mcap"

            def ours(out=out, compression=compression):
                result = convert_one(tsv, out, force=True, compression=compression)
                assert result.status == "converted", result.reason

            row = side_by_side(
                f"convert 3D TSV → MCAP ({compression})",
                ours,
                floor,
                target="≤ 2.0×",
                params={**params, "mcap_MB": None},
                repeats=repeats,
                peer_name="polars.read_csv",
            )
            row["params"]["mcap_MB"] = round(out.stat().st_size / 1e6, 1)
            rows.append(row)
        rows.append(
            side_by_side(
                "read 3D TSV → Trial",
                lambda: read_trial(tsv),
                floor,
                target="(diagnostic)",
                params=params,
                repeats=repeats,
                peer_name="polars.read_csv",
            )
        )

        def single_threaded_floor():
            import lz4.frame

            # the float columns (not the empty one the trailing tab makes, which would make an object array)
            data = np.ascontiguousarray(floor().select(pl.col(pl.Float64)).to_numpy(), "<f8").view(np.uint8)
            data = data.reshape(-1)
            with open(Path(tmp) / "floor.bin", "wb") as fh:
                for a in range(0, data.size, CHUNK_SIZE):
                    fh.write(lz4.frame.compress(data[a : a + CHUNK_SIZE]))

        rows.append(
            side_by_side(
                "floor: polars.read_csv + float64 array + lz4 (4 MiB chunks, 1 thread) + file write",
                single_threaded_floor,
                floor,
                target="(diagnostic)",
                params=params,
                repeats=repeats,
                peer_name="polars.read_csv",
            )
        )
        trial = read_trial(tsv)
        mcap = Path(tmp) / "large.lz4.mcap"
        rows.append(
            side_by_side(
                "read MCAP → Trial (lz4) vs write_mcap of the same Trial",
                lambda: read_mcap(mcap),
                lambda: write_mcap(trial, Path(tmp) / "write.mcap"),
                target="≤ 2.0×",
                params=params,
                repeats=repeats,
                peer_name="write_mcap (lz4)",
            )
        )
    return rows


if __name__ == "__main__":
    for r in run(quick="--quick" in sys.argv):
        ratio = "" if r["ratio"] is None else f"  ratio {r['ratio']:.2f} (target {r['target']})"
        peer = "" if r["peer_s"] is None else f"  {r['peer']} {r['peer_s']:.3f} s"
        print(f"{r['name']}: ours {r['ours_s']:.3f} s{peer}{ratio}  {r['params']}")
