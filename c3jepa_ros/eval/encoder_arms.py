"""``c3jepa eval encoder-arms``: paired recording-level CIs between two encoder evaluations.

    c3jepa eval encoder-arms --a out/encoder_810d2ada/eval_test.json --b out/arms_full/wsum/eval_test.json \
        --json out/results/arms_xattn_vs_wsum.json

Both inputs are ``c3jepa eval encoder --json`` outputs of the same release and split; each
carries every metric's [sum, count] per recording. For each metric the recordings are drawn
with replacement (1 000 replicates) and both arms are pooled over the same draw, so the
difference a - b and the ratio a / b get 95 % percentile CIs at the recording level (as
``eval predictor`` does for its ablations). Lower is better for the MSE and spurious-mass
metrics, higher for Dice and agreement; ``better`` names the arm on the right side of zero
when the CI excludes it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from c3jepa_ros.eval.stats import paired_bootstrap_sums

DEFAULT_KEYS = ("feature_mse", "target_decoder_dice", "gripper_decoder_dice", "target_group_dice",
                "gripper_group_dice", "target_heldout_feature_mse", "gripper_heldout_feature_mse",
                "target_heldout_dice", "gripper_heldout_dice")


class ArmsError(ValueError):
    """The two evaluations cannot be paired."""


def lower_is_better(key: str) -> bool:
    return "mse" in key or "spurious" in key


def compare(a: dict, b: dict, keys=DEFAULT_KEYS, n_boot: int = 1000, seed: int = 0) -> dict:
    """Paired bootstrap of each metric in ``keys`` between evaluation dicts ``a`` and ``b``."""
    for name, ev in (("a", a), ("b", b)):
        if "per_recording" not in ev:
            raise ArmsError(f"evaluation {name} ({ev.get('checkpoint')}) has no per_recording sums; "
                            "rerun it with the current `c3jepa eval encoder`")
    if (a["release"], a["split"]) != (b["release"], b["split"]):
        raise ArmsError(f"different data: {a['release']}:{a['split']} against {b['release']}:{b['split']}")
    recs = sorted(a["per_recording"])
    if recs != sorted(b["per_recording"]):
        raise ArmsError("the two evaluations scored different recordings")
    out = {"a": {"checkpoint": a["checkpoint"], "model_id": a["model_id"], "arm": a.get("arm")},
           "b": {"checkpoint": b["checkpoint"], "model_id": b["model_id"], "arm": b.get("arm")},
           "release": a["release"], "split": a["split"], "recordings": len(recs), "n_boot": n_boot,
           "metrics": {}}
    for key in keys:
        rows = [(a["per_recording"][r].get(key), b["per_recording"][r].get(key)) for r in recs]
        rows = [(x, y) for x, y in rows if x is not None and y is not None]
        if not rows:
            raise ArmsError(f"metric {key!r} is not in both evaluations' per-recording sums")
        res = paired_bootstrap_sums([x[0] for x, _ in rows], [x[1] for x, _ in rows],
                                    [y[0] for _, y in rows], [y[1] for _, y in rows], n_boot=n_boot, seed=seed)
        better = None
        if res["excludes_zero"]:
            a_higher = res["diff"]["lo"] > 0
            better = "b" if a_higher == lower_is_better(key) else "a"
        out["metrics"][key] = {**res, "lower_is_better": lower_is_better(key), "better": better}
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--a", type=Path, required=True, help="eval encoder JSON of arm a")
    parser.add_argument("--b", type=Path, required=True, help="eval encoder JSON of arm b")
    parser.add_argument("--keys", nargs="+", default=list(DEFAULT_KEYS))
    parser.add_argument("--n-boot", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="write the comparison here")


def main(args: argparse.Namespace) -> int:
    try:
        res = compare(json.loads(args.a.read_text()), json.loads(args.b.read_text()), args.keys, args.n_boot,
                      args.seed)
    except (ArmsError, OSError, json.JSONDecodeError) as exc:
        print(f"eval encoder-arms: {exc}")
        return 2
    print(f"a = {res['a']['arm']} {res['a']['model_id']}, b = {res['b']['arm']} {res['b']['model_id']}, "
          f"{res['recordings']} {res['split']} recordings")
    for key, m in res["metrics"].items():
        d = m["diff"]
        print(f"  {key:32s} a {m['a']['mean']:.4f}  b {m['b']['mean']:.4f}  a-b {d['mean']:+.4f} "
              f"({d['lo']:+.4f}..{d['hi']:+.4f})  better: {m['better'] or 'not separated'}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0
