"""C3D reader: real files checked against ezc3d's own arrays, and synthetic files (written with ezc3d) for
each quirk: units, gaps, duplicates, model outputs, events, analog channels, the time origin, damage."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import ezc3d
import numpy as np
import pytest

from agbr_rerun.errors import MocapFormatError
from agbr_rerun.readers.c3d import looks_like_c3d, read_c3d

GAIT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "gait"
RIC = GAIT / "ric_20140515T133244_run.c3d"
WBDS = GAIT / "fukuchi2018_WBDS01_walkT01.c3d"
needs_data = pytest.mark.skipif(not RIC.exists() or not WBDS.exists(), reason="../shared/data/gait not present")


def _write_c3d(
    path,
    points,
    labels,
    *,
    rate=100.0,
    units="mm",
    residuals=None,
    first_frame=1,
    analog=None,
    analog_labels=(),
    analog_units=(),
    analog_rate=None,
    events=(),
    point_groups=None,
) -> Path:
    """A C3D written by ezc3d: points (T, M, 3) in file units; residuals (T, M); analog (N, C)."""
    c = ezc3d.c3d()
    n_frames, n_points = points.shape[:2]
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(labels)
    data = np.ones((4, n_points, n_frames))
    data[:3] = np.transpose(points, (2, 1, 0))
    c["data"]["points"] = data
    if residuals is not None:
        c["data"]["meta_points"] = {
            "residuals": np.asarray(residuals, float).T[None],
            "camera_masks": np.zeros((7, n_points, n_frames), bool),
        }
    if units is not None:
        c.add_parameter("POINT", "UNITS", [units])
    if analog is not None:
        c["parameters"]["ANALOG"]["RATE"]["value"] = [analog_rate]
        c["parameters"]["ANALOG"]["LABELS"]["value"] = list(analog_labels)
        c["parameters"]["ANALOG"]["UNITS"]["value"] = list(analog_units)
        c["data"]["analogs"] = np.asarray(analog, float).T[None]
    c["header"]["points"]["first_frame"] = first_frame - 1  # ezc3d counts from 0, the file from 1
    for label, seconds, context in events:
        c.add_event([seconds // 60, seconds % 60], context=context, label=label)
    for group, names in (point_groups or {}).items():
        c.add_parameter("POINT", group, list(names))
    c.write(str(path))
    return Path(path)


def _grid(n_frames=6, n_points=3):
    """Integer-valued mm (exact in the file's float32)."""
    return np.arange(n_frames * n_points * 3, dtype=float).reshape(n_frames, n_points, 3) + 1.0


def _read(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a synthetic file with units set reads without a warning
        return read_c3d(path, **kw)


# ---------------------------------------------------------------------------------------------- real files


@needs_data
def test_ric_run_matches_ezc3d_arrays_and_warns_about_empty_units():
    ref = ezc3d.c3d(str(RIC))
    with pytest.warns(UserWarning, match="POINT:UNITS is empty; reading the positions as mm"):
        trial = read_c3d(RIC)
    pts = ref["data"]["points"][:3].transpose(2, 1, 0)
    assert ref["parameters"]["POINT"]["UNITS"]["value"] == [] and pts.shape == (5000, 28, 3)
    assert trial.marker_names == ref["parameters"]["POINT"]["LABELS"]["value"]
    assert trial.marker_names[:4] == ["pelvis_1", "pelvis_2", "pelvis_3", "pelvis_4"]
    assert trial.rate == 200.0 == ref["parameters"]["POINT"]["RATE"]["value"][0]
    assert np.array_equal(trial.markers, pts / 1000.0)  # no gaps in this file
    assert np.array_equal(trial.times, np.arange(5000) / 200.0)
    assert trial.analog is None and trial.events == [] and trial.start_time is None
    assert trial.source["format"] == "c3d" and trial.source["header"]["units_read"] == "mm"


@needs_data
def test_walk_matches_ezc3d_points_analog_and_events():
    ref = ezc3d.c3d(str(WBDS))
    trial = _read(WBDS)
    pts = ref["data"]["points"][:3].transpose(2, 1, 0)
    zero = (pts == 0).all(axis=2)
    assert sorted(map(tuple, np.argwhere(zero))) == [(0, 16), (3329, 12)]  # the file's two zero-triplet gaps
    expected = np.where(zero[..., None], np.nan, pts / 1000.0)
    assert trial.marker_names == ref["parameters"]["POINT"]["LABELS"]["value"] and trial.rate == 150.0
    assert np.array_equal(trial.markers, expected, equal_nan=True)
    assert np.isnan(trial.markers).sum() == 6
    # analog: 12 force-plate channels at 300 Hz, values as ezc3d scales them
    a = trial.analog
    assert a.rate == 300.0 == ref["parameters"]["ANALOG"]["RATE"]["value"][0]
    assert a.names == ref["parameters"]["ANALOG"]["LABELS"]["value"] and a.names[:3] == ["F1X", "F1Y", "F1Z"]
    assert a.units == ref["parameters"]["ANALOG"]["UNITS"]["value"] and a.units[3] == "Nmm"
    assert np.array_equal(a.values, ref["data"]["analogs"][0].T) and a.values.shape == (9000, 12)
    assert np.array_equal(a.times, np.arange(9000) / 300.0)
    # events: EVENT:TIMES (minutes, seconds) → seconds, in time order, nearest frame at 150 Hz
    ev = ref["parameters"]["EVENT"]
    secs = ev["TIMES"]["value"][0] * 60 + ev["TIMES"]["value"][1]
    order = sorted(range(len(secs)), key=lambda i: (secs[i], ev["LABELS"]["value"][i]))
    assert len(trial.events) == ev["USED"]["value"][0] == 133
    assert [e.name for e in trial.events] == [ev["LABELS"]["value"][i] for i in order]
    assert [e.time for e in trial.events] == [secs[i] for i in order]
    assert [e.frame for e in trial.events] == [int(np.rint(secs[i] * 150)) for i in order]
    assert {e.name for e in trial.events} == {"LHS", "LOFF", "LON", "LTO", "RHS", "ROFF", "RON", "RTO"}
    assert trial.events[0].context == ""


@needs_data
def test_real_file_heads_are_c3d_and_text_is_not():
    for path in (RIC, WBDS):
        assert looks_like_c3d(path.read_bytes()[:65536])
    assert not looks_like_c3d(b"NO_OF_FRAMES\t10\r\n" + b"x" * 600)
    assert not looks_like_c3d(b"\x89MCAP0\r\n" + b"\x00" * 600)
    assert not looks_like_c3d(b"XP" + b"A" * 1000)  # byte 2 is "P", but text: no NUL in the header
    assert not looks_like_c3d(b"\x02")


# ----------------------------------------------------------------------------------------- synthetic quirks


def test_units_empty_mm_cm_m_and_unknown(tmp_path):
    pts = _grid()
    for units, per_m in (("mm", 1000.0), ("cm", 100.0), ("m", 1.0), ("MM", 1000.0)):
        trial = _read(_write_c3d(tmp_path / f"{units}.c3d", pts, ["a", "b", "c"], units=units))
        assert np.array_equal(trial.markers, pts / per_m), units
    empty = _write_c3d(tmp_path / "empty.c3d", pts, ["a", "b", "c"], units=None)
    with pytest.warns(UserWarning, match="empty.c3d: POINT:UNITS is empty"):
        assert np.array_equal(read_c3d(empty).markers, pts / 1000.0)
    assert np.array_equal(_read(empty, units="cm").markers, pts / 100.0)  # said by the caller: no warning
    with pytest.raises(MocapFormatError, match=r"furlong.c3d: POINT:UNITS 'furlong' is not a length unit"):
        read_c3d(_write_c3d(tmp_path / "furlong.c3d", pts, ["a", "b", "c"], units="furlong"))


def test_zero_triplets_and_negative_residuals_are_gaps(tmp_path):
    pts = _grid()
    pts[2, 1] = 0.0  # exact zero triplet: a gap
    pts[3, 0, 1] = 0.0  # one zero coordinate: a value
    res = np.zeros((6, 3))
    res[4, 2] = -1.0  # invalid point
    res[5, 2] = 2.5  # a residual ≥ 0 is a value
    trial = _read(_write_c3d(tmp_path / "gaps.c3d", pts, ["a", "b", "c"], residuals=res))
    gap = np.isnan(trial.markers).all(axis=2)
    assert np.argwhere(gap).tolist() == [[2, 1], [4, 2]]
    assert np.array_equal(np.isnan(trial.markers).any(axis=2), gap)  # a gap is the whole triplet
    assert trial.markers[3, 0].tolist() == [0.028, 0.0, 0.030]  # frame 3, point 0 of the grid: 28, 0, 30 mm
    assert trial.markers[5, 2].tolist() == [pts[5, 2, 0] / 1000, pts[5, 2, 1] / 1000, pts[5, 2, 2] / 1000]


def test_duplicate_points_dropped_and_repeated_labels_suffixed(tmp_path):
    pts = _grid(n_points=6)
    pts[:, 1] = pts[:, 0]  # LASI's data again under Bob:LASI
    pts[:, 4] = np.nan
    pts[:, 5] = np.nan  # two empty points are not duplicates of each other
    labels = ["LASI", "Bob:LASI", "RASI", "RASI", "e1", "e2"]  # RASI twice, different data
    trial = _read(_write_c3d(tmp_path / "dup.c3d", pts, labels))
    assert trial.marker_names == ["LASI", "RASI", "RASI (2)", "e1", "e2"]
    assert np.array_equal(trial.markers[:, 0], pts[:, 0] / 1000)
    assert np.array_equal(trial.markers[:, 1], pts[:, 2] / 1000)
    assert np.array_equal(trial.markers[:, 2], pts[:, 3] / 1000)
    assert np.isnan(trial.markers[:, 3:]).all()
    header = trial.source["header"]
    assert header["duplicates"] == [["Bob:LASI", "LASI"]] and header["renamed"] == {"RASI (2)": "RASI"}


def test_model_outputs_are_not_markers(tmp_path):
    pts = _grid(n_points=4)
    labels = ["LKNE", "LKneeAngles", "LHipMoment", "RKNE"]
    trial = _read(
        _write_c3d(
            tmp_path / "model.c3d",
            pts,
            labels,
            point_groups={"ANGLES": ["LKneeAngles"], "MOMENTS": ["LHipMoment", "absent"]},
        )
    )
    assert trial.marker_names == ["LKNE", "RKNE"]
    assert np.array_equal(trial.markers, pts[:, [0, 3]] / 1000)
    assert trial.source["header"]["model_outputs"] == {"angles": ["LKneeAngles"], "moments": ["LHipMoment"]}


def test_time_origin_events_and_analog_on_the_capture_clock(tmp_path):
    pts = _grid(n_frames=10, n_points=2)
    analog = np.arange(20 * 2, dtype=float).reshape(20, 2) * 0.5  # 2 samples per frame, exact in float32
    path = _write_c3d(
        tmp_path / "late.c3d",
        pts,
        ["a", "b"],
        rate=100.0,
        first_frame=101,
        analog=analog,
        analog_labels=["Fz", "EMG"],
        analog_units=["N", "V"],
        analog_rate=200.0,
        events=[("Foot Strike", 1.0625, "Left"), ("Foot Off", 1.03125, "Right"), ("Far", 9.5, "")],
    )
    trial = _read(path)
    assert np.array_equal(trial.times, (100 + np.arange(10)) / 100.0) and trial.times[0] == 1.0
    assert trial.source["header"]["first_frame"] == 101
    assert trial.events == [("Foot Off", 1.03125, 3, "Right"), ("Foot Strike", 1.0625, 6, "Left"), ("Far", 9.5, 9, "")]
    a = trial.analog
    assert a.names == ["Fz", "EMG"] and a.units == ["N", "V"] and a.rate == 200.0
    assert np.array_equal(a.values, analog)
    assert np.array_equal(a.times, (200 + np.arange(20)) / 200.0)


def test_empty_labels_get_names(tmp_path):
    trial = _read(_write_c3d(tmp_path / "nolabel.c3d", _grid(n_points=2), ["", "b"]))
    assert trial.marker_names == ["point1", "b"]


def test_absurd_or_infinite_coordinates_are_errors_naming_point_and_frame(tmp_path):
    pts = _grid()
    pts[4, 2, 1] = 3e8  # 300 km in mm
    with pytest.raises(MocapFormatError, match=r"far.c3d \(frame 4\): point 'c' is at .* not a position"):
        read_c3d(_write_c3d(tmp_path / "far.c3d", pts, ["a", "b", "c"]))
    pts[4, 2, 1] = np.inf
    with pytest.raises(MocapFormatError, match=r"inf.c3d \(frame 4\): point 'c'"):
        read_c3d(_write_c3d(tmp_path / "inf.c3d", pts, ["a", "b", "c"]))


# --------------------------------------------------------------------------------------------------- damage


@pytest.fixture
def good(tmp_path):
    analog = np.arange(12 * 2, dtype=float).reshape(12, 2)
    return _write_c3d(
        tmp_path / "good.c3d",
        _grid(),
        ["a", "b", "c"],
        analog=analog,
        analog_labels=["x", "y"],
        analog_units=["V", "V"],
        analog_rate=200.0,
    )


def test_truncated_files_are_typed_errors(tmp_path, good):
    raw = good.read_bytes()
    data_start = (int.from_bytes(raw[16:18], "little") - 1) * 512  # header word 9: first block of the data
    end = data_start + 6 * (3 * 4 + 2 * 2) * 4  # 6 frames × (3 points × 4 words + 2 × 2 analog) × float32
    assert len(raw) >= end  # (ezc3d pads the file to whole 512-byte blocks)
    cases = {
        100: "shorter than the 512-byte header",
        600: "cut inside the parameter section",
        data_start + 10: "0 whole frames are present",
        end - 4: "5 whole frames are present",
    }
    for size, problem in cases.items():
        cut = tmp_path / f"cut{size}.c3d"
        cut.write_bytes(raw[:size])
        with pytest.raises(MocapFormatError, match=rf"cut{size}.c3d: truncated C3D: .*{problem}"):
            read_c3d(cut)
    cut = tmp_path / f"cut{end - 4}.c3d"
    with pytest.warns(UserWarning, match="5 whole frames are present: reading those"):
        trial = read_c3d(cut, allow_truncated=True)
    assert np.array_equal(trial.markers, _grid()[:5] / 1000) and trial.analog.values.shape == (10, 2)


def test_malformed_parameter_section_is_refused_before_ezc3d(tmp_path, good):
    raw = bytearray(good.read_bytes())
    at = raw.index(b"UNITS", 512)  # a parameter record: its group id is the byte before the name
    raw[at - 1] = 0x89  # now a "group" whose description length runs past the record (ezc3d segfaults here)
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(bytes(raw))
    with pytest.raises(MocapFormatError, match=r"bad.c3d: malformed C3D: parameter record at byte \d+"):
        read_c3d(bad)
    raw = bytearray(good.read_bytes())
    raw[512 + 3] = 99  # processor type
    bad.write_bytes(bytes(raw))
    with pytest.raises(MocapFormatError, match="processor type 99"):
        read_c3d(bad)
    raw = bytearray(good.read_bytes())
    raw[1] = 0x51
    bad.write_bytes(bytes(raw))
    with pytest.raises(MocapFormatError, match="not a C3D file: byte 2 is 0x51"):
        read_c3d(bad)
    with pytest.raises(MocapFormatError, match="missing.c3d: cannot read file"):
        read_c3d(tmp_path / "missing.c3d")


@needs_data
def test_a_numeric_parameter_turned_text_is_refused_before_ezc3d(tmp_path):
    # POINT:RATE's type byte (4, float) set to -1 (text) with its 0 dimensions kept: ezc3d dies with SIGSEGV on
    # it, so the read runs in a child process and the test sees the exit status instead of the suite dying
    raw = bytearray(RIC.read_bytes())
    at = raw.index(b"RATE", 512)  # the first RATE record is POINT's: name, 2-byte offset, then the type byte
    assert raw[at + 6] == 4 and raw[at + 7] == 0
    raw[at + 6] = 0xFF
    bad = tmp_path / "rate_text.c3d"
    bad.write_bytes(bytes(raw))
    code = (
        "import sys\nfrom agbr_rerun.errors import MocapFormatError\nfrom agbr_rerun.readers import read_c3d\n"
        "try:\n    read_c3d(sys.argv[1])\nexcept MocapFormatError as e:\n    print(e)\n"
    )
    run = subprocess.run([sys.executable, "-c", code, str(bad)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "rate_text.c3d: malformed C3D: parameter record at byte" in run.stdout
    assert "POINT:RATE is text (type -1) with no dimensions" in run.stdout


def test_event_times_that_are_not_pairs_are_refused(tmp_path):
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = ["a"]
    c["data"]["points"] = np.ones((4, 1, 3))
    c.add_parameter("EVENT", "TIMES", [[1.0, 2.0, 3.0]])
    odd = tmp_path / "odd_events.c3d"
    c.write(str(odd))
    with pytest.raises(
        MocapFormatError, match=r"odd_events.c3d: EVENT:TIMES holds 3 numbers, not \(minutes, seconds\)"
    ):
        read_c3d(odd, units="mm")


def test_a_frame_count_that_is_not_a_number_is_refused(tmp_path):
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = ["a"]
    c["data"]["points"] = np.ones((4, 1, 3))
    c.add_parameter("POINT", "LONG_FRAMES", [float("nan")])
    nan = tmp_path / "nan_frames.c3d"
    c.write(str(nan))
    raw = bytearray(nan.read_bytes())
    at = raw.index(b"FRAMES", 512)  # POINT:FRAMES, int16, no dimensions: 65535 defers to POINT:LONG_FRAMES
    assert raw[at - 2] in (6, 256 - 6) and raw[at + 8 : at + 10] == bytes([2, 0])  # name length (< 0: locked)
    raw[at + 10 : at + 12] = b"\xff\xff"
    nan.write_bytes(bytes(raw))
    with pytest.raises(MocapFormatError, match="nan_frames.c3d: malformed C3D: frame count nan"):
        read_c3d(nan, units="mm")
