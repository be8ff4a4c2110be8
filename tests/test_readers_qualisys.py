"""Qualisys TSV: writer/reader round trips, every export quirk against known values, and the real QTM
exports (2026, 2020, 2010 layouts; expected values typed from their text)."""

from __future__ import annotations

import numpy as np
import pytest
from _mocap_fixtures import make_trial, real_file

from agbr_rerun import read_trial
from agbr_rerun.errors import MocapFormatError
from agbr_rerun.readers import read_qualisys, write_qualisys_3d, write_qualisys_6d
from agbr_rerun.trial import Event

CRLF = "\r\n"


def _same(a, b):
    return np.array_equal(a, b, equal_nan=True)


@pytest.mark.parametrize("gap", ["zero", "empty", "null"])
@pytest.mark.parametrize("column_row", [True, False])
@pytest.mark.parametrize("newline", ["\r\n", "\n"])
def test_3d_round_trip_quirk_variants(tmp_path, gap, column_row, newline):
    trial = make_trial()
    trial.markers[0, -1] = np.nan  # the first row ends with a gap: empty trailing cells, no column row
    path = write_qualisys_3d(trial, tmp_path / "a.tsv", gap=gap, column_row=column_row, newline=newline)
    back = read_trial(path)
    assert back.marker_names == trial.marker_names
    assert np.array_equal(np.isnan(back.markers), np.isnan(trial.markers))
    assert np.nanmax(np.abs(back.markers - trial.markers)) < 5e-10  # values sit on the file's 1 µm grid
    assert np.array_equal(back.times, np.arange(50) / 120.0) and back.rate == 120.0
    again = write_qualisys_3d(back, tmp_path / "b.tsv", gap=gap, column_row=column_row, newline=newline)
    assert again.read_bytes() == path.read_bytes()
    assert _same(read_trial(again).markers, back.markers)


def test_3d_writer_quirks_and_determinism(tmp_path):
    trial = make_trial()
    a = write_qualisys_3d(trial, tmp_path / "a.tsv").read_bytes()
    assert write_qualisys_3d(trial, tmp_path / "b.tsv").read_bytes() == a
    lines = a.decode().split(CRLF)
    col = next(ln for ln in lines if ln.startswith("Frame\t"))
    assert col.endswith("\t") and col.count("\t") == 2 + 3 * 4
    assert lines[0] == "FILE_VERSION\t2"
    assert "\t0.000\t0.000\t0.000" in lines[lines.index(col) + 4]  # frame 4: marker 1 missing
    assert not lines[lines.index(col) + 1].endswith("\t")
    assert "\n" not in a.decode().replace(CRLF, "")


def _handmade_3d(
    rows: list[str],
    *,
    extra_header: str = "",
    frames: int | None = None,
    names="A\tNew 0001",
    no_markers=None,
    column_row=True,
    trailing_tab=True,
    newline=CRLF,
) -> str:
    n = len(names.split("\t"))
    head = [
        "FILE_VERSION\t2",
        f"NO_OF_FRAMES\t{len(rows) if frames is None else frames}",
        "NO_OF_CAMERAS\t12",
        f"NO_OF_MARKERS\t{n if no_markers is None else no_markers}",
        "FREQUENCY\t100",
        "NO_OF_ANALOG\t0",
        "ANALOG_FREQUENCY\t0",
        "DESCRIPTION\t--",
        "TIME_STAMP\t2026-01-19, 10:24:53.089\t2063941.29639670",
        "DATA_INCLUDED\t3D",
        "EVENT\tstart\t1\t0.000",
        "EVENT\tturn\t3\t0.020",
    ]
    head += [ln for ln in extra_header.split("|") if ln]
    head += [f"MARKER_NAMES\t{names}", "TRAJECTORY_TYPES\t" + "\t".join((["Measured", "Gap-filled"] * n)[:n])]
    if column_row:
        cols = ["Frame", "Time"] + [f"{m} {a}" for m in names.split("\t") for a in "XYZ"]
        head.append("\t".join(cols) + ("\t" if trailing_tab else ""))
    return newline.join(head + rows) + newline


