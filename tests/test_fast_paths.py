"""The benchmark-driven fast paths give the same results as the plain formulas they replace: batched TSV
parsing, batched MCAP message assembly, GBR branch evidence from the conditional N(y | x)."""

from __future__ import annotations

import errno
import gzip
import mmap
import os
import threading

import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import chi2

from agbr_rerun import mcap_chunks, mcap_io, threads
from agbr_rerun.errors import MocapFormatError
from agbr_rerun.models import GBR
from agbr_rerun.readers import _table, read_trial, write_qualisys_3d, write_qualisys_6d
from tests._mocap_fixtures import make_trial


def _small_batches(monkeypatch, size: int) -> None:
    """Batches of `size` bytes of text (boundaries mid-line) and row spans of 7 rows."""
    monkeypatch.setattr(_table, "_BATCH_BYTES", size)
    monkeypatch.setattr(_table, "_MIN_BATCH_BYTES", size)
    monkeypatch.setattr(_table, "_MIN_THREAD_ROWS", 7)


@pytest.mark.parametrize("n_threads", [1, 2])
@pytest.mark.parametrize("writer", [write_qualisys_3d, write_qualisys_6d])
def test_batched_parse_equals_single_batch(tmp_path, monkeypatch, writer, n_threads):
    trial = make_trial(n_frames=300, n_markers=5)
    path = writer(trial, tmp_path / "t.tsv")
    with threads.budget(1):
        whole = read_trial(path)
    _small_batches(monkeypatch, 97)
    with threads.budget(n_threads):  # several batches parsed at once on the shared threads
        parts = read_trial(path)
    assert parts.n_frames == 300
    np.testing.assert_array_equal(parts.times, whole.times)
    np.testing.assert_array_equal(parts.markers, whole.markers)
    for name in whole.bodies:
        np.testing.assert_array_equal(parts.bodies[name], whole.bodies[name])
    if writer is write_qualisys_3d:
        np.testing.assert_allclose(np.nan_to_num(parts.markers), np.nan_to_num(trial.markers), atol=1e-9)
        assert np.isnan(parts.markers).any()  # the gaps came through the batch boundaries too
    else:
        np.testing.assert_allclose(
            np.nan_to_num(parts.bodies["robot"]), np.nan_to_num(trial.bodies["robot"]), atol=1e-5
        )


@pytest.mark.parametrize("n_threads", [1, 2])
def test_batched_parse_locates_bad_cell(tmp_path, monkeypatch, n_threads):
    path = write_qualisys_3d(make_trial(n_frames=200, n_markers=4, bodies=False), tmp_path / "t.tsv")
    lines = path.read_bytes().split(b"\n")
    row = next(i for i, ln in enumerate(lines) if ln.startswith(b"Frame\t")) + 150
    cells = lines[row].split(b"\t")
    cells[4] = b"12.3x"
    lines[row] = b"\t".join(cells)
    path.write_bytes(b"\n".join(lines))
    _small_batches(monkeypatch, 64)
    with threads.budget(n_threads), pytest.raises(MocapFormatError) as err:
        read_trial(path)
    assert err.value.line == row + 1 and "12.3x" in str(err.value)


@pytest.mark.parametrize("n_threads", [1, 2])
def test_row_spans_report_the_first_bad_coordinate_in_file_order(tmp_path, monkeypatch, n_threads):
    """Two implausible cells, one in each half of the rows (checked on separate threads): the error names
    the earlier one, with its line and value as typed in the file."""
    path = write_qualisys_3d(make_trial(n_frames=200, n_markers=4, bodies=False), tmp_path / "t.tsv")
    lines = path.read_bytes().split(b"\n")
    first = next(i for i, ln in enumerate(lines) if ln.startswith(b"Frame\t")) + 1
    for row, value in ((first + 170, b"9e12"), (first + 40, b"-7e11")):
        cells = lines[row].split(b"\t")
        cells[5] = value
        lines[row] = b"\t".join(cells)
    path.write_bytes(b"\n".join(lines))
    _small_batches(monkeypatch, 1 << 20)
    with threads.budget(n_threads), pytest.raises(MocapFormatError) as err:
        read_trial(path)
    assert err.value.line == first + 41 and "-7e+11 mm" in str(err.value) and "column 6" in str(err.value)


