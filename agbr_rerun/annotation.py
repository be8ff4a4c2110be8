"""Annotate a trial with fitted models: per-frame and per-stride polars tables, branch weights, a markdown
summary, and the Rerun recording of it all (`Annotation.save_rrd` / `Annotation.log_to`)."""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import polars as pl
import polars.selectors as cs
from scipy.stats import entropy

from .errors import AgbrError, ModelError
from .evaluate import COORDS, loss_table
from .rrd import writer as ro
from .rrd.summary import summary_markdown
from .trial import Trial

if TYPE_CHECKING:
    import rerun as rr

    from .batch import Backend
    from .pipeline import MotilityPipeline, TrialPrediction


@dataclass
class Annotation:
    """One trial annotated by one or more models.

    frames:  one row per frame: frame, time (s), measured pose x, y (m), theta (rad), measured v_b
             vx, vy (m/s), omega (rad/s), phase (rad), stride (index or null); per model `<m>_vx`, ...
             (free-running rollout), `<m>_onestep_vx`, ..., and for branching models `<m>_dominant`,
             `<m>_entropy` (nats), `<m>_guard`.
    strides: one row per stride and model: model, stride, start_frame, end_frame (exclusive), t_start,
             t_end (s), true_{x,y,theta}, pred_{x,y,theta}, res_{x,y,theta} (prediction − truth) in the
             stride-start frame (m, rad), null for a stride that spans a gap; valid (bool).
    weights: model name → (T, K) branch weights (rows sum to 1, NaN outside strides).
    losses:  one dict per model: model, loss, rms_x, rms_y, rms_theta, n_strides.
    """

    trial: Trial
    predictions: dict[str, TrialPrediction]
    frames: pl.DataFrame
    strides: pl.DataFrame
    weights: dict[str, np.ndarray]
    losses: list[dict[str, Any]]
    summary: str
    model_params: dict[str, dict[str, Any]] = field(default_factory=dict)

    def blueprint(self, prefix: str = ""):
        """The recording's default layout (rerun.blueprint.Blueprint)."""
        return ro.recording_blueprint(self.trial, self.predictions, prefix=prefix)

    def save_rrd(self, path: str | os.PathLike[str]) -> Path:
        """Write the annotated trial as one .rrd (atomic, deterministic, blueprint embedded)."""
        return ro.write_rrd(path, self.trial, self.predictions, summary=self.summary)

    def log_to(self, rec: rr.RecordingStream, *, prefix: str = "", send_blueprint: bool = True) -> None:
        """Log everything into an open recording (e.g. one connected to a live viewer)."""
        if send_blueprint:
            rec.send_blueprint(self.blueprint(prefix))
        ro.log_annotated_trial(rec, self.trial, self.predictions, summary=self.summary, prefix=prefix)


def annotate(
    trial: Trial,
    models: Sequence[MotilityPipeline | TrialPrediction | str | os.PathLike[str]] | Mapping[str, Any],
    *,
    model_params: Mapping[str, Mapping[str, Any]] | None = None,
) -> Annotation:
    """Predict `trial` with each model (fitted pipelines, saved model paths, or ready TrialPredictions)
    and tabulate the results. A mapping gives the models' display names; otherwise each prediction's
    `model_name` is used (repeated names get a `_2`, `_3`, ... suffix). `model_params` (name → dict)
    replaces the parameters shown in the summary (e.g. for ready predictions)."""
    items = list(models.items()) if isinstance(models, Mapping) else [(None, m) for m in models]
    if not items:
        raise ModelError("annotate needs at least one model")
    preds: dict[str, TrialPrediction] = {}
    params: dict[str, dict[str, Any]] = {}
    for name, m in items:
        if isinstance(m, (str, os.PathLike)):
            from .pipeline import load_model

            m = load_model(m)
        p = m.predict_trial(trial) if hasattr(m, "predict_trial") else m
        name = _unique(name or p.model_name, preds)
        preds[name] = p
        params[name] = dict((model_params or {}).get(name) or _params(m))
    strides = _strides_table(preds, 1.0 / trial.rate)
    losses = _losses(preds)
    weights = {n: np.asarray(p.weights) for n, p in preds.items() if p.weights is not None}
    return Annotation(
        trial, preds, _frames_table(preds), strides, weights, losses, summary_markdown(trial, losses, params), params
    )


