"""From trials to model features and back: `MotilityPipeline` (kinematics options, shape reducer, phase
estimator, one model) and the per-trial prediction record `TrialPrediction`."""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from .config import default_body_markers
from .errors import MocapFormatError, ModelError
from .evaluate import scale_disp_cov, stride_displacement_cov, stride_displacements
from .kinematics import Kinematics, ShapeReducer, body_layout, compute_kinematics
from .markers import (
    BodyChoice,
    MarkerRoles,
    Treadmill,
    add_belt_travel,
    choose_body,
    detect_up,
    estimate_belt,
    make_z_up,
    rename_markers,
    select_markers,
)
from .models import GBR, MODELS, RolloutResult, load_objects, register_persistable, save_objects
from .models._common import Interval, Options
from .phase import PhaseEstimator, stride_starts
from .se2 import stride_batch
from .trial import Trial

register_persistable(ShapeReducer)
register_persistable(PhaseEstimator)


_REAL, _WHOLE_0, _WHOLE_1 = Interval(float, None, None), Interval(int, 0, None), Interval(int, 1, None)

#: what each front-end option of `MotilityPipeline` must be: (check, description), checked when it is made
_OPTION_RULES = {
    "up": (lambda v: isinstance(v, str), "an axis name or 'auto'"),
    "treadmill": (
        lambda v: (
            v is None
            or v == "auto"
            or (isinstance(v, (list, tuple)) and len(v) == 2 and Interval(float, None, None).accepts(v[0]))
        ),
        "None, 'auto' or [speed m/s, axis]",
    ),
    "max_gap": (_WHOLE_0.accepts, "a whole number of frames ≥ 0"),
    "smooth_s": (
        lambda v: v == "auto" or Interval(float, 0, None, closed="neither").accepts(v),
        "a positive number of seconds or 'auto'",
    ),
    "polyorder": (_WHOLE_0.accepts, "a whole number ≥ 0"),
    "shape_variance": (Interval(float, 0, 1, closed="right").accepts, "a fraction in (0, 1]"),
    "shape_dims": (lambda v: v is None or _WHOLE_1.accepts(v), "None or a whole number ≥ 1"),
    "phase_signals": (lambda v: v is None or _WHOLE_1.accepts(v), "None or a whole number ≥ 1"),
    "phase_order": (_WHOLE_1.accepts, "a whole number ≥ 1"),
    "train_every": (_WHOLE_1.accepts, "a whole number of frames ≥ 1"),
    "feature_scale": (Options("model", "eiv").accepts, "'model' or 'eiv'"),
}


@dataclass
class TrialPrediction:
    """A model applied to one trial (contract in docs/architecture.md). T frames, S strides, K components.

    stride_valid (S,): False for a stride that spans a gap (its displacements are NaN).
    disp_cov (S, 3, 3): covariance of disp_pred, propagated from the rollout's per-step predictive
    covariances (`evaluate.stride_displacement_cov`) and scaled by the model's `disp_cov_scale_` when it
    has one; NaN for invalid strides; None when the model cannot predict covariances (a Phase/Geometric
    model saved without them).
    """

    model_name: str
    times: np.ndarray
    pose: np.ndarray
    v_body: np.ndarray
    phase: np.ndarray
    v_onestep: np.ndarray
    stride_starts: np.ndarray
    v_rollout: np.ndarray
    disp_true: np.ndarray
    disp_pred: np.ndarray
    weights: np.ndarray | None = None
    guard_fired: np.ndarray | None = None
    stride_valid: np.ndarray | None = None
    disp_cov: np.ndarray | None = None


@dataclass
class TrialFeatures:
    """Model inputs of one trial: X (T, 2k) = (r, ṙ), phase (T,), strides; NaN rows outside segments."""

    kin: Kinematics
    X: np.ndarray
    phase: np.ndarray
    stride_starts: np.ndarray
    stride_valid: np.ndarray


