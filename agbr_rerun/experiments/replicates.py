"""The frozen protocol scored on fresh replicate trials, with paired cluster-bootstrap intervals.

`run_replicates(n)` reads the protocol's `protocol_seed` and `replicates` block (`variants.json`): per
experiment, where its models are fitted and which test conditions it has. For every test condition it
simulates `n` fresh trials (`synth.replicates.simulate_replicates`: seeds derived from the protocol seed,
never a seed of `recordings/`), predicts them with every model fitted as in `run_experiments` (the
protocol's chosen variants, one random_state), and reports per test set each model's and reference's
loss and the paired cluster bootstrap (`references.paired_bootstrap`, trials as clusters) of the
differences in `CONTRASTS`.

Experiments (the block's `fit`): `"recordings"` fits on the shipped training trials of the experiment
named by `recordings` (BigANT-like, Multipod-like, and the speed experiment, which reuses the BigANT-like
fit and tests at other stride frequencies with the same steering); `"replicates"` fits on `train.n`
replicate trials of the training condition (the patchy-ground robot, which ships no recordings); their
seeds come first in the same seed sequence as the test trials', so the two never overlap.

Every experiment also fits `gbr:branching`: its chosen GBR variant with `branching=True` (the chosen
GBR is classic GMR), for the branching − classic contrast on otherwise identical models.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ModelError
from ..evaluate import stride_loss
from ..pipeline import MotilityPipeline, TrialPrediction, load_model
from ..references import paired_bootstrap
from ..se2 import reexpress
from ..synth.recordings import DEFAULT_SECONDS, conditions_label, simulate_entry
from ..synth.replicates import NOMINAL_STRIDE_FREQ, replicate_seeds, reserved_seeds, simulate_replicates
from ..synth.truth import Simulation
from .protocol import PROTOCOL, Protocol, Variant
from .recordings import TRUTH_FIELDS, Recording, load_manifest, load_recordings
from .references import REFERENCE_LABELS, REFERENCES
from .runner import _condition, _loss_row, _make, _prediction_row, model_config, run_tasks

#: the differences that carry the claims: name → (model a, model b); the interval is of loss(a) − loss(b)
CONTRASTS: dict[str, tuple[str, str]] = {
    "agbr - geometric": ("agbr", "geometric"),
    "geometric - phase": ("geometric", "phase"),
    "agbr - gbr": ("agbr", "gbr"),
    "branching - classic": ("gbr:branching", "gbr"),
}
#: the models every replicate experiment fits, in table order
REPLICATE_MODELS: tuple[str, ...] = ("phase", "geometric", "gbr", "gbr:branching", "gbr:paper", "agbr", "agbr:symmetry")


def _recording(sim: Simulation, frontend: MotilityPipeline, entry: dict[str, Any]) -> Recording:
    """A simulated trial as a `Recording` (kinematics with the frontend's fitted layout, truth in memory)."""
    kin = frontend.kinematics(sim.trial)
    truth = {k: getattr(sim.truth, k) for k in TRUTH_FIELDS}
    tv = reexpress(truth["v_body"], truth["pose"], kin.pose)
    return Recording(entry, kin, truth, tv)


def _entry(exp: str, split: str, test_set: str | None, sim: Simulation, robot: str) -> dict[str, Any]:
    c = dict(sim.trial.conditions)
    name = f"replicate/{robot}-{c.get('steer', c.get('phase_offset', 0.0))}-{c.get('seed')}"
    return {"file": name, "truth": "", "split": split, "experiment": exp, "test_set": test_set, "conditions": c}


def _variant(protocol: Protocol, exp: str, model: str) -> tuple[str, Variant]:
    """(family, variant) of a replicate model row in experiment `exp` (chosen variants of `exp`)."""
    family, _, fixed = model.partition(":")
    chosen = protocol.chosen.get(exp, {})
    if fixed == "branching":
        base = protocol.variant("gbr", chosen["gbr"])
        return "gbr", Variant(f"{base.label}+branching", base.pipeline, base.params | {"branching": True})
    if fixed:
        return family, protocol.variant(family, fixed)
    label = chosen.get(family)
    return family, protocol.variant(family, label) if label else protocol.variants[family][0]


def _sets_of(spec: Mapping[str, Any]) -> list[tuple[float, float]]:
    """[(condition, freq_factor)] of one test-set spec {conditions: [...], freq_factor}."""
    return [(float(c), float(spec.get("freq_factor", 1.0))) for c in spec["conditions"]]


#: this process's training data of replicate experiments: cache key → (frontend, training recordings,
#: seeds the experiment's test trials avoid)
_FIT_DATA: dict[tuple, tuple[MotilityPipeline, list[Recording], frozenset[int]]] = {}
#: this process's fitted models: model file → pipeline
_MODELS: dict[str, MotilityPipeline] = {}
#: models kept in `_MODELS`
_MODELS_KEPT = 24


def fit_data(
    recordings_dir: str, exp: str, spec: Mapping[str, Any], seed0: int
) -> tuple[MotilityPipeline, list[Recording], frozenset[int]]:
    """The frontend (body layout), the training recordings and the seeds its test trials must avoid of the
    replicate experiment `exp` (its block `spec`): the shipped training trials of `spec["recordings"]`
    (default `exp`), or `spec["train"]["n"]` replicate trials of the training condition (their seeds
    reserved). Computed once per process (the parent and each worker)."""
    key = (str(recordings_dir), exp, json.dumps(spec, sort_keys=True), int(seed0))
    if key not in _FIT_DATA:
        root = Path(recordings_dir)
        reserved = reserved_seeds([root]) if (root / "manifest.json").exists() else reserved_seeds()
        robot = spec["robot"]
        frontend = MotilityPipeline("phase")
        if spec["fit"] == "recordings":
            source = spec.get("recordings", exp)
            entries = [e for e in load_manifest(root) if e["experiment"] == source and e["split"] == "train"]
            train = load_recordings(root, entries, frontend)
        else:
            tr = spec["train"]
            seeds = replicate_seeds(seed0, robot, tr["condition"], tr["n"], reserved=reserved)
            sims = simulate_replicates(seed0, robot, tr["condition"], tr["n"], reserved=reserved)
            frontend.fit_layout([s.trial for s in sims])
            train = [_recording(s, frontend, _entry(exp, "train", None, s, robot)) for s in sims]
            reserved = reserved | set(seeds)
        _FIT_DATA[key] = (frontend, train, frozenset(reserved))
    return _FIT_DATA[key]


def _model(path: str) -> MotilityPipeline:
    if path not in _MODELS:
        while len(_MODELS) >= _MODELS_KEPT:
            _MODELS.pop(next(iter(_MODELS)))
        _MODELS[path] = load_model(path)
    return _MODELS[path]


def replicate_fit_task(
    recordings_dir: str, exp: str, spec: Mapping[str, Any], seed0: int, model: str, variant: Variant, path: str
) -> str:
    """Fit one model row (`variant` of its family) on the experiment's training data and save it to `path`."""
    _, train, _ = fit_data(recordings_dir, exp, spec, seed0)
    p = _make(model.partition(":")[0], variant, False, None).fit(None, kins=[r.kin for r in train])
    p.name = model
    p.save(path)
    return path


def replicate_trial_task(
    recordings_dir: str,
    exp: str,
    spec: Mapping[str, Any],
    seed0: int,
    models: Mapping[str, str],
    test_set: str,
    condition: float,
    freq_factor: float,
    seconds: float,
    seed: int,
    index: int,
) -> tuple[Recording, dict[str, TrialPrediction]]:
    """Simulate replicate trial `index` (its `seed`) of one test condition and predict it with every model
    {row: model file}: the trial as a `Recording` (kinematics and the true v_b, without the other truth
    arrays) and {row: TrialPrediction}."""
    frontend, _, _ = fit_data(recordings_dir, exp, spec, seed0)
    robot = spec["robot"]
    sim = simulate_entry(robot, condition, seed, seconds, NOMINAL_STRIDE_FREQ * freq_factor)
    tag = {"protocol_seed": int(seed0), "replicate": index, "freq_factor": float(freq_factor)}
    sim.trial.conditions.update(tag)
    sim.truth.meta["replicate"] = tag
    rec = _recording(sim, frontend, _entry(exp, "test", test_set, sim, robot))
    preds = {}
    for row, path in models.items():
        p = _model(path)
        preds[row] = p.predict_trial(feats=p.features_from(rec.kin))
    return Recording(rec.entry, rec.kin, None, rec.truth_v_body), preds


def run_replicates(
    n: int,
    recordings_dir: str | Path = "recordings",
    *,
    experiments: Sequence[str] | None = None,
    protocol: Protocol | None = None,
    protocol_seed: int | None = None,
    n_boot: int = 2000,
    progress: Callable[[str], None] | None = None,
    backend=None,
    workdir: str | Path | None = None,
) -> dict[str, Any]:
    """Score the frozen protocol on `n` fresh replicate trials per test condition (module docstring).

    backend: where the fits (one task per experiment × model row, `replicate_fit_task`) and the test
    trials (one task per replicate trial, `replicate_trial_task`: simulated and predicted by the worker)
    run: an `agbr_rerun.batch` backend, or None for this process. The fitted models go as `.npz` files
    through a temporary folder in `workdir` (default: the system's; on a cluster it must be on a filesystem
    the workers share), removed at the end; every worker reads the training trials and each model once.
    The results equal this process's.

    Returns a JSON-able summary {"protocol_seed", "n", "experiments": {exp: {"train", "test_sets": {ts:
    {"conditions", "n_trials", "rows": {model or reference: loss row with config}, "contrasts": {name:
    bootstrap result}}}, "chosen", "seconds"}}, "seconds"}.
    """
    if not (isinstance(n, int) and n >= 2):
        raise ModelError(
            f"--replicates needs at least 2 trials per condition (the bootstrap resamples trials), got {n!r}"
        )
    proto = protocol or PROTOCOL
    if not proto.replicates or (protocol_seed is None and proto.protocol_seed is None):
        raise ModelError("the experiments data file has no replicates block or no protocol_seed")
    seed0 = int(protocol_seed if protocol_seed is not None else proto.protocol_seed)
    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    root = Path(recordings_dir)
    where = backend.task_path(root) if backend is not None else str(root)
    specs: dict[str, dict] = proto.replicates
    exps = list(experiments or specs)
    unknown = sorted(set(exps) - set(specs))
    if unknown:
        raise ModelError(f"unknown replicate experiments {unknown}; choose from {sorted(specs)}")
    out: dict[str, Any] = {"protocol_seed": seed0, "n": n, "n_boot": n_boot, "experiments": {}}
    # experiments with the same fit (bigant and speed) share it: fit key → the experiment that fits it
    fit_of = {}
    for exp in exps:
        spec = specs[exp]
        fit_of[exp] = spec.get("recordings", exp) if spec["fit"] == "recordings" else exp
    fitters = {key: next(e for e in exps if fit_of[e] == key) for key in dict.fromkeys(fit_of.values())}
    with tempfile.TemporaryDirectory(prefix=".replicate-models-", dir=workdir) as tmp:
        folder = Path(tmp) if backend is None else Path(backend.task_path(tmp))
        jobs, rows_of = [], []
        for key, exp in fitters.items():
            for model in REPLICATE_MODELS:
                family, variant = _variant(proto, specs[exp].get("variants_of", fit_of[exp]), model)
                path = str(folder / f"{key}-{model.replace(':', '-')}.npz")
                jobs.append((where, exp, specs[exp], seed0, model, variant, path))
                rows_of.append((key, model, family, variant))
        paths = run_tasks(
            backend,
            replicate_fit_task,
            jobs,
            "replicate fit",
            lambda i, _: say(f"{rows_of[i][0]}: fitted {rows_of[i][1]}"),
        )
        models: dict[str, dict[str, str]] = {}
        chosen: dict[str, dict[str, dict]] = {}
        for (key, model, family, variant), path in zip(rows_of, paths):
            params = _model(path).model.json_params()
            models.setdefault(key, {})[model] = path
            chosen.setdefault(key, {})[model] = {
                "variant": variant.label,
                "config": model_config(family, variant.pipeline, params),
            }
        jobs, sets_of = [], []
        for exp in exps:
            spec = specs[exp]
            fitter = fitters[fit_of[exp]]
            _, _, reserved = fit_data(where, fitter, specs[fitter], seed0)
            for ts, tspec in spec["test_sets"].items():
                for cond, factor in _sets_of(tspec):
                    length = tspec.get("seconds", DEFAULT_SECONDS[spec["robot"]] / factor)
                    seeds = replicate_seeds(seed0, spec["robot"], cond, n, freq_factor=factor, reserved=set(reserved))
                    for j, seed in enumerate(seeds):
                        # the trial is simulated with the fitter's frontend: same robot and training data
                        jobs.append(
                            (
                                where,
                                fitter,
                                specs[fitter],
                                seed0,
                                models[fit_of[exp]],
                                ts,
                                cond,
                                factor,
                                length,
                                seed,
                                j,
                            )
                        )
                        sets_of.append((exp, ts))
        left = {k: sets_of.count(k) for k in dict.fromkeys(sets_of)}

        def trial_done(i: int, _) -> None:
            left[sets_of[i]] -= 1
            if not left[sets_of[i]]:
                say(f"{sets_of[i][0]}/{sets_of[i][1]}: {sets_of.count(sets_of[i])} trials simulated and predicted")

        trials = run_tasks(backend, replicate_trial_task, jobs, "replicate trial", trial_done)
        for exp in exps:
            t1 = time.perf_counter()
            spec = specs[exp]
            fitter = fitters[fit_of[exp]]
            _, train, _ = fit_data(where, fitter, specs[fitter], seed0)
            pipes = {m: _model(path) for m, path in models[fit_of[exp]].items()}
            es: dict[str, Any] = {
                "robot": spec["robot"],
                "train": [r.name for r in train],
                "chosen": chosen[fit_of[exp]],
                "train_conditions": sorted({_condition(r.entry) for r in train}),
                "test_sets": {},
            }
            for ts, tspec in spec["test_sets"].items():
                got = [t for t, k in zip(trials, sets_of) if k == (exp, ts)]
                recs = [_as_test(r, exp) for r, _ in got]
                preds = {m: [q[m] for _, q in got] for m in pipes}
                es["test_sets"][ts] = _score(pipes, preds, es["chosen"], train, recs, n_boot, tspec)
                es["test_sets"][ts]["n_trials"] = len(recs)
                rows = es["test_sets"][ts]["rows"]
                say(f"{exp}/{ts}: " + ", ".join(f"{m} {r['loss']:.3f}" for m, r in rows.items()))
            es["seconds"] = round(time.perf_counter() - t1, 1)
            out["experiments"][exp] = es
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def _as_test(rec: Recording, exp: str) -> Recording:
    """A replicate test recording under the name of the experiment it is scored for (the speed
    experiment's trials are simulated with the BigANT-like fit)."""
    return Recording(rec.entry | {"experiment": exp}, rec.kin, rec.truth, rec.truth_v_body)


def _score(
    pipes: Mapping[str, MotilityPipeline],
    predictions: Mapping[str, Sequence[TrialPrediction]],
    chosen: Mapping[str, dict],
    train: Sequence[Recording],
    recs: Sequence[Recording],
    n_boot: int,
    tspec: Mapping[str, Any],
) -> dict[str, Any]:
    """Loss rows of every model ({row: predictions of `recs`}) and reference on one replicate test set,
    and the contrasts' intervals."""
    rows: dict[str, dict] = {}
    per_trial: dict[str, list[np.ndarray]] = {}
    first: list[TrialPrediction] | None = None
    for model in pipes:
        preds = predictions[model]
        rows[model] = _prediction_row(preds, recs) | {"config": chosen[model]["config"]}
        per_trial[model] = [q.disp_pred for q in preds]
        first = first or list(preds)
    assert first is not None
    truth = [q.disp_true for q in first]
    lengths = np.cumsum([len(t) for t in truth])[:-1]
    p0 = next(iter(pipes.values()))
    for name, reference in REFERENCES.items():
        pred = reference(p0, train, recs, first)
        if pred is not None:
            rows[name] = _loss_row(pred, np.concatenate(truth)) | {"config": REFERENCE_LABELS[name]}
            per_trial[name] = np.split(pred, lengths)
    contrasts = {}
    for name, (a, b) in CONTRASTS.items():
        contrasts[name] = paired_bootstrap(stride_loss, per_trial[a], per_trial[b], truth, n_boot=n_boot) | {
            "a": a,
            "b": b,
            "rel": float(rows[a]["loss"] / rows[b]["loss"] - 1.0),
        }
    return {"conditions": [list(c) for c in _sets_of(tspec)], "rows": rows, "contrasts": contrasts}


def replicate_markdown(summary: Mapping[str, Any]) -> str:
    """One markdown table per replicate experiment: every row's loss, map error and configuration, then
    the contrasts (difference, 95 % interval, relative change)."""
    lines: list[str] = [
        f"Replicates: protocol seed {summary['protocol_seed']}, {summary['n']} fresh trials per "
        f"test condition, {summary['n_boot']} bootstrap resamples of trials."
    ]
    for exp, es in summary["experiments"].items():
        sets = list(es["test_sets"])
        counts = ", ".join(f"{ts}: {es['test_sets'][ts]['n_trials']} trials" for ts in sets)
        trained = conditions_label(es["robot"], es["train_conditions"])
        lines += [
            "",
            f"### {exp} (trained on {trained}; {counts})",
            "",
            "| model | config | " + " | ".join(f"{ts} loss | {ts} map error" for ts in sets) + " |",
            "|---|---|" + "---:|---:|" * len(sets),
        ]
        for m in es["test_sets"][sets[0]]["rows"]:
            cells = []
            for ts in sets:
                r = es["test_sets"][ts]["rows"][m]
                cells += [f"{r['loss']:.3f}", f"{r['map_error']:.3f}" if "map_error" in r else ""]
            lines.append(f"| {m} | {es['test_sets'][sets[0]]['rows'][m]['config']} | " + " | ".join(cells) + " |")
        lines += [
            "",
            "| contrast (loss a − b) | " + " | ".join(f"{ts}: diff [95 % CI] (rel)" for ts in sets) + " |",
            "|---|" + "---:|" * len(sets),
        ]
        for c in es["test_sets"][sets[0]]["contrasts"]:
            cells = [
                (lambda r: f"{r['diff']:+.3f} [{r['lo']:+.3f}, {r['hi']:+.3f}] ({100 * r['rel']:+.0f} %)")(
                    es["test_sets"][ts]["contrasts"][c]
                )
                for ts in sets
            ]
            lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
