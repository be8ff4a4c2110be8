"""The paper's experiments: the protocol as data (`protocol`, `variants.json`), reading the recordings
(`recordings`), the reference rows (`references`), the runner (`runner`), the loss tables (`tables`) and
the illustrative branching example's figure data (`branching`).

May import: config, errors, evaluate, kinematics, pipeline, readers, se2, trial, synth (ground truth),
examples (the illustrative example). Never the report, the demo or the CLI.
"""

from __future__ import annotations

from .protocol import (
    CHOSEN,
    PROTOCOL,
    PROTOCOL_FILE,
    RECIPES,
    VARIANTS,
    Protocol,
    Variant,
    load_protocol,
    parse_variants,
)
from .recordings import Recording, load_manifest, load_recordings, oracle_velocity, read_recording
from .references import REFERENCE_LABELS, REFERENCES
from .runner import DEFAULT_MODELS, EXAMPLES, RUN_OPTIONS, ExperimentResult, TrialResult, run_experiments, run_options
from .tables import loss_table, markdown_table, rich_table

__all__ = [
    "CHOSEN",
    "DEFAULT_MODELS",
    "EXAMPLES",
    "PROTOCOL",
    "PROTOCOL_FILE",
    "RECIPES",
    "REFERENCE_LABELS",
    "REFERENCES",
    "RUN_OPTIONS",
    "VARIANTS",
    "ExperimentResult",
    "Protocol",
    "Recording",
    "TrialResult",
    "Variant",
    "load_manifest",
    "load_protocol",
    "load_recordings",
    "loss_table",
    "markdown_table",
    "oracle_velocity",
    "parse_variants",
    "read_recording",
    "rich_table",
    "run_experiments",
    "run_options",
]
