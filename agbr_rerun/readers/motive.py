"""OptiTrack Motive CSV exports (CSV format versions 1.2 and later): reader.

Layout: line 1 holds `key,value` pairs (`Format Version`, `Capture Frame Rate`, `Export Frame Rate`,
`Capture Start Time`, `Total Exported Frames`, `Rotation Type`, `Length Units`, `Coordinate Space`, ...);
a blank line; rows labelled in their second cell `Type`, `Name`, `ID`; an unlabelled row saying
`Rotation` / `Position` / `Mean Marker Error` / `Marker Quality` per column; the axis row
`Frame,Time (Seconds),X,Y,Z,W,...`; then one row per frame. An occluded marker or a lost body is empty.

What is read: `Marker` columns → markers (names as written, e.g. `RigidBody:Marker1`, `Unlabeled 2278`);
`Rigid Body` and skeleton `Bone` columns → bodies (rotation as a quaternion X,Y,Z,W or Euler angles in
degrees in the `Rotation Type` order, intrinsic: "XYZ" rotates about X, then the new Y, then the new Z;
body → world); `Rigid Body Marker` and `Bone Marker` columns (Motive's marker constraints: where the
solved asset expects its markers) → markers named `<name> (constraint)` (`constraint_markers=False`
leaves them out). Quality and error columns are skipped; columns of another type are skipped with a
warning. Capture Start Time → `Trial.start_time` (local time without zone, read as UTC).
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from ..errors import MocapFormatError
from ..trial import Trial
from ._table import (
    MAX_COORDINATE_M,
    check_frame_count,
    check_unique,
    check_values,
    csv_cells,
    frame_times,
    marker_triplets,
    parse_block,
    parse_local_time,
    read_bytes,
    stated_units,
    take,
    unit_name,
)

MIN_VERSION = 1.2
_TAG = b"Format Version,"
_MARKER_TYPES = {"Marker": "", "Rigid Body Marker": " (constraint)", "Bone Marker": " (constraint)"}
_BODY_TYPES = ("Rigid Body", "Bone")
_SKIPPED_SUBS = {"Mean Marker Error", "Marker Quality", "Mean Marker Quality"}
_EULER = {"XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"}
_STAMP_FORMATS = (
    "%Y-%m-%d %I.%M.%S.%f %p",
    "%Y-%m-%d %I.%M.%S %p",
    "%Y-%m-%d %H.%M.%S.%f",
    "%Y-%m-%d %H.%M.%S",
    "%Y-%m-%d %H:%M:%S.%f",
    "%Y-%m-%d %H:%M:%S",
)
_QUAT_TOLERANCE = 1e-2  # |‖q‖ − 1| allowed (6 decimals in the file)
_MAX_HEADER_LINES = 20


def _version(head: bytes) -> str | None:
    if not head.startswith(_TAG):
        return None
    m = re.match(rb"Format Version,([^,\r\n]*)", head)
    return m.group(1).decode("utf-8", "replace").strip() if m else ""


def _version_ok(text: str) -> bool:
    try:
        return float(text) >= MIN_VERSION
    except ValueError:
        return False


def sniff(head: bytes) -> bool:
    """Line 1 starts `Format Version,<v>` with v ≥ 1.2."""
    version = _version(head)
    return version is not None and _version_ok(version)


def looks_like(head: bytes) -> str | None:
    """A description for the unknown-format error of a Motive CSV this reader does not read."""
    version = _version(head)
    if version is None or _version_ok(version):
        return None
    return f"an OptiTrack Motive CSV, format version {version or '(empty)'} (read: {MIN_VERSION} and later)"


def _rows(raw: bytes, path) -> tuple[list[list[str]], int, int]:
    """Header rows up to and including the axis row (`Frame,...`) → (rows, byte offset of data, its line)."""
    pos, rows = 0, []
    while len(rows) < _MAX_HEADER_LINES and pos < len(raw):
        end = raw.find(b"\n", pos)
        end = len(raw) if end < 0 else end
        try:
            text = raw[pos:end].rstrip(b"\r").decode("utf-8")
        except UnicodeDecodeError as exc:
            raise MocapFormatError(path, f"not UTF-8 text ({exc.reason})", line=len(rows) + 1) from exc
        rows.append(csv_cells(text, path, len(rows) + 1) if text else [])
        pos = end + 1
        if rows[-1][:1] == ["Frame"]:
            return rows, pos, len(rows) + 1
    raise MocapFormatError(path, "no `Frame,Time` axis row in the header of this Motive CSV", line=len(rows) or 1)


def read_motive(
    path: str | Path,
    *,
    units: str | None = None,
    constraint_markers: bool = True,
    allow_truncated: bool = False,
) -> Trial:
    """Read an OptiTrack Motive CSV export → `Trial` (metres; see the module doc for what is read).

    units: the length units when the file has no `Length Units` entry (older exports); no default.
    constraint_markers: include the `Rigid Body Marker` / `Bone Marker` columns as `<name> (constraint)`.
    allow_truncated: accept fewer rows than `Total Exported Frames` and drop a cut-off last row.
    """
    raw = read_bytes(path)
    rows, data_at, line0 = _rows(raw, path)
    first = rows[0]
    meta = {first[i].strip(): first[i + 1].strip() for i in range(0, len(first) - 1, 2)}
    version = meta.get("Format Version", "")
    if not _version_ok(version):
        raise MocapFormatError(
            path, f"Motive CSV format version {version!r} is not read ({MIN_VERSION} and later)", line=1
        )
    labelled = {r[1].strip(): (i + 1, r) for i, r in enumerate(rows[1:-1], start=1) if len(r) > 1 and r[1].strip()}
    sub_rows = [
        (i + 1, r)
        for i, r in enumerate(rows[1:-1], start=1)
        if len(r) > 2 and not r[0] and not r[1] and any(c.strip() for c in r)
    ]
    for need in ("Type", "Name"):
        if need not in labelled:
            raise MocapFormatError(path, f"no {need!r} row in the header of this Motive CSV", line=line0 - 1)
    if len(sub_rows) != 1:
        raise MocapFormatError(
            path, f"expected one row saying Rotation / Position per column, found {len(sub_rows)}", line=line0 - 1
        )
    type_line, types = labelled["Type"]
    axis = rows[-1]
    n_cols = max(len(types), len(axis))
    if axis[1:2] != [] and not axis[1].strip().startswith("Time"):
        raise MocapFormatError(path, f"the second column is {axis[1]!r}, expected 'Time (Seconds)'", line=line0 - 1)

    def row(r):
        return [c.strip() for c in r] + [""] * (n_cols - len(r))

    types, axis = row(types), row(axis)
    names = row(labelled["Name"][1])
    ids = row(labelled["ID"][1]) if "ID" in labelled else [""] * n_cols
    subs = row(sub_rows[0][1])
    scale = stated_units(meta.get("Length Units"), units, path, 1)
    rate = _number(meta, ("Export Frame Rate", "Capture Frame Rate"), path)
    rotation_type = meta.get("Rotation Type", "Quaternion")
    if (
        rotation_type.lower() != "quaternion"
        and rotation_type.upper() not in _EULER
        and any(t in _BODY_TYPES for t in types)
    ):
        raise MocapFormatError(
            path,
            f"Rotation Type {rotation_type!r} is not Quaternion or an Euler order ({', '.join(sorted(_EULER))})",
            line=1,
        )
    # objects: runs of columns with the same type, name and ID
    objects: list[tuple[str, str, list[int]]] = []
    for j in range(2, n_cols):
        key = (types[j], names[j], ids[j])
        if objects and (objects[-1][0], objects[-1][1], ids[objects[-1][2][0]]) == key:
            objects[-1][2].append(j)
        else:
            objects.append((types[j], names[j], [j]))
    marker_names, marker_cols, bodies_cols, skipped = [], [], [], []
    for kind, name, cols in objects:
        if kind in _MARKER_TYPES:
            if kind != "Marker" and not constraint_markers:
                continue
            parts = _parts(cols, subs, axis, {"Position": "XYZ"}, path, line0, kind, name)
            marker_names.append(name + _MARKER_TYPES[kind])
            marker_cols += parts["Position"]
        elif kind in _BODY_TYPES:
            rot_axes = "XYZW" if rotation_type.lower() == "quaternion" else "XYZ"
            parts = _parts(cols, subs, axis, {"Rotation": rot_axes, "Position": "XYZ"}, path, line0, kind, name)
            bodies_cols.append((name, parts["Rotation"], parts["Position"]))
        else:
            skipped.append(f"{kind or '(no type)'} {name!r}")
    if skipped:
        warnings.warn(
            f"{path}: columns of {', '.join(skipped)} skipped (types read: Marker, Rigid Body, "
            "Rigid Body Marker, Bone, Bone Marker)",
            stacklevel=2,
        )
    if bodies_cols and meta.get("Coordinate Space", "Global").lower() != "global":
        raise MocapFormatError(
            path,
            f"Coordinate Space {meta['Coordinate Space']!r}: bone poses relative to their "
            "parent are not read; export with Global coordinates",
            line=1,
        )
    check_unique(marker_names, path, "marker", labelled["Name"][0])
    check_unique([b[0] for b in bodies_cols], path, "rigid body / bone", labelled["Name"][0])
    if not marker_names and not bodies_cols:
        raise MocapFormatError(path, "no Marker, Rigid Body or Bone columns", line=type_line)

    df = parse_block(raw, data_at, line0, n_cols, path, sep=",", allow_truncated=allow_truncated)
    del raw
    n = df.height
    total = meta.get("Total Exported Frames")
    if total is not None and total.isdigit():
        check_frame_count(path, "Total Exported Frames", int(total), n, 1, allow_truncated)
    data = take(df, range(n_cols))  # one conversion of the whole frame; columns are sliced from it
    del df
    times, _k0 = frame_times(
        path, n, rate, line0, time=data[:, 1], frame=data[:, 0], frame_origin=0, time_label="Time (Seconds)"
    )
    flat = data[:, marker_cols]
    markers = marker_triplets(
        path,
        flat,
        line0,
        lambda c: f"column {marker_cols[c] + 1} ({marker_names[c // 3]!r} {'XYZ'[c % 3]})",
        scale,
        zero_is_gap=True,
    )
    bodies = {name: _pose(data, name, rc, pc, scale, rotation_type, path, line0) for name, rc, pc in bodies_cols}
    start = None
    if "Capture Start Time" in meta:
        start = parse_local_time(meta["Capture Start Time"], _STAMP_FORMATS)
        if start is None:
            warnings.warn(
                f"{path}:1: Capture Start Time {meta['Capture Start Time']!r} not understood; the "
                "start time is unknown",
                stacklevel=2,
            )
    header = {"meta": meta, "skipped": skipped}
    return Trial(
        times,
        markers,
        marker_names,
        rate,
        bodies=bodies,
        start_time=start,
        source={"path": str(path), "format": f"motive-csv-{version}", "header": header},
    )


def _number(meta: dict, keys, path) -> float:
    for key in keys:
        if key in meta:
            try:
                value = float(meta[key])
            except ValueError:
                raise MocapFormatError(path, f"{key} is not a number: {meta[key]!r}", line=1) from None
            if not (np.isfinite(value) and value > 0):
                raise MocapFormatError(path, f"{key} must be positive, got {meta[key]!r}", line=1)
            return value
    raise MocapFormatError(path, f"no {keys[0]} in the header", line=1)


def _parts(cols, subs, axis, want: dict[str, str], path, line0, kind, name) -> dict[str, list[int]]:
    """Column indices of each wanted part (e.g. Position) in the wanted axis order (e.g. X, Y, Z)."""
    found: dict[str, dict[str, int]] = {}
    for j in cols:
        if subs[j] in _SKIPPED_SUBS:
            continue
        if subs[j] not in want or axis[j] not in want[subs[j]] or axis[j] in found.get(subs[j], {}):
            raise MocapFormatError(
                path,
                f"column {j + 1} ({kind} {name!r}): {subs[j] or '(empty)'} {axis[j] or '(empty)'} is not understood",
                line=line0 - 1,
            )
        found.setdefault(subs[j], {})[axis[j]] = j
    out = {}
    for part, axes in want.items():
        got = found.get(part, {})
        if set(got) != set(axes):
            raise MocapFormatError(
                path,
                f"{kind} {name!r}: {part} needs columns {', '.join(axes)}, found {', '.join(got) or 'none'}",
                line=line0 - 1,
            )
        out[part] = [got[a] for a in axes]
    return out


def _pose(data, name, rot_cols, pos_cols, scale, rotation_type, path, line0) -> np.ndarray:
    """(T, 4, 4) poses of one body from its rotation and position columns of `data`; NaN when lost."""
    from scipy.spatial.transform import Rotation  # lazy: scipy costs start-up time in conversion workers

    rot, pos = data[:, rot_cols], data[:, pos_cols]

    def label(cols, what):
        return lambda c: f"column {cols[c] + 1} ({name!r} {what})"

    check_values(
        path,
        pos,
        line0,
        label(pos_cols, "position"),
        limit=MAX_COORDINATE_M * scale,
        what="coordinate",
        unit=unit_name(scale),
    )
    check_values(path, rot, line0, label(rot_cols, "rotation"))
    n = data.shape[0]
    ok = ~(np.isnan(rot).any(axis=1) | np.isnan(pos).any(axis=1))
    pose = np.full((n, 4, 4), np.nan)
    if ok.any():
        if rot.shape[1] == 4:
            norm = np.linalg.norm(rot[ok], axis=1)
            bad = np.flatnonzero(np.abs(norm - 1.0) > _QUAT_TOLERANCE)
            if bad.size:
                i = int(np.flatnonzero(ok)[bad[0]])
                raise MocapFormatError(
                    path, f"rigid body {name!r}: quaternion of norm {norm[bad[0]]:g}, not a rotation", line=line0 + i
                )
            matrix = Rotation.from_quat(rot[ok]).as_matrix()  # X, Y, Z, W: scalar last
        else:
            order = rotation_type.upper()
            angles = rot[ok][:, ["XYZ".index(a) for a in order]]
            matrix = Rotation.from_euler(order, angles, degrees=True).as_matrix()
        pose[ok, :3, :3] = matrix
        pose[ok, :3, 3] = pos[ok] / scale
        pose[ok, 3, :] = (0.0, 0.0, 0.0, 1.0)
    return pose
