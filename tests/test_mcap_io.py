"""MCAP store: bit-exact round trips, official decoders, and Rerun's own MCAP importer."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from _env import child_env
from _mocap_fixtures import make_trial
from agbr_rerun import read_trial
from agbr_rerun.errors import MocapFormatError
from agbr_rerun.mcap_io import read_mcap, read_mcap_metadata, write_mcap
from agbr_rerun.readers import write_qualisys_3d, write_qualisys_6d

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
        assert ns == log_time == round(tsv_trial.times[i] * 1e9)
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
    subprocess.run([str(RERUN), "mcap", "convert", str(path), "-o", str(rrd)], check=True, env=env,
                   capture_output=True, timeout=120)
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
        schema = w.register_schema("foxglove.PointCloud", "protobuf",
                                   build_file_descriptor_set(PointCloud).SerializeToString())
        channel = w.register_channel("/mocap/markers", "protobuf", schema)
        for i, frame in enumerate(pts):
            padded = np.zeros((2, 5))
            padded[:, [2, 0, 4]] = frame  # x at byte 16, y at 0, z at 32; stride 40
            msg = PointCloud(point_stride=40, data=padded.tobytes(), fields=[
                PackedElementField(name="y", offset=0, type=PackedElementField.FLOAT64),
                PackedElementField(name="x", offset=16, type=PackedElementField.FLOAT64),
                PackedElementField(name="z", offset=32, type=PackedElementField.FLOAT64)])
            w.add_message(channel, i * 10_000_000, msg.SerializeToString(), i * 10_000_000, i)
        w.add_metadata("agbr.trial", {"marker_names": '["a", "b"]', "rate": "100.0", "n_frames": "2"})
        w.finish()
    trial = read_mcap(path)
    assert np.array_equal(trial.markers, pts, equal_nan=True)
    assert np.array_equal(trial.times, [0.0, 0.01]) and trial.rate == 100.0


def test_timestamps_of_long_recordings_decode_exactly(tmp_path):
    """Seconds and nanoseconds varints of every length land in the right message (grouped assembly)."""
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    from agbr_rerun.mcap_io import _pointcloud_messages

    ns = np.array([0, 7, 999_999_999, 1_000_000_000, 127_000_000_001, 2**40 + 12345, 16_383 * 10**9])
    markers = np.arange(len(ns) * 6, dtype=float).reshape(len(ns), 2, 3)
    for i, msg in enumerate(_pointcloud_messages(markers, ns)):
        cloud = PointCloud.FromString(msg)
        assert cloud.timestamp.seconds * 10**9 + cloud.timestamp.nanos == ns[i]
        assert np.array_equal(np.frombuffer(cloud.data, "<f8").reshape(2, 3), markers[i])
