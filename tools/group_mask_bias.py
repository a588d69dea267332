"""Precision, recall and Dice of the bound slots' group masks as a logit bias moves them.

    python tools/group_mask_bias.py --checkpoint c3jepa_ros/checkpoints/encoder \
        --release /work/data/release --features /work/data/features-anchored \
        --json out/results/group_mask_bias.json

A diagnostic for docs/ENCODER.md (j), not a change to the encoder: the group mask of an
object is the patches whose slot-attention argmax is its slot; here a bias b is added to that
slot's log-attention before the argmax (b < 0 claims fewer patches). The bias with the best
per-frame Dice is chosen on the val split and then read off the test split, so the test
figure is not tuned on test. Counting rules are those of ``c3jepa eval encoder``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from c3jepa_ros.data.manifest import load_manifest
from c3jepa_ros.eval.encoder import OBJECTS, recording_arrays, soft_dice
from c3jepa_ros.model.encoder import load_encoder

BIASES = np.round(np.arange(-6.0, 3.01, 0.5), 2)


@torch.no_grad()
def sweep(enc, release: Path, features: Path | None, split: str) -> dict:
    """Per object and bias: pooled precision, recall and Dice, and the per-frame mean Dice."""
    manifest = load_manifest(release / "manifest.json")
    entries = [e for e in manifest.recordings if e.split == split]
    # sums[name][i] = (claimed & owned, claimed, owned, per-frame Dice sum); frames[name] = count
    sums = {name: np.zeros((len(BIASES), 4)) for name in OBJECTS}
    frames = dict.fromkeys(OBJECTS, 0)
    for entry in entries:
        d = recording_arrays(enc, entry, release, manifest, features)
        out = enc.model.forward_sequence(d["feats"][None], d["present"][None], identity=enc.identity)
        log_attn = out["attn"][0].clamp_min(1e-12).log()  # [T, V, K, P]
        idx = out["obj_index"][0]  # [T, V, 2]
        labels = d["priv"].argmax(-1)  # [T, V, P]
        for o, (name, (_, label)) in enumerate(OBJECTS.items()):
            owned = (labels == label).float()  # [T, V, P]
            seen = (d["mask_valid"] & (owned.sum(-1) >= 1)).double()  # [T, V]
            frames[name] += int(seen.sum())
            slot = torch.nn.functional.one_hot(idx[..., o], log_attn.shape[2]).float()[..., None]  # [T, V, K, 1]
            for i, b in enumerate(BIASES):
                claimed = ((log_attn + float(b) * slot).argmax(2) == idx[..., o:o + 1]).float()  # [T, V, P]
                hit, n_claimed, n_owned = (claimed * owned).sum(-1), claimed.sum(-1), owned.sum(-1)
                dice = soft_dice(claimed, owned)  # [T, V]
                sums[name][i] += [float((x * seen).sum()) for x in (hit, n_claimed, n_owned, dice)]
    result = {}
    for name, s in sums.items():
        result[name] = [{"bias": float(b), "precision_pooled": s[i, 0] / max(s[i, 1], 1e-9),
                         "recall_pooled": s[i, 0] / max(s[i, 2], 1e-9),
                         "dice_pooled": 2 * s[i, 0] / max(s[i, 1] + s[i, 2], 1e-9),
                         "dice": s[i, 3] / max(frames[name], 1)} for i, b in enumerate(BIASES)]
    return {"recordings": len(entries), "frames": frames, "by_bias": result}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--release", required=True, type=Path)
    parser.add_argument("--features", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    enc = load_encoder(args.checkpoint)
    report = {"checkpoint": str(args.checkpoint), "encoder_model_id": enc.model_id}
    for split in ("val", "test"):
        report[split] = sweep(enc, args.release, args.features, split)
    for name in OBJECTS:
        val_rows = report["val"]["by_bias"][name]
        best = max(range(len(BIASES)), key=lambda i: val_rows[i]["dice"])
        at_zero = int(np.flatnonzero(BIASES == 0.0)[0])
        test_rows = report["test"]["by_bias"][name]
        report[f"{name}_chosen_on_val"] = {"bias": float(BIASES[best]), "val": val_rows[best],
                                           "test": test_rows[best], "test_at_zero_bias": test_rows[at_zero]}
        t0, tb = test_rows[at_zero], test_rows[best]
        print(f"{name}: bias {BIASES[best]:+.1f} (val); test Dice {t0['dice']:.3f} -> {tb['dice']:.3f}, "
              f"precision {t0['precision_pooled']:.3f} -> {tb['precision_pooled']:.3f}, "
              f"recall {t0['recall_pooled']:.3f} -> {tb['recall_pooled']:.3f}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
