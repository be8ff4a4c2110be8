"""Synthetic trials with known values, shared by the reader, MCAP and convert tests; the real exports'
location; small writers of vendor layouts (Motive, Vicon, TRC), built by hand from the format docs so the
readers are tested on text they did not write."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agbr_rerun.trial import Trial

# ../shared/data beside the checkout (CI has it there too); tests skip when it is absent
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def real_file(name: str) -> Path:
    """A real export under ../shared/data (e.g. "real/motive123.csv"), or skip the test."""
    path = SHARED_DATA / name
    if not path.is_file():
        pytest.skip(f"real export {name} not found under {SHARED_DATA} (the shared data folder is absent)")
    return path


def make_trial(
    n_frames: int = 50, n_markers: int = 4, rate: float = 120.0, seed: int = 0, bodies: bool = True, gaps: bool = True
) -> Trial:
    """Markers on a smooth path (metres, 1 µm grid so mm/3-decimal files hold them exactly) with gaps."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / rate
    markers = rng.uniform(-1.5, 1.5, (1, n_markers, 3)) + 0.2 * np.sin(2 * np.pi * t)[:, None, None]
    markers = np.round(markers * 1e6) / 1e6
    if gaps:
        markers[3, 1] = np.nan
        markers[10:14, -1] = np.nan
    names = ["body front", "body rear"] + [f"New {i:04d}" for i in range(n_markers - 2)]
    body = {}
    if bodies:
        rot = Rotation.from_euler("XYZ", np.c_[0.3 * t, 0.2 + 0 * t, 1.0 + t]).as_matrix()
        pose = np.zeros((n_frames, 4, 4))
        pose[:, :3, :3], pose[:, 3, 3] = rot, 1.0
        pose[:, :3, 3] = np.round(np.c_[0.3 * t, -0.1 * t, 0.05 + 0 * t] * 1e6) / 1e6
        pose[5] = np.nan
        body = {"robot": pose}
    return Trial(t, markers, names, rate, bodies=body, conditions={"robot": "bigant", "steer": 0.25})


def _cells(values: np.ndarray, fmt: str) -> np.ndarray:
    out = np.char.mod(fmt, values)
    out[np.isnan(values)] = ""
    return out


def motive_text(
    trial: Trial,
    *,
    version: str = "1.23",
    units: str | None = "Meters",
    rotation: str = "Quaternion",
    first_frame: int = 0,
    constraints: bool = True,
    extra_meta: str = "",
    bones: bool = False,
    newline: str = "\r\n",
) -> str:
    """A Motive CSV export of `trial` (its bodies as Rigid Bodies, or skeleton Bones; its markers as Marker
    columns, plus constraint markers equal to the markers), laid out as Motive 2.x/3.x writes it."""
    scale = {"Meters": 1.0, "Millimeters": 1000.0, "Centimeters": 100.0, None: 1.0}[units]
    n = trial.n_frames
    meta = [
        f"Format Version,{version}",
        "Take Name,Take 1",
        "Take Notes,",
        f"Capture Frame Rate,{trial.rate:.6f}",
        f"Export Frame Rate,{trial.rate:.6f}",
        "Capture Start Time,2021-05-04 01.02.03.456 PM",
        f"Total Frames in Take,{n}",
        f"Total Exported Frames,{n}",
        f"Rotation Type,{rotation}",
    ]
    if units is not None:
        meta.append(f"Length Units,{units}")
    meta.append("Coordinate Space,Global")
    header = ",".join(meta) + extra_meta
    types, names, ids, subs, axes, cols = [], [], [], [], [], []
    body_type = "Bone" if bones else "Rigid Body"
    for b, (name, pose) in enumerate(trial.bodies.items()):
        rot = pose[:, :3, :3]
        ok = np.isfinite(rot).all(axis=(1, 2))
        if rotation == "Quaternion":
            q = np.full((n, 4), np.nan)
            q[ok] = Rotation.from_matrix(rot[ok]).as_quat()
            parts = [("Rotation", a, q[:, k]) for k, a in enumerate("XYZW")]
        else:
            e = np.full((n, 3), np.nan)
            e[ok] = Rotation.from_matrix(rot[ok]).as_euler(rotation, degrees=True)
            parts = [("Rotation", a, e[:, rotation.index(a)]) for a in "XYZ"]
        parts += [("Position", a, pose[:, k, 3] * scale) for k, a in enumerate("XYZ")]
        parts += [("Mean Marker Error", "", np.where(ok, 0.0001, np.nan))]
        for sub, axis, values in parts:
            types.append(body_type), names.append(name), ids.append(str(b + 1)), subs.append(sub), axes.append(axis)
            cols.append(_cells(values, "%.9f"))
    groups = [("Marker", "")] + ([(f"{body_type} Marker", " (c)")] if constraints else [])
    for kind, _tag in groups:
        for m, name in enumerate(trial.marker_names):
            for k, a in enumerate("XYZ"):
                types.append(kind), names.append(name), ids.append(f"{kind[0]}{m}"), subs.append("Position")
                axes.append(a)
                cols.append(_cells(trial.markers[:, m, k] * scale, "%.9f"))
            if kind != "Marker":
                types.append(kind), names.append(name), ids.append(f"{kind[0]}{m}"), subs.append("Marker Quality")
                axes.append("")
                cols.append(_cells(np.ones(n), "%.6f"))
    frames = np.arange(first_frame, first_frame + n)
    lead = [np.char.mod("%d", frames), np.char.mod("%.6f", frames / trial.rate)]
    rows = [",".join(r) for r in zip(*(lead + cols), strict=True)]
    lines = [
        header,
        "",
        ",Type," + ",".join(types),
        ",Name," + ",".join(f'"{x}"' for x in names),
        ",ID," + ",".join(ids),
        ",," + ",".join(subs),
        "Frame,Time (Seconds)," + ",".join(axes),
    ] + rows
    return newline.join(lines) + newline


