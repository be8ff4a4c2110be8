"""`Trial`: the one in-memory recording type that every stage passes on. SI units throughout."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from .errors import MocapFormatError


class Event(NamedTuple):
    """A labelled instant of a recording (QTM EVENT, C3D EVENT group): name, time (s, on the trial's
    `times` clock), frame (0-based index of the nearest frame), context (e.g. "Left"; "" when none)."""

    name: str
    time: float
    frame: int
    context: str = ""


@dataclass
class Analog:
    """Analog channels (force plates, EMG, ...) sampled at their own rate.

    rate: samples per second (Hz); values: (N, C) float64; names: C unique channel names; units: C unit
    strings ("" when unknown); times: (N,) s on the trial's `times` clock.
    """

    rate: float
    values: np.ndarray
    names: list[str]
    units: list[str]
    times: np.ndarray

    def __post_init__(self) -> None:
        self.values = np.asarray(self.values, dtype=np.float64)
        self.times = np.asarray(self.times, dtype=np.float64)
        self.names = [str(n) for n in self.names]
        self.units = [str(u) for u in self.units]
        self.rate = float(self.rate)


@dataclass
class Trial:
    """One mocap recording.

    times:        (T,) seconds on the capture's clock: from the file's time column when it has one (an
                  export that starts at frame 1001 starts at 10 s at 100 Hz), else from 0 at the first frame.
    markers:      (T, M, 3) metres, NaN where a marker is missing.
    marker_names: M unique names.
    rate:         frames per second (Hz).
    bodies:       6-DoF rigid bodies, name -> (T, 4, 4) homogeneous poses in metres, NaN when lost.
    conditions:   gait parameters, JSON scalars only, e.g. {"robot": "bigant", "steer": 0.5}.
    source:       provenance: {"path": str, "format": str, "header": {key: value}}.
    start_time:   POSIX seconds (UTC) at which `times` is 0, when the file says (QTM TIME_STAMP, Motive
                  capture start time); None when unknown.
    events:       labelled instants (`Event`), in time order.
    analog:       analog channels at their own rate (`Analog`), or None.
    """

    times: np.ndarray
    markers: np.ndarray
    marker_names: list[str]
    rate: float
    bodies: dict[str, np.ndarray] = field(default_factory=dict)
    conditions: dict[str, Any] = field(default_factory=dict)
    source: dict[str, Any] = field(default_factory=dict)
    start_time: float | None = None
    events: list[Event] = field(default_factory=list)
    analog: Analog | None = None

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, dtype=np.float64)
        self.markers = np.asarray(self.markers, dtype=np.float64)
        self.marker_names = [str(n) for n in self.marker_names]
        self.rate = float(self.rate)
        self.bodies = {str(k): np.asarray(v, dtype=np.float64) for k, v in self.bodies.items()}
        self.start_time = None if self.start_time is None else float(self.start_time)
        self.events = sorted(
            (Event(str(e[0]), float(e[1]), int(e[2]), *(str(c) for c in e[3:4])) for e in self.events),
            key=lambda e: (e.time, e.name),
        )
        self.validate()

    @property
    def n_frames(self) -> int:
        return int(self.times.shape[0])

    @property
    def path(self) -> str | None:
        """The file this trial was read from, which errors name: its MCAP when it came from one (the export
        that was converted is `source["path"]`)."""
        return self.source.get("mcap", self.source.get("path"))

    @property
    def export_path(self) -> str | None:
        """The export the trial was read from, through its MCAP if it was converted: what its recordings
        are named and identified by, so an export and its MCAP give the same recording."""
        return self.source.get("path")

    def validate(self) -> None:
        """Raise `MocapFormatError` when the arrays do not describe one consistent recording."""
        path = self.path
        n = self.times.shape[0] if self.times.ndim == 1 else -1
        if self.times.ndim != 1:
            raise MocapFormatError(path, f"times must be 1-D, got shape {self.times.shape}")
        if self.markers.ndim != 3 or self.markers.shape[0] != n or self.markers.shape[2] != 3:
            raise MocapFormatError(path, f"markers must be (T={n}, M, 3), got {self.markers.shape}")
        if len(self.marker_names) != self.markers.shape[1]:
            raise MocapFormatError(path, f"{len(self.marker_names)} marker names for {self.markers.shape[1]} markers")
        if len(set(self.marker_names)) != len(self.marker_names):
            dup = sorted({m for m in self.marker_names if self.marker_names.count(m) > 1})
            raise MocapFormatError(path, f"duplicate marker names: {dup}")
        if not (np.isfinite(self.rate) and self.rate > 0):
            raise MocapFormatError(path, f"frame rate must be positive, got {self.rate}")
        for name, pose in self.bodies.items():
            if pose.shape != (n, 4, 4):
                raise MocapFormatError(path, f"body {name!r} must be (T={n}, 4, 4), got {pose.shape}")
        if self.start_time is not None and not np.isfinite(self.start_time):
            raise MocapFormatError(path, f"start time must be finite, got {self.start_time}")
        a = self.analog
        if a is not None:
            if a.values.ndim != 2 or a.values.shape[1] != len(a.names) or len(a.units) != len(a.names):
                raise MocapFormatError(
                    path, f"analog: {len(a.names)} names and {len(a.units)} units for values of shape {a.values.shape}"
                )
            if a.times.shape != (a.values.shape[0],) or not (np.isfinite(a.rate) and a.rate > 0):
                raise MocapFormatError(
                    path, f"analog: times {a.times.shape} for {a.values.shape[0]} samples at {a.rate} Hz"
                )
            if len(set(a.names)) != len(a.names):
                raise MocapFormatError(path, "analog: duplicate channel names")

    def marker(self, name: str) -> np.ndarray:
        """(T, 3) trajectory of one marker, metres."""
        try:
            return self.markers[:, self.marker_names.index(name)]
        except ValueError:
            raise KeyError(f"no marker {name!r} in {self.path or 'trial'}") from None
