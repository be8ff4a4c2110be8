"""MCAP records in bulk: a chunked writer that takes blocks of messages as NumPy arrays, and a chunk reader
that returns the message records of each channel as arrays of offsets into the decompressed chunks.

`ChunkedWriter` writes the records `mcap.writer.Writer` writes given the same calls (same chunk boundaries,
records, message indexes, chunk indexes, statistics, summary and CRCs; the same bytes for zstd and
uncompressed chunks, lz4 chunks framed with faster settings: `LZ4_FRAME`), but the message records of a
block are built with NumPy, and chunks are compressed and checksummed on worker threads (lz4, zstandard
and ISA-L's CRC-32 release the GIL) while the next chunk is built. The small records (header, schema, channel,
metadata, attachment, indexes, statistics, footer) are the `mcap` package's own record classes.

`read_chunks` reads every chunk listed in the summary (decompressed on threads, CRC-checked) and locates
every message record by the chunks' message indexes, checking that the indexes account for every message
record of each chunk; a file without that structure is `NotChunked`, for the caller's general path.
"""

from __future__ import annotations

import functools
import mmap
import os
import struct
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import IO

import lz4.frame
import numpy as np
import zstandard
from isal.isal_zlib import crc32  # zlib's CRC-32, 4x faster (ISA-L's SIMD code); frees the GIL
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import MCAP0_MAGIC

from . import threads
from .atomic import WriteBack

RECORD_HEAD = 9  # opcode (u8) + record length (u64)
MESSAGE_HEAD = RECORD_HEAD + 22  # + channel id (u16), sequence (u32), log time (u64), publish time (u64)
#: the head of a message record, as it is on disk (packed, little-endian)
MESSAGE_DTYPE = np.dtype(
    [
        ("op", "u1"),
        ("length", "<u8"),
        ("channel", "<u2"),
        ("sequence", "<u4"),
        ("log_time", "<u8"),
        ("publish_time", "<u8"),
    ]
)
_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])
_COMPRESSIONS = {"lz4": "lz4", "zstd": "zstd", "none": ""}
_BATCH_BYTES = 8 * 1024 * 1024  # message rows built at once (bounds the memory of a block; > a chunk)
#: how lz4 chunks are framed: lz4's fast acceleration 5 (`compression_level=-4`) in independent 256 KiB
#: blocks, where the official writer uses `lz4.frame.compress` defaults (acceleration 1, linked 64 KiB
#: blocks). Any LZ4 frame decoder reads both. Measured on a 4 MiB chunk of 20-marker frames (float64
#: coordinates, which lz4 barely compresses: 85 % of their size at best): 6.4 ms instead of 17.3, 2.0 % more
#: bytes (acceleration 2: 8.7 ms, +0.7 %; 9: 6.2 ms, +3.1 %).
LZ4_FRAME = {"compression_level": -4, "block_size": lz4.frame.BLOCKSIZE_MAX256KB, "block_linked": False}


def _compress(data: bytes, compression: str) -> tuple[bytes, int]:
    """(compressed chunk data, CRC-32 of the uncompressed data), as `mcap.writer.Writer` makes them (lz4 with
    `LZ4_FRAME`)."""
    crc = crc32(data)
    if compression == "lz4":
        return lz4.frame.compress(data, **LZ4_FRAME), crc
    if compression == "zstd":
        return zstandard.compress(data), crc
    return data, crc


def _message_records(channel_id: int, block, log, pub, sizes, s: int, e: int, out: np.ndarray) -> int:
    """Write the message records of messages s..e of `block` at the start of `out` (uint8) → their bytes
    (`sizes[s:e].sum()`)."""
    width = MESSAGE_HEAD + block.width
    rows = np.empty(e - s, np.dtype(MESSAGE_DTYPE.descr + [("data", "u1", (block.width,))]))
    rows["op"] = Opcode.MESSAGE
    rows["length"] = sizes[s:e] - RECORD_HEAD
    rows["channel"] = channel_id
    rows["sequence"] = block.sequence[s:e]
    rows["log_time"] = log[s:e]
    rows["publish_time"] = pub[s:e]
    block.fill(s, e, rows["data"])
    return compact(rows.view(np.uint8).reshape(e - s, width), sizes[s:e], out).size