@register_persistable
class MotilityPipeline:
    """Kinematics → shape reduction → phase → one motility-map model.

    model: a fitted-or-not model object, or a name in `models.MODELS` ("phase", "geometric", "gbr",
    "agbr") built with `model_params`. Which markers are what (`markers.choose_body`): `body` (6D body
    name) or `body_markers`, `shape_markers` (default: every other marker with data), `rename` (file
    label → layout name), `up` (the file's vertical axis, "auto" detects it), `treadmill` (None, "auto"
    or (speed m/s, axis): belt motion added so v_b is relative to the ground); or `markers`, a
    `markers.MarkerRoles` (e.g. from a TOML marker map) that sets the first four. With nothing named,
    the trial's only 6D body, else markers named ``body*``, else the steadiest rigid marker cluster; the
    choice made on the training trials (`body_choice_`) is kept for every later trial and saved.
    Kinematics: `max_gap` (frames interpolated), `smooth_s` (Savitzky–Golay window, s), `polyorder`.
    Shape: PCA keeping `shape_variance` of the variance, at most `shape_dims` components.
    Phase: `phase_signals` leading shape signals, Fourier `phase_order`.
    Model fit: every `train_every`-th valid frame (120 Hz frames are strongly correlated);
    `feature_scale` = "model" (the model's own `scale` option) or "eiv" (errors-in-variables scaling for
    mixture models: inputs by their measurement noise, propagated from the marker residuals through the
    Savitzky–Golay filter and the PCA basis; outputs by the residual of a classic GMR fit, since what
    v_b does not follow from the shape is mostly unmodelled variation, not measurement noise).
    """

    def __init__(
        self,
        model="agbr",
        *,
        model_params: dict | None = None,
        name: str | None = None,
        body: str | None = None,
        body_markers: Sequence[str] | None = None,
        shape_markers: Sequence[str] | None = None,
        rename: dict[str, str] | None = None,
        up: str = "auto",
        treadmill=None,
        markers: MarkerRoles | None = None,
        max_gap: int = 12,
        smooth_s: float = 0.12,
        polyorder: int = 3,
        shape_variance: float = 0.99,
        shape_dims: int | None = 4,
        phase_signals: int | None = 4,
        phase_order: int = 8,
        train_every: int = 3,
        feature_scale: str = "model",
    ):
        if isinstance(model, str):
            if model not in MODELS:
                raise ModelError(f"unknown model {model!r}; choose from {sorted(MODELS)}")
            name = name or model
            try:
                model = MODELS[model](**(model_params or {}))
            except TypeError as exc:  # a parameter the model does not take
                raise ModelError(f"{model}: {exc}") from None
        self.model = model
        self.name = name or type(model).__name__.lower()
        if markers is not None:
            body, body_markers, shape_markers = markers.body_name, markers.body, markers.shape
            rename, up = markers.rename, markers.up or up
        self.body = body
        self.body_markers = list(body_markers) if body_markers else None
        self.shape_markers = list(shape_markers) if shape_markers else None
        self.rename = dict(rename or {})
        self.up = up
        if isinstance(treadmill, Treadmill):
            treadmill = [treadmill.speed, treadmill.axis]
        self.treadmill = treadmill
        self.max_gap = max_gap
        self.smooth_s = smooth_s
        self.polyorder = polyorder
        self.shape_variance = shape_variance
        self.shape_dims = shape_dims
        self.phase_signals = phase_signals
        self.phase_order = phase_order
        self.train_every = train_every
        self.feature_scale = feature_scale
        for option, (ok, what) in _OPTION_RULES.items():
            value = getattr(self, option)
            if not ok(value):
                raise ModelError(f"{option} must be {what}, got {value!r}")

    def roles(self) -> MarkerRoles:
        """The marker roles in force: the choice made on the training trials once fitted, else the options."""
        c = getattr(self, "body_choice_", None)
        if c is not None:
            return MarkerRoles(
                body_name=c["body_name"],
                body=None if c["body"] is None else tuple(c["body"]),
                shape=tuple(c["shape"]),
                rename=self.rename,
                up=c["up"],
            )
        return MarkerRoles(
            body_name=self.body,
            body=None if self.body_markers is None else tuple(self.body_markers),
            shape=None if self.shape_markers is None else tuple(self.shape_markers),
            rename=self.rename,
            up=None if self.up == "auto" else self.up,
        )

    def prepare(self, trial: Trial) -> tuple[Trial, BodyChoice, str, Treadmill | None]:
        """The trial as kinematics sees it: renamed, z up, belt travel added, only body and shape markers;
        with the body choice, the up axis and the treadmill belt used."""
        roles = self.roles()
        trial = rename_markers(trial, roles.rename)
        fitted = getattr(self, "body_choice_", None)
        if fitted is not None and roles.body_name is not None and roles.body_name not in trial.bodies:
            # a model fitted with a 6D body, on a file without it (e.g. the 3D export alone): the body's own
            # markers give the frame by a rigid fit, said in a warning
            on_body = fitted.get("on_body") or default_body_markers(trial.marker_names)
            if len(on_body) >= 3 and all(n in trial.marker_names for n in on_body):
                warnings.warn(
                    f"{trial.path or 'trial'}: no 6D body {roles.body_name!r}; its markers {list(on_body)} give the "
                    "body frame (rigid fit)",
                    stacklevel=2,
                )
                roles = replace(roles, body_name=None, body=tuple(on_body))
        try:
            choice = choose_body(trial, roles)
        except MocapFormatError as exc:
            if getattr(self, "body_choice_", None) is None:
                raise
            raise ModelError(
                f"{trial.path or 'trial'}: {exc.problem}, but model {self.name!r} was fitted on them "
                "(other markers than its training trials)"
            ) from None
        up = roles.up or (detect_up(trial, choice.body) if choice.body else "z")
        belt = None
        if self.treadmill == "auto":
            belt = estimate_belt(trial, choice.body or [], up)
        elif self.treadmill is not None:
            belt = Treadmill(float(self.treadmill[0]), str(self.treadmill[1]))
        if belt is not None:
            trial = add_belt_travel(trial, belt)
        trial = make_z_up(trial, up)
        return select_markers(trial, (choice.body or choice.on_body) + choice.shape), choice, up, belt

    def kinematics(self, trial: Trial) -> Kinematics:
        """Kinematics of a trial with this pipeline's options (and the body layout fitted on training)."""
        prepared, choice, up, belt = self.prepare(trial)
        kin = compute_kinematics(
            prepared,
            body=choice.body_name,
            body_markers=choice.body or choice.on_body or None,
            layout=getattr(self, "body_layout_", None),
            max_gap=self.max_gap,
            smooth_s=self.smooth_s,
            polyorder=self.polyorder,
        )
        kin.body, kin.up, kin.belt = choice, up, belt
        return kin

    def fit_layout(self, trials: Sequence[Trial]) -> MotilityPipeline:
        """Choose the body on the training trials and, without a 6D body, fix the body-marker layout
        (shared body frame) from them."""
        self.body_choice_ = None
        prepared = [self.prepare(t) for t in trials]
        if not prepared:
            raise ModelError("MotilityPipeline.fit needs at least one training trial")
        _, choice, up, _ = prepared[0]
        for (_, c, u, _), t in zip(prepared[1:], trials[1:]):
            if (c.body_name, c.body, c.shape, u) != (choice.body_name, choice.body, choice.shape, up):
                raise ModelError(
                    f"{t.path or 'trial'}: its body/shape markers ({c.describe()}, up {u}) differ from "
                    f"the first training trial's ({choice.describe()}, up {up}); name them with a marker map"
                )
        self.body_layout_ = None
        if choice.body_name is None:
            self.body_layout_ = body_layout([p[0] for p in prepared], choice.body)
        self.body_choice_ = {
            "body_name": choice.body_name,
            "body": choice.body,
            "shape": choice.shape,
            "up": up,
            "reason": choice.reason,
            "on_body": choice.on_body,
        }
        return self

    def fit_frontend(self, kins: Sequence[Kinematics]) -> MotilityPipeline:
        """Fit the shape reducer and phase estimator on training kinematics."""
        if not kins:
            raise ModelError("MotilityPipeline.fit needs at least one training trial")
        rates = sorted({float(k.rate) for k in kins})
        if rates[-1] > rates[0] * (1 + 1e-6):  # the phase estimator's period is in frames of one rate
            listed = ", ".join(f"{r:g}" for r in rates)
            raise ModelError(
                f"MotilityPipeline.fit: training trials at several frame rates ({listed} Hz); resample them"
            )
        self.rate_ = kins[0].rate
        shapes = np.concatenate([k.shape[k.valid] for k in kins])
        self.reducer_ = ShapeReducer(self.shape_variance, self.shape_dims).fit(shapes)
        segs = [self.reducer_.transform(k.shape[s:e]) for k in kins for s, e in k.segments]
        self.phase_ = PhaseEstimator(self.phase_signals, self.phase_order).fit(segs, self.rate_)
        return self

    def fit(self, trials: Sequence[Trial], kins: Sequence[Kinematics] | None = None) -> MotilityPipeline:
        """Fit reducer, phase estimator and model on training trials (optionally their precomputed
        kinematics, computed with one shared body layout). Returns self."""
        if kins is None:
            self.fit_layout(trials)
            kins = [self.kinematics(t) for t in trials]
        else:
            kins = list(kins)
            self.body_layout_ = kins[0].layout
            if kins[0].body is not None and getattr(self, "body_choice_", None) is None:
                c = kins[0].body
                self.body_choice_ = {
                    "body_name": c.body_name,
                    "body": c.body,
                    "shape": c.shape,
                    "up": kins[0].up or "z",
                    "reason": c.reason,
                    "on_body": c.on_body,
                }
        self.fit_frontend(kins)
        feats = [self.features_from(k) for k in kins]
        X, y, ph = self.training_arrays(feats)
        X, y, ph = X[:: self.train_every], y[:: self.train_every], ph[:: self.train_every]
        if self.feature_scale == "eiv" and isinstance(self.model, GBR):
            self.model.set_params(scale=self.eiv_scale(kins, X, y))
        self.model.fit(X, y, phase=ph)
        return self

    def eiv_scale(self, kins: Sequence[Kinematics], X: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Per-column scale (3 + 2k,) for (v_b, r, ṙ): see `feature_scale="eiv"`."""
        rms = lambda a: np.sqrt(np.mean(np.square(a), axis=0))  # noqa: E731
        C2 = self.reducer_.components_**2
        noise = {key: rms(np.stack([k.noise[key] for k in kins])) for key in ("v_body", "shape", "shape_vel")}
        sx = np.r_[np.sqrt(C2 @ noise["shape"] ** 2), np.sqrt(C2 @ noise["shape_vel"] ** 2)]
        K = min(20, max(1, len(X) // (4 * (X.shape[1] + 4))))
        ref = GBR(n_components=K, slope="conditional", scale=np.r_[noise["v_body"], sx]).fit(X, y)
        return np.r_[np.maximum(rms(ref.predict(X) - y), noise["v_body"]), sx]

    @staticmethod
    def training_arrays(feats: Sequence[TrialFeatures]):
        """(X, y, phase) stacked over the valid frames of every trial, in time order."""
        ok = [f.kin.valid & np.isfinite(f.phase) for f in feats]
        X = np.concatenate([f.X[m] for f, m in zip(feats, ok)])
        y = np.concatenate([f.kin.v_body[m] for f, m in zip(feats, ok)])
        ph = np.concatenate([f.phase[m] for f, m in zip(feats, ok)])
        return X, y, ph

    def features(self, trial: Trial) -> TrialFeatures:
        """Kinematics, reduced shape X = (r, ṙ), phase and strides of one trial."""
        kin = self.kinematics(trial)
        expected = getattr(getattr(self, "reducer_", None), "components_", None)
        if expected is not None and kin.shape.shape[1] != expected.shape[1]:
            raise ModelError(
                f"{trial.path or 'trial'}: {kin.shape.shape[1]} shape coordinates, but model "
                f"{self.name!r} was fitted on {expected.shape[1]} (other markers than its training trials)"
            )
        if len(kin.times) and not kin.valid.any():  # else every prediction is NaN, with no stride to score
            markers = dict.fromkeys(n.rsplit(".", 1)[0] for n in kin.shape_names)  # "foot_L1.x" → "foot_L1"
            index = {n: i for i, n in enumerate(trial.marker_names)}
            empty = [m for m in markers if m in index and not np.isfinite(trial.markers[:, index[m]]).any()]
            raise ModelError(
                f"{trial.path or 'trial'}: no frame has the body and every shape marker"
                + (f"; shape markers {empty} have no data at all" if empty else "")
            )
        return self.features_from(kin)

    def features_from(self, kin: Kinematics) -> TrialFeatures:
        if not hasattr(self, "reducer_"):
            raise ModelError("MotilityPipeline is not fitted")
        X = np.full((len(kin.times), 2 * self.reducer_.n_components_), np.nan)
        v = kin.valid
        X[v] = np.hstack([self.reducer_.transform(kin.shape[v]), self.reducer_.transform_velocity(kin.shape_vel[v])])
        phase = self.phase_.transform(X[:, : self.reducer_.n_components_], kin.segments)
        starts, valid = stride_starts(phase, kin.segments)
        return TrialFeatures(kin, X, phase, starts, valid)

    def predict_trial(
        self, trial: Trial | None = None, feats: TrialFeatures | None = None, *, correlation: float = 1.0
    ) -> TrialPrediction:
        """One-step and per-stride free-running predictions of one trial (see `TrialPrediction`), with the
        stride displacements' covariances (`correlation`: of the velocity errors within a stride, see
        `evaluate.stride_displacement_cov`)."""
        f = feats if feats is not None else self.features(trial)
        k, T = f.kin, len(f.kin.times)
        dt = 1.0 / k.rate
        # one step: observed inputs and the observed previous v_b; a segment's first frame has no previous
        prev_ok = np.r_[False, k.valid[1:] & k.valid[:-1]]
        idx = np.flatnonzero(prev_ok)
        v1 = np.full((T, 3), np.nan)
        if len(idx):
            v1[idx] = self.model.predict(f.X[idx], y_prev=k.v_body[idx - 1], phase=f.phase[idx], X_prev=f.X[idx - 1])
        starts, valid = f.stride_starts, f.stride_valid
        S = max(len(starts) - 1, 0)
        vr = np.full((T, 3), np.nan)
        weights = fired = None
        with_cov = getattr(self.model, "can_predict_cov", False)
        disp_cov = np.full((S, 3, 3), np.nan) if with_cov else None
        good = np.flatnonzero(valid) if S else np.zeros(0, int)
        if len(good):
            batch = stride_batch(starts, good)
            res = self.model.rollout(
                batch.gather(f.X),
                k.v_body[starts[good] - 1],
                phase=batch.gather(f.phase),
                return_weights=True,
                return_cov=with_cov,
            )
            if isinstance(res, RolloutResult):
                y, cov = res.y, res.cov
                weights = batch.scatter(res.weights, T)
                fired = batch.scatter(res.guard_fired, T, fill=False)
            else:
                y, cov = res if with_cov else (res, None)
            vr = batch.scatter(y, T)
            if with_cov:
                disp_cov[good] = stride_displacement_cov(y, cov, batch.inside, dt, correlation)
                s = getattr(self.model, "disp_cov_scale_", None)
                if s is not None:
                    disp_cov[good] = scale_disp_cov(disp_cov[good], s)
        disp_true = stride_displacements(k.v_body, starts, dt)
        disp_pred = stride_displacements(vr, starts, dt)
        disp_true[~valid] = np.nan
        disp_pred[~valid] = np.nan
        return TrialPrediction(
            self.name,
            k.times,
            k.pose,
            k.v_body,
            f.phase,
            v1,
            starts,
            vr,
            disp_true,
            disp_pred,
            weights,
            fired,
            valid,
            disp_cov,
        )

    # -- persistence ----------------------------------------------------------------------------
    def get_state(self):
        if not hasattr(self, "reducer_"):
            raise ModelError("MotilityPipeline is not fitted")
        meta = {key: getattr(self, key) for key in _SAVED_OPTIONS} | {"rate": self.rate_}
        if getattr(self, "body_choice_", None) is not None:
            meta["body_choice"] = self.body_choice_
        if getattr(self, "selection_", None) is not None:
            meta["selection"] = self.selection_
        arrays = {} if self.body_layout_ is None else {"body_layout": self.body_layout_}
        return arrays, meta

    @classmethod
    def from_state(cls, arrays, meta) -> MotilityPipeline:
        meta = {**_OPTIONAL_DEFAULTS, **meta}
        unknown = set(meta) - set(_SAVED_OPTIONS) - {"rate", "body_choice", "selection"}
        missing = set(_SAVED_OPTIONS) - set(meta)
        if unknown or missing or "rate" not in meta:
            raise ModelError(
                f"pipeline metadata does not match this version: unknown {sorted(unknown)}, missing {sorted(missing)}"
            )
        self = cls.__new__(cls)  # the model, basis and phase estimator are attached by load_model
        for key in _SAVED_OPTIONS:
            setattr(self, key, meta[key])
        self.rate_ = meta["rate"]
        self.body_choice_ = meta.get("body_choice")
        self.selection_ = meta.get("selection")
        self.body_layout_ = arrays.get("body_layout")
        return self

    def save(self, path: str | os.PathLike[str]):
        """Save pipeline options, shape basis, phase estimator and model to one `.npz` (no pickle)."""
        return save_objects(
            path,
            {"pipeline": self, "model": self.model, "shape": self.reducer_, "phase": self.phase_},
            {"kind": "MotilityPipeline", "model": self.name},
        )


_SAVED_OPTIONS = (
    "name",
    "body",
    "body_markers",
    "shape_markers",
    "rename",
    "up",
    "treadmill",
    "max_gap",
    "smooth_s",
    "polyorder",
    "shape_variance",
    "shape_dims",
    "phase_signals",
    "phase_order",
    "train_every",
    "feature_scale",
)
# options a model file written before they existed does not carry, with the value that meant then
_OPTIONAL_DEFAULTS = {"shape_markers": None, "rename": {}, "up": "z", "treadmill": None}


def load_model(path: str | os.PathLike[str]) -> MotilityPipeline:
    """Load a pipeline saved with `MotilityPipeline.save`; `ModelError` for any other or tampered file."""
    objs = load_objects(path)
    missing = {"pipeline", "model", "shape", "phase"} - set(objs)
    if missing or not isinstance(objs["pipeline"], MotilityPipeline):
        raise ModelError(f"{path}: not a saved MotilityPipeline (missing {sorted(missing)})")
    p = objs["pipeline"]
    p.model, p.reducer_, p.phase_ = objs["model"], objs["shape"], objs["phase"]
    return p
