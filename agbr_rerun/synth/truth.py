"""Ground truth of a simulated trial, its byte-deterministic `.truth.npz` file, and `Simulation`."""

from __future__ import annotations

import io
import json
import os
import zipfile
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from ..atomic import atomic_open
from ..errors import MocapFormatError
from ..npz import npz_problem
from ..trial import Trial

_ARRAYS = ("times", "pose", "v_body", "phase", "stride_starts", "shape", "shape_vel", "friction", "contact")
# Present only for robots on anisotropic / patchy ground; files without them load with None.
_OPTIONAL = ("lateral", "patch")
_FIXED_DATE = (1980, 1, 1, 0, 0, 0)
# Stored narrower to keep the shipped recordings small: measured markers carry 0.3 mm noise, far above
# float32 rounding; pose, v_body, phase and times stay float64.
_STORED_AS = {
    "shape": np.float32,
    "shape_vel": np.float32,
    "friction": np.float32,
    "contact": np.float16,
    "lateral": np.float32,
    "patch": np.float32,
}


def write_npz_deterministic(path: str | os.PathLike[str], arrays: dict[str, np.ndarray]) -> None:
    """Write arrays as an `.npz` whose bytes depend on the arrays only (fixed zip dates, sorted names).

    `np.savez` stamps members with the current time; this loads identically with
    `np.load(path, allow_pickle=False)`.
    """
    with atomic_open(path, "wb") as fh, zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            arr = np.asarray(arrays[name])
            np.lib.format.write_array(buf, arr if arr.flags.c_contiguous else arr.copy(order="C"), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_FIXED_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue(), compresslevel=6)


@dataclass
class GroundTruth:
    """What really happened in a simulated trial, frame by frame (T frames, S strides, n shape coords).

    times (T,) s; pose (T, 3) world (x m, y m, θ rad) of the body frame; v_body (T, 3) body-frame twist
    (v_x m/s, v_y m/s, ω rad/s); phase (T,) gait phase rad in [0, 2π); stride_starts (S+1,) frame indices
    where the phase wraps (stride i spans [starts[i], starts[i+1])); shape (T, n) joint angles rad;
    shape_vel (T, n) rad/s; friction (T, F) true per-foot friction coefficients; contact (T, F) contact
    weights; meta: robot name and parameters (JSON) so that `synth.robot_from_truth` rebuilds the robot.
    Optional (None unless the ground is anisotropic): lateral (T, F) per-foot ratio of sideways (body y)
    to fore-aft friction; patch (T,) in [0, 1] the contact-weighted share of the load on ground patch B
    (0: every foot on patch A, 1: every foot on B) — the hidden branch of a multi-valued map.
    """

    times: np.ndarray
    pose: np.ndarray
    v_body: np.ndarray
    phase: np.ndarray
    stride_starts: np.ndarray
    shape: np.ndarray
    shape_vel: np.ndarray
    friction: np.ndarray
    contact: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    lateral: np.ndarray | None = None
    patch: np.ndarray | None = None

    @property
    def n_strides(self) -> int:
        return int(len(self.stride_starts) - 1)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write `<recording>.truth.npz` deterministically (same truth → same bytes).

        shape, shape_vel, friction, lateral and patch are stored as float32, contact as float16 (see
        `_STORED_AS`); lateral and patch only when present.
        """
        names = [*_ARRAYS, *(n for n in _OPTIONAL if getattr(self, n) is not None)]
        arrays = {name: np.asarray(getattr(self, name), dtype=_STORED_AS.get(name)) for name in names}
        arrays["meta_json"] = np.array(json.dumps(self.meta, sort_keys=True))
        write_npz_deterministic(path, arrays)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> GroundTruth:
        """Read a `.truth.npz` (no pickle); raise `MocapFormatError` when members are missing."""
        try:
            if problem := npz_problem(path):
                raise MocapFormatError(path, f"not a truth .npz ({problem})")
            with np.load(path, allow_pickle=False) as data:
                missing = [n for n in (*_ARRAYS, "meta_json") if n not in data.files]
                if missing:
                    raise MocapFormatError(path, f"truth file lacks arrays {missing}")
                names = [*_ARRAYS, *(n for n in _OPTIONAL if n in data.files)]
                arrays = {n: data[n].astype(np.int64 if n == "stride_starts" else np.float64) for n in names}
                meta = json.loads(str(data["meta_json"].reshape(-1)[0]))
        except (zipfile.BadZipFile, ValueError, OSError, KeyError) as exc:
            if isinstance(exc, MocapFormatError):
                raise
            raise MocapFormatError(path, f"not a readable truth .npz: {exc}") from exc
        return cls(**arrays, meta=meta)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, GroundTruth):
            return NotImplemented

        def same(a, b) -> bool:
            if a is None or b is None:
                return a is None and b is None
            return np.array_equal(a, b, equal_nan=True)

        return self.meta == other.meta and all(
            same(getattr(self, f.name), getattr(other, f.name)) for f in fields(self) if f.name != "meta"
        )


@dataclass(eq=False)
class Simulation:
    """A simulated trial: noisy mocap `trial`, its `truth`, and the `robot` (true motility map)."""

    trial: Trial
    truth: GroundTruth
    robot: Any
