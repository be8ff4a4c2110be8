"""`agbr` command line. It only wires stages: parse arguments, call the stage, print, set the exit code."""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Callable, Sequence

from .config import DEFAULT_COMPONENTS, MODEL_NAMES
from .errors import warning_line

# Each entry adds one subcommand: it receives the object `ArgumentParser.add_subparsers()` returns (its
# `add_parser` makes the subcommand's parser) and must set `func=` via `parser.set_defaults(func=...)`;
# `func(args) -> int` returns the exit status.
_COMMANDS: list[Callable[[object], None]] = []


def command(add: Callable[[object], None]):
    _COMMANDS.append(add)
    return add


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="agbr", description="Mocap to MCAP, A-GBR motility-map models and Rerun recordings."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in _COMMANDS:
        add(sub)
    args = parser.parse_args(argv)
    before, warnings.formatwarning = warnings.formatwarning, warning_line
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        # outputs are written under temporary names: what was not finished is not there, a rerun resumes
        print(
            f"agbr {args.command}: interrupted (finished outputs are kept; none is left half-written)", file=sys.stderr
        )
        return 130
    finally:
        warnings.formatwarning = before


#: line width off a terminal (CI logs, pipes), where rich would fold every line at 80 columns and break
#: long file names and table rows; a COLUMNS variable still decides when set
_PIPE_WIDTH = 100_000


def _console(stderr: bool = False, **kwargs):
    """A rich Console: on a terminal as rich sets it up, off one its lines are not wrapped."""
    import os

    from rich.console import Console

    con = Console(stderr=stderr, **kwargs)
    if not _on_terminal(con) and not os.environ.get("COLUMNS", "").isdigit():
        con.width = _PIPE_WIDTH
    return con


def _on_terminal(con) -> bool:
    """Whether the console's file really is a terminal (rich's `is_terminal` is also true under
    FORCE_COLOR or TTY_COMPATIBLE, which CI systems set for colour in their logs)."""
    try:
        return con.file.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False


def _log_lines(con) -> Callable[[str], None]:
    """`con.log` on a terminal; off one a plain `[time] message` line, as rich's log pads to the width."""
    if _on_terminal(con):
        return lambda msg: con.log(msg, markup=False)  # messages name files, which may hold "[...]"
    import time

    return lambda msg: con.print(f"{time.strftime('[%X]')} {msg}", soft_wrap=True, markup=False, highlight=False)


# --- subcommands: one block each, in pipeline order -------------------------------------------


# --- convert --------------------------------------------------------------------------------------


def _add_backend_args(p, what: str) -> None:
    """--workers, --scheduler / --scheduler-file and --retries: where the per-file tasks run."""
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help=f"processes {what} at once on this machine, this one included (default 1)",
    )
    dask = p.add_mutually_exclusive_group()
    dask.add_argument(
        "--scheduler",
        metavar="local[:N]|tcp://HOST:PORT",
        help="run the tasks (one per file; evaluate: one per fit) on Dask: on a LocalCluster of N worker "
        "processes (N defaults to --workers, or the CPU count), or on a running scheduler; the workers read "
        "and write the files themselves, so the input and output folders must be on a filesystem they "
        "share (needs agbr-rerun[dask])",
    )
    dask.add_argument(
        "--scheduler-file",
        metavar="FILE",
        help="a running Dask scheduler's file (dask scheduler --scheduler-file, dask-jobqueue)",
    )
    p.add_argument(
        "--retries",
        type=int,
        default=1,
        help="times a task (a file, or a fit) whose worker process died is run again before it is reported (default 1)",
    )


def _add_reader_args(p) -> None:
    """Options for files that do not state everything themselves."""
    g = p.add_argument_group("reading")
    g.add_argument(
        "--units",
        choices=["mm", "cm", "m"],
        help="length unit of files that do not state it (marker tables such as Time + <marker>X/Y/Z, "
        "TRC, Vicon, Motive); never guessed",
    )
    g.add_argument(
        "--no-merge-6d",
        dest="merge_6d",
        action="store_false",
        help="Qualisys: do not add the rigid bodies of a file's _6D twin export",
    )


