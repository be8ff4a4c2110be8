"""Trial + per-frame / per-stride arrays → one Rerun recording (layout in docs/viewer.md).

Everything is logged columnar (`send_columns`), `log_time` is off and the recording id is derived from the
trial's content, so the same inputs give the same data. Entity paths are relative to an optional prefix
(the importer's `--entity-path-prefix`). Each source (truth, every model) has one style (`style.styles`)
logged as static components on each of its entities. A scalar series gets an empty row at the first
missing frame of every gap, which the viewer draws as a break in the line.
"""

from __future__ import annotations

import contextlib
import hashlib
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import pyarrow as pa
import rerun as rr
from scipy.spatial.transform import Rotation

from .. import threads
from ..atomic import atomic_path, writing_back
from ..config import is_body_marker
from ..errors import AgbrError
from ..se2 import compose, integrate_body_velocity, stride_batch
from ..trial import Trial
from .blueprint import (
    COORDS_D,
    COORDS_V,
    LEGEND_LABEL_Y,
    LEGEND_STEP,
    FramedBlueprint,
    Framing,
    blueprint,
    prefixed,
)
from .skeleton import body_extent, skeleton_edges
from .statics import StaticBatch
from .style import Style, component_colors, component_names, rgba, styles, truth_style

if TYPE_CHECKING:
    from ..pipeline import TrialPrediction

APP_ID = "agbr_rerun"
_STRIP_TYPE = rr.components.LineStrip3DBatch([]).as_arrow_array().type  # Arrow type of one LineStrip3D
_NS = uuid.UUID("5b0f7e2c-3d8e-4d43-9a51-7f6c2b1a0e42")
#: squared Mahalanobis radius of the 90 % region of a 2D Gaussian: chi2(2).ppf(0.9) = −2 ln 0.1
CHI2_2D_90 = -2.0 * np.log(0.1)
ELLIPSE_POINTS = 33
# marker and stick-figure colours that read on the viewer's dark and light themes, apart from the models'
BODY_MARKER_COLOR = "#6d4c41"
SHAPE_MARKER_COLOR = "#ffb300"
SKELETON_COLOR = "#a1887f"


def recording_id_for(trial: Trial, salt: str = "") -> str:
    """Stable recording id (UUID string) from the trial's file name, shape and marker values (BLAKE2b: ~2x
    the speed of SHA-256 here, which matters on a recording's megabytes of markers)."""
    h = hashlib.blake2b(digest_size=32)
    h.update(Path(str(trial.export_path or "")).name.encode())
    h.update(np.ascontiguousarray(trial.times).data)  # the buffers themselves: no copy
    h.update(np.ascontiguousarray(trial.markers).data)
    h.update(salt.encode())
    return str(uuid.uuid5(_NS, h.hexdigest()))


def new_recording(trial: Trial, *, application_id: str = APP_ID, recording_id: str | None = None) -> rr.RecordingStream:
    """A RecordingStream with a fixed id and `log_time` disabled. Raises AgbrError when RERUN=off."""
    # send_properties=False: the automatic properties carry the wall-clock start time
    rec = rr.RecordingStream(
        application_id, recording_id=recording_id or recording_id_for(trial), send_properties=False
    )
    if not rec.is_enabled():
        raise AgbrError("Rerun logging is disabled (environment variable RERUN=off); unset it to write .rrd files")
    rec.set_log_time_enabled(False)
    rec.send_recording_name(Path(str(trial.export_path or "trial")).name)
    return rec


def log_mocap(
    rec: rr.RecordingStream,
    trial: Trial,
    *,
    prefix: str = "",
    extent: float | None = None,
    statics: StaticBatch | None = None,
) -> None:
    """Markers (Points3D per frame, class ids = marker index, names and colours (body / shape markers) via
    an AnnotationContext; names show on hover, not as labels), the stick figure (/world/skeleton, one
    LineStrips3D of segments per frame, `skeleton.skeleton_edges`) and every 6D body (Transform3D per
    frame at /world/bodies/<name>, lost frames skipped). Marker radius: 2.5 % of the robot's size
    (`extent`, m; default `skeleton.body_extent`)."""
    T, M, _ = trial.markers.shape
    path = prefixed(prefix, "/world/markers")
    ok = _finite_rows(trial.markers)
    extent = body_extent(trial.markers) if extent is None else extent
    st = StaticBatch() if statics is None else statics
    body, shape = rgba(BODY_MARKER_COLOR), rgba(SHAPE_MARKER_COLOR)
    colors = [body if is_body_marker(n) else shape for n in trial.marker_names]
    st.annotated_points(path, trial.marker_names, colors, 0.025 * extent)  # one static chunk for both
    seen = ok.ravel()  # (T·M,) frame by frame
    offsets = _offsets_of_groups(seen, M)  # the seen markers of frame i are rows offsets[i]:offsets[i + 1]
    ids = np.tile(np.arange(M, dtype=np.uint16), T)
    if M:  # a 6D export read alone has bodies only
        rec.send_columns(
            path,
            indexes=_index(trial.times, np.arange(T)),
            columns=[
                component_column(
                    rr.Points3D.descriptor_positions(), float_rows(_compress_rows(trial.markers, seen)), offsets
                ),
                component_column(rr.Points3D.descriptor_class_ids(), pa.array(ids[seen]), offsets),
            ],
        )
        log_skeleton(
            rec,
            prefixed(prefix, "/world/skeleton"),
            trial.times,
            trial.markers,
            skeleton_edges(trial.markers, trial.marker_names),
            st,
        )
    for name, g in trial.bodies.items():
        _log_transforms(rec, prefixed(prefix, f"/world/bodies/{name}"), trial.times, g[:, :3, 3], g[:, :3, :3], st)
    if statics is None:
        st.send(rec)


