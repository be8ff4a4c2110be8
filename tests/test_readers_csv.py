"""Generic marker tables (CSV and tab-separated, e.g. the public running data) and Multipod csv.gz:
round trips, the units rule, name-encoded gait parameters, byte-determinism."""

from __future__ import annotations

import gzip
import math

import numpy as np
import pytest
from _mocap_fixtures import make_trial, real_file

from agbr_rerun import read_trial
from agbr_rerun.errors import MocapFormatError
from agbr_rerun.readers import read_csv, sniff_format, write_csv, write_multipod_csv_gz
from agbr_rerun.readers.multipod import conditions_from_name


def test_generic_csv_round_trip_is_bit_exact(tmp_path):
    trial = make_trial(gaps=True)
    trial.markers[7, 2] += 1e-13  # off the µm grid: full float precision must survive
    path = write_csv(trial, tmp_path / "a.csv")
    back = read_trial(path)
    assert np.array_equal(back.markers, trial.markers, equal_nan=True)
    assert back.marker_names == trial.marker_names and back.rate == trial.rate
    assert back.conditions == trial.conditions
    assert np.array_equal(back.times, trial.times)
    assert write_csv(back, tmp_path / "b.csv").read_bytes() == path.read_bytes()


def test_generic_csv_space_axis_names_units_and_rate(tmp_path):
    path = tmp_path / "lab.csv"
    path.write_text(
        "Frame,hip X,hip Y,hip Z,toe X,toe Y,toe Z\n1,1,2,3,4,5,6\n2,10,20,30,,,\n3,1.5,2.5,3.5,null,null,null\n"
    )
    with pytest.raises(MocapFormatError, match="units not declared"):
        read_csv(path, rate=50)
    with pytest.raises(MocapFormatError, match="no time column and no rate"):
        read_csv(path, units="mm")
    trial = read_trial(path, rate=50, units="mm")
    assert trial.marker_names == ["hip", "toe"] and trial.rate == 50.0
    assert np.array_equal(trial.times, [0, 0.02, 0.04])
    assert np.array_equal(
        trial.markers,
        np.array([[[1, 2, 3], [4, 5, 6]], [[10, 20, 30], [np.nan] * 3], [[1.5, 2.5, 3.5], [np.nan] * 3]]) / 1000,
        equal_nan=True,
    )
    cm = read_csv(path, rate=50, units="cm")
    assert cm.markers[0, 0, 0] == pytest.approx(0.01)