def _reader_options(args) -> dict:
    """`read_trial` options from `_add_reader_args` (only those that differ from the defaults)."""
    out = {"units": args.units} if args.units else {}
    return out | ({} if args.merge_6d else {"merge_6d": False})


def _open_backend(args, preload: str):
    from .batch import open_backend

    return open_backend(
        args.workers,
        scheduler=args.scheduler,
        scheduler_file=args.scheduler_file,
        retries=args.retries,
        preload=(preload,),
    )


@command
def _add_convert(sub) -> None:
    p = sub.add_parser(
        "convert",
        help="convert mocap files and folders (C3D, Qualisys, Motive, Vicon, TRC, marker tables, csv.gz) to MCAP",
    )
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="files or folders (searched recursively)")
    p.add_argument("-o", "--out", required=True, metavar="OUTDIR", help="output folder; mirrors the inputs")
    _add_backend_args(p, "converting")
    _add_reader_args(p)
    p.add_argument("--force", action="store_true", help="convert even when the output is up to date")
    p.add_argument(
        "--compression",
        choices=["lz4", "zstd", "none"],
        default="lz4",
        help="MCAP chunk compression (default lz4; zstd: smallest but slowest; none: fastest)",
    )
    p.set_defaults(func=_run_convert)


def _run_convert(args) -> int:
    from pathlib import Path

    from rich.markup import escape
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from .convert import convert_files, report_table
    from .errors import AgbrError

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=_console(stderr=True),
        transient=False,
    ) as bar:
        task = bar.add_task("converting", total=None)

        def progress(done, total, result):
            bar.update(
                task,
                completed=done,
                total=total,
                description=f"converting {escape(Path(result.source).name)}" if result else "converting",
            )

        try:
            backend = (
                None
                if args.scheduler is None and args.scheduler_file is None
                else _open_backend(args, "agbr_rerun.convert")
            )
            try:
                report = convert_files(
                    args.inputs,
                    args.out,
                    workers=args.workers,
                    force=args.force,
                    progress=progress,
                    compression=args.compression,
                    backend=backend,
                    retries=args.retries,
                    read_options=_reader_options(args),
                )
            finally:
                if backend is not None:
                    backend.close()
        except AgbrError as exc:
            return _fail("convert", exc)
    _console().print(report_table(report))
    return 0 if report.ok else 1


# --- simulate -------------------------------------------------------------------------------------


@command
def _add_simulate(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate synthetic robots into real-format recordings + ground truth; "
        "`simulate recordings` regenerates the shipped set and its manifest",
    )
    p.add_argument(
        "robot",
        choices=["bigant", "multipod", "patchant", "recordings"],
        help="patchant: the BigANT-like hexapod on alternating ground patches (a multi-valued map)",
    )
    p.add_argument("--out", required=True, help="output folder (files go to <out>/<robot>/...)")
    p.add_argument("--steer", type=float, nargs="+", default=[0.5], help="BigANT/patchant steering s in [0, 1]")
    p.add_argument(
        "--phase-offset",
        type=float,
        nargs="+",
        default=[1.1],
        help="Multipod phase offset between segments, in units of π",
    )
    p.add_argument("--stride-freq", type=float, default=1.0, help="stride frequency, Hz (default 1)")
    p.add_argument("--seconds", type=float, help="trial length, s (default 33 BigANT/patchant, 24 Multipod)")
    p.add_argument("--trials", type=int, default=1, help="trials per condition (seeds seed, seed+1, ...)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_run_simulate)


def _run_simulate(args) -> int:
    from pathlib import Path

    from .errors import AgbrError
    from .synth import recordings as rec

    try:
        if args.robot == "recordings":
            entries = rec.build_recordings(args.out)
            print(f"wrote {len(entries)} recordings and {Path(args.out) / 'manifest.json'}")
            return 0
        conds = args.phase_offset if args.robot == "multipod" else args.steer
        seconds = args.seconds or rec.DEFAULT_SECONDS[args.robot]
        for cond in conds:
            for seed in range(args.seed, args.seed + args.trials):
                sim = rec.simulate_entry(args.robot, cond, seed, seconds, args.stride_freq)
                name = rec.recording_name(args.robot, cond, seed, args.stride_freq)
                files = rec.write_simulation(sim, Path(args.out) / name)
                print(f"wrote {files[0]} ({sim.truth.n_strides} strides)")
    except (AgbrError, ValueError) as exc:
        return _fail("simulate", exc)
    return 0


# --- fit / annotate / demo ------------------------------------------------------------------------


def _progress():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=_console(stderr=True),
        transient=True,
    )


