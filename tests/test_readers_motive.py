"""OptiTrack Motive CSV: the real Motive 1.23 export (values typed from its text) and hand-laid files for
each quirk: quaternion and Euler rotations, mm, BOM, skeleton bones, constraint markers, unknown types."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest
from _mocap_fixtures import make_trial, motive_text, real_file
from scipy.spatial.transform import Rotation

from agbr_rerun import read_trial
from agbr_rerun.errors import MocapFormatError
from agbr_rerun.readers import read_motive, sniff_format

UTC = dt.UTC


def test_real_motive_123_export():
    path = real_file("real/motive123.csv")
    assert sniff_format(path) == "motive"
    trial = read_trial(path)
    assert trial.rate == 120.0 and trial.n_frames == 712  # Export Frame Rate 120.000000, Total Exported Frames 712
    assert trial.times[-1] == pytest.approx(5.925, abs=1e-12)  # last row: 711,5.925000
    assert list(trial.bodies) == ["RigidBody"]
    physical = [f"RigidBody:Marker{i}" for i in range(1, 7)] + ["Unlabeled 2278", "Unlabeled 2279", "Unlabeled 2280"]
    assert trial.marker_names == [f"RigidBody:Marker{i} (constraint)" for i in range(1, 7)] + physical
    # line 8: 0,0.000000,-0.014014,-0.708181,0.013051,-0.705771,0.129793,0.043968,1.051117,...
    pose = trial.bodies["RigidBody"][0]
    want = Rotation.from_quat([-0.014014, -0.708181, 0.013051, -0.705771]).as_matrix()
    assert np.allclose(pose[:3, :3], want, atol=1e-6) and np.allclose(pose[:3, 3], [0.129793, 0.043968, 1.051117])
    # the measured RigidBody:Marker1 on line 8 (columns 35-37) and its constraint (columns 11-13)
    assert np.array_equal(trial.marker("RigidBody:Marker1")[0], [0.095130, 0.010077, 0.406434])
    assert np.array_equal(trial.marker("RigidBody:Marker1 (constraint)")[0], [0.095125, 0.010170, 0.406502])
    assert np.array_equal(trial.marker("Unlabeled 2280")[-1], [0.167697, 0.041172, 1.114135])
    # line 12 (frame 4): the rigid body and its constraints are empty, the measured markers are not
    assert np.isnan(trial.bodies["RigidBody"][4]).all() and not np.isnan(trial.bodies["RigidBody"][5]).any()
    assert np.isnan(trial.marker("RigidBody:Marker3 (constraint)")[4]).all()
    assert np.array_equal(trial.marker("RigidBody:Marker1")[4], [0.095126, 0.010081, 0.406440])
    # Capture Start Time 2020-08-03 11.05.00.387 AM (read as UTC)
    assert trial.start_time == dt.datetime(2020, 8, 3, 11, 5, 0, 387000, tzinfo=UTC).timestamp()
    assert read_motive(path, constraint_markers=False).marker_names == physical


@pytest.mark.parametrize("rotation", ["Quaternion", "XYZ", "ZXY", "YZX"])
def test_rotation_types_give_the_same_poses(tmp_path, rotation):
    trial = make_trial(n_frames=30)
    path = tmp_path / "take.csv"
    path.write_text(motive_text(trial, rotation=rotation), newline="")
    back = read_trial(path)
    got, want = back.bodies["robot"], trial.bodies["robot"]
    assert np.array_equal(np.isnan(got[:, 0, 0]), np.isnan(want[:, 0, 0]))
    ok = ~np.isnan(want[:, 0, 0])
    assert np.abs(got[ok] - want[ok]).max() < 1e-7
    if rotation != "Quaternion":  # a wrong (extrinsic) order would be far off for these 3-axis rotations
        wrong = Rotation.from_euler(
            rotation.lower(), Rotation.from_matrix(want[ok, :3, :3]).as_euler(rotation, degrees=True), degrees=True
        ).as_matrix()
        assert np.abs(wrong - want[ok, :3, :3]).max() > 0.01


def test_millimetres_bom_first_frame_and_constraints(tmp_path):
    trial = make_trial(n_frames=20)
    path = tmp_path / "mm.csv"
    path.write_bytes(b"\xef\xbb\xbf" + motive_text(trial, units="Millimeters", first_frame=240).encode())
    back = read_trial(path)
    assert np.nanmax(np.abs(back.marker("body front") - trial.marker("body front"))) < 1e-12
    assert np.allclose(back.times, (240 + np.arange(20)) / 120.0, rtol=0, atol=1e-15)  # 2 s in: frame 240
    assert back.marker_names[:4] == trial.marker_names and back.marker_names[4] == "body front (constraint)"
    assert np.isnan(back.marker("body rear")[3]).all()  # the gap
    assert back.start_time == dt.datetime(2021, 5, 4, 13, 2, 3, 456000, tzinfo=UTC).timestamp()


def test_skeleton_bones_are_bodies(tmp_path):
    trial = make_trial(n_frames=10, gaps=False)
    path = tmp_path / "skel.csv"
    path.write_text(motive_text(trial, bones=True, version="1.24"), newline="")
    back = read_trial(path)
    assert list(back.bodies) == ["robot"] and back.marker_names[-1] == "New 0001 (constraint)"
    assert np.nanmax(np.abs(back.bodies["robot"] - trial.bodies["robot"])) < 1e-7


def test_units_must_be_stated(tmp_path):
    trial = make_trial(n_frames=8, gaps=False)
    path = tmp_path / "old.csv"
    path.write_text(motive_text(trial, units=None, version="1.21"), newline="")
    with pytest.raises(MocapFormatError, match="units not declared") as err:
        read_trial(path)
    assert err.value.line == 1
    assert read_trial(path, units="m").markers.shape == (8, 8, 3)
    other = tmp_path / "m.csv"
    other.write_text(motive_text(trial), newline="")
    with pytest.raises(MocapFormatError, match="states units 'Meters' but units='mm'"):
        read_trial(other, units="mm")


def test_unknown_object_type_is_skipped_with_a_warning(tmp_path):
    text = motive_text(make_trial(n_frames=8, bodies=False, gaps=False), constraints=False)
    lines = text.split("\r\n")
    lines[2] = lines[2].replace("Marker", "Trained Markerset", 3)  # the first marker's three columns
    path = tmp_path / "tm.csv"
    path.write_text("\r\n".join(lines), newline="")
    with pytest.warns(UserWarning, match="Trained Markerset 'body front'.* skipped"):
        back = read_trial(path)
    assert back.marker_names == ["body rear", "New 0000", "New 0001"]


def _cell(line: str, j: int, text: str) -> str:
    cells = line.split(",")
    cells[j] = text
    return ",".join(cells)


@pytest.mark.parametrize(
    "change,problem,line",
    [
        (
            lambda ls: [ls[0].replace("Format Version,1.23", "Format Version,1.1")] + ls[1:],
            "looks like an OptiTrack Motive CSV, format version 1.1",
            1,
        ),
        (
            lambda ls: [ls[0].replace("Rotation Type,Quaternion", "Rotation Type,Matrix")] + ls[1:],
            "Rotation Type 'Matrix'",
            1,
        ),
        (
            lambda ls: [ls[0].replace("Coordinate Space,Global", "Coordinate Space,Local")] + ls[1:],
            "Coordinate Space 'Local'",
            1,
        ),
        (lambda ls: ls[:6] + [ls[6].replace("X,Y,Z,W", "X,Y,Q,W", 1)] + ls[7:], "Rotation Q is not understood", 7),
        (
            lambda ls: ls[:9] + [_cell(ls[9], 3, "1e999")] + ls[10:],
            "infinite value inf in column 4 ('robot' rotation)",
            10,
        ),
        (lambda ls: ls[:2] + ls[3:], "no 'Type' row", 6),
        (
            lambda ls: [ls[0].replace("Total Exported Frames,8", "Total Exported Frames,9")] + ls[1:],
            "Total Exported Frames says 9 but the file has 8",
            1,
        ),
        (lambda ls: ls[:8] + [_cell(ls[8], 1, "0.0133")] + ls[9:], "Time (Seconds) 0.0133 s does not match frame 1", 9),
        (lambda ls: ls[:9] + [_cell(ls[9], 0, "3")] + ls[10:], "frame number 3 after 1", 10),
    ],
)
def test_bad_motive_files_name_the_line(tmp_path, change, problem, line):
    lines = motive_text(make_trial(n_frames=8, gaps=False)).split("\r\n")
    path = tmp_path / "bad.csv"
    path.write_text("\r\n".join(change(lines)), newline="")
    with pytest.raises(MocapFormatError) as err:
        read_trial(path)
    assert problem in str(err.value) and err.value.line == line, str(err.value)


def test_implausible_position_names_the_cell(tmp_path):
    lines = motive_text(make_trial(n_frames=8, gaps=False)).split("\r\n")
    cells = lines[12].split(",")
    cells[7] = "1e300"  # the rigid body's Position Y on frame 5
    lines[12] = ",".join(cells)
    path = tmp_path / "far.csv"
    path.write_text("\r\n".join(lines), newline="")
    with pytest.raises(
        MocapFormatError, match=r"implausible coordinate 1e\+300 m in column 8 \('robot' position\) \(farther than"
    ) as err:
        read_trial(path)
    assert err.value.line == 13