def log_skeleton(
    rec, path: str, times: np.ndarray, markers: np.ndarray, edges: np.ndarray, statics: StaticBatch | None = None
) -> None:
    """Per frame the segments `edges` (E, 2) between markers (T, M, 3) as 2-point line strips; a segment
    with a missing end is left out of that frame. The static style goes to `statics` when given."""
    if not len(edges):
        return
    st = StaticBatch() if statics is None else statics
    st.strips_style(path, rgba(SKELETON_COLOR), 1.5)
    if statics is None:
        st.send(rec)
    T, M, _ = markers.shape
    seen = _finite_rows(markers)  # (T, M)
    ok = seen[:, edges[:, 0]] & seen[:, edges[:, 1]]  # (T, E): both ends seen
    flat = ok.ravel()
    # the segments frame by frame: rows t·M + edge end of the (T·M, 3) markers (np.compress: a boolean index
    # of the (T·E, 2) ends is ~3x slower)
    ends = _compress_rows((np.arange(T)[:, None, None] * M + edges[None]), flat)  # (n, 2)
    n = len(ends)
    pts = markers.reshape(T * M, 3).take(ends.ravel(), axis=0)  # (2n, 3)
    strips = pa.ListArray.from_arrays(np.arange(0, 2 * n + 1, 2, dtype=np.int32), float_rows(pts), type=_STRIP_TYPE)
    rec.send_columns(
        path,
        indexes=_index(times, np.arange(T)),
        columns=[component_column(rr.LineStrips3D.descriptor_strips(), strips, _offsets_of_groups(flat, len(edges)))],
    )


def _log_transforms(rec, path: str, times, t: np.ndarray, R: np.ndarray, statics: StaticBatch, axis_length=0.1):
    ok = np.flatnonzero(_finite_rows(t) & _finite_rows(R.reshape(len(R), 9)))
    statics.axes(path, axis_length)
    if ok.size:
        # quaternions: Rerun converts mat3x3 row by row in Python (~100x slower)
        rec.send_columns(path, indexes=_index(times, ok), columns=_transform_columns(t[ok], quaternions(R[ok])))


def _transform_columns(translation: np.ndarray, quaternion: np.ndarray) -> list[rr.ComponentColumn]:
    """`rr.Transform3D.columns(translation=, quaternion=)` of (N, 3) and (N, 4) (x, y, z, w) arrays: one
    transform per row."""
    return [
        component_column(rr.Transform3D.descriptor_translation(), float_rows(translation)),
        component_column(rr.Transform3D.descriptor_quaternion(), float_rows(quaternion)),
    ]


#: rows of a Gram matrix R Rᵀ within this of the identity count as orthonormal (stricter than scipy's test)
_ORTHO_TOL = 1e-12