def _fail(cmd: str, exc: Exception) -> int:
    """One line naming what is wrong; exit status 2 (unusable input)."""
    print(f"agbr {cmd}: error: {exc}", file=sys.stderr)
    return 2


def _json_value(text: str):
    import json

    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text  # a bare word such as tls


@command
def _add_fit(sub) -> None:
    p = sub.add_parser(
        "fit",
        help="fit one motility-map model on training trials and save it (.npz)",
        description="Without model options the validated configuration of the model is used (the "
        "variant the experiments data file records as chosen for BigANT); model options "
        "apply on top of it. --select chooses the variant by leave-one-trial-out "
        "validation on the training trials instead.",
    )
    p.add_argument("train", nargs="+", help="training recordings (Qualisys TSV, CSV, csv.gz, MCAP, C3D, TRC, ...)")
    p.add_argument("--model", default="agbr", choices=list(MODEL_NAMES), help="model family (default agbr)")
    p.add_argument("-o", "--output", required=True, help="model file to write (.npz)")
    p.add_argument(
        "--select",
        action="store_true",
        help="choose the variant by leave-one-trial-out validation on the training trials (>= 2)",
    )
    p.add_argument("-K", "--components", type=int, help=f"GBR/A-GBR mixture components (paper: {DEFAULT_COMPONENTS})")
    p.add_argument("--slope", choices=["tls", "conditional"], help="GBR/A-GBR slope estimate")
    p.add_argument("--alpha", type=float, help="A-GBR augmentation ratio α")
    p.add_argument("--beta", type=float, help="A-GBR extrapolation factor β")
    p.add_argument("-c", type=int, dest="c", help="A-GBR minimum component size c (samples)")
    p.add_argument("--gamma", type=float, help="branch-weight tempering γ (0 classic GMR, 1 the paper)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any other model parameter (JSON value), repeatable",
    )
    p.add_argument("--shape-dims", type=int, help="shape PCA components kept (pipeline option)")
    _add_body_options(p)
    _add_reader_args(p)
    p.set_defaults(func=_run_fit)


def _add_body_options(p) -> None:
    """Options that say which markers are the body and the shape, and how the trial moves."""
    g = p.add_argument_group(
        "body and shape (default: the only 6D body, else markers named body*, else the steadiest rigid marker cluster)"
    )
    one = g.add_mutually_exclusive_group()
    one.add_argument("--body", metavar="NAME", help="the 6D (rigid) body of the file that defines the body frame")
    one.add_argument("--body-markers", metavar="A,B,C", help="comma-separated body markers (>= 3, rigid together)")
    g.add_argument("--markers", metavar="FILE", help="TOML marker map: body / body_name, shape, up, [rename]")
    g.add_argument(
        "--treadmill",
        metavar="auto|SPEED[,AXIS]",
        help="treadmill trial: add the belt motion (m/s along a file axis, default x; auto: from the "
        "feet in stance) so body velocity is relative to the ground",
    )


def _body_options(args) -> dict:
    """Pipeline options from `_add_body_options`; MocapFormatError / ValueError for a bad map or value."""
    from .markers import MarkerRoles, Treadmill

    opts: dict = {}
    if args.markers:
        roles = MarkerRoles.load(args.markers)
        if args.body or args.body_markers:
            from dataclasses import replace

            roles = (
                replace(roles, body_name=args.body, body=None)
                if args.body
                else replace(roles, body_name=None, body=tuple(n.strip() for n in args.body_markers.split(",")))
            )
        opts["markers"] = roles
    elif args.body:
        opts["body"] = args.body
    elif args.body_markers:
        names = [n.strip() for n in args.body_markers.split(",") if n.strip()]
        if len(names) < 3:
            raise ValueError(f"--body-markers needs >= 3 comma-separated names, got {args.body_markers!r}")
        opts["body_markers"] = names
    if args.treadmill:
        belt = Treadmill.parse(args.treadmill)
        opts["treadmill"] = belt if belt == "auto" else [belt.speed, belt.axis]
    return opts