def _assemble(pieces: list, size: int) -> bytes | memoryview:
    """A chunk's records (bytes, or the callables `_append` left to write them into a slice) → the `size`
    bytes they make, in one buffer."""
    if len(pieces) == 1 and not callable(pieces[0]):
        return pieces[0]
    buf = np.empty(size, np.uint8)
    at = 0
    for piece in pieces:
        if callable(piece):
            at += piece(buf[at:])
        else:
            buf[at : at + len(piece)] = np.frombuffer(piece, np.uint8)
            at += len(piece)
    return buf.data


def compact(rows: np.ndarray, lengths: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Rows (n, W) uint8 → the concatenation of `rows[i, :lengths[i]]` as one uint8 array (written at the
    start of `out` when given, which may be longer).

    One copy per run of equal lengths (a timestamp's varint length changes a few times a second, so runs
    are long): no per-row Python work."""
    n, width = rows.shape
    ends = np.cumsum(lengths)
    total = int(ends[-1]) if n else 0
    out = np.empty(total, np.uint8) if out is None else out[:total]
    if n == 0:
        return out
    if np.all(lengths == width):
        out[...] = rows.reshape(-1)
        return out
    cuts = np.flatnonzero(np.diff(lengths)) + 1
    starts = np.concatenate([[0], cuts])
    # Python ints for the loop (no NumPy scalar per run: this loop holds the GIL)
    firsts, widths = (ends - lengths)[starts].tolist(), lengths[starts].tolist()
    starts, stops = starts.tolist(), [*cuts.tolist(), n]
    for a, b, first, w in zip(starts, stops, firsts, widths):
        out[first : first + (b - a) * w].reshape(b - a, w)[...] = rows[a:b, :w]
    return out


@dataclass
class MessageBlock:
    """Messages of one channel, built on demand.

    log_time, publish_time (n,) ns; sequence (n,); lengths (n,) payload bytes; width ≥ max(lengths);
    fill(a, b, out) writes the payloads of messages a..b into `out` (b − a, width) uint8 (bytes past a
    message's length are ignored)."""

    log_time: np.ndarray
    sequence: np.ndarray
    lengths: np.ndarray
    width: int
    fill: Callable[[int, int, np.ndarray], None]
    publish_time: np.ndarray | None = None

    @classmethod
    def single(cls, log_time: int, data: bytes, sequence: int, publish_time: int | None = None) -> MessageBlock:
        payload = np.frombuffer(data, np.uint8)

        def fill(a: int, b: int, out: np.ndarray) -> None:
            out[0, : payload.size] = payload

        return cls(
            np.array([log_time], np.int64),
            np.array([sequence], np.int64),
            np.array([len(data)], np.int64),
            len(data),
            fill,
            None if publish_time is None else np.array([publish_time], np.int64),
        )


@dataclass
class _Chunk:
    """The chunk being built: its records in order (bytes, or callables that build a run of message records),
    size and per-channel message index."""

    pieces: list = field(default_factory=list)
    count: int = 0
    n_messages: int = 0
    start_time: int = 0
    end_time: int = 0
    index: dict[int, list[np.ndarray]] = field(default_factory=dict)


class ChunkedWriter:
    """An MCAP writer with the output of `mcap.writer.Writer(stream, chunk_size, compression)` (all indexes,
    statistics, summary offsets, chunk, data-section and summary CRCs: `enable_data_crcs=True`; lz4 chunks
    framed with `LZ4_FRAME`) whose messages come in blocks.

    compression: "lz4", "zstd" or "none"; chunk_size: a chunk is closed once its records exceed it.
    A context manager: leaving it with an error stops the thread writing chunks before the stream is closed
    (`abort`)."""

    def __init__(self, stream: IO[bytes], *, compression: str = "zstd", chunk_size: int = 1024 * 1024):
        self._stream = stream
        self._compression = _COMPRESSIONS[compression]
        self._chunk_size = chunk_size
        self._chunk = _Chunk()
        self._pending: list[Future] = []  # chunks being compressed and written, in order
        self._writer: ThreadPoolExecutor | None = None  # the thread writing chunks, with a budget over 1
        self._write_failed = False  # a chunk failed to compress or write: no later chunk is written
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._n_messages = 0
        self._start_time = self._end_time = 0
        self._n_attachments = self._n_metadata = self._n_chunks = 0
        self._data_crc = 0  # CRC-32 of every byte of the data section written so far, in stream order
        try:
            self._writeback: WriteBack | None = WriteBack(stream.fileno())
        except (AttributeError, OSError):  # an in-memory stream: nothing to write back
            self._writeback = None

    def __enter__(self) -> ChunkedWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()

    def abort(self) -> None:
        """Drop the chunks not yet written and stop the writing thread (after the write it is in, if any):
        nothing touches the stream afterwards."""
        for future in self._pending:
            future.cancel()
        self._pending.clear()
        self._stop_writing()

    # -- records outside chunks ------------------------------------------------------------------------
    def _write(self, data) -> None:
        """Write `data` at the stream's end, as part of the data section (its CRC)."""
        self._data_crc = crc32(data, self._data_crc)
        self._stream.write(data)

    def _write_record(self, record) -> tuple[int, int]:
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        offset = self._stream.tell()
        self._write(data)
        return offset, len(data)

    def start(self, profile: str = "", library: str = "") -> None:
        self._write(MCAP0_MAGIC)
        self._write_record(Header(profile, library))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._drain(0)
        offset, length = self._write_record(Metadata(name=name, metadata=data))
        self._n_metadata += 1
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        self._drain(0)
        record = Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data)
        offset, length = self._write_record(record)
        self._n_attachments += 1
        self._attachment_indexes.append(
            AttachmentIndex(offset, length, log_time, create_time, len(data), name, media_type)
        )

    # -- records inside chunks -------------------------------------------------------------------------
    def _chunk_record(self, record) -> None:
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        self._chunk.pieces.append(data)
        self._chunk.count += len(data)
        if self._chunk.count > self._chunk_size:
            self._finalize()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas.append(schema)
        self._chunk_record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata=None) -> int:
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        self._channels.append(channel)
        self._chunk_record(channel)
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        self.add_messages(channel_id, MessageBlock.single(log_time, data, sequence, publish_time))

    def add_messages(self, channel_id: int, block: MessageBlock) -> None:
        """Add the block's messages in order, closing chunks exactly where `Writer.add_message` would. Their
        bytes are built when their chunk is compressed: the block's arrays must not change until `finish`."""
        n = block.log_time.size
        if n == 0:
            return
        log = block.log_time.astype(np.int64)
        pub = log if block.publish_time is None else block.publish_time.astype(np.int64)
        if log.min() < 0 or pub.min() < 0:
            raise ValueError("MCAP log and publish times are unsigned")
        sizes = MESSAGE_HEAD + block.lengths.astype(np.int64)
        total = np.cumsum(sizes)
        if self._n_messages == 0:
            self._start_time = int(log[0])
        self._start_time = min(self._start_time, int(log.min()))
        self._end_time = max(self._end_time, int(log.max()))
        self._counts[channel_id] = self._counts.get(channel_id, 0) + n
        self._n_messages += n
        a = 0
        while a < n:
            before = int(total[a - 1]) if a else 0
            # first message after which the chunk holds more than chunk_size bytes
            b = int(np.searchsorted(total, self._chunk_size - self._chunk.count + before, side="right")) + 1
            b = min(max(b, a + 1), n)
            self._append(channel_id, block, log, pub, sizes, a, b)
            if self._chunk.count > self._chunk_size:
                self._finalize()
            a = b

    def _append(self, channel_id, block, log, pub, sizes, a: int, b: int) -> None:
        """Messages a..b of `block` into the current chunk (in row batches of ~_BATCH_BYTES). Their index
        entries and sizes are computed here; their bytes are built when the chunk is closed (`_finalize`)."""
        chunk = self._chunk
        step = max(1, _BATCH_BYTES // (MESSAGE_HEAD + block.width))
        if chunk.n_messages == 0:
            chunk.start_time = int(log[a:b].min())
        chunk.start_time = min(chunk.start_time, int(log[a:b].min()))
        chunk.end_time = max(chunk.end_time, int(log[a:b].max()))
        for s in range(a, b, step):
            e = min(b, s + step)
            offsets = chunk.count + np.concatenate([[0], np.cumsum(sizes[s : e - 1])])
            entries = np.empty(e - s, _INDEX_ENTRY)
            entries["log_time"], entries["offset"] = log[s:e], offsets
            chunk.index.setdefault(channel_id, []).append(entries)
            chunk.pieces.append(functools.partial(_message_records, channel_id, block, log, pub, sizes, s, e))
            chunk.count += int(sizes[s:e].sum())
            chunk.n_messages += e - s

    def _finalize(self) -> None:
        chunk = self._chunk
        if chunk.n_messages == 0:
            return
        # The records are built here, compressed on the shared threads and written on a thread of their own,
        # in order. Building is many short NumPy calls: two threads doing it at once hand the GIL back and
        # forth and are slower than one. Writing copies the chunk into the page cache (~5 ms per 4 MiB).
        compressed = threads.submit(_compress, _assemble(chunk.pieces, chunk.count), self._compression)
        meta = (chunk.count, chunk.start_time, chunk.end_time, chunk.index)
        if threads.count() > 1 and self._writer is None:
            self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="agbr-mcap-write")
        submit = threads.submit if self._writer is None else self._writer.submit  # a budget of 1: here, now
        self._pending.append(submit(self._write_chunk, compressed, meta))
        self._chunk = _Chunk()
        self._n_chunks += 1
        self._drain(threads.count())  # at most one chunk per thread in flight (more thrash the caches)

    def _drain(self, keep: int) -> None:
        """Wait until at most `keep` chunks are not yet written; with none left, stop the writing thread
        (the stream is this thread's again). A compression's or a write's error stops it too, then is
        raised."""
        try:
            while len(self._pending) > keep:
                self._pending.pop(0).result()
        except BaseException:
            self.abort()
            raise
        if not self._pending:
            self._stop_writing()

    def _stop_writing(self) -> None:
        if self._writer is not None:
            self._writer.shutdown(wait=True, cancel_futures=True)
            self._writer = None

    def _write_chunk(self, compressed: Future, meta: tuple[int, int, int, dict[int, list[np.ndarray]]]) -> None:
        """The chunk record of one compressed chunk and its message indexes, written at the stream's end;
        nothing once an earlier chunk failed (its error is the one the writer raises)."""
        if self._write_failed:
            return
        try:
            self._write_chunk_record(compressed.result(), meta)
        except BaseException:
            self._write_failed = True
            raise

    def _write_chunk_record(self, compressed: tuple[bytes, int], meta) -> None:
        size, start, end, index = meta
        data, crc = compressed
        offset = self._stream.tell()
        name = self._compression.encode()
        head = struct.pack(
            f"<BQQQQII{len(name)}sQ",
            Opcode.CHUNK,
            8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(data),
            start,
            end,
            size,
            crc,
            len(name),
            name,
            len(data),
        )
        self._write(head)
        self._write(data)
        chunk_length = len(head) + len(data)
        offsets, parts, at = {}, [], offset + chunk_length
        for channel_id, entries in index.items():
            body = np.concatenate(entries).tobytes()
            parts.append(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(body), channel_id, len(body)) + body)
            offsets[channel_id] = at
            at += len(parts[-1])
        for part in parts:
            self._write(part)
        self._start_writeback()
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start,
                message_end_time=end,
                chunk_start_offset=offset,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=at - offset - chunk_length,
                compression=self._compression,
                compressed_size=len(data),
                uncompressed_size=size,
            )
        )

    def _start_writeback(self) -> None:
        """Have the OS write the chunks written so far to the disk while the next are built (`WriteBack`),
        so that the fsync which ends an atomic write waits for the last chunks only."""
        if self._writeback is not None:
            self._stream.flush()
            self._writeback.start()

    def finish(self) -> None:
        """Close the last chunk; write the data end, the summary (schemas, channels, statistics, chunk,
        attachment and metadata indexes), summary offsets, footer and closing magic."""
        self._finalize()
        self._drain(0)
        if self._writeback is not None:
            self._writeback.wait()  # done before the file can be closed under it (its error is the write's)
        self._write_record(DataEnd(self._data_crc))
        summary_start = self._stream.tell()
        builder = RecordBuilder()
        offsets = []
        statistics = Statistics(
            attachment_count=self._n_attachments,
            channel_count=len(self._channels),
            channel_message_counts=self._counts,
            chunk_count=self._n_chunks,
            message_count=self._n_messages,
            message_end_time=self._end_time,
            message_start_time=self._start_time,
            metadata_count=self._n_metadata,
            schema_count=len(self._schemas),
        )
        for opcode, records in (
            (Opcode.SCHEMA, self._schemas),
            (Opcode.CHANNEL, self._channels),
            (Opcode.STATISTICS, [statistics]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        ):
            group_start = builder.count
            for record in records:
                record.write(builder)
            offsets.append(SummaryOffset(opcode, summary_start + group_start, builder.count - group_start))
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        crc = crc32(summary)
        crc = crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        self._stream.write(summary)
        self._write_record(
            Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc)
        )
        self._stream.write(MCAP0_MAGIC)


