"""Trial ⇄ MCAP, the canonical store (layout in docs/formats.md).

`/mocap/markers`: one `foxglove.PointCloud` per frame (FLOAT64 x, y, z; NaN for a gap), so Rerun and
Foxglove show the markers as points. `/mocap/bodies/<name>`: one `foxglove.FrameTransform` per tracked
frame of a 6D body. `/mocap/analog`: one `agbr.AnalogBlock` (protobuf) per block of analog samples.
Metadata record `agbr.trial`: names, rate, units, conditions, source header, and when the trial has
them its start time, events and analog channel list (JSON). Attachments carry the exact float64 times,
body poses and analog times, which nanosecond timestamps and quaternions cannot hold bit for bit.
Log times are the capture's own clock when the trial knows its start: start_time + times, in ns.

Messages are serialised with NumPy a chunk at a time (field order is free in protobuf, so a constant
prefix from the official serializer, then the data, then the timestamp) and written as whole chunks by
`mcap_chunks.ChunkedWriter`; reading decodes the same fixed layout in bulk from the chunks
(`_read_chunked`) and reads any other file message by message (`_read_messages`). No per-frame Python.
"""

from __future__ import annotations

import contextlib
import json
import struct
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_protobuf.schema import build_file_descriptor_set
from zstandard import ZstdError

from .atomic import atomic_open
from .errors import MocapFormatError
from .mcap_chunks import (
    ChannelMessages,
    ChunkedWriter,
    ChunkError,
    MessageBlock,
    NotChunked,
    data_section_intact,
    read_chunks,
)
from .trial import Analog, Event, Trial

MARKERS_TOPIC = "/mocap/markers"
BODY_TOPIC = "/mocap/bodies/"
ANALOG_TOPIC = "/mocap/analog"
ANALOG_SCHEMA = "agbr.AnalogBlock"
ANALOG_BLOCK = 1024  # analog samples per message
METADATA_NAME = "agbr.trial"
LAYOUT_VERSION = "1"
WORLD = "world"
# what the mcap reader, protobuf and the decompressors raise on a damaged file (lz4 raises RuntimeError)
# (a damaged length field makes the reader ask for an absurd size: OverflowError / MemoryError)
_READ_ERRORS = (
    McapError,
    EOFError,
    ValueError,
    KeyError,
    IndexError,
    UnicodeDecodeError,
    struct.error,
    DecodeError,
    ZstdError,
    RuntimeError,
    OverflowError,
    MemoryError,
)
CHUNK_SIZE = 4 * 1024 * 1024  # bytes of records per MCAP chunk


_VARINT_LIMITS = np.array([1 << (7 * k) for k in range(1, 10)], np.uint64)


def _varint_lengths(values: np.ndarray) -> np.ndarray:
    """Bytes of the protobuf varint of each non-negative int (1 for 0)."""
    return np.searchsorted(_VARINT_LIMITS, values.astype(np.uint64), side="right") + 1


