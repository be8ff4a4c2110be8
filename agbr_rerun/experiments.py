"""The paper's two extrapolation experiments on `recordings/` (manifest-driven), with reference rows.

For each experiment (BigANT-like: train s = 0.5, test 0.25 / 0.75; Multipod-like: train Δφ ∈
{1.05, 1.1, 1.15}π, test the lower and higher groups) every model is fitted on the training trials and
evaluated per stride on each test set (loss, residual RMS per coordinate, stride count) and per frame
(motility-map error: one-step v_b from observed inputs vs the true v_b of the `.truth.npz`). Reference
rows: `mean` (each test stride predicted as the test set's mean displacement, loss 3/√2) and `oracle` (the
true v_b, expressed in the measured body frame, integrated over each stride vs the measured displacement:
the measurement-noise floor).

Meta-parameters: `select=True` fits each candidate variant on a validation split of the *training*
conditions only (BigANT: one training trial predicts the other, both ways; Multipod: train on two
training conditions, validate on the third outer one, both ways) and keeps the variant with the lowest
validation loss. Test trials are never looked at before the final fit.
"""
from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import DEFAULT_COMPONENTS, DEFAULT_MAX_ITER, MIXTURES, MODEL_NAMES, PAPER_RECIPE, QUICK
from .errors import MocapFormatError, ModelError
from .evaluate import COORDS, residual_rms, stride_displacements, stride_loss
from .kinematics import Kinematics
from .pipeline import MotilityPipeline, TrialPrediction
from .se2 import reexpress


# Candidate variants per model: (label, pipeline options, model parameters). "paper" is the paper's exact
# recipe (TLS over all directions, std scaling, no guard, K = 60). The mixture grid, all with the
# pipeline's EIV scaling: slope (conditional "cond" | rank-aware TLS "tls" | attenuation-corrected
# conditional "eivslope") × K × branching weights (the paper, with the default guard) or classic GMR
# weights, on 4 shape dimensions (PCA at 99 % capped at 4), 8 ("d8") or 12 ("d12", 99.9 %); A-GBR adds a
# few α, β, c settings. The grid grew in rounds (docs/validation.md says which and why); K = 20 and most
# K = 60 variants were dropped in round 4 (never chosen, the slowest to fit).
_SLOPES = (("conditional", "cond"), ("tls", "tls"), ("eiv", "eivslope"))
_DIMS = {"": {}, "-d8": {"shape_dims": 8}, "-d12": {"shape_dims": 12, "shape_variance": 0.999}}


def _grid(extra: dict) -> list[tuple[str, dict, dict]]:
    def v(slope, tag, K, branching, dims):
        return (f"{tag}-eiv-K{K}-{'branch' if branching else 'classic'}{dims}", {"feature_scale": "eiv", **_DIMS[dims]},
                {"slope": slope, "n_components": K, "branching": branching, **extra})

    out = [v(s, t, K, b, "") for s, t in _SLOPES for K in (10, 30) for b in (True, False)]
    out += [(f"{tag}-noise-K{DEFAULT_COMPONENTS}", {}, {"slope": slope, "scale": "noise", "n_components": DEFAULT_COMPONENTS,
                                                       **extra})
            for slope, tag in _SLOPES[:2]]
    out.append(("paper", {}, {**PAPER_RECIPE, "n_components": DEFAULT_COMPONENTS, **extra}))
    out += [v(s, t, K, False, d) for d in ("-d8", "-d12") for s, t in _SLOPES for K in (5, 10, 30)]
    out += [v("conditional", "cond", 10, True, "-d8"), v("conditional", "cond", 5, True, "-d12")]
    return out