def test_batched_mcap_messages_round_trip(tmp_path, monkeypatch):
    trial = make_trial(n_frames=257, n_markers=4)
    monkeypatch.setattr(mcap_chunks, "_BATCH_BYTES", 1000)  # message rows built ~8 at a time
    monkeypatch.setattr(mcap_io, "CHUNK_SIZE", 3000)  # and chunks of ~23 messages
    back = mcap_io.read_mcap(mcap_io.write_mcap(trial, tmp_path / "t.mcap"))
    np.testing.assert_array_equal(back.markers, trial.markers)
    np.testing.assert_array_equal(back.times, trial.times)


def _joint_formula(model, X, y_prev):
    """The paper's weights written out with the D×D joint density, as before the fast path."""
    n = model.n_outputs_
    xs = (X - model.center_[n:]) / model.scale_[n:]
    ys = (y_prev - model.center_[:n]) / model.scale_[:n]

    def logpdf(Z, mu, S):
        d = Z[:, None, :] - mu[None]
        sol = np.linalg.solve(S[None], d[..., None])[..., 0]
        return -0.5 * (np.einsum("nkd,nkd->nk", d, sol) + np.linalg.slogdet(S)[1] + Z.shape[1] * np.log(2 * np.pi))

    lx = logpdf(xs, model.means_[:, n:], model.covariances_[:, n:, n:]) + np.log(model.weights_)
    lj = logpdf(np.hstack([ys, xs]), model.means_, model.covariances_) + np.log(model.weights_)
    logc = lx + model.gamma * (lj - lx)
    rx = np.exp(lx - logsumexp(lx, axis=1, keepdims=True))
    d = xs[:, None, :] - model.means_[None, :, n:]
    maha_x = np.einsum("nkd,nkd->nk", d, np.linalg.solve(model.covariances_[None, :, n:, n:], d[..., None])[..., 0])
    dj = np.hstack([ys, xs])[:, None, :] - model.means_[None]
    maha_j = np.einsum("nkd,nkd->nk", dj, np.linalg.solve(model.covariances_[None], dj[..., None])[..., 0])
    fired = ~((maha_j - maha_x <= chi2.ppf(model.guard, n)) & (rx >= 1e-3)).any(axis=1)
    logc = np.where(fired[:, None], lx, logc)
    return np.exp(logc - logsumexp(logc, axis=1, keepdims=True)), fired


def test_conditional_branch_evidence_equals_joint_density():
    rng = np.random.default_rng(4)
    K, D, n = 6, 9, 3
    mu = rng.normal(0, 2, (K, D))
    rng.normal(size=(K, D, D))  # unused draw, kept so the samples below stay the ones the test was written on
    Z = mu[rng.integers(K, size=2000)] + rng.normal(size=(2000, D))
    model = GBR(K, slope="conditional", scale="std", gamma=0.7, guard=0.9).fit(Z[:, n:], Z[:, :n])
    y_prev = Z[:, :n] + rng.normal(0, 1.0, (2000, n))
    w_ref, fired_ref = _joint_formula(model, Z[:, n:], y_prev)
    w = model.responsibilities(Z[:, n:], y_prev)
    assert 0 < fired_ref.sum() < len(fired_ref)  # the guard matters on this data, both ways
    np.testing.assert_allclose(w, w_ref, atol=1e-9)


@pytest.mark.parametrize("block", [1, 5, 64, 1 << 18])
def test_byte_counts_by_blocks_equal_whole_counts(block):
    text = np.frombuffer(np.random.default_rng(2).choice(np.frombuffer(b"\t\n0.5-", np.uint8), 1001), np.uint8)
    got = _table._count_bytes(text, (10, 9, 48), block=block)
    assert got == [int(np.count_nonzero(text == v)) for v in (10, 9, 48)] and got[0] > 100
    assert _table._count_bytes(text[:0], (10,), block=block) == [0]


