"""C3D → Trial (`readers.c3d.read_c3d`) against ezc3d's own `ezc3d.c3d(path)` of the same file (the read
our reader is built on, so the ratio is our overhead: the structure check before ezc3d, gaps, units,
duplicates, events, analog). Target ≤ 1.3×.

Files: the two real C3D files in ../shared/data/gait/ when present, and a synthetic one written with
ezc3d (10 000 frames × 40 points at 200 Hz, 16 analog channels at 1 kHz; 2 000 frames with --quick).

Run: `python bench/bench_c3d.py [--quick]` (or `make bench`).
"""

from __future__ import annotations

import sys
import tempfile
import warnings
from pathlib import Path

import ezc3d
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import side_by_side  # noqa: E402

from agbr_rerun.readers.c3d import read_c3d  # noqa: E402

GAIT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "gait"
REAL = ["ric_20140515T133244_run.c3d", "fukuchi2018_WBDS01_walkT01.c3d"]


def _synthetic(path: Path, n_frames: int, n_points: int = 40, n_analog: int = 16, seed: int = 0) -> Path:
    """Markers on smooth loops (mm) with 2 % gaps (residual −1), analog noise at 5 samples per frame."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / 200.0
    pts = np.ones((4, n_points, n_frames))
    pts[:3] = rng.uniform(-1000, 1000, (3, n_points, 1)) + 100 * np.sin(
        2 * np.pi * t + rng.uniform(0, 6, (3, n_points, 1))
    )
    res = np.zeros((1, n_points, n_frames))
    res[0][rng.random((n_points, n_frames)) < 0.02] = -1.0
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [200.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = [f"M{i:02d}" for i in range(n_points)]
    c.add_parameter("POINT", "UNITS", ["mm"])
    c["data"]["points"] = pts
    c["data"]["meta_points"] = {"residuals": res, "camera_masks": np.zeros((7, n_points, n_frames), bool)}
    c["parameters"]["ANALOG"]["RATE"]["value"] = [1000.0]
    c["parameters"]["ANALOG"]["LABELS"]["value"] = [f"A{i:02d}" for i in range(n_analog)]
    c["parameters"]["ANALOG"]["UNITS"]["value"] = ["V"] * n_analog
    c["data"]["analogs"] = rng.normal(size=(1, n_analog, 5 * n_frames))
    c.write(str(path))
    return path


def _ours(path: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the RIC file's empty POINT:UNITS
        return read_c3d(path)


def run(quick: bool = False) -> list[dict]:
    repeats = 3 if quick else 5
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        files = [GAIT / f for f in REAL if (GAIT / f).exists()]
        files.append(_synthetic(Path(tmp) / "synthetic.c3d", 2_000 if quick else 10_000))
        for path in files:
            trial = _ours(path)
            params = {
                "file": path.name,
                "MB": round(path.stat().st_size / 1e6, 2),
                "frames": trial.n_frames,
                "markers": len(trial.marker_names),
                "analog": None if trial.analog is None else list(trial.analog.values.shape),
            }
            rows.append(
                side_by_side(
                    f"read C3D → Trial ({path.stem})",
                    lambda p=path: _ours(p),
                    lambda p=path: ezc3d.c3d(str(p)),
                    target="≤ 1.3×",
                    params=params,
                    repeats=repeats,
                    peer_name="ezc3d.c3d(path)",
                )
            )
    return rows


if __name__ == "__main__":
    for r in run(quick="--quick" in sys.argv):
        print(
            f"{r['name']}: ours {r['ours_s']:.3f} s  {r['peer']} {r['peer_s']:.3f} s  ratio {r['ratio']:.3f} "
            f"(target {r['target']})  {r['params']}"
        )