VARIANTS: dict[str, list[tuple[str, dict, dict]]] = {
    "phase": [("default", {}, {"n_harmonics": 5})],
    "geometric": [("default", {}, {"n_bins": 20, "n_harmonics": 4}),
                  ("d8", {"shape_dims": 8}, {"n_bins": 20, "n_harmonics": 4}),
                  ("d12", {"shape_dims": 12, "shape_variance": 0.999}, {"n_bins": 20, "n_harmonics": 4})],
    "gbr": _grid({}),
    # the A-GBR refit is warm-started from the first mixture (the AGBR default), except "paper": the paper
    # recomputes the GBR, i.e. a fresh fit. Session 2 (docs/validation.md, "A-GBR augmentation study"):
    # cold refit, the two extrapolations that keep each component's linear relation ("all", "linear"), and
    # β = 1.5 ≈ 1.2/√0.7: members (m_k ≤ 1) spread only ~0.7 S_k, so β = 1.2 widens a component by ~1.0×;
    # refitK20: the refit (on ~1.6× the samples) with 20 components instead of the paper's same K
    "agbr": [(lb, o, p | ({"warm_start": False} if lb == "paper" else {})) for lb, o, p in _grid({})] + [
        (f"cond-eiv-K10-classic-d8-{tag}", {"feature_scale": "eiv", **_DIMS["-d8"]},
         {"slope": "conditional", "n_components": 10, "branching": False, **extra})
        for tag, extra in (("cold", {"warm_start": False}), ("all", {"extrapolate": "all"}),
                           ("linear", {"extrapolate": "linear"}),
                           ("linear-b1.5", {"extrapolate": "linear", "beta": 1.5}),
                           ("refitK20", {"refit_components": 20}),
                           ("linear-b1.5-refitK20", {"extrapolate": "linear", "beta": 1.5, "refit_components": 20}))] + [
        (f"cond-eiv-K{K}-classic-d12-{tag}", {"feature_scale": "eiv", **_DIMS["-d12"]},
         {"slope": "conditional", "n_components": K, "branching": False, "extrapolate": "linear", "beta": b})
        for K, tag, b in ((5, "linear", 1.2), (10, "linear", 1.2), (10, "linear-b1.5", 1.5))] + [
        (f"cond-eiv-K30-classic-a{a:g}-b{b:g}", {"feature_scale": "eiv"},
         {"slope": "conditional", "n_components": 30, "branching": False, "alpha": a, "beta": b})
        for a, b in ((2.0, 1.2), (1.0, 1.5), (1.0, 2.0))] + [
        (f"cond-eiv-K5-classic-d12-a{a:g}-b{b:g}-c{c}", {"feature_scale": "eiv", **_DIMS["-d12"]},
         {"slope": "conditional", "n_components": 5, "branching": False, "alpha": a, "beta": b, "c": c})
        for a, b, c in ((1.0, 1.5, 5), (1.0, 2.0, 5), (2.0, 1.2, 5), (1.0, 1.2, 10))],
}
# Variants chosen by `agbr evaluate --select` on the validation folds of the training trials (see
# docs/validation.md); used when select=False. Test trials played no part in the choice.
CHOSEN: dict[str, dict[str, str]] = {
    "bigant": {"geometric": "d8", "gbr": "cond-eiv-K10-classic-d8", "agbr": "cond-eiv-K10-classic-d8-refitK20"},
    "multipod": {"geometric": "d12", "gbr": "cond-eiv-K10-classic-d12", "agbr": "cond-eiv-K10-classic-d12-linear"},
}


@dataclass
class ExperimentResult:
    """Fitted pipelines {(experiment, model)}, predictions {(experiment, test_set, model)}: list per
    test trial, and the JSON-able `summary`."""

    summary: dict[str, Any]
    pipelines: dict[tuple[str, str], MotilityPipeline] = field(default_factory=dict)
    predictions: dict[tuple[str, str, str], list[TrialPrediction]] = field(default_factory=dict)

    def rows(self) -> list[dict[str, Any]]:
        """Flat loss-table rows: experiment, test_set, model, loss, rms_*, n_strides, map_error."""
        out = []
        for exp, e in self.summary["experiments"].items():
            for ts, models in e["test_sets"].items():
                for model, r in models.items():
                    out.append({"experiment": exp, "test_set": ts, "model": model, **r})
        return out


@dataclass
class _Rec:
    entry: dict
    kin: Kinematics
    truth: dict[str, np.ndarray]


def load_manifest(recordings_dir: str | Path) -> list[dict]:
    """Entries of `recordings_dir/manifest.json` (MocapFormatError when missing or malformed)."""
    path = Path(recordings_dir) / "manifest.json"
    try:
        entries = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise MocapFormatError(path, f"cannot read the recordings manifest ({exc})") from exc
    need = {"file", "truth", "split", "experiment", "test_set", "conditions"}
    for i, e in enumerate(entries if isinstance(entries, list) else [None]):
        if not isinstance(e, dict) or need - set(e):
            raise MocapFormatError(path, f"entry {i} lacks {sorted(need - set(e or {}))}")
    return entries