def vicon_text(
    trial: Trial,
    *,
    subject: str = "S",
    blocks_before: bool = False,
    units_row: str | None = "mm",
    first_frame: int = 1,
    newline: str = "\r\n",
) -> str:
    """A Vicon Nexus CSV of `trial`'s markers (a Trajectories block; optionally Devices and Model Outputs
    blocks before it, as Nexus writes them)."""
    scale = {"mm": 1000.0, "m": 1.0, None: 1000.0}[units_row]
    n, m = trial.n_frames, len(trial.marker_names)
    width = 2 + 3 * m
    pad = "," * (width - 1)
    out = []
    if blocks_before:
        out += ["Devices" + pad, "1000" + pad, ",,Force Plate 1 - Force,,", "Frame,Sub Frame,Fx,Fy,Fz", ",,N,N,N"]
        out += [f"{f},{s},1.0,2.0,3.0" for f in range(1, 3) for s in range(10)] + [""]
        out += [
            "Model Outputs" + pad,
            f"{trial.rate:g}" + pad,
            f",,{subject}:LKneeAngles,,",
            "Frame,Sub Frame,X,Y,Z",
            ",,deg,deg,deg",
            "1,0,10.0,20.0,30.0",
            "",
        ]
    out += [
        "Trajectories" + pad,
        f"{trial.rate:g}" + pad,
        ",," + ",".join(f"{subject}:{name},," for name in trial.marker_names).rstrip(","),
        "Frame,Sub Frame," + ",".join("X,Y,Z" for _ in range(m)),
    ]
    if units_row is not None:
        out.append(",," + ",".join([units_row] * (3 * m)))
    flat = _cells(trial.markers.reshape(n, -1) * scale, "%.5f")
    frames = np.arange(first_frame, first_frame + n)
    out += [f"{f},0," + ",".join(r) for f, r in zip(frames, flat, strict=True)]
    return newline.join(out) + newline


def trc_text(trial: Trial, *, units: str = "mm", blank_line: bool = True, newline: str = "\n", gap: str = "") -> str:
    """An OpenSim TRC (PathFileType 4) of `trial`'s markers, with the trailing TAB OpenSim writes."""
    scale = {"mm": 1000.0, "m": 1.0}[units]
    n, m = trial.n_frames, len(trial.marker_names)
    head = [
        "PathFileType\t4\t(X/Y/Z)\ttrial.trc",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{trial.rate:g}\t{trial.rate:g}\t{n}\t{m}\t{units}\t{trial.rate:g}\t1\t{n}",
        "Frame#\tTime\t" + "\t".join(f"{name}\t\t" for name in trial.marker_names),
        "\t\t" + "\t".join(f"X{i}\tY{i}\tZ{i}" for i in range(1, m + 1)) + "\t",
    ]
    if blank_line:
        head.append("")
    flat = np.char.mod("%.6f", trial.markers.reshape(n, -1) * scale)
    flat[np.isnan(trial.markers.reshape(n, -1))] = gap
    rows = [f"{i + 1}\t{t:.6f}\t" + "\t".join(r) + "\t" for i, (t, r) in enumerate(zip(trial.times, flat, strict=True))]
    return newline.join(head + rows) + newline
