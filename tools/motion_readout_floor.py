"""The readout target's floor with a readout fitted on the 3 s motion itself.

    python tools/motion_readout_floor.py --tokens /work/data/tokens-code \
        --release /work/data/release --json out/results/motion_readout_floor.json

A diagnostic for docs/PREDICTOR.md ("The readout's floor"), not a change to ``eval
predictor``: the issue's readout maps tokens to the relative position, and ``eval predictor``
fits it on train states (ridge, recording-grouped CV), then scores the predicted 3 s motion
R(z_T) - R(z_0). A readout fitted on positions need not be the best one for motions, so here a
second ridge readout is fitted on what the metric scores: the 12-step token change of
train-split windows against the 12-step change of the relative position (the same ridge and
recording-grouped CV over alpha as the position readout, inside the train split, but choosing
alpha on the mean displacement error the metric scores). Both readouts score the shipped predictor's
rollouts under the recorded commands and the true future tokens (a perfect predictor) on the
test windows, as ratios of persistence's error (the true motion's size).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from c3jepa_ros.checkpoints import default_stem
from c3jepa_ros.data.token_windows import load_token_recordings
from c3jepa_ros.eval.predictor import collect_windows, fit_position_readout, rollout
from c3jepa_ros.eval.readout import RidgeReadout
from c3jepa_ros.model.predictor import load_predictor

def fit_motion_readout(windows: dict, H: int) -> RidgeReadout:
    """The readout's ridge (its grouped CV over alpha included), fitted from each window's
    terminal token change to its relative-position change."""
    dz = windows["states"][:, -1] - windows["states"][:, H - 1]  # [W, 5, D]
    dr = windows["rel"][:, -1] - windows["rel"][:, H - 1]  # [W, 3]
    # chosen on the mean displacement error, the metric's own measure
    return RidgeReadout(cv_error="mean_norm").fit(dz, dr, windows["rec"])  # drops non-finite targets


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tokens", required=True)
    ap.add_argument("--release", required=True)
    ap.add_argument("--checkpoint", default="")
    ap.add_argument("--split", default="test")
    ap.add_argument("--json", required=True)
    args = ap.parse_args()
    torch.set_num_threads(2)
    model = load_predictor(args.checkpoint or default_stem("predictor"))
    H, F = model.config.history, model.config.future
    recs = load_token_recordings(args.tokens, args.release, ("train", args.split))
    train, test = [r for r in recs if r.split == "train"], [r for r in recs if r.split == args.split]
    win = collect_windows(test, H + F, H, 4)  # the windows and stride of eval predictor
    S, C = win["states"], win["ctrl"]
    pred = rollout(model, S[:, :H], C[:, :H], C[:, H - 1:-1])[:, -1]  # [W, 5, D] at 3 s
    true, anchor = S[:, -1], S[:, H - 1]
    true_motion = win["rel"][:, -1] - win["rel"][:, H - 1]  # [W, 3]
    ok = np.isfinite(true_motion).all(1)
    persistence = np.linalg.norm(true_motion, axis=-1)[ok].mean()

    def ratios(motion) -> dict:
        return {name: float(np.linalg.norm(motion(z) - true_motion, axis=-1)[ok].mean() / persistence)
                for name, z in (("model", pred), ("perfect_predictor", true))}

    # eval predictor's position readout, fitted the same way on its own draw of train states
    position = fit_position_readout(train, np.random.default_rng(0))
    motion = fit_motion_readout(collect_windows(train, H + F, H, 4), H)
    res = {"windows": int(ok.sum()), "recordings": len(test), "persistence_cm": 100 * float(persistence),
           "position_fitted": ratios(lambda z: position.predict(z) - position.predict(anchor)),
           "motion_fitted": {**ratios(lambda z: motion.predict(z - anchor)), "alpha": motion.alpha,
                             "cv_mean_error_m": {str(a): e for a, e in motion.cv_rmse.items()}},
           "model_id": model.model_id, "tokens": args.tokens, "split": args.split}
    for name in ("position_fitted", "motion_fitted"):
        r = res[name]
        print(f"{name}: model {r['model']:.3f}, perfect predictor {r['perfect_predictor']:.3f} of persistence")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
