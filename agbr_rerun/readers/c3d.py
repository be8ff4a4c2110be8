"""C3D files (the biomechanics interchange format every mocap system writes) → `Trial`, read with ezc3d.

What is read (rules in docs/formats.md, "C3D"):

- POINTs → markers, in metres from POINT:UNITS (`mm`, `cm`, `m`; empty → mm with a warning). A sample
  is a gap (NaN) when its residual is negative (the C3D "invalid point" flag), when any coordinate is
  NaN, or when it is an exact zero triplet (how several exporters write a lost marker). The camera mask
  does not make a gap (a gap-filled sample has residual 0 and no cameras, and is still a value).
- POINTs that POINT:ANGLES / FORCES / MOMENTS / POWERS / SCALARS / REACTIONS list are model outputs,
  not markers: they are left out and named in `trial.source["header"]["model_outputs"]`.
- Duplicate POINTs, in this order: a point whose samples are identical to an earlier point's (the
  same marker under two label sets, e.g. `LASI` and `Bob:LASI`; an all-gap point is never a duplicate)
  is dropped and recorded in `duplicates` as a [dropped label, kept label] pair; a label used again for different
  data gets a suffix, `name (2)`, `name (3)`, ... (recorded in `renamed`). File order decides: the
  first occurrence keeps its label.
- `times` are on the capture clock: frame k of the file is at (first_frame - 1 + k) / rate s, first_frame
  being header word 4 (1-based), so a trial trimmed to start at frame 1001 of its capture starts at
  10 s at 100 Hz. The EVENT group (minutes, seconds) is on that same clock (frame 1 = 0 s) and becomes
  `trial.events` (label, time, nearest frame, context).
- Analog channels → `trial.analog` at their own rate, values as ezc3d scales them.

Before ezc3d sees a file, its header and parameter section are checked here: ezc3d loops forever on a
file cut inside its parameter section and silently returns fewer frames on one cut inside its data, so
a truncated or malformed file is refused first, as a `MocapFormatError` saying what is wrong.
"""

from __future__ import annotations

import os
import struct
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..errors import MocapFormatError
from ..trial import Analog, Event, Trial
from ._table import MAX_COORDINATE_M, UNITS

C3D_KEY = 0x50  # byte 2 of a C3D file: "P", 3D points with residuals in the data section
BLOCK = 512
_PROCESSORS = {84: "Intel", 85: "DEC", 86: "MIPS"}  # parameter header byte 4 = 83 + processor type
MODEL_OUTPUT_GROUPS = ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS")
# what ezc3d raises on a file it cannot parse (its C++ exceptions arrive as these)
_EZC3D_ERRORS = (
    RuntimeError,
    OSError,
    ValueError,
    IndexError,
    TypeError,
    UnicodeDecodeError,
    MemoryError,
    OverflowError,
)


def looks_like_c3d(head: bytes) -> bool:
    """Whether the first bytes of a file are a C3D header.

    Byte 2 is 0x50 (C3D_KEY) and byte 1 points to the parameter section (a block ≥ 2); the 512-byte
    header holds NUL bytes (unused words), which text never does; and when the parameter section's
    header is within `head`, its processor byte (84, 85 or 86) must be right. A file cut before its
    parameter section is still claimed, so that `read_c3d` says it is truncated.
    """
    if len(head) < 2 or head[1] != C3D_KEY or head[0] < 2 or b"\x00" not in head[:BLOCK]:
        return False
    if head.startswith(_OTHER_MAGIC):  # byte 2 of a PNG is "P" too
        return False
    proc = (head[0] - 1) * BLOCK + 3
    return proc >= len(head) or head[proc] in _PROCESSORS


sniff = looks_like_c3d  # the name the readers' format table uses
_OTHER_MAGIC = (b"\x89PNG\r\n\x1a\n",)


class _Layout(NamedTuple):
    """What the header and parameter section say about the data section."""

    first_frame: int  # 1-based, header word 4
    n_frames: int
    n_points: int
    analog_per_frame: int  # analog samples per 3D frame, all channels
    data_offset: int  # byte offset of the data section
    word: int  # bytes per stored value: 2 (integer) or 4 (float)


def _float(raw: bytes, processor: int) -> float:
    if processor == 86:
        return struct.unpack(">f", raw)[0]
    if processor == 85:  # DEC (VAX F-float): swap the 16-bit words, exponent bias 2 higher than IEEE
        return struct.unpack("<f", raw[2:4] + raw[0:2])[0] / 4.0
    return struct.unpack("<f", raw)[0]


