"""`Trial`: the one in-memory recording type that every stage passes on. SI units throughout."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import MocapFormatError


@dataclass
class Trial:
    """One mocap recording.

    times:        (T,) seconds from the first frame.
    markers:      (T, M, 3) metres, NaN where a marker is missing.
    marker_names: M unique names.
    rate:         frames per second (Hz).
    bodies:       6-DoF rigid bodies, name -> (T, 4, 4) homogeneous poses in metres, NaN when lost.
    conditions:   gait parameters, JSON scalars only, e.g. {"robot": "bigant", "steer": 0.5}.
    source:       provenance: {"path": str, "format": str, "header": {key: value}}.
    """

    times: np.ndarray
    markers: np.ndarray
    marker_names: list[str]
    rate: float
    bodies: dict[str, np.ndarray] = field(default_factory=dict)
    conditions: dict[str, Any] = field(default_factory=dict)
    source: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, dtype=np.float64)
        self.markers = np.asarray(self.markers, dtype=np.float64)
        self.marker_names = [str(n) for n in self.marker_names]
        self.rate = float(self.rate)
        self.bodies = {str(k): np.asarray(v, dtype=np.float64) for k, v in self.bodies.items()}
        self.validate()

    @property
    def n_frames(self) -> int:
        return int(self.times.shape[0])

    @property
    def path(self) -> str | None:
        return self.source.get("path")

    def validate(self) -> None:
        """Raise `MocapFormatError` when the arrays do not describe one consistent recording."""
        path = self.source.get("path")
        n = self.times.shape[0] if self.times.ndim == 1 else -1
        if self.times.ndim != 1:
            raise MocapFormatError(path, f"times must be 1-D, got shape {self.times.shape}")
        if self.markers.ndim != 3 or self.markers.shape[0] != n or self.markers.shape[2] != 3:
            raise MocapFormatError(path, f"markers must be (T={n}, M, 3), got {self.markers.shape}")
        if len(self.marker_names) != self.markers.shape[1]:
            raise MocapFormatError(
                path, f"{len(self.marker_names)} marker names for {self.markers.shape[1]} markers"
            )
        if len(set(self.marker_names)) != len(self.marker_names):
            dup = sorted({m for m in self.marker_names if self.marker_names.count(m) > 1})
            raise MocapFormatError(path, f"duplicate marker names: {dup}")
        if not (np.isfinite(self.rate) and self.rate > 0):
            raise MocapFormatError(path, f"frame rate must be positive, got {self.rate}")
        for name, pose in self.bodies.items():
            if pose.shape != (n, 4, 4):
                raise MocapFormatError(path, f"body {name!r} must be (T={n}, 4, 4), got {pose.shape}")

    def marker(self, name: str) -> np.ndarray:
        """(T, 3) trajectory of one marker, metres."""
        try:
            return self.markers[:, self.marker_names.index(name)]
        except ValueError:
            raise KeyError(f"no marker {name!r} in {self.path or 'trial'}") from None
