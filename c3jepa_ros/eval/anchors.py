"""``c3jepa eval anchors``: how good the weak anchors themselves are, at several patch grids.

    c3jepa eval anchors --release DIR --split test --grid 12 24 48 --json PATH

The binding loss learns from weak anchors (``degrade_masks`` with each recording's seed), so
their own task-group Dice against the privileged labels is a reference for what binding can
reach from them. ``eval encoder`` reports it at the encoder's grid; this command scores the
same anchors at any square grids, to see how the patch size of a backbone would change that
reference before training one (same counting rules as ``eval encoder``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from tqdm import tqdm

from c3jepa_ros.eval.encoder import Acc, anchor_reference


def score_grids(release: Path, split: str, grids: list[int], max_recordings: int | None = None) -> dict:
    from c3jepa_ros.data.manifest import load_manifest
    from c3jepa_ros.data.recording import load_recording

    manifest = load_manifest(release / "manifest.json")
    entries = [r for r in manifest.recordings if r.split == split][:max_recordings]
    if not entries:
        raise RuntimeError(f"release {release} has no {split!r} recordings")
    accs, t0 = {g: Acc() for g in grids}, time.time()
    for entry in tqdm(entries, desc=f"anchors ({split})", unit="rec"):
        rec = load_recording(release / entry.path, cameras=tuple(manifest.cameras), state_dt=manifest.state_dt)
        if rec.masks is None:
            raise RuntimeError(f"{entry.id}: the recording has no privileged label masks")
        for g, acc in accs.items():
            anchor_reference(rec.masks, rec.mask_present & rec.present, int(entry.seed), (g, g), acc)
    image = list(rec.masks.shape[-2:])
    return {"release": str(release), "split": split, "recordings": len(entries), "image_size": image,
            "eval_s": round(time.time() - t0, 1),
            "grids": {f"{g}x{g}": {"patch_px": [image[0] / g, image[1] / g], **accs[g].result()} for g in grids}}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--release", type=Path, required=True)
    parser.add_argument("--split", default="test", choices=["train", "val", "test"])
    parser.add_argument("--grid", type=int, nargs="+", default=[12, 24], help="square patch grids to score")
    parser.add_argument("--max-recordings", type=int, default=None)
    parser.add_argument("--json", type=Path, default=None, help="write the results here")


def main(args: argparse.Namespace) -> int:
    if any(g < 1 for g in args.grid):
        raise SystemExit(f"eval anchors: grids must be positive, got {args.grid}")
    res = score_grids(args.release, args.split, args.grid, args.max_recordings)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    for name, r in res["grids"].items():
        print(f"{name}: target {r['target_anchor_group_dice']:.3f}, gripper {r['gripper_anchor_group_dice']:.3f}"
              f" (pooled {r['target_anchor_group_dice_pooled']:.3f} / {r['gripper_anchor_group_dice_pooled']:.3f})")
    return 0
