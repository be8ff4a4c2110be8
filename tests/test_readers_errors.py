"""Bad inputs: each gives `MocapFormatError` naming the file, the line and the problem; fuzzing never
gets anything else out of the readers."""

from __future__ import annotations

import gzip
import warnings
from pathlib import Path

import numpy as np
import pytest
from _mocap_fixtures import SHARED_DATA, make_trial, motive_text, trc_text, vicon_text
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agbr_rerun import read_trial
from agbr_rerun.errors import MocapFormatError
from agbr_rerun.mcap_io import write_mcap
from agbr_rerun.readers import sniff_format, write_csv, write_multipod_csv_gz, write_qualisys_3d, write_qualisys_6d

HEADER_LINES = 12  # FILE_VERSION .. TRAJECTORY_TYPES; the column row is line 13


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    d = tmp_path_factory.mktemp("good")
    trial = make_trial(n_frames=8, n_markers=3)
    return {
        "tsv": write_qualisys_3d(trial, d / "g.tsv").read_bytes(),
        "6d": write_qualisys_6d(trial, d / "g_6D.tsv").read_bytes(),
        "csv": write_csv(trial, d / "g.csv").read_bytes(),
        "gz": write_multipod_csv_gz(trial, d / "g.csv.gz").read_bytes(),
        "mcap": write_mcap(trial, d / "g.mcap").read_bytes(),
        "motive": motive_text(make_trial(n_frames=16, n_markers=2)).encode(),
        "vicon": vicon_text(make_trial(n_frames=16, n_markers=3, bodies=False), blocks_before=True).encode(),
        "trc": trc_text(make_trial(n_frames=16, n_markers=3, bodies=False)).encode(),
    }


def _lines(raw: bytes) -> list[bytes]:
    return raw.split(b"\r\n")


def _err(tmp_path, data: bytes, name="bad.tsv", **options) -> MocapFormatError:
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(MocapFormatError) as info:
        read_trial(path, **options)
    assert name in str(info.value)
    return info.value


def test_empty_file(tmp_path):
    e = _err(tmp_path, b"")
    assert e.line == 1 and "empty" in e.problem
    assert "empty" in _err(tmp_path, b"\r\n\r\n  ").problem
    assert "empty" in _err(tmp_path, b" \n" * 5000).problem  # past the first look at the start


def test_binary_garbage(tmp_path):
    rng = np.random.default_rng(3)
    e = _err(tmp_path, rng.integers(0, 256, 4096, dtype=np.uint8).tobytes() + b"\x00")
    assert e.line == 1 and ("binary" in e.problem or "unknown format" in e.problem)
    assert "unknown format" in _err(tmp_path, b"hello world\nthis is text\n", name="notes.tsv").problem


def test_truncated_last_row(tmp_path, good):
    raw = good["tsv"].rstrip(b"\r\n")
    cut = raw[: raw.rindex(b"\t") - 2]  # the last row ends mid-cell
    e = _err(tmp_path, cut)
    n_lines = cut.count(b"\n") + 1
    assert e.line == n_lines and "truncated" in e.problem and "expected 11" in e.problem
    with pytest.warns(UserWarning) as seen:
        trial = read_trial(tmp_path / "bad.tsv", allow_truncated=True)
    assert trial.n_frames == 7  # the partial row is dropped, and both facts are said
    said = [str(w.message) for w in seen]
    assert any(f"line {n_lines}: the last row has" in m and "dropped" in m for m in said), said
    assert any("NO_OF_FRAMES says 8 but the file has 7 data rows" in m for m in said), said


def test_rows_cut_at_a_line_boundary_disagree_with_no_of_frames(tmp_path, good):
    lines = _lines(good["tsv"])
    e = _err(tmp_path, b"\r\n".join(lines[:-3]) + b"\r\n")
    assert "NO_OF_FRAMES says 8" in e.problem and "6 data rows" in e.problem and e.line == 2
    with pytest.warns(UserWarning, match="bad.tsv: NO_OF_FRAMES says 8 but the file has 6 data rows"):
        assert read_trial(tmp_path / "bad.tsv", allow_truncated=True).n_frames == 6


@pytest.mark.parametrize(
    "change,problem",
    [
        (lambda row: row.rsplit(b"\t", 1)[0], "10 cells, expected 11"),
        (lambda row: row + b"\t1.000", "12 cells, expected 11"),
        (lambda row: row + b"\t1.000\t2.000", "13 cells, expected 11"),
        (lambda row: b"", "an empty line"),
    ],
)
def test_row_with_wrong_cell_count(tmp_path, good, change, problem):
    lines = _lines(good["tsv"])
    lines[HEADER_LINES + 4] = change(lines[HEADER_LINES + 4])  # data row of frame 4
    e = _err(tmp_path, b"\r\n".join(lines))
    assert e.line == HEADER_LINES + 5 and problem in e.problem


