"""`rerun-importer-agbr`: an external Rerun importer, so `rerun trial.tsv` (and `rec.log_file_from_path`)
shows a Qualisys TSV, CSV or Multipod csv.gz mocap file: markers, 6D bodies, body pose and velocity; with
`AGBR_MODEL=path/to/model.npz` also that model's per-stride predictions, residuals and branch weights.
Without a model the body is chosen as `agbr fit` chooses it; `AGBR_MARKERS=map.toml` (a marker map) and
`AGBR_TREADMILL=auto|SPEED[,AXIS]` say what `--markers` and `--treadmill` say on the command line.

Protocol (Rerun 0.41): the file path is the only positional argument; the RRD stream goes to stdout and
nothing else does; exit code 66 means "not a file for this importer" (MCAP is left to Rerun's own importer).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Sequence

# = rr.EXTERNAL_IMPORTER_INCOMPATIBLE_EXIT_CODE; not imported, because the viewer runs every importer on
# every file it opens and importing rerun costs half a second
INCOMPATIBLE = 66


def handles(path: str) -> bool:
    """True when the content of `path` sniffs as a mocap format the package reads (C3D, Qualisys, Motive,
    Vicon, TRC, Multipod, or a marker table whose header names marker columns — not any CSV: the viewer
    offers every file to every importer); not MCAP: Rerun imports our Foxglove-schema MCAP files itself."""
    from ..errors import MocapFormatError
    from ..readers import sniff_format
    from ..readers.csv import has_marker_columns

    if not os.path.isfile(path):
        return False
    try:
        kind = sniff_format(path)
        return kind != "mcap" and (kind != "csv" or has_marker_columns(path))
    except MocapFormatError:
        return False


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rerun-importer-agbr", description=__doc__.splitlines()[0])
    p.add_argument("path")
    p.add_argument("--application-id")
    p.add_argument("--opened-application-id")
    p.add_argument("--recording-id")
    p.add_argument("--opened-recording-id")
    p.add_argument("--entity-path-prefix", default="")
    # the trial brings its own timelines (time, frame, stride); these are accepted and not used
    p.add_argument("--static", action="store_true")
    p.add_argument("--time_sequence", "--time-sequence", action="append")
    p.add_argument("--time_duration_nanos", action="append")
    p.add_argument("--time_timestamp_nanos", action="append")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args, _unknown = _parser().parse_known_args(argv)  # the viewer may pass flags newer than this code
    if not handles(args.path):
        return INCOMPATIBLE
    # anything printed by Python goes to stderr: stdout carries only the RRD stream (written by Rust)
    with contextlib.redirect_stdout(sys.stderr):
        return _run(args)


def _run(args) -> int:
    from .. import read_trial
    from ..errors import AgbrError
    from . import writer

    model_path = os.environ.get("AGBR_MODEL")
    try:  # the content sniffed as mocap: a reading error is a real error, reported with file and line
        trial = read_trial(args.path)
        if model_path:
            from .. import annotate, load_model

            ann = annotate(trial, [load_model(model_path)])
            preds, summary, pose, v = ann.predictions, ann.summary, None, None
        else:
            from .summary import summary_markdown

            preds, summary = {}, summary_markdown(trial, [], {})
            pose, v = _kinematics(trial)
        rec = writer.new_recording(
            trial, application_id=args.application_id or writer.APP_ID, recording_id=args.recording_id
        )
    except AgbrError as exc:  # includes RERUN=off: a message, not a traceback
        print(f"rerun-importer-agbr: {exc}", file=sys.stderr)
        return 1
    prefix = args.entity_path_prefix or ""
    # a blueprint only for a recording of our own; never override the layout of a recording being added to
    bp = None if args.opened_application_id else writer.recording_blueprint(trial, preds, pose=pose, prefix=prefix)
    rec.stdout(default_blueprint=bp)
    writer.log_annotated_trial(rec, trial, preds, summary=summary, pose=pose, v_body=v, prefix=prefix)
    rec.flush()
    rec.disconnect()
    return 0


def _kinematics(trial):
    """(pose, v_body) from the body frame, or (None, None) when the trial has no body to follow."""
    from ..errors import MocapFormatError
    from ..markers import MarkerRoles, Treadmill
    from ..pipeline import MotilityPipeline

    try:
        roles = MarkerRoles.load(os.environ["AGBR_MARKERS"]) if os.environ.get("AGBR_MARKERS") else None
        belt = Treadmill.parse(os.environ["AGBR_TREADMILL"]) if os.environ.get("AGBR_TREADMILL") else None
        frontend = MotilityPipeline(
            "phase", markers=roles, treadmill=belt if belt in (None, "auto") else [belt.speed, belt.axis]
        )
        k = frontend.fit_layout([trial]).kinematics(trial)
    except (MocapFormatError, ValueError) as exc:
        print(
            f"rerun-importer-agbr: no body pose ({getattr(exc, 'problem', exc)}); showing markers only", file=sys.stderr
        )
        return None, None
    print(f"rerun-importer-agbr: {k.body.describe()}", file=sys.stderr)
    return k.pose, k.v_body


if __name__ == "__main__":
    sys.exit(main())
