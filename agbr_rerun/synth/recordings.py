"""Write simulated trials in real file formats, and (re)build the shipped `recordings/` with its manifest."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from ..atomic import atomic_open
from ..errors import AgbrError
from ..readers import write_multipod_csv_gz, write_qualisys_3d, write_qualisys_6d
from .bigant import simulate_bigant
from .multipod import simulate_multipod
from .patchant import simulate_patchant
from .truth import Simulation

BIGANT_STEERS = {0.25: "lower", 0.5: None, 0.75: "higher"}
BIGANT_SECONDS = 33.0  # ≥ 30 whole strides at 1 Hz ± 10 % (checked when built)
MULTIPOD_OFFSETS = (0.85, 0.9, 0.95, 0.97, 1.0, 1.05, 1.1, 1.15, 1.2, 1.25, 1.3, 1.35, 1.4)  # × π
MULTIPOD_TRAIN = (1.05, 1.1, 1.15)
MULTIPOD_SECONDS = 24.0  # ≥ 20 whole strides at 1 Hz ± 10 % (checked when built)
MIN_STRIDES = {"bigant": 30, "multipod": 20, "patchant": 30}
PATCHANT_SECONDS = 33.0
#: trial length (s) at the nominal 1 Hz stride frequency, per robot
DEFAULT_SECONDS = {"bigant": BIGANT_SECONDS, "multipod": MULTIPOD_SECONDS, "patchant": PATCHANT_SECONDS}


def truth_path(recording: str | Path) -> Path:
    """`<recording>.truth.npz` beside a recording (`x.tsv`, `x.csv.gz` → `x.truth.npz`)."""
    p = Path(recording)
    stem = p.name.removesuffix(".gz").removesuffix(".csv").removesuffix(".tsv")
    return p.with_name(stem + ".truth.npz")


def _freq_code(freq: float) -> str:
    return f"{freq:g}".replace(".", "p")


def bigant_name(steer: float, seed: int, freq: float = 1.0, robot: str = "bigant") -> str:
    """`bigant/bigant_steer_050_seed_9.tsv`; a stride frequency other than 1 Hz adds `_freq_0p6`."""
    f = "" if freq == 1.0 else f"_freq_{_freq_code(freq)}"
    return f"{robot}/{robot}_steer_{round(steer * 100):03d}{f}_seed_{seed}.tsv"


def multipod_name(ratio: float, seed: int, freq: float = 1.0) -> str:
    """Multipod dataset style: gait parameters in folder and file names (`..._Phase_Difference_110_PI_...`)."""
    code = f"{round(ratio * 100):03d}"
    f = _freq_code(freq)
    return (
        f"multipod/3_Segments_Phase_Difference_{code}_PI/"
        f"Multipod_3_Segments_Phase_Difference_{code}_PI_Freq_{f}_Hz_Trial_{seed}.csv.gz"
    )


def write_simulation(sim: Simulation, path: str | Path) -> list[Path]:
    """Write `sim` to `path` by suffix (`.tsv`: Qualisys 3D, plus `<stem>_6D.tsv` when it has bodies;
    `.csv.gz`: Multipod layout) and its truth beside it. Returns the written paths."""
    path = Path(path)
    written = []
    if path.name.endswith(".csv.gz"):
        written.append(write_multipod_csv_gz(sim.trial, path))
    elif path.suffix == ".tsv":
        written.append(write_qualisys_3d(sim.trial, path))
        if sim.trial.bodies:
            written.append(write_qualisys_6d(sim.trial, path.with_name(path.stem + "_6D.tsv")))
    else:
        raise ValueError(f"{path}: write .tsv (Qualisys) or .csv.gz (Multipod), not {path.suffix!r}")
    sim.truth.save(truth_path(path))
    written.append(truth_path(path))
    return written


def recording_name(robot: str, condition: float, seed: int, freq: float = 1.0) -> str:
    """The file name (relative to the recordings folder) of one trial of `robot` at `condition`."""
    if robot == "multipod":
        return multipod_name(condition, seed, freq)
    if robot in ("bigant", "patchant"):
        return bigant_name(condition, seed, freq, robot)
    raise ValueError(f"unknown robot {robot!r} (bigant, multipod or patchant)")


def simulate_command(robot: str, condition: float, seed: int, seconds: float, stride_freq: float = 1.0) -> str:
    flag = "--phase-offset" if robot == "multipod" else "--steer"
    freq = "" if stride_freq == 1.0 else f" --stride-freq {stride_freq:g}"
    return f"agbr simulate {robot} --out recordings {flag} {condition:g} --seconds {seconds:g}{freq} --seed {seed}"


def recording_plan() -> list[dict[str, Any]]:
    """The shipped set: BigANT-like s ∈ {0.25, 0.5, 0.75} × 2 trials, Multipod-like 13 Δφ × 1 trial."""
    plan = []
    for steer, test_set in BIGANT_STEERS.items():
        for trial in (1, 2):
            seed = round(steer * 10000) + trial
            plan.append(
                {
                    "robot": "bigant",
                    "condition": steer,
                    "seed": seed,
                    "seconds": BIGANT_SECONDS,
                    "file": bigant_name(steer, seed),
                    "split": "test" if test_set else "train",
                    "experiment": "bigant",
                    "test_set": test_set,
                }
            )
    for ratio in MULTIPOD_OFFSETS:
        seed = 100 + round(ratio * 100)
        test_set = None if ratio in MULTIPOD_TRAIN else ("lower" if ratio < min(MULTIPOD_TRAIN) else "higher")
        plan.append(
            {
                "robot": "multipod",
                "condition": ratio,
                "seed": seed,
                "seconds": MULTIPOD_SECONDS,
                "file": multipod_name(ratio, seed),
                "split": "test" if test_set else "train",
                "experiment": "multipod",
                "test_set": test_set,
            }
        )
    return plan


def conditions_label(robot: str, values) -> str:
    """A trial's `conditions` values (a steer; a Multipod's `phase_offset` in rad) named as a plan names them:
    "0.5"; "Δφ = 1.05, 1.1, 1.15π"."""
    if robot == "multipod":
        return "Δφ = " + ", ".join(f"{v / math.pi:.3g}" for v in values) + "π"
    return ", ".join(f"{v:g}" for v in values)


def simulate_entry(
    robot: str, condition: float, seed: int, seconds: float, stride_freq: float = 1.0, **params: Any
) -> Simulation:
    """One plan entry's simulation (BigANT-like and patchy-ground: condition = steer; Multipod: Δφ/π).

    `stride_freq` (Hz) and `params` (any keyword of the robot's simulate function) pass through.
    """
    if robot == "bigant":
        return simulate_bigant(steer=condition, seconds=seconds, seed=seed, stride_freq=stride_freq, **params)
    if robot == "patchant":
        return simulate_patchant(steer=condition, seconds=seconds, seed=seed, stride_freq=stride_freq, **params)
    if robot == "multipod":
        return simulate_multipod(
            phase_offset=condition * math.pi, seconds=seconds, seed=seed, stride_freq=stride_freq, **params
        )
    raise ValueError(f"unknown robot {robot!r} (bigant, multipod or patchant)")


def build_recordings(out_dir: str | Path, plan: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """Simulate and write every plan entry under `out_dir`, then `out_dir/manifest.json`; returns entries.

    A plan entry may carry `stride_freq` (Hz, default 1).
    """
    out_dir = Path(out_dir)
    manifest = []
    for item in plan if plan is not None else recording_plan():
        freq = item.get("stride_freq", 1.0)
        sim = simulate_entry(item["robot"], item["condition"], item["seed"], item["seconds"], freq)
        if sim.truth.n_strides < MIN_STRIDES[item["robot"]]:
            raise AgbrError(
                f"{item['file']}: {sim.truth.n_strides} strides, the shipped set needs "
                f"{MIN_STRIDES[item['robot']]}; lengthen its seconds"
            )
        files = write_simulation(sim, out_dir / item["file"])
        entry = {
            "file": item["file"],
            "truth": str(truth_path(Path(item["file"]))),
            "robot": item["robot"],
            "conditions": sim.trial.conditions,
            "split": item["split"],
            "experiment": item["experiment"],
            "test_set": item["test_set"],
            "seed": item["seed"],
            "command": simulate_command(item["robot"], item["condition"], item["seed"], item["seconds"], freq),
            "n_strides": sim.truth.n_strides,
            "n_frames": sim.trial.n_frames,
            "rate": sim.trial.rate,
        }
        if len(files) == 3:
            entry["bodies_file"] = str(Path(item["file"]).with_name(Path(item["file"]).stem + "_6D.tsv"))
        manifest.append(entry)
    with atomic_open(out_dir / "manifest.json", "w", encoding="utf-8", newline="\n") as fh:
        fh.write(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return manifest