def quaternions(R: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (x, y, z, w) of rotation matrices R (N, 3, 3): those of
    `Rotation.from_matrix(R)`. When every matrix is orthonormal with a positive determinant (mocap bodies
    are, to rounding), scipy's own conversion runs without its determinant and orthogonality checks
    (`assume_valid`, ~20x faster, the same values); otherwise scipy checks and orthogonalises them."""
    R = np.asarray(R, float)
    if len(R) == 0:
        return np.zeros((0, 4))
    c = R.reshape(len(R), 9).T  # (9, N): the entries, row by row, each contiguous over the matrices
    rows = (c[0:3], c[3:6], c[6:9])
    orthonormal = True
    for i in range(3):
        for j in range(i, 3):
            g = rows[i][0] * rows[j][0] + rows[i][1] * rows[j][1] + rows[i][2] * rows[j][2]
            orthonormal &= bool(np.all(np.abs(g - (i == j)) <= _ORTHO_TOL))
    r0, r1, r2 = rows
    det = r0[0] * (r1[1] * r2[2] - r1[2] * r2[1]) - r0[1] * (r1[0] * r2[2] - r1[2] * r2[0])
    det = det + r0[2] * (r1[0] * r2[1] - r1[1] * r2[0])
    valid = orthonormal and bool(np.all(det > 0))
    return Rotation.from_matrix(R, assume_valid=valid).as_quat()


def log_body_pose(
    rec: rr.RecordingStream,
    times: np.ndarray,
    pose: np.ndarray,
    *,
    height: float = 0.0,
    prefix: str = "",
    statics: StaticBatch | None = None,
) -> None:
    """Planar body pose (T, 3) = (x, y, θ) as a Transform3D per frame at /world/body (z = `height` m); its
    static axes go to `statics` when given."""
    path = prefixed(prefix, "/world/body")
    st = StaticBatch() if statics is None else statics
    st.axes(path, 0.1)
    if statics is None:
        st.send(rec)
    ok = np.flatnonzero(_finite_rows(pose))
    if ok.size:
        q = Rotation.from_euler("z", pose[ok, 2:3]).as_quat()
        t = np.column_stack([pose[ok, :2], np.full(ok.size, height)])
        rec.send_columns(path, indexes=_index(times, ok), columns=_transform_columns(t, q))


def _finite_rows(a: np.ndarray) -> np.ndarray:
    """Boolean mask (...) of the rows of `a` (..., C) whose C entries are all finite."""
    f = np.isfinite(a)
    if a.shape[-1] > 9:
        return f.all(axis=-1)
    # column by column: `.all(axis=-1)` is ~6x slower on the narrow (T, 3) arrays logged here
    ok = f[..., 0].copy()
    for j in range(1, a.shape[-1]):
        ok &= f[..., j]
    return ok


#: index columns built while one recording is logged (`_shared_index`), keyed by the frames they index:
#: the per-frame entities share a handful of row sets, the per-stride entities that of the stride starts
_INDEX_CACHE: dict[bytes, list[rr.TimeColumn]] | None = None


def _index(times: np.ndarray, frames: np.ndarray) -> list[rr.TimeColumn]:
    """The `frame` and `time` index columns of rows at `frames` (built once per distinct `frames` inside
    `_shared_index`)."""
    frames = np.asarray(frames, np.int64)
    key = frames.tobytes() if _INDEX_CACHE is not None else None
    if key is not None and (hit := _INDEX_CACHE.get(key)) is not None:
        return hit
    # integer nanoseconds: Rerun's float path is slower and truncates (1/120 s → 8333333 ns, 2/120 → 16666666)
    ns = np.round(times[frames] * 1e9).astype("timedelta64[ns]")
    cols = [rr.TimeColumn("frame", sequence=frames), rr.TimeColumn("time", duration=ns)]
    if key is not None:
        _INDEX_CACHE[key] = cols
    return cols


@contextlib.contextmanager
def _shared_index():
    """While active, `_index` reuses the columns of frames it has built (one recording: one `times`)."""
    global _INDEX_CACHE
    outer = _INDEX_CACHE
    _INDEX_CACHE = {} if outer is None else outer
    try:
        yield
    finally:
        _INDEX_CACHE = outer


def gap_rows(ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows to log for a series whose rows `ok` (N,) hold data: (rows (R,), has_data (R,)). Every data row,
    plus the first missing row of each gap between two data rows, which is logged empty (a line break)."""
    ok = np.asarray(ok, bool)
    brk = np.zeros_like(ok)
    if ok.any():
        last = np.flatnonzero(ok)[-1]
        brk[1:] = ok[:-1] & ~ok[1:]
        brk[last:] = False  # nothing after the last data row: no break needed
    rows = np.flatnonzero(ok | brk)
    return rows, ok[rows]


def send_series(
    rec,
    path: str,
    times: np.ndarray,
    frames: np.ndarray,
    values: np.ndarray,
    gaps: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """Scalars `values` (N,) or (N, K) at `frames` (N,) to `path`: rows with a NaN are skipped and every gap
    in the data gets one empty row (see `gap_rows`; pass `gaps` of the rows without NaN when already
    computed)."""
    values = np.asarray(values, float)
    if gaps is None:
        gaps = gap_rows(np.isfinite(values) if values.ndim == 1 else _finite_rows(values))
    rows, has = gaps
    if not has.any():
        return
    kept = rows[has]
    data = values if len(kept) == len(values) else np.take(values, kept, axis=0)  # all rows hold data: no copy
    _send_rows(rec, path, times, frames[rows], has, data)


def _send_rows(rec, path: str, times: np.ndarray, frames: np.ndarray, has: np.ndarray, data: np.ndarray) -> None:
    """Scalars rows at `frames` (R,): row r holds the next row of `data` (N,) or (N, K) where `has[r]`, else
    nothing (a line break); N = has.sum()."""
    K = 1 if data.ndim == 1 else data.shape[1]
    if has.all():
        offsets = np.arange(0, K * len(has) + 1, K, dtype=np.int32)
    else:
        offsets = np.zeros(len(has) + 1, np.int32)
        np.cumsum(has, out=offsets[1:])
        offsets *= K
    rec.send_columns(path, indexes=_index(times, frames), columns=[scalars_column(data.ravel(), offsets)])


class _Arrow:
    """A ready Arrow array as a component batch (`rr.ComponentColumn` takes any object with
    `as_arrow_array`)."""

    __slots__ = ("array",)

    def __init__(self, array: pa.Array) -> None:
        self.array = array

    def as_arrow_array(self) -> pa.Array:
        return self.array


_SCALARS = rr.Scalars.descriptor_scalars()
_F32 = pa.field("item", pa.float32(), nullable=False)


def component_column(descriptor, array: pa.Array, offsets: np.ndarray | None = None) -> rr.ComponentColumn:
    """The column of one component: the values `array` cut into rows at `offsets` (int32 (R + 1,), from 0;
    default one value per row), for `send_columns` without an archetype's per-call conversions."""
    return rr.ComponentColumn(descriptor, _Arrow(array), offsets=offsets)


def float_rows(a: np.ndarray) -> pa.Array:
    """(N, k) values as Arrow fixed-size lists of k float32 (the layout of Rerun's Vec3D, quaternions)."""
    a = np.ascontiguousarray(a, np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(a.ravel()), type=pa.list_(_F32, a.shape[1]))


def _compress_rows(a: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The rows a.reshape(-1, C)[keep] (`np.compress`: a boolean index of a 3D array is ~8x slower)."""
    return np.compress(keep, a.reshape(-1, a.shape[-1]), axis=0)


def _offsets_of_groups(keep: np.ndarray, size: int) -> np.ndarray:
    """int32 offsets (G + 1,) of the kept items when `keep` (G·size,) lists groups of `size` items in turn:
    the kept items of group g are offsets[g]:offsets[g + 1] of the kept ones."""
    c = np.zeros(len(keep) + 1, np.int32)
    np.cumsum(keep, out=c[1:])
    return c[::size].copy() if size else np.zeros(1, np.int32)


def scalars_column(values: np.ndarray, offsets: np.ndarray) -> rr.ComponentColumn:
    """The `Scalars:scalars` column of rows `values[offsets[i]:offsets[i + 1]]` (float64 values (N,), int32
    offsets (R + 1,)): what `rr.Scalars.columns(scalars=values).partition(np.diff(offsets))` builds, without
    its per-call conversions (~4x faster)."""
    return rr.ComponentColumn(_SCALARS, _Arrow(pa.array(np.asarray(values, np.float64))), offsets=offsets)


def log_series_style(
    rec,
    path: str,
    style: Style,
    *,
    names: Sequence[str] | None = None,
    colors: np.ndarray | None = None,
    points: bool = False,
    statics: StaticBatch | None = None,
) -> None:
    """Static SeriesLines (or SeriesPoints when `points`) of `style` at `path` (several series: `names`,
    `colors`); collected in `statics` when given, else logged now."""
    st = StaticBatch() if statics is None else statics
    if points:
        st.series_points(path, style.color, style.label, 2.5)
    else:
        st.series_lines(
            path,
            [style.color] if colors is None else colors,
            [style.label] if names is None else list(names),
            [style.width] * (1 if names is None else len(names)),
        )
    if statics is None:
        st.send(rec)


def log_scalars(
    rec: rr.RecordingStream,
    path: str,
    times: np.ndarray,
    frames: np.ndarray,
    values: np.ndarray,
    names: Sequence[str],
    style: Style | None = None,
    statics: StaticBatch | None = None,
) -> None:
    """One entity per column: `<path>/<names[j]>` gets values[:, j] at `frames` (N,); rows with NaN are
    skipped and each gap gets an empty row (a line break); with `style` also the static SeriesLines (into
    `statics` when given)."""
    values = np.asarray(values, float)
    finite = np.isfinite(values)
    prev, gaps = None, None
    for j, n in enumerate(names):
        ok = finite[:, j]
        if style is not None:
            log_series_style(rec, f"{path}/{n}", style, statics=statics)
        if ok.any():
            if prev is None or not np.array_equal(ok, prev):
                # the columns usually share one mask: the rows are then found once
                gaps, prev = gap_rows(ok), ok
            send_series(rec, f"{path}/{n}", times, frames, values[:, j], gaps)


def log_velocity(
    rec: rr.RecordingStream,
    source: str,
    times: np.ndarray,
    v: np.ndarray,
    *,
    prefix: str = "",
    style: Style | None = None,
    statics: StaticBatch | None = None,
) -> None:
    """Per-frame body velocity (T, 3) at /velocity/<source>/{vx,vy,omega} (m/s, m/s, rad/s)."""
    frames = np.arange(len(times))
    log_scalars(rec, prefixed(prefix, f"/velocity/{source}"), times, frames, v, COORDS_V, style, statics)


def log_stride_values(
    rec,
    path: str,
    times: np.ndarray,
    stride_starts: np.ndarray,
    values: np.ndarray,
    style: Style | None = None,
    statics: StaticBatch | None = None,
) -> None:
    """Per-stride (S, 3) values at `<path>/{x,y,theta}`, stamped at each stride's start frame/time (a stride
    without a value, e.g. across a data gap, breaks the line)."""
    s = np.asarray(stride_starts[:-1], np.int64)
    log_scalars(rec, path, times, s, values, COORDS_D, style, statics)


class FlatPaths(NamedTuple):
    """Several paths as one array: path i is points[offsets[i]:offsets[i + 1]] (points (P, C), C ≥ 2 with
    x, y first; lengths (S,) points per path)."""

    points: np.ndarray
    lengths: np.ndarray

    def split(self) -> list[np.ndarray]:
        return np.split(self.points, np.cumsum(self.lengths)[:-1]) if len(self.lengths) else []


def predicted_paths(pose: np.ndarray, v: np.ndarray, stride_starts: np.ndarray, dt: float) -> FlatPaths:
    """Per stride the planar path (L_i + 1, 3) obtained by integrating v (T, 3) over the stride from the
    true stride-start pose. Strides are padded to one batch (zero velocity adds nothing), then cut."""
    s = np.asarray(stride_starts, np.int64)
    if len(s) < 2:
        return FlatPaths(np.zeros((0, 3)), np.zeros(0, np.int64))
    batch = stride_batch(s)
    local = integrate_body_velocity(batch.gather(v, fill=0.0), dt)  # (S, L + 1, 3)
    world = compose(pose[s[:-1], None], local)
    keep = np.arange(world.shape[1])[None, :] <= batch.lengths[:, None]  # the first L_i + 1 poses of stride i
    return FlatPaths(_compress_rows(world, keep.ravel()), batch.lengths + 1)


def true_paths(pose: np.ndarray, stride_starts: np.ndarray) -> FlatPaths:
    """Per stride the measured planar pose over frames [start, next start] (inclusive when present), the
    rows of `pose` gathered at once."""
    s = np.asarray(stride_starts, np.int64)
    if len(s) < 2:
        return FlatPaths(np.zeros((0, pose.shape[1])), np.zeros(0, np.int64))
    first, end = s[:-1], np.minimum(s[1:] + 1, len(pose))
    lengths = np.maximum(end - first, 0)
    # frame of each point: its stride's first frame plus its place in the stride
    starts_of = np.repeat(first - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    return FlatPaths(pose.take(starts_of + np.arange(int(lengths.sum())), axis=0), lengths)


def _strips(paths: FlatPaths, height: float) -> pa.Array:
    """One Arrow LineStrip3D array from planar paths (x, y, ...) drawn at z = `height`, non-finite points
    dropped."""
    flat, lengths = paths
    ok = _finite_rows(flat[:, :2])
    if not ok.all():
        sid = np.repeat(np.arange(len(lengths)), lengths)
        lengths = np.bincount(sid[ok], minlength=len(lengths))
        flat = np.compress(ok, flat, axis=0)
    pts = np.column_stack([flat[:, :2], np.full(len(flat), height)])
    # one Arrow list array from the flat points and offsets: a list of strips is converted strip by strip
    return pa.ListArray.from_arrays(np.r_[0, np.cumsum(lengths)].astype(np.int32), float_rows(pts), type=_STRIP_TYPE)


def log_paths(
    rec,
    path: str,
    times: np.ndarray,
    stride_starts: np.ndarray,
    paths: FlatPaths,
    *,
    height: float = 0.0,
    style: Style | None = None,
    statics: StaticBatch | None = None,
) -> None:
    """One LineStrips3D row per stride (planar paths drawn at z = `height`, stamped at the stride's start
    frame), non-finite points dropped; with `style` its colour and width as static components (into
    `statics` when given)."""
    if not len(paths.lengths):
        return
    if style is not None:
        st = StaticBatch() if statics is None else statics
        st.strips_style(path, style.color, style.width)
        if statics is None:
            st.send(rec)
    strips = _strips(paths, height)
    rec.send_columns(
        path,
        indexes=_index(times, np.asarray(stride_starts[:-1], np.int64)),
        columns=[component_column(rr.LineStrips3D.descriptor_strips(), strips)],
    )


def uncertainty_ellipses(
    pose: np.ndarray, stride_starts: np.ndarray, disp: np.ndarray, cov: np.ndarray, n: int = ELLIPSE_POINTS
) -> np.ndarray:
    """(S, n, 2) world-frame outline of the 90 % region of each stride's predicted end (x, y): the ellipse
    {d : (d − disp)ᵀ Σ⁻¹ (d − disp) = chi2₂(0.9)} with Σ = cov[:, :2, :2] in the stride-start frame, moved
    into the world by the true stride-start pose. Strides without a finite covariance are NaN."""
    s = np.asarray(stride_starts[:-1], np.int64)
    C = np.asarray(cov, float)[:, :2, :2]
    good = _finite_rows(C.reshape(len(C), 4)) & _finite_rows(np.asarray(disp, float)[:, :2])
    C = np.where(good[:, None, None], C, np.eye(2))
    lam, vec = np.linalg.eigh(0.5 * (C + np.swapaxes(C, 1, 2)))
    axes = vec * np.sqrt(np.clip(lam, 0.0, None) * CHI2_2D_90)[:, None, :]  # columns: scaled principal axes
    a = np.linspace(0.0, 2 * np.pi, n)
    circle = np.stack([np.cos(a), np.sin(a)])  # (2, n)
    local = np.asarray(disp, float)[:, None, :2] + np.einsum("sij,jn->sni", axes, circle)
    c, si = np.cos(pose[s, 2])[:, None], np.sin(pose[s, 2])[:, None]
    world = np.stack(
        [pose[s, 0:1] + c * local[..., 0] - si * local[..., 1], pose[s, 1:2] + si * local[..., 0] + c * local[..., 1]],
        axis=-1,
    )
    world[~good] = np.nan
    return world


def log_stride_starts(
    rec,
    path: str,
    times: np.ndarray,
    pose: np.ndarray,
    stride_starts: np.ndarray,
    *,
    height: float,
    radius: float,
    statics: StaticBatch | None = None,
) -> None:
    """One point per stride at its true start pose (stamped at the start frame): the stride starts. The
    static style goes to `statics` when given."""
    s = np.asarray(stride_starts[:-1], np.int64)
    ok = _finite_rows(pose[s, :2])
    if not ok.any():
        return
    st = StaticBatch() if statics is None else statics
    st.points_style(path, truth_style("truth").color, radius)
    if statics is None:
        st.send(rec)
    pts = np.column_stack([pose[s[ok], :2], np.full(ok.sum(), height)])
    positions = component_column(rr.Points3D.descriptor_positions(), float_rows(pts))
    rec.send_columns(path, indexes=_index(times, s[ok]), columns=[positions])


def log_weights(
    rec,
    path: str,
    times: np.ndarray,
    weights: np.ndarray,
    stride_starts: np.ndarray | None = None,
    style: Style | None = None,
    statics: StaticBatch | None = None,
) -> None:
    """Branch weights (T, K) at `<path>/weights` (one named, coloured series per component k00…, rows with
    NaN skipped, gaps broken), the dominant component at `<path>/dominant` (points), the weight entropy
    (nats) at `<path>/entropy`, and per stride the mean weights at `<path>/stride_mean`."""
    W = np.asarray(weights, float)
    K = W.shape[1]
    names, colors = component_names(K), component_colors(K)
    style = style or Style("model", (200, 200, 200, 255), 1.5)
    ok = _finite_rows(W)
    st = StaticBatch() if statics is None else statics
    for e in ("weights", "stride_mean"):
        st.series_lines(f"{path}/{e}", colors, names, [1.5] * K)
    dom = Style(f"{style.label} dominant branch", style.color, style.width)
    log_series_style(rec, f"{path}/dominant", dom, points=True, statics=st)
    log_series_style(
        rec, f"{path}/entropy", Style(f"{style.label} entropy (nats)", style.color, style.width), statics=st
    )
    if statics is None:
        st.send(rec)
    if not ok.any():
        return
    rows, has = gap_rows(ok)
    Wk = W if ok.all() else np.compress(ok, W, axis=0)  # the rows with weights, in order
    # the three series share their rows: data at every frame with weights, a break at each gap
    _send_rows(rec, f"{path}/weights", times, rows, has, Wk)
    _send_rows(rec, f"{path}/dominant", times, rows, has, Wk.argmax(1).astype(float))
    # −Σ w log w with 0 log 0 = 0: log(1) = 0 where w = 0 (a masked `np.log(..., where=)` runs ~8x slower)
    logW = np.log(np.where(Wk > 0, Wk, 1.0))
    _send_rows(rec, f"{path}/entropy", times, rows, has, -np.einsum("ij,ij->i", Wk, logW))
    if stride_starts is not None and len(stride_starts) > 1:
        mean = stride_mean(W, stride_starts, ok)
        send_series(rec, f"{path}/stride_mean", times, np.asarray(stride_starts[:-1], np.int64), mean)


def stride_mean(values: np.ndarray, stride_starts: np.ndarray, ok: np.ndarray | None = None) -> np.ndarray:
    """(S, K) mean of per-frame rows (T, K) over each stride's frames, ignoring NaN rows (`ok`, (T,), the rows
    without NaN, when already known)."""
    s = np.asarray(stride_starts, np.int64)
    ok = _finite_rows(values) if ok is None else ok
    sums = np.add.reduceat(values if ok.all() else np.where(ok[:, None], values, 0.0), s[:-1], axis=0)
    cnt = np.add.reduceat(ok.astype(float), s[:-1])
    sums[np.diff(s) == 0] = 0.0  # reduceat returns the element itself for empty ranges
    cnt[np.diff(s) == 0] = 0.0
    with np.errstate(invalid="ignore", divide="ignore"):
        return sums / cnt[:, None]


def log_summary(rec, markdown: str, *, prefix: str = "", statics: StaticBatch | None = None) -> None:
    """Static markdown TextDocument at /summary (into `statics` when given)."""
    st = StaticBatch() if statics is None else statics
    st.text(prefixed(prefix, "/summary"), markdown, str(rr.MediaType.MARKDOWN))
    if statics is None:
        st.send(rec)


def _as_dict(predictions) -> dict[str, TrialPrediction]:
    return dict(predictions) if isinstance(predictions, Mapping) else {p.model_name: p for p in predictions}


def log_legend(rec, path: str, sources: Mapping[str, Style], statics: StaticBatch | None = None) -> None:
    """Static legend for the 3D views: one short line per source in its colour and width, labelled with its
    name, side by side (a 2D view of `path`; into `statics` when given)."""
    st = StaticBatch() if statics is None else statics
    sty = list(sources.values())
    st.legend(path, [s.color for s in sty], [s.label for s in sty], [s.width for s in sty], LEGEND_STEP, LEGEND_LABEL_Y)
    if statics is None:
        st.send(rec)


def framing(trial: Trial, predictions: Mapping[str, TrialPrediction], pose: np.ndarray | None = None) -> Framing:
    """What the layout needs to frame this trial: the robot's size and height, where the body starts, the
    bounds of the whole path and the median stride duration."""
    first = next(iter(predictions.values()), None)
    pose = first.pose if first is not None else pose
    extent = body_extent(trial.markers)
    height = _body_height(trial)
    stride_s = None
    if first is not None and len(first.stride_starts) > 1:
        stride_s = float(np.median(np.diff(np.asarray(first.stride_starts)))) / trial.rate
    lo = hi = start = None
    if pose is not None and np.isfinite(pose[:, :2]).any():
        ok = _finite_rows(pose[:, :2])
        xy = pose[ok, :2]
        lo, hi, start = xy.min(axis=0), xy.max(axis=0), (*xy[0], height)
    return Framing(
        extent=extent,
        height=height,
        rate=float(trial.rate),
        stride_s=stride_s,
        path_lo=None if lo is None else tuple(lo),
        path_hi=None if hi is None else tuple(hi),
        body_start=start,
    )


def recording_blueprint(trial: Trial, predictions=(), *, pose: np.ndarray | None = None, prefix: str = ""):
    """The default layout of this trial's recording (`blueprint.blueprint`, framed by `framing`)."""
    preds = _as_dict(predictions)
    return blueprint(
        list(preds),
        [n for n, p in preds.items() if p.weights is not None],
        prefix=prefix,
        framing=framing(trial, preds, pose),
    )


def log_annotated_trial(
    rec: rr.RecordingStream,
    trial: Trial,
    predictions: Sequence[TrialPrediction] | Mapping[str, TrialPrediction] = (),
    *,
    summary: str | None = None,
    pose: np.ndarray | None = None,
    v_body: np.ndarray | None = None,
    prefix: str = "",
    frame: Framing | None = None,
) -> None:
    """Log a whole annotated trial: mocap and stick figure, body pose and measured velocity (from the first
    prediction, or the `pose` / `v_body` arrays), stride starts, then per model its rollout velocity,
    per-stride paths (and their 90 % uncertainty ellipses when the prediction has `disp_cov`),
    displacements, residuals and branch weights, the legend and the summary. `predictions` maps model
    name → TrialPrediction (a sequence uses each `model_name`). The robot's size and height come from
    `frame` (`framing`) when given. The static styles of all entities are sent together at the end."""
    with _shared_index():
        _log_annotated_trial(rec, trial, predictions, summary, pose, v_body, prefix, frame)


def _log_annotated_trial(rec, trial, predictions, summary, pose, v_body, prefix, frame) -> None:
    preds = _as_dict(predictions)
    for name, p in preds.items():
        check_prediction(name, p, trial.n_frames)
    P = lambda path: prefixed(prefix, path)  # noqa: E731
    extent = body_extent(trial.markers) if frame is None else frame.extent
    height = _body_height(trial) if frame is None else frame.height
    st = StaticBatch()
    log_mocap(rec, trial, prefix=prefix, extent=extent, statics=st)
    st.send(rec)
    first = next(iter(preds.values()), None)
    if first is not None:
        pose, v_body = first.pose, first.v_body
    times = trial.times
    sty = styles(list(preds))
    legend = {"truth": sty["truth"]} if pose is not None or v_body is not None else {}
    if pose is not None:
        log_body_pose(rec, times, pose, height=height, prefix=prefix, statics=st)
    if v_body is not None:
        log_velocity(rec, "truth", times, v_body, prefix=prefix, style=sty["truth"], statics=st)
    logged_segmentations: list[np.ndarray] = []
    for name, p in preds.items():
        starts = np.asarray(p.stride_starts, np.int64)
        log_velocity(rec, name, times, p.v_rollout, prefix=prefix, style=sty[name], statics=st)
        if not any(np.array_equal(starts, seen) for seen in logged_segmentations):
            # a segmentation not logged yet (the first model's is plain "truth") gets its own truth entity
            tname = "truth" if not logged_segmentations else f"truth_{name}"
            tstyle = truth_style(tname)
            logged_segmentations.append(starts)
            log_stride_values(rec, P(f"/stride/{tname}"), times, starts, p.disp_true, tstyle, st)
            tpaths = true_paths(p.pose, starts)
            log_paths(rec, P(f"/world/path/{tname}"), times, starts, tpaths, height=height, style=tstyle, statics=st)
            if tname == "truth" and len(starts) > 1:
                log_stride_starts(
                    rec,
                    P("/world/stride_start"),
                    times,
                    p.pose,
                    starts,
                    height=height,
                    radius=0.04 * extent,
                    statics=st,
                )
        log_stride_values(rec, P(f"/stride/{name}"), times, starts, p.disp_pred, sty[name], st)
        resid = np.asarray(p.disp_pred) - np.asarray(p.disp_true)
        log_stride_values(rec, P(f"/residual/{name}"), times, starts, resid, sty[name], st)
        paths = predicted_paths(p.pose, p.v_rollout, starts, 1.0 / trial.rate)
        log_paths(rec, P(f"/world/path/{name}"), times, starts, paths, height=height, style=sty[name], statics=st)
        cov = getattr(p, "disp_cov", None)
        if cov is not None and len(starts) > 1:
            ell = uncertainty_ellipses(p.pose, starts, p.disp_pred, cov)
            log_paths(
                rec,
                P(f"/world/uncertainty/{name}"),
                times,
                starts,
                FlatPaths(ell.reshape(-1, 2), np.full(len(ell), ell.shape[1])),
                height=height,
                style=Style(sty[name].label, sty[name].color, 1.0),
                statics=st,
            )
        if p.weights is not None:
            log_weights(rec, P(f"/branch/{name}"), times, p.weights, starts, style=sty[name], statics=st)
        legend[name] = sty[name]
        st.send(rec)
    if legend:
        log_legend(rec, P("/legend"), legend, st)
    if summary is not None:
        log_summary(rec, summary, prefix=prefix, statics=st)
    st.send(rec)


def check_prediction(name: str, p: TrialPrediction, n_frames: int) -> None:
    """AgbrError unless `p` describes `n_frames` frames and len(stride_starts) − 1 strides, so a malformed
    prediction fails before anything is logged, naming the model and the field."""
    starts = np.asarray(p.stride_starts)
    S = max(len(starts) - 1, 0)
    shapes = {
        "pose": (n_frames, 3),
        "v_body": (n_frames, 3),
        "v_rollout": (n_frames, 3),
        "disp_true": (S, 3),
        "disp_pred": (S, 3),
    }
    if getattr(p, "disp_cov", None) is not None:
        shapes["disp_cov"] = (S, 3, 3)
    bad = [f"{k} {np.shape(getattr(p, k))} (expected {v})" for k, v in shapes.items() if np.shape(getattr(p, k)) != v]
    if p.weights is not None and (np.ndim(p.weights) != 2 or len(p.weights) != n_frames):
        bad.append(f"weights {np.shape(p.weights)} (expected ({n_frames}, K))")
    if S and (starts.min() < 0 or starts.max() > n_frames or np.any(np.diff(starts) < 0)):
        bad.append(f"stride_starts outside 0..{n_frames} or decreasing")
    if bad:
        raise AgbrError(f"prediction {name!r} does not fit the trial ({n_frames} frames): " + "; ".join(bad))


def _body_height(trial: Trial) -> float:
    """Median height (m) of the body markers (or of all markers), where the planar body frame is drawn."""
    idx = [i for i, n in enumerate(trial.marker_names) if is_body_marker(n)] or slice(None)
    z = trial.markers[:, idx, 2]
    return float(np.nanmedian(z)) if np.isfinite(z).any() else 0.0


def write_rrd(
    path: str | Path,
    trial: Trial,
    predictions: Sequence[TrialPrediction] | Mapping[str, TrialPrediction] = (),
    *,
    summary: str | None = None,
    pose: np.ndarray | None = None,
    v_body: np.ndarray | None = None,
) -> Path:
    """Write one trial's annotated recording to `path` (atomically) with the embedded default blueprint (the
    layout of `recording_blueprint`, logged from its cached chunks: `blueprint.FramedBlueprint`)."""
    if trial.times.size and not (np.all(np.isfinite(trial.times)) and np.abs(trial.times).max() * 1e9 < 2**63):
        # Rerun's time index is int64 ns: it would drop every column of such a recording with only a warning
        raise AgbrError(f"{trial.path or 'trial'}: a .rrd needs finite frame times within 2^63 ns (292 years)")
    preds = _as_dict(predictions)
    # the id's hash runs without the GIL (hashlib on large buffers) while the layout is framed
    rid = threads.background(recording_id_for, trial)
    frame = framing(trial, preds, pose)
    bp = FramedBlueprint(list(preds), [n for n, p in preds.items() if p.weights is not None], framing=frame)
    rec = new_recording(trial, recording_id=rid.result())
    with atomic_path(path) as tmp:
        rec.save(str(tmp))
        # what `save(..., default_blueprint=bp)` writes (the layout, then "make it the default, not active"),
        # but encoded by the file sink's thread while the data is computed, not inside `save`
        rec.send_blueprint(bp, make_active=False, make_default=True)
        log_annotated_trial(rec, trial, preds, summary=summary, pose=pose, v_body=v_body, frame=frame)
        # the data written so far goes to the disk while Rerun finishes encoding: the atomic write's closing
        # fsync waits for the tail only
        with writing_back(tmp):
            rec.flush()
            rec.disconnect()
    return Path(path)