ROWS = [
    "1\t0.00000\t1.000\t2.000\t3.000\t10.500\t-20.250\t30.125",
    "2\t0.01000\t0.000\t0.000\t0.000\t11.000\t-21.000\t31.000",
    "3\t0.02000\t1.500\t\t\tnull\tnull\tnull",
    "4\t0.03000\t1.750\t2.250\t3.250\t12.000\t-22.000\t0.000",
]


def test_3d_handmade_export_with_every_header_key(tmp_path):
    path = tmp_path / "x.tsv"
    path.write_text(_handmade_3d(ROWS), newline="")
    trial = read_trial(path)
    want = (
        np.array(
            [
                [[1, 2, 3], [10.5, -20.25, 30.125]],
                [[np.nan] * 3, [11, -21, 31]],
                [[np.nan] * 3, [np.nan] * 3],  # a partly empty triplet is a gap, `null` too
                [[1.75, 2.25, 3.25], [12, -22, 0]],  # one zero coordinate is a real value
            ]
        )
        / 1000.0
    )
    assert _same(trial.markers, want)
    assert trial.marker_names == ["A", "New 0001"] and trial.rate == 100.0
    h = trial.source["header"]
    assert h["EVENT"] == [["start", "1", "0.000"], ["turn", "3", "0.020"]]
    assert h["TIME_STAMP"] == "2026-01-19, 10:24:53.089\t2063941.29639670" and h["NO_OF_CAMERAS"] == "12"
    assert trial.source["format"] == "qualisys-3d"


def test_3d_without_column_row_lf_and_data_only_columns(tmp_path):
    path = tmp_path / "old.tsv"
    rows = [r.split("\t", 2)[2] for r in ROWS]  # oldest exports: no Frame/Time columns either
    path.write_text(_handmade_3d(rows, column_row=False, newline="\n"), newline="")
    trial = read_trial(path)
    assert trial.markers.shape == (4, 2, 3) and np.array_equal(trial.times, np.arange(4) / 100)
    assert trial.markers[0, 1, 2] == pytest.approx(0.030125, abs=1e-15)


def test_frequency_ext_uses_time_column(tmp_path):
    path = tmp_path / "ext.tsv"
    rows = [r.replace("\t0.0", "\t0.0", 1) for r in ROWS]
    text = _handmade_3d(rows).replace("FREQUENCY\t100", "FREQUENCY\tEXT")
    text = (
        text.replace("\t0.01000\t", "\t0.00800\t")
        .replace("\t0.02000\t", "\t0.01600\t")
        .replace("\t0.03000\t", "\t0.02400\t")
    )
    path.write_text(text, newline="")
    trial = read_trial(path)
    assert trial.rate == pytest.approx(125.0) and np.allclose(trial.times, [0, 0.008, 0.016, 0.024])
    assert trial.source["header"]["FREQUENCY"] == "EXT"
    stuck = tmp_path / "stuck.tsv"
    stuck.write_text(text.replace("\t0.01600\t", "\t0.00800\t"), newline="")
    with pytest.raises(MocapFormatError, match="increase strictly") as err:
        read_trial(stuck)
    assert err.value.line == 18  # 14 header lines (2 of them events), the column row; frame 3
    with pytest.raises(MocapFormatError, match="needs a Time column"):
        old = tmp_path / "ext_old.tsv"
        old.write_text(
            _handmade_3d([r.split("\t", 2)[2] for r in ROWS], column_row=False).replace(
                "FREQUENCY\t100", "FREQUENCY\tEXT"
            )
        )
        read_trial(old)


