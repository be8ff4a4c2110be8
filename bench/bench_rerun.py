"""Writing one annotated trial's .rrd (`Annotation.save_rrd`) vs the floor: a bare `send_columns` of the
same, already computed arrays into a file recording (markers, stick figure, bodies, body pose, stride
starts, uncertainty ellipses when the models give a covariance, velocities, per-stride values, paths,
branch weights). Ours also computes them, logs the static styles, legend, summary and blueprint, and
the gap-break rows. Target: ratio ≤ 1.5."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
import rerun as rr
from common import side_by_side

from agbr_rerun import annotate
from agbr_rerun.pipeline import MotilityPipeline
from agbr_rerun.rrd import writer as ro
from agbr_rerun.synth.bigant import simulate_bigant


def _arrays(ann) -> list[tuple]:
    """(entity, frames, strides | None, archetype, kwargs of numpy arrays, partition lengths | None) for every
    temporal array the annotated recording holds, computed before timing (paths, entropy, masks)."""
    from scipy.spatial.transform import Rotation
    from scipy.stats import entropy

    trial, out = ann.trial, []
    T = trial.n_frames
    ok = np.isfinite(trial.markers).all(axis=2)
    ids = np.broadcast_to(np.arange(ok.shape[1], dtype=np.uint16), ok.shape)[ok]
    out.append(
        ("/world/markers", np.arange(T), None, rr.Points3D, dict(positions=trial.markers[ok], class_ids=ids), ok.sum(1))
    )
    from agbr_rerun.rrd.skeleton import skeleton_edges

    edges = skeleton_edges(trial.markers, trial.marker_names)
    seg = trial.markers[:, edges]
    sok = np.isfinite(seg).all(axis=(2, 3))
    # the segments as one Arrow array, computed before timing like every other array here
    import pyarrow as pa
    from rerun.encodings import Vec3DBatch

    n = int(sok.sum())
    strips = pa.ListArray.from_arrays(
        np.arange(0, 2 * n + 1, 2, dtype=np.int32),
        Vec3DBatch(seg[sok].reshape(2 * n, 3)).as_arrow_array(),
        type=ro._STRIP_TYPE,
    )
    out.append(("/world/skeleton", np.arange(T), None, rr.LineStrips3D, dict(strips=strips), sok.sum(1)))
    for name, G in trial.bodies.items():
        b = np.flatnonzero(np.isfinite(G).all(axis=(1, 2)))
        out.append(
            (
                f"/world/bodies/{name}",
                b,
                None,
                rr.Transform3D,
                dict(translation=G[b, :3, 3], quaternion=Rotation.from_matrix(G[b, :3, :3]).as_quat()),
                None,
            )
        )
    first = next(iter(ann.predictions.values()))
    g = np.flatnonzero(np.isfinite(first.pose).all(1))
    out.append(
        (
            "/world/body",
            g,
            None,
            rr.Transform3D,
            dict(
                translation=np.c_[first.pose[g, :2], 0 * g],
                quaternion=Rotation.from_euler("z", first.pose[g, 2:3]).as_quat(),
            ),
            None,
        )
    )
    for n, v in {"truth": first.v_body, **{n: p.v_rollout for n, p in ann.predictions.items()}}.items():
        for j, c in enumerate(ro.COORDS_V):
            f = np.flatnonzero(np.isfinite(v[:, j]))
            out.append((f"/velocity/{n}/{c}", f, None, rr.Scalars, dict(scalars=v[f, j]), None))
    s = np.asarray(first.stride_starts[:-1])
    out.append(("/world/stride_start", s, None, rr.Points3D, dict(positions=np.c_[first.pose[s, :2], 0 * s]), None))
    for n, p in ann.predictions.items():
        if getattr(p, "disp_cov", None) is not None:
            ell = ro.uncertainty_ellipses(p.pose, p.stride_starts, p.disp_pred, p.disp_cov)
            out.append(
                (
                    f"/world/uncertainty/{n}",
                    s,
                    None,
                    rr.LineStrips3D,
                    dict(strips=[np.c_[e, np.zeros(len(e))] for e in ell]),
                    np.ones(len(s), int),
                )
            )
    per_stride = {
        "/stride/truth": first.disp_true,
        **{f"/stride/{n}": p.disp_pred for n, p in ann.predictions.items()},
        **{f"/residual/{n}": p.disp_pred - p.disp_true for n, p in ann.predictions.items()},
    }
    for e, vals in per_stride.items():
        for j, c in enumerate(ro.COORDS_D):
            k = np.isfinite(vals[:, j])
            out.append((f"{e}/{c}", s[k], None, rr.Scalars, dict(scalars=vals[k, j]), None))
    paths = {
        "truth": ro.true_paths(first.pose, first.stride_starts).split(),
        **{
            n: ro.predicted_paths(p.pose, p.v_rollout, p.stride_starts, 1 / trial.rate).split()
            for n, p in ann.predictions.items()
        },
    }
    for n, ps in paths.items():
        strips = [np.c_[q[np.isfinite(q).all(1), :2], np.zeros(np.isfinite(q).all(1).sum())] for q in ps]
        out.append((f"/world/path/{n}", s, None, rr.LineStrips3D, dict(strips=strips), np.ones(len(strips), int)))
    for n, p in ann.predictions.items():
        if p.weights is None:
            continue
        f = np.flatnonzero(np.isfinite(p.weights).all(1))
        W = p.weights[f]
        for e, kw in (
            ("weights", dict(scalars=W)),
            ("dominant", dict(scalars=W.argmax(1).astype(float))),
            ("entropy", dict(scalars=entropy(W, axis=1))),
        ):
            out.append((f"/branch/{n}/{e}", f, None, rr.Scalars, kw, None))
        m = ro.stride_mean(p.weights, p.stride_starts)
        k = np.isfinite(m).all(1)
        out.append((f"/branch/{n}/stride_mean", s[k], None, rr.Scalars, dict(scalars=m[k]), None))
    return out


def run(quick: bool = False) -> list[dict]:
    seconds = 10 if quick else 36
    train = [simulate_bigant(steer=0.5, seconds=seconds, seed=s).trial for s in (1, 2)]
    test = simulate_bigant(steer=0.3, seconds=seconds, seed=3).trial
    K = 10 if quick else 30
    pipes = [
        MotilityPipeline(m, model_params={"n_components": K} if "gbr" in m else None).fit(train)
        for m in ("phase", "geometric", "gbr", "agbr")
    ]
    ann = annotate(test, pipes)
    arrays = _arrays(ann)
    tmp = Path(tempfile.mkdtemp(prefix="bench_rerun_"))

    def ours():
        ann.save_rrd(tmp / "ours.rrd")

    def peer():
        rec = rr.RecordingStream("agbr_rerun", recording_id="peer", send_properties=False)
        rec.set_log_time_enabled(False)
        rec.save(str(tmp / "peer.rrd"))
        for entity, frames, _strides, archetype, kw, lengths in arrays:
            cols = archetype.columns(**kw)
            rec.send_columns(
                entity,
                indexes=ro._index(test.times, frames),
                columns=cols if lengths is None else cols.partition(lengths),
            )
        rec.flush()
        rec.disconnect()

    row = side_by_side(
        "rerun: annotated trial .rrd vs bare send_columns",
        ours,
        peer,
        target="ratio <= 1.5",
        params={"frames": test.n_frames, "models": 4, "components": K, "entities": len(arrays), "seconds": seconds},
        repeats=5 if quick else 15,
        peer_name="rr.send_columns of the same arrays",
    )
    row["params"]["rrd_bytes"] = (tmp / "ours.rrd").stat().st_size
    return [row]


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    for r in run(quick):
        print(r)
