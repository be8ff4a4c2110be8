"""Trial + per-frame / per-stride arrays → one Rerun recording (layout in docs/viewer.md).

Everything is logged columnar (`send_columns`), `log_time` is off and the recording id is derived from the
trial's content, so the same inputs give the same data. Entity paths are relative to an optional prefix
(the importer's `--entity-path-prefix`).
"""
from __future__ import annotations

import hashlib
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import rerun as rr
from scipy.spatial.transform import Rotation
from rerun.encodings import Vec3DBatch

from ..atomic import atomic_path
from ..config import is_body_marker
from ..errors import AgbrError
from .blueprint import COORDS_D, COORDS_V, prefixed
from ..se2 import compose, integrate_body_velocity, stride_batch
from ..trial import Trial
from .blueprint import shared_blueprint

if TYPE_CHECKING:
    from ..pipeline import TrialPrediction

APP_ID = "agbr_rerun"
_STRIP_TYPE = rr.components.LineStrip3DBatch([]).as_arrow_array().type  # Arrow type of one LineStrip3D
_NS = uuid.UUID("5b0f7e2c-3d8e-4d43-9a51-7f6c2b1a0e42")


def recording_id_for(trial: Trial, salt: str = "") -> str:
    """Stable recording id (UUID string) from the trial's file name, shape and marker values."""
    h = hashlib.sha256()
    h.update(Path(str(trial.path or "")).name.encode())
    h.update(np.ascontiguousarray(trial.times).tobytes())
    h.update(np.ascontiguousarray(trial.markers).tobytes())
    h.update(salt.encode())
    return str(uuid.uuid5(_NS, h.hexdigest()))


def new_recording(
    trial: Trial, *, application_id: str = APP_ID, recording_id: str | None = None
) -> rr.RecordingStream:
    """A RecordingStream with a fixed id and `log_time` disabled. Raises AgbrError when RERUN=off."""
    # send_properties=False: the automatic properties carry the wall-clock start time
    rec = rr.RecordingStream(
        application_id, recording_id=recording_id or recording_id_for(trial), send_properties=False
    )
    if not rec.is_enabled():
        raise AgbrError("Rerun logging is disabled (environment variable RERUN=off); unset it to write .rrd files")
    rec.set_log_time_enabled(False)
    rec.send_recording_name(Path(str(trial.path or "trial")).name)
    return rec


def log_mocap(rec: rr.RecordingStream, trial: Trial, *, prefix: str = "") -> None:
    """Markers (Points3D per frame, class ids = marker index, labels via an AnnotationContext) and every
    6D body (Transform3D per frame at /world/bodies/<name>, lost frames skipped)."""
    T, M, _ = trial.markers.shape
    path = prefixed(prefix, "/world/markers")
    ok = _finite_rows(trial.markers)
    rec.log(
        path,
        rr.AnnotationContext([rr.ClassDescription(info=rr.AnnotationInfo(id=i, label=n))
                              for i, n in enumerate(trial.marker_names)]),
        static=True,
    )
    cols = rr.Points3D.columns(
        positions=trial.markers[ok], class_ids=np.broadcast_to(np.arange(M, dtype=np.uint16), (T, M))[ok]
    )
    rec.send_columns(path, indexes=_index(trial.times, np.arange(T)), columns=cols.partition(ok.sum(axis=1)))
    for name, g in trial.bodies.items():
        _log_transforms(rec, prefixed(prefix, f"/world/bodies/{name}"), trial.times, g[:, :3, 3], g[:, :3, :3])


def _log_transforms(rec, path: str, times: np.ndarray, t: np.ndarray, R: np.ndarray, axis_length: float = 0.1):
    ok = np.flatnonzero(_finite_rows(t) & _finite_rows(R.reshape(len(R), 9)))
    rec.log(path, rr.TransformAxes3D(axis_length), static=True)
    if ok.size:
        # quaternions: Rerun converts mat3x3 row by row in Python (~100x slower); scipy gives x, y, z, w
        q = Rotation.from_matrix(R[ok]).as_quat()
        rec.send_columns(path, indexes=_index(times, ok), columns=rr.Transform3D.columns(translation=t[ok], quaternion=q))