def _run_fit(args) -> int:
    from . import read_trial
    from .errors import AgbrError
    from .selection import DEFAULT_EXPERIMENT, candidates, default_variant, make_pipeline, select

    params = {
        k: v
        for k, v in (
            ("n_components", args.components),
            ("slope", args.slope),
            ("alpha", args.alpha),
            ("beta", args.beta),
            ("c", args.c),
            ("gamma", args.gamma),
        )
        if v is not None
    }
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            return _fail("fit", ValueError(f"--set expects KEY=VALUE, got {item!r}"))
        params[key] = _json_value(value)
    try:
        opts = {"shape_dims": args.shape_dims} if args.shape_dims is not None else {}
        opts.update(_body_options(args))
        if args.select and len(args.train) < 2:
            raise ValueError(
                f"--select needs at least 2 training trials for leave-one-trial-out validation, got {len(args.train)}"
            )
        with _progress() as bar:
            task = bar.add_task("reading", total=len(args.train))
            trials = []
            for path in args.train:
                trials.append(read_trial(path, **_reader_options(args)))
                bar.advance(task)
            kins = None
            if args.select:
                bar.add_task(f"selecting {args.model} (leave one trial out)", total=None)
                chosen, kins = select(args.model, trials, options=opts, params=params)
                variant = next(v for v in candidates(args.model) if v.label == chosen.chosen)
                record = chosen.record()
            else:
                variant = default_variant(args.model)
                record = {
                    "method": "validated default",
                    "experiment": DEFAULT_EXPERIMENT,
                    "family": args.model,
                    "variant": variant.label,
                }
            record["overrides"] = dict(params)
            bar.add_task(f"fitting {args.model} ({variant.label})", total=None)
            pipe = make_pipeline(args.model, variant, params, **opts)
            pipe.fit(trials, kins=kins)  # with --select, the kinematics the validation used
            pipe.selection_ = record
            pipe.save(args.output)
    except (AgbrError, ValueError) as exc:
        return _fail("fit", exc)
    if args.select:
        print(
            f"selection of {args.model} by leave-one-trial-out validation on {len(trials)} trials "
            "(mean per-stride loss on the held-out trial):"
        )
        for label, score in record["scores"].items():
            folds = ", ".join(f"{x:.3f}" for x in record["fold_losses"][label])
            mark = "  <- chosen" if label == record["variant"] else ""
            print(f"  {label}: {score:.3f} ({folds}){mark}")
        print(f"chose {record['variant']} (lowest validation loss)")
    else:
        print(
            f"configuration: {args.model}:{variant.label} (validated on the {DEFAULT_EXPERIMENT} experiment"
            + (f"; overridden: {', '.join(f'{k}={v}' for k, v in params.items())}" if params else "")
            + ")"
        )
    choice = pipe.body_choice_
    what = f"6D body {choice['body_name']}" if choice["body_name"] else ", ".join(choice["body"])
    print(f"body: {what} ({choice['reason']}); {len(choice['shape'])} shape markers, up axis {choice['up']}")
    print(f"wrote {args.output} ({args.model}, {len(trials)} training trials)")
    return 0


@command
def _add_annotate(sub) -> None:
    p = sub.add_parser("annotate", help="annotate trials with fitted models and write one .rrd per trial")
    p.add_argument("trials", nargs="+", help="recordings to annotate")
    p.add_argument("--model", nargs="+", required=True, help="model files written by `agbr fit`")
    p.add_argument("-o", "--output", required=True, help="folder for the .rrd files")
    _add_backend_args(p, "annotating")
    _add_reader_args(p)
    p.add_argument(
        "--resume",
        action="store_true",
        help="skip a trial whose .rrd exists and is newer than the trial and every model file",
    )
    live = p.add_mutually_exclusive_group()
    live.add_argument("--spawn", action="store_true", help="also stream to a newly spawned viewer")
    live.add_argument("--connect", metavar="URL", help="also stream to a running viewer (gRPC URL)")
    p.set_defaults(func=_run_annotate)


