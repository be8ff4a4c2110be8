"""Which markers are the body and which the shape, and how a trial is brought into the body's frame of
reference before kinematics: marker maps (TOML), the default body rule, the most rigid steady cluster
when nothing is named, the vertical axis, and treadmill belt motion.

A marker map is a small TOML file::

    body = ["R.ASIS", "L.ASIS", "R.PSIS", "L.PSIS"]     # body markers (or: body_name = "pelvis", a 6D body)
    shape = ["R.Heel.Top", "L.Heel.Top"]                # optional (default: every other marker with data)
    up = "y"                                            # optional: the vertical axis of the file (x, y or z)
    [rename]                                            # optional: file label -> name used in the map and the model
    RASI = "R.ASIS"

so trials with different labels map onto one layout.
"""

from __future__ import annotations

import contextlib
import os
import tomllib
import warnings
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial.distance import squareform

from .config import default_body_markers
from .errors import MocapFormatError
from .trial import Trial

#: two markers are on one rigid part when the std of their distance over the trial is below this (m);
#: skin markers on a pelvis vary by 3–5 mm, markers on one robot link by the measurement noise
RIGID_TOLERANCE_M = 0.008
#: frames used to measure rigidity (evenly spaced), enough for the distance std of every pair
RIGIDITY_FRAMES = 2000
AXES = "xyz"
#: `detect_up` moves the vertical away from z only for a body this high (m) above the other markers...
UP_MIN_HEIGHT_M = 0.3
#: ... and this many times higher than it sits along z
UP_DOMINANCE = 5.0
_MAP_KEYS = {"body", "body_name", "shape", "up", "rename"}