def _scan(path, size: int, head: bytes) -> tuple[_Layout, dict[str, tuple[int, tuple[int, ...], bytes]]]:
    """Check the header and walk the parameter records → layout and the raw parameters that size the data.

    `head` holds the file's bytes up to the end of its parameter section (or the whole file if shorter).
    """
    if size < BLOCK:
        raise MocapFormatError(path, f"truncated C3D: {size} bytes, shorter than the 512-byte header")
    if head[1] != C3D_KEY:
        raise MocapFormatError(path, f"not a C3D file: byte 2 is 0x{head[1]:02x}, not 0x50")
    start = (head[0] - 1) * BLOCK
    if head[0] < 2:
        raise MocapFormatError(path, f"malformed C3D header: parameter section at block {head[0]}")
    if size < start + 4:
        raise MocapFormatError(path, f"truncated C3D: {size} bytes, the parameter section starts at byte {start}")
    n_blocks, processor = head[start + 2], head[start + 3]
    if processor not in _PROCESSORS:
        raise MocapFormatError(
            path,
            f"malformed C3D: processor type {processor} in the parameter header "
            f"(byte {start + 4}), expected 84 (Intel), 85 (DEC) or 86 (MIPS)",
        )
    end = start + n_blocks * BLOCK
    if n_blocks == 0:
        raise MocapFormatError(path, "malformed C3D: the parameter section has 0 blocks")
    if size < end:
        raise MocapFormatError(
            path,
            f"truncated C3D: {size} bytes, cut inside the parameter section ({n_blocks} blocks, bytes {start}..{end})",
        )
    e = ">" if processor == 86 else "<"
    words = struct.unpack(e + "12H", head[:24])
    groups: dict[int, str] = {}
    records: list[tuple[int, str, int, tuple[int, ...], bytes]] = []
    pos = start + 4
    while pos + 2 <= end:
        nchar, gid = struct.unpack_from("bb", head, pos)
        n = abs(nchar)
        if nchar == 0 or gid == 0:
            break
        where = f"malformed C3D: parameter record at byte {pos}"
        if pos + 5 + n > end:
            raise MocapFormatError(path, f"{where} runs past its section")
        raw_name = head[pos + 2 : pos + 2 + n]
        if not all(0x20 < c < 0x7F for c in raw_name):
            raise MocapFormatError(path, f"{where} has a name that is not printable ASCII: {raw_name!r}")
        name = raw_name.decode("ascii").upper()
        (offset,) = struct.unpack_from(e + "h", head, pos + 2 + n)
        nxt = pos + 2 + n + offset if offset else end
        if nxt <= pos or nxt > end:
            raise MocapFormatError(
                path, f"{where} ({name}) points to byte {nxt}, outside the parameter section (bytes {start}..{end})"
            )
        body = pos + 4 + n
        if gid < 0:
            if -gid in groups:
                raise MocapFormatError(path, f"{where}: group {name} reuses the id of group {groups[-gid]}")
            groups[-gid] = name
            desc_at = body
        else:
            kind, ndim = struct.unpack_from("bB", head, body)
            count = int(np.prod(struct.unpack_from(f"{ndim}B", head, body + 2))) if body + 2 + ndim <= nxt else -1
            data_at = body + 2 + ndim
            desc_at = data_at + count * abs(kind)
            if kind not in (-1, 1, 2, 4) or count < 0 or desc_at >= nxt:
                raise MocapFormatError(path, f"{where}: parameter {name} (type {kind}) does not fit in its record")
            if kind == -1 and ndim == 0:  # ezc3d crashes the process on one (a numeric scalar's type byte damaged)
                full = f"{groups[gid]}:{name}" if gid in groups else name
                raise MocapFormatError(path, f"{where}: parameter {full} is text (type -1) with no dimensions")
            records.append((gid, name, kind, struct.unpack_from(f"{ndim}B", head, body + 2), head[data_at:desc_at]))
        if desc_at >= nxt or desc_at + 1 + head[desc_at] > nxt:
            raise MocapFormatError(path, f"{where}: the description of {name} does not fit in its record")
        if offset == 0:
            break
        pos = nxt
    orphans = sorted({name for gid, name, *_ in records if gid not in groups})
    if orphans:
        raise MocapFormatError(path, f"malformed C3D: parameters {orphans} belong to no declared group")
    params = {f"{groups[gid]}:{name}": (kind, dims, data) for gid, name, kind, dims, data in records}

    def number(key: str) -> float | None:
        if key not in params:
            return None
        kind, _dims, data = params[key]
        if kind == 4 and len(data) >= 4:
            return _float(data[:4], processor)
        if kind == 2 and len(data) >= 2:
            return struct.unpack(e + "h", data[:2])[0]
        if kind == 1 and len(data) >= 1:
            return data[0]
        return None

    def ints(key: str) -> list[int]:
        kind, _dims, data = params.get(key, (0, (), b""))
        return list(struct.unpack(f"{e}{len(data) // 2}H", data[: len(data) // 2 * 2])) if kind == 2 else []

    scale = number("POINT:SCALE")
    if scale is None:
        scale = _float(head[12:16], processor)
    frames = number("POINT:FRAMES")
    if frames is not None and frames < 0:  # an unsigned count stored as a signed 16-bit integer
        frames += 65536
    if frames == 65535 or frames is None:
        trial_start, trial_end = ints("TRIAL:ACTUAL_START_FIELD"), ints("TRIAL:ACTUAL_END_FIELD")
        long_frames = number("POINT:LONG_FRAMES")
        if len(trial_start) >= 2 and len(trial_end) >= 2:
            frames = (trial_end[0] + 65536 * trial_end[1]) - (trial_start[0] + 65536 * trial_start[1]) + 1
        elif long_frames is not None:
            frames = long_frames
        elif frames is None:
            frames = words[4] - words[3] + 1
    if not np.isfinite(frames) or int(frames) < 0:
        raise MocapFormatError(path, f"malformed C3D: frame count {frames}")
    layout = _Layout(
        first_frame=words[3],
        n_frames=int(frames),
        n_points=words[1],
        analog_per_frame=words[2],
        data_offset=(words[8] - 1) * BLOCK,
        word=4 if scale < 0 else 2,
    )
    if layout.data_offset < end:
        raise MocapFormatError(
            path,
            f"malformed C3D: the data section (block {words[8]}) starts inside the "
            f"parameter section (blocks {head[0]}..{end // BLOCK})",
        )
    return layout, params


def _strings(group: dict, key: str) -> list[str]:
    """A CHAR parameter and its continuations (LABELS, LABELS2, LABELS3, ...) as one list of strings."""
    out: list[str] = []
    for k in [key] + [f"{key}{i}" for i in range(2, 100)]:
        if k not in group:
            break
        value = group[k]["value"]
        out += [str(v).strip() for v in (value if isinstance(value, list) else [value])]
    return out


def _number(group: dict | None, key: str) -> float | None:
    if not group or key not in group:
        return None
    value = np.asarray(group[key]["value"], dtype=float).ravel()
    return float(value[0]) if value.size else None


def _unique(names: list[str], fallback: str) -> tuple[list[str], dict[str, str]]:
    """Empty names → `<fallback><i>`; a repeated name → `name (2)`, `name (3)`, ... in file order."""
    out: list[str] = []
    renamed: dict[str, str] = {}
    taken = set()
    for i, name in enumerate(names):
        name = name or f"{fallback}{i + 1}"
        new, k = name, 1
        while new in taken:
            k += 1
            new = f"{name} ({k})"
        if new != name:
            renamed[new] = name
        taken.add(new)
        out.append(new)
    return out, renamed


def _events(path, params: Any, times: np.ndarray, rate: float, header_events: dict) -> list[Event]:
    """EVENT group → events on the capture clock (frame 1 = 0 s, as `times`), with the nearest frame."""
    group = params.get("EVENT")
    if group is not None and "TIMES" in group:
        used = _number(group, "USED")
        t = np.asarray(group["TIMES"]["value"], dtype=np.float64)
        if t.size % 2:
            raise MocapFormatError(path, f"EVENT:TIMES holds {t.size} numbers, not (minutes, seconds) pairs")
        t = t.reshape(2, -1)
        n = t.shape[1] if used is None else min(int(used), t.shape[1])
        seconds = t[0, :n] * 60.0 + t[1, :n]
        labels, contexts = _strings(group, "LABELS"), _strings(group, "CONTEXTS")
    else:  # only the header's event block (up to 18 events, 4-character labels)
        keep = [i for i, label in enumerate(header_events.get("events_label", ())) if str(label).strip()]
        seconds = np.asarray(header_events.get("events_time", ()), dtype=np.float64)[keep]
        labels, contexts, n = [str(header_events["events_label"][i]).strip() for i in keep], [], len(keep)
    if n == 0:
        return []
    frames = np.zeros(n, np.int64)
    if times.size:
        frames = np.clip(np.rint((seconds - times[0]) * rate), 0, times.size - 1).astype(np.int64)
    pad = [""] * n
    return [
        Event(name, float(s), int(f), ctx)
        for name, s, f, ctx in zip((labels + pad)[:n], seconds, frames, (contexts + pad)[:n])
    ]


def read_c3d(path: str | Path, *, allow_truncated: bool = False, units: str | None = None) -> Trial:
    """Read a C3D file → `Trial` (markers in metres, analog channels, events); rules in the module docstring.

    allow_truncated: read the complete frames of a file cut inside its data section (with a warning)
        instead of refusing it; a file cut in its header or parameters is always refused.
    units: "mm", "cm" or "m", overriding POINT:UNITS (for a file whose units are missing or wrong).
    """
    try:
        import ezc3d
    except ImportError as exc:  # a declared dependency; say so rather than fail in the sniffer
        raise MocapFormatError(path, f"reading C3D needs the ezc3d package ({exc})") from exc
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as fh:
            head = fh.read(BLOCK)
            if len(head) >= 2 and head[0] >= 2:
                fh.seek((head[0] - 1) * BLOCK)
                param_head = fh.read(4)
                n_blocks = param_head[2] if len(param_head) >= 3 else 0
                fh.seek(0)
                head = fh.read((head[0] - 1 + max(n_blocks, 1)) * BLOCK)
    except OSError as exc:
        raise MocapFormatError(path, f"cannot read file: {exc.strerror or exc}") from exc
    layout, _raw = _scan(path, size, head)
    frame_bytes = (4 * layout.n_points + layout.analog_per_frame) * layout.word
    need = layout.data_offset + layout.n_frames * frame_bytes
    n_frames = layout.n_frames
    if size < need:
        whole = max(0, (size - layout.data_offset) // frame_bytes) if frame_bytes else 0
        problem = (
            f"truncated C3D: {size} bytes, but {layout.n_frames} frames of {layout.n_points} points and "
            f"{layout.analog_per_frame} analog samples need {need}; {whole} whole frames are present"
        )
        if not allow_truncated:
            raise MocapFormatError(path, problem)
        warnings.warn(f"{path}: {problem}: reading those", stacklevel=2)
        n_frames = whole
    try:
        c3d = ezc3d.c3d(str(path))
        params = c3d["parameters"]
        points = c3d["data"]["points"]
        residuals = c3d["data"]["meta_points"]["residuals"]
        analogs = c3d["data"]["analogs"]
        header = c3d["header"]
    except _EZC3D_ERRORS as exc:
        raise MocapFormatError(path, f"ezc3d cannot read it ({type(exc).__name__}: {exc})") from exc
    return _trial(path, layout, n_frames, params, points, residuals, analogs, header, units)


def _trial(
    path,
    layout: _Layout,
    n_frames: int,
    params,
    points: np.ndarray,
    residuals: np.ndarray,
    analogs: np.ndarray,
    header,
    units: str | None,
) -> Trial:
    if points.shape[2] != n_frames or points.shape[1] != layout.n_points:
        raise MocapFormatError(
            path,
            f"ezc3d read {points.shape[2]} frames of {points.shape[1]} points; the file "
            f"declares {n_frames} frames of {layout.n_points}",
        )
    point = params["POINT"]
    rate = _number(point, "RATE") or float(header["points"]["frame_rate"])
    if not (np.isfinite(rate) and rate > 0):
        raise MocapFormatError(path, f"POINT:RATE is {rate}: not a frame rate")
    # units
    raw_units = (_strings(point, "UNITS") or [""])[0]
    unit = (units if units is not None else raw_units).strip().lower()
    if not unit:
        warnings.warn(f"{path}: POINT:UNITS is empty; reading the positions as mm", stacklevel=3)
        unit = "mm"
    if unit not in UNITS:
        raise MocapFormatError(path, f"POINT:UNITS {unit!r} is not a length unit read here ({', '.join(UNITS)})")
    # labels, model outputs
    m = layout.n_points
    labels = (_strings(point, "LABELS") + [""] * m)[:m]
    outputs = {g.lower(): [lb for lb in _strings(point, g) if lb in labels] for g in MODEL_OUTPUT_GROUPS}
    outputs = {g: names for g, names in outputs.items() if names}
    model = {lb for names in outputs.values() for lb in names}
    keep = [i for i, lb in enumerate(labels) if lb not in model or not lb]
    # ezc3d's (4, M, T) → (T, K, 3) metres; gaps: residual < 0, any NaN, exact zero triplet
    sel = slice(None) if len(keep) == m else keep
    p0, p1, p2 = points[0, sel], points[1, sel], points[2, sel]
    gap = np.isnan(p0) | np.isnan(p1) | np.isnan(p2) | ((p0 == 0.0) & (p1 == 0.0) & (p2 == 0.0))  # (K, T)
    if residuals.size:
        gap |= residuals[0, sel] < 0
    xyz = np.empty((n_frames, len(keep), 3))
    np.divide(points[:3, sel].transpose(2, 1, 0), UNITS[unit], out=xyz)
    xyz[gap.T] = np.nan
    if xyz.size and max(np.fmax.reduce(xyz, axis=None), -np.fmin.reduce(xyz, axis=None)) > MAX_COORDINATE_M:
        bad = ~(np.abs(xyz) <= MAX_COORDINATE_M) & ~gap.T[..., None]  # inf too; NaN (a gap) is not
        f, j, _ = np.argwhere(bad)[0]
        raise MocapFormatError(
            path,
            f"point {labels[keep[j]]!r} is at {(xyz[f, j] * UNITS[unit]).tolist()} {unit}: "
            f"not a position (non-finite or farther than {MAX_COORDINATE_M:g} m)",
            frame=int(f),
        )
    # duplicates: identical samples (with data) → dropped; repeated labels → suffixed. Candidates share the
    # values at a few frames and the gap count; only those are compared in full.
    probe = xyz[np.linspace(0, n_frames - 1, min(n_frames, 8)).astype(int)]
    counts = gap.sum(axis=1)
    seen: dict[bytes, list[int]] = {}
    duplicates: list[list[str]] = []
    cols = []
    for j in range(len(keep)):
        if counts[j] < n_frames:
            key = probe[:, j].tobytes() + counts[j].tobytes()
            same = next((k for k in seen.get(key, ()) if np.array_equal(xyz[:, k], xyz[:, j], equal_nan=True)), None)
            if same is not None:
                duplicates.append([labels[keep[j]], labels[keep[same]]])
                continue
            seen.setdefault(key, []).append(j)
        cols.append(j)
    names, renamed = _unique([labels[keep[j]] for j in cols], "point")
    markers = xyz if len(cols) == len(keep) else xyz[:, cols]
    first0 = max(layout.first_frame - 1, 0)
    times = (first0 + np.arange(n_frames)) / rate
    # analog channels at their own rate
    analog = None
    agroup = params.get("ANALOG")
    if analogs.ndim == 3 and analogs.shape[1] and analogs.shape[2]:
        n_ch, n_samp = analogs.shape[1:]
        arate = _number(agroup, "RATE") or float(header["analogs"]["frame_rate"])
        if not (np.isfinite(arate) and arate > 0):
            raise MocapFormatError(path, f"ANALOG:RATE is {arate}: not a sample rate")
        per_frame = layout.analog_per_frame // n_ch  # samples per 3D frame: the first one is at times[0]
        anames, arenamed = _unique((_strings(agroup, "LABELS") + [""] * n_ch)[:n_ch], "analog")
        aunits = (_strings(agroup, "UNITS") + [""] * n_ch)[:n_ch]
        analog = Analog(
            rate=arate,
            values=np.ascontiguousarray(analogs[0].T, dtype=np.float64),
            names=anames,
            units=aunits,
            times=(first0 * per_frame + np.arange(n_samp)) / arate,
        )
        if arenamed:
            renamed |= {f"analog {k}": v for k, v in arenamed.items()}
    events = _events(path, params, times, rate, header.get("events", {}))
    info: dict[str, Any] = {
        "first_frame": layout.first_frame,
        "POINT:RATE": rate,
        "POINT:UNITS": raw_units,
        "units_read": unit,
    }
    if analog is not None:
        info["ANALOG:RATE"] = analog.rate
    for group, key in (("SUBJECTS", "NAMES"), ("MANUFACTURER", "COMPANY"), ("MANUFACTURER", "SOFTWARE")):
        if group in params:
            found = {k.upper(): v for k, v in params[group].items()}
            if key in found and isinstance(found[key]["value"], list) and found[key]["value"]:
                info[f"{group}:{key}"] = [str(v).strip() for v in found[key]["value"]]
    if outputs:
        info["model_outputs"] = outputs
    if duplicates:
        info["duplicates"] = duplicates
    if renamed:
        info["renamed"] = renamed
    source = {"path": str(path), "format": "c3d", "header": info}
    return Trial(times, markers, names, rate, source=source, events=events, analog=analog)