def _unique(name: str, taken: Mapping[str, Any]) -> str:
    out, i = name, 1
    while out in taken:
        i += 1
        out = f"{name}_{i}"
    return out


def _params(model: Any) -> dict[str, Any]:
    """JSON-able constructor parameters of a pipeline (and of its model), when it exposes them."""
    out: dict[str, Any] = {}
    for obj, key in ((model, ""), (getattr(model, "model", None), "model.")):
        get = getattr(obj, "get_params", None)
        if callable(get):
            out.update(
                {key + k: v for k, v in get(deep=False).items() if isinstance(v, (str, int, float, bool, type(None)))}
            )
    return out


def _frame_strides(starts: np.ndarray, T: int) -> np.ndarray:
    """(T,) stride index of every frame, -1 outside strides."""
    idx = np.searchsorted(starts, np.arange(T), side="right") - 1
    idx[(np.arange(T) < starts[0]) | (np.arange(T) >= starts[-1])] = -1
    return idx


def _frames_table(preds: Mapping[str, TrialPrediction]) -> pl.DataFrame:
    first = next(iter(preds.values()))
    T = len(first.times)
    starts = np.asarray(first.stride_starts, np.int64)
    stride = _frame_strides(starts, T) if len(starts) > 1 else np.full(T, -1)
    cols: dict[str, Any] = {
        "frame": np.arange(T),
        "time": first.times,
        **{c: first.pose[:, j] for j, c in enumerate(COORDS)},
        **{c: first.v_body[:, j] for j, c in enumerate(ro.COORDS_V)},
        "phase": first.phase,
        "stride": pl.Series(stride).set(pl.Series(stride < 0), None),
    }
    for n, p in preds.items():
        for j, c in enumerate(ro.COORDS_V):
            cols[f"{n}_{c}"] = p.v_rollout[:, j]
            cols[f"{n}_onestep_{c}"] = p.v_onestep[:, j]
        if p.weights is not None:
            W = np.asarray(p.weights)
            ok = np.isfinite(W).all(axis=1)
            cols[f"{n}_dominant"] = pl.Series(np.where(ok, np.nan_to_num(W).argmax(1), -1)).set(pl.Series(~ok), None)
            ent = np.full(T, np.nan)
            ent[ok] = entropy(W[ok], axis=1)
            cols[f"{n}_entropy"] = ent
        if p.guard_fired is not None:
            cols[f"{n}_guard"] = np.asarray(p.guard_fired, bool)
    return pl.DataFrame(cols).with_columns(cs.float().fill_nan(None))


def _strides_table(preds: Mapping[str, TrialPrediction], dt: float) -> pl.DataFrame:
    parts = []
    for n, p in preds.items():
        s = np.asarray(p.stride_starts, np.int64)
        true, pred = np.asarray(p.disp_true, float), np.asarray(p.disp_pred, float)
        if len(s) < 2:
            continue
        if true.shape != (len(s) - 1, 3) or pred.shape != true.shape:
            raise ModelError(f"{n}: {len(s) - 1} strides but displacements {true.shape} / {pred.shape}")
        times = np.asarray(p.times)
        end_t = np.append(times, times[-1] + dt)  # a stride may end at the last frame (exclusive)
        parts.append(
            pl.DataFrame(
                {
                    "model": [n] * (len(s) - 1),
                    "stride": np.arange(len(s) - 1),
                    "start_frame": s[:-1],
                    "end_frame": s[1:],
                    "t_start": times[s[:-1]],
                    "t_end": end_t[s[1:]],
                    **{f"true_{c}": true[:, j] for j, c in enumerate(COORDS)},
                    **{f"pred_{c}": pred[:, j] for j, c in enumerate(COORDS)},
                    **{f"res_{c}": pred[:, j] - true[:, j] for j, c in enumerate(COORDS)},
                    "valid": np.ones(len(s) - 1, bool)
                    if getattr(p, "stride_valid", None) is None
                    else np.asarray(p.stride_valid, bool),
                }
            ).with_columns(cs.float().fill_nan(None))
        )
    schema_cols = [
        "model",
        "stride",
        "start_frame",
        "end_frame",
        "t_start",
        "t_end",
        *(f"{k}_{c}" for k in ("true", "pred", "res") for c in COORDS),
        "valid",
    ]
    return pl.concat(parts) if parts else pl.DataFrame({c: [] for c in schema_cols})