@pytest.mark.parametrize("order", ["C", "F"])
def test_triplets_in_place_as_a_view_of_the_cells(order):
    """C-ordered or column-major cells (as polars gives them) → metres in the same memory, seen as (T, M, 3);
    NaN and all-zero triplets are gaps."""
    cells = np.array(np.arange(1.0, 25.0).reshape(4, 6) * 10, order=order)
    cells[1, 0], cells[2, 3:6] = np.nan, 0.0
    cells[3, 4] = 0.0  # one zero coordinate alone is a value
    out = _table.triplets(cells, 1000.0, zero_is_gap=True)
    assert out.shape == (4, 2, 3) and np.shares_memory(out, cells)
    want = (np.arange(1.0, 25.0).reshape(4, 2, 3) * 10) / 1000.0
    want[3, 1, 1] = 0.0
    want[1, 0], want[2, 1] = np.nan, np.nan
    np.testing.assert_array_equal(out, want)
    cells = np.array(np.arange(1.0, 25.0).reshape(4, 6), order=order)
    cells[2, 3:6] = 0.0
    kept = _table.triplets(cells, 1.0, zero_is_gap=False)
    assert np.array_equal(kept[2, 1], [0.0, 0.0, 0.0])
    strided = np.arange(1.0, 49.0).reshape(4, 12)[:, ::2]  # neither order: copied once
    np.testing.assert_array_equal(_table.marker_view(strided), strided.reshape(4, 2, 3))


def test_text_is_mapped_unless_it_must_be_decoded(tmp_path):
    """A plain file is read as a memory map of it (no copy); gzip, a byte-order mark and a file that is not
    regular give bytes; either way the text is the file's, and line numbers count its line breaks."""
    text = b"a\tb\n1\t2\r\n3\t4\n"
    plain = tmp_path / "t.tsv"
    plain.write_bytes(text)
    mapped = _table.read_bytes(plain)
    assert isinstance(mapped, mmap.mmap) and mapped[:] == text
    assert [_table.line_at(mapped, k) for k in (0, 3, 4, len(text))] == [1, 1, 2, 4]
    (tmp_path / "t.tsv.gz").write_bytes(gzip.compress(text))
    (tmp_path / "bom.tsv").write_bytes(_table.BOM + text)
    for name in ("t.tsv.gz", "bom.tsv"):
        got = _table.read_bytes(tmp_path / name)
        assert type(got) is bytes and got == text, name
    os.mkfifo(tmp_path / "fifo")
    writer = threading.Thread(target=(tmp_path / "fifo").write_bytes, args=(text,))
    writer.start()
    got = _table.read_bytes(tmp_path / "fifo")  # its size says 0: it is read to its end, not refused
    writer.join()
    assert type(got) is bytes and got == text


def test_text_is_read_where_the_filesystem_cannot_map_it(tmp_path, monkeypatch):
    def refuse(*args, **kwargs):
        raise OSError(errno.ENODEV, "No such device")

    plain = tmp_path / "t.tsv"
    plain.write_bytes(b"a\tb\n1\t2\n")
    monkeypatch.setattr(mmap, "mmap", refuse)
    got = _table.read_bytes(plain)
    assert type(got) is bytes and got == plain.read_bytes()


@pytest.mark.parametrize("gzipped", [False, True])
def test_a_real_export_is_read_through_a_pipe(tmp_path, gzipped):
    # a pipe read twice is empty the second time: read_trial reads it once, then sniffs and parses those bytes
    from _mocap_fixtures import real_file

    from agbr_rerun import read_trial
    from agbr_rerun.convert import convert_files

    export = real_file("real/stand_3D.tsv")
    data = gzip.compress(export.read_bytes()) if gzipped else export.read_bytes()
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    writer = threading.Thread(target=fifo.write_bytes, args=(data,))
    writer.start()
    trial = read_trial(fifo, merge_6d=False)
    writer.join()
    assert trial.n_frames == 513 and trial.marker_names[:2] == ["Hip", "Thigh"]  # NO_OF_FRAMES, MARKER_NAMES
    np.testing.assert_allclose(trial.markers[0, 0], np.array([-804.935, 123.585, -978.146]) / 1000, atol=1e-12)
    report = convert_files([fifo], tmp_path / "out")  # convert checksums, then parses: it refuses a pipe
    assert report.results[0].status == "failed" and "not a regular file (a pipe?)" in report.results[0].reason


def test_a_c3d_through_a_pipe_is_refused_as_such(tmp_path):
    from _mocap_fixtures import real_file

    from agbr_rerun import read_trial
    from agbr_rerun.errors import MocapFormatError

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    writer = threading.Thread(
        target=fifo.write_bytes, args=(real_file("gait/ric_20140515T133244_run.c3d").read_bytes(),)
    )
    writer.start()
    with pytest.raises(MocapFormatError, match="fifo: a C3D file is read from a file, not a pipe"):
        read_trial(fifo)
    writer.join()
