"""The frozen protocol: protocol seed and replicate experiments in the data file, replicate seeds disjoint
from the shipped recordings, model configurations named, and selection averaged over seeds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agbr_rerun.errors import MocapFormatError, ModelError
from agbr_rerun.experiments import PROTOCOL, PROTOCOL_FILE, load_manifest, load_protocol
from agbr_rerun.experiments.replicates import CONTRASTS, REPLICATE_MODELS, _variant, replicate_markdown, run_replicates
from agbr_rerun.experiments.runner import model_config
from agbr_rerun.synth.recordings import conditions_label
from agbr_rerun.synth.replicates import replicate_seeds, reserved_seeds

ROOT = Path(__file__).resolve().parents[1] / "recordings"


def test_the_data_file_freezes_a_protocol_seed_and_four_replicate_experiments():
    assert isinstance(PROTOCOL.protocol_seed, int) and PROTOCOL.protocol_seed > 0
    assert set(PROTOCOL.replicates) == {"bigant", "multipod", "speed", "patchant"}
    speed = PROTOCOL.replicates["speed"]["test_sets"]
    assert speed["slow"] == {"conditions": [0.5], "freq_factor": 0.6}
    assert speed["fast"] == {"conditions": [0.5], "freq_factor": 1.6}
    # the multipod test conditions are the shipped ones, one replicate set per Δφ
    shipped = {
        (e["test_set"], e["conditions"]["phase_offset_pi"])
        for e in load_manifest(ROOT)
        if e["experiment"] == "multipod" and e["split"] == "test"
    }
    spec = PROTOCOL.replicates["multipod"]["test_sets"]
    assert {(ts, c) for ts, s in spec.items() for c in s["conditions"]} == shipped


def test_replicate_seeds_never_repeat_a_shipped_recording():
    shipped = {int(e["conditions"]["seed"]) for e in load_manifest(ROOT)}
    assert shipped <= reserved_seeds([ROOT])
    for spec in PROTOCOL.replicates.values():
        for ts in spec["test_sets"].values():
            for c in ts["conditions"]:
                seeds = replicate_seeds(
                    PROTOCOL.protocol_seed, spec["robot"], c, 8, freq_factor=ts.get("freq_factor", 1.0)
                )
                assert len(set(seeds)) == 8 and not set(seeds) & shipped


def test_a_bad_protocol_seed_or_replicates_block_is_a_typed_error(tmp_path):
    data = json.loads(PROTOCOL_FILE.read_text(encoding="utf-8"))
    for key, value, msg in (
        ("protocol_seed", -1, "protocol_seed"),
        ("protocol_seed", "x", "protocol_seed"),
        ("replicates", {"bigant": {"fit": "recordings"}}, "replicates"),
    ):
        bad = dict(data, **{key: value})
        path = tmp_path / "v.json"
        path.write_text(json.dumps(bad), encoding="utf-8")
        with pytest.raises(MocapFormatError, match=msg):
            load_protocol(path)


def test_branching_contrast_flips_only_the_weights():
    family, branch = _variant(PROTOCOL, "bigant", "gbr:branching")
    _, classic = _variant(PROTOCOL, "bigant", "gbr")
    assert family == "gbr" and classic.params["branching"] is False and branch.params["branching"] is True
    assert {k: v for k, v in branch.params.items() if k != "branching"} == {
        k: v for k, v in classic.params.items() if k != "branching"
    } and branch.pipeline == classic.pipeline
    assert {a for a, b in CONTRASTS.values()} | {b for a, b in CONTRASTS.values()} <= set(REPLICATE_MODELS)


def test_model_config_names_weights_slope_k_and_augmentation():
    assert (
        model_config(
            "gbr",
            {"feature_scale": "eiv", "shape_dims": 8},
            {"branching": False, "slope": "conditional", "n_components": 10},
        )
        == "classic GMR, slope conditional, K=10, scale eiv, d=8"
    )
    cfg = model_config(
        "agbr",
        {},
        {
            "branching": True,
            "slope": "tls",
            "n_components": 60,
            "scale": "std",
            "extrapolate": "paper",
            "beta": 1.2,
            "warm_start": False,
        },
    )
    assert cfg == "branching, slope tls, K=60, scale std, aug paper β=1.2 cold"


def test_replicates_need_two_trials_and_known_experiments():
    with pytest.raises(ModelError, match="at least 2"):
        run_replicates(1, ROOT)
    with pytest.raises(ModelError, match="unknown replicate experiments"):
        run_replicates(2, ROOT, experiments=["nope"])


def test_cli_replicates_bad_n_exits_2_without_a_traceback(tmp_path, capsys):
    from agbr_rerun.cli import main

    out = tmp_path / "r.json"
    assert main(["evaluate", "--recordings", str(ROOT), "--replicates", "1", "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "at least 2" in err and "Traceback" not in err and not out.exists()


#: a replicate protocol small enough for a test: every replicate row with K = 3 mixtures on every 6th
#: frame, one 5 s test trial pair of the BigANT-like robot at s = 0.25
_MIX = {"slope": "conditional", "n_components": 3, "branching": False, "max_iter": 15}
_PIPE = {"feature_scale": "eiv", "shape_dims": 8, "train_every": 6}


def tiny_replicate_protocol():
    from agbr_rerun.experiments.protocol import Protocol, Variant

    variants = {
        "phase": [Variant("default", {"train_every": 6}, {"n_harmonics": 3})],
        "geometric": [Variant("d8", _PIPE, {"n_bins": 10, "n_harmonics": 2})],
        "gbr": [Variant("tiny", _PIPE, _MIX), Variant("paper", _PIPE, _MIX | {"slope": "tls", "branching": True})],
        "agbr": [Variant(label, _PIPE, _MIX | {"refit_components": 4}) for label in ("tiny", "symmetry")],
    }
    replicates = {
        "bigant": {"robot": "bigant", "fit": "recordings", "test_sets": {"lower": {"conditions": [0.25], "seconds": 5}}}
    }
    return Protocol(variants, {"bigant": {"geometric": "d8", "gbr": "tiny", "agbr": "tiny"}}, {}, None, 777, replicates)


def without_seconds(summary):
    """A summary without its timings (the only fields two runs of the same work may differ in)."""
    if isinstance(summary, dict):
        return {k: without_seconds(v) for k, v in summary.items() if k != "seconds"}
    return summary


@pytest.mark.slow
def test_replicates_on_a_local_pool_of_2_workers_equal_the_serial_run():
    from agbr_rerun.batch import LocalPool

    proto = tiny_replicate_protocol()
    serial = run_replicates(2, ROOT, protocol=proto, n_boot=50)
    with LocalPool(2) as pool:
        pooled = run_replicates(2, ROOT, protocol=proto, n_boot=50, backend=pool)
    assert without_seconds(pooled) == without_seconds(serial)
    rows = serial["experiments"]["bigant"]["test_sets"]["lower"]["rows"]
    assert set(REPLICATE_MODELS) <= set(rows) and all(np.isfinite(r["loss"]) for r in rows.values())


def test_replicate_tables_name_the_training_conditions_as_the_plan_does():
    """A Multipod's phase offsets (rad in a trial's conditions) in multiples of π, a steer as it is."""
    assert conditions_label("multipod", [1.05 * np.pi, 1.1 * np.pi, 1.15 * np.pi]) == "Δφ = 1.05, 1.1, 1.15π"
    assert conditions_label("bigant", [0.5]) == "0.5"
    row = {"loss": 1.0, "map_error": 0.5, "config": "c"}
    contrast = {"diff": 0.1, "lo": 0.0, "hi": 0.2, "rel": 0.05}
    summary = {
        "protocol_seed": 1,
        "n": 2,
        "n_boot": 10,
        "experiments": {
            "multipod": {
                "robot": "multipod",
                "train_conditions": [1.1 * np.pi],
                "test_sets": {"lower": {"n_trials": 2, "rows": {"agbr": row}, "contrasts": {"a − b": contrast}}},
            }
        },
    }
    assert "### multipod (trained on Δφ = 1.1π; lower: 2 trials)" in replicate_markdown(summary).splitlines()
