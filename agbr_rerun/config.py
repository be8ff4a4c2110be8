"""The package's shared facts, each stated once: model names, defaults, the paper's recipe, quick mode,
and the body-marker rule. Modules import them from here instead of repeating the literals."""

from __future__ import annotations

from collections.abc import Iterable

#: the four motility-map models, in the order tables and figures show them
MODEL_NAMES: tuple[str, ...] = ("phase", "geometric", "gbr", "agbr")
#: the models that are Gaussian mixtures (K components, branch weights, a random_state)
MIXTURES: tuple[str, ...] = ("gbr", "agbr")
#: display names of the models
MODEL_LABELS: dict[str, str] = {"phase": "Phase", "geometric": "Geometric", "gbr": "GBR", "agbr": "A-GBR"}

#: one colour per model in every figure and recording view (matplotlib's tab10: blue, orange, green, red)
MODEL_COLORS: dict[str, str] = {"phase": "#1f77b4", "geometric": "#ff7f0e", "gbr": "#2ca02c", "agbr": "#d62728"}
#: colours of what the models are compared with: the measured truth and the reference rows (the fair
#: `train_mean` and `ridge`; `mean`, the test-set mean, and `oracle` use test data)
REFERENCE_COLORS: dict[str, str] = {
    "truth": "#000000",
    "train_mean": "#8c564b",
    "ridge": "#17becf",
    "mean": "#737373",
    "oracle": "#9467bd",
}

#: mixture components K when nothing else is said
DEFAULT_COMPONENTS = 60
#: EM iterations of a mixture fit
DEFAULT_MAX_ITER = 200

#: GBR parameters that make it the paper's exact method (eq. TLS over all input directions, inputs
#: scaled by their std, no rollout guard, untempered weights from the current inputs); K is the
#: paper's `DEFAULT_COMPONENTS`
PAPER_RECIPE: dict[str, object] = {
    "slope": "tls",
    "tls": "plain",
    "tls_max_gain": None,
    "scale": "std",
    "gamma": 1.0,
    "guard": None,
    "evidence": "current",
}

#: quick mode (tests, `--quick`): smaller mixtures, every 6th frame, fewer EM iterations, and with
#: selection only the first candidates of each grid
QUICK = {"n_components": 20, "train_every": 6, "max_iter": 60, "candidates": 2}

#: markers whose name starts with this (any case) are rigidly attached to the body frame; all others
#: describe the shape
BODY_MARKER_PREFIX = "body"


def is_body_marker(name: str) -> bool:
    """Whether a marker named `name` belongs to the body under the default rule (`BODY_MARKER_PREFIX`)."""
    return name.lower().startswith(BODY_MARKER_PREFIX)


def default_body_markers(names: Iterable[str]) -> list[str]:
    """The names in `names` that the default rule assigns to the body, in their order."""
    return [n for n in names if is_body_marker(n)]