def test_non_numeric_cell(tmp_path, good):
    lines = _lines(good["tsv"])
    cells = lines[HEADER_LINES + 6].split(b"\t")
    cells[5] = b"12.3abc"
    lines[HEADER_LINES + 6] = b"\t".join(cells)
    e = _err(tmp_path, b"\r\n".join(lines))
    assert e.line == HEADER_LINES + 7 and "'12.3abc'" in e.problem and "column 6" in e.problem


def test_missing_marker_names(tmp_path, good):
    lines = [ln for ln in _lines(good["tsv"]) if not ln.startswith(b"MARKER_NAMES")]
    e = _err(tmp_path, b"\r\n".join(lines))
    assert "missing MARKER_NAMES" in e.problem and e.line == HEADER_LINES


def test_duplicate_marker_names(tmp_path, good):
    lines = _lines(good["tsv"])
    i = next(k for k, ln in enumerate(lines) if ln.startswith(b"MARKER_NAMES"))
    lines[i] = b"MARKER_NAMES\tA\tB\tA"
    e = _err(tmp_path, b"\r\n".join(lines))
    assert "duplicate" in e.problem and "'A'" in e.problem and e.line == i + 1


def test_no_of_markers_disagrees_with_marker_names(tmp_path, good):
    raw = good["tsv"].replace(b"NO_OF_MARKERS\t3", b"NO_OF_MARKERS\t4")
    e = _err(tmp_path, raw)
    assert "NO_OF_MARKERS says 4 but MARKER_NAMES lists 3" in e.problem and e.line == 4


def test_6d_bad_rot_cell(tmp_path, good):
    lines = _lines(good["6d"])
    start = next(k for k, ln in enumerate(lines) if ln.startswith(b"Frame")) + 1
    cells = lines[start + 2].split(b"\t")
    cells[12] = b"x"
    lines[start + 2] = b"\t".join(cells)
    e = _err(tmp_path, b"\r\n".join(lines), name="bad_6D.tsv")
    assert e.line == start + 3 and "'x'" in e.problem


