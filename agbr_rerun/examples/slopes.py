"""Slope and scaling choices on the shipped BigANT training recordings (the table in docs/models.md).

`python -m agbr_rerun.examples.slopes [--recordings recordings] [--components 30]` fits the pipeline's
front end (kinematics, shape PCA, phase) on the BigANT training trials, then classic-weight GBRs with
each slope / scaling option, and prints the one-step error on the training frames (RMS / std per
v_b component), the largest slope and the number of slope fallbacks.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .. import read_trial
from ..models import GBR
from ..pipeline import MotilityPipeline


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--recordings", default="recordings")
    p.add_argument("--components", type=int, default=30)
    a = p.parse_args(argv)
    root = Path(a.recordings)
    train = [
        read_trial(root / e["file"])
        for e in json.loads((root / "manifest.json").read_text())
        if e["experiment"] == "bigant" and e["split"] == "train"
    ]
    pipe = MotilityPipeline("gbr", model_params={"n_components": a.components}).fit(train)
    feats = [pipe.features(t) for t in train]
    X, y, _ = pipe.training_arrays(feats)
    every = pipe.train_every
    eiv = pipe.eiv_scale([f.kin for f in feats], X[::every], y[::every])
    print(f"{len(X)} frames, {X.shape[1]} inputs; fit on every {every}th frame\n")
    print("| scale | slope | one-step RMS/std (vx, vy, ω) | max abs slope | fallbacks |\n|---|---|---|---|---|")
    for scale_name, scale in (("noise", "noise"), ("std", "std"), ("pipeline eiv", eiv)):
        for slope_name, kw in (
            ("tls plain", {"tls": "plain", "tls_max_gain": None}),
            ("tls rank", {"tls_max_gain": None}),
            ("tls rank, gain ≤ 3", {}),
            ("conditional", {"slope": "conditional"}),
            ("eiv", {"slope": "eiv"}),
        ):
            if kw.get("slope") == "eiv" and scale_name == "std":
                continue
            m = GBR(a.components, branching=False, scale=scale, **kw).fit(X[::every], y[::every])
            err = np.sqrt(np.mean((m.predict(X) - y) ** 2, axis=0)) / y.std(axis=0)
            print(
                f"| {scale_name} | {slope_name} | {', '.join(f'{e:.2f}' for e in err)} | "
                f"{np.abs(m.slopes_).max():.1f} | {m.n_slope_fallbacks_} |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
