"""Fresh replicate trials: seeds derived from a protocol seed, never one of the shipped recordings' seeds.

A test condition is (robot, condition value, stride-frequency factor); its trial j's seed is read off
SHA-256 of the canonical JSON of (protocol seed, robot, condition, factor, j), so it depends on nothing
else (not on which other conditions were drawn, nor on the numpy version). Seeds of the shipped set
(`recordings.recording_plan()`, plus any `manifest.json` given) are skipped, so a replicate never
repeats a training or test recording. `simulate_replicates` builds the trials in memory (no files).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from ..errors import MocapFormatError
from .recordings import DEFAULT_SECONDS, recording_plan, simulate_entry
from .truth import Simulation

#: stride frequency (Hz) that a frequency factor of 1 means: every simulator's default
NOMINAL_STRIDE_FREQ = 1.0
#: seeds are below 2**53, so that they survive any JSON reader as exact integers
_SEED_BITS = 53


def reserved_seeds(manifests: Iterable[str | Path] = ()) -> set[int]:
    """Seeds that replicates must not use: the shipped plan's, and those in each given `manifest.json`.

    A manifest may also be given as its folder. Raises `MocapFormatError` when a manifest is unreadable.
    """
    seeds = {int(e["seed"]) for e in recording_plan()}
    for m in manifests:
        path = Path(m) / "manifest.json" if Path(m).is_dir() else Path(m)
        try:
            entries = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise MocapFormatError(path, f"cannot read the recordings manifest ({exc})") from exc
        if not isinstance(entries, list):
            raise MocapFormatError(path, "a recordings manifest is a JSON list of entries")
        for i, e in enumerate(entries):
            found = [e.get("seed"), (e.get("conditions") or {}).get("seed")] if isinstance(e, dict) else []
            if not any(isinstance(s, int) for s in found):
                raise MocapFormatError(path, f"entry {i} has no integer seed")
            seeds.update(s for s in found if isinstance(s, int))
    return seeds


def _key(protocol_seed: int, robot: str, condition: float, freq_factor: float) -> str:
    return json.dumps(
        {
            "protocol_seed": int(protocol_seed),
            "robot": robot,
            "condition": round(float(condition), 9),
            "freq_factor": round(float(freq_factor), 9),
        },
        sort_keys=True,
    )


def replicate_seeds(
    protocol_seed: int,
    robot: str,
    condition: float,
    n: int,
    *,
    freq_factor: float = 1.0,
    reserved: set[int] | None = None,
) -> list[int]:
    """`n` trial seeds for one test condition, deterministic in (protocol_seed, robot, condition, freq_factor).

    condition: steer s (bigant, patchant) or Δφ/π (multipod), as in `recordings.simulate_entry`.
    reserved: seeds to avoid (default `reserved_seeds()`); a candidate in it, or already drawn, is
    skipped and the next index taken, so the first n valid candidates are returned in order.
    """
    if robot not in DEFAULT_SECONDS:
        raise ValueError(f"unknown robot {robot!r} ({', '.join(sorted(DEFAULT_SECONDS))})")
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if not freq_factor > 0:
        raise ValueError(f"freq_factor must be > 0, got {freq_factor}")
    avoid = reserved_seeds() if reserved is None else set(reserved)
    key = _key(protocol_seed, robot, condition, freq_factor)
    out: list[int] = []
    index = 0
    while len(out) < n:
        digest = hashlib.sha256(f"{key}#{index}".encode()).digest()
        seed = int.from_bytes(digest[:8], "big") >> (64 - _SEED_BITS)
        if seed not in avoid and seed not in out:
            out.append(seed)
        index += 1
    return out


def simulate_replicates(
    protocol_seed: int,
    robot: str,
    condition: float,
    n: int,
    *,
    freq_factor: float = 1.0,
    seconds: float | None = None,
    reserved: set[int] | None = None,
    **params: Any,
) -> list[Simulation]:
    """Simulate `n` fresh trials of one test condition in memory (trial + truth; nothing is written).

    The stride frequency is `freq_factor` × 1 Hz. `seconds` defaults to the shipped trial length of the
    robot divided by `freq_factor`, so every factor gives about the same number of strides (BigANT-like
    0.6× → 55 s, 1.6× → 20.6 s). `params` pass to the robot's simulate function (e.g. `lateral_b`).
    Each trial's `conditions` and `truth.meta` gain `protocol_seed`, `replicate` (index j) and
    `freq_factor`; `conditions["seed"]` is its seed.
    """
    seeds = replicate_seeds(protocol_seed, robot, condition, n, freq_factor=freq_factor, reserved=reserved)
    length = DEFAULT_SECONDS[robot] / freq_factor if seconds is None else seconds
    sims = []
    for j, seed in enumerate(seeds):
        sim = simulate_entry(robot, condition, seed, length, NOMINAL_STRIDE_FREQ * freq_factor, **params)
        tag = {"protocol_seed": int(protocol_seed), "replicate": j, "freq_factor": float(freq_factor)}
        sim.trial.conditions.update(tag)
        sim.truth.meta["replicate"] = tag
        sims.append(sim)
    return sims
