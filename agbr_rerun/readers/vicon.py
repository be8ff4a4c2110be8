"""Vicon Nexus CSV exports: the Trajectories block (marker positions), reader.

A Nexus CSV is a sequence of blocks separated by blank lines, each: its name (`Devices`, `Model Outputs`,
`Trajectories`, `Joints`, `Segments`, ...), its rate (Hz), a row of `Subject:Marker` names (one per
x,y,z triplet), `Frame,Sub Frame,X,Y,Z,...`, a units row (`,,mm,mm,mm,...`), then one row per frame.
Only the Trajectories block is read; every other block is skipped with a warning that names it (and
listed in `source["header"]["skipped_blocks"]`), a block after Trajectories whose name this reader does
not know too. The rows end at a blank line; rows after one are an error, not a shorter trial. Gaps are
empty cells (an exact (0, 0, 0) triplet too).
Frame n (from 1) is at (n − 1) / rate seconds; Sub Frame must be 0 (trajectories have no sub-frames).
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from ..errors import MocapFormatError
from ..trial import Trial
from ._table import (
    check_unique,
    csv_cells,
    frame_times,
    line_at,
    marker_triplets,
    parse_block,
    read_bytes,
    stated_units,
    take,
    unit_scale,
)

BLOCKS = ("Trajectories", "Devices", "Model Outputs", "Joints", "Segments", "Events", "Global Angle")
_BLOCK = re.compile(rb"(?m)^(" + b"|".join(b.encode() for b in BLOCKS) + rb"),*\r?$")
_BLANK = re.compile(rb"(?m)^,*\r?$")
_FIRST_CELL = re.compile(rb"(?m)^[ \t]*([^,\r\n]*[^,\r\n \t])")  # the first line with a non-blank first cell


def sniff(head: bytes) -> bool:
    """The first non-blank line is a Nexus block name (cells after it empty)."""
    first = next((ln for ln in head.split(b"\n") if ln.strip(b"\r ,")), b"")
    return bool(_BLOCK.fullmatch(first.rstrip(b"\n")))


def _line(raw: bytes, pos: int, path) -> tuple[list[str], int]:
    """Cells of the line starting at byte `pos`, and the byte offset after it."""
    end = raw.find(b"\n", pos)
    end = len(raw) if end < 0 else end
    try:
        text = raw[pos:end].rstrip(b"\r").decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MocapFormatError(path, f"not UTF-8 text ({exc.reason})", line=line_at(raw, pos)) from exc
    return (csv_cells(text, path, line_at(raw, pos)) if text else []), end + 1


def read_vicon(path: str | Path, *, units: str | None = None, allow_truncated: bool = False) -> Trial:
    """Read the Trajectories block of a Vicon Nexus CSV → `Trial` (metres).

    units: the length units when the block has no units row; no default.
    allow_truncated: drop a cut-off last row.
    """
    raw = read_bytes(path)
    blocks = [(m.group(1).decode(), m.start()) for m in _BLOCK.finditer(raw)]
    traj = [pos for name, pos in blocks if name == "Trajectories"]
    if len(traj) != 1:
        found = ", ".join(name for name, _ in blocks) or "none"
        what = "without a Trajectories block" if not traj else f"with {len(traj)} Trajectories blocks"
        raise MocapFormatError(
            path,
            f"a Vicon Nexus CSV {what} (blocks: {found}); only one Trajectories block is read",
            line=line_at(raw, traj[1]) if traj else 1,
        )
    skipped = [name for name, _ in blocks if name != "Trajectories"]
    start = traj[0]
    first = line_at(raw, start)
    _name, pos = _line(raw, start, path)
    rate_cells, pos = _line(raw, pos, path)
    try:
        rate = float(rate_cells[0])
    except (IndexError, ValueError):
        raise MocapFormatError(
            path, f"the Trajectories rate is not a number: {rate_cells[:1]}", line=first + 1
        ) from None
    if not (np.isfinite(rate) and rate > 0):
        raise MocapFormatError(path, f"the Trajectories rate must be positive, got {rate_cells[0]!r}", line=first + 1)
    names_row, pos = _line(raw, pos, path)
    axis_row, pos = _line(raw, pos, path)
    names_line, axis_line = first + 2, first + 3
    if [c.strip() for c in axis_row[:2]] != ["Frame", "Sub Frame"]:
        raise MocapFormatError(path, f"expected 'Frame,Sub Frame,X,Y,Z,...', got {axis_row[:3]}", line=axis_line)
    units_row, after_units = _line(raw, pos, path)
    data_line = axis_line + 1
    if units_row[:1] == [""] and any(c.strip() for c in units_row[2:]):
        pos, data_line = after_units, axis_line + 2
    else:
        units_row = None
    n_cols = len(axis_row)
    while n_cols > 2 and not axis_row[n_cols - 1].strip():
        n_cols -= 1
    if (n_cols - 2) % 3:
        raise MocapFormatError(path, f"{n_cols - 2} coordinate columns, not x,y,z triplets", line=axis_line)
    names, scales = [], []
    for i in range(2, n_cols, 3):
        name = names_row[i].strip() if i < len(names_row) else ""
        labels = [c.strip() for c in axis_row[i : i + 3]]
        if labels != ["X", "Y", "Z"] or not name or any(c.strip() for c in names_row[i + 1 : i + 3]):
            raise MocapFormatError(
                path,
                f"columns {i + 1}-{i + 3} ({name or 'no name'}: {', '.join(labels)}) are not one marker's X, Y, Z",
                line=axis_line,
            )
        names.append(name)
        if units_row is not None:
            u = {c.strip() for c in units_row[i : i + 3]}
            if len(u) != 1:
                raise MocapFormatError(
                    path, f"marker {name!r}: units {sorted(u)} differ between X, Y, Z", line=axis_line + 1
                )
            scales.append(unit_scale(u.pop(), path, axis_line + 1))
    check_unique(names, path, "marker", names_line)
    if units_row is None:
        scale = stated_units(None, units, path, axis_line)
        scales = [scale] * len(names)
    elif units is not None and any(s != unit_scale(units, path) for s in scales):
        raise MocapFormatError(
            path, f"the units row says {units_row[2]!r} but units={units!r} was given", line=axis_line + 1
        )
    # the rows end at a blank line; what follows is a block (one this reader does not know is skipped
    # too), not more rows
    block_end = min([p for _n, p in blocks if p > pos] + [len(raw)])
    blank = _BLANK.search(raw, pos, block_end)
    end = block_end if blank is None else blank.start()
    after = _FIRST_CELL.search(raw, end, block_end)
    if after is not None:
        if after.group(1)[:1].isdigit() or after.group(1)[:1] in b"+-.":
            raise MocapFormatError(
                path,
                "a blank line inside the Trajectories rows: the rows after it belong to no block",
                line=line_at(raw, end),
            )
        skipped.append(after.group(1).decode("utf-8", "replace"))
    df = parse_block(raw, pos, data_line, n_cols, path, sep=",", allow_truncated=allow_truncated, end=end)
    del raw
    n = df.height
    sub = take(df, [1])[:, 0]
    bad = np.flatnonzero(sub != 0)
    if bad.size:
        raise MocapFormatError(
            path, f"Sub Frame {sub[bad[0]]:g}: trajectories have no sub-frames", line=data_line + int(bad[0])
        )
    times, _k0 = frame_times(path, n, rate, data_line, frame=take(df, [0])[:, 0], frame_origin=1)
    metres = take(df, range(2, n_cols)) / np.repeat(scales, 3)
    label = lambda c: f"column {c + 3} ({names[c // 3]!r} {'XYZ'[c % 3]})"  # noqa: E731
    markers = marker_triplets(path, metres, data_line, label, 1.0, zero_is_gap=True)
    if skipped:
        warnings.warn(f"{path}: Vicon blocks {', '.join(skipped)} skipped (only Trajectories are read)", stacklevel=2)
    header = {
        "rate": rate_cells[0],
        "units": sorted({units_row[i].strip() for i in range(2, n_cols)}) if units_row else units,
        "skipped_blocks": skipped,
    }
    return Trial(times, markers, names, rate, source={"path": str(path), "format": "vicon-nexus-csv", "header": header})