def _load_truth(path: Path) -> dict[str, np.ndarray]:
    from .synth.truth import GroundTruth

    truth = GroundTruth.load(path)
    return {k: getattr(truth, k) for k in ("v_body", "pose", "phase", "stride_starts")}


def _read(root: Path, entry: dict):
    from . import read_trial

    trial = read_trial(root / entry["file"])
    if entry.get("bodies_file"):  # the 6D export of the same take: the body frame comes from it
        trial.bodies = read_trial(root / entry["bodies_file"]).bodies
    return trial


def _load_all(root: Path, entries: list[dict], frontend: MotilityPipeline) -> list[_Rec]:
    """Read trials and truth; kinematics with one body layout fitted on the training trials."""
    trials = [_read(root, e) for e in entries]
    frontend.fit_layout([t for t, e in zip(trials, entries) if e["split"] == "train"])
    return [_Rec(e, frontend.kinematics(t), _load_truth(root / e["truth"])) for t, e in zip(trials, entries)]


def _condition(entry: dict) -> float:
    c = entry["conditions"]
    return float(c.get("steer", c.get("phase_offset", 0.0)))


def _make(model: str, opts: dict, params: dict, quick: bool, n_components: int | None) -> MotilityPipeline:
    params, opts = dict(params), dict(opts)
    if quick:
        opts.setdefault("train_every", QUICK["train_every"])
    if model in MIXTURES:
        params["n_components"] = n_components or (QUICK["n_components"] if quick else
                                                  params.get("n_components", DEFAULT_COMPONENTS))
        params.setdefault("max_iter", QUICK["max_iter"] if quick else DEFAULT_MAX_ITER)
    return MotilityPipeline(model, model_params=params, name=model, **opts)


def _evaluate(p: MotilityPipeline, recs: Sequence[_Rec]) -> tuple[dict, list[TrialPrediction]]:
    preds = [p.predict_trial(feats=p.features_from(r.kin)) for r in recs]
    dp = np.concatenate([q.disp_pred for q in preds])
    dt = np.concatenate([q.disp_true for q in preds])
    v1 = np.concatenate([q.v_onestep for q in preds])
    tv = np.concatenate([oracle_velocity(r.kin, r.truth) for r in recs])
    ok = np.isfinite(v1).all(axis=1) & np.isfinite(tv).all(axis=1)
    map_err = np.sqrt(np.mean((v1[ok] - tv[ok]) ** 2, axis=0)) / tv[ok].std(axis=0)
    fired = [q.guard_fired for q in preds if q.guard_fired is not None]
    inside = [np.isfinite(q.v_rollout).all(axis=1) for q in preds if q.guard_fired is not None]
    row = _loss_row(dp, dt)
    row.update({"map_error": float(map_err.mean()), **{f"map_error_{c}": float(m) for c, m in zip(COORDS, map_err)}})
    if fired:
        row["guard_rate"] = float(np.concatenate(fired)[np.concatenate(inside)].mean())
    return row, preds


def _loss_row(pred: np.ndarray, truth: np.ndarray) -> dict:
    ok = np.isfinite(pred).all(axis=1) & np.isfinite(truth).all(axis=1)
    rms = residual_rms(pred, truth) if ok.any() else np.full(3, np.nan)
    return {"loss": stride_loss(pred, truth), **{f"rms_{c}": float(r) for c, r in zip(COORDS, rms)},
            "n_strides": int(ok.sum())}


def _references(recs: Sequence[_Rec], preds: Sequence[TrialPrediction]) -> dict[str, dict]:
    dt = np.concatenate([q.disp_true for q in preds])
    ok = np.isfinite(dt).all(axis=1)
    mean = np.where(ok[:, None], np.nanmean(dt, axis=0), np.nan)
    orc = []
    for r, q in zip(recs, preds):
        d = stride_displacements(oracle_velocity(r.kin, r.truth), q.stride_starts, 1.0 / r.kin.rate)
        d[~q.stride_valid] = np.nan
        orc.append(d)
    return {"mean": _loss_row(mean, dt), "oracle": _loss_row(np.concatenate(orc), dt)}


def oracle_velocity(kin: Kinematics, truth: dict[str, np.ndarray]) -> np.ndarray:
    """True v_b (T, 3) expressed in the measured body frame. A marker-based frame sits at a fixed rigid
    offset from the simulator's body frame (origin at the markers' centroid, x along the training
    travel); the offset is fitted on the trial's own truth pose (`se2.reexpress`), so the
    oracle measures the noise floor and not the choice of frame."""
    if "pose" not in truth:
        return truth["v_body"]
    return reexpress(truth["v_body"], truth["pose"], kin.pose)


