"""Every real export in ../shared/data reads, converts to MCAP and reads back identically; the converted
files open in Rerun's own MCAP importer, and the viewer importer takes every format."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _env import CONSOLE_ENV, child_env
from _rrd import RERUN_BIN

from agbr_rerun import read_trial
from agbr_rerun.mcap_io import read_mcap, write_mcap

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
# (file, read_trial options): the runner tables state no unit (mm, per the data README)
FILES = [
    ("real/reiv_m1.tsv", {}),
    ("real/shiplab_6D.tsv", {}),
    ("real/stand_3D.tsv", {}),
    ("real/motive123.csv", {}),
    ("real/vicon_markers.csv", {}),
    ("gait/opensim_subject02_running.trc", {}),
    ("gait/ric_20140515T133244_run.c3d", {}),
    ("gait/fukuchi2018_WBDS01_walkT01.c3d", {}),
    ("gait/fukuchi_RBDS0041_runT35.txt", {"units": "mm"}),
]


def _equal(a, b) -> None:
    np.testing.assert_array_equal(a.times, b.times)
    np.testing.assert_array_equal(a.markers, b.markers)  # NaN gaps compare equal
    assert a.marker_names == b.marker_names and a.rate == b.rate and a.start_time == b.start_time
    assert a.events == b.events and sorted(a.bodies) == sorted(b.bodies)
    for name in a.bodies:
        np.testing.assert_array_equal(a.bodies[name], b.bodies[name])
    assert (a.analog is None) == (b.analog is None)
    if a.analog is not None:
        np.testing.assert_array_equal(a.analog.values, b.analog.values)
        assert a.analog.names == b.analog.names and a.analog.rate == b.analog.rate


@pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data (real exports) not present")
@pytest.mark.parametrize("name, options", FILES, ids=[f for f, _ in FILES])
def test_real_file_to_mcap_and_back(name, options, tmp_path):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # e.g. a C3D with empty POINT:UNITS (read as mm)
        trial = read_trial(DATA / name, **options)
    assert trial.n_frames > 100 and (trial.markers.shape[1] > 0 or trial.bodies)
    out = write_mcap(trial, tmp_path / "t.mcap")
    _equal(trial, read_mcap(out))


@pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data (real exports) not present")
def test_cli_convert_with_units_and_rerun_reads_the_result(tmp_path):
    src = DATA / "gait" / "fukuchi_RBDS0041_runT35.txt"
    run = [sys.executable, "-m", "agbr_rerun.cli", "convert", str(src), "-o", str(tmp_path)]
    env = child_env(*CONSOLE_ENV)
    bad = subprocess.run(run, capture_output=True, text=True, env=env, timeout=300)
    assert bad.returncode == 1 and "units" in bad.stdout + bad.stderr and "Traceback" not in bad.stderr
    res = subprocess.run([*run, "--units", "mm"], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    mcap = tmp_path / "fukuchi_RBDS0041_runT35.mcap"
    np.testing.assert_array_equal(read_mcap(mcap).markers, read_trial(src, units="mm").markers)
    # up to date with the same options, converted again with others
    again = subprocess.run([*run, "--units", "mm"], capture_output=True, text=True, env=env, timeout=300)
    assert again.returncode == 0 and "skipped" in again.stdout
    cm = subprocess.run([*run, "--units", "cm"], capture_output=True, text=True, env=env, timeout=300)
    assert cm.returncode == 0 and "converted" in cm.stdout
    np.testing.assert_allclose(read_mcap(mcap).markers, read_trial(src, units="mm").markers * 10, equal_nan=True)
    rrd = tmp_path / "out.rrd"
    conv = subprocess.run(
        [str(RERUN_BIN), "mcap", "convert", str(mcap), "-o", str(rrd)], capture_output=True, text=True, timeout=300
    )
    assert conv.returncode == 0 and rrd.stat().st_size > 0, conv.stderr


@pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data (real exports) not present")
@pytest.mark.parametrize(
    "name",
    [
        "gait/opensim_subject02_running.trc",
        "real/motive123.csv",
        "real/vicon_markers.csv",
        "gait/ric_20140515T133244_run.c3d",
    ],
)
def test_viewer_importer_takes_every_format(name):
    from agbr_rerun.rrd.importer import handles

    assert handles(str(DATA / name))
    assert not handles(str(DATA / "gait" / "fukuchi_RBDS0041_runT25_forces.txt"))