def _live_stream(args):
    if not (args.spawn or args.connect):
        return None
    import re

    from .errors import AgbrError
    from .rrd import writer as ro

    # Rerun checks the URL only when a stream connects, after a file's recording is written: check it first
    if args.connect and not re.fullmatch(r"rerun(\+https?)?://[^\s/]+(/\S*)?", args.connect):
        raise AgbrError(f"--connect {args.connect}: expected a viewer's URL such as rerun+http://127.0.0.1:9876/proxy")

    def open_stream(trial):
        rec = ro.new_recording(trial)
        rec.spawn() if args.spawn else rec.connect_grpc(args.connect)
        return rec

    return open_stream


def _print_losses(rows, title: str) -> None:
    from rich.table import Table
    from rich.text import Text

    table = Table(title=title)
    cols = (
        [k for k in rows[0] if k not in ("rms_x", "rms_y", "rms_theta")] + ["rms_x", "rms_y", "rms_theta"]
        if rows
        else []
    )
    for c in cols:
        table.add_column(c, justify="left" if isinstance(rows[0][c], str) else "right")
    for r in rows:
        table.add_row(*(Text(f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c])) for c in cols))
    _console().print(table)


def _run_annotate(args) -> int:
    from rich.table import Table
    from rich.text import Text

    from . import load_model
    from .annotation import annotate_files
    from .errors import AgbrError

    try:
        models = [load_model(m) for m in args.model]  # a bad model file stops here, before any work
        live = _live_stream(args)
        if live is not None and (args.workers > 1 or args.scheduler or args.scheduler_file):
            raise AgbrError(
                "--spawn/--connect stream from this process: not with --workers, --scheduler or --scheduler-file"
            )
        with _open_backend(args, "agbr_rerun.annotation") as backend, _progress() as bar:
            task = bar.add_task("annotating", total=len(args.trials))
            results = annotate_files(
                args.trials,
                models if backend.in_process else args.model,
                args.output,
                live=live,
                on_done=lambda *_: bar.advance(task),
                backend=backend,
                resume=args.resume,
                read_options=_reader_options(args),
                model_files=args.model,
            )
    except AgbrError as exc:
        return _fail("annotate", exc)
    rows = [{"trial": r.source, **loss} for r in results for loss in r.losses]
    if rows:
        _print_losses(rows, "per-stride loss")
    failed = [r for r in results if r.status == "failed"]
    if failed:
        table = Table(title="agbr annotate: failed")
        for col in ("file", "reason"):
            table.add_column(col, overflow="fold")
        for r in failed:
            table.add_row(Text(r.source), Text(r.reason))
        table.caption = (
            f"{sum(r.status == 'annotated' for r in results)} annotated, "
            f"{sum(r.status == 'skipped' for r in results)} skipped, {len(failed)} failed"
        )
        _console().print(table)
    written = [r.output for r in results if r.status != "failed"]
    if written:
        print("open them with:\n  rerun " + " ".join(_quote(r) for r in written))
    return 1 if failed else 0


def _quote(path) -> str:
    import shlex

    return shlex.quote(str(path))


@command
def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo", help="the shipped recordings end to end: MCAP, four models, annotated .rrd, summary.json, report"
    )
    p.add_argument("--out", default="out", help="output folder (default: out)")
    p.add_argument("--recordings", default=None, help="recordings folder with manifest.json (default: the shipped one)")
    p.add_argument("--quick", action="store_true", help="smaller mixtures and fewer EM iterations (for tests)")
    p.add_argument("--no-mcap", dest="mcap", action="store_false", help="skip the MCAP conversion")
    p.set_defaults(func=_run_demo)


def _default_recordings():
    from pathlib import Path

    for base in (Path.cwd(), Path(__file__).resolve().parent.parent):
        if (base / "recordings" / "manifest.json").is_file():
            return base / "recordings"
    return Path("recordings")


