"""The evaluation file (`evaluation.npz`): everything the report draws, so it needs no recordings, no
simulator and no example code.

An `Evaluation` is the experiment summary, per experiment and test set the test trials' names, true v_b
(in the measured body frame; None without ground truth) and every model's `TrialPrediction`, and the
figure data of the illustrative examples (`examples`, e.g. "branching"). `Evaluation.save` writes
compressed arrays plus a JSON `__meta__` (no pickle); `save_evaluation` writes the whole output of
`agbr evaluate` (summary JSON, `evaluation.npz` beside it, optional markdown table).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..atomic import atomic_open
from ..config import MODEL_NAMES as MODEL_ORDER
from ..errors import AgbrError, MocapFormatError
from ..npz import npz_problem
from ..pipeline import TrialPrediction

if TYPE_CHECKING:
    from ..experiments import ExperimentResult

EVALUATION_FILE = "evaluation.npz"
FORMAT = "agbr-evaluation"
#: the version `save` writes (3: examples' figure data in the metadata; 4: the stride covariances)
FORMAT_VERSION = 4
#: versions `load` reads (2 has no examples, 2 and 3 no `disp_cov`)
READABLE_VERSIONS = (2, 3, 4)
_FRAME_FIELDS = ("times", "pose", "v_body", "phase", "v_onestep", "v_rollout")
_STRIDE_FIELDS = ("stride_starts", "disp_true", "disp_pred", "stride_valid", "disp_cov")
_FIELDS = _FRAME_FIELDS + _STRIDE_FIELDS + ("guard_fired",)
#: fields an older file does not have (read as None)
_NEWER_FIELDS = ("disp_cov",)


@dataclass
class EvalSet:
    """One test set of one experiment: trial names, true v_b per trial (None without ground truth) and
    the predictions {model: [TrialPrediction per trial]} in the same trial order."""

    experiment: str
    test_set: str
    trials: list[str]
    truth_v_body: list[np.ndarray | None]
    predictions: dict[str, list[TrialPrediction]] = field(default_factory=dict)

    @property
    def models(self) -> list[str]:
        return sorted(self.predictions, key=lambda m: (MODEL_ORDER + (m,)).index(m))


@dataclass
class Evaluation:
    """Experiment `summary` (as `run_experiments` returns it), its test sets {(experiment, test set):
    EvalSet} and the illustrative examples' figure data {name: JSON-able dict}."""

    summary: dict[str, Any]
    sets: dict[tuple[str, str], EvalSet] = field(default_factory=dict)
    examples: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_result(cls, result: ExperimentResult) -> Evaluation:
        """From an `experiments.ExperimentResult`: each test trial keeps its name and true v_b, as the
        runner read them."""
        ev = cls(result.summary, examples=dict(result.examples))
        for (exp, ts), trials in result.test_sets.items():
            es = ev.sets[(exp, ts)] = EvalSet(exp, ts, [t.name for t in trials], [t.truth_v_body for t in trials])
            for model in trials[0].predictions if trials else ():
                es.predictions[model] = [t.predictions[model] for t in trials]
        return ev

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write all arrays and the JSON metadata to one compressed `.npz` (atomic, no pickle)."""
        arrays: dict[str, np.ndarray] = {}
        sets = []
        for (exp, ts), s in self.sets.items():
            absent = {
                m: sorted({n for p in ps for n in _FIELDS if getattr(p, n) is None}) for m, ps in s.predictions.items()
            }
            sets.append(
                {
                    "experiment": exp,
                    "test_set": ts,
                    "trials": s.trials,
                    "models": s.models,
                    "truth": [v is not None for v in s.truth_v_body],
                    "absent": absent,
                }
            )
            for i, v in enumerate(s.truth_v_body):
                if v is not None:
                    arrays[f"{exp}|{ts}|{i}|truth_v_body"] = v
            for model, preds in s.predictions.items():
                for i, p in enumerate(preds):
                    for name in _FIELDS:
                        if name in absent[model]:
                            continue
                        value, shared = np.asarray(getattr(p, name)), f"{exp}|{ts}|{i}|@{name}"
                        if shared not in arrays:  # the first model's copy; the models share kinematics
                            arrays[shared] = value
                        elif not np.array_equal(arrays[shared], value, equal_nan=value.dtype.kind == "f"):
                            arrays[f"{exp}|{ts}|{i}|{model}|{name}"] = value
        meta = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "summary": self.summary,
            "sets": sets,
            "examples": self.examples,
        }
        arrays["__meta__"] = np.array(json.dumps(meta, default=json_default))
        with atomic_open(path, "wb") as fh:
            np.savez_compressed(fh, **arrays)
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Evaluation:
        """Read an `evaluation.npz` written by `save` (MocapFormatError for anything else)."""
        try:
            if problem := npz_problem(path):
                raise MocapFormatError(path, f"not an agbr evaluation file ({problem})")
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["__meta__"]))
                if meta.get("format") != FORMAT or meta.get("version") not in READABLE_VERSIONS:
                    raise MocapFormatError(path, f"not an agbr evaluation file of version {FORMAT_VERSION}")
                ev = cls(meta["summary"], examples=dict(meta.get("examples", {})))
                for s in meta["sets"]:
                    exp, ts = s["experiment"], s["test_set"]
                    truth = [z[f"{exp}|{ts}|{i}|truth_v_body"] if has else None for i, has in enumerate(s["truth"])]
                    es = ev.sets[(exp, ts)] = EvalSet(exp, ts, list(s["trials"]), truth)
                    for model in s["models"]:
                        es.predictions[model] = [
                            _prediction(z, f"{exp}|{ts}|{i}|{model}|", model, s["absent"][model])
                            for i in range(len(s["trials"]))
                        ]
        except (OSError, ValueError, KeyError) as exc:
            if isinstance(exc, MocapFormatError):
                raise
            raise MocapFormatError(path, f"cannot read the evaluation ({type(exc).__name__}: {exc})") from exc
        return ev


def _prediction(z, prefix: str, model: str, absent: Sequence[str]) -> TrialPrediction:
    """A model's fields of one trial: its own array where it differs from the shared one, else shared."""
    shared = prefix.rsplit("|", 2)[0] + "|@"
    get = {
        name: None
        if name in absent or (name in _NEWER_FIELDS and shared + name not in z.files)
        else z[prefix + name]
        if prefix + name in z.files
        else z[shared + name]
        for name in _FIELDS
    }
    return TrialPrediction(model_name=model, weights=None, **get)