def test_6d_round_trip_non_symmetric_rotation(tmp_path):
    trial = make_trial()
    path = write_qualisys_6d(trial, tmp_path / "a_6D.tsv")
    back = read_trial(path)
    pose, got = trial.bodies["robot"], back.bodies["robot"]
    lost = np.isnan(got[:, 0, 0])
    assert np.array_equal(lost, np.isnan(pose[:, 0, 0])) and lost.sum() == 1 and np.isnan(got[5]).all()
    ok = ~lost
    assert np.max(np.abs(got[ok, :3, :3] - pose[ok, :3, :3])) < 5.1e-7  # 6 decimals in Rot[]
    assert np.max(np.abs(got[ok, :3, 3] - pose[ok, :3, 3])) < 5e-10
    assert np.max(np.abs(got[ok, :3, :3] - pose[ok, :3, :3].transpose(0, 2, 1))) > 0.1  # would catch a transpose
    again = write_qualisys_6d(back, tmp_path / "b_6D.tsv")
    assert again.read_bytes() == path.read_bytes()
    lines = path.read_bytes().decode().split(CRLF)
    data = [ln for ln in lines if ln[:1].isdigit()]
    assert all(ln.endswith("\t") for ln in data) and "\t-1.000\t" in data[5]


def test_6d_rot_is_column_major_and_residual_minus_one_is_lost(tmp_path):
    # 90° about z: R = [[0,-1,0],[1,0,0],[0,0,1]]; column-major Rot[0..8] = 0 1 0 -1 0 0 0 0 1
    head = [
        "NO_OF_FRAMES\t2",
        "NO_OF_CAMERAS\t8",
        "NO_OF_BODIES\t1",
        "FREQUENCY\t100",
        "NO_OF_ANALOG\t0",
        "ANALOG_FREQUENCY\t0",
        "DESCRIPTION\t--",
        "DATA_INCLUDED\t6D",
        "BODY_NAMES\tRB 1",
        "Frame\tTime\tRB 1\tY\tZ\tRoll\tPitch\tYaw\tResidual\t" + "\t".join(f"Rot[{i}]" for i in range(9)) + "\t",
    ]
    rows = [
        "1\t0.000\t100.000\t200.000\t300.000\t0.000\t0.000\t90.000\t0.512\t0.000000\t1.000000\t0.000000\t-1.000000\t0.000000\t0.000000\t0.000000\t0.000000\t1.000000\t",
        "2\t0.010\t0.000\t0.000\t0.000\t0.000\t0.000\t0.000\t-1.000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t",
    ]
    path = tmp_path / "rb_6D.tsv"
    path.write_text(CRLF.join(head + rows) + CRLF, newline="")
    trial = read_trial(path)
    pose = trial.bodies["RB 1"]
    assert np.array_equal(pose[0], [[0, -1, 0, 0.1], [1, 0, 0, 0.2], [0, 0, 1, 0.3], [0, 0, 0, 1]])
    assert np.isnan(pose[1]).all() and trial.markers.shape == (2, 0, 3)
    assert trial.source["format"] == "qualisys-6d"


def test_3d_file_picks_up_sibling_6d_bodies(tmp_path):
    trial = make_trial()
    write_qualisys_3d(trial, tmp_path / "walk.tsv")
    write_qualisys_6d(trial, tmp_path / "walk_6D.tsv")
    both = read_qualisys(tmp_path / "walk.tsv")
    assert list(both.bodies) == ["robot"] and both.source["bodies_from"].endswith("walk_6D.tsv")
    assert read_qualisys(tmp_path / "walk.tsv", merge_6d=False).bodies == {}


@pytest.mark.parametrize("lost,column_row,newline", [("zero", True, "\n"), ("nan", False, "\r\n")])
def test_6d_variants_lost_as_zero_and_no_column_row(tmp_path, lost, column_row, newline):
    trial = make_trial()
    path = write_qualisys_6d(trial, tmp_path / "v_6D.tsv", lost=lost, column_row=column_row, newline=newline)
    text = path.read_bytes().decode()
    assert ("Frame\t" in text) == column_row and ("\r\n" in text) == (newline == "\r\n")
    got = read_trial(path).bodies["robot"]
    assert np.isnan(got[5]).all() and not np.isnan(np.delete(got, 5, axis=0)).any()
    assert np.max(np.abs(np.delete(got - trial.bodies["robot"], 5, axis=0))) < 5.1e-7


