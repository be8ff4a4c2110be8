"""Qualisys TSV: writer/reader round trips and every export quirk, against known values."""
from __future__ import annotations

import numpy as np
import pytest

from _mocap_fixtures import make_trial
from agbr_rerun import read_trial
from agbr_rerun.errors import MocapFormatError
from agbr_rerun.readers import read_qualisys, write_qualisys_3d, write_qualisys_6d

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


def _handmade_3d(rows: list[str], *, extra_header: str = "", frames: int | None = None, names="A\tNew 0001",
                 no_markers=None, column_row=True, trailing_tab=True, newline=CRLF) -> str:
    n = len(names.split("\t"))
    head = [
        "FILE_VERSION\t2", f"NO_OF_FRAMES\t{len(rows) if frames is None else frames}", "NO_OF_CAMERAS\t12",
        f"NO_OF_MARKERS\t{n if no_markers is None else no_markers}", "FREQUENCY\t100", "NO_OF_ANALOG\t0",
        "ANALOG_FREQUENCY\t0", "DESCRIPTION\t--", "TIME_STAMP\t2026-01-19, 10:24:53.089\t2063941.29639670",
        "DATA_INCLUDED\t3D", "EVENT\tstart\t1\t0.000", "EVENT\tturn\t3\t0.020",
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
    want = np.array([
        [[1, 2, 3], [10.5, -20.25, 30.125]],
        [[np.nan] * 3, [11, -21, 31]],
        [[np.nan] * 3, [np.nan] * 3],      # a partly empty triplet is a gap, `null` too
        [[1.75, 2.25, 3.25], [12, -22, 0]],  # one zero coordinate is a real value
    ]) / 1000.0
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
    text = text.replace("\t0.01000\t", "\t0.00800\t").replace("\t0.02000\t", "\t0.01600\t").replace("\t0.03000\t", "\t0.02400\t")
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
        old.write_text(_handmade_3d([r.split("\t", 2)[2] for r in ROWS], column_row=False).replace("FREQUENCY\t100", "FREQUENCY\tEXT"))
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
    head = ["NO_OF_FRAMES\t2", "NO_OF_CAMERAS\t8", "NO_OF_BODIES\t1", "FREQUENCY\t100", "NO_OF_ANALOG\t0",
            "ANALOG_FREQUENCY\t0", "DESCRIPTION\t--", "DATA_INCLUDED\t6D", "BODY_NAMES\tRB 1",
            "Frame\tTime\tRB 1\tY\tZ\tRoll\tPitch\tYaw\tResidual\t" + "\t".join(f"Rot[{i}]" for i in range(9)) + "\t"]
    rows = ["1\t0.000\t100.000\t200.000\t300.000\t0.000\t0.000\t90.000\t0.512\t0.000000\t1.000000\t0.000000\t-1.000000\t0.000000\t0.000000\t0.000000\t0.000000\t1.000000\t",
            "2\t0.010\t0.000\t0.000\t0.000\t0.000\t0.000\t0.000\t-1.000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t"]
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