def log_body_pose(
    rec: rr.RecordingStream, times: np.ndarray, pose: np.ndarray, *, height: float = 0.0, prefix: str = ""
) -> None:
    """Planar body pose (T, 3) = (x, y, θ) as a Transform3D per frame at /world/body (z = `height` m)."""
    path = prefixed(prefix, "/world/body")
    rec.log(path, rr.TransformAxes3D(0.1), static=True)
    ok = np.flatnonzero(_finite_rows(pose))
    if ok.size:
        q = Rotation.from_euler("z", pose[ok, 2:3]).as_quat()
        t = np.column_stack([pose[ok, :2], np.full(ok.size, height)])
        rec.send_columns(path, indexes=_index(times, ok), columns=rr.Transform3D.columns(translation=t, quaternion=q))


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


def _index(times: np.ndarray, frames: np.ndarray, strides: np.ndarray | None = None) -> list[rr.TimeColumn]:
    # integer nanoseconds: Rerun's float path is slower and truncates (1/120 s → 8333333 ns, 2/120 → 16666666)
    ns = np.round(times[frames] * 1e9).astype("timedelta64[ns]")
    cols = [rr.TimeColumn("frame", sequence=frames), rr.TimeColumn("time", duration=ns)]
    return cols if strides is None else [rr.TimeColumn("stride", sequence=strides), *cols]


def log_scalars(
    rec: rr.RecordingStream, path: str, times: np.ndarray, frames: np.ndarray, values: np.ndarray,
    names: Sequence[str], strides: np.ndarray | None = None,
) -> None:
    """One entity per column: `<path>/<names[j]>` gets values[:, j] at `frames` (and `strides`) (N,);
    rows with NaN are skipped."""
    values = np.asarray(values, float)
    finite = np.isfinite(values)
    prev = None
    for j, n in enumerate(names):
        ok = finite[:, j]
        if ok.any():
            if prev is None or not np.array_equal(ok, prev):
                # the columns usually share one mask: the index columns are then built once
                idx, prev = _index(times, frames[ok], None if strides is None else strides[ok]), ok
            rec.send_columns(f"{path}/{n}", indexes=idx, columns=rr.Scalars.columns(scalars=values[ok, j]))


def log_velocity(rec: rr.RecordingStream, source: str, times: np.ndarray, v: np.ndarray, *, prefix: str = "") -> None:
    """Per-frame body velocity (T, 3) at /velocity/<source>/{vx,vy,omega} (m/s, m/s, rad/s)."""
    log_scalars(rec, prefixed(prefix, f"/velocity/{source}"), times, np.arange(len(times)), v, COORDS_V)


def log_stride_values(rec, path: str, times: np.ndarray, stride_starts: np.ndarray, values: np.ndarray) -> None:
    """Per-stride (S, 3) values at `<path>/{x,y,theta}`, indexed by stride and by each stride's start
    frame/time (so in a frame view the plot shows the current stride's value)."""
    s = np.asarray(stride_starts[:-1], np.int64)
    log_scalars(rec, path, times, s, values, COORDS_D, strides=np.arange(len(s)))


def predicted_paths(pose: np.ndarray, v: np.ndarray, stride_starts: np.ndarray, dt: float) -> list[np.ndarray]:
    """Per stride the planar path (L_i + 1, 3) obtained by integrating v (T, 3) over the stride from the
    true stride-start pose. Strides are padded to one batch (zero velocity adds nothing), then cut."""
    s = np.asarray(stride_starts, np.int64)
    if len(s) < 2:
        return []
    batch = stride_batch(s)
    local = integrate_body_velocity(batch.gather(v, fill=0.0), dt)
    world = compose(pose[s[:-1], None], local)
    return [world[i, : n + 1] for i, n in enumerate(batch.lengths)]


def true_paths(pose: np.ndarray, stride_starts: np.ndarray) -> list[np.ndarray]:
    """Per stride the measured planar pose over frames [start, next start] (inclusive when present)."""
    s = np.asarray(stride_starts, np.int64)
    return [pose[a : min(b + 1, len(pose))] for a, b in zip(s[:-1], s[1:])]