def json_default(obj):
    """`json.dump(default=...)` for NumPy scalars and arrays."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def experiment_summary(summary: Mapping) -> dict:
    """The `run_experiments` summary inside a demo `summary.json` (its `details`) or the summary itself."""
    s = summary.get("details", summary)
    if not isinstance(s.get("experiments"), Mapping) or not all("test_sets" in e for e in s["experiments"].values()):
        raise AgbrError("not an experiment summary: no experiments → test_sets table")
    return dict(s)


def save_evaluation(
    result: ExperimentResult, summary_path: str | os.PathLike[str], *, markdown: str | os.PathLike[str] | None = None
) -> Path:
    """Write `result.summary` as JSON to `summary_path`, the `Evaluation` beside it (`EVALUATION_FILE`)
    and, given `markdown`, the loss table there (all atomic). Returns the evaluation's path."""
    from ..experiments.tables import markdown_table

    with atomic_open(summary_path, "w", encoding="utf-8") as fh:
        json.dump(result.summary, fh, indent=1, default=json_default)
        fh.write("\n")
    path = Evaluation.from_result(result).save(Path(summary_path).parent / EVALUATION_FILE)
    if markdown is not None:
        with atomic_open(markdown, "w", encoding="utf-8") as fh:
            fh.write(markdown_table(result.summary) + "\n")
    return path


def resolve_source(source) -> tuple[dict, Evaluation | None]:
    """(experiment summary, evaluation or None) from an `Evaluation`, an `ExperimentResult`, an
    `evaluation.npz`, a `summary.json` (its sibling `evaluation.npz` is used when present) or a folder
    holding either."""
    if isinstance(source, Evaluation):
        return experiment_summary(source.summary), source
    if hasattr(source, "test_sets") and hasattr(source, "summary"):
        ev = Evaluation.from_result(source)
        return experiment_summary(ev.summary), ev
    path = Path(source)
    if path.is_dir():
        path = path / EVALUATION_FILE if (path / EVALUATION_FILE).is_file() else path / "summary.json"
    if path.suffix == ".npz":
        ev = Evaluation.load(path)
        return experiment_summary(ev.summary), ev
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MocapFormatError(path, f"not an evaluation summary (JSON) or evaluation.npz ({exc})") from exc
    if not isinstance(summary, dict):
        raise MocapFormatError(path, "a summary must be a JSON object")
    try:
        exp = experiment_summary(summary)
    except AgbrError as exc:
        raise MocapFormatError(path, str(exc)) from None
    sibling = path.with_name(EVALUATION_FILE)
    return exp, (Evaluation.load(sibling) if sibling.is_file() else None)