# -- reading ---------------------------------------------------------------------------------------------


class NotChunked(Exception):
    """The file has no usable chunk indexes / message indexes: read it with the general reader."""


class ChunkError(Exception):
    """A chunk that cannot be decompressed or fails its CRC (the file is damaged)."""


def _decompress(raw: bytes, compression: str, size: int, crc: int) -> np.ndarray:
    try:
        if compression == "lz4":
            data = lz4.frame.decompress(raw)
        elif compression == "zstd":
            data = zstandard.ZstdDecompressor().decompress(raw, max_output_size=size)
        elif compression == "":
            data = raw
        else:
            raise NotChunked(f"chunk compression {compression!r}")
    except (RuntimeError, zstandard.ZstdError) as exc:
        raise ChunkError(f"chunk does not decompress ({type(exc).__name__}: {exc})") from exc
    if len(data) != size:
        raise ChunkError(f"chunk decompresses to {len(data)} bytes, its record says {size}")
    if crc and crc32(data) != crc:
        raise ChunkError("chunk CRC mismatch")
    return np.frombuffer(data, np.uint8)


@dataclass
class ChannelMessages:
    """The message records of one channel: `chunks[k]` is decompressed chunk data (uint8) and
    `parts[k]` the (offsets (int64), heads (MESSAGE_DTYPE)) of the channel's messages in it, in file order."""

    chunks: list[np.ndarray] = field(default_factory=list)
    parts: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    @property
    def heads(self) -> np.ndarray:
        return np.concatenate([h for _, h in self.parts]) if self.parts else np.zeros(0, MESSAGE_DTYPE)

    def payloads(self, start: int, width: int, select: np.ndarray | None = None) -> np.ndarray:
        """(n, width) uint8: bytes start..start+width of the payload of every message (or of those where
        `select`, a boolean mask in file order, is true). NotChunked when a record is shorter."""
        total = sum(offsets.size for offsets, _ in self.parts)
        select = np.ones(total, bool) if select is None else select
        out = np.empty((int(np.count_nonzero(select)), width), np.uint8)
        at = k = 0
        for data, (offsets, heads) in zip(self.chunks, self.parts):
            pick = select[k : k + offsets.size]
            k += offsets.size
            starts, lengths = offsets[pick], heads["length"][pick].astype(np.int64)
            if np.any(lengths - 22 < start + width):
                raise NotChunked("message shorter than its layout")
            gather(data, starts + MESSAGE_HEAD + start, width, out[at : at + starts.size])
            at += starts.size
        return out

    def payload(self, k: int) -> bytes:
        """The whole payload of the k-th message (file order)."""
        for data, (offsets, heads) in zip(self.chunks, self.parts):
            if k < offsets.size:
                o = int(offsets[k])
                return data[o + MESSAGE_HEAD : o + RECORD_HEAD + int(heads["length"][k])].tobytes()
            k -= offsets.size
        raise IndexError(k)


