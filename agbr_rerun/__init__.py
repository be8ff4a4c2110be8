"""agbr-rerun: mocap → MCAP, A-GBR motility-map models, and Rerun recordings for legged locomotion."""
from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from .errors import AgbrError, ModelError, MocapFormatError
from .trial import Trial

try:
    __version__ = version("agbr-rerun")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

__all__ = ["AgbrError", "ModelError", "MocapFormatError", "Trial", "__version__", "annotate", "load_model", "read_trial"]


def read_trial(path, **options) -> Trial:
    """Read one recording (Qualisys TSV, CSV, Multipod csv.gz or MCAP), chosen by content sniffing."""
    from .readers import read_trial as _read

    return _read(path, **options)


def annotate(trial: Trial, models, **options):
    """Annotate a trial with fitted models → `annotation.Annotation` (polars tables, weights, .rrd)."""
    from .annotation import annotate as _annotate

    return _annotate(trial, models, **options)


def load_model(path):
    """Load a saved `MotilityPipeline` (.npz written by `agbr fit` or `MotilityPipeline.save`)."""
    from .pipeline import load_model as _load

    return _load(path)