def log_paths(
    rec, path: str, times: np.ndarray, stride_starts: np.ndarray, paths: Sequence[np.ndarray], *, height: float = 0.0
) -> None:
    """One LineStrips3D row per stride (planar paths drawn at z = `height`), non-finite points dropped."""
    if not len(paths):
        return
    flat = np.concatenate(paths)
    sid = np.repeat(np.arange(len(paths)), [len(p) for p in paths])
    ok = _finite_rows(flat[:, :2])
    lengths = np.bincount(sid[ok], minlength=len(paths))
    pts = np.column_stack([flat[ok, :2], np.full(ok.sum(), height)])
    # one Arrow list array from the flat points and offsets: a list of strips is converted strip by strip
    strips = pa.ListArray.from_arrays(np.r_[0, np.cumsum(lengths)].astype(np.int32), Vec3DBatch(pts).as_arrow_array(),
                                      type=_STRIP_TYPE)
    rec.send_columns(
        path,
        indexes=_index(times, np.asarray(stride_starts[:-1], np.int64), np.arange(len(paths))),
        columns=rr.LineStrips3D.columns(strips=strips).partition(np.ones(len(paths), np.int64)),
    )


def log_weights(rec, path: str, times: np.ndarray, weights: np.ndarray, stride_starts: np.ndarray | None = None) -> None:
    """Branch weights (T, K) at `<path>/weights` (one named series per component, rows with NaN skipped),
    the dominant component at `<path>/dominant`, the weight entropy (nats) at `<path>/entropy`, and per
    stride the mean weights at `<path>/stride_mean`."""
    W = np.asarray(weights, float)
    K = W.shape[1]
    names = [f"k{k:02d}" for k in range(K)]
    ok = np.flatnonzero(_finite_rows(W))
    rec.log(f"{path}/weights", rr.SeriesLines(names=names), static=True)
    rec.log(f"{path}/stride_mean", rr.SeriesLines(names=names), static=True)
    if ok.size == 0:
        return
    idx, Wk = _index(times, ok), (W if ok.size == len(W) else W[ok])
    rec.send_columns(f"{path}/weights", indexes=idx, columns=rr.Scalars.columns(scalars=Wk))
    rec.send_columns(f"{path}/dominant", indexes=idx, columns=rr.Scalars.columns(scalars=Wk.argmax(1).astype(float)))
    # −Σ w log w with 0 log 0 = 0; one masked log is half the time of scipy.special.entr on (T, K)
    logW = np.log(Wk, out=np.zeros_like(Wk), where=Wk > 0)
    entropy = -np.einsum("ij,ij->i", Wk, logW)
    rec.send_columns(f"{path}/entropy", indexes=idx, columns=rr.Scalars.columns(scalars=entropy))
    if stride_starts is not None and len(stride_starts) > 1:
        mean = stride_mean(W, stride_starts)
        good = np.isfinite(mean).all(axis=1)
        if good.any():
            sidx = _index(times, np.asarray(stride_starts[:-1], np.int64)[good], np.flatnonzero(good))
            rec.send_columns(f"{path}/stride_mean", indexes=sidx, columns=rr.Scalars.columns(scalars=mean[good]))


def stride_mean(values: np.ndarray, stride_starts: np.ndarray) -> np.ndarray:
    """(S, K) mean of per-frame rows (T, K) over each stride's frames, ignoring NaN rows."""
    s = np.asarray(stride_starts, np.int64)
    ok = _finite_rows(values)
    sums = np.add.reduceat(values if ok.all() else np.where(ok[:, None], values, 0.0), s[:-1], axis=0)
    cnt = np.add.reduceat(ok.astype(float), s[:-1])
    sums[np.diff(s) == 0] = 0.0  # reduceat returns the element itself for empty ranges
    cnt[np.diff(s) == 0] = 0.0
    with np.errstate(invalid="ignore", divide="ignore"):
        return sums / cnt[:, None]


def log_summary(rec, markdown: str, *, prefix: str = "") -> None:
    """Static markdown TextDocument at /summary."""
    rec.log(prefixed(prefix, "/summary"), rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN), static=True)


