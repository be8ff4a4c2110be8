"""The augmented GBR (A-GBR) of Hu & Revzen (Methods, steps 1–5): fit a GBR, add an augmenting set
that extrapolates each component, refit; and a symmetry mode whose augmenting set is the scaling symmetry
of a principally kinematic system."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from ..config import DEFAULT_COMPONENTS, DEFAULT_MAX_ITER
from ..errors import ModelError
from ._common import Boolean, Interval, NumberArray, Options, Rule
from .gaussian import CHUNK_FLOATS, mahalanobis_logpdf
from .gbr import GBR
from .store import register_persistable


@register_persistable
class AGBR(GBR):
    """Augmented GBR: fit a GBR, add the paper's augmenting set (steps 1–5), refit.

    alpha, beta, c:    the paper's meta-parameters (⌈αN_k⌉ points per component from c members,
                       v_b and ṙ extrapolated by β, r not); components with N_k < c add nothing.
    velocity_columns:  indices into X of the ṙ columns (default: the second half of X).
    extrapolate:       how a member combination d = Σ b_i (z_i − μ_k) is stretched:
                       "paper": v_b and ṙ parts × β, r not. If v_b − μ_v = A_r Δr + A_ṙ Δṙ in the
                       component, the new points follow A_ṙ but β A_r (and β × the scatter);
                       "all": every coordinate × β (keeps the whole affine relation, widens r too);
                       "linear": ṙ × β, r not, v_b moved along the component's own slope,
                       v̂ = μ_v + d_v + (β − 1) A_ṙ,k d_ṙ (the relation and the scatter unchanged);
                       "symmetry": not the paper's: a principally kinematic system obeys
                       v_b(r, βṙ) = β v_b(r, ṙ), so ⌈αN⌉ training rows drawn at random are copied
                       as (βv_b, r, βṙ), each with its own β log-uniform in `beta_range`. The set does not
                       depend on a first mixture, so the model is fitted once, on the training and
                       augmenting rows together (`warm_start` does not apply; K is refit_components
                       or n_components; beta and c are not used).
    beta_range:        (lo, hi), 0 < lo < hi: the range of β of the "symmetry" mode.
    warm_start:        start the refit from the first mixture (sklearn means/weights/precisions_init;
                       precisions from the Cholesky factors, symmetric positive definite); False
                       refits from scratch as the first fit did (the paper: "recompute the GBR").
    refit_components:  K of the refit (None: n_components, as in the paper); another K refits from
                       scratch. The fitted mixture then has refit_components components.
    Other parameters as in `GBR`; `random_state` also draws the augmenting set. Learned: `n_augmented_`,
    `augmented_per_component_` (n_components,: counted on the first mixture, before a refit with
    refit_components; not with "symmetry").
    """

    def __init__(
        self,
        n_components: int = DEFAULT_COMPONENTS,
        slope: str = "tls",
        branching: bool = True,
        *,
        alpha: float = 1.0,
        beta: float = 1.2,
        c: int = 5,
        velocity_columns=None,
        extrapolate: str = "paper",
        beta_range=(0.6, 1.6),
        warm_start: bool = True,
        refit_components: int | None = None,
        tls: str = "rank",
        tls_floor: float = 1e-3,
        tls_max_gain: float | None = 3.0,
        scale="noise",
        gamma: float = 1.0,
        guard: float | None = 0.999,
        evidence: str = "current",
        reg_covar: float = 1e-6,
        n_init: int = 1,
        max_iter: int = DEFAULT_MAX_ITER,
        tol: float = 1e-3,
        random_state: int | None = 0,
    ):
        super().__init__(
            n_components,
            slope,
            branching,
            tls=tls,
            tls_floor=tls_floor,
            tls_max_gain=tls_max_gain,
            scale=scale,
            gamma=gamma,
            guard=guard,
            evidence=evidence,
            reg_covar=reg_covar,
            n_init=n_init,
            max_iter=max_iter,
            tol=tol,
            random_state=random_state,
        )
        self.alpha = alpha
        self.beta = beta
        self.c = c
        self.velocity_columns = velocity_columns
        self.extrapolate = extrapolate
        self.beta_range = beta_range
        self.warm_start = warm_start
        self.refit_components = refit_components

    _parameter_constraints: ClassVar[dict[str, Any]] = {
        **GBR._parameter_constraints,
        "alpha": Interval(float, 0, None, closed="neither"),
        "beta": Interval(float, 0, None, closed="neither"),
        "c": Interval(int, 1, None),
        "velocity_columns": (None, NumberArray("an array of column indices into X", integer=True)),
        "extrapolate": Options("paper", "all", "linear", "symmetry"),
        "beta_range": NumberArray("two numbers 0 < lo < hi"),
        "warm_start": Boolean(),
        "refit_components": (None, Interval(int, 1, None)),
    }
    _parameter_rules: ClassVar[tuple[Rule, ...]] = (
        *GBR._parameter_rules,
        (
            lambda p: np.shape(p["beta_range"]) == (2,) and 0 < p["beta_range"][0] < p["beta_range"][1],
            "beta_range must be two numbers 0 < lo < hi",
        ),
    )

    def _velocity_columns(self, d: int | None = None) -> np.ndarray:
        """Indices into X (d columns; default the fitted input count) of the ṙ columns."""
        d = self.n_features_in_ if d is None else d
        if self.velocity_columns is None:
            if d % 2:
                raise ModelError(
                    f"AGBR: X has {d} columns; X = (r, ṙ) needs an even count or explicit velocity_columns"
                )
            vel = np.arange(d // 2, d)
        else:
            vel = np.asarray(self.velocity_columns, dtype=int).ravel()
            if vel.size and (vel.min() < 0 or vel.max() >= d):
                raise ModelError(f"AGBR: velocity_columns {vel.tolist()} out of range for {d} inputs")
        return vel

    def members(self, Zs: np.ndarray) -> np.ndarray:
        """Step 3: C_k membership (N, K) bool of scaled joint samples Zs (N, D), m_k = maha²/D ≤ 1, for the
        mixture fitted last (K its components)."""
        if not hasattr(self, "means_"):
            raise ModelError("AGBR.members: the model is not fitted")
        K, D = self.means_.shape
        if np.ndim(Zs) != 2 or np.shape(Zs)[1] != D:
            raise ModelError(f"AGBR.members: Zs must be (N, {D}) scaled joint samples, got {np.shape(Zs)}")
        rows = max(1, CHUNK_FLOATS // (K * D))
        return np.concatenate(
            [
                mahalanobis_logpdf(Zs[i : i + rows], self.means_, self._joint_prec_chol, self._joint_half_logdet)[0] / D
                <= 1.0
                for i in range(0, len(Zs), rows)
            ]
        )

    def augment(self, Zs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The paper's steps 3–4 on scaled joint samples Zs (N, D) with the current mixture:
        returns the augmenting set (M, D) and the count added per component (K,)."""
        self._validate_params()
        K, D = self.means_.shape
        n, vel = self.n_outputs_, self._velocity_columns()
        factor = np.ones(D)
        factor[
            np.r_[np.arange(n), n + vel]
            if self.extrapolate == "paper"
            else (slice(None) if self.extrapolate == "all" else n + vel)
        ] = self.beta
        member = self.members(Zs)
        out, counts = [], np.zeros(K, dtype=int)
        for k in range(K):  # per component, vectorised over its new points
            idx = np.flatnonzero(member[:, k])
            if len(idx) < self.c:
                continue
            m = math.ceil(self.alpha * len(idx))
            pick = idx[rng.integers(len(idx), size=(m, self.c))]
            b = rng.standard_normal((m, self.c))
            b /= np.linalg.norm(b, axis=1, keepdims=True)
            dev = np.einsum("mc,mcd->md", b, Zs[pick] - self.means_[k])
            new = factor * dev
            if self.extrapolate == "linear":  # the extra (β − 1) d_ṙ carries v_b along the slope
                new[:, :n] += (self.beta - 1.0) * dev[:, n + vel] @ self.slopes_[k][:, vel].T
            out.append(self.means_[k] + new)
            counts[k] = m
        return (np.concatenate(out) if out else np.empty((0, D))), counts

    def symmetry_copies(self, X, y) -> tuple[np.ndarray, np.ndarray]:
        """The "symmetry" augmenting set: ⌈αN⌉ rows of X (N, n_in), y (N, n_out) drawn with replacement,
        ṙ columns and y × β, β log-uniform in `beta_range` per row; returns (X', y') in data units."""
        self._validate_params()
        X, y = self._check_fit_xy(X, y)
        vel = self._velocity_columns(X.shape[1])
        lo, hi = (float(b) for b in self.beta_range)
        rng = np.random.default_rng(self.random_state)
        m = math.ceil(self.alpha * len(X))
        pick = rng.integers(len(X), size=m)
        beta = np.exp(rng.uniform(np.log(lo), np.log(hi), size=m))
        Xa, ya = X[pick], y[pick] * beta[:, None]
        Xa[:, vel] *= beta[:, None]
        return Xa, ya

    def fit(self, X, y, phase=None):
        """Fit GBR on (y, X), augment (paper steps 1–5) and refit on original + augmenting set; with
        extrapolate="symmetry", one fit on the original and symmetry-copied rows."""
        if self.extrapolate == "symmetry":
            Xa, ya = self.symmetry_copies(X, y)
            X, y = self._check_fit_xy(X, y)
            Zs = self._prepare(np.vstack([X, Xa]), np.vstack([y, ya]))
            self.n_augmented_ = len(Xa)
            self._fit_mixture(Zs, self.refit_components)
            return self
        Zs = self._prepare(X, y)  # checks the parameters
        K2 = self.n_components if self.refit_components is None else self.refit_components
        self._velocity_columns()
        self._fit_mixture(Zs)
        aug, self.augmented_per_component_ = self.augment(Zs, np.random.default_rng(self.random_state))
        self.n_augmented_ = len(aug)
        if len(Zs) + len(aug) < K2 * (Zs.shape[1] + 1):
            raise ModelError(
                f"AGBR.fit: {len(Zs) + len(aug)} samples (with the augmenting set) are too few "
                f"for a refit with {K2} components in {Zs.shape[1]} dimensions"
            )
        init = {}
        if self.warm_start and K2 == self.n_components:
            # S⁻¹ = P Pᵀ from the Cholesky factor, made exactly symmetric: np.linalg.inv(S) of near-singular
            # EIV-scaled covariances (entries ~1e6) came out asymmetric by ~0.5 and indefinite, and sklearn
            # rejected it
            prec = self._joint_prec_chol @ np.swapaxes(self._joint_prec_chol, 1, 2)
            init = {
                "weights_init": self.weights_,
                "means_init": self.means_,
                "precisions_init": 0.5 * (prec + np.swapaxes(prec, 1, 2)),
            }
        self._fit_mixture(np.vstack([Zs, aug]), K2, **init)
        return self

    def get_state(self):
        arrays, meta = super().get_state()
        meta["n_augmented"] = int(getattr(self, "n_augmented_", 0))
        if hasattr(self, "augmented_per_component_"):
            arrays["augmented_per_component"] = self.augmented_per_component_
        return arrays, meta

    @classmethod
    def from_state(cls, arrays, meta):
        model = super().from_state(arrays, meta)
        model.n_augmented_ = int(meta.get("n_augmented", 0))
        if "augmented_per_component" in arrays:
            model.augmented_per_component_ = np.asarray(arrays["augmented_per_component"])
        return model