def _losses(preds: Mapping[str, TrialPrediction]) -> list[dict[str, Any]]:
    rows = loss_table(
        {
            ("trial", n): (np.asarray(p.disp_pred, float).reshape(-1, 3), np.asarray(p.disp_true, float).reshape(-1, 3))
            for n, p in preds.items()
        }
    )
    return [{k: v for k, v in r.items() if k != "set"} for r in rows]


def rrd_name(path: str | os.PathLike[str]) -> str:
    """`walk.tsv`, `walk.csv.gz`, `walk.mcap` → `walk.rrd`."""
    name = Path(path).name
    for suffix in (".csv.gz", ".tsv", ".csv", ".mcap", ".gz"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)] + ".rrd"
    return Path(name).stem + ".rrd"


def _unique_names(paths: Sequence[Path]) -> list[str]:
    """Output names: `walk.rrd`; when two inputs would share one, `<folder>_walk.rrd`, then
    `<folder>_walk.tsv.rrd` (a .tsv and a .mcap of one take)."""
    candidates = [(rrd_name(p), f"{p.parent.name}_{rrd_name(p)}", f"{p.parent.name}_{p.name}.rrd") for p in paths]
    names = [c[0] for c in candidates]
    for level in (1, 2):
        dup = {n for n in names if names.count(n) > 1}
        names = [c[level] if n in dup else n for n, c in zip(names, candidates)]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise AgbrError(f"several inputs would write the same recording: {dup}")
    return names


@dataclass(frozen=True)
class AnnotatedFile:
    """Outcome for one input of `annotate_files`: status "annotated", "skipped" (`resume` and the recording
    is newer than the input and the models) or "failed" (with the reason). `losses` as `Annotation.losses`;
    `annotation` only when the file was annotated in this process."""

    source: str
    output: str
    status: str
    reason: str = ""
    losses: tuple[dict[str, Any], ...] = ()
    seconds: float = 0.0
    annotation: Annotation | None = field(default=None, repr=False, compare=False)


@functools.lru_cache(maxsize=16)
def _load_cached(path: str, mtime_ns: int, size: int):
    from .pipeline import load_model

    return load_model(path)


def _models_for_task(models: tuple[tuple[str | None, Any], ...]):
    """The (name, model) pairs of a task as `annotate` takes them; model files are loaded once per process."""
    loaded = []
    for name, m in models:
        if isinstance(m, str):
            st = os.stat(m)
            m = _load_cached(m, st.st_mtime_ns, st.st_size)
        loaded.append((name, m))
    return dict(loaded) if any(n is not None for n, _ in loaded) else [m for _, m in loaded]


def annotate_task(
    path: str,
    rrd: str,
    models: tuple[tuple[str | None, Any], ...],
    keep: bool = False,
    live: Callable[[Trial], rr.RecordingStream] | None = None,
    read_options: dict | None = None,
) -> AnnotatedFile:
    """Annotate one recording and write its .rrd (the batch task, run by a worker). `models`: (display name
    or None, model file path or, in this process only, a model object) pairs. `keep`: return the Annotation."""
    import time

    from .readers import read_trial

    t0 = time.perf_counter()
    try:
        trial = read_trial(path, **(read_options or {}))
        ann = annotate(trial, _models_for_task(models))
        ann.save_rrd(rrd)
        if live is not None:
            rec = live(trial)
            ann.log_to(rec)
            rec.flush()
    except AgbrError as exc:
        return AnnotatedFile(path, rrd, "failed", str(exc), seconds=time.perf_counter() - t0)
    except OSError as exc:
        return AnnotatedFile(
            path, rrd, "failed", f"{exc.filename or path}: {exc.strerror or exc}", seconds=time.perf_counter() - t0
        )
    return AnnotatedFile(path, rrd, "annotated", "", tuple(ann.losses), time.perf_counter() - t0, ann if keep else None)


def _newer_than_all(output: Path, inputs: Sequence[str | os.PathLike[str]]) -> bool:
    try:
        mtime = output.stat().st_mtime_ns
        return all(os.stat(p).st_mtime_ns <= mtime for p in inputs)
    except OSError:
        return False


