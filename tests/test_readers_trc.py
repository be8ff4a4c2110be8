"""OpenSim TRC: the real Hamner running trial (values typed from its text) and hand-laid files for each
quirk: metres, no blank line before the data, a marker written as zeros, header mismatches."""

from __future__ import annotations

import numpy as np
import pytest
from _mocap_fixtures import make_trial, real_file, trc_text

from agbr_rerun import read_trial
from agbr_rerun.errors import MocapFormatError
from agbr_rerun.readers import sniff_format


def test_real_opensim_trc():
    path = real_file("gait/opensim_subject02_running.trc")
    assert sniff_format(path) == "trc"
    trial = read_trial(path)
    assert trial.rate == 60.0 and trial.n_frames == 600 and len(trial.marker_names) == 41  # line 3
    assert trial.marker_names[:3] == ["R.ASIS", "L.ASIS", "V.Sacral"]
    assert np.array_equal(trial.marker("R.ASIS")[0], [0.8090094, 1.03451831, -0.06461081])  # line 7, mm
    assert np.array_equal(trial.marker("R.ASIS")[-1], [0.86784558, 1.04180701, -0.06799052])  # line 606
    # Time on line 606 is 9.983000 (rounded); frame 600 at 60 Hz is 599/60 s
    assert trial.times[-1] == 599 / 60 and trial.times[1] == 1 / 60
    assert np.isnan(trial.marker("L.Bicep")).all()  # written as 0.000000 triplets on every line: a gap
    assert not np.isnan(trial.marker("R.Bicep")).any()


@pytest.mark.parametrize("units,blank_line,newline", [("m", False, "\r\n"), ("mm", True, "\n")])
def test_trc_variants_round_trip(tmp_path, units, blank_line, newline):
    trial = make_trial(n_frames=30, bodies=False)
    path = tmp_path / "t.trc"
    path.write_text(trc_text(trial, units=units, blank_line=blank_line, newline=newline), newline="")
    back = read_trial(path)
    assert back.marker_names == trial.marker_names and back.rate == 120.0
    assert np.array_equal(np.isnan(back.markers), np.isnan(trial.markers))
    assert np.nanmax(np.abs(back.markers - trial.markers)) < 1e-9
    assert np.array_equal(back.times, np.arange(30) / 120.0)


def test_nan_gaps(tmp_path):
    trial = make_trial(n_frames=20, bodies=False)
    path = tmp_path / "nan.trc"
    path.write_text(trc_text(trial, gap="NaN"), newline="")
    assert np.array_equal(np.isnan(read_trial(path).markers), np.isnan(trial.markers))


def _cell(line: str, j: int, text: str) -> str:
    cells = line.split("\t")
    cells[j] = text
    return "\t".join(cells)


@pytest.mark.parametrize(
    "change,problem,line",
    [
        (lambda ls: [ls[0].replace("\t4\t", "\t3\t")] + ls[1:], "PathFileType 3 (X/Y/Z) is not read", 1),
        (lambda ls: ls[:2] + [ls[2].replace("\t4\tmm", "\t5\tmm")] + ls[3:], "NumMarkers says 5", 4),
        (lambda ls: ls[:2] + [ls[2].replace("\t16\t4", "\t17\t4", 1)] + ls[3:], "NumFrames says 17", 3),
        (lambda ls: ls[:2] + [ls[2].replace("\tmm\t", "\t\t")] + ls[3:], "units not declared", 3),
        (lambda ls: ls[:4] + [ls[4].replace("Y2", "Q2")] + ls[5:], "expected X2 Y2 Z2", 5),
        (
            lambda ls: ls[:9] + [ls[9].replace("\t0.025000\t", "\t0.05\t")] + ls[10:],
            "Time 0.05 s does not match frame 3",
            10,
        ),
        (
            lambda ls: ls[:8] + [_cell(ls[8], 4, "inf")] + ls[9:],
            "infinite coordinate inf mm in column 5 ('body front' Z)",
            9,
        ),
        (lambda ls: ls[:9] + [_cell(ls[9], 0, "5")] + ls[10:], "frame number 5 after 3", 10),
    ],
)
def test_bad_trc_files_name_the_line(tmp_path, change, problem, line):
    lines = trc_text(make_trial(n_frames=16, bodies=False, gaps=False)).split("\n")
    path = tmp_path / "bad.trc"
    path.write_text("\n".join(change(lines)), newline="")
    with pytest.raises(MocapFormatError) as err:
        read_trial(path)
    assert problem in str(err.value) and err.value.line == line, str(err.value)
