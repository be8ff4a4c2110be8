"""Model configurations for user data: the validated default, and selection by leave-one-trial-out
validation on the user's own training trials.

The default (`default_variant`) is the variant the experiments data file records as chosen for the
`DEFAULT_EXPERIMENT` (BigANT: a legged walker trained on recorded trials of one gait and asked to predict
another, which is what a user's `agbr fit` on a few trials of one subject is). The selection grid
(`candidates`) is small and comes from the same file: for a family, every variant some experiment chose,
then the family's first variant. `select` fits each candidate on all training trials but one, scores the
per-stride loss on the held-out trial, averages over the folds and keeps the lowest.

Kinematics (body frame, smoothing) do not depend on the candidates (their options act after it), so they
are computed once on all training trials, with the body layout of all of them; each fold then fits the
shape basis, phase and model on its own training trials only.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .config import DEFAULT_MAX_ITER, MIXTURES
from .errors import ModelError
from .evaluate import stride_loss
from .experiments.protocol import PROTOCOL, Protocol, Variant
from .kinematics import Kinematics
from .pipeline import MotilityPipeline
from .trial import Trial

#: the experiment whose recorded choice is the default configuration for user data
DEFAULT_EXPERIMENT = "bigant"


@dataclass
class Selection:
    """What `select` chose: the family, the chosen label, {label: mean validation loss} in grid order,
    {label: [loss per held-out trial]}, and the held-out trial names."""

    family: str
    chosen: str
    scores: dict[str, float]
    fold_losses: dict[str, list[float]]
    folds: list[str]

    def record(self) -> dict[str, Any]:
        """The JSON record saved in the model file (`MotilityPipeline.selection_`)."""
        return {
            "method": "leave-one-trial-out",
            "family": self.family,
            "variant": self.chosen,
            "scores": self.scores,
            "fold_losses": self.fold_losses,
            "held_out": self.folds,
        }


def default_variant(family: str, protocol: Protocol = PROTOCOL) -> Variant:
    """The validated configuration of `family`: the `DEFAULT_EXPERIMENT`'s choice, else the family's
    first variant (Phase has only one)."""
    label = protocol.chosen.get(DEFAULT_EXPERIMENT, {}).get(family)
    cands = protocol.variants[family]
    return next((v for v in cands if v.label == label), cands[0])


def candidates(family: str, protocol: Protocol = PROTOCOL) -> list[Variant]:
    """The selection grid of `family`: every experiment's chosen variant (the default experiment's first),
    then the family's first variant, without repeats."""
    exps = [DEFAULT_EXPERIMENT] + sorted(set(protocol.chosen) - {DEFAULT_EXPERIMENT})
    labels = [protocol.chosen[e][family] for e in exps if family in protocol.chosen.get(e, {})]
    labels.append(protocol.candidates(family)[0].label)
    return [protocol.variant(family, lb) for lb in dict.fromkeys(labels)]


def make_pipeline(
    family: str, variant: Variant, params: Mapping[str, Any] | None = None, **options: Any
) -> MotilityPipeline:
    """An unfitted pipeline of `variant` with `params` (model parameters) on top of its own and the
    pipeline `options` (body, treadmill, ...) on top of its pipeline options."""
    p = dict(variant.params) | dict(params or {})
    if family in MIXTURES:
        p.setdefault("max_iter", DEFAULT_MAX_ITER)
    try:
        return MotilityPipeline(family, model_params=p, name=family, **(dict(variant.pipeline) | options))
    except TypeError as exc:  # a parameter the model or pipeline does not take
        raise ModelError(f"model {family!r} ({variant.label}): {exc}") from None


def select(
    family: str,
    trials: Sequence[Trial],
    *,
    options: Mapping[str, Any] | None = None,
    params: Mapping[str, Any] | None = None,
    grid: Sequence[Variant] | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[Selection, list[Kinematics]]:
    """Leave-one-trial-out selection of `family`'s variant on `trials` (≥ 2; ModelError otherwise).

    options: pipeline options shared by all candidates (body, treadmill, ...); params: model parameters
    applied on top of every candidate's; grid: the candidates (default `candidates(family)`).
    Returns the `Selection` and the trials' kinematics (to fit the chosen variant on without recomputing).
    """
    if len(trials) < 2:
        raise ModelError(
            f"--select needs at least 2 training trials for leave-one-trial-out validation, got {len(trials)}"
        )
    say = progress or (lambda msg: None)
    options = dict(options or {})
    grid = list(grid) if grid is not None else candidates(family)
    front = make_pipeline("phase", default_variant("phase"), **options)
    front.fit_layout(trials)
    kins = [front.kinematics(t) for t in trials]
    names = [Path(t.path).name if t.path else f"trial {i}" for i, t in enumerate(trials)]
    scores: dict[str, float] = {}
    fold_losses: dict[str, list[float]] = {}
    for v in grid:
        losses = []
        for i in range(len(kins)):
            p = make_pipeline(family, v, params, **options)
            try:
                p.fit(None, kins=[k for j, k in enumerate(kins) if j != i])
                q = p.predict_trial(feats=p.features_from(kins[i]))
                losses.append(stride_loss(q.disp_pred, q.disp_true))
            except ModelError as exc:  # a candidate that cannot be fitted on a fold scores infinity
                say(f"{v.label}: held out {names[i]}: {exc}")
                losses.append(float("inf"))
        fold_losses[v.label] = [float(x) for x in losses]
        scores[v.label] = float(np.mean(losses))
        say(f"{v.label}: validation loss {scores[v.label]:.3f}")
    finite = {k: s for k, s in scores.items() if np.isfinite(s)}
    if not finite:
        raise ModelError(f"--select: no candidate of {family!r} could be validated on these trials")
    return Selection(family, min(finite, key=finite.get), scores, fold_losses, names), kins