def test_writers_refuse_names_the_format_cannot_hold(tmp_path):
    from agbr_rerun.readers import write_csv
    from agbr_rerun.trial import Trial

    tabbed = Trial(np.zeros(2), np.zeros((2, 1, 3)), ["a\tb"], 100.0)
    with pytest.raises(MocapFormatError, match="cannot be written"):
        write_qualisys_3d(tabbed, tmp_path / "t.tsv")
    with pytest.raises(MocapFormatError, match="cannot be written"):
        write_csv(Trial(np.zeros(2), np.zeros((2, 1, 3)), ["a,b"], 100.0), tmp_path / "t.csv")
    with pytest.raises(MocapFormatError, match="no 6D bodies to write"):
        write_qualisys_6d(tabbed, tmp_path / "t_6D.tsv")
    assert not list(tmp_path.iterdir())  # nothing half-written


# ---- real exports (expected values typed from the files' text) ----


def test_real_qtm_2026_3d_export():
    import datetime as dt

    path = real_file("real/reiv_m1.tsv")
    trial = read_trial(path)
    assert trial.n_frames == 2000 and trial.rate == 100.0 and len(trial.marker_names) == 15
    assert trial.marker_names[:3] == ["New 0000", "New 0002", "New 0003"]  # MARKER_NAMES skips New 0001
    # line 13: 1<TAB>0.00000<TAB>819.834<TAB>277.770<TAB>22.421 ...; line 2012: 2000<TAB>19.99000<TAB>819.672 ...
    assert np.array_equal(trial.marker("New 0000")[0], np.array([819.834, 277.770, 22.421]) / 1000)
    assert np.array_equal(trial.marker("New 0000")[-1], np.array([819.672, 279.117, 24.583]) / 1000)
    assert np.array_equal(trial.marker("New 0015")[-1], np.array([899.476, -167.774, 72.827]) / 1000)
    assert trial.times[-1] == 19.99 and not np.isnan(trial.markers).any()
    # TIME_STAMP 2026-01-19, 10:19:43.755 (local time, read as UTC)
    assert trial.start_time == dt.datetime(2026, 1, 19, 10, 19, 43, 755000, tzinfo=dt.UTC).timestamp()


def test_real_qtm_6d_export_without_twin():
    path = real_file("real/shiplab_6D.tsv")
    trial = read_trial(path)
    assert list(trial.bodies) == ["PSVH"] and trial.n_frames == 22245 and trial.rate == 100.0
    pose = trial.bodies["PSVH"]
    assert np.array_equal(pose[0, :3, 3], np.array([-194.91974, 2.24150, 0.99661]) / 1000)
    # last line: Rot[0..8] = -0.03441 0.99929 0.01557 -0.99820 -0.03360 -0.04961 -0.04906 -0.01725 0.99865
    assert np.array_equal(
        pose[-1, :3, :3],
        np.array([[-0.03441, -0.99820, -0.04906], [0.99929, -0.03360, -0.01725], [0.01557, -0.04961, 0.99865]]),
    )
    assert np.array_equal(pose[-1, :3, 3], np.array([-275.63258, 37.31118, -6.84514]) / 1000)
    assert not np.isnan(pose).any()  # no residual −1 in this file
    assert trial.times[-1] == 222.44


