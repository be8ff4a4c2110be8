"""Vicon Nexus CSV: the real pyomeca export (values typed from its text) and hand-laid files for each
quirk: other blocks before the trajectories, units rows, a missing units row, frame numbering."""

from __future__ import annotations

import numpy as np
import pytest
from _mocap_fixtures import make_trial, real_file, vicon_text

from agbr_rerun import read_trial
from agbr_rerun.errors import MocapFormatError
from agbr_rerun.readers import read_vicon, sniff_format


def test_real_nexus_export():
    path = real_file("real/vicon_markers.csv")
    assert sniff_format(path) == "vicon"
    trial = read_trial(path)
    assert trial.rate == 100.0 and trial.n_frames == 580  # line 2: 100; frames 1..580 on lines 6..585
    assert len(trial.marker_names) == 51
    assert trial.marker_names[0] == "boite:gauche_ext" and trial.marker_names[-1] == "Daphnee:LATH"
    assert np.array_equal(trial.marker("boite:gauche_ext")[0], np.array([44.1628, -276.862, 675.697]) / 1000)  # line 6
    assert np.array_equal(trial.marker("boite:gauche_ext")[-1], np.array([99.2596, -259.171, 903.981]) / 1000)
    # Daphnee:LASTC (columns 147-149) is empty on line 124 (frame 119), present on line 123
    lastc = trial.marker("Daphnee:LASTC")
    assert np.isnan(lastc[118]).all() and np.array_equal(lastc[117], np.array([138.52, 292.995, 712.443]) / 1000)
    assert trial.times[0] == 0.0 and trial.times[-1] == pytest.approx(5.79, abs=1e-12)
    assert trial.source["header"]["skipped_blocks"] == []


def test_devices_and_model_outputs_are_skipped_with_a_warning(tmp_path):
    trial = make_trial(n_frames=20, bodies=False)
    path = tmp_path / "full.csv"
    path.write_text(vicon_text(trial, blocks_before=True, first_frame=101), newline="")
    with pytest.warns(UserWarning, match="Devices, Model Outputs skipped"):
        back = read_trial(path)
    assert back.marker_names == [f"S:{n}" for n in trial.marker_names]
    assert np.nanmax(np.abs(back.markers - trial.markers)) < 5e-9
    assert np.array_equal(np.isnan(back.markers), np.isnan(trial.markers))
    assert back.times[0] == pytest.approx(100 / 120.0)  # frame 101 (frames count from 1)
    assert back.source["header"]["skipped_blocks"] == ["Devices", "Model Outputs"]


def test_units_row_in_metres_and_a_missing_units_row(tmp_path):
    trial = make_trial(n_frames=15, bodies=False)
    m = tmp_path / "m.csv"
    m.write_text(vicon_text(trial, units_row="m"), newline="")
    assert np.nanmax(np.abs(read_trial(m).markers - trial.markers)) < 5.1e-6  # 5 decimals of a metre
    bare = tmp_path / "bare.csv"
    bare.write_text(vicon_text(trial, units_row=None), newline="")
    with pytest.raises(MocapFormatError, match="units not declared"):
        read_trial(bare)
    assert np.nanmax(np.abs(read_vicon(bare, units="mm").markers - trial.markers)) < 5e-9
    with pytest.raises(MocapFormatError, match="units row says 'm' but units='mm'"):
        read_vicon(m, units="mm")


def _lines(trial, **kw):
    return vicon_text(trial, **kw).split("\r\n")


@pytest.mark.parametrize(
    "change,problem,line",
    [
        (lambda ls: ["Devices" + ls[0][len("Trajectories") :]] + ls[1:], "without a Trajectories block", 1),
        (lambda ls: ls[:3] + [ls[3].replace("X,Y,Z", "X,Y,Q", 1)] + ls[4:], "not one marker's X, Y, Z", 4),
        (lambda ls: ls[:6] + [ls[6].replace("2,0,", "2,3,", 1)] + ls[7:], "Sub Frame 3", 7),
        (lambda ls: ls[:6] + [ls[6].replace("2,0,", "4,0,", 1)] + ls[7:], "frame number 4 after 1", 7),
        (
            lambda ls: (
                ls[:7] + [ls[7].replace(",", ",1e300,", 2).replace(",1e300,", ",", 1).rsplit(",", 1)[0]] + ls[8:]
            ),
            "implausible coordinate 1e+297 m in column 3",
            8,
        ),
        (lambda ls: ls[:1] + ["fast" + ls[1][3:]] + ls[2:], "rate is not a number", 2),
    ],
)
def test_bad_vicon_files_name_the_line(tmp_path, change, problem, line):
    lines = _lines(make_trial(n_frames=10, bodies=False, gaps=False))
    path = tmp_path / "bad.csv"
    path.write_text("\r\n".join(change(lines)), newline="")
    with pytest.raises(MocapFormatError) as err:
        read_trial(path)
    assert problem in str(err.value) and err.value.line == line, str(err.value)


def test_a_blank_line_inside_the_real_rows_is_an_error_not_the_end_of_the_trial(tmp_path):
    lines = real_file("real/vicon_markers.csv").read_bytes().split(b"\n")
    path = tmp_path / "blank.csv"
    path.write_bytes(b"\n".join(lines[:105] + [b"\r"] + lines[105:]))  # a blank line 106, between frames 100 and 101
    with pytest.raises(MocapFormatError) as err:
        read_trial(path)
    assert err.value.line == 106 and "blank line inside the Trajectories rows" in err.value.problem


def test_a_block_this_reader_does_not_know_after_the_trajectories_is_skipped_with_a_warning(tmp_path):
    trial = make_trial(n_frames=12, bodies=False)
    text = vicon_text(trial).rstrip("\r\n") + "\r\n\r\nForce Plates,,\r\n1000,,\r\nFrame,Sub Frame,Fx\r\n1,0,2.5\r\n"
    path = tmp_path / "more.csv"
    path.write_text(text, newline="")
    with pytest.warns(UserWarning, match="Force Plates skipped"):
        back = read_trial(path)
    assert back.n_frames == 12 and back.source["header"]["skipped_blocks"] == ["Force Plates"]
    assert np.array_equal(np.isnan(back.markers), np.isnan(trial.markers))
