"""The experiments' protocol as data: candidate variants per model family and the variant each
experiment uses, read from `variants.json` beside this module.

The file (JSON: model parameters include None, e.g. the paper's ``guard``, which TOML cannot state, and
the standard library reads and writes it) holds::

    {"format": "agbr-experiments", "version": 1, "about": "...",
     "protocol_seed": int, "replicates": {experiment: {...}},
     "experiments": {experiment: {"chosen": {family: label}}},
     "variants": {family: [{"label": str, "pipeline": {...}, "params": {...},
                            "recipe": "paper", "candidate": false, "note": str}, ...]}}

`pipeline` (MotilityPipeline keywords), `params` (model parameters), `recipe` and `note` may be left
out. A `recipe` names a parameter set of `agbr_rerun.config` (`RECIPES`); its parameters come first and
`params` is applied on top, so the paper variant is `{"recipe": "paper", "params": {"n_components": 60}}`
and stays the paper's recipe when `config.PAPER_RECIPE` changes. `"candidate": false` makes a variant a
row of its own (`family:label`, e.g. a method beside the paper's) that selection never picks; variants are
candidates by default. `note` is for readers only.
Per-experiment settings live under `experiments`; keys other than `chosen` are kept in
`Protocol.experiments` untouched, for settings the runner does not read yet.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from ..config import MODEL_NAMES, PAPER_RECIPE
from ..errors import MocapFormatError

#: the data file shipped with the package
PROTOCOL_FILE = Path(__file__).with_name("variants.json")
PROTOCOL_FORMAT = "agbr-experiments"
PROTOCOL_VERSION = 1
#: parameter sets a variant can start from (`"recipe": name`)
RECIPES: dict[str, Mapping[str, object]] = {"paper": PAPER_RECIPE}
_VARIANT_KEYS = {"label", "pipeline", "params", "recipe", "candidate", "note"}


class Variant(NamedTuple):
    """One candidate of a model family: its label, MotilityPipeline options and model parameters
    (a recipe already expanded). A tuple, so ``label, opts, params = variant`` works."""

    label: str
    pipeline: dict[str, Any]
    params: dict[str, Any]


@dataclass(frozen=True)
class Protocol:
    """Variants {family: [Variant, ...]} in grid order, the chosen label per experiment and family, and
    every experiment's settings as the file has them."""

    variants: dict[str, list[Variant]]
    chosen: dict[str, dict[str, str]]
    experiments: dict[str, dict[str, Any]] = field(default_factory=dict)
    path: Path | None = None
    #: the seed every replicate trial's seed derives from (`synth.replicates`), None when not frozen
    protocol_seed: int | None = None
    #: the replicate experiments {experiment: {robot, fit, test_sets, ...}} (`experiments.replicates`)
    replicates: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: {family: labels} of the variants that are rows of their own, never selection candidates
    fixed: dict[str, frozenset[str]] = field(default_factory=dict)

    def candidates(self, family: str) -> list[Variant]:
        """The selection grid of `family`: its variants in grid order without the fixed rows."""
        out = self.fixed.get(family, frozenset())
        return [v for v in self.variants[family] if v.label not in out]

    def variant(self, family: str, label: str) -> Variant:
        """The variant `label` of `family` (KeyError when there is none)."""
        for v in self.variants[family]:
            if v.label == label:
                return v
        raise KeyError(f"{family}:{label}")


def parse_variant(obj: Any, where: str) -> Variant:
    """A `Variant` from a data-file object {label, pipeline, params, recipe, note} or a
    [label, pipeline options, params] triple; TypeError or ValueError naming `where` otherwise."""
    if isinstance(obj, (list, tuple)):
        if len(obj) != 3:
            raise ValueError(f"{where}: a variant list must be [label, pipeline options, params], got {len(obj)} items")
        obj = {"label": obj[0], "pipeline": obj[1], "params": obj[2]}
    if not isinstance(obj, Mapping):
        raise TypeError(f"{where}: a variant must be an object or a [label, options, params] list")
    unknown = set(obj) - _VARIANT_KEYS
    if unknown:
        raise ValueError(f"{where}: unknown variant keys {sorted(unknown)}; allowed {sorted(_VARIANT_KEYS)}")
    label, opts, params = obj.get("label"), obj.get("pipeline", {}), obj.get("params", {})
    if not isinstance(label, str) or not label:
        raise ValueError(f"{where}: a variant needs a non-empty string label")
    for name, value in (("pipeline", opts), ("params", params)):
        if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
            raise ValueError(f"{where}: variant {label!r}: {name} must be an object")
    if not isinstance(obj.get("candidate", True), bool):
        raise ValueError(f"{where}: variant {label!r}: candidate must be true or false")
    recipe = obj.get("recipe")
    if recipe is not None and recipe not in RECIPES:
        raise ValueError(f"{where}: variant {label!r}: unknown recipe {recipe!r}; known {sorted(RECIPES)}")
    base = dict(RECIPES[recipe]) if recipe is not None else {}
    return Variant(label, dict(opts), base | dict(params))