def _varint_bytes(values: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """Protobuf varints of non-negative ints by byte position → ([byte j of every value, (T,) uint8, for j
    up to the longest], (T,) lengths); a value's bytes past its length are 0."""
    v = values.astype(np.uint64)
    length = np.ones(v.size, np.int64)
    columns = []
    while True:
        rest = v >> np.uint64(7)
        more = rest > 0
        columns.append((v & np.uint64(0x7F)).astype(np.uint8) | (more.astype(np.uint8) << 7))
        if not more.any():
            return columns, length
        length += more
        v = rest


def _varint(n: int) -> bytes:
    return bytes(int(column[0]) for column in _varint_bytes(np.array([n]))[0])


def _seconds_nanos(ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(seconds, nanoseconds) of int64 ns; the nanoseconds by subtraction (int64 `%` is several times slower)."""
    sec = ns // 1_000_000_000
    return sec, ns - sec * 1_000_000_000


def _timestamp_lengths(ns: np.ndarray) -> np.ndarray:
    """Bytes of each frame's `timestamp` field (what `_timestamp_fields` writes)."""
    sec, nano = _seconds_nanos(ns)
    return 4 + _varint_lengths(sec) + _varint_lengths(nano)


def _timestamp_fields(ns: np.ndarray, out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Serialized `timestamp` field (1: google.protobuf.Timestamp) per frame → ((T, 24) bytes, (T,) lengths):
    tag, length, then seconds (tag 1) and nanos (tag 2), both always written. Written into `out` when given
    ((T, 24) uint8, e.g. the tail of message rows; its bytes past each field are left as they are), else
    into zeros. Column by column: every store is one pass over the frames."""
    n = ns.size
    sec, nano = _seconds_nanos(ns)
    sec_bytes, sec_len = _varint_bytes(sec)
    nano_bytes, nano_len = _varint_bytes(nano)
    buf = np.zeros((n, 24), np.uint8) if out is None else out
    buf[:, 0], buf[:, 1], buf[:, 2] = 0x0A, 2 + sec_len + nano_len, 0x08  # body < 128 bytes: 1 length byte
    lo, hi = (int(sec_len.min()), int(sec_len.max())) if n else (1, 0)
    for length in range(lo, hi + 1):  # the seconds' length changes every 2^(7k) s: one group or two
        rows = slice(None) if lo == hi else np.flatnonzero(sec_len == length)
        for j in range(length):
            buf[rows, 3 + j] = sec_bytes[j][rows]
        buf[rows, 3 + length] = 0x10
        for j, column in enumerate(nano_bytes):
            buf[rows, 4 + length + j] = column[rows]
    return buf, 4 + sec_len + nano_len


def _stamped(
    fixed: Callable[[int, int, np.ndarray], None], width: int, ns: np.ndarray, sequence: np.ndarray
) -> MessageBlock:
    """Messages = `width` bytes written by `fixed(a, b, out)` (the same layout for every message) followed
    by each message's timestamp field; built chunk by chunk by the writer."""

    def fill(a: int, b: int, out: np.ndarray) -> None:
        fixed(a, b, out[:, :width])
        _timestamp_fields(ns[a:b], out=out[:, width:])

    return MessageBlock(ns, sequence, width + _timestamp_lengths(ns), width + 24, fill)


def _time_ns(times: np.ndarray) -> np.ndarray:
    return np.round(times * 1e9).astype(np.int64)


def _origin_ns(start_time: float | None) -> int:
    """Log time (ns) of `times == 0`: the start time's exact float value in ns, rounded; 0 when unknown."""
    return 0 if start_time is None else round(Fraction(start_time) * 10**9)


_ANALOG_FIELDS = [  # (name, number, type, repeated, message type)
    ("timestamp", 1, "TYPE_MESSAGE", False, ".google.protobuf.Timestamp"),  # time of the first sample
    ("first_sample", 2, "TYPE_UINT64", False, None),  # index of the first sample in the recording
    ("n_samples", 3, "TYPE_UINT32", False, None),
    ("n_channels", 4, "TYPE_UINT32", False, None),
    ("rate", 5, "TYPE_DOUBLE", False, None),  # samples per second
    ("names", 6, "TYPE_STRING", True, None),
    ("units", 7, "TYPE_STRING", True, None),
    ("values", 8, "TYPE_DOUBLE", True, None),  # n_samples × n_channels, sample-major (packed float64)
]


@cache
def analog_block_class() -> type:
    """The protobuf message class of `/mocap/analog` (built from a descriptor: no generated module)."""
    fdp = descriptor_pb2.FileDescriptorProto(
        name="agbr/AnalogBlock.proto", package="agbr", syntax="proto3", dependency=["google/protobuf/timestamp.proto"]
    )
    msg = fdp.message_type.add(name="AnalogBlock")
    fd = descriptor_pb2.FieldDescriptorProto
    for name, number, kind, repeated, type_name in _ANALOG_FIELDS:
        field = msg.field.add(
            name=name, number=number, type=getattr(fd, kind), label=fd.LABEL_REPEATED if repeated else fd.LABEL_OPTIONAL
        )
        if type_name:
            field.type_name = type_name
    pool = descriptor_pool.DescriptorPool()
    pool.AddSerializedFile(timestamp_pb2.DESCRIPTOR.serialized_pb)
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(ANALOG_SCHEMA))


def _analog_messages(analog: Analog, ns: np.ndarray) -> list[tuple[int, int, bytes]]:
    """(sample index, log time, message) per block of ANALOG_BLOCK samples. The values field is the block's
    float64 bytes as they are (a packed repeated double is exactly that), after the small fields."""
    cls = analog_block_class()
    out = []
    n_ch = len(analog.names)
    for s in range(0, analog.values.shape[0], ANALOG_BLOCK):
        block = np.ascontiguousarray(analog.values[s : s + ANALOG_BLOCK], "<f8")
        t = int(ns[s])
        head = cls(
            first_sample=s,
            n_samples=block.shape[0],
            n_channels=n_ch,
            rate=analog.rate,
            names=analog.names,
            units=analog.units,
        )
        head.timestamp.seconds, head.timestamp.nanos = divmod(t, 1_000_000_000)
        out.append((s, t, head.SerializeToString() + b"\x42" + _varint(block.nbytes) + block.tobytes()))
    return out


@cache
def _pointcloud_head(m: int) -> np.ndarray:
    """The bytes of every PointCloud message before its `data`: frame `world`, identity pose, stride 24,
    fields x, y, z FLOAT64 (from the official serializer), then the tag and length of `data` (field 6)."""
    template = PointCloud(
        frame_id=WORLD,
        point_stride=24,
        fields=[PackedElementField(name=a, offset=8 * i, type=PackedElementField.FLOAT64) for i, a in enumerate("xyz")],
    )
    template.pose.orientation.w = 1.0
    return np.frombuffer(template.SerializeToString() + b"\x32" + _varint(24 * m), np.uint8)


def _transform_head(name: str) -> bytes:
    return FrameTransform(parent_frame_id=WORLD, child_frame_id=name).SerializeToString()


def _pointcloud_block(markers: np.ndarray, ns: np.ndarray) -> MessageBlock:
    """One `foxglove.PointCloud` per frame: the constant head, the frame's (M, 3) float64 markers as the
    `data` field, then the timestamp; sequence = frame index."""
    n, m = markers.shape[:2]
    head = _pointcloud_head(m)

    def fixed(a: int, b: int, out: np.ndarray) -> None:
        out[:, : head.size] = head
        if m:
            out[:, head.size :].view("<f8").reshape(b - a, m, 3)[...] = markers[a:b]

    return _stamped(fixed, head.size + 24 * m, ns, np.arange(n))


def _transform_block(name: str, pose: np.ndarray, ns: np.ndarray) -> MessageBlock:
    """One `foxglove.FrameTransform` per tracked frame (all fields written, then the timestamp)."""
    idx = np.flatnonzero(np.all(np.isfinite(pose), axis=(1, 2)))
    head = _transform_head(name)
    rec = _transform_dtype(len(head))
    block = np.zeros(idx.size, rec)
    block["h"] = np.frombuffer(head, np.uint8)
    block["tt"], block["rt"] = (0x22, 27), (0x2A, 36)  # fields 4 (Vector3) and 5 (Quaternion)
    block["t"]["k"], block["r"]["k"] = (0x09, 0x11, 0x19), (0x09, 0x11, 0x19, 0x21)
    block["t"]["v"] = pose[idx, :3, 3]
    if idx.size:
        from scipy.spatial.transform import Rotation  # lazy: ~0.2 s of every conversion worker's start-up

        block["r"]["v"] = Rotation.from_matrix(pose[idx, :3, :3]).as_quat()  # x, y, z, w as Foxglove
    rows = block.view(np.uint8).reshape(idx.size, rec.itemsize)

    def fixed(a: int, b: int, out: np.ndarray) -> None:
        out[...] = rows[a:b]

    return _stamped(fixed, rec.itemsize, ns[idx], idx)


def _transform_dtype(head: int) -> np.dtype:
    return np.dtype(
        [
            ("h", np.uint8, head),
            ("tt", np.uint8, 2),
            ("t", [("k", "u1"), ("v", "<f8")], 3),
            ("rt", np.uint8, 2),
            ("r", [("k", "u1"), ("v", "<f8")], 4),
        ]
    )


def _jsonable(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, sort_keys=True)


#: `agbr.trial` fields written only when the trial has them (the others always are)
_OPTIONAL_FIELDS = frozenset({"start_time", "events", "analog"})


def write_mcap(
    trial: Trial,
    path: str | Path,
    extra_metadata: dict[str, Any] | None = None,
    *,
    compression: str = "lz4",
    exact_copies: bool = True,
) -> Path:
    """Write `trial` as MCAP (atomically). `extra_metadata` values (JSON-able) join the `agbr.trial` record;
    its keys must not be the record's own fields (ValueError).

    compression: "lz4" (default: fast, ~15 % smaller than none), "zstd" (~30 % smaller, slower) or "none".
    exact_copies: attach the float64 times, body poses and analog times so the round trip is bit-exact
    (without them times come from nanosecond log times, poses from quaternions).
    Log times are `start_time + times` in ns when `trial.start_time` is known, else `times` in ns.
    """
    origin = _origin_ns(trial.start_time)
    analog = trial.analog
    for what, t in (("trial", trial.times), ("analog", analog.times if analog is not None else trial.times[:0])):
        if t.size and not (
            np.all(np.isfinite(t))
            and float(np.abs(t).max()) * 1e9 < 2**63  # the times alone in ns (`_time_ns`), before the origin
            and origin + round(float(t.min()) * 1e9) >= 0
            and origin + round(float(t.max()) * 1e9) < 2**63
        ):
            raise MocapFormatError(
                trial.path,
                f"MCAP log times need finite {what} times at or after "
                f"{'the start time' if trial.start_time is not None else '0'}, within 2^63 ns (292 years)",
            )
    ns = origin + _time_ns(trial.times)
    meta = {
        "layout_version": LAYOUT_VERSION,
        "units": "m",
        "rate": repr(trial.rate),
        "n_frames": str(trial.n_frames),
        "marker_names": json.dumps(trial.marker_names),
        "bodies": json.dumps(list(trial.bodies)),
        "conditions": json.dumps(trial.conditions, sort_keys=True),
        "source": json.dumps(trial.source, sort_keys=True, default=str),
    }
    if trial.start_time is not None:
        meta["start_time"] = repr(trial.start_time)
    if trial.events:
        meta["events"] = json.dumps([list(e) for e in trial.events])
    if analog is not None:
        meta["analog"] = json.dumps(
            {
                "rate": analog.rate,
                "names": analog.names,
                "units": analog.units,
                "n_samples": int(analog.values.shape[0]),
            }
        )
    extra = {str(k): _jsonable(v) for k, v in (extra_metadata or {}).items()}
    taken = sorted(set(extra) & (set(meta) | _OPTIONAL_FIELDS))
    if taken:
        raise ValueError(f"extra_metadata keys {taken} are the layout's own fields of {METADATA_NAME}")
    meta |= extra
    with atomic_open(path, "wb") as fh, ChunkedWriter(fh, compression=compression, chunk_size=CHUNK_SIZE) as writer:
        writer.start(profile="", library="agbr-rerun")
        schema = writer.register_schema(
            "foxglove.PointCloud", "protobuf", build_file_descriptor_set(PointCloud).SerializeToString()
        )
        channel = writer.register_channel(MARKERS_TOPIC, "protobuf", schema)
        writer.add_messages(channel, _pointcloud_block(trial.markers, ns))
        if trial.bodies:
            schema = writer.register_schema(
                "foxglove.FrameTransform", "protobuf", build_file_descriptor_set(FrameTransform).SerializeToString()
            )
            for name, pose in trial.bodies.items():
                channel = writer.register_channel(BODY_TOPIC + name, "protobuf", schema)
                writer.add_messages(channel, _transform_block(name, pose, ns))
        if analog is not None:
            schema = writer.register_schema(
                ANALOG_SCHEMA, "protobuf", build_file_descriptor_set(analog_block_class()).SerializeToString()
            )
            channel = writer.register_channel(
                ANALOG_TOPIC,
                "protobuf",
                schema,
                metadata={
                    "rate": repr(analog.rate),
                    "names": json.dumps(analog.names),
                    "units": json.dumps(analog.units),
                },
            )
            for k, (_s, t, msg) in enumerate(_analog_messages(analog, origin + _time_ns(analog.times))):
                writer.add_message(channel, t, msg, t, k)
        writer.add_metadata(METADATA_NAME, meta)
        if exact_copies:
            writer.add_attachment(
                0, 0, "agbr/times.f64", "application/octet-stream", trial.times.astype("<f8").tobytes()
            )
        for name, pose in trial.bodies.items() if exact_copies else ():
            writer.add_attachment(
                0, 0, f"agbr/bodies/{name}.f64", "application/octet-stream", pose.astype("<f8").tobytes()
            )
        if exact_copies and analog is not None:
            writer.add_attachment(
                0, 0, "agbr/analog/times.f64", "application/octet-stream", analog.times.astype("<f8").tobytes()
            )
        writer.finish()
    return Path(path)


@contextlib.contextmanager
def _mcap_file(path: str | Path):
    """`path` opened for reading; an OS or MCAP error inside the block as a `MocapFormatError` naming it."""
    try:
        with open(path, "rb") as fh:
            yield fh
    except MocapFormatError:
        raise
    except OSError as exc:
        raise MocapFormatError(path, f"cannot read file: {exc.strerror or exc}") from exc
    except _READ_ERRORS as exc:
        raise MocapFormatError(path, f"not a readable MCAP ({type(exc).__name__}: {exc})") from exc


def read_mcap_head(path: str | Path) -> tuple[dict[str, str], str | None]:
    """The `agbr.trial` metadata record and the chunks' compression ("lz4", "zstd" or "none", from the chunk
    indexes; None with no indexed chunks or several kinds), from one read of the summary section."""
    with _mcap_file(path) as fh:
        reader = make_reader(fh)
        meta = next((dict(r.metadata) for r in reader.iter_metadata() if r.name == METADATA_NAME), None)
        summary = reader.get_summary()  # read once, by iter_metadata when the file is indexed
    if meta is None:
        raise MocapFormatError(path, f"no {METADATA_NAME} metadata record: not written by agbr-rerun")
    kinds = {c.compression or "none" for c in summary.chunk_indexes} if summary is not None else set()
    return meta, (kinds.pop() if len(kinds) == 1 else None)


def read_mcap_metadata(path: str | Path) -> dict[str, str]:
    """The `agbr.trial` metadata record only (cheap: read from the summary section when indexed)."""
    return read_mcap_head(path)[0]


_XYZ = PointCloud(
    fields=[PackedElementField(name=a, offset=8 * i, type=PackedElementField.FLOAT64) for i, a in enumerate("xyz")]
).fields


def _points(msg: PointCloud, n_markers: int, path, frame: int) -> bytes:
    if msg.point_stride == 24 and msg.fields == _XYZ:  # our own layout: the data is the (M, 3) block
        data = msg.data
    else:
        fields = {f.name: (f.offset, f.type) for f in msg.fields}
        if not all(fields.get(a, (0, 0))[1] == PackedElementField.FLOAT64 for a in "xyz") or msg.point_stride <= 0:
            raise MocapFormatError(path, "PointCloud without FLOAT64 x, y, z fields", frame=frame)
        dt = np.dtype(
            {
                "names": list("xyz"),
                "formats": ["<f8"] * 3,
                "offsets": [fields[a][0] for a in "xyz"],
                "itemsize": msg.point_stride,
            }
        )
        pts = np.frombuffer(msg.data, dt)
        data = np.stack([pts[a] for a in "xyz"], axis=1).tobytes()
    if len(data) != 24 * n_markers:
        raise MocapFormatError(path, f"{len(data) // 24} points, expected {n_markers} markers", frame=frame)
    return data


def _trial_fields(meta: dict[str, str], path) -> tuple[float | None, list[Event], dict[str, Any] | None]:
    """start_time, events and the analog channel list from the metadata (absent in older files)."""
    try:
        start = float(meta["start_time"]) if "start_time" in meta else None
        events = [Event(str(e[0]), float(e[1]), int(e[2]), str(e[3])) for e in json.loads(meta.get("events", "[]"))]
        analog = json.loads(meta["analog"]) if "analog" in meta else None
        if analog is not None:
            analog = {
                "rate": float(analog["rate"]),
                "names": [str(n) for n in analog["names"]],
                "units": [str(u) for u in analog["units"]],
                "n_samples": int(analog["n_samples"]),
            }
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise MocapFormatError(
            path, f"bad {METADATA_NAME} metadata: start_time, events or analog ({type(exc).__name__}: {exc})"
        ) from exc
    return start, events, analog


def _analog(
    path, spec: dict[str, Any], blocks: dict[int, tuple[int, np.ndarray]], times_blob: bytes | None, origin: int
) -> Analog:
    n, n_ch = spec["n_samples"], len(spec["names"])
    starts = sorted(blocks)
    if n == 0:
        values, times = np.zeros((0, n_ch)), np.zeros(0)
    else:
        ends = [s + len(blocks[s][1]) for s in starts]
        if not starts or starts[0] != 0 or ends[-1] != n or any(e != s for e, s in zip(ends, starts[1:])):
            raise MocapFormatError(
                path,
                f"{ANALOG_TOPIC}: blocks cover samples {list(zip(starts, ends))[:5]}..., "
                f"expected 0..{n} without gaps or overlaps",
            )
        values = np.concatenate([blocks[s][1] for s in starts])
        times = np.concatenate(
            [(blocks[s][0] - origin) / 1e9 + np.arange(len(blocks[s][1])) / spec["rate"] for s in starts]
        )
    return Analog(spec["rate"], values, spec["names"], spec["units"], _exact(times_blob, (n,), times))


@dataclass
class _Messages:
    """What the messages of an agbr MCAP hold: markers (T, M, 3), log times (T,) ns, each body's tracked
    frames and (x, y, z, qx, qy, qz, qw), and the analog blocks by first sample → (timestamp ns, values)."""

    markers: np.ndarray
    log_ns: np.ndarray
    tracked: dict[str, tuple[np.ndarray, np.ndarray]]
    blocks: dict[int, tuple[int, np.ndarray]]


def _analog_block(data: bytes, spec: dict[str, Any], i: int, path) -> tuple[int, int, np.ndarray]:
    """One `/mocap/analog` message → (first sample, timestamp ns, values (n_samples, n_channels))."""
    block = analog_block_class().FromString(data)
    n_ch = len(spec["names"])
    if block.n_channels != n_ch or len(block.values) != block.n_samples * n_ch:
        raise MocapFormatError(
            path,
            f"{ANALOG_TOPIC} message {i}: {len(block.values)} values for "
            f"{block.n_samples} samples of {block.n_channels} channels, "
            f"expected {n_ch} channels",
        )
    stamp = block.timestamp.seconds * 1_000_000_000 + block.timestamp.nanos
    return block.first_sample, stamp, np.array(block.values).reshape(block.n_samples, n_ch)


def _read_messages(fh, path, names: list[str], n: int, body_names: list[str], analog_spec) -> _Messages:
    """The general path: every message through the official reader (CRC-checked) and protobuf, by
    sequence number; reads files of other writers and layouts (e.g. another PointCloud field layout)."""
    frames: dict[int, bytes] = {}
    log_ns: dict[int, int] = {}
    tracked: dict[str, dict[int, tuple[float, ...]]] = {b: {} for b in body_names}
    blocks: dict[int, tuple[int, np.ndarray]] = {}
    for _schema, channel, message in make_reader(fh, validate_crcs=True).iter_messages(log_time_order=False):
        i = message.sequence
        if channel.topic == MARKERS_TOPIC:
            frames[i] = _points(PointCloud.FromString(message.data), len(names), path, i)
            log_ns[i] = message.log_time
        elif channel.topic.startswith(BODY_TOPIC) and channel.topic[len(BODY_TOPIC) :] in tracked:
            tf = FrameTransform.FromString(message.data)
            t, q = tf.translation, tf.rotation
            tracked[channel.topic[len(BODY_TOPIC) :]][i] = (t.x, t.y, t.z, q.x, q.y, q.z, q.w)
        elif channel.topic == ANALOG_TOPIC and analog_spec is not None:
            first, stamp, values = _analog_block(message.data, analog_spec, i, path)
            blocks[first] = (stamp, values)
    if sorted(frames) != list(range(n)):
        missing = sorted(set(range(min(n, len(frames) + 1))) - set(frames))
        raise MocapFormatError(
            path, f"{len(frames)} {MARKERS_TOPIC} messages for {n} frames", frame=missing[0] if missing else None
        )
    markers = np.frombuffer(b"".join(frames[i] for i in range(n)), "<f8").reshape(n, len(names), 3).copy()
    return _Messages(
        markers,
        np.array([log_ns[i] for i in range(n)], np.int64),
        {
            b: (np.array(list(seen), np.int64), np.array(list(seen.values()), float).reshape(-1, 7))
            for b, seen in tracked.items()
        },
        blocks,
    )


def _tails_match(msgs: ChannelMessages, start: int, heads: np.ndarray) -> bool:
    """Does every message end, from payload byte `start`, with exactly the timestamp field of its log time?"""
    expected, lengths = _timestamp_fields(heads["log_time"].astype(np.int64))
    if not np.array_equal(heads["length"].astype(np.int64) - 22, start + lengths):
        return False
    for length in np.unique(lengths).tolist():
        rows = lengths == length
        if not np.array_equal(msgs.payloads(start, length, rows), expected[rows, :length]):
            return False
    return True


def _one_channel(by_topic: dict[str, list[int]], messages: dict[int, ChannelMessages], topic: str) -> ChannelMessages:
    ids = by_topic.get(topic, [])
    if len(ids) > 1:
        raise NotChunked(f"{len(ids)} channels on {topic}")
    return messages.get(ids[0], ChannelMessages()) if ids else ChannelMessages()


def _read_chunked(fh, path, names: list[str], n: int, body_names: list[str], analog_spec) -> _Messages:
    """The bulk path for the layout `write_mcap` writes: chunks decompressed on threads, message records
    located by the message indexes and decoded as fixed-layout NumPy rows (no per-frame Python). Raises
    NotChunked for anything else (the caller then takes the general path)."""
    channels, messages = read_chunks(fh)
    by_topic: dict[str, list[int]] = {}
    for channel_id, channel in channels.items():
        by_topic.setdefault(channel.topic, []).append(channel_id)
    m = len(names)
    clouds = _one_channel(by_topic, messages, MARKERS_TOPIC)
    heads = clouds.heads
    head = _pointcloud_head(m)
    if heads.size != n or not np.array_equal(heads["sequence"], np.arange(n)):
        raise NotChunked("markers are not one message per frame in frame order")
    if not (np.all(clouds.payloads(0, head.size) == head) and _tails_match(clouds, head.size + 24 * m, heads)):
        raise NotChunked("not our PointCloud layout")
    markers = clouds.payloads(head.size, 24 * m).view("<f8").reshape(n, m, 3)
    tracked = {}
    for name in body_names:
        moves = _one_channel(by_topic, messages, BODY_TOPIC + name)
        heads = moves.heads
        rec = _transform_dtype(len(_transform_head(name)))
        rows = moves.payloads(0, rec.itemsize).view(rec).reshape(-1)
        if not (
            np.all(rows["h"] == np.frombuffer(_transform_head(name), np.uint8))
            and np.all(rows["tt"] == (0x22, 27))
            and np.all(rows["rt"] == (0x2A, 36))
            and np.all(rows["t"]["k"] == (0x09, 0x11, 0x19))
            and np.all(rows["r"]["k"] == (0x09, 0x11, 0x19, 0x21))
            and _tails_match(moves, rec.itemsize, heads)
        ):
            raise NotChunked(f"not our FrameTransform layout on {BODY_TOPIC + name}")
        frames = heads["sequence"].astype(np.int64)
        if np.unique(frames).size != frames.size:
            raise NotChunked(f"repeated sequence numbers on {BODY_TOPIC + name}")
        tracked[name] = (frames, np.concatenate([rows["t"]["v"], rows["r"]["v"]], axis=1))
    blocks: dict[int, tuple[int, np.ndarray]] = {}
    if analog_spec is not None:
        analog = _one_channel(by_topic, messages, ANALOG_TOPIC)
        for k, seq in enumerate(analog.heads["sequence"].tolist()):
            first, stamp, values = _analog_block(analog.payload(k), analog_spec, seq, path)
            blocks[first] = (stamp, values)
    return _Messages(markers, clouds.heads["log_time"].astype(np.int64), tracked, blocks)


def read_mcap(path: str | Path) -> Trial:
    """Read an MCAP written by `write_mcap` → the same `Trial` (bit-exact values, names, rate, conditions,
    start time, events, analog channels). Files written before start time, events and analog were stored
    read as before (no start time, no events, no analog); files of other writers are read message by
    message (`_read_messages`)."""
    with _mcap_file(path) as fh:
        if not data_section_intact(fh):  # first: the metadata and attachments have no CRC of their own
            raise MocapFormatError(path, "corrupt MCAP: the data section does not match its CRC (DataEnd)")
    meta = read_mcap_metadata(path)
    try:
        names = json.loads(meta["marker_names"])
        body_names = json.loads(meta.get("bodies", "[]"))
        rate, n = float(meta["rate"]), int(meta["n_frames"])
        conditions, source = json.loads(meta.get("conditions", "{}")), json.loads(meta.get("source", "{}"))
        if not (
            isinstance(names, list)
            and isinstance(body_names, list)
            and isinstance(conditions, dict)
            and isinstance(source, dict)
            and all(isinstance(b, str) for b in body_names)
            and n >= 0
        ):
            raise ValueError("fields of the wrong type")
    except (KeyError, ValueError) as exc:
        raise MocapFormatError(path, f"bad {METADATA_NAME} metadata ({type(exc).__name__}: {exc})") from exc
    start_time, events, analog_spec = _trial_fields(meta, path)
    attachments: dict[str, bytes] = {}
    try:
        with open(path, "rb") as fh:
            try:
                got = _read_chunked(fh, path, names, n, body_names, analog_spec)
            except MocapFormatError:
                raise
            except (NotChunked, ChunkError, *_READ_ERRORS):  # not our layout, or damaged: the general path
                fh.seek(0)
                got = _read_messages(fh, path, names, n, body_names, analog_spec)
            fh.seek(0)
            for att in make_reader(fh).iter_attachments():
                attachments[att.name] = att.data
    except OSError as exc:
        raise MocapFormatError(path, f"cannot read file: {exc.strerror or exc}") from exc
    except _READ_ERRORS as exc:
        if isinstance(exc, MocapFormatError):
            raise
        raise MocapFormatError(path, f"corrupt MCAP ({type(exc).__name__}: {exc})") from exc
    ns = got.log_ns
    # our files: log time = origin + times; another writer's: times from its first frame
    origin = _origin_ns(start_time) if "layout_version" in meta else (int(ns[0]) if n else 0)
    times = _exact(attachments.get("agbr/times.f64"), (n,), (ns - origin) / 1e9)
    bodies = {}
    for b, (seen, values) in got.tracked.items():
        if np.any((seen < 0) | (seen >= n)):
            raise MocapFormatError(path, f"body {b!r} message outside frames 0..{n - 1}")
        bodies[b] = _exact(attachments.get(f"agbr/bodies/{b}.f64"), (n, 4, 4), None)
        if bodies[b] is None:  # no exact copy (another writer): rebuild from the transforms
            bodies[b] = np.full((n, 4, 4), np.nan)
            if seen.size:
                from scipy.spatial.transform import Rotation

                pose = np.zeros((len(values), 4, 4))
                pose[:, :3, :3] = Rotation.from_quat(values[:, 3:]).as_matrix()
                pose[:, :3, 3], pose[:, 3, 3] = values[:, :3], 1.0
                bodies[b][seen] = pose
    analog = None
    if analog_spec is not None:
        analog = _analog(path, analog_spec, got.blocks, attachments.get("agbr/analog/times.f64"), origin)
    source = {**source, "mcap": str(path)}
    return Trial(
        times,
        got.markers,
        names,
        rate,
        bodies=bodies,
        conditions=conditions,
        source=source,
        start_time=start_time,
        events=events,
        analog=analog,
    )


def _exact(blob: bytes | None, shape: tuple[int, ...], fallback: np.ndarray | None) -> np.ndarray | None:
    if blob is None or len(blob) != 8 * int(np.prod(shape)):
        return fallback
    return np.frombuffer(blob, "<f8").reshape(shape).astype(np.float64)
