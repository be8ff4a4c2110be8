"""MCAP store: bit-exact round trips, official decoders, and Rerun's own MCAP importer."""

from __future__ import annotations

import json
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from _env import child_env
from _mocap_fixtures import make_trial
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from agbr_rerun import read_trial
from agbr_rerun.errors import MocapFormatError
from agbr_rerun.mcap_io import read_mcap, read_mcap_metadata, write_mcap
from agbr_rerun.readers import write_qualisys_3d, write_qualisys_6d
from agbr_rerun.trial import Analog, Event, Trial

RERUN = Path(sys.executable).with_name("rerun")


def _decoded(path):
    with open(path, "rb") as fh:
        return list(make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages())


@pytest.fixture
def tsv_trial(tmp_path):
    trial = make_trial(n_frames=60)
    write_qualisys_3d(trial, tmp_path / "walk.tsv")
    write_qualisys_6d(trial, tmp_path / "walk_6D.tsv")
    return read_trial(tmp_path / "walk.tsv")


def test_tsv_trial_mcap_round_trip_is_bit_exact(tmp_path, tsv_trial):
    path = write_mcap(tsv_trial, tmp_path / "walk.mcap", {"source_sha256": "ab" * 32, "source_size": 123})
    back = read_trial(path)
    assert np.array_equal(back.markers, tsv_trial.markers, equal_nan=True) and np.isnan(back.markers).any()
    assert np.array_equal(back.times, tsv_trial.times)
    assert back.marker_names == tsv_trial.marker_names and back.rate == tsv_trial.rate
    assert back.conditions == tsv_trial.conditions
    assert back.source["header"] == tsv_trial.source["header"] and back.source["format"] == "qualisys-3d"
    assert np.array_equal(back.bodies["robot"], tsv_trial.bodies["robot"], equal_nan=True)
    meta = read_mcap_metadata(path)
    assert meta["source_sha256"] == "ab" * 32 and meta["source_size"] == "123" and meta["units"] == "m"


def test_messages_decode_with_official_protobuf_decoder(tmp_path, tsv_trial):
    path = write_mcap(tsv_trial, tmp_path / "walk.mcap")
    msgs = _decoded(path)
    clouds = [(m.log_time, d) for _s, c, m, d in msgs if c.topic == "/mocap/markers"]
    assert len(clouds) == tsv_trial.n_frames
    for i, (log_time, cloud) in enumerate(clouds):
        assert [f.name for f in cloud.fields] == ["x", "y", "z"] and cloud.point_stride == 24
        ns = cloud.timestamp.seconds * 10**9 + cloud.timestamp.nanos
        # the capture's clock: the TSV's TIME_STAMP (start_time) plus the frame time
        origin = round(Fraction(tsv_trial.start_time) * 10**9) if tsv_trial.start_time is not None else 0
        assert ns == log_time == origin + round(tsv_trial.times[i] * 1e9)
        pts = np.frombuffer(cloud.data, "<f8").reshape(-1, 3)
        assert np.array_equal(pts, tsv_trial.markers[i], equal_nan=True)
    tfs = [d for _s, c, _m, d in msgs if c.topic == "/mocap/bodies/robot"]
    pose = tsv_trial.bodies["robot"]
    ok = ~np.isnan(pose[:, 0, 0])
    assert len(tfs) == ok.sum() == tsv_trial.n_frames - 1
    q = np.array([[t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w] for t in tfs])
    assert np.allclose(Rotation.from_quat(q).as_matrix(), pose[ok, :3, :3], atol=2e-6)
    assert np.allclose([[t.translation.x, t.translation.y, t.translation.z] for t in tfs], pose[ok, :3, 3], atol=0)
    assert {t.parent_frame_id for t in tfs} == {"world"} and {t.child_frame_id for t in tfs} == {"robot"}


def test_rerun_mcap_import_gives_points_per_marker_per_frame(tmp_path, tsv_trial):
    from rerun.chunk import RrdReader

    path = write_mcap(tsv_trial, tmp_path / "walk.mcap")
    rrd = tmp_path / "walk.rrd"
    env = child_env()
    subprocess.run(
        [str(RERUN), "mcap", "convert", str(path), "-o", str(rrd)],
        check=True,
        env=env,
        capture_output=True,
        timeout=120,
    )
    positions, transforms = [], 0
    for chunk in RrdReader(str(rrd)).stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path == "/mocap/markers" and "Points3D:positions" in batch.schema.names:
            positions += batch.column("Points3D:positions").to_pylist()
        if chunk.entity_path == "/mocap/bodies/robot" and "Transform3D:translation" in batch.schema.names:
            transforms += batch.num_rows
    assert len(positions) == tsv_trial.n_frames
    assert all(len(p) == len(tsv_trial.marker_names) for p in positions)
    got = np.array(positions, dtype=np.float64)
    assert np.allclose(got, tsv_trial.markers, atol=1e-6, equal_nan=True)
    assert transforms == tsv_trial.n_frames - 1