def test_real_qtm_2010_twins_read_every_body():
    three, six = real_file("real/stand_3D.tsv"), real_file("real/stand_6D.tsv")
    alone = read_trial(six)
    names = ["Upper Leg IMU", "Foot IMU", "Lower Leg IMU"]
    assert list(alone.bodies) == names and alone.n_frames == 513 and alone.rate == 256.0
    # line 12, cells 1-3, 18-20 and 35-37 (an empty cell between bodies, 51 cells a row)
    xyz = ([-805.16156, 143.27263, -614.23413], [-789.75952, 218.78049, -61.97728], [-831.49512, 159.71538, -186.52727])
    for name, want in zip(names, xyz, strict=True):
        assert np.array_equal(alone.bodies[name][0, :3, 3], np.array(want) / 1000)
        assert not np.isnan(alone.bodies[name]).any()  # every body on every frame (was NaN for two of three)
    # Lower Leg IMU Rot[0..8] on line 12, cells 42-50, column-major
    assert np.array_equal(
        alone.bodies["Lower Leg IMU"][0, :3, :3],
        np.array([[0.14612, -0.57001, -0.80854], [-0.14833, -0.82069, 0.55178], [-0.97808, 0.03931, -0.20447]]),
    )
    both = read_trial(three)  # X_3D.tsv merges X_6D.tsv
    assert both.source["bodies_from"] == str(six) and list(both.bodies) == names
    assert both.marker_names[:2] == ["Hip", "Thigh"] and len(both.marker_names) == 14
    assert np.array_equal(both.marker("Hip")[0], np.array([-804.935, 123.585, -978.146]) / 1000)  # line 11
    assert np.array_equal(both.marker("Lower Leg IMU - 3")[-1], np.array([-764.480, 257.803, -189.281]) / 1000)
    assert both.times[-1] == 512 / 256
    assert np.array_equal(both.bodies["Foot IMU"], alone.bodies["Foot IMU"], equal_nan=True)


def test_real_qtm_angle_export_is_refused_by_name():
    with pytest.raises(MocapFormatError) as err:
        read_trial(real_file("real/reiv_angle_q1.tsv"))
    assert err.value.problem == "QTM export of type Angle is not supported (supported: 3D, 6D)"
    assert err.value.line == 5  # DATA_INCLUDED<TAB>Angle


# ---- quirks, on hand-made files ----


def _body_row(
    x: float,
    y: float,
    z: float,
    rot: str = "1.00000\t0.00000\t0.00000\t0.00000\t1.00000\t0.00000\t0.00000\t0.00000\t1.00000",
) -> str:
    return f"{x:.5f}\t{y:.5f}\t{z:.5f}\t0.00000\t0.00000\t0.00000\t0.50000\t{rot}"


def _qtm_2010_6d(rows: list[str], names=("A", "B", "C")) -> str:
    head = [
        f"NO_OF_FRAMES\t{len(rows)}",
        "NO_OF_CAMERAS\t3",
        f"NO_OF_BODIES\t{len(names)}",
        "FREQUENCY\t256",
        "NO_OF_ANALOG\t0",
        "ANALOG_FREQUENCY\t0",
        "DESCRIPTION\t--",
        "TIME_STAMP\t2010-10-13, 17:05:42\t112096.15",
        "DATA_INCLUDED\t6D",
        "BODY_NAMES\t" + "\t".join(names),
        "\t".join(
            " " + c for c in ["X", "Y", "Z", "Yaw", "Pitch", "Roll", "Residual"] + [f"Rot[{i}]" for i in range(9)]
        ),
    ]
    return CRLF.join(head + rows) + CRLF


