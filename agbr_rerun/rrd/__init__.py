"""Rerun recordings (.rrd): the writer of annotated trials, their default layout, and the importer that
lets the Rerun viewer open mocap files directly (`rerun trial.tsv`)."""

from __future__ import annotations

from .blueprint import blueprint
from .writer import (
    APP_ID,
    log_annotated_trial,
    new_recording,
    recording_blueprint,
    recording_id_for,
    write_rrd,
)

__all__ = [
    "APP_ID",
    "blueprint",
    "log_annotated_trial",
    "new_recording",
    "recording_blueprint",
    "recording_id_for",
    "write_rrd",
]
