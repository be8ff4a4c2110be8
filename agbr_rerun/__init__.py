"""agbr-rerun: mocap → MCAP, A-GBR motility-map models, and Rerun recordings for legged locomotion.

The three calls most users need: `read_trial` (any supported mocap or MCAP file → `Trial`),
`load_model` (a model file written by `agbr fit` → `MotilityPipeline`) and `annotate` (a trial and
models → `Annotation`: polars tables, branch weights, `.save_rrd`).
"""

from __future__ import annotations

from ._version import __version__
from .annotation import Annotation, annotate
from .errors import AgbrError, MocapFormatError, ModelError
from .pipeline import MotilityPipeline, TrialPrediction, load_model
from .readers import read_trial
from .trial import Analog, Event, Trial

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