def test_2010_6d_layout_reads_each_body_at_its_own_columns(tmp_path):
    z90 = "0.00000\t1.00000\t0.00000\t-1.00000\t0.00000\t0.00000\t0.00000\t0.00000\t1.00000"
    rows = [
        "\t\t".join([_body_row(1, 2, 3), _body_row(10, 20, 30, z90), _body_row(100, 200, 300)]) + "\t",
        "\t\t".join([_body_row(4, 5, 6), _body_row(40, 50, 60), _body_row(400, 500, 600, z90)]) + "\t",
    ]
    path = tmp_path / "old_6D.tsv"
    path.write_text(_qtm_2010_6d(rows), newline="")
    trial = read_trial(path)
    assert [trial.bodies[b][1, :3, 3].tolist() for b in "ABC"] == [
        [0.004, 0.005, 0.006],
        [0.04, 0.05, 0.06],
        [0.4, 0.5, 0.6],
    ]
    assert np.array_equal(trial.bodies["B"][0, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert np.array_equal(trial.bodies["C"][1, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    # the same layout without its column row
    bare = tmp_path / "bare_6D.tsv"
    bare.write_text(CRLF.join(_qtm_2010_6d(rows).split(CRLF)[:-4] + rows) + CRLF, newline="")
    assert np.array_equal(read_trial(bare).bodies["C"], trial.bodies["C"])
    # a value where the empty cell between two bodies should be is not guessed at
    broken = tmp_path / "broken_6D.tsv"
    broken.write_text(_qtm_2010_6d([rows[0], rows[1].replace("\t\t", "\t7.0\t", 1)]), newline="")
    with pytest.raises(MocapFormatError, match="empty cell between bodies 'A' and 'B'") as err:
        read_trial(broken)
    assert err.value.line == 13


def test_mixed_case_keys_and_blank_lines_in_the_header(tmp_path):
    text = _handmade_3d(ROWS).replace("MARKER_NAMES", "Marker_Names").replace("NO_OF_FRAMES", "no_of_frames")
    text = text.replace("DATA_INCLUDED\t3D" + CRLF, CRLF + "DATA_INCLUDED\t3D" + CRLF + CRLF)
    path = tmp_path / "x.tsv"
    path.write_text(CRLF + text, newline="")
    trial = read_trial(path)
    assert trial.marker_names == ["A", "New 0001"] and trial.n_frames == 4
    assert trial.markers[0, 1, 2] == pytest.approx(0.030125, abs=1e-15)
    assert trial.source["header"]["MARKER_NAMES"] == ["A", "New 0001"]


def test_time_column_frame_offset_events_and_time_stamp(tmp_path):
    import datetime as dt

    # an export of frames 1001.. at 100 Hz: the first frame is at 10 s
    rows = [f"{1000 + i}\t{(999 + i) / 100:.5f}\t" + r.split("\t", 2)[2] for i, r in enumerate(ROWS, start=1)]
    text = (
        _handmade_3d(rows)
        .replace("EVENT\tstart\t1\t0.000", "EVENT\tstart\t1001\t10.000")
        .replace("EVENT\tturn\t3\t0.020", "EVENT\tturn\t1003\t10.020")
    )
    path = tmp_path / "late.tsv"
    path.write_text(text, newline="")
    trial = read_trial(path)
    assert np.array_equal(trial.times, (1000 + np.arange(4)) / 100)
    assert trial.events == [Event("start", 10.0, 0), Event("turn", 10.02, 2)]
    assert trial.start_time == dt.datetime(2026, 1, 19, 10, 24, 53, 89000, tzinfo=dt.UTC).timestamp()
    bad = tmp_path / "bad.tsv"
    bad.write_text(text.replace("EVENT\tturn\t1003\t10.020", "EVENT\tturn\t1003\t10.500"), newline="")
    with pytest.raises(MocapFormatError, match="EVENT 'turn': frame 1003 is at 10.02 s") as err:
        read_trial(bad)
    assert err.value.line == 12
    dropped = tmp_path / "dropped.tsv"
    dropped.write_text(text.replace("1003\t10.02000", "1004\t10.03000"), newline="")
    with pytest.raises(MocapFormatError, match="frame number 1004 after 1002") as err:
        read_trial(dropped)
    assert err.value.line == 18


def test_column_row_must_agree_with_marker_names(tmp_path):
    path = tmp_path / "swap.tsv"
    path.write_text(_handmade_3d(ROWS).replace("A X\tA Y\tA Z", "B X\tB Y\tB Z"), newline="")
    with pytest.raises(MocapFormatError, match="column 3 of the column row is 'B X', MARKER_NAMES says 'A X'") as err:
        read_trial(path)
    assert err.value.line == 15


@pytest.mark.parametrize("three_name", ["walk.tsv", "walk_3D.tsv"])
def test_twin_that_fails_never_breaks_its_sibling(tmp_path, three_name):
    trial = make_trial()
    write_qualisys_3d(trial, tmp_path / three_name)
    six = write_qualisys_6d(trial, tmp_path / "walk_6D.tsv")
    assert list(read_trial(tmp_path / three_name).bodies) == ["robot"]
    six.write_bytes(six.read_bytes().replace(b"NO_OF_FRAMES\t50", b"NO_OF_FRAMES\t51"))
    with pytest.warns(UserWarning, match=r"walk_6D.tsv:2: NO_OF_FRAMES says 51") as record:
        back = read_trial(tmp_path / three_name)
    assert three_name in str(record[0].message)
    assert back.bodies == {} and np.array_equal(
        back.markers, read_qualisys(tmp_path / three_name, merge_6d=False).markers, equal_nan=True
    )
    assert "NO_OF_FRAMES says 51" in back.source["twin_6d_error"]


def test_implausible_and_infinite_cells_name_line_and_marker(tmp_path):
    for cell, problem in (("1e999", "infinite coordinate inf"), ("1e300", "implausible coordinate 1e+300")):
        path = tmp_path / "far.tsv"
        path.write_text(_handmade_3d(ROWS).replace("\t-21.000\t", f"\t{cell}\t"), newline="")
        with pytest.raises(MocapFormatError) as err:
            read_trial(path)
        assert f"{problem} mm in column 7 ('New 0001' Y)" in err.value.problem and err.value.line == 17


@pytest.mark.parametrize("kind", ["Angle", "Analog", "Force", "Skeleton"])
def test_unsupported_qtm_types(tmp_path, kind):
    path = tmp_path / "t.tsv"
    path.write_text(_handmade_3d(ROWS).replace("DATA_INCLUDED\t3D", f"DATA_INCLUDED\t{kind}"), newline="")
    with pytest.raises(MocapFormatError) as err:
        read_trial(path)
    assert err.value.problem == f"QTM export of type {kind} is not supported (supported: 3D, 6D)"


def test_a_first_frame_of_gaps_in_an_export_without_frame_and_time_columns_is_a_frame(tmp_path):
    # stand_3D.tsv has no Frame / Time columns: a row where every marker is a gap is tabs only, and it is
    # the first frame, not a blank line ending the header
    lines = real_file("real/stand_3D.tsv").read_bytes().split(b"\r\n")
    assert lines[10].startswith(b"-804.935\t123.585\t-978.146\t")  # line 11, frame 1
    lines[10] = b"\t" * 41  # 14 markers x 3 cells
    path = tmp_path / "gap_first_3D.tsv"
    path.write_bytes(b"\r\n".join(lines))
    trial = read_trial(path, merge_6d=False)
    assert trial.n_frames == 513 and np.isnan(trial.markers[0]).all()
    assert np.allclose(trial.markers[1, 0], np.array([-804.937, 123.658, -978.293]) / 1000, rtol=0, atol=1e-12)
    assert trial.times[1] == 1 / 256  # line 12 is frame 2, one period after frame 1 (FREQUENCY 256)


def test_a_header_only_export_without_a_column_row_is_a_trial_of_no_frames(tmp_path):
    lines = real_file("real/stand_3D.tsv").read_bytes().split(b"\r\n")
    assert lines[0] == b"NO_OF_FRAMES\t513" and lines[10].startswith(b"-804.935")  # 10 header lines, then data
    head = [b"NO_OF_FRAMES\t0", *lines[1:10]]
    path = tmp_path / "empty_3D.tsv"
    path.write_bytes(b"\r\n".join(head) + b"\r\n")
    trial = read_trial(path, merge_6d=False)
    assert trial.n_frames == 0 and trial.markers.shape == (0, 14, 3) and trial.marker_names[0] == "Hip"