def test_gzip_cut_short(tmp_path, good):
    e = _err(tmp_path, good["gz"][: len(good["gz"]) // 2], name="bad.csv.gz")
    assert "gzip" in e.problem


def test_multipod_bad_header(tmp_path, good):
    text = gzip.decompress(good["gz"]).replace(b"n_markers,3", b"n_markers,5")
    e = _err(tmp_path, gzip.compress(text), name="bad.csv.gz")
    assert e.line == 5 and "n_markers says 5" in e.problem


@pytest.mark.parametrize(
    "old,new,line,problem",
    [
        (b"coordinates,x,y,z", b"coordinates,z,y,x", 10, "coordinates must be x,y,z (the column order), got z,y,x"),
        (b"_x,", b"_X,", 11, "column 1 of the column row is"),
        (b"_z\n", b"_z,extra\n", 11, "column 10 of the column row is 'extra', expected no more columns"),
    ],
)
def test_multipod_axes_and_column_row_must_match_the_markers(tmp_path, good, old, new, line, problem):
    # the layout puts x,y,z per marker in marker_names order; a file that says otherwise is not read as if
    text = gzip.decompress(good["gz"])
    assert old in text
    e = _err(tmp_path, gzip.compress(text.replace(old, new, 1)), name="bad.csv.gz")
    assert e.line == line and problem in e.problem, e


def _mutate(data: bytes, ops) -> bytes:
    buf = bytearray(data)
    for kind, pos, value in ops:
        if not buf:
            break
        pos %= len(buf)
        if kind == 0:
            buf[pos] = value
        elif kind == 1:
            buf.insert(pos, value)
        elif kind == 2:
            del buf[pos]
        else:
            del buf[pos:]
    return bytes(buf)


_OPS = st.lists(
    st.tuples(
        st.integers(0, 3), st.integers(0, 10**6), st.sampled_from([0, 9, 10, 13, 32, 44, 45, 46, 48, 49, 65, 110, 255])
    ),
    min_size=1,
    max_size=6,
)
_FUZZ = settings(
    max_examples=60, deadline=3000, suppress_health_check=[HealthCheck.function_scoped_fixture], derandomize=True
)


def _only_typed_errors(tmp_path, data: bytes, name: str, **options) -> None:
    path = tmp_path / name
    path.write_bytes(data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # skipped blocks, unknown types: warned about, not errors
            trial = read_trial(path, **options)
    except MocapFormatError as exc:
        assert str(path) in str(exc)
    else:
        assert trial.markers.shape[0] == trial.times.shape[0]


@pytest.mark.parametrize(
    "kind,name",
    [
        ("tsv", "f.tsv"),
        ("6d", "f_6D.tsv"),
        ("csv", "f.csv"),
        ("gz", "f.csv.gz"),
        ("mcap", "f.mcap"),
        ("motive", "f.csv"),
        ("vicon", "v.csv"),
        ("trc", "f.trc"),
    ],
)
@_FUZZ
@given(ops=_OPS)
def test_fuzz_mutated_files_raise_only_typed_errors(tmp_path, good, kind, name, ops):
    data = good[kind]
    if kind == "gz":  # mutate the text inside too, not only the compressed bytes
        data = gzip.compress(_mutate(gzip.decompress(data), ops), mtime=0) if ops[0][0] % 2 else _mutate(data, ops)
    else:
        data = _mutate(data, ops)
    _only_typed_errors(tmp_path, data, name)


@_FUZZ
@given(data=st.binary(max_size=2000))
def test_fuzz_random_bytes_raise_only_typed_errors(tmp_path, data):
    _only_typed_errors(tmp_path, data, "r.tsv")


def test_cell_polars_cannot_parse_is_reported_at_its_own_line(tmp_path):
    lines = write_qualisys_3d(make_trial(n_frames=200, bodies=False), tmp_path / "a.tsv").read_bytes().split(b"\r\n")
    cells = lines[112].split(b"\t")
    cells[4] = b"\xff\xfe"  # not UTF-8: the fast parse fails without saying where
    lines[112] = b"\t".join(cells)
    e = _err(tmp_path, b"\r\n".join(lines))
    assert e.line == 113 and "column 5" in e.problem


@pytest.mark.parametrize(
    "text,name,hint",
    [
        (
            b"Format Version,1.1,Take Name,x\r\n\r\nFrame,Time\r\n",
            "old.csv",
            "it looks like an OptiTrack Motive CSV, format version 1.1 (read: 1.2 and later)",
        ),
        (b"PathFileType,4,(X/Y/Z)\n", "t.trc", "it looks like an OpenSim TRC file, but not tab-separated"),
        (b'{"frames": []}', "f.json", "it looks like JSON"),
        (b"hello world\nthis is text\n", "notes.tsv", "unknown format. Formats read:"),
    ],
)
def test_unknown_file_names_the_formats_and_what_it_looks_like(tmp_path, text, name, hint):
    e = _err(tmp_path, text, name=name)
    assert hint in e.problem and e.line == 1
    for title in (
        "Qualisys TSV",
        "OptiTrack Motive CSV",
        "Vicon Nexus CSV",
        "OpenSim TRC",
        "Multipod csv.gz",
        "marker table",
    ):
        assert title in e.problem


def test_vicon_without_trajectories_says_what_it_is(tmp_path):
    e = _err(
        tmp_path, b"Devices,,,\r\n1000,,,\r\n,,Force Plate 1 - Force,,\r\nFrame,Sub Frame,Fx,Fy,Fz\r\n", name="v.csv"
    )
    assert "a Vicon Nexus CSV without a Trajectories block (blocks: Devices)" in e.problem


def test_options_a_reader_does_not_take_are_left_out_and_typos_are_refused(tmp_path, good):
    path = tmp_path / "g.tsv"
    path.write_bytes(good["tsv"])
    assert read_trial(path, units="mm", rate=50).rate == 120.0  # the TSV states its rate and units
    with pytest.raises(TypeError, match="unexpected keyword argument 'unit'"):
        read_trial(path, unit="mm")
    assert sniff_format(path) == "qualisys"


def _real_head(name: str, rows: int) -> tuple[bytes, dict]:
    """The header and first `rows` data lines of a real export, its frame count edited to match."""
    path = SHARED_DATA / name
    if not path.is_file():
        pytest.skip(f"real export {name} not found under {SHARED_DATA}")
    raw = path.read_bytes()
    options = {"units": "mm"} if name.endswith(".txt") else {}
    n_head = {
        "real/reiv_m1.tsv": 12,
        "real/stand_6D.tsv": 11,
        "real/stand_3D.tsv": 10,
        "real/motive123.csv": 7,
        "real/vicon_markers.csv": 5,
        "gait/opensim_subject02_running.trc": 6,
        "gait/fukuchi_RBDS0041_runT45.txt": 1,
    }[name]
    lines = raw.split(b"\n")
    text = b"\n".join(lines[: n_head + rows]) + b"\n"
    for old, new in (
        (b"NO_OF_FRAMES\t2000", b"NO_OF_FRAMES\t%d" % rows),
        (b"NO_OF_FRAMES\t513", b"NO_OF_FRAMES\t%d" % rows),
        (b"Total Exported Frames,712", b"Total Exported Frames,%d" % rows),
        (b"60\t60\t600\t41", b"60\t60\t%d\t41" % rows),
    ):
        text = text.replace(old, new)
    return text, options


_REAL = [
    "real/reiv_m1.tsv",
    "real/stand_6D.tsv",
    "real/stand_3D.tsv",
    "real/motive123.csv",
    "real/vicon_markers.csv",
    "gait/opensim_subject02_running.trc",
    "gait/fukuchi_RBDS0041_runT45.txt",
]


@pytest.mark.parametrize("name", _REAL)
def test_real_heads_read_cleanly(tmp_path, name):
    data, options = _real_head(name, 30)
    path = tmp_path / Path(name).name
    path.write_bytes(data)
    assert read_trial(path, merge_6d=False, **options).n_frames == 30


@pytest.mark.parametrize("name", _REAL)
@_FUZZ
@given(ops=_OPS)
def test_fuzz_mutated_real_files_raise_only_typed_errors(tmp_path, name, ops):
    data, options = _real_head(name, 30)
    _only_typed_errors(tmp_path, _mutate(data, ops), Path(name).name, merge_6d=False, **options)


@pytest.mark.parametrize("cell", [b"1e999", b"1e300", b"-inf"])
@pytest.mark.parametrize("name", _REAL)
def test_absurd_cell_in_a_real_file_names_its_line(tmp_path, name, cell):
    data, options = _real_head(name, 30)
    lines = data.split(b"\n")
    row = len(lines) - 10  # a data line near the end
    sep = b"," if name.endswith(".csv") else b"\t"
    cells = lines[row].split(sep)
    cells[-5 if name != "real/stand_6D.tsv" else 1] = cell  # a coordinate (the 6D body's Y)
    lines[row] = sep.join(cells)
    e = _err(tmp_path, b"\n".join(lines), name=Path(name).name, merge_6d=False, **options)
    assert e.line == row + 1 and ("infinite" in e.problem or "implausible" in e.problem)


def _edited_row(name: str, edit) -> tuple[bytes, int, dict]:
    """A real export's head with `edit(cells, sep)` applied to the cells of a data line near its end →
    (the text, that line's number, the read options)."""
    data, options = _real_head(name, 30)
    lines = data.split(b"\n")
    row = len(lines) - 10
    sep = b"," if name.endswith(".csv") else b"\t"
    lines[row] = sep.join(edit(lines[row].rstrip(b"\r").split(sep), sep)) + (
        b"\r" if lines[row].endswith(b"\r") else b""
    )
    return b"\n".join(lines), row + 1, options


@pytest.mark.parametrize("name", [n for n in _REAL if not n.endswith((".txt", "vicon_markers.csv"))])
def test_a_real_export_cut_mid_row_reads_with_allow_truncated_and_says_so(tmp_path, name):
    # the formats that announce their frame count (Vicon and the Fukuchi table do not): 30 rows announced,
    # the text cut inside row 21, so 20 whole rows remain
    data, options = _real_head(name, 30)
    lines = data.split(b"\n")
    first_row = len(lines) - 1 - 30
    kept = b"\n".join(lines[: first_row + 20]) + b"\n" + lines[first_row + 20][:9]
    path = tmp_path / Path(name).name
    path.write_bytes(kept)
    with pytest.warns(UserWarning) as seen:
        assert read_trial(path, allow_truncated=True, merge_6d=False, **options).n_frames == 20
    said = [str(w.message) for w in seen]
    assert any("says 30 but the file has 20 data rows" in m for m in said), said
    assert any(f"line {first_row + 21}: the last row has" in m and "dropped" in m for m in said), said


@pytest.mark.parametrize("name", _REAL)
def test_a_cell_missing_from_a_real_row_names_its_line(tmp_path, name):
    # with trailing separators (the TRC, the 6D file) the short row also ends in one, like a row whose last
    # cell is a gap: it is still one cell short, not shifted into the next marker's columns
    data, line, options = _edited_row(name, lambda cells, sep: cells[:3] + cells[4:])
    e = _err(tmp_path, data, name=Path(name).name, merge_6d=False, **options)
    assert e.line == line and "cells, expected" in e.problem


@pytest.mark.parametrize("name", _REAL)
def test_one_real_row_with_a_separator_more_names_its_line(tmp_path, name):
    data, line, options = _edited_row(name, lambda cells, sep: [*cells, b""])
    e = _err(tmp_path, data, name=Path(name).name, merge_6d=False, **options)
    assert e.line == line and "cells, expected" in e.problem


def test_a_short_c3d_is_said_to_be_truncated(tmp_path):
    path = tmp_path / "x.c3d"
    path.write_bytes(b"\x02\x50" + bytes(510) + b"\x00")
    with pytest.raises(MocapFormatError, match=r"x\.c3d: truncated C3D: 513 bytes"):
        read_trial(path)