def _run_demo(args) -> int:
    from .demo import run_demo
    from .errors import AgbrError
    from .experiments import rich_table

    err = _console(stderr=True, log_path=False)
    log = _log_lines(err)
    recordings = args.recordings or _default_recordings()
    try:
        with err.status("agbr demo") as status:

            def say(msg: str) -> None:
                status.update(msg)
                log(msg)

            summary = run_demo(recordings, args.out, quick=args.quick, convert=args.mcap, say=say)
    except AgbrError as exc:
        return _fail("demo", exc)
    out = _console()
    out.width = max(out.width, 110)  # a narrow terminal would truncate the model names
    out.print(rich_table(summary["details"]))
    paths = summary["paths"]
    print(
        f"wrote {len(paths['mcap'])} MCAP files, {len(paths['models'])} models, {len(paths['rrd'])} recordings, "
        f"{paths['summary']} in {summary['seconds']:.1f} s"
    )
    print(f"report: {paths['report']} ({len(paths['figures'])} figures)")
    print("open the annotated test trials with:\n  rerun " + " ".join(_quote(p) for p in paths["rrd"]))
    if paths["rrd"]:
        from pathlib import Path

        print(f"  (or: rerun {_quote(Path(paths['rrd'][0]).parent)}/*.rrd)")
    return 0


# --- evaluate: the paper's experiments --------------------------------------------------------


@command
def _add_evaluate(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        help="run the paper's two extrapolation experiments on recordings/ and write a JSON summary and a loss table",
    )
    p.add_argument("--recordings", default=None, help="folder with manifest.json (default: the shipped one)")
    p.add_argument(
        "--config",
        help="JSON file with any of: models, experiments, quick, select, n_components, seeds, "
        "examples, protocol (an experiments data file), variants ({model: [variant, "
        "...]}, each [label, pipeline opts, params] or an object as in the data file)",
    )
    p.add_argument(
        "--models",
        nargs="+",
        metavar="MODEL",
        help="phase geometric gbr agbr (default: those four and gbr:paper); FAMILY:VARIANT is one "
        "fixed variant, e.g. agbr:paper for the paper's exact recipe",
    )
    p.add_argument("--experiments", nargs="+", choices=["bigant", "multipod"], help="experiments to run")
    p.add_argument("-K", "--components", type=int, help=f"GBR/A-GBR mixture components (default {DEFAULT_COMPONENTS})")
    p.add_argument("--quick", action="store_true", help="K = 20, fewer frames and EM iterations")
    p.add_argument(
        "--select", action="store_true", help="choose each model's variant on validation folds of the training trials"
    )
    p.add_argument(
        "--seeds",
        type=int,
        help="also refit GBR/A-GBR with this many random_states and report "
        "the test losses' mean ± standard error (default 1)",
    )
    p.add_argument(
        "--held-out",
        action="store_true",
        help="also predict each training trial from the others: loss and interval coverage on strides of "
        "the training conditions (the report's calibration figure)",
    )
    p.add_argument(
        "-o",
        "--output",
        default="out/evaluate.json",
        help="JSON summary to write (evaluation.npz with every prediction goes beside it)",
    )
    p.add_argument("--markdown", help="also write the table as markdown to this file")
    p.add_argument(
        "--replicates",
        type=int,
        metavar="N",
        help="instead: score the frozen protocol on N fresh simulated trials per test condition "
        "(seeds from the protocol seed) with paired cluster-bootstrap 95 %% intervals",
    )
    p.add_argument(
        "--protocol-seed", type=int, help="with --replicates: a fresh protocol seed instead of the frozen one"
    )
    p.add_argument(
        "--replicate-experiments",
        nargs="+",
        choices=["bigant", "multipod", "speed", "patchant"],
        help="with --replicates: experiments to score (default: all four)",
    )
    _add_backend_args(p, "fitting (one task per variant × seed × fold, model × seed, or replicate trial)")
    _add_body_options(p)
    p.set_defaults(func=_run_evaluate)


def _writable_file(path: str | None, option: str) -> None:
    """Refuse, before a long run, an output file that cannot be written: a folder, a path through a file, a
    folder that cannot be made or written (AgbrError)."""
    import os
    from pathlib import Path

    from .errors import AgbrError

    if path is None:
        return
    target = Path(path)
    if target.is_dir():
        raise AgbrError(f"{option} {path}: a folder, not a file")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AgbrError(f"{option} {path}: cannot make its folder ({exc.strerror or exc})") from None
    if not os.access(target.parent, os.W_OK):
        raise AgbrError(f"{option} {path}: its folder cannot be written")