@contextlib.contextmanager
def _quiet():
    """No floating-point or all-NaN warnings: markers that are never seen give NaN statistics on purpose."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


@dataclass(frozen=True)
class MarkerRoles:
    """The body (a 6D body name, or body marker names) and shape markers of a layout, the renames that
    bring a file's labels to it, and the file's vertical axis. None means "decide from the trial"."""

    body_name: str | None = None
    body: tuple[str, ...] | None = None
    shape: tuple[str, ...] | None = None
    rename: dict[str, str] = field(default_factory=dict)
    up: str | None = None

    def __post_init__(self) -> None:
        if self.body_name is not None and self.body is not None:
            raise MocapFormatError(None, "name either a 6D body or body markers, not both")
        if self.body is not None and len(self.body) < 3:
            raise MocapFormatError(None, f"a rigid body needs >= 3 markers, got {list(self.body)}")
        if self.up is not None and self.up not in AXES:
            raise MocapFormatError(None, f"up axis must be one of x, y, z, got {self.up!r}")

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> MarkerRoles:
        """Read a TOML marker map (see the module docstring); MocapFormatError naming the file and key."""
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except OSError as exc:
            raise MocapFormatError(path, f"cannot read the marker map: {exc.strerror or exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise MocapFormatError(path, f"not a valid TOML marker map ({exc})") from exc
        unknown = set(data) - _MAP_KEYS
        if unknown:
            raise MocapFormatError(
                path, f"unknown keys {sorted(unknown)} in the marker map (known: {sorted(_MAP_KEYS)})"
            )

        def names(key):
            v = data.get(key)
            if v is None:
                return None
            if not (isinstance(v, list) and v and all(isinstance(n, str) and n for n in v)):
                raise MocapFormatError(path, f"'{key}' must be a non-empty list of marker names")
            return tuple(v)

        rename = data.get("rename", {})
        if not (isinstance(rename, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in rename.items())):
            raise MocapFormatError(path, "'rename' must be a table of label = \"name\" strings")
        for key in ("body_name", "up"):
            if key in data and not isinstance(data[key], str):
                raise MocapFormatError(path, f"'{key}' must be a string")
        try:
            return cls(
                body_name=data.get("body_name"),
                body=names("body"),
                shape=names("shape"),
                rename=dict(rename),
                up=data.get("up"),
            )
        except MocapFormatError as exc:
            raise MocapFormatError(path, exc.problem) from None

    def to_json(self) -> dict:
        """JSON-able form, as saved in a model file."""
        return {
            "body_name": self.body_name,
            "body": None if self.body is None else list(self.body),
            "shape": None if self.shape is None else list(self.shape),
            "rename": dict(self.rename),
            "up": self.up,
        }

    @classmethod
    def from_json(cls, d: dict | None) -> MarkerRoles:
        d = d or {}
        return cls(
            body_name=d.get("body_name"),
            body=None if d.get("body") is None else tuple(d["body"]),
            shape=None if d.get("shape") is None else tuple(d["shape"]),
            rename=dict(d.get("rename") or {}),
            up=d.get("up"),
        )


@dataclass(frozen=True)
class Treadmill:
    """Belt motion added to a treadmill trial so that body velocity is relative to the ground: the belt
    carries the feet backwards at `speed` (m/s) along `axis` (an axis of the file's coordinates);
    adding speed·t along +axis to every marker turns lab coordinates into ground coordinates."""

    speed: float
    axis: str = "x"

    @classmethod
    def parse(cls, text: str) -> Treadmill | str:
        """`auto`, `SPEED` or `SPEED,AXIS` (e.g. `3.5,x`) → "auto" or a Treadmill; ValueError otherwise."""
        if text.strip().lower() == "auto":
            return "auto"
        speed, _, axis = text.partition(",")
        try:
            value = float(speed)
        except ValueError:
            raise ValueError(f"treadmill must be auto, SPEED or SPEED,AXIS (m/s, x|y|z), got {text!r}") from None
        axis = axis.strip().lower() or "x"
        if axis not in AXES or not np.isfinite(value):
            raise ValueError(f"treadmill must be auto, SPEED or SPEED,AXIS (m/s, x|y|z), got {text!r}")
        return cls(value, axis)


def rename_markers(trial: Trial, rename: dict[str, str]) -> Trial:
    """The trial with markers relabelled by `rename` (file label → layout name); MocapFormatError when two
    markers would end up with one name."""
    if not rename:
        return trial
    names = [rename.get(n, n) for n in trial.marker_names]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise MocapFormatError(trial.path, f"the marker map's renames give several markers the name {dup}")
    return replace(trial, marker_names=names)


def detect_up(trial: Trial, body: list[str]) -> str:
    """The vertical axis of the file: z, unless the body clearly sits above the other markers along
    another axis. A legged body is carried above its feet; per frame, the body markers' centroid minus
    the others' is measured along each axis and its median taken. Another axis wins only when that
    height is over `UP_MIN_HEIGHT_M` and `UP_DOMINANCE` × the height along z: a robot's body sits a
    few cm above its feet and its horizontal offsets rotate with its heading, a person's pelvis stands
    ~0.9 m above the feet (Y-up exports: OpenSim TRC, Motive, the Fukuchi tables)."""
    idx = [trial.marker_names.index(n) for n in body]
    rest = [i for i in range(len(trial.marker_names)) if i not in idx]
    if not rest:
        return "z"
    with _quiet():
        gap = np.nanmedian(
            np.nanmean(trial.markers[:, idx], axis=1) - np.nanmean(trial.markers[:, rest], axis=1), axis=0
        )
    if not np.isfinite(gap).all():
        return "z"
    j = int(np.argmax(np.abs(gap[:2])))
    if abs(gap[j]) > UP_MIN_HEIGHT_M and abs(gap[j]) > UP_DOMINANCE * abs(gap[2]):
        return AXES[j]
    return "z"


def z_up_order(up: str) -> list[int]:
    """File axes that become (x, y, z) when `up` is made vertical: a cyclic permutation, so a rotation."""
    return {"x": [1, 2, 0], "y": [2, 0, 1], "z": [0, 1, 2]}[up]


def make_z_up(trial: Trial, up: str) -> Trial:
    """The trial in coordinates whose z axis is the file's `up` axis (`z_up_order`); markers and 6D
    bodies both."""
    if up == "z":
        return trial
    order = z_up_order(up)
    P = np.eye(3)[order]
    bodies = {}
    for name, g in trial.bodies.items():
        h = g.copy()
        h[:, :3, :3] = P @ g[:, :3, :3] @ P.T
        h[:, :3, 3] = g[:, :3, 3] @ P.T
        bodies[name] = h
    return replace(trial, markers=trial.markers[..., order], bodies=bodies)


def add_belt_travel(trial: Trial, treadmill: Treadmill) -> Trial:
    """Markers and bodies in ground coordinates: + speed · (t − t₀) along the belt axis."""
    j = AXES.index(treadmill.axis)
    travel = treadmill.speed * (trial.times - trial.times[0])
    markers = trial.markers.copy()
    markers[..., j] += travel[:, None]
    bodies = {}
    for name, g in trial.bodies.items():
        h = g.copy()
        h[:, j, 3] += travel
        bodies[name] = h
    return replace(trial, markers=markers, bodies=bodies)


def estimate_belt(trial: Trial, body: list[str], up: str = "z") -> Treadmill:
    """Belt speed and axis (of the file, whose vertical axis is `up`) from the feet in stance.

    In stance a foot rides the belt: its horizontal velocity stays at −belt for a large part of every stride, a
    sharp peak in the distribution of the lowest markers' velocities. The estimate is that mode (2 cm/s bins, frames
    with |v_z| < 0.2 m/s), refined as the median of the velocities within 0.1 m/s of it; the axis is the horizontal
    one with the larger mode."""
    order = z_up_order(up)
    trial = make_z_up(trial, up)
    shape = [i for i, n in enumerate(trial.marker_names) if n not in body]
    height = np.full(len(shape), np.nan)
    for k, i in enumerate(shape):
        z = trial.markers[:, i, 2]
        if np.isfinite(z).any():
            height[k] = np.median(z[np.isfinite(z)])
    ok = np.isfinite(height)
    if not ok.any():
        raise MocapFormatError(trial.path, "cannot estimate the treadmill belt: no shape marker has data")
    feet = np.array(shape)[ok][height[ok] <= np.quantile(height[ok], 0.25)]
    # the mean frame interval, not the time stamps: exports that round them (the Fukuchi tables: 6/7 ms steps
    # at 150 Hz) put the central differences in two clusters 2.5 % fast and 5 % slow, and the mode is one
    step = (trial.times[-1] - trial.times[0]) / max(len(trial.times) - 1, 1)
    v = np.gradient(trial.markers[:, feet], step, axis=0).reshape(-1, 3)
    v = v[np.isfinite(v).all(axis=1) & (np.abs(v[:, 2]) < 0.2)]
    if len(v) < 50:
        raise MocapFormatError(
            trial.path, "cannot estimate the treadmill belt: too few frames with the feet on the ground"
        )
    best = None
    for j in (0, 1):
        axis_best = None  # per axis the direction with the sharper peak (stance, not swing) ...
        for sign in (1.0, -1.0):
            u = -sign * v[:, j]  # the feet move backwards (−axis) at the belt speed
            u = u[(u > 0.05) & (u < 20.0)]
            if len(u) < 50:
                continue
            hist, edges = np.histogram(u, bins=np.arange(0.05, u.max() + 0.02, 0.02))
            mode = edges[hist.argmax()] + 0.01
            speed = float(np.median(u[np.abs(u - mode) < 0.1]))
            if axis_best is None or hist.max() > axis_best[0]:
                axis_best = (hist.max(), sign * speed, AXES[order[j]])
        # ... and the axis with the faster belt: slow sideways sway piles into one bin more often than a
        # fast belt's stance velocities, so peak heights do not compare across axes
        if axis_best is not None and (best is None or abs(axis_best[1]) > abs(best[1])):
            best = axis_best
    if best is None:
        raise MocapFormatError(trial.path, "cannot estimate the treadmill belt: the feet do not move horizontally")
    return Treadmill(best[1], best[2])


def rigid_clusters(trial: Trial, tolerance: float = RIGID_TOLERANCE_M, min_size: int = 3) -> list[list[str]]:
    """Groups of ≥ `min_size` markers whose pairwise distances vary (std over frames) by less than
    `tolerance` m (complete linkage, so every pair in a group is that rigid), largest first."""
    present = [i for i in range(len(trial.marker_names)) if np.isfinite(trial.markers[:, i]).all(axis=1).any()]
    if len(present) < min_size:
        return []
    step = max(1, trial.n_frames // RIGIDITY_FRAMES)
    pts = trial.markers[::step][:, present]
    with _quiet():
        d = np.linalg.norm(pts[:, :, None] - pts[:, None], axis=-1)
        sd = np.nanstd(d, axis=0)
    sd[~np.isfinite(sd)] = 1e9  # never seen together: not one rigid part
    np.fill_diagonal(sd, 0.0)
    labels = fcluster(linkage(squareform(sd, checks=False), "complete"), tolerance, "distance")
    groups = [[trial.marker_names[present[i]] for i in np.flatnonzero(labels == k)] for k in np.unique(labels)]
    return sorted((g for g in groups if len(g) >= min_size), key=len, reverse=True)


def steadiest(trial: Trial, groups: list[list[str]]) -> list[str]:
    """The group whose centroid velocity varies least: the body that carries the limbs, not a limb."""

    def unsteadiness(g):
        idx = [trial.marker_names.index(n) for n in g]
        with _quiet():
            c = np.nanmean(trial.markers[:, idx], axis=1)
            return float(np.nanmean(np.nanvar(np.diff(c, axis=0) * trial.rate, axis=0)))

    return min(groups, key=unsteadiness)


@dataclass(frozen=True)
class BodyChoice:
    """What `choose_body` decided: a 6D body or body markers, the shape markers, and why."""

    body_name: str | None
    body: list[str] | None
    shape: list[str]
    reason: str
    on_body: list[str] = field(default_factory=list)  # markers carried by a 6D body (not shape)

    def describe(self) -> str:
        """One line for the user, e.g. "body: R.ASIS, L.ASIS, R.PSIS, L.PSIS (most rigid cluster; ...)"."""
        what = f"6D body {self.body_name}" if self.body_name else ", ".join(self.body or [])
        return f"body: {what} ({self.reason}); {len(self.shape)} shape markers"


def choose_body(trial: Trial, roles: MarkerRoles) -> BodyChoice:
    """The body and shape markers of `trial` (already renamed): what `roles` names, checked against the
    trial; else the trial's only 6D body; else the markers the default rule names (`config`); else the
    steadiest of the most rigid marker clusters. MocapFormatError naming the file and the markers missing."""
    names = trial.marker_names
    with_data = [n for i, n in enumerate(names) if np.isfinite(trial.markers[:, i]).all(axis=1).any()]
    if roles.body_name is not None:
        if roles.body_name not in trial.bodies:
            raise MocapFormatError(
                trial.path, f"no 6D body {roles.body_name!r} (the file has {sorted(trial.bodies) or 'none'})"
            )
        body_name, body, reason = roles.body_name, None, "named"
    elif roles.body is not None:
        missing = [n for n in roles.body if n not in names]
        if missing:
            raise MocapFormatError(
                trial.path,
                f"body markers {missing} are not in the file (it has "
                f"{len(names)} markers: {', '.join(names[:12])}{' ...' if len(names) > 12 else ''})",
            )
        body_name, body, reason = None, list(roles.body), "named"
    elif len(trial.bodies) == 1:
        body_name, body, reason = next(iter(trial.bodies)), None, "the file's only 6D body"
    elif len(default_body_markers(names)) >= 3:
        body_name, body, reason = None, default_body_markers(names), "markers named body*"
    else:
        groups = rigid_clusters(trial)
        if not groups:
            raise MocapFormatError(
                trial.path,
                "no body: no marker is named body*, there is no 6D body and no "
                f"group of >= 3 markers moves rigidly (within {RIGID_TOLERANCE_M * 1000:g} mm); "
                "pass --body NAME, --body-markers A,B,C or --markers FILE",
            )
        body_name, body = None, steadiest(trial, groups)
        reason = (
            f"most rigid cluster, the steadiest of {len(groups)}" if len(groups) > 1 else "most rigid cluster"
        ) + "; pass --body-markers to choose"
    # markers on a 6D body (named by the default rule) are not shape either
    on_body = body if body is not None else default_body_markers(names)
    if roles.shape is not None:
        missing = [n for n in roles.shape if n not in names]
        if missing:
            raise MocapFormatError(trial.path, f"shape markers {missing} are not in the file")
        shape = list(roles.shape)
    else:
        shape = [n for n in with_data if n not in on_body]
    if not shape:
        raise MocapFormatError(trial.path, "no shape markers (every marker with data is a body marker)")
    return BodyChoice(
        body_name, body, shape, reason, [] if body is not None else [n for n in on_body if n in with_data]
    )


def select_markers(trial: Trial, keep: list[str]) -> Trial:
    """The trial with only the markers `keep`, in that order."""
    idx = [trial.marker_names.index(n) for n in keep]
    return replace(trial, markers=trial.markers[:, idx], marker_names=list(keep))
