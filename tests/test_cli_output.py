"""CLI output off a terminal (CI logs, pipes) is not wrapped at 80 columns; on a terminal rich still fits
the terminal's width."""

from __future__ import annotations

import fcntl
import io
import os
import pty
import re
import struct
import subprocess
import sys
import termios
from pathlib import Path

import pytest
from _env import CONSOLE_ENV, child_env
from _mocap_fixtures import make_trial

from agbr_rerun.cli import _console, _log_lines
from agbr_rerun.readers import write_qualisys_3d

LONG = "a_folder_name_long_enough_that_no_80_column_console_could_hold_it_on_one_line_" + "x" * 60


@pytest.fixture
def long_input(tmp_path) -> Path:
    return write_qualisys_3d(make_trial(n_frames=30, bodies=False), tmp_path / LONG / "trial_with_a_long_name.tsv")


def _agbr(args, stdout, **env) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "agbr_rerun.cli", *args],
        stdout=stdout,
        stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        env=child_env(*CONSOLE_ENV, **env),
        timeout=60,
    )


def _converted_row(text: str) -> list[str]:
    return [line for line in text.splitlines() if "converted" in line and "│" in line]


@pytest.mark.parametrize("colour", [{}, {"FORCE_COLOR": "1"}, {"TTY_COMPATIBLE": "1"}])
def test_piped_table_rows_keep_long_paths_on_one_line(tmp_path, long_input, colour):
    # FORCE_COLOR / TTY_COMPATIBLE (set by CI systems for coloured logs) make rich call a pipe a terminal
    out = tmp_path / "o"
    proc = _agbr(["convert", str(long_input), "-o", str(out)], subprocess.PIPE, **colour)
    assert proc.returncode == 0, proc.stderr
    rows = _converted_row(re.sub(r"\x1b\[[0-9;]*m", "", proc.stdout.decode()))
    assert len(rows) == 1 and str(long_input) in rows[0] and str(out / "trial_with_a_long_name.mcap") in rows[0]
    assert len(rows[0]) > len(str(long_input)) + 30 > 80
    assert "converting trial_with_a_long_name.tsv" in proc.stderr.decode()  # the final progress line


def test_piped_output_still_obeys_columns(tmp_path, long_input):
    proc = _agbr(["convert", str(long_input), "-o", str(tmp_path / "o")], subprocess.PIPE, COLUMNS="100")
    lines = proc.stdout.decode().splitlines()
    assert proc.returncode == 0 and lines and max(map(len, lines)) == 100  # rich folds to what COLUMNS says


def test_terminal_output_still_fits_the_terminal(tmp_path, long_input):
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 90, 0, 0))  # a 90-column terminal
    try:
        proc = _agbr(["convert", str(long_input), "-o", str(tmp_path / "o")], follower, TERM="xterm")
        os.close(follower)
        chunks = []
        while True:
            try:
                chunk = os.read(leader, 65536)
            except OSError:  # EIO once the child has closed its end
                break
            if not chunk:
                break
            chunks.append(chunk)
    finally:
        os.close(leader)
    assert proc.returncode == 0, proc.stderr
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", b"".join(chunks).decode()).replace("\r", "")
    lines = [line for line in text.split("\n") if line.strip()]
    assert lines and max(map(len, lines)) == 90
    rows = [line for line in lines if line.startswith("│")]
    assert str(long_input) not in text and len(rows) >= 3 and "converted" in rows[0]  # folded, as before


def test_log_lines_off_a_terminal_are_single_unpadded_lines(monkeypatch):
    for name in CONSOLE_ENV:
        monkeypatch.delenv(name, raising=False)
    buf = io.StringIO()
    log = _log_lines(_console(file=buf, log_path=False))
    msg = f"reading {'/data/' + LONG}/trial.tsv"
    log(msg)
    log("done")
    lines = buf.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].endswith(msg) and lines[1].endswith("] done")
    assert lines[0].startswith("[") and len(lines[0]) == len(msg) + 11  # "[HH:MM:SS] ", no padding


def test_names_and_reasons_that_look_like_markup_are_printed_as_they_are(tmp_path):
    # a file name or an error message holding "[/]" or "[bold]" made rich raise MarkupError (a traceback)
    # or swallow the brackets
    src = tmp_path / "in"
    write_qualisys_3d(make_trial(n_frames=30, bodies=False), src / "[bold]walk.tsv")
    # a marker table whose one marker name, repeated, is in its error message
    (src / "[x]bad.csv").write_text("time,m[/]_x,m[/]_y,m[/]_z,m[/]_x,m[/]_y,m[/]_z\n0,1,2,3,1,2,3\n")
    proc = _agbr(["convert", str(src), "-o", str(tmp_path / "o"), "--units", "m"], subprocess.PIPE)
    out, err = proc.stdout.decode(), proc.stderr.decode()
    assert proc.returncode == 1 and "Traceback" not in err, err
    assert str(src / "[bold]walk.tsv") in out and str(src / "[x]bad.csv") in out and "m[/]" in out
    assert "1 converted, 0 skipped, 1 failed" in out
    buf = io.StringIO()
    _log_lines(_console(file=buf, log_path=False))("reading [/]walk[b].tsv")
    assert buf.getvalue().rstrip().endswith("reading [/]walk[b].tsv")