def test_generic_csv_time_column_gives_rate(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("# units: m\ntime,a_x,a_y,a_z\n10.0,1,2,3\n10.004,1,2,3\n10.008,1,2,3\n")
    trial = read_trial(path)
    # times are the file's clock (not shifted to 0); the rate is the time column's mean rate
    assert trial.rate == pytest.approx(250.0) and np.allclose(trial.times, [10.0, 10.004, 10.008], rtol=0, atol=1e-12)


def test_generic_csv_bad_columns(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("# units: m\ntime,a_x,a_y\n0,1,2\n")
    with pytest.raises(MocapFormatError, match="missing \\['a_z'\\]") as err:
        read_trial(path)
    assert err.value.line == 2


@pytest.mark.parametrize(
    "name,want",
    [
        ("Multipod_Phase_Difference_110_PI_Trial_3.csv.gz", {"phase_offset": 1.1 * math.pi, "trial": 3}),
        (
            "6_Segments/Freq_0p5_Hz/Phase_Difference_025_PI/run.csv.gz",
            {"n_segments": 6, "frequency": 0.5, "phase_offset": 0.25 * math.pi},
        ),
    ],
)
def test_conditions_from_folder_and_file_names(name, want):
    assert conditions_from_name(name) == want


def test_multipod_round_trip_and_deterministic_gzip(tmp_path):
    trial = make_trial(bodies=False)
    trial.conditions = {"robot": "multipod", "phase_offset": 1.234 * math.pi, "seed": 7}
    folder = tmp_path / "Multipod_8_Segments_Phase_Difference_120_PI"
    a = write_multipod_csv_gz(trial, folder / "Trial_2.csv.gz")
    b = write_multipod_csv_gz(trial, tmp_path / "elsewhere" / "Trial_2.csv.gz")
    raw = a.read_bytes()
    assert raw[3] & 0x08 == 0 and raw[4:8] == b"\0\0\0\0"  # no FNAME, mtime 0
    assert b.read_bytes() == raw  # byte-identical regardless of where and when it is written
    text = gzip.decompress(raw).decode().split("\n")
    assert text[0] == "MULTIPOD_CSV,1" and text[10].startswith("body front_x,") and len(text[11].split(",")) == 12
    back = read_trial(a)
    assert np.nanmax(np.abs(back.markers - trial.markers)) < 5e-10
    assert np.array_equal(np.isnan(back.markers), np.isnan(trial.markers))
    # the file's own record wins over the rounded name; names fill in what it lacks
    assert back.conditions == {
        "robot": "multipod",
        "phase_offset": 1.234 * math.pi,
        "seed": 7,
        "n_segments": 8,
        "trial": 2,
    }
    again = write_multipod_csv_gz(back, tmp_path / "again" / "Trial_2.csv.gz")
    back2 = read_trial(again)
    assert np.array_equal(back2.markers, back.markers, equal_nan=True)
    assert write_multipod_csv_gz(back2, tmp_path / "again2" / "Trial_2.csv.gz").read_bytes() == again.read_bytes()


def test_multipod_name_only_conditions(tmp_path):
    trial = make_trial(bodies=False)
    trial.conditions = {}
    path = write_multipod_csv_gz(trial, tmp_path / "Phase_Difference_110_PI" / "t.csv.gz")
    assert read_trial(path).conditions == {"robot": "multipod", "phase_offset": 1.1 * math.pi}


def test_csv_with_byte_order_mark_and_gzip(tmp_path):
    text = "\ufeff# units: mm\ntime,a_x,a_y,a_z\n0,1,2,3\n0.5,4,5,6\n"
    (tmp_path / "bom.csv").write_bytes(text.encode("utf-8"))
    (tmp_path / "bom.csv.gz").write_bytes(gzip.compress(text.encode("utf-8")))
    for name in ("bom.csv", "bom.csv.gz"):
        trial = read_trial(tmp_path / name)
        assert trial.rate == 2.0 and np.array_equal(trial.markers[1, 0], [0.004, 0.005, 0.006])


def test_generic_csv_time_going_backwards_names_the_line(tmp_path):
    path = tmp_path / "back.csv"
    path.write_text("# units: m\ntime,a_x,a_y,a_z\n0,1,2,3\n0.1,1,2,3\n0.05,1,2,3\n")
    with pytest.raises(MocapFormatError, match="increase strictly") as err:
        read_trial(path)
    assert err.value.line == 5


# ---- tab-separated "Time + <marker>X/Y/Z" tables (the public running data) ----


def test_real_running_table_needs_its_units_stated():
    path = real_file("gait/fukuchi_RBDS0041_runT25.txt")
    assert sniff_format(path) == "csv"
    with pytest.raises(MocapFormatError, match=r"units not declared.*largest \|coordinate\| is .*\(mm is likely\)"):
        read_trial(path)
    trial = read_trial(path, units="mm")
    assert trial.n_frames == 4500 and len(trial.marker_names) == 48
    assert trial.marker_names[:2] == ["R.ASIS", "L.ASIS"] and trial.marker_names[-1] == "R.ASY"
    # line 2: 0.0<TAB>2109.102<TAB>1032.284<TAB>1612.375; line 4501: 30.0<TAB>2239.959<TAB>1094.028<TAB>1494.917
    assert np.array_equal(trial.marker("R.ASIS")[0], np.array([2109.102, 1032.284, 1612.375]) / 1000)
    assert np.array_equal(trial.marker("R.ASIS")[-1], np.array([2239.959, 1094.028, 1494.917]) / 1000)
    # Time is rounded to 3 decimals (steps of 6 and 7 ms): the rate is the mean, 4499 steps over 30 s,
    # not 1 / median step (142.9 Hz)
    assert trial.rate == pytest.approx(4499 / 30.0, rel=1e-12)
    assert trial.times[1] == 0.007 and trial.times[-1] == 30.0
    empty = [
        "R.Knee",
        "R.Knee.Medial",
        "R.HF",
        "R.TT",
        "R.Ankle",
        "R.Ankle.Medial",
        "R.MT2",
        "L.GTR",
        "L.Knee",
        "L.Knee.Medial",
        "L.HF",
        "L.TT",
        "L.Ankle",
        "L.Ankle.Medial",
        "L.MT2",
    ]
    assert trial.source["empty_markers"] == empty  # static-only markers, kept as all-NaN
    assert all(np.isnan(trial.marker(m)).all() for m in empty)
    with pytest.raises(MocapFormatError, match="rate 100 Hz, but the time column advances at 149.967 Hz"):
        read_trial(path, units="mm", rate=100)
    assert read_trial(path, units="mm", rate=150).rate == 150.0  # within 1 % of the Time column's


def test_real_running_table_gaps_are_empty_cells():
    trial = read_trial(real_file("gait/fukuchi_RBDS0041_runT45.txt"), units="mm")
    asis = trial.marker("R.ASIS")
    # line 8: 0.04<TAB>2274.9<TAB>1026.679<TAB>1587.937; line 9: 0.047 and three empty cells
    assert np.array_equal(asis[6], np.array([2274.9, 1026.679, 1587.937]) / 1000) and np.isnan(asis[7]).all()
    assert np.isnan(asis[:, 0]).sum() == 228  # R.ASIS is missing on 228 of 4500 lines (5 %)


def test_real_force_table_is_not_read_as_markers():
    with pytest.raises(MocapFormatError, match="column 'Fx' is neither time nor <marker>_x/_y/_z") as err:
        read_trial(real_file("gait/fukuchi_RBDS0041_runT25_forces.txt"), units="mm")
    assert err.value.line == 1


def test_tab_table_bare_axis_names_zero_gaps_and_units(tmp_path):
    path = tmp_path / "run.txt"
    path.write_text(
        "Time\tR.ASISX\tR.ASISY\tR.ASISZ\tToeX\tToeY\tToeZ\n"
        "0.0\t1.5\t2.5\t3.5\t0.0\t0.0\t0.0\n"
        "0.007\t1.0\t0.0\t3.0\t4\t5\t6\n"
        "0.013\t\t\t\t7\t8\t9\n"
    )
    trial = read_trial(path, units="mm")
    assert trial.marker_names == ["R.ASIS", "Toe"] and trial.rate == pytest.approx(2 / 0.013)
    want = np.array([[[1.5, 2.5, 3.5], [np.nan] * 3], [[1, 0, 3], [4, 5, 6]], [[np.nan] * 3, [7, 8, 9]]]) / 1000
    assert np.array_equal(trial.markers, want, equal_nan=True)  # (0,0,0) is a gap, one 0 is a value
    assert read_csv(path, units="mm", zero_is_gap=False).markers[0, 1].tolist() == [0, 0, 0]
    assert read_trial(path, units="cm").markers[1, 1, 0] == pytest.approx(0.04)


def test_written_csv_keeps_exact_zero_triplets(tmp_path):
    trial = make_trial(n_frames=16, bodies=False)
    trial.markers[2, 0] = 0.0
    back = read_trial(write_csv(trial, tmp_path / "z.csv"))
    assert back.markers[2, 0].tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    "cell,problem",
    [
        ("1e999", "infinite coordinate inf mm in column 3 ('hip' y)"),
        ("-1e300", "implausible coordinate -1e+300 mm in column 3 ('hip' y)"),
    ],
)
def test_table_absurd_cells_are_errors(tmp_path, cell, problem):
    path = tmp_path / "x.csv"
    path.write_text(f"# units: mm\ntime,hip_x,hip_y,hip_z\n0,1,2,3\n0.1,1,{cell},3\n")
    with pytest.raises(MocapFormatError) as err:
        read_trial(path)
    assert problem in err.value.problem and err.value.line == 4


def test_stated_units_must_not_contradict_the_file(tmp_path):
    path = tmp_path / "u.csv"
    path.write_text("# units: mm\ntime,a_x,a_y,a_z\n0,1,2,3\n0.5,4,5,6\n")
    with pytest.raises(MocapFormatError, match="states units 'mm' but units='m'"):
        read_trial(path, units="m")
    assert read_trial(path, units="mm").markers[0, 0, 0] == 0.001


@pytest.mark.parametrize(
    "old,new,line,problem",
    [
        ("# units: m", "# units: furlong", 2, "furlong"),
        ("# rate: 120.0", "# rate: abc", 3, "rate is not a number: 'abc'"),
        ("# rate: 120.0", "# rate: inf", 3, "rate must be positive, got inf"),
        ('# conditions: {"robot"', '# conditions: {robot"', 4, "conditions comment is not JSON"),
        ('# conditions: {"robot": "bigant", "steer": 0.25}', "# conditions: [1, 2]", 4, "must be a JSON object"),
    ],
)
def test_a_bad_comment_field_is_reported_at_its_own_line(tmp_path, old, new, line, problem):
    # lines 1-4 of a written table: the writer's tag, units, rate, conditions (as the file above shows them)
    text = write_csv(make_trial(n_frames=10, n_markers=2, bodies=False), tmp_path / "g.csv").read_text()
    assert old in text.splitlines()[line - 1]
    bad = tmp_path / "bad.csv"
    bad.write_text(text.replace(old, new, 1))
    with pytest.raises(MocapFormatError) as err:
        read_trial(bad)
    assert err.value.line == line and problem in err.value.problem, err.value
