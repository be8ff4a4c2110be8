"""The paper's two extrapolation experiments on `recordings/` (manifest-driven), with reference rows.

For each experiment (BigANT-like: train s = 0.5, test 0.25 / 0.75; Multipod-like: train Δφ ∈
{1.05, 1.1, 1.15}π, test the lower and higher groups) every model is fitted on the training trials and
evaluated per stride on each test set (loss, residual RMS per coordinate, stride count) and per frame
(motility-map error: one-step v_b from observed inputs vs the true v_b of the `.truth.npz`). Every row
carries `config`, the model's real configuration (`model_config`). Reference rows
(`references.REFERENCES`): the fair `train_mean` (training mean stride) and `ridge` (per-stride ridge),
and the test-data ones `mean` (each test stride predicted as the test set's mean displacement, loss 3/√2)
and `oracle` (the true v_b, expressed in the measured body frame, integrated over each stride vs the
measured displacement: the measurement-noise floor).

Variants come from the protocol (`protocol.VARIANTS`, `protocol.CHOSEN`, read from `variants.json`).
`select=True` fits each candidate variant on a validation split of the *training* conditions only
(BigANT: one training trial predicts the other, both ways; Multipod: train on two training conditions,
validate on the third outer one, both ways) and keeps the variant with the lowest validation loss. Test
trials are never looked at before the final fit.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..config import DEFAULT_COMPONENTS, DEFAULT_MAX_ITER, MIXTURES, MODEL_NAMES, QUICK
from ..errors import MocapFormatError, ModelError
from ..evaluate import COORDS, cross_fitted_calibration, interval_coverage, residual_rms, stride_loss
from ..pipeline import MotilityPipeline, TrialPrediction
from .protocol import PROTOCOL, Protocol, Variant, load_protocol, parse_variants
from .recordings import Recording, load_manifest, load_recordings
from .references import REFERENCE_LABELS, REFERENCES

#: the rows `agbr evaluate` fits by default: the four families and the paper's own GBR (branching, TLS)
DEFAULT_MODELS: tuple[str, ...] = (*MODEL_NAMES, "gbr:paper")


def model_config(family: str, pipeline: Mapping[str, Any], params: Mapping[str, Any]) -> str:
    """A model's real configuration in one line, from its pipeline options and fitted parameters: for
    GBR / A-GBR the weights (branching or classic GMR), slope, K and scaling; for A-GBR the augmentation
    (extrapolate mode, β or the symmetry mode's β range, refit K); the shape dimensions when set."""
    parts = []
    if family in MIXTURES:
        parts += [
            "branching" if params.get("branching", True) else "classic GMR",
            f"slope {params.get('slope', '?')}",
            f"K={params.get('n_components', '?')}",
        ]
        if params.get("scale") not in (None, "eiv") or pipeline.get("feature_scale"):
            parts.append(f"scale {pipeline.get('feature_scale') or params.get('scale')}")
    if family == "agbr":
        mode = params.get("extrapolate", "paper")
        if mode == "symmetry":
            lo, hi = params.get("beta_range", ("?", "?"))
            aug = f"aug symmetry β {lo}–{hi} α={params.get('alpha', 1.0)}"
        else:
            aug = f"aug {mode} β={params.get('beta', 1.2)}"
        if params.get("refit_components"):
            aug += f" refit K={params['refit_components']}"
        if params.get("warm_start") is False:
            aug += " cold"
        parts.append(aug)
    if family == "phase":
        parts.append(f"harmonics {params.get('n_harmonics', '?')}")
    if family == "geometric":
        parts.append(f"bins {params.get('n_bins', '?')}, harmonics {params.get('n_harmonics', '?')}")
    if pipeline.get("shape_dims"):
        parts.append(f"d={pipeline['shape_dims']}")
    return ", ".join(parts)


@dataclass
class TrialResult:
    """One test trial of one experiment: its manifest `entry` (identity: `entry["file"]`, also `name`),
    the true v_b (T, 3) in the measured body frame (None without ground truth) and every model's
    prediction {model: TrialPrediction}."""

    entry: dict[str, Any]
    truth_v_body: np.ndarray | None
    predictions: dict[str, TrialPrediction] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return str(self.entry["file"])


@dataclass
class ExperimentResult:
    """What `run_experiments` returns.

    summary: the JSON-able summary; recordings: the recordings folder; pipelines {(experiment, model):
    fitted MotilityPipeline}; test_sets {(experiment, test set): [TrialResult per test trial, manifest
    order]}; examples {name: figure data} of the illustrative examples asked for (`EXAMPLES`).
    """

    summary: dict[str, Any]
    recordings: Path | None = None
    pipelines: dict[tuple[str, str], MotilityPipeline] = field(default_factory=dict)
    test_sets: dict[tuple[str, str], list[TrialResult]] = field(default_factory=dict)
    examples: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def predictions(self) -> dict[tuple[str, str, str], list[TrialPrediction]]:
        """{(experiment, test set, model): [TrialPrediction per test trial]}, in `test_sets` order."""
        out: dict[tuple[str, str, str], list[TrialPrediction]] = {}
        for (exp, ts), trials in self.test_sets.items():
            for model in trials[0].predictions if trials else ():
                out[(exp, ts, model)] = [t.predictions[model] for t in trials]
        return out


def _branching_example() -> dict[str, Any]:
    from .branching import branching_example

    return branching_example()


#: illustrative examples `run_experiments(examples=...)` can add: name → function returning figure data
EXAMPLES: dict[str, Callable[[], dict[str, Any]]] = {"branching": _branching_example}


def _condition(entry: dict) -> float:
    c = entry["conditions"]
    return float(c.get("steer", c.get("phase_offset", 0.0)))


def _make(
    model: str, variant: Variant, quick: bool, n_components: int | None, random_state: int | None = None
) -> MotilityPipeline:
    params, opts = dict(variant.params), dict(variant.pipeline)
    if random_state is not None:
        params["random_state"] = random_state
    if quick:
        opts.setdefault("train_every", QUICK["train_every"])
    if model in MIXTURES:
        params["n_components"] = n_components or (
            QUICK["n_components"] if quick else params.get("n_components", DEFAULT_COMPONENTS)
        )
        params.setdefault("max_iter", QUICK["max_iter"] if quick else DEFAULT_MAX_ITER)
    try:
        return MotilityPipeline(model, model_params=params, name=model, **opts)
    except (TypeError, ModelError) as exc:  # an option or parameter the pipeline or model does not take
        raise ModelError(f"variant {model}:{variant.label}: {exc}") from None


def _evaluate(p: MotilityPipeline, recs: Sequence[Recording]) -> tuple[dict, list[TrialPrediction]]:
    preds = [p.predict_trial(feats=p.features_from(r.kin)) for r in recs]
    return _prediction_row(preds, recs), preds


def _prediction_row(preds: Sequence[TrialPrediction], recs: Sequence[Recording]) -> dict:
    """The loss row of one model's predictions of `recs` (loss, residual RMS, strides, map error, guard)."""
    row = _loss_row(np.concatenate([q.disp_pred for q in preds]), np.concatenate([q.disp_true for q in preds]))
    if all(r.truth_v_body is not None for r in recs):
        v1 = np.concatenate([q.v_onestep for q in preds])
        tv = np.concatenate([r.truth_v_body for r in recs])
        ok = np.isfinite(v1).all(axis=1) & np.isfinite(tv).all(axis=1)
        map_err = np.sqrt(np.mean((v1[ok] - tv[ok]) ** 2, axis=0)) / tv[ok].std(axis=0)
        row["map_error"] = float(map_err.mean())
        row.update({f"map_error_{c}": float(m) for c, m in zip(COORDS, map_err)})
    fired = [q.guard_fired for q in preds if q.guard_fired is not None]
    inside = [np.isfinite(q.v_rollout).all(axis=1) for q in preds if q.guard_fired is not None]
    if fired:
        row["guard_rate"] = float(np.concatenate(fired)[np.concatenate(inside)].mean())
    if all(q.disp_cov is not None for q in preds):
        row |= coverage_row(*(np.concatenate(a) for a in zip(*((q.disp_pred, q.disp_cov, q.disp_true) for q in preds))))
    return row


def coverage_row(pred: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> dict[str, float | None]:
    """`coverage_<level %>_<coord>`: the fraction of strides whose true displacement lies in the central
    50 % and 90 % intervals of pred (S, 3) ± σ from cov (S, 3, 3) (`evaluate.interval_coverage`); None
    when no stride has a finite interval."""
    return _coverage_keys(interval_coverage(pred, cov, truth), "coverage")


def _coverage_keys(coverage: Mapping[float, np.ndarray], prefix: str) -> dict[str, float | None]:
    return {
        f"{prefix}_{round(100 * level)}_{c}": float(v) if np.isfinite(v) else None
        for level, vals in coverage.items()
        for c, v in zip(COORDS, vals)
    }


def _loss_row(pred: np.ndarray, truth: np.ndarray) -> dict:
    ok = np.isfinite(pred).all(axis=1) & np.isfinite(truth).all(axis=1)
    rms = residual_rms(pred, truth) if ok.any() else np.full(3, np.nan)
    return {
        "loss": stride_loss(pred, truth),
        **{f"rms_{c}": float(r) for c, r in zip(COORDS, rms)},
        "n_strides": int(ok.sum()),
    }


def _folds(recs: Sequence[Recording]) -> list[tuple[list[Recording], list[Recording]]]:
    """Validation folds inside the training trials: with one training condition, each trial predicts
    the others; with several, the outermost conditions are held out in turn (extrapolation-like)."""
    conds = sorted({_condition(r.entry) for r in recs})
    if len(conds) == 1:
        return [([r for r in recs if r is not v], [v]) for v in recs] if len(recs) > 1 else []
    return [
        ([r for r in recs if _condition(r.entry) != c], [r for r in recs if _condition(r.entry) == c])
        for c in (conds[0], conds[-1])
    ]


#: this process's recordings of the experiments tasks read last: cache key → {file: Recording}
_RECORDINGS: dict[tuple, dict[str, Recording]] = {}
#: experiments kept in `_RECORDINGS` (a selection reads one experiment at a time)
_RECORDINGS_KEPT = 2


def experiment_recordings(
    recordings_dir: str | Path, experiment: str, body: Mapping[str, Any] | None = None
) -> dict[str, Recording]:
    """Every recording of `experiment` in `recordings_dir` {file: Recording} in manifest order, kinematics
    with one body layout fitted on its training entries (`load_recordings`). Read once per process and
    kept: the batch tasks of `run_experiments` (one per variant × seed × fold) read their trials from the
    paths themselves, so a worker reads an experiment once, whatever backend it runs on."""
    root = Path(recordings_dir)
    entries = [e for e in load_manifest(root) if e["experiment"] == experiment]
    if not entries:
        raise MocapFormatError(root / "manifest.json", f"no entries for experiment {experiment!r}")
    try:
        stamp = (root / "manifest.json").stat().st_mtime_ns
    except OSError:  # load_manifest read it a moment ago
        stamp = 0
    key = (str(root.resolve()), stamp, experiment, json.dumps(dict(body or {}), sort_keys=True, default=str))
    if key not in _RECORDINGS:
        frontend = MotilityPipeline("phase", **dict(body or {}))
        recs = load_recordings(root, entries, frontend)
        while len(_RECORDINGS) >= _RECORDINGS_KEPT:
            _RECORDINGS.pop(next(iter(_RECORDINGS)))
        _RECORDINGS[key] = {r.name: r for r in recs}
    return _RECORDINGS[key]


@dataclass(frozen=True)
class Fit:
    """What one batch task fits: `variant` of `family` (`random_state` None: the variant's own) on trials
    of `experiment`, which the task reads from `recordings_dir` itself (`body`: a real experiment's marker
    rules), with the run's `quick` and `n_components`. The run makes one with the family unset and each
    task's from it (`of`)."""

    recordings_dir: str
    experiment: str
    body: Mapping[str, Any] | None
    quick: bool
    n_components: int | None
    family: str = ""
    variant: Variant | None = None
    random_state: int | None = None

    def of(self, family: str, variant: Variant, random_state: int | None = None) -> Fit:
        return replace(self, family=family, variant=variant, random_state=random_state)

    def on(self, files: Sequence[str]) -> tuple[dict[str, Recording], MotilityPipeline]:
        """The recordings of the experiment (read once by this process) and the pipeline fitted on the
        trials `files`."""
        recs = experiment_recordings(self.recordings_dir, self.experiment, self.body)
        p = _make(self.family, self.variant, self.quick, self.n_components, random_state=self.random_state)
        return recs, p.fit(None, kins=[recs[f].kin for f in files])


def validation_task(fit: Fit, fit_files: Sequence[str], val_files: Sequence[str]) -> float:
    """One selection task: `fit` on the training trials `fit_files` and its per-stride loss on
    `val_files`."""
    recs, p = fit.on(fit_files)
    return float(_evaluate(p, [recs[f] for f in val_files])[0]["loss"])


def seed_task(fit: Fit, train_files: Sequence[str], test_files: Mapping[str, Sequence[str]]) -> dict[str, float]:
    """One `seeds` task: `fit` (the chosen variant with another random_state) on the training trials, and
    its loss on each test set {test set: loss}."""
    recs, p = fit.on(train_files)
    return {ts: float(_evaluate(p, [recs[f] for f in files])[0]["loss"]) for ts, files in test_files.items()}


def held_out_task(
    fit: Fit, fit_files: Sequence[str], val_files: Sequence[str]
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """One held-out fold: `fit` on `fit_files` and its stride displacements on `val_files`, (predicted
    (S, 3), their covariance (S, 3, 3) or None, true (S, 3))."""
    recs, p = fit.on(fit_files)
    preds = [p.predict_trial(feats=p.features_from(recs[f].kin)) for f in val_files]
    covs = [q.disp_cov for q in preds]
    return (
        np.concatenate([q.disp_pred for q in preds]),
        None if any(c is None for c in covs) else np.concatenate(covs),
        np.concatenate([q.disp_true for q in preds]),
    )


def run_tasks(
    backend, fn: Callable, jobs: Sequence[tuple], what: str, done: Callable[[int, Any], None] | None = None
) -> list[Any]:
    """fn(*job) for every job, results in job order: in this process without a backend (an error is
    raised as it is), else on `backend` (`agbr_rerun.batch`; a task that failed there is a ModelError
    naming it). `done(i, result)` is called as job i completes."""
    from ..batch import TaskFailure

    out: list[Any] = [None] * len(jobs)
    results = ((i, fn(*job)) for i, job in enumerate(jobs)) if backend is None else backend.map_unordered(fn, jobs)
    for i, result in results:
        if isinstance(result, TaskFailure):
            raise ModelError(f"{what} task {i + 1} of {len(jobs)} failed: {result.reason}")
        out[i] = result
        if done is not None:
            done(i, result)
    return out


def _variant_table(protocol: Protocol, variants: Mapping | None) -> tuple[dict[str, list[Variant]], set[str]]:
    """The candidates per family: the protocol's, with the families in `variants` replaced; and the
    replaced families (they start from their first variant, not the protocol's choice)."""
    if not variants:
        return protocol.variants, set()
    try:
        given = parse_variants(variants, "variants")
    except (TypeError, ValueError) as exc:
        raise ModelError(str(exc)) from None
    return {**protocol.variants, **given}, set(given)


def _check_models(models: Sequence[str], table: Mapping[str, list[Variant]]) -> None:
    """`models` are families or "family:variant" rows of one fixed variant (e.g. "agbr:paper")."""
    unknown = set()
    for m in models:
        family, sep, label = m.partition(":")
        if family not in MODEL_NAMES or (sep and label not in {v.label for v in table.get(family, [])}):
            unknown.add(m)
    if unknown or not models:
        raise ModelError(
            f"unknown models {sorted(unknown)}; choose from {MODEL_NAMES} "
            "(or FAMILY:VARIANT with a variant label of the protocol)"
        )


def run_experiments(
    recordings_dir: str | Path = "recordings",
    models: Sequence[str] = MODEL_NAMES,
    quick: bool = False,
    *,
    experiments: Sequence[str] | None = None,
    select: bool = False,
    variants: Mapping[str, Sequence] | None = None,
    n_components: int | None = None,
    seeds: int = 1,
    select_seeds: int = 3,
    protocol: Protocol | str | Path | None = None,
    examples: Sequence[str] = (),
    body: Mapping[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
    backend=None,
    held_out: bool = False,
) -> ExperimentResult:
    """Run the paper's experiments on the manifest in `recordings_dir` (see module docstring).

    models: families ("phase", "geometric", "gbr", "agbr"), or "family:variant" for a row of one fixed
    variant that is never selected (e.g. "agbr:paper").
    quick: K = 20 components, every 6th frame, fewer EM iterations and, with `select`, only the first
    two variants.
    select=False uses the protocol's choice for the experiment (`CHOSEN`), else each family's first variant.
    select: choose each model's variant on the validation folds of the training trials.
    body: MotilityPipeline options naming the body and shape (`body`, `body_markers`, `markers`, `treadmill`,
    `up`); by default the rule of `markers.choose_body`.
    variants: {family: [Variant | (label, pipeline options, params) | data-file object, ...]} replacing
    those families' candidates; they then start from their first variant.
    seeds: refit each model that has a `random_state` (GBR, A-GBR) with random_state r₀ … r₀ + seeds − 1
    (r₀ its variant's, 0 by default) and add each test row's `seed_losses`, `loss_mean` and `loss_se`
    (standard error of the mean); `loss` stays r₀'s.
    select_seeds: with `select`, each candidate's validation loss is the mean over random_states
    r₀ … r₀ + select_seeds − 1 (models without a random_state are scored once).
    protocol: a `Protocol` or the path of an experiments data file (default: the shipped `variants.json`).
    examples: names in `EXAMPLES` whose figure data go to `ExperimentResult.examples`.
    backend: where the selection fits (one task per variant × random_state × fold, `validation_task`) and
    the extra seeds (one per model × seed, `seed_task`) and the held-out fits (`held_out_task`) run: an
    `agbr_rerun.batch` backend, or None for this process. Each task reads its trials from the recordings
    folder itself (`experiment_recordings`, once per worker process), so the folder must be visible to
    the workers; the results equal this
    process's. The final fits (r₀) and their test predictions run here.
    held_out: also predict every training trial from a fit on the other training trials (the chosen
    variants, r₀): each model's loss and interval coverage on those strides of the training conditions,
    raw and cross-fitted calibrated, go under the experiment's `held_out` {model: row} (the calibration
    the report draws), and the final model's stride intervals are calibrated with the scale fitted on all
    held-out strides (`set_disp_cov_scale`; saved with it). Test rows carry `coverage_50_x` …
    `coverage_90_theta` of their intervals in any case.
    """
    for name, value in (("seeds", seeds), ("select_seeds", select_seeds)):
        if not (isinstance(value, int) and value >= 1):
            raise ModelError(f"{name} must be a positive integer, got {value!r}")
    unknown_examples = sorted(set(examples) - set(EXAMPLES))
    if unknown_examples:
        raise ModelError(f"unknown examples {unknown_examples}; choose from {sorted(EXAMPLES)}")
    t0 = time.perf_counter()
    say = progress or (lambda msg: None)
    proto = protocol if isinstance(protocol, Protocol) else PROTOCOL if protocol is None else load_protocol(protocol)
    table, replaced = _variant_table(proto, variants)
    _check_models(models, table)
    root = Path(recordings_dir)
    entries = load_manifest(root)
    where = backend.task_path(root) if backend is not None else str(root)
    exps = experiments or sorted({e["experiment"] for e in entries})
    summary: dict[str, Any] = {
        "recordings": str(root),
        "quick": quick,
        "select": select,
        "seeds": seeds,
        "select_seeds": select_seeds,
        "experiments": {},
    }
    result = ExperimentResult(summary, recordings=root)
    for exp in exps:
        mine = [e for e in entries if e["experiment"] == exp]
        if not mine:
            raise MocapFormatError(root / "manifest.json", f"no entries for experiment {exp!r}")
        say(f"{exp}: reading {len(mine)} recordings")
        # the body and shape markers (and treadmill) of every trial's kinematics, shared by all models
        recs = list(experiment_recordings(root, exp, body).values())
        train = [r for r in recs if r.entry["split"] == "train"]
        tests: dict[str, list[Recording]] = {}
        for r in recs:
            if r.entry["split"] == "test":
                tests.setdefault(str(r.entry["test_set"]), []).append(r)
        if not train or not tests:
            raise MocapFormatError(root / "manifest.json", f"experiment {exp!r} needs train and test entries")
        es: dict[str, Any] = {
            "train": [r.name for r in train],
            "train_conditions": sorted({_condition(r.entry) for r in train}),
            "test_conditions": {k: sorted({_condition(r.entry) for r in v}) for k, v in tests.items()},
            "variants": {},
            "chosen": {},
            "test_sets": {k: {} for k in tests},
        }
        for ts, trecs in tests.items():
            result.test_sets[(exp, ts)] = [TrialResult(r.entry, r.truth_v_body) for r in trecs]
        folds = _folds(train)
        run = Fit(where, exp, dict(body) if body else None, quick, n_components)
        scores = (
            _selection_scores(models, table, proto, replaced, folds, select_seeds, run, backend, exp, say)
            if select
            else {}
        )
        reseed: list[tuple[str, Variant, int]] = []  # (model, variant, random_state) of the extra seeds
        used = {m: _choose(exp, m, table, proto, replaced, select, quick, scores, es) for m in models}
        scales: dict[str, np.ndarray] = {}
        if held_out and len(train) > 1:
            es["held_out"], scales = _held_out(train, models, used, run, backend, exp, say)
        for model in models:
            family = model.partition(":")[0]
            variant = used[model]
            t1 = time.perf_counter()
            p = _make(family, variant, quick, n_components).fit(None, kins=[r.kin for r in train])
            p.name = model
            if model in scales:  # intervals calibrated on the held-out strides of the training trials
                p.model.set_disp_cov_scale(scales[model])
            params = p.model.json_params()
            config = model_config(family, variant.pipeline, params)
            es["chosen"][model] = {
                "variant": variant.label,
                "config": config,
                "pipeline": dict(variant.pipeline),
                "params": params,
            }
            result.pipelines[(exp, model)] = p
            for ts, trecs in tests.items():
                row, preds = _evaluate(p, trecs)
                row["config"] = config
                es["test_sets"][ts][model] = row
                for tr, q in zip(result.test_sets[(exp, ts)], preds):
                    tr.predictions[model] = q
                say(
                    f"{exp}/{ts}/{model} ({variant.label}): loss {row['loss']:.3f}"
                    + (f", map error {row['map_error']:.3f}" if "map_error" in row else "")
                )
            r0 = params.get("random_state")
            if seeds > 1 and isinstance(r0, int):  # the spread over EM / augmentation seeds, test sets only
                reseed += [(model, variant, r0 + k) for k in range(1, seeds)]
            es["chosen"][model]["seconds"] = round(time.perf_counter() - t1, 2)
        if reseed:
            test_files = {ts: [r.name for r in trecs] for ts, trecs in tests.items()}
            jobs = [(run.of(m.partition(":")[0], v, rs), [r.name for r in train], test_files) for m, v, rs in reseed]
            extra = run_tasks(backend, seed_task, jobs, f"{exp} seeds")
            for model in dict.fromkeys(m for m, _, _ in reseed):
                mine_ = [loss for (m, _, _), loss in zip(reseed, extra) if m == model]
                for ts in tests:
                    row = es["test_sets"][ts][model]
                    losses = [row["loss"]] + [e[ts] for e in mine_]
                    row |= {
                        "seed_losses": losses,
                        "loss_mean": float(np.mean(losses)),
                        "loss_se": float(np.std(losses, ddof=1) / np.sqrt(seeds)),
                    }
                    say(f"{exp}/{ts}/{model}: loss over {seeds} seeds {row['loss_mean']:.3f} ± {row['loss_se']:.3f}")
        for model, row in es.get("held_out", {}).items():
            row["config"] = es["chosen"][model]["config"]
        for ts, trecs in tests.items():
            first = [tr.predictions[models[0]] for tr in result.test_sets[(exp, ts)]]
            truth = np.concatenate([q.disp_true for q in first])
            for name, reference in REFERENCES.items():
                pred = reference(result.pipelines[(exp, models[0])], train, trecs, first)
                if pred is not None:
                    es["test_sets"][ts][name] = _loss_row(pred, truth) | {"config": REFERENCE_LABELS[name]}
        summary["experiments"][exp] = es
    for name in examples:
        say(f"computing the {name} example")
        result.examples[name] = EXAMPLES[name]()
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    return result


def _held_out(train, models, used, run: Fit, backend, exp, say):
    """Each training trial predicted by each model's variant fitted on the other training trials
    (`held_out_task`): ({model: row with loss, n_strides, `raw_coverage_*` (as propagated), `coverage_*`
    (cross-fitted: each trial's intervals scaled by the scale fitted on the others) and `disp_cov_scale`},
    {model: scale (3,) fitted on every held-out stride})."""
    names = [r.name for r in train]
    jobs = [
        (run.of(m.partition(":")[0], used[m]), names[:i] + names[i + 1 :], [name])
        for m in models
        for i, name in enumerate(names)
    ]
    parts = run_tasks(backend, held_out_task, jobs, f"{exp} held-out")
    rows, scales = {}, {}
    for k, model in enumerate(models):
        folds = parts[k * len(names) : (k + 1) * len(names)]
        row = _loss_row(np.concatenate([f[0] for f in folds]), np.concatenate([f[2] for f in folds]))
        if all(f[1] is not None for f in folds):
            try:
                raw, cal, scale = cross_fitted_calibration(folds)
            except ModelError as exc:  # too few finite strides to calibrate: the raw intervals stand
                say(f"{exp}/held-out/{model}: not calibrated ({exc})")
            else:
                row |= _coverage_keys(raw, "raw_coverage") | _coverage_keys(cal, "coverage")
                row["disp_cov_scale"] = scale.tolist()
                scales[model] = scale
        rows[model] = row
        say(f"{exp}/held-out/{model}: loss {row['loss']:.3f}")
    return rows, scales


def _candidates(
    model: str, table: Mapping[str, list[Variant]], quick: bool, proto: Protocol, replaced: set[str]
) -> list[Variant]:
    """The variants selection scores for `model`: none for a fixed "family:variant" row; the family's
    variants without the protocol's fixed rows (`candidate: false`) unless the caller replaced the family."""
    family, _, fixed = model.partition(":")
    if fixed:
        return []
    cands = table[family] if family in replaced else proto.candidates(family)
    return cands[: QUICK["candidates"] if quick else None]


def _selection_scores(
    models: Sequence[str],
    table: Mapping[str, list[Variant]],
    proto: Protocol,
    replaced: set[str],
    folds,
    select_seeds: int,
    run: Fit,
    backend,
    exp: str,
    say,
) -> dict[str, dict[str, float]]:
    """{model: {label: mean validation loss}} of every candidate of every selected model, over `folds`
    and `select_seeds` random_states r₀ … of the mixtures (one for the others): one batch of
    `validation_task`s, one per model × variant × random_state × fold."""
    if not folds:
        return {}
    plan: list[tuple[str, str, int]] = []  # (model, label, task index of its first loss)
    jobs: list[tuple] = []
    for model in models:
        family = model.partition(":")[0]
        # a single candidate is scored too, for the record
        for v in _candidates(model, table, run.quick, proto, replaced):
            r0 = int(v.params.get("random_state", 0) or 0)
            states = [r0 + k for k in range(select_seeds)] if family in MIXTURES else [None]
            plan.append((model, v.label, len(jobs)))
            jobs += [
                (run.of(family, v, rs), [r.name for r in fit], [r.name for r in val])
                for rs in states
                for fit, val in folds
            ]
    ends = [start for _, _, start in plan[1:]] + [len(jobs)]
    owner = [k for k, (start, end) in enumerate(zip((st for _, _, st in plan), ends)) for _ in range(start, end)]
    left = [end - start for (_, _, start), end in zip(plan, ends)]
    losses: list[Any] = [None] * len(jobs)

    def done(i: int, loss: float) -> None:  # a candidate's score as soon as its last task is in
        losses[i] = loss
        k = owner[i]
        left[k] -= 1
        if not left[k]:
            model, label, start = plan[k]
            say(f"{exp}/{model}/{label}: validation loss {np.mean(losses[start : ends[k]]):.3f}")

    run_tasks(backend, validation_task, jobs, f"{exp} selection", done)
    out: dict[str, dict[str, float]] = {}
    for (model, label, start), end in zip(plan, ends):
        out.setdefault(model, {})[label] = float(np.mean(losses[start:end]))
    return out


def _choose(
    exp: str,
    model: str,
    table: Mapping[str, list[Variant]],
    proto: Protocol,
    replaced: set[str],
    select: bool,
    quick: bool,
    scores: Mapping[str, Mapping[str, float]],
    es: dict,
) -> Variant:
    """The variant `model` runs with: a fixed "family:variant"; else with `select` the candidate with the
    lowest mean validation loss in `scores` (`_selection_scores`; recorded in `es["variants"]`; the
    protocol's fixed rows are never candidates); else the protocol's choice for `exp`, or the family's
    first variant. Families in `replaced` come from the caller's `variants`: the protocol's choices and
    fixed rows do not apply to them."""
    family, _, fixed = model.partition(":")
    cands = table[family]
    if fixed:
        return next(v for v in cands if v.label == fixed)
    if not select:
        label = None if family in replaced else proto.chosen.get(exp, {}).get(family)
        return next((v for v in cands if v.label == label), cands[0])
    cands = _candidates(model, table, quick, proto, replaced)
    if model not in scores:  # no validation folds
        return cands[0]
    es["variants"][model] = dict(scores[model])
    finite = {k: s for k, s in scores[model].items() if np.isfinite(s)}
    best = min(finite, key=finite.get) if finite else cands[0].label
    return next(v for v in cands if v.label == best)


#: keys of an `agbr evaluate --config` file: keyword options of `run_experiments`
RUN_OPTIONS = (
    "models",
    "experiments",
    "quick",
    "select",
    "variants",
    "n_components",
    "seeds",
    "select_seeds",
    "protocol",
    "examples",
    "held_out",
)


def _names(v: Any) -> bool:
    return isinstance(v, list) and all(isinstance(x, str) for x in v)


def _count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 1


#: what each of `RUN_OPTIONS` must be, in a config file and as an override: (check, description)
_OPTION_CHECKS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "models": (_names, "a list of model names"),
    "experiments": (lambda v: v is None or _names(v), "a list of experiment names (or null: all)"),
    "quick": (lambda v: isinstance(v, bool), "true or false"),
    "select": (lambda v: isinstance(v, bool), "true or false"),
    "held_out": (lambda v: isinstance(v, bool), "true or false"),
    "variants": (lambda v: isinstance(v, dict), "an object of variant lists by family"),
    "n_components": (lambda v: v is None or _count(v), "a whole number of mixture components ≥ 1"),
    "seeds": (_count, "a whole number ≥ 1"),
    "select_seeds": (_count, "a whole number ≥ 1"),
    "protocol": (lambda v: v is None or isinstance(v, (str, Path, Protocol)), "a protocol file's path"),
    "examples": (_names, "a list of example names"),
}


def _check_option(key: str, value: Any, config: str | Path | None) -> None:
    ok, what = _OPTION_CHECKS[key]
    if not ok(list(value) if isinstance(value, tuple) else value):
        problem = f"{key} must be {what}, got {value!r}"
        if config is None:
            raise ValueError(problem)
        raise MocapFormatError(config, problem)


def run_options(config: str | Path | None = None, **overrides: Any) -> dict[str, Any]:
    """Keyword options for `run_experiments` from a JSON `config` file (an object with any of
    `RUN_OPTIONS`; MocapFormatError naming the file otherwise) with `overrides` on top: a None override
    is left out, and `quick` / `select` are on when either says so. `examples` defaults to the branching
    example, which the report draws from the evaluation file."""
    cfg: dict[str, Any] = {}
    if config is not None:
        try:
            cfg = json.loads(Path(config).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise MocapFormatError(config, f"cannot read the evaluation config ({exc})") from exc
        if not isinstance(cfg, dict):
            raise MocapFormatError(config, "an evaluation config must be a JSON object")
        unknown = sorted(set(cfg) - set(RUN_OPTIONS))
        if unknown:
            raise MocapFormatError(config, f"unknown keys {unknown}; allowed {list(RUN_OPTIONS)}")
        for key, value in cfg.items():
            _check_option(key, value, config)
        if "variants" in cfg:
            try:
                parse_variants(cfg["variants"], "variants")
            except (TypeError, ValueError) as exc:
                raise MocapFormatError(config, str(exc)) from None
    for key, value in overrides.items():
        if key in ("quick", "select"):
            cfg[key] = bool(value) or bool(cfg.get(key, False))
        elif value is not None:
            _check_option(key, value, None)
            cfg[key] = value
    cfg.setdefault("examples", ["branching"])
    return cfg