def test_corrupt_or_foreign_mcap_is_a_typed_error(tmp_path, tsv_trial):
    path = write_mcap(tsv_trial, tmp_path / "walk.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(MocapFormatError, match="cut.mcap"):
        read_trial(cut)
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as fh:
        w = Writer(fh)
        w.start()
        w.finish()
    with pytest.raises(MocapFormatError, match="no agbr.trial metadata"):
        read_mcap(foreign)


def test_trial_without_bodies_and_empty_trial(tmp_path):
    trial = make_trial(bodies=False, n_frames=20)
    back = read_mcap(write_mcap(trial, tmp_path / "a.mcap", compression="zstd"))
    assert back.bodies == {} and np.array_equal(back.markers, trial.markers, equal_nan=True)
    empty = make_trial(bodies=False, gaps=False, n_frames=0)
    assert read_mcap(write_mcap(empty, tmp_path / "e.mcap")).n_frames == 0


def test_without_exact_copies_times_and_poses_come_from_messages(tmp_path, tsv_trial):
    back = read_mcap(write_mcap(tsv_trial, tmp_path / "m.mcap", exact_copies=False))
    assert np.max(np.abs(back.times - tsv_trial.times)) < 1e-9
    pose, got = tsv_trial.bodies["robot"], back.bodies["robot"]
    assert np.array_equal(np.isnan(got), np.isnan(pose))
    assert np.nanmax(np.abs(got - pose)) < 2e-6  # Rot[] from the TSV is rounded to 6 decimals
    assert np.array_equal(back.markers, tsv_trial.markers, equal_nan=True)


def test_foreign_pointcloud_layout_is_read_by_its_fields(tmp_path):
    """Another writer may pad points or order fields differently: the reader follows the declared layout."""
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from mcap_protobuf.schema import build_file_descriptor_set

    pts = np.array([[[1.0, 2.0, 3.0], [np.nan] * 3], [[4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]])
    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        schema = w.register_schema(
            "foxglove.PointCloud", "protobuf", build_file_descriptor_set(PointCloud).SerializeToString()
        )
        channel = w.register_channel("/mocap/markers", "protobuf", schema)
        for i, frame in enumerate(pts):
            padded = np.zeros((2, 5))
            padded[:, [2, 0, 4]] = frame  # x at byte 16, y at 0, z at 32; stride 40
            msg = PointCloud(
                point_stride=40,
                data=padded.tobytes(),
                fields=[
                    PackedElementField(name="y", offset=0, type=PackedElementField.FLOAT64),
                    PackedElementField(name="x", offset=16, type=PackedElementField.FLOAT64),
                    PackedElementField(name="z", offset=32, type=PackedElementField.FLOAT64),
                ],
            )
            w.add_message(channel, i * 10_000_000, msg.SerializeToString(), i * 10_000_000, i)
        w.add_metadata("agbr.trial", {"marker_names": '["a", "b"]', "rate": "100.0", "n_frames": "2"})
        w.finish()
    trial = read_mcap(path)
    assert np.array_equal(trial.markers, pts, equal_nan=True)
    assert np.array_equal(trial.times, [0.0, 0.01]) and trial.rate == 100.0


def test_timestamps_of_long_recordings_decode_exactly(tmp_path):
    """Seconds and nanoseconds varints of every length land in the right message (grouped assembly)."""
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    from agbr_rerun.mcap_io import _pointcloud_block

    ns = np.array([0, 7, 999_999_999, 1_000_000_000, 127_000_000_001, 2**40 + 12345, 16_383 * 10**9])
    markers = np.arange(len(ns) * 6, dtype=float).reshape(len(ns), 2, 3)
    block = _pointcloud_block(markers, ns)
    rows = np.zeros((len(ns), block.width), np.uint8)
    block.fill(0, len(ns), rows)
    assert block.sequence.tolist() == list(range(len(ns))) and block.log_time.tolist() == ns.tolist()
    for i in range(len(ns)):
        cloud = PointCloud.FromString(rows[i, : block.lengths[i]].tobytes())
        assert cloud.timestamp.seconds * 10**9 + cloud.timestamp.nanos == ns[i]
        assert np.array_equal(np.frombuffer(cloud.data, "<f8").reshape(2, 3), markers[i])


# ------------------------------------------------------------------ start time, events, analog channels

FIXTURES = Path(__file__).resolve().parent / "fixtures"
GAIT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "gait"
C3D_FILES = [GAIT / "ric_20140515T133244_run.c3d", GAIT / "fukuchi2018_WBDS01_walkT01.c3d"]
START = 1767225600.089  # 2026-01-01 00:00:00.089 UTC


def _full_trial(n_frames=60, n_samples=2500, start_time=START) -> Trial:
    """make_trial plus a start time, events (with and without context) and 3 analog channels at 1 kHz."""
    base = make_trial(n_frames=n_frames)
    rng = np.random.default_rng(1)
    values = rng.normal(size=(n_samples, 3))
    values[7, 1] = np.nan
    analog = Analog(1000.0, values, ["Fz", "EMG 1", "trigger"], ["N", "mV", ""], np.arange(n_samples) / 1000.0)
    events = [Event("Foot Strike", 0.1, 12, "Left"), Event("start", 0.0, 0), Event("Foot Off", 0.3125, 38, "Right")]
    return Trial(
        base.times,
        base.markers,
        base.marker_names,
        base.rate,
        bodies=base.bodies,
        conditions=base.conditions,
        source={"path": "walk.c3d", "format": "c3d", "header": {"a": [1, 2]}},
        start_time=start_time,
        events=events,
        analog=analog,
    )


def _assert_same(back: Trial, trial: Trial) -> None:
    assert np.array_equal(back.markers, trial.markers, equal_nan=True)
    assert np.array_equal(back.times, trial.times) and back.rate == trial.rate
    assert back.marker_names == trial.marker_names and back.conditions == trial.conditions
    assert back.start_time == trial.start_time and back.events == trial.events
    assert back.source == {**trial.source, "mcap": back.source["mcap"]}
    assert back.bodies.keys() == trial.bodies.keys()
    for name in trial.bodies:
        assert np.array_equal(back.bodies[name], trial.bodies[name], equal_nan=True)
    if trial.analog is None:
        assert back.analog is None
    else:
        a, b = trial.analog, back.analog
        assert (b.rate, b.names, b.units) == (a.rate, a.names, a.units)
        assert np.array_equal(b.values, a.values, equal_nan=True) and np.array_equal(b.times, a.times)


def test_start_time_events_and_analog_round_trip_bit_exact(tmp_path):
    trial = _full_trial()
    for compression in ("lz4", "zstd", "none"):
        _assert_same(
            read_mcap(write_mcap(trial, tmp_path / f"full.{compression}.mcap", compression=compression)), trial
        )
    meta = read_mcap_metadata(tmp_path / "full.lz4.mcap")
    assert meta["start_time"] == "1767225600.089" and meta["layout_version"] == "1"
    assert json.loads(meta["events"])[0] == ["start", 0.0, 0, ""]
    assert json.loads(meta["analog"]) == {
        "rate": 1000.0,
        "names": ["Fz", "EMG 1", "trigger"],
        "units": ["N", "mV", ""],
        "n_samples": 2500,
    }


def test_log_times_are_the_capture_clock_when_the_start_time_is_known(tmp_path):
    trial = _full_trial()
    msgs = _decoded(write_mcap(trial, tmp_path / "clock.mcap"))
    clouds = [m.log_time for _s, c, m, _d in msgs if c.topic == "/mocap/markers"]
    # 2026-01-01 00:00:00.089 UTC in ns, to the float64 start time's resolution (256 ns at 1.7e9 s)
    assert abs(clouds[0] - 1_767_225_600_089_000_000) <= 256
    assert [t - clouds[0] for t in clouds] == [round(t * 1e9) for t in trial.times]
    tfs = [m.log_time for _s, c, m, _d in msgs if c.topic == "/mocap/bodies/robot"]
    assert tfs[0] == clouds[0]
    # without the exact copies, times and analog times come back from the log times, relative to the start
    back = read_mcap(write_mcap(trial, tmp_path / "inexact.mcap", exact_copies=False))
    assert back.start_time == START and np.max(np.abs(back.times - trial.times)) < 1e-9
    assert np.max(np.abs(back.analog.times - trial.analog.times)) < 1e-9
    assert np.array_equal(back.analog.values, trial.analog.values, equal_nan=True)
    # no start time: log times are the trial times, as before
    plain = _full_trial(start_time=None)
    msgs = _decoded(write_mcap(plain, tmp_path / "plain.mcap"))
    assert [m.log_time for _s, c, m, _d in msgs if c.topic == "/mocap/markers"] == [round(t * 1e9) for t in plain.times]


def test_times_before_the_start_are_allowed_only_with_a_start_time(tmp_path):
    trial = _full_trial(n_frames=20, n_samples=30)
    trial.times = trial.times - 0.05
    _assert_same(read_mcap(write_mcap(trial, tmp_path / "early.mcap")), trial)
    trial.start_time = None
    with pytest.raises(MocapFormatError, match="MCAP log times need finite trial times at or after 0"):
        write_mcap(trial, tmp_path / "bad.mcap")


def test_times_past_2_to_the_63_ns_are_refused_even_when_the_start_time_brings_them_back(tmp_path):
    # -1e9 s + 9.3e9 s is a valid log time, but 9.3e9 s alone is not an int64 of ns: it would wrap
    trial = Trial(np.array([1.0e9, 9.3e9]), np.zeros((2, 1, 3)), ["m"], 1.0, start_time=-1e9)
    with pytest.raises(MocapFormatError, match=r"within 2\^63 ns"):
        write_mcap(trial, tmp_path / "wrap.mcap")
    assert not (tmp_path / "wrap.mcap").exists()


def test_analog_channel_decodes_with_the_official_reader_in_blocks(tmp_path):
    trial = _full_trial()
    path = write_mcap(trial, tmp_path / "analog.mcap")
    with open(path, "rb") as fh:  # CRCs of every chunk and attachment checked
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
        blocks = [(c, m, d) for _s, c, m, d in reader.iter_decoded_messages() if c.topic == "/mocap/analog"]
        assert len(list(reader.iter_attachments())) == 3  # times, robot pose, analog times
        summary = reader.get_summary()
    assert len(blocks) == 3  # 2500 samples in blocks of 1024: one message per block, not per sample
    assert summary.schemas[blocks[0][0].schema_id].name == "agbr.AnalogBlock"
    assert json.loads(blocks[0][0].metadata["names"]) == ["Fz", "EMG 1", "trigger"]
    got = np.concatenate([np.array(d.values).reshape(d.n_samples, d.n_channels) for _c, _m, d in blocks])
    assert np.array_equal(got, trial.analog.values, equal_nan=True)
    assert [d.first_sample for _c, _m, d in blocks] == [0, 1024, 2048]
    assert [d.n_samples for _c, _m, d in blocks] == [1024, 1024, 452]
    assert list(blocks[1][2].names) == ["Fz", "EMG 1", "trigger"] and list(blocks[1][2].units) == ["N", "mV", ""]
    for _c, m, d in blocks:
        assert (
            d.timestamp.seconds * 10**9 + d.timestamp.nanos
            == m.log_time
            == blocks[0][1].log_time + round(d.first_sample / 1000.0 * 1e9)
        )


def test_rerun_converts_a_file_with_analog_and_events(tmp_path):
    from rerun.chunk import RrdReader

    trial = _full_trial()
    path = write_mcap(trial, tmp_path / "full.mcap")
    rrd = tmp_path / "full.rrd"
    done = subprocess.run(
        [str(RERUN), "mcap", "convert", str(path), "-o", str(rrd)],
        env=child_env(),
        capture_output=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    analog_rows, points = 0, 0
    for chunk in RrdReader(str(rrd)).stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path == "/mocap/analog" and "agbr.AnalogBlock:message" in batch.schema.names:
            for row in batch.column("agbr.AnalogBlock:message").to_pylist():
                analog_rows += len(row)
                assert all(r["n_channels"] == 3 for r in row)
        if chunk.entity_path == "/mocap/markers" and "Points3D:positions" in batch.schema.names:
            points += batch.num_rows
    assert analog_rows == 3 and points == trial.n_frames


def test_damaged_analog_blocks_or_metadata_are_typed_errors(tmp_path):
    trial = _full_trial(n_samples=1500)
    path = write_mcap(trial, tmp_path / "a.mcap")
    # rewrite the file without the second analog block
    cut = tmp_path / "missing_block.mcap"
    with open(path, "rb") as src, open(cut, "wb") as dst:
        reader = make_reader(src)
        w = Writer(dst)
        w.start()
        schemas, channels = {}, {}
        for schema, channel, message in reader.iter_messages():
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
            if not (channel.topic == "/mocap/analog" and message.sequence == 1):
                w.add_message(
                    channels[channel.id], message.log_time, message.data, message.publish_time, message.sequence
                )
        src.seek(0)
        for record in make_reader(src).iter_metadata():
            w.add_metadata(record.name, dict(record.metadata))
        w.finish()
    with pytest.raises(MocapFormatError, match=r"missing_block.mcap: /mocap/analog: blocks cover samples"):
        read_mcap(cut)
    bad = tmp_path / "bad_meta.mcap"
    _official_file(bad, make_trial(n_frames=20, bodies=False), metadata={"events": "[[1]]"})
    with pytest.raises(MocapFormatError, match="bad_meta.mcap: bad agbr.trial metadata: start_time, events"):
        read_mcap(bad)


def test_files_written_before_start_time_events_and_analog_still_read():
    """`layout1_trial.mcap` was written by the writer that `agbr demo` used before these fields existed:
    make_trial(n_frames=10, n_markers=3), extra metadata source_sha256 and converter."""
    back = read_mcap(FIXTURES / "layout1_trial.mcap")
    expected = make_trial(n_frames=10, n_markers=3)
    assert back.start_time is None and back.events == [] and back.analog is None
    assert np.array_equal(back.markers, expected.markers, equal_nan=True) and np.isnan(back.markers).any()
    assert np.array_equal(back.times, expected.times) and back.marker_names == expected.marker_names
    assert np.array_equal(back.bodies["robot"], expected.bodies["robot"], equal_nan=True)
    assert back.conditions == expected.conditions and back.rate == expected.rate
    assert read_mcap_metadata(FIXTURES / "layout1_trial.mcap")["source_sha256"] == "ab" * 32


@pytest.mark.skipif(not all(p.exists() for p in C3D_FILES), reason="../shared/data/gait not present")
@pytest.mark.parametrize("path", C3D_FILES, ids=lambda p: p.stem)
def test_real_c3d_trials_round_trip_bit_exact(tmp_path, path):
    import warnings

    from agbr_rerun.readers.c3d import read_c3d

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the RIC file's empty POINT:UNITS
        trial = read_c3d(path)
    back = read_mcap(write_mcap(trial, tmp_path / f"{path.stem}.mcap"))
    _assert_same(back, trial)
    trial.start_time = START
    _assert_same(read_mcap(write_mcap(trial, tmp_path / f"{path.stem}.start.mcap")), trial)


# ------------------------------------------------------------------ whole chunks: bulk writer and reader


def _official_and_bulk(calls, compression: str, chunk_size: int, tmp_path) -> tuple[bytes, bytes]:
    """The same calls through `mcap.writer.Writer` (message by message) and `ChunkedWriter` (in blocks)."""
    from mcap.writer import CompressionType

    from agbr_rerun.mcap_chunks import ChunkedWriter, MessageBlock

    kind = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}[compression]
    out = []
    for bulk in (False, True):
        path = tmp_path / f"{bulk}.mcap"
        with open(path, "wb") as fh:
            w = ChunkedWriter(fh, compression=compression, chunk_size=chunk_size) if bulk else None
            w = w or Writer(fh, compression=kind, chunk_size=chunk_size, enable_data_crcs=True)
            w.start(profile="", library="test")
            for name, *args in calls:
                if name == "block" and bulk:
                    channel, log, seq, payloads = args
                    lengths = np.array([len(p) for p in payloads])
                    rows = np.zeros((len(payloads), max(lengths)), np.uint8)
                    for i, p in enumerate(payloads):
                        rows[i, : len(p)] = np.frombuffer(p, np.uint8)

                    def fill(a, b, dest, rows=rows):
                        dest[...] = rows[a:b]

                    w.add_messages(channel, MessageBlock(np.array(log), np.array(seq), lengths, rows.shape[1], fill))
                elif name == "block":
                    channel, log, seq, payloads = args
                    for t, s, p in zip(log, seq, payloads):
                        w.add_message(channel, t, p, t, s)
                else:
                    getattr(w, name)(*args)
            w.finish()
        out.append(path.read_bytes())
    return out[0], out[1]


@pytest.mark.parametrize("compression", ["lz4", "zstd", "none"])
def test_chunked_writer_writes_the_official_writers_bytes(tmp_path, compression):
    """Chunk boundaries (also right after schema and channel records), message and chunk indexes, statistics,
    summary and CRCs: byte for byte what the official writer writes for the same calls."""
    rng = np.random.default_rng(3)

    def payloads(n):
        return [rng.bytes(int(k)) for k in rng.integers(1, 400, n)]

    calls = [
        ("register_schema", "s1", "protobuf", b"schema one"),
        ("register_channel", "/a", "protobuf", 1),
        ("block", 1, list(range(0, 3000, 10)), list(range(300)), payloads(300)),
        ("add_metadata", "m", {"k": "v"}),
        ("register_schema", "s2", "json", b"{}"),
        ("register_channel", "/b", "json", 2, {"x": "y"}),
        ("add_message", 2, 5, b"single", 5, 7),
        ("block", 1, [4000 + i for i in range(50)], list(range(300, 350)), payloads(50)),
        ("block", 2, [3999, 2, 10**12], [1, 2, 3], payloads(3)),  # times out of order: statistics min/max
        ("add_attachment", 0, 0, "att", "application/octet-stream", b"\x00" * 100),
        ("block", 1, [10**12 + 1], [350], [b"x" * 5000]),  # one message larger than a chunk
    ]
    for chunk_size in (200, 3000, 1 << 20):
        official, bulk = _official_and_bulk(calls, compression, chunk_size, tmp_path)
        if compression == "lz4":  # our lz4 frames are faster ones: the same records once decompressed
            assert bulk != official and _decompressed_records(bulk) == _decompressed_records(official)
            frames = [r for r in _decompressed_records(bulk, frame_info=True) if r[0] == "frame"]
            assert frames and not any(linked for _f, linked, size_id in frames)  # independent blocks
            assert chunk_size < 1 << 18 or any(size_id == 5 for _f, _linked, size_id in frames)  # of 256 KiB
        else:
            assert bulk == official
    with open(tmp_path / "True.mcap", "rb") as fh:
        got = [(c.topic, m.sequence, m.log_time) for _s, c, m in make_reader(fh, validate_crcs=True).iter_messages()]
    assert (
        len(got) == 355 and got[:3] == [("/a", 0, 0), ("/b", 2, 2), ("/b", 7, 5)] and got[-1] == ("/a", 350, 10**12 + 1)
    )


#: the fields that locate records in the file, which differ where compressed chunks have other sizes
_PLACEMENT = {"chunk_start_offset", "chunk_length", "message_index_offsets", "compressed_size", "offset"}
_PLACEMENT |= {"summary_start", "summary_offset_start", "summary_crc", "group_start", "length"}
_PLACEMENT |= {"data_section_crc"}  # of the compressed bytes (StreamReader checks it when reading)


def _decompressed_records(data: bytes, frame_info: bool = False) -> list[tuple]:
    """Every record of an MCAP file in order, as (type, fields) with chunk data decompressed and the fields
    that only place records in the file left out; with `frame_info`, also ("frame", linked, size id) per
    lz4 chunk."""
    import dataclasses
    import io

    import lz4.frame
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    out = []
    for record in StreamReader(io.BytesIO(data), emit_chunks=True, validate_crcs=True).records:
        fields = {k: v for k, v in dataclasses.asdict(record).items() if k not in _PLACEMENT}
        if isinstance(record, Chunk) and record.compression == "lz4":
            fields["data"] = lz4.frame.decompress(record.data)
            if frame_info:
                info = lz4.frame.get_frame_info(record.data)
                out.append(("frame", info["block_linked"], info["block_size_id"]))
        out.append((type(record).__name__, sorted(fields.items())))
    return out


def _read_counting(path, monkeypatch) -> tuple[Trial, int]:
    """read_mcap, and how many times it took the message-by-message path."""
    from agbr_rerun import mcap_io

    calls = []
    general = mcap_io._read_messages
    monkeypatch.setattr(mcap_io, "_read_messages", lambda *a: calls.append(1) or general(*a))
    return read_mcap(path), len(calls)


def _messages_of(trial: Trial):
    """(topic, log time, sequence, bytes) of every message write_mcap writes for `trial`, in time order."""
    from agbr_rerun.mcap_io import _pointcloud_block, _time_ns, _transform_block

    ns = _time_ns(trial.times)
    out = []
    for topic, block in [("/mocap/markers", _pointcloud_block(trial.markers, ns))] + [
        (f"/mocap/bodies/{b}", _transform_block(b, pose, ns)) for b, pose in trial.bodies.items()
    ]:
        rows = np.zeros((block.log_time.size, block.width), np.uint8)
        block.fill(0, block.log_time.size, rows)
        out += [
            (topic, int(t), int(s), rows[i, :k].tobytes())
            for i, (t, s, k) in enumerate(zip(block.log_time, block.sequence, block.lengths))
        ]
    return sorted(out, key=lambda m: (m[1], m[0] != "/mocap/markers"))


def _official_file(path, trial: Trial, metadata: dict[str, str] | None = None, **writer_options) -> None:
    """`trial` as a recorder would write it with the official writer: one message at a time, channels
    interleaved in time order, metadata only (times from the log times, poses from the transforms)."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from mcap_protobuf.schema import build_file_descriptor_set

    with open(path, "wb") as fh:
        w = Writer(fh, **writer_options)
        w.start()
        s1 = w.register_schema(
            "foxglove.PointCloud", "protobuf", build_file_descriptor_set(PointCloud).SerializeToString()
        )
        s2 = w.register_schema(
            "foxglove.FrameTransform", "protobuf", build_file_descriptor_set(FrameTransform).SerializeToString()
        )
        channels = {"/mocap/markers": w.register_channel("/mocap/markers", "protobuf", s1)}
        for b in trial.bodies:
            channels[f"/mocap/bodies/{b}"] = w.register_channel(f"/mocap/bodies/{b}", "protobuf", s2)
        for topic, t, seq, data in _messages_of(trial):
            w.add_message(channels[topic], t, data, t, seq)
        w.add_metadata(
            "agbr.trial",
            {
                "marker_names": json.dumps(trial.marker_names),
                "bodies": json.dumps(list(trial.bodies)),
                "rate": repr(trial.rate),
                "n_frames": str(trial.n_frames),
                **(metadata or {}),
            },
        )
        w.finish()


def test_bulk_reader_takes_our_files_and_recorders_files_and_falls_back_for_the_rest(tmp_path, monkeypatch):
    from mcap.writer import IndexType

    trial = make_trial(n_frames=400, n_markers=5)
    ours, general = _read_counting(write_mcap(trial, tmp_path / "ours.mcap"), monkeypatch)
    assert general == 0  # the bulk path
    assert np.array_equal(ours.markers, trial.markers, equal_nan=True) and np.array_equal(ours.times, trial.times)
    assert np.array_equal(ours.bodies["robot"], trial.bodies["robot"], equal_nan=True)
    results = {}
    for name, options in {
        "interleaved": {"chunk_size": 5000},  # bodies between the frames, chunks of ~8 messages: bulk
        "unchunked": {"use_chunking": False},  # no chunk index: message by message
        "no_message_index": {"index_types": IndexType.ALL & ~IndexType.MESSAGE},  # chunks without message indexes
    }.items():
        _official_file(tmp_path / f"{name}.mcap", trial, **options)
        results[name] = _read_counting(tmp_path / f"{name}.mcap", monkeypatch)
    assert [general for _, general in results.values()] == [0, 1, 1]
    for back, _ in results.values():
        assert np.array_equal(back.markers, trial.markers, equal_nan=True)
        assert np.max(np.abs(back.times - (trial.times - trial.times[0]))) < 1e-9  # counted from the first frame
        pose, got = trial.bodies["robot"], back.bodies["robot"]
        assert np.array_equal(np.isnan(got), np.isnan(pose)) and np.nanmax(np.abs(got - pose)) < 1e-12


def test_messages_missing_from_the_index_or_damaged_chunks_are_never_read_wrong(tmp_path, monkeypatch):
    from agbr_rerun import mcap_chunks

    trial = make_trial(n_frames=300, n_markers=4, bodies=False)
    path = write_mcap(trial, tmp_path / "t.mcap", compression="none")
    with open(path, "rb") as fh:
        channels, messages = mcap_chunks.read_chunks(fh)
    assert [c.topic for c in channels.values()] == ["/mocap/markers"]
    assert messages[1].heads["sequence"].tolist() == list(range(300))
    # a chunk holding a message its index lacks is not read in bulk
    data, (offsets, heads) = messages[1].chunks[0], messages[1].parts[0]
    ends = offsets + 9 + heads["length"].astype(np.int64)
    mcap_chunks._check_gaps(data, offsets, ends)
    with pytest.raises(mcap_chunks.NotChunked, match="missing from the message index"):
        mcap_chunks._check_gaps(data, offsets[:-1], ends[:-1])
    raw = bytearray(path.read_bytes())
    index = make_reader(open(path, "rb")).get_summary().chunk_indexes[0]
    # one flipped data byte in an uncompressed chunk: the CRC catches it (the general path checks it too)
    data_at = index.chunk_start_offset + index.chunk_length // 2
    raw[data_at] ^= 0x40
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    with pytest.raises(MocapFormatError, match="bad.mcap.*(crc|CRC)"):
        read_mcap(bad)


REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data (real exports) not present")
def test_real_conversion_passes_the_official_readers_crc_checks_and_rerun_converts_it(tmp_path):
    """A real 3D export with its 6D twin, converted: every chunk CRC checked by the official reader, one
    PointCloud per frame with sequence = frame index, bodies on their own channels; Rerun converts it."""
    from agbr_rerun.convert import convert_one

    src = REAL / "stand_3D.tsv"
    out = tmp_path / "stand.mcap"
    assert convert_one(src, out).status == "converted"
    again = tmp_path / "again.mcap"
    assert convert_one(src, again).status == "converted"
    meta = read_mcap_metadata(out)
    assert meta["source_path"] == str(src)
    assert out.read_bytes() == again.read_bytes()  # deterministic, whatever the threads did
    trial = read_trial(src)
    assert trial.bodies
    with open(out, "rb") as fh:
        seen = [(c.topic, m.sequence, m.log_time) for _s, c, m in make_reader(fh, validate_crcs=True).iter_messages()]
    frames = [(seq, t) for topic, seq, t in seen if topic == "/mocap/markers"]
    assert [seq for seq, _ in frames] == list(range(trial.n_frames))
    for name, pose in trial.bodies.items():
        tracked = [seq for topic, seq, _ in seen if topic == f"/mocap/bodies/{name}"]
        assert tracked == np.flatnonzero(np.isfinite(pose[:, 0, 0])).tolist()
    back = read_mcap(out)
    assert np.array_equal(back.markers, trial.markers, equal_nan=True) and np.array_equal(back.times, trial.times)
    rrd = tmp_path / "stand.rrd"
    conv = subprocess.run(
        [str(RERUN), "mcap", "convert", str(out), "-o", str(rrd)],
        capture_output=True,
        text=True,
        timeout=300,
        env=child_env(),
    )
    assert conv.returncode == 0 and rrd.stat().st_size > 0, conv.stderr


@pytest.mark.parametrize("budget", [1, 2])
def test_a_chunk_write_that_fails_raises_in_the_writer_and_leaves_no_thread(budget):
    """Chunks are written on a thread of their own (with a budget over 1): a write's error (a full disk)
    reaches the caller, and the thread is gone once the caller has seen it."""
    import io
    import threading

    from agbr_rerun import threads
    from agbr_rerun.mcap_chunks import ChunkedWriter, MessageBlock

    class FullDisk(io.BytesIO):
        def write(self, data):
            if self.tell() + len(data) > 20_000:
                raise OSError(28, "No space left on device")
            return super().write(data)

    n = 2000
    rows = np.full((n, 100), 7, np.uint8)

    def fill(a, b, dest):
        dest[...] = rows[a:b]

    with threads.budget(budget):
        w = ChunkedWriter(FullDisk(), compression="none", chunk_size=4096)
        w.start()
        channel = w.register_channel("/a", "protobuf", 0)
        with pytest.raises(OSError, match="No space left"):
            w.add_messages(channel, MessageBlock(np.arange(n), np.arange(n), np.full(n, 100), 100, fill))
            w.finish()
    assert not [t for t in threading.enumerate() if t.name.startswith("agbr-mcap-write")]


def _chunk_records(data: bytes) -> int:
    """How many chunk records an MCAP byte string holds, walking its records from the header."""
    from mcap.opcode import Opcode

    at, chunks = 8, 0
    while at + 9 <= len(data):
        opcode, length = data[at], int.from_bytes(data[at + 1 : at + 9], "little")
        chunks += opcode == Opcode.CHUNK
        at += 9 + length
    return chunks


@pytest.mark.parametrize("budget", [1, 2])
def test_no_chunk_is_written_after_one_that_failed_to_compress(budget, monkeypatch):
    import io

    from agbr_rerun import mcap_chunks, threads
    from agbr_rerun.mcap_chunks import ChunkedWriter, MessageBlock

    calls = []
    real = mcap_chunks._compress

    def second_fails(data, compression):
        calls.append(len(calls))
        if len(calls) == 2:
            raise MemoryError("compressing chunk 2")
        return real(data, compression)

    monkeypatch.setattr(mcap_chunks, "_compress", second_fails)
    n = 2000
    stream = io.BytesIO()
    with (
        threads.budget(budget),
        pytest.raises(MemoryError, match="chunk 2"),
        ChunkedWriter(stream, compression="none", chunk_size=4096) as w,
    ):
        w.start()
        channel = w.register_channel("/a", "protobuf", 0)
        w.add_messages(channel, MessageBlock(np.arange(n), np.arange(n), np.full(n, 100), 100, lambda a, b, d: None))
        w.finish()
    assert len(calls) >= 3 and _chunk_records(stream.getvalue()) == 1  # chunk 1 only: none after the failure


def test_leaving_the_writer_with_an_error_stops_its_writing_before_the_stream_closes():
    import io
    import threading

    from agbr_rerun import threads
    from agbr_rerun.mcap_chunks import ChunkedWriter, MessageBlock

    n = 20_000
    stream = io.BytesIO()
    with threads.budget(2), pytest.raises(RuntimeError, match="the caller's own error"):
        with ChunkedWriter(stream, compression="lz4", chunk_size=4096) as w:
            w.start()
            channel = w.register_channel("/a", "protobuf", 0)
            block = MessageBlock(np.arange(n), np.arange(n), np.full(n, 100), 100, lambda a, b, d: None)
            w.add_messages(channel, block)
            raise RuntimeError("the caller's own error")
    size = len(stream.getvalue())
    assert not [t for t in threading.enumerate() if t.name.startswith("agbr-mcap-write")]
    stream.close()  # as atomic_open does next: no write may follow
    assert size > 0


@pytest.mark.parametrize("compression", ["lz4", "zstd", "none"])
def test_damage_to_the_metadata_or_an_attachment_fails_the_data_section_crc(tmp_path, compression):
    # the metadata and attachments carry no CRC the official reader checks; the DataEnd record's CRC of the
    # whole data section covers them (the official StreamReader checks it too)
    import io

    from mcap.stream_reader import CRCValidationError, StreamReader

    trial = make_trial(n_frames=40)
    path = write_mcap(trial, tmp_path / "t.mcap", compression=compression)
    good = path.read_bytes()
    assert sum(1 for _ in StreamReader(io.BytesIO(good), validate_crcs=True).records) > 0
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    (times,) = [a for a in summary.attachment_indexes if a.name == "agbr/times.f64"]
    rate_at = good.index(repr(trial.rate).encode(), summary.metadata_indexes[0].offset)
    frames_at = good.index(b"n_frames", summary.metadata_indexes[0].offset) + len("n_frames") + 4  # its value
    assert good[frames_at : frames_at + 2] == b"40"
    # the CRC is checked first: a changed frame count would otherwise be reported as missing messages
    for where, at in (
        ("rate", rate_at),
        ("n_frames", frames_at),
        ("times attachment", times.offset + times.length - 5),
    ):
        bad = bytearray(good)
        bad[at] ^= 0x01  # the rate's first digit, 40 → 50 frames, the last byte of frame 39's time
        damaged = tmp_path / f"damaged_{where.replace(' ', '_')}.mcap"
        damaged.write_bytes(bytes(bad))
        with pytest.raises(MocapFormatError, match=rf"{damaged.name}: corrupt MCAP: the data section does not match"):
            read_mcap(damaged)
        with pytest.raises(CRCValidationError):
            for _ in StreamReader(io.BytesIO(bytes(bad)), validate_crcs=True).records:
                pass


def test_a_trial_read_from_mcap_names_the_mcap_in_its_errors(tmp_path):
    # the export it was converted from stays in source["path"]; what the user passed is the MCAP
    trial = make_trial(n_frames=20)
    trial.source["path"] = "/lab/walk.tsv"
    back = read_mcap(write_mcap(trial, tmp_path / "walk.mcap"))
    assert back.path == str(tmp_path / "walk.mcap") and back.source["path"] == "/lab/walk.tsv"
    with pytest.raises(KeyError, match="walk.mcap"):
        back.marker("no such marker")
    bad = tmp_path / "rate0.mcap"
    _official_file(bad, make_trial(n_frames=5, bodies=False), metadata={"rate": "0"})
    with pytest.raises(MocapFormatError, match=r"rate0.mcap: .*rate must be positive"):
        read_mcap(bad)


@pytest.mark.parametrize("key", ["rate", "marker_names", "source", "n_frames", "start_time", "events"])
def test_extra_metadata_cannot_replace_the_layouts_own_fields(tmp_path, key):
    with pytest.raises(ValueError, match=rf"extra_metadata keys \['{key}'\] are the layout's own fields"):
        write_mcap(make_trial(n_frames=20), tmp_path / "t.mcap", {key: 50})
    assert not (tmp_path / "t.mcap").exists()
    write_mcap(make_trial(n_frames=20), tmp_path / "t.mcap", {"lab": "A"})
    assert read_mcap_metadata(tmp_path / "t.mcap")["lab"] == "A"


def test_an_export_and_its_mcap_give_the_same_recording_name_and_id(tmp_path):
    from agbr_rerun.rrd.writer import recording_id_for

    tsv = write_qualisys_3d(make_trial(n_frames=20), tmp_path / "walk.tsv")
    direct, through = (
        read_trial(tsv, merge_6d=False),
        read_mcap(write_mcap(read_trial(tsv, merge_6d=False), tmp_path / "walk.mcap")),
    )
    assert through.path.endswith("walk.mcap") and through.source["path"] == str(tsv)
    assert recording_id_for(direct) == recording_id_for(through)