def log_annotated_trial(
    rec: rr.RecordingStream,
    trial: Trial,
    predictions: Sequence["TrialPrediction"] | Mapping[str, "TrialPrediction"] = (),
    *,
    summary: str | None = None,
    pose: np.ndarray | None = None,
    v_body: np.ndarray | None = None,
    prefix: str = "",
) -> None:
    """Log a whole annotated trial: mocap, body pose and measured velocity (from the first prediction, or
    the `pose` / `v_body` arrays), then per model its rollout velocity, per-stride paths, displacements,
    residuals and branch weights, and the summary. `predictions` maps model name → TrialPrediction (a
    sequence uses each `model_name`)."""
    preds = dict(predictions) if isinstance(predictions, Mapping) else {p.model_name: p for p in predictions}
    for name, p in preds.items():
        check_prediction(name, p, trial.n_frames)
    log_mocap(rec, trial, prefix=prefix)
    first = next(iter(preds.values()), None)
    if first is not None:
        pose, v_body = first.pose, first.v_body
    times = trial.times
    height = _body_height(trial)
    if pose is not None:
        log_body_pose(rec, times, pose, height=height, prefix=prefix)
    if v_body is not None:
        log_velocity(rec, "truth", times, v_body, prefix=prefix)
    logged_segmentations: list[np.ndarray] = []
    for name, p in preds.items():
        starts = np.asarray(p.stride_starts, np.int64)
        log_velocity(rec, name, times, p.v_rollout, prefix=prefix)
        if not any(np.array_equal(starts, seen) for seen in logged_segmentations):
            # a segmentation not logged yet (the first model's is plain "truth") gets its own truth entity
            tname = "truth" if not logged_segmentations else f"truth_{name}"
            logged_segmentations.append(starts)
            log_stride_values(rec, prefixed(prefix, f"/stride/{tname}"), times, starts, p.disp_true)
            log_paths(rec, prefixed(prefix, f"/world/path/{tname}"), times, starts, true_paths(p.pose, starts))
        log_stride_values(rec, prefixed(prefix, f"/stride/{name}"), times, starts, p.disp_pred)
        resid = np.asarray(p.disp_pred) - np.asarray(p.disp_true)
        log_stride_values(rec, prefixed(prefix, f"/residual/{name}"), times, starts, resid)
        paths = predicted_paths(p.pose, p.v_rollout, starts, 1.0 / trial.rate)
        log_paths(rec, prefixed(prefix, f"/world/path/{name}"), times, starts, paths)
        if p.weights is not None:
            log_weights(rec, prefixed(prefix, f"/branch/{name}"), times, p.weights, starts)
    if summary is not None:
        log_summary(rec, summary, prefix=prefix)


def check_prediction(name: str, p: "TrialPrediction", n_frames: int) -> None:
    """AgbrError unless `p` describes `n_frames` frames and len(stride_starts) − 1 strides, so a malformed
    prediction fails before anything is logged, naming the model and the field."""
    starts = np.asarray(p.stride_starts)
    S = max(len(starts) - 1, 0)
    shapes = {"pose": (n_frames, 3), "v_body": (n_frames, 3), "v_rollout": (n_frames, 3),
              "disp_true": (S, 3), "disp_pred": (S, 3)}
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
    predictions: Sequence["TrialPrediction"] | Mapping[str, "TrialPrediction"] = (),
    *,
    summary: str | None = None,
    pose: np.ndarray | None = None,
    v_body: np.ndarray | None = None,
) -> Path:
    """Write one trial's annotated recording to `path` (atomically) with the embedded blueprint."""
    preds = dict(predictions) if isinstance(predictions, Mapping) else {p.model_name: p for p in predictions}
    bp = shared_blueprint(tuple(preds), tuple(n for n, p in preds.items() if p.weights is not None))
    rec = new_recording(trial)
    with atomic_path(path) as tmp:
        rec.save(str(tmp), default_blueprint=bp)
        log_annotated_trial(rec, trial, preds, summary=summary, pose=pose, v_body=v_body)
        rec.flush()
        rec.disconnect()
    return Path(path)