def _run_evaluate(args) -> int:
    from .errors import AgbrError

    err = _console(stderr=True, log_path=False)
    recordings = args.recordings or _default_recordings()
    try:
        _writable_file(args.output, "-o")
        _writable_file(args.markdown, "--markdown")
        backend = _evaluate_backend(args)
    except AgbrError as exc:
        return _fail("evaluate", exc)
    try:
        if args.replicates is not None:
            return _run_replicates(args, recordings, err, backend)
        return _run_experiments(args, recordings, err, backend)
    except OSError as exc:  # an output went away or the disk filled during the run
        return _fail("evaluate", f"cannot write {exc.filename or args.output}: {exc.strerror or exc}")
    finally:
        if backend is not None:
            backend.close()


def _evaluate_backend(args):
    """The batch backend of `agbr evaluate`'s fits: None (this process) for one worker and no scheduler."""
    if args.workers == 1 and args.scheduler is None and args.scheduler_file is None:
        return None
    return _open_backend(args, "agbr_rerun.experiments.replicates")


def _run_experiments(args, recordings, err, backend) -> int:
    from .errors import AgbrError
    from .experiments import DEFAULT_MODELS, rich_table, run_experiments, run_options
    from .report import save_evaluation

    try:
        cfg = run_options(
            args.config,
            models=args.models,
            experiments=args.experiments,
            n_components=args.components,
            seeds=args.seeds,
            quick=args.quick,
            select=args.select,
            held_out=args.held_out or None,
        )
        cfg.setdefault("models", list(DEFAULT_MODELS))
        result = run_experiments(recordings, progress=_log_lines(err), body=_body_options(args), backend=backend, **cfg)
        save_evaluation(result, args.output, markdown=args.markdown)
    except (AgbrError, ValueError) as exc:
        return _fail("evaluate", exc)
    out = _console()
    out.width = max(out.width, 110)
    out.print(rich_table(result.summary))
    print(f"wrote {args.output} in {result.summary['seconds']:.1f} s")
    return 0


def _run_replicates(args, recordings, err, backend) -> int:
    import json
    from pathlib import Path

    from .atomic import atomic_open
    from .errors import AgbrError
    from .experiments.replicates import replicate_markdown, run_replicates

    try:
        summary = run_replicates(
            args.replicates,
            recordings,
            experiments=args.replicate_experiments,
            protocol_seed=args.protocol_seed,
            progress=_log_lines(err),
            backend=backend,
            workdir=Path(args.output).parent,
        )
        md = replicate_markdown(summary)
        with atomic_open(args.output, "w", encoding="utf-8") as fh:
            json.dump(summary, fh, indent=1)
        if args.markdown:
            with atomic_open(args.markdown, "w", encoding="utf-8") as fh:
                fh.write(md + "\n")
    except AgbrError as exc:
        return _fail("evaluate", exc)
    print(md)
    print(f"wrote {args.output} in {summary['seconds']:.1f} s")
    return 0


# --- report: the paper's figures ---------------------------------------------------------------


@command
def _add_report(sub) -> None:
    p = sub.add_parser("report", help="the paper's figures (PNG + data) and report.md from an evaluation")
    p.add_argument(
        "source",
        metavar="SUMMARY_OR_DIR",
        help="evaluation.npz, a summary JSON (its sibling evaluation.npz is used) or a folder with either",
    )
    p.add_argument("-o", "--out", required=True, metavar="DIR", help="folder for the figures and report.md")
    p.add_argument("--trials", type=int, default=2, help="test trials drawn per trajectory figure")
    p.add_argument("--strides", type=int, default=6, help="consecutive strides per trajectory panel")
    p.add_argument("--no-branching", dest="branching", action="store_false", help="skip the branching example")
    p.set_defaults(func=_run_report)


def _run_report(args) -> int:
    from .errors import AgbrError
    from .report import write_report

    try:
        figs = write_report(
            args.source, args.out, max_trials=args.trials, n_strides=args.strides, branching=args.branching
        )
    except AgbrError as exc:
        return _fail("report", exc)
    from pathlib import Path

    print(f"wrote {len(figs)} figures and {Path(args.out) / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