def gather(data: np.ndarray, starts: np.ndarray, width: int, out: np.ndarray | None = None) -> np.ndarray:
    """(n, width) uint8 rows data[starts[i] : starts[i] + width] (into `out` if given): a strided view per
    run of evenly spaced starts (consecutive records of one length), fancy indexing when they are irregular."""
    n = starts.size
    out = np.empty((n, width), np.uint8) if out is None else out
    if n == 0 or width == 0:
        return out
    if starts.min() < 0 or starts.max() + width > data.size:
        raise NotChunked("record outside its chunk")
    step = np.diff(starts)
    cuts = np.flatnonzero(np.diff(step)) + 1  # runs where the spacing stays the same
    if cuts.size > n // 16:
        out[...] = data[starts[:, None] + np.arange(width)]
        return out
    bounds = [0, *(cuts + 1).tolist(), n]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b <= a:
            continue
        stride = int(step[a]) if b - a > 1 else width
        if stride <= 0:
            out[a:b] = data[starts[a:b, None] + np.arange(width)]
            continue
        # the rows as a strided view of `data` (in bounds: checked above); the constructor directly, as
        # `as_strided` costs ~10 µs a call and a read makes thousands
        out[a:b] = np.ndarray((b - a, width), np.uint8, data, int(starts[a]), (stride, 1))
    return out


