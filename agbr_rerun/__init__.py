"""agbr-rerun: mocap → MCAP, A-GBR motility-map models, and Rerun recordings for legged locomotion.

The three calls most users need: `read_trial` (any supported mocap or MCAP file → `Trial`),
`load_model` (a model file written by `agbr fit` → `MotilityPipeline`) and `annotate` (a trial and
models → `Annotation`: polars tables, branch weights, `.save_rrd`).

The names below are imported on first use (PEP 562), so `import agbr_rerun` and the `agbr` command
start without loading Rerun, SciPy's statistics or scikit-learn until a command needs them; the objects
are the modules' own, with their real signatures.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from ._version import __version__
from .errors import AgbrError, MocapFormatError, ModelError

if TYPE_CHECKING:  # what static tools see; at run time `__getattr__` imports these on first use
    from .annotation import Annotation, annotate
    from .pipeline import MotilityPipeline, TrialPrediction, load_model
    from .readers import read_trial
    from .trial import Analog, Event, Trial

#: public name → the module that defines it
_LAZY: dict[str, str] = {
    "Analog": ".trial",
    "Annotation": ".annotation",
    "Event": ".trial",
    "MotilityPipeline": ".pipeline",
    "Trial": ".trial",
    "TrialPrediction": ".pipeline",
    "annotate": ".annotation",
    "load_model": ".pipeline",
    "read_trial": ".readers",
}

__all__ = [
    "AgbrError",
    "Analog",
    "Annotation",
    "Event",
    "MocapFormatError",
    "ModelError",
    "MotilityPipeline",
    "Trial",
    "TrialPrediction",
    "__version__",
    "annotate",
    "load_model",
    "read_trial",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(import_module(_LAZY[name], __name__), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