def _folds(recs: Sequence[_Rec]) -> list[tuple[list[_Rec], list[_Rec]]]:
    """Validation folds inside the training trials: with one training condition, each trial predicts
    the others; with several, the outermost conditions are held out in turn (extrapolation-like)."""
    conds = sorted({_condition(r.entry) for r in recs})
    if len(conds) == 1:
        return [([r for r in recs if r is not v], [v]) for v in recs] if len(recs) > 1 else []
    return [([r for r in recs if _condition(r.entry) != c], [r for r in recs if _condition(r.entry) == c])
            for c in (conds[0], conds[-1])]


def run_experiments(
    recordings_dir: str | Path = "recordings",
    models: Sequence[str] = MODEL_NAMES,
    quick: bool = False,
    *,
    experiments: Sequence[str] | None = None,
    select: bool = False,
    variants: dict[str, list[tuple[str, dict, dict]]] | None = None,
    n_components: int | None = None,
    seeds: int = 1,
    progress: Callable[[str], None] | None = None,
) -> ExperimentResult:
    """Run the paper's experiments on the manifest in `recordings_dir` (see module docstring).

    quick: K = 20 components, every 6th frame, fewer EM iterations and, with `select`, only the first
    two variants.
    select=False uses `CHOSEN` (the recorded validation choice) or else each model's first variant.
    select: choose each model's variant on the validation folds of the training trials.
    variants: override `VARIANTS` ({model: [(label, pipeline options, model params), ...]}).
    seeds: refit each model that has a `random_state` (GBR, A-GBR) with random_state r₀ … r₀ + seeds − 1
    (r₀ its variant's, 0 by default) and add each test row's `seed_losses`, `loss_mean` and `loss_se`
    (standard error of the mean); `loss` stays r₀'s. Selection always uses r₀ only.
    """
    if not (isinstance(seeds, int) and seeds >= 1):
        raise ModelError(f"seeds must be a positive integer, got {seeds!r}")
    t0 = time.perf_counter()
    say = progress or (lambda msg: None)
    # "family:variant" (e.g. "agbr:paper") adds a row for one fixed variant, never selected
    unknown = {m for m in models if m.split(":")[0] not in MODEL_NAMES
               or (":" in m and m.split(":", 1)[1] not in {c[0] for c in (variants or VARIANTS)[m.split(":")[0]]})}
    if unknown or not models:
        raise ModelError(f"unknown models {sorted(unknown)}; choose from {MODEL_NAMES}")
    root = Path(recordings_dir)
    entries = load_manifest(root)
    frontend = MotilityPipeline("phase")
    table = variants or VARIANTS
    exps = experiments or sorted({e["experiment"] for e in entries})
    summary: dict[str, Any] = {"recordings": str(root), "quick": quick, "select": select, "seeds": seeds,
                               "experiments": {}}
    result = ExperimentResult(summary)
    for exp in exps:
        mine = [e for e in entries if e["experiment"] == exp]
        if not mine:
            raise MocapFormatError(root / "manifest.json", f"no entries for experiment {exp!r}")
        say(f"{exp}: reading {len(mine)} recordings")
        recs = _load_all(root, mine, frontend)
        train = [r for r in recs if r.entry["split"] == "train"]
        tests: dict[str, list[_Rec]] = {}
        for r in recs:
            if r.entry["split"] == "test":
                tests.setdefault(str(r.entry["test_set"]), []).append(r)
        if not train or not tests:
            raise MocapFormatError(root / "manifest.json", f"experiment {exp!r} needs train and test entries")
        es: dict[str, Any] = {"train": [r.entry["file"] for r in train],
                              "train_conditions": sorted({_condition(r.entry) for r in train}),
                              "test_conditions": {k: sorted({_condition(r.entry) for r in v}) for k, v in tests.items()},
                              "variants": {}, "chosen": {}, "test_sets": {k: {} for k in tests}}
        folds = _folds(train)
        for model in models:
            family, _, fixed = model.partition(":")
            # without selection: the recorded validation choice, unless the caller gave its own variants
            default = fixed or (table[family][0][0] if variants else
                                CHOSEN.get(exp, {}).get(family, table[family][0][0]))
            cands = table[family][: (QUICK["candidates"] if quick else None)] if select and not fixed else [
                next((c for c in table[family] if c[0] == default), table[family][0])]
            if select and not fixed and folds:  # a single candidate is scored too, for the record
                scores = {}
                for label, opts, params in cands:
                    losses = []
                    for fit_recs, val_recs in folds:
                        p = _make(family, opts, params, quick, n_components).fit(None, kins=[r.kin for r in fit_recs])
                        losses.append(_evaluate(p, val_recs)[0]["loss"])
                    scores[label] = float(np.mean(losses))
                    say(f"{exp}/{model}/{label}: validation loss {scores[label]:.3f}")
                es["variants"][model] = scores
                finite = {k: v for k, v in scores.items() if np.isfinite(v)}
                best = min(finite, key=finite.get) if finite else cands[0][0]
            else:
                best = cands[0][0]
            label, opts, params = next(c for c in cands if c[0] == best)
            t1 = time.perf_counter()
            p = _make(family, opts, params, quick, n_components).fit(None, kins=[r.kin for r in train])
            p.name = model
            es["chosen"][model] = {"variant": label, "pipeline": opts, "params": p.model.get_params(deep=False)}
            for k, v in es["chosen"][model]["params"].items():
                if isinstance(v, np.ndarray):
                    es["chosen"][model]["params"][k] = v.tolist()
            result.pipelines[(exp, model)] = p
            for ts, trecs in tests.items():
                row, preds = _evaluate(p, trecs)
                es["test_sets"][ts][model] = row
                result.predictions[(exp, ts, model)] = preds
                say(f"{exp}/{ts}/{model} ({label}): loss {row['loss']:.3f}, map error {row['map_error']:.3f}")
            r0 = es["chosen"][model]["params"].get("random_state")
            if seeds > 1 and isinstance(r0, int):  # the spread over EM / augmentation seeds, test sets only
                extra = [_make(family, opts, {**params, "random_state": r0 + k}, quick, n_components)
                         .fit(None, kins=[r.kin for r in train]) for k in range(1, seeds)]
                for ts, trecs in tests.items():
                    row = es["test_sets"][ts][model]
                    losses = [row["loss"]] + [_evaluate(q, trecs)[0]["loss"] for q in extra]
                    row |= {"seed_losses": losses, "loss_mean": float(np.mean(losses)),
                            "loss_se": float(np.std(losses, ddof=1) / np.sqrt(seeds))}
                    say(f"{exp}/{ts}/{model}: loss over {seeds} seeds {row['loss_mean']:.3f} ± {row['loss_se']:.3f}")
            es["chosen"][model]["seconds"] = round(time.perf_counter() - t1, 2)
        for ts, trecs in tests.items():
            # every model shares the same shape basis, phase and strides (same training trials)
            es["test_sets"][ts].update(_references(trecs, result.predictions[(exp, ts, models[0])]))
        summary["experiments"][exp] = es
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    return result


