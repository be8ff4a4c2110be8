"""`agbr demo`: the shipped recordings end to end — MCAP conversion, the paper's experiments with all four
models, one annotated .rrd per test trial, and `summary.json`."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .annotation import annotate, rrd_name
from .atomic import atomic_open
from .errors import AgbrError

SUMMARY_KEYS = ("loss", "rms_x", "rms_y", "rms_theta", "n_strides", "map_error", "guard_rate")


def _manifest_files(root: Path, entries: list[dict]) -> list[Path]:
    # only the 3D exports: the Qualisys reader attaches the `_6D.tsv` sibling's bodies itself
    return sorted(dict.fromkeys(root / e["file"] for e in entries))


def run_demo(
    recordings_dir: str | Path = "recordings",
    out_dir: str | Path = "out",
    *,
    quick: bool = False,
    convert: bool = True,
    workers: int = 2,
    say: Callable[[str], None] | None = None,
    report: bool = True,
    **experiment_options: Any,
) -> dict[str, Any]:
    """Convert `recordings_dir` to `out_dir/mcap` (`workers` processes; up-to-date files are skipped),
    run `experiments.run_experiments`, save each fitted pipeline to `out_dir/models/<experiment>_<model>.npz`,
    annotate every test trial to `out_dir/rrd/<name>.rrd`, save the arrays `agbr report` draws from
    (`out_dir/evaluation.npz`), with `report` draw the report from them into `out_dir/report/`, and write
    `out_dir/summary.json`. Returns that summary (dict): `experiments` {experiment: {test set: {model:
    {loss, rms_x, rms_y, rms_theta, n_strides, ...}}}}, `paths` {mcap, models, rrd, summary, evaluation,
    report (report.md or None), figures (PNG paths)}, `seconds`, and the full experiment summary under
    `details`."""
    from .experiments import load_manifest, read_recording, run_experiments
    from .report import EVALUATION_FILE, Evaluation, json_default, write_report

    t0 = time.perf_counter()
    say = say or (lambda msg: None)
    root, out = Path(recordings_dir), Path(out_dir)
    entries = load_manifest(root)
    mcaps: list[str] = []
    if convert:
        from .convert import convert_files

        say(f"converting {len(entries)} recordings to MCAP")
        conversion = convert_files(
            _manifest_files(root, entries),
            out / "mcap",
            workers=workers,
            progress=lambda done, total, r: r and say(f"MCAP {done}/{total}: {r.output} ({r.status})"),
        )
        if conversion.failed:
            raise AgbrError(
                "MCAP conversion failed: " + "; ".join(f"{r.source}: {r.reason}" for r in conversion.failed[:3])
            )
        mcaps = sorted(r.output for r in conversion.results)
    say("fitting and evaluating the models")
    experiment_options.setdefault("examples", ("branching",))  # the report draws it from the evaluation
    experiment_options.setdefault("held_out", True)  # the calibration on strides of the training conditions
    result = run_experiments(root, quick=quick, progress=say, **experiment_options)
    evaluation = Evaluation.from_result(result).save(out / EVALUATION_FILE)  # the arrays `agbr report` draws
    models = []
    for (exp, model), pipe in sorted(result.pipelines.items()):
        path = out / "models" / f"{exp}_{model}.npz"
        pipe.save(path)
        models.append(str(path))
    rrds = []
    for (exp, _), trials in result.test_sets.items():
        chosen = {m: c.get("params", {}) for m, c in result.summary["experiments"][exp].get("chosen", {}).items()}
        for tr in trials:
            trial = read_recording(root, tr.entry)
            if any(len(p.times) != trial.n_frames for p in tr.predictions.values()):
                raise AgbrError(f"{tr.name}: the predictions do not match the trial's {trial.n_frames} frames")
            ann = annotate(trial, tr.predictions, model_params=chosen)
            rrds.append(str(ann.save_rrd(out / "rrd" / rrd_name(tr.name))))
            say(f"wrote {rrds[-1]}")
    figures, report_md = [], None
    if report:
        say("drawing the figures and report.md")
        figures = [str(f.png) for f in write_report(evaluation, out / "report")]
        report_md = str(out / "report" / "report.md")
    table = {
        exp: {
            ts: {m: {k: r[k] for k in SUMMARY_KEYS if k in r} for m, r in models_.items()}
            for ts, models_ in es["test_sets"].items()
        }
        for exp, es in result.summary["experiments"].items()
    }
    summary = {
        "experiments": table,
        "quick": quick,
        "recordings": str(root),
        "paths": {
            "mcap": mcaps,
            "models": models,
            "rrd": rrds,
            "summary": str(out / "summary.json"),
            "evaluation": str(evaluation),
            "report": report_md,
            "figures": figures,
        },
        "seconds": round(time.perf_counter() - t0, 2),
        "details": result.summary,
    }
    with atomic_open(out / "summary.json", "w", encoding="utf-8") as fh:
        json.dump(summary, fh, indent=1, default=json_default)
        fh.write("\n")
    return summary
