"""Reading the experiments' recordings: `manifest.json`, each entry's trial and ground truth, and the true
v_b expressed in the measured body frame."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import MocapFormatError
from ..kinematics import Kinematics
from ..pipeline import MotilityPipeline
from ..se2 import reexpress
from ..trial import Trial

#: keys every manifest entry has
MANIFEST_KEYS = frozenset({"file", "truth", "split", "experiment", "test_set", "conditions"})
#: the ground-truth arrays the experiments use
TRUTH_FIELDS = ("v_body", "pose", "phase", "stride_starts")


@dataclass
class Recording:
    """One manifest entry read for an experiment.

    entry: the manifest entry (its `file` is the trial's identity); kin: kinematics with the layout
    fitted on the experiment's training trials; truth: the `.truth.npz` arrays (`TRUTH_FIELDS`), None
    for recorded data; truth_v_body (T, 3): the true v_b in the measured body frame
    (`oracle_velocity`), None without truth.
    """

    entry: dict[str, Any]
    kin: Kinematics
    truth: dict[str, np.ndarray] | None
    truth_v_body: np.ndarray | None

    @property
    def name(self) -> str:
        return str(self.entry["file"])


def load_manifest(recordings_dir: str | Path) -> list[dict]:
    """Entries of `recordings_dir/manifest.json` (MocapFormatError when missing or malformed)."""
    path = Path(recordings_dir) / "manifest.json"
    try:
        entries = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise MocapFormatError(path, f"cannot read the recordings manifest ({exc})") from exc
    for i, e in enumerate(entries if isinstance(entries, list) else [None]):
        if not isinstance(e, dict) or MANIFEST_KEYS - set(e):
            raise MocapFormatError(path, f"entry {i} lacks {sorted(MANIFEST_KEYS - set(e or {}))}")
    return entries


def read_recording(recordings_dir: str | Path, entry: dict) -> Trial:
    """The trial of a manifest entry; with a `bodies_file` (the 6D export of the same take) the body
    frame comes from it."""
    from ..readers import read_trial

    root = Path(recordings_dir)
    trial = read_trial(root / entry["file"])
    if entry.get("bodies_file"):
        trial.bodies = read_trial(root / entry["bodies_file"]).bodies
    return trial


def load_truth(path: Path) -> dict[str, np.ndarray]:
    """The `TRUTH_FIELDS` arrays of a `.truth.npz`."""
    from ..synth.truth import GroundTruth

    truth = GroundTruth.load(path)
    return {k: getattr(truth, k) for k in TRUTH_FIELDS}


def oracle_velocity(kin: Kinematics, truth: dict[str, np.ndarray]) -> np.ndarray:
    """True v_b (T, 3) expressed in the measured body frame. A marker-based frame sits at a fixed rigid
    offset from the simulator's body frame (origin at the markers' centroid, x along the training
    travel); the offset is fitted on the trial's own truth pose (`se2.reexpress`), so the
    oracle measures the noise floor and not the choice of frame."""
    if "pose" not in truth:
        return truth["v_body"]
    return reexpress(truth["v_body"], truth["pose"], kin.pose)


def load_recordings(recordings_dir: str | Path, entries: Sequence[dict], frontend: MotilityPipeline) -> list[Recording]:
    """Read the entries' trials and truth; kinematics with one body layout fitted on the entries whose
    split is "train". An entry whose `truth` is empty has no ground truth."""
    root = Path(recordings_dir)
    trials = [read_recording(root, e) for e in entries]
    frontend.fit_layout([t for t, e in zip(trials, entries) if e["split"] == "train"])
    out = []
    for trial, e in zip(trials, entries):
        kin = frontend.kinematics(trial)
        truth = load_truth(root / e["truth"]) if e.get("truth") else None
        tv = None
        if truth is not None:
            if truth["v_body"].shape != (len(kin.pose), 3):
                raise MocapFormatError(
                    root / e["truth"],
                    f"true v_body has shape {truth['v_body'].shape}, the trial has {len(kin.pose)} frames",
                )
            tv = oracle_velocity(kin, truth)
        out.append(Recording(e, kin, truth, tv))
    return out