def annotate_files(
    paths: Sequence[str | os.PathLike[str]],
    models: Sequence[Any] | Mapping[str, Any],
    out_dir: str | os.PathLike[str],
    *,
    live: Callable[[Trial], rr.RecordingStream] | None = None,
    on_done: Callable[[AnnotatedFile], None] | None = None,
    backend: Backend | None = None,
    resume: bool = False,
    read_options: dict | None = None,
    model_files: Sequence[str | os.PathLike[str]] = (),
) -> list[AnnotatedFile]:
    """Annotate each recording file and write `<out_dir>/<name>.rrd` (one task per file on `backend`, by
    default this process); file names that repeat get their parent folder's name prefixed. A file that
    cannot be read or annotated is reported "failed" and the others go on.

    models:  fitted pipelines or saved model files (a mapping gives display names); on a backend with
             worker processes, model files only (each worker loads them once).
    live:    `live(trial)` may return a connected stream to also log into (this process only).
    on_done: called with each result as it completes (for progress).
    resume:  skip a file whose recording exists and is newer than the file and every model file (those
             given as `models`, and `model_files`: the files fitted pipelines were loaded from).
    Returns one AnnotatedFile per input, in input order (with the Annotation when annotated in this process);
    a repeat of an input (the same file under the same name) is "skipped".
    """
    from .atomic import remove_leftovers_of
    from .batch import InProcess, TaskFailure

    out = Path(out_dir)
    paths = [Path(p) for p in paths]
    # a file named twice under one name ("walk.tsv", "./walk.tsv") is annotated once; its repeats are
    # "skipped" (links of other names to one file are separate recordings)
    first: dict[tuple[str, str], int] = {}
    repeats = {i: first.setdefault((os.path.realpath(p), p.name), i) for i, p in enumerate(paths)}
    repeats = {i: k for i, k in repeats.items() if i != k}
    kept = [i for i in range(len(paths)) if i not in repeats]
    kept_names = dict(zip(kept, _unique_names([paths[i] for i in kept])))  # before any work: a collision is free
    names = [kept_names[repeats.get(i, i)] for i in range(len(paths))]
    backend = backend or InProcess()
    pairs = list(models.items()) if isinstance(models, Mapping) else [(None, m) for m in models]
    if not pairs:
        raise ModelError("annotate needs at least one model")
    files = [m for _, m in pairs if isinstance(m, (str, os.PathLike))]
    newer_than = [*files, *model_files]
    if not backend.in_process:
        if len(files) < len(pairs):
            raise ModelError("with worker processes the models must be given as saved model files (.npz)")
        if live is not None:
            raise AgbrError("streaming to a viewer needs the annotations in this process: not with worker processes")
    task_models = tuple((n, backend.task_path(m) if isinstance(m, (str, os.PathLike)) else m) for n, m in pairs)
    results: dict[int, AnnotatedFile] = {}

    def record(i: int, result: AnnotatedFile) -> None:
        results[i] = result
        if on_done is not None:
            on_done(result)

    todo = []
    for i, (p, n) in enumerate(zip(paths, names)):
        if i in repeats:
            record(i, AnnotatedFile(str(p), str(out / n), "skipped", f"the same file as {paths[repeats[i]]}"))
        elif resume and _newer_than_all(out / n, [p, *newer_than]):
            record(i, AnnotatedFile(str(p), str(out / n), "skipped", "up to date"))
        else:
            todo.append(i)
    tasks = [
        (
            backend.task_path(paths[i]),
            backend.task_path(out / names[i]),
            task_models,
            backend.in_process,
            live,
            read_options,
        )
        for i in todo
    ]
    try:
        for j, result in backend.map_unordered(annotate_task, tasks):
            i = todo[j]
            src, rrd = str(paths[i]), str(out / names[i])
            if isinstance(result, TaskFailure):
                result = AnnotatedFile(src, rrd, "failed", f"{src}: {result.reason}")
            else:
                result = dataclasses.replace(result, source=src, output=rrd)
            record(i, result)
    finally:  # the temporary files of writers that are gone (workers that died, killed earlier runs)
        remove_leftovers_of(out / n for n in set(names))
    return [results[i] for i in range(len(paths))]
