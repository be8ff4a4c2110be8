"""Result tests: claims of docs/validation.md that held over replicates or seeds, at the reported
configuration (the protocol's chosen variants, full K and frames, not quick mode). Identities of the loss
code (the test-set mean scores 3/√2, ...) are in test_evaluate.py and test_references.py, not here.

Each threshold sits well inside what was measured (the margins are stated at each assertion); none of the
models or the grid was changed to make a test pass.

- Speed experiment (A-GBR's mechanism): the BigANT-like fit on the shipped training trials, tested on
  2 fresh replicate trials per condition (0.6× and 1.6× the stride frequency) from the protocol seed's
  replicate seeds (`experiments.replicates`). The trials are a third of the protocol's length (the
  simulation dominates the run time); at full length the same seeds gave the same conclusions (losses
  A-GBR 0.63–0.83, Geometric 3.6–8.6, Phase 7.6–19.5; GBR/A-GBR stride length within 1.6 % of the truth;
  Geometric 1.38–1.39× / 0.82–0.83× and Phase 1.74–1.76× / 0.63–0.65× the true length).
- Real runner (`experiments.real_runner`, skipped without ../shared/data/gait): for each of 3
  random_states the symmetry variant captures ≥ 70 % of the stride-length change at both test speeds,
  and no model of the paper's recipes (Phase, Geometric, GBR, A-GBR) does. On the first 15 s of each trial
  (19 / 14 valid test strides; the fits dominate the run time): symmetry 108–113 % / 87–91 %, GBR and
  A-GBR 7–22 % / −18 … −8 %, Phase and Geometric −13 / −9 % and −36 / −31 %; on the whole 30 s the same
  conclusions (symmetry 117–121 % / 86–93 %, the paper's models −35 … 10 %).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
GAIT = ROOT.parent / "shared" / "data" / "gait"
RECORDINGS = ROOT / "recordings"
#: the speed experiment's trials: this fraction of the protocol's length (module docstring)
LENGTH_FRACTION = 1 / 3
FAMILIES = ("phase", "geometric", "gbr", "agbr")
#: the real runner's trials: their first 15 s of 30 (module docstring)
RUNNER_SECONDS = 15.0


def _length(disp: np.ndarray) -> float:
    ok = np.isfinite(disp).all(axis=1)
    return float(np.mean(np.hypot(disp[ok, 0], disp[ok, 1])))


@pytest.fixture(scope="module")
def speed():
    from agbr_rerun.evaluate import stride_loss
    from agbr_rerun.experiments import replicates as rep
    from agbr_rerun.experiments.protocol import PROTOCOL
    from agbr_rerun.experiments.recordings import load_manifest, load_recordings
    from agbr_rerun.experiments.runner import _make
    from agbr_rerun.pipeline import MotilityPipeline
    from agbr_rerun.synth.recordings import DEFAULT_SECONDS
    from agbr_rerun.synth.replicates import reserved_seeds, simulate_replicates

    spec = PROTOCOL.replicates["speed"]
    source, robot, seed0 = spec["recordings"], spec["robot"], PROTOCOL.protocol_seed
    frontend = MotilityPipeline("phase")
    entries = [e for e in load_manifest(RECORDINGS) if e["experiment"] == source and e["split"] == "train"]
    train = load_recordings(RECORDINGS, entries, frontend)
    pipes = {}
    for m in FAMILIES:
        family, variant = rep._variant(PROTOCOL, source, m)
        pipes[m] = _make(family, variant, False, None).fit(None, kins=[r.kin for r in train])
    reserved = reserved_seeds([RECORDINGS])
    out = {}
    for ts, tspec in spec["test_sets"].items():
        for cond, factor in rep._sets_of(tspec):
            seconds = LENGTH_FRACTION * DEFAULT_SECONDS[robot] / factor
            sims = simulate_replicates(seed0, robot, cond, 2, freq_factor=factor, seconds=seconds, reserved=reserved)
            for i, sim in enumerate(sims):
                rec = rep._recording(sim, frontend, rep._entry("speed", "test", ts, sim, robot))
                for m, p in pipes.items():
                    q = p.predict_trial(feats=p.features_from(rec.kin))
                    out[(ts, i, m)] = {
                        "loss": stride_loss(q.disp_pred, q.disp_true),
                        "ratio": _length(q.disp_pred) / _length(q.disp_true),
                        "strides": int(np.isfinite(q.disp_true).all(axis=1).sum()),
                    }
    return out


def _speed_cases():
    return [(ts, i) for ts in ("slow", "fast") for i in (0, 1)]


@pytest.mark.skipif(not (RECORDINGS / "manifest.json").exists(), reason=f"no shipped recordings at {RECORDINGS}")
@pytest.mark.parametrize(("ts", "trial"), _speed_cases())
def test_speed_extrapolation(speed, ts, trial):
    r = {m: speed[(ts, trial, m)] for m in FAMILIES}
    assert r["agbr"]["strides"] >= 8, r  # measured 10 per third-length trial
    # A-GBR < Geometric < Phase on every replicate trial. Measured: A-GBR 0.79–1.45, Geometric 5.0–11.0,
    # Phase 10.3–25.8; per trial Geometric ≥ 3.4× A-GBR and Phase ≥ 2.0× Geometric (we ask for 1.5×)
    assert 1.5 * r["agbr"]["loss"] < r["geometric"]["loss"] and 1.5 * r["geometric"]["loss"] < r["phase"]["loss"], r
    # the stride length stays what the physics says: GBR and A-GBR within 5 % of the measured length
    # (measured: within 1.9 %)
    for m in ("gbr", "agbr"):
        assert abs(r[m]["ratio"] - 1) < 0.05, (m, r[m])
    # Phase and Geometric predict roughly the training body velocity, so their stride length scales with the
    # stride's duration: longer at 0.6× (measured 1.28–1.76×), shorter at 1.6× (0.63–0.81×)
    for m in ("phase", "geometric"):
        if ts == "slow":
            assert r[m]["ratio"] > 1.15, (m, r[m])
        else:
            assert r[m]["ratio"] < 0.9, (m, r[m])


@pytest.fixture(scope="module")
def runner():
    from agbr_rerun.experiments.real_runner import run_real_runner

    return run_real_runner(GAIT, random_states=(0, 1, 2), n_boot=0, seconds=RUNNER_SECONDS)


@pytest.mark.skipif(
    not (GAIT / "fukuchi_RBDS0041_runT35.txt").exists(), reason=f"the public runner data are not at {GAIT}"
)
def test_real_runner_symmetry_captures_the_speed_change(runner):
    from agbr_rerun.experiments.real_runner import SYMMETRY

    seeds = runner["seeds"]
    assert runner["random_states"] == [0, 1, 2]
    for s in ("2.5", "4.5"):
        # the symmetry variant: measured 108–113 % at 2.5 m/s and 87–91 % at 4.5 m/s over the 3 seeds
        assert len(seeds[SYMMETRY][s]["captured"]) == 3
        assert min(seeds[SYMMETRY][s]["captured"]) >= 0.7, seeds[SYMMETRY][s]
        # ... and it beats Geometric and the training mean stride (measured 8.9–15.2 vs ≥ 17.1)
        assert max(seeds[SYMMETRY][s]["loss"]) < runner["test_speeds"][s]["train_mean"]["loss"]
        assert max(seeds[SYMMETRY][s]["loss"]) < runner["test_speeds"][s]["geometric"]["loss"]
        # the paper's recipes capture at most 22 % at any seed (measured −36 … 22 %): far below 70 %
        for m in ("gbr", "agbr"):
            assert max(seeds[m][s]["captured"]) < 0.5, (m, s, seeds[m][s])
        for m in ("phase", "geometric"):
            assert runner["test_speeds"][s][m]["captured"] < 0.5, (m, s)