def _table(summary: dict) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the loss table (a seeds column when the summary has one)."""
    seeds = summary.get("seeds", 1)
    head = ["experiment", "test set", "model", "loss"] + ([f"loss, {seeds} seeds"] if seeds > 1 else []) + \
        ["rms x (m)", "rms y (m)", "rms θ (rad)", "strides", "map error"]
    rows = []
    for exp, e in summary["experiments"].items():
        for ts, models in e["test_sets"].items():
            for model, r in models.items():
                spread = ([f"{r['loss_mean']:.3f} ± {r['loss_se']:.3f}" if "loss_mean" in r else ""]
                          if seeds > 1 else [])
                rows.append([exp, ts, model, f"{r['loss']:.3f}"] + spread +
                            [f"{r['rms_x']:.4f}", f"{r['rms_y']:.4f}", f"{r['rms_theta']:.4f}", str(r["n_strides"]),
                             f"{r['map_error']:.3f}" if "map_error" in r else ""])
    return head, rows


def markdown_table(summary: dict) -> str:
    """The loss table as GitHub markdown (one row per experiment, test set and model)."""
    head, rows = _table(summary)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 3 + "---:|" * (len(head) - 3)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def rich_table(summary: dict):
    """The loss table as a `rich.table.Table`."""
    from rich.table import Table

    head, rows = _table(summary)
    t = Table(title="Per-stride loss (0 perfect, 2.12 = mean, 3 = random permutation)")
    for i, col in enumerate(head):
        t.add_column(col, justify="left" if i < 3 else "right")
    for r in rows:
        t.add_row(*r)
    return t