def parse_variants(obj: Any, where: str) -> dict[str, list[Variant]]:
    """{family: [Variant, ...]} from {family: [variant objects or triples]} (TypeError or ValueError
    naming `where` for an unknown family, a duplicate label or a malformed variant)."""
    if not isinstance(obj, Mapping):
        raise TypeError(f"{where}: variants must be an object {{family: [variant, ...]}}")
    out: dict[str, list[Variant]] = {}
    for family, items in obj.items():
        if family not in MODEL_NAMES:
            raise ValueError(f"{where}: unknown model family {family!r}; choose from {list(MODEL_NAMES)}")
        if not isinstance(items, (list, tuple)) or not items:
            raise ValueError(f"{where}: variants of {family!r} must be a non-empty list")
        vs = [parse_variant(v, f"{where}: {family}[{i}]") for i, v in enumerate(items)]
        labels = [v.label for v in vs]
        dup = sorted({lb for lb in labels if labels.count(lb) > 1})
        if dup:
            raise ValueError(f"{where}: duplicate {family} variant labels {dup}")
        out[family] = vs
    return out


def load_protocol(path: str | Path = PROTOCOL_FILE) -> Protocol:
    """Read and check an experiments data file (MocapFormatError naming the file and the problem)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise MocapFormatError(path, f"cannot read the experiments data ({exc})") from exc
    if not isinstance(data, dict) or data.get("format") != PROTOCOL_FORMAT or data.get("version") != PROTOCOL_VERSION:
        raise MocapFormatError(path, f"not an {PROTOCOL_FORMAT} file of version {PROTOCOL_VERSION}")
    try:
        variants = parse_variants(data.get("variants"), "variants")
        exps = data.get("experiments", {})
        if not isinstance(exps, dict) or not all(isinstance(e, dict) for e in exps.values()):
            raise ValueError("experiments must be an object {experiment: {chosen: {family: label}}}")
        chosen: dict[str, dict[str, str]] = {}
        for exp, settings in exps.items():
            ch = settings.get("chosen", {})
            if not isinstance(ch, dict):
                raise TypeError(f"experiments.{exp}.chosen must be an object {{family: label}}")
            for family, label in ch.items():
                if label not in {v.label for v in variants.get(family, [])}:
                    raise ValueError(f"experiments.{exp}.chosen: {family} has no variant {label!r}")
            chosen[exp] = dict(ch)
        seed = data.get("protocol_seed")
        if seed is not None and not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
            raise ValueError(f"protocol_seed must be a non-negative integer, got {seed!r}")
        reps = data.get("replicates", {})
        if not isinstance(reps, dict) or not all(
            isinstance(e, dict) and "robot" in e and "test_sets" in e for e in reps.values()
        ):
            raise ValueError("replicates must be an object {experiment: {robot, fit, test_sets, ...}}")
        fixed = {
            family: frozenset(v["label"] for v in items if isinstance(v, dict) and v.get("candidate") is False)
            for family, items in data["variants"].items()
        }
        for family, labels in fixed.items():
            if labels and len(labels) == len(variants[family]):
                raise ValueError(f"variants of {family!r}: every variant has candidate false; selection needs one")
        for exp, ch in chosen.items():
            for family, label in ch.items():
                if label in fixed.get(family, ()):
                    raise ValueError(f"experiments.{exp}.chosen: {family}:{label} is a fixed row (candidate false)")
    except (TypeError, ValueError) as exc:
        raise MocapFormatError(path, str(exc)) from None
    return Protocol(
        variants,
        chosen,
        {k: dict(v) for k, v in exps.items()},
        path,
        seed,
        dict(reps),
        {f: ls for f, ls in fixed.items() if ls},
    )


#: the shipped protocol, and its two tables as module constants
PROTOCOL = load_protocol()
#: candidate variants per model family, in grid order
VARIANTS: dict[str, list[Variant]] = PROTOCOL.variants
#: the variant each experiment uses without `--select` (the recorded validation choice)
CHOSEN: dict[str, dict[str, str]] = PROTOCOL.chosen
