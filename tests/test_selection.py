"""`agbr fit` uses the validated configuration; `agbr fit --select` chooses by leave-one-trial-out validation."""

from __future__ import annotations

from pathlib import Path

import pytest
from _env import run_agbr

from agbr_rerun.experiments.protocol import PROTOCOL
from agbr_rerun.pipeline import load_model
from agbr_rerun.readers import write_qualisys_3d
from agbr_rerun.selection import DEFAULT_EXPERIMENT, candidates, default_variant
from agbr_rerun.synth.bigant import simulate_bigant


@pytest.fixture(scope="module")
def two_trials(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("select")
    out = []
    for seed in (1, 2):
        out.append(root / f"train{seed}.tsv")
        write_qualisys_3d(simulate_bigant(steer=0.5, seconds=10, seed=seed).trial, out[-1])
    return out


def test_grid_and_default_come_from_the_protocol():
    # the default is the recorded BigANT choice; the grid is every experiment's choice, then the first variant
    assert (
        default_variant("agbr").label
        == PROTOCOL.chosen[DEFAULT_EXPERIMENT]["agbr"]
        == "cond-eiv-K10-classic-d8-refitK20"
    )
    assert [v.label for v in candidates("geometric")] == ["d8", "d12", "default"]
    assert [v.label for v in candidates("gbr")] == [
        "cond-eiv-K10-classic-d8",
        "cond-eiv-K10-classic-d12",
        "cond-eiv-K10-branch",
    ]
    assert [v.label for v in candidates("phase")] == ["default"]


def test_fit_select_prints_every_candidate_and_saves_the_choice(two_trials, tmp_path):
    out = tmp_path / "geo.npz"
    res = run_agbr("fit", *two_trials, "--model", "geometric", "--select", "-o", out)
    assert res.returncode == 0, res.stderr
    labels = [v.label for v in candidates("geometric")]
    lines = res.stdout.splitlines()
    rows = {ln.split(":")[0].strip(): ln for ln in lines if ln.startswith("  ")}
    assert sorted(rows) == sorted(labels)
    scores = {lb: float(rows[lb].split(":")[1].split("(")[0]) for lb in labels}
    best = min(scores, key=scores.get)
    assert f"chose {best} (lowest validation loss)" in res.stdout
    assert rows[best].endswith("<- chosen")
    sel = load_model(out).selection_
    assert sel["method"] == "leave-one-trial-out" and sel["variant"] == best
    assert sorted(sel["scores"]) == sorted(labels) and sel["held_out"] == ["train1.tsv", "train2.tsv"]
    assert all(len(v) == 2 for v in sel["fold_losses"].values())
    assert abs(sel["scores"][best] - scores[best]) < 1e-3
    # the chosen variant's own pipeline options are the ones fitted
    assert load_model(out).shape_dims == PROTOCOL.variant("geometric", best).pipeline.get("shape_dims", 4)


def test_fit_without_options_uses_the_validated_configuration(two_trials, tmp_path):
    out = tmp_path / "geo.npz"
    res = run_agbr("fit", two_trials[0], "--model", "geometric", "-o", out)
    assert res.returncode == 0, res.stderr
    assert f"configuration: geometric:d8 (validated on the {DEFAULT_EXPERIMENT} experiment)" in res.stdout
    model = load_model(out)
    assert model.selection_["variant"] == "d8" and model.shape_dims == 8


def test_fit_select_with_one_trial_is_a_clear_error(two_trials, tmp_path):
    out = tmp_path / "x.npz"
    res = run_agbr("fit", two_trials[0], "--model", "geometric", "--select", "-o", out)
    assert res.returncode == 2 and not out.exists()
    assert res.stderr.strip().splitlines() == [
        "agbr fit: error: --select needs at least 2 training trials for leave-one-trial-out validation, got 1"
    ]
    assert "Traceback" not in res.stderr
