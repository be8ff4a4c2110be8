"""Reader speed: a large OptiTrack Motive CSV → Trial against `polars.read_csv` of the same file (the parse
floor: the numbers as a DataFrame, nothing checked). Target ≤ 2.5×. Also the Vicon Nexus CSV and the
tab-separated marker table readers on files of the same size, against the same kind of floor.

Run: `python bench/bench_readers.py [--quick]` (or `make bench`).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
import polars as pl
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import side_by_side

from agbr_rerun.readers import read_trial


def _columns(n_frames: int, n_bodies: int, n_markers: int, seed: int = 0) -> tuple[list[str], dict[str, np.ndarray]]:
    """Header cells (Type, Name, sub, axis per column) and the columns of a Motive take: rigid bodies
    (quaternion, position, mean marker error), their 4 constraint markers each (position, quality), and
    `n_markers` measured markers with 2 % occlusion gaps; metres, 6 decimals as Motive writes."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / 120.0
    types, names, subs, axes, cols = [], [], [], [], {}

    def add(kind, name, sub, axis, values):
        types.append(kind), names.append(name), subs.append(sub), axes.append(axis)
        cols[f"c{len(cols)}"] = values

    for b in range(n_bodies):
        rot = Rotation.from_euler("XYZ", np.c_[0.3 * np.sin(t + b), 0.2 * t, 1.0 + t])
        q = rot.as_quat()
        pos = np.c_[np.sin(t + b), np.cos(t + b), 1.0 + 0.1 * t]
        lost = rng.random(n_frames) < 0.01
        q[lost], pos[lost] = np.nan, np.nan
        for k, a in enumerate("XYZW"):
            add("Rigid Body", f"Body{b}", "Rotation", a, q[:, k])
        for k, a in enumerate("XYZ"):
            add("Rigid Body", f"Body{b}", "Position", a, pos[:, k])
        add("Rigid Body", f"Body{b}", "Mean Marker Error", "", np.where(lost, np.nan, 1e-4))
        for m in range(4):
            p = pos + rot.apply(rng.uniform(-0.1, 0.1, 3))
            for k, a in enumerate("XYZ"):
                add("Rigid Body Marker", f"Body{b}:Marker{m + 1}", "Position", a, p[:, k])
            add("Rigid Body Marker", f"Body{b}:Marker{m + 1}", "Marker Quality", "", np.where(lost, np.nan, 0.98))
    for m in range(n_markers):
        p = rng.uniform(-1, 1, 3) + 0.1 * np.sin(2 * np.pi * 1.5 * t[:, None] + rng.uniform(0, 6, 3))
        p[rng.random(n_frames) < 0.02] = np.nan
        for k, a in enumerate("XYZ"):
            add("Marker", f"Unlabeled {1000 + m}", "Position", a, p[:, k])
    ids = {key: str(i) for i, key in enumerate(dict.fromkeys(zip(types, names, strict=True)))}
    return [
        ",Type," + ",".join(types),
        ",Name," + ",".join(names),
        ",ID," + ",".join(ids[k] for k in zip(types, names, strict=True)),
        ",," + ",".join(subs),
        "Frame,Time (Seconds)," + ",".join(axes),
    ], cols


def write_motive(path: Path, n_frames: int, n_bodies: int = 2, n_markers: int = 20) -> Path:
    header, cols = _columns(n_frames, n_bodies, n_markers)
    meta = (
        "Format Version,1.23,Take Name,bench,Take Notes,,Capture Frame Rate,120.000000,Export Frame Rate,"
        f"120.000000,Capture Start Time,2024-01-02 03.04.05.678 PM,Total Frames in Take,{n_frames},Total Exported "
        f"Frames,{n_frames},Rotation Type,Quaternion,Length Units,Meters,Coordinate Space,Global"
    )
    frame = pl.DataFrame({"frame": np.arange(n_frames), "time": np.arange(n_frames) / 120.0, **cols})
    body = frame.write_csv(None, include_header=False, float_precision=6, null_value="", line_terminator="\r\n")
    path.write_text("\r\n".join([meta, ""] + header) + "\r\n" + body, newline="")
    return path


def write_table(path: Path, n_frames: int, n_markers: int = 48) -> Path:
    """A tab-separated `Time <name>X <name>Y <name>Z ...` table in mm (the public running data's layout)."""
    rng = np.random.default_rng(1)
    t = np.arange(n_frames) / 150.0
    cols = {"Time": np.round(t, 3)}
    for m in range(n_markers):
        p = 1000 * (rng.uniform(-1, 1, 3) + 0.1 * np.sin(2 * np.pi * t[:, None] + rng.uniform(0, 6, 3)))
        p[rng.random(n_frames) < 0.05] = np.nan
        cols |= {f"M{m}{a}": p[:, k] for k, a in enumerate("XYZ")}
    pl.DataFrame(cols).write_csv(path, separator="\t", float_precision=3, null_value="")
    return path


def run(quick: bool = False) -> list[dict]:
    n_frames = 10_000 if quick else 100_000
    repeats = 3 if quick else 5
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        motive = write_motive(Path(tmp) / "take.csv", n_frames)
        trial = read_trial(motive)
        assert trial.n_frames == n_frames and len(trial.bodies) == 2 and len(trial.marker_names) == 28
        params = {
            "frames": n_frames,
            "rigid_bodies": 2,
            "markers": 28,
            "columns": 2 + 2 * 24 + 60,
            "csv_MB": round(motive.stat().st_size / 1e6, 1),
        }
        rows.append(
            side_by_side(
                "read Motive CSV → Trial",
                lambda: read_trial(motive),
                lambda: pl.read_csv(motive, skip_rows=7, has_header=False),
                target="ratio ≤ 2.5",
                params=params,
                repeats=repeats,
                peer_name="polars.read_csv",
            )
        )
        table = write_table(Path(tmp) / "run.txt", n_frames)
        params = {"frames": n_frames, "markers": 48, "tsv_MB": round(table.stat().st_size / 1e6, 1)}
        rows.append(
            side_by_side(
                "read tab-separated marker table → Trial",
                lambda: read_trial(table, units="mm"),
                lambda: pl.read_csv(table, separator="\t"),
                target="(diagnostic)",
                params=params,
                repeats=repeats,
                peer_name="polars.read_csv",
            )
        )
    return rows


if __name__ == "__main__":
    for row in run(quick="--quick" in sys.argv):
        print(
            f"{row['name']}: ours {row['ours_s']:.3f} s, {row['peer']} {row['peer_s']:.3f} s, ratio {row['ratio']:.2f} "
            f"(target {row['target']}); {row['params']}"
        )