def _record_heads(data: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    if offsets.size and (offsets.min() < 0 or offsets.max() + MESSAGE_HEAD > data.size):
        raise NotChunked("message index offset outside its chunk")
    return gather(data, offsets, MESSAGE_HEAD).view(MESSAGE_DTYPE).reshape(-1)


def _check_gaps(data: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> None:
    """Between the indexed message records only whole non-message records may lie (schemas, channels)."""
    order = np.argsort(starts, kind="stable")
    starts, ends = starts[order], ends[order]
    if np.any(starts[1:] < ends[:-1]) or (ends.size and ends[-1] > data.size):
        raise NotChunked("overlapping message records")
    gap_from = np.concatenate([[0], ends])
    gap_to = np.concatenate([starts, [data.size]])
    raw = data.data
    for a, b in zip(gap_from[gap_to > gap_from].tolist(), gap_to[gap_to > gap_from].tolist()):
        while a < b:
            if b - a < RECORD_HEAD:
                raise NotChunked("truncated record in a chunk")
            opcode, length = struct.unpack_from("<BQ", raw, a)
            if opcode == Opcode.MESSAGE:
                raise NotChunked("a message record missing from the message index")
            a += RECORD_HEAD + length
        if a != b:
            raise NotChunked("records do not tile the chunk")


_FOOTER = struct.Struct("<BQQQI")  # opcode, length (20), summary start, summary offset start, summary CRC
_DATA_END = struct.Struct("<BQI")  # opcode, length (4), data-section CRC


def data_section_intact(fh: IO[bytes]) -> bool:
    """Whether the data section (from the magic to the DataEnd record: chunks, metadata, attachments) has
    the CRC-32 its DataEnd record states. True when it states none (0: `mcap.writer.Writer` by default,
    and this package before it wrote one) or no DataEnd is where the footer puts it."""
    size = fh.seek(0, os.SEEK_END)
    if size < 2 * len(MCAP0_MAGIC) + _DATA_END.size + _FOOTER.size:
        return True
    fh.seek(size - len(MCAP0_MAGIC) - _FOOTER.size)
    opcode, _length, summary_start, _offsets, _crc = _FOOTER.unpack(fh.read(_FOOTER.size))
    end = (summary_start or size - len(MCAP0_MAGIC) - _FOOTER.size) - _DATA_END.size
    if opcode != Opcode.FOOTER or not len(MCAP0_MAGIC) <= end <= size - _DATA_END.size:
        return True
    fh.seek(end)
    opcode, length, stated = _DATA_END.unpack(fh.read(_DATA_END.size))
    if opcode != Opcode.DATA_END or length != 4 or stated == 0:
        return True
    try:
        with mmap.mmap(fh.fileno(), end, access=mmap.ACCESS_READ) as mapped:
            return crc32(mapped) == stated
    except (AttributeError, OSError, ValueError):  # not a mappable file (io.UnsupportedOperation): read it
        fh.seek(0)
        return crc32(fh.read(end)) == stated


def read_chunks(fh: IO[bytes]) -> tuple[dict[int, Channel], dict[int, ChannelMessages]]:
    """Every chunk's message records, by channel id → (channels of the summary, {channel id: messages}).

    Raises NotChunked for a file without a summary, chunk indexes or complete message indexes, and
    ChunkError for a chunk that does not decompress or fails its CRC."""
    reader = make_reader(fh)
    summary = reader.get_summary()
    if summary is None or not summary.chunk_indexes:
        raise NotChunked("no chunk index")
    indexes = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    raws, index_blobs = [], []
    for ci in indexes:
        fh.seek(ci.chunk_start_offset)
        raw = fh.read(ci.chunk_length + ci.message_index_length)
        if len(raw) != ci.chunk_length + ci.message_index_length or raw[0] != Opcode.CHUNK:
            raise NotChunked("chunk index does not point at a chunk")
        start, end, size, crc, name_len = struct.unpack_from("<QQQII", raw, RECORD_HEAD)
        at = RECORD_HEAD + 32
        name = raw[at : at + name_len].decode("utf-8", "replace")
        (data_len,) = struct.unpack_from("<Q", raw, at + name_len)
        at += name_len + 8
        if at + data_len != ci.chunk_length:
            raise NotChunked("chunk length disagrees with its index")
        raws.append((memoryview(raw)[at : at + data_len], name, size, crc))
        index_blobs.append(raw[ci.chunk_length :])  # a copy: the compressed chunk is freed once decompressed
    futures = [threads.submit(_decompress, *r) for r in raws]
    del raws, raw
    out: dict[int, ChannelMessages] = {}
    for blob, future in zip(index_blobs, futures):
        data = future.result()
        starts, ends = [], []
        at = 0
        per_channel = {}
        while at < len(blob):
            opcode, length = struct.unpack_from("<BQ", blob, at)
            if opcode == Opcode.MESSAGE_INDEX:
                channel_id, n_bytes = struct.unpack_from("<HI", blob, at + RECORD_HEAD)
                if n_bytes % 16 or 6 + n_bytes != length:
                    raise NotChunked("bad message index")
                entries = np.frombuffer(blob, _INDEX_ENTRY, n_bytes // 16, at + RECORD_HEAD + 6)
                per_channel[channel_id] = entries
            at += RECORD_HEAD + length
        for channel_id, entries in per_channel.items():
            offsets = entries["offset"].astype(np.int64)
            heads = _record_heads(data, offsets)
            if (
                np.any(heads["op"] != Opcode.MESSAGE)
                or np.any(heads["channel"] != channel_id)
                or np.any(heads["length"] < 22)
                or np.any(heads["log_time"] != entries["log_time"])
            ):
                raise NotChunked("message index disagrees with the records")
            starts.append(offsets)
            ends.append(offsets + RECORD_HEAD + heads["length"].astype(np.int64))
            got = out.setdefault(channel_id, ChannelMessages())
            got.chunks.append(data)
            got.parts.append((offsets, heads))
        _check_gaps(
            data,
            np.concatenate(starts) if starts else np.zeros(0, np.int64),
            np.concatenate(ends) if ends else np.zeros(0, np.int64),
        )
    return dict(summary.channels), out
