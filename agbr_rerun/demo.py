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


def _read_test_trial(root: Path, entry: dict):
    from .readers import read_trial

    trial = read_trial(root / entry["file"])
    if entry.get("bodies_file"):  # as experiments does: the body frame comes from the 6D export
        trial.bodies = read_trial(root / entry["bodies_file"]).bodies
    return trial


def run_demo(
    recordings_dir: str | Path = "recordings",
    out_dir: str | Path = "out",
    *,
    quick: bool = False,
    convert: bool = True,
    workers: int = 2,
    say: Callable[[str], None] | None = None,
    **experiment_options: Any,
) -> dict[str, Any]:
    """Convert `recordings_dir` to `out_dir/mcap` (`workers` processes; up-to-date files are skipped),
    run `experiments.run_experiments`, save each fitted pipeline to `out_dir/models/<experiment>_<model>.npz`,
    annotate every test trial to `out_dir/rrd/<name>.rrd`, save the arrays `agbr report` draws from
    (`out_dir/evaluation.npz`) and write `out_dir/summary.json`. Returns that summary (dict): `experiments`
    {experiment: {test set: {model: {loss, rms_x, rms_y, rms_theta, n_strides, ...}}}}, `paths` {mcap,
    models, rrd, summary, evaluation}, `seconds`, and the full experiment summary under `details`."""
    from .experiments import load_manifest, run_experiments

    t0 = time.perf_counter()
    say = say or (lambda msg: None)
    root, out = Path(recordings_dir), Path(out_dir)
    entries = load_manifest(root)
    mcaps: list[str] = []
    if convert:
        from .convert import convert_files

        say(f"converting {len(entries)} recordings to MCAP")
        report = convert_files(_manifest_files(root, entries), out / "mcap", workers=workers,
                               progress=lambda done, total, r: r and say(f"MCAP {done}/{total}: {r.output} ({r.status})"))
        if report.failed:
            raise AgbrError("MCAP conversion failed: " + "; ".join(f"{r.source}: {r.reason}" for r in report.failed[:3]))
        mcaps = sorted(r.output for r in report.results)
    say("fitting and evaluating the models")
    result = run_experiments(root, quick=quick, progress=say, **experiment_options)
    from .report import EVALUATION_FILE, Evaluation  # per-stride and per-frame arrays for `agbr report`

    evaluation = Evaluation.from_result(result, root).save(out / EVALUATION_FILE)
    models = []
    for (exp, model), pipe in sorted(result.pipelines.items()):
        path = out / "models" / f"{exp}_{model}.npz"
        pipe.save(path)
        models.append(str(path))
    rrds = []
    for exp, es in result.summary["experiments"].items():
        chosen = {m: c.get("params", {}) for m, c in es.get("chosen", {}).items()}
        for ts in es["test_sets"]:
            tests = [e for e in entries if e["experiment"] == exp and e["split"] == "test" and str(e["test_set"]) == ts]
            model_names = [m for (x, t, m) in result.predictions if x == exp and t == ts]
            for i, entry in enumerate(tests):
                trial = _read_test_trial(root, entry)
                preds = {m: result.predictions[(exp, ts, m)][i] for m in model_names}
                if any(len(p.times) != trial.n_frames for p in preds.values()):
                    raise AgbrError(f"{entry['file']}: predictions do not match the trial (manifest order changed?)")
                ann = annotate(trial, preds, model_params=chosen)
                rrds.append(str(ann.save_rrd(out / "rrd" / rrd_name(entry["file"]))))
                say(f"wrote {rrds[-1]}")
    table = {exp: {ts: {m: {k: r[k] for k in SUMMARY_KEYS if k in r} for m, r in models_.items()}
                   for ts, models_ in es["test_sets"].items()}
             for exp, es in result.summary["experiments"].items()}
    summary = {"experiments": table, "quick": quick, "recordings": str(root),
               "paths": {"mcap": mcaps, "models": models, "rrd": rrds, "summary": str(out / "summary.json"),
                         "evaluation": str(evaluation)},
               "seconds": round(time.perf_counter() - t0, 2), "details": result.summary}
    with atomic_open(out / "summary.json", "w", encoding="utf-8") as fh:
        json.dump(summary, fh, indent=1, default=_json_default)
        fh.write("\n")
    return summary


def _json_default(obj: Any):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
