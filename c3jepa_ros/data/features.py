"""Per-recording caches: frozen backbone features (fp16, as in the paper) and OCPD tokens.

``cache_release_features(release, backbone, out_dir)`` writes ``<out>/<recording_id>.npz``:

    feats        float16 [T, V, P, d_p]   frozen backbone patch features
    present      bool    [T, V]           camera present in the state's set
    stamps       int64   [T]              state stamps (ns)
    visibility   float32 [T, V, 2]        privileged visible-pixel fraction (target, gripper)
    priv_frac    float16 [T, V, P, 4]     privileged label fraction per patch (bg, target, gripper, frame)
    mask_valid   bool    [T, V]           privileged mask exists for that image
    anchor_frac  float16 [T, V, P, 4]     weak anchors (degraded masks) per patch -- train split only
    anchor_valid bool    [T, V]           anchor exists for that image -- train split only
    meta         str (JSON)               recording id, split, backbone id, grid, degradation seed

Weak anchors come from ``c3jepa_ros.sim.anchors.degrade_masks`` applied to the
privileged masks, and are written only for recordings of the train split, so no anchor
of a test recording can reach training. Evaluation reads ``priv_frac``.

``cache_tokens(encoder_stem, release_dir, out_dir)`` writes ``<out>/<id>.npz`` with
``tokens float32 [T, 5, 128]`` (plus ``present``, ``stamps``) for every recording and a
``READY`` file, for predictor training.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from c3jepa_ros.data.manifest import load_manifest

NUM_LABELS = 4  # 0 background, 1 target, 2 gripper, 3 ROV frame


class FeatureCacheError(RuntimeError):
    """A feature cache file is missing, inconsistent, or from another backbone."""


def patch_fractions(masks: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Label masks uint8 [N, H, W] -> per-patch label fractions float32 [N, h*w, 4] (area pooling)."""
    if masks.ndim != 3:
        raise ValueError(f"patch_fractions expects masks [N, H, W], got {masks.shape}")
    if masks.size and int(masks.max()) >= NUM_LABELS:
        raise ValueError(f"label mask value {int(masks.max())} outside 0..{NUM_LABELS - 1}")
    m = torch.from_numpy(np.ascontiguousarray(masks)).long()  # [N, H, W]
    onehot = F.one_hot(m, NUM_LABELS).permute(0, 3, 1, 2).float()  # [N, 4, H, W]
    frac = F.adaptive_avg_pool2d(onehot, grid)  # [N, 4, h, w]
    return frac.flatten(2).transpose(1, 2).numpy()  # [N, P, 4]


def weak_anchors(masks: np.ndarray, mask_valid: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Degrade privileged masks [T, V, H, W] into weak anchors with the sim's documented model.

    Returns (anchor masks uint8 [T, V, H, W], anchor_valid bool [T, V]).
    """
    from c3jepa_ros.sim.anchors import degrade_masks  # sim engineer's degradation model

    anchors, valid = degrade_masks(masks, seed)  # uint8 [T, V, H, W], bool [T, V]
    anchors, valid = np.asarray(anchors, dtype=np.uint8), np.asarray(valid, dtype=bool)
    if anchors.shape != masks.shape or valid.shape != masks.shape[:2]:
        raise FeatureCacheError(f"degrade_masks returned shapes {anchors.shape}, {valid.shape} for masks {masks.shape}")
    return anchors, valid & mask_valid


@torch.no_grad()
def backbone_features(backbone, images: np.ndarray, batch: int = 64) -> np.ndarray:
    """images uint8 [N, H, W, 3] -> float16 features [N, P, d_p]."""
    out = []
    for i in range(0, images.shape[0], batch):
        x = torch.from_numpy(images[i:i + batch]).permute(0, 3, 1, 2).float() / 255.0  # [b, 3, H, W]
        out.append(backbone(x).to(torch.float16).numpy())
    return np.concatenate(out, axis=0) if out else np.zeros((0,), np.float16)


def cache_recording(backbone, rec, rec_id: str, split: str, out_path: Path, anchor_seed: int) -> dict:
    """Write one recording's cache file; returns its meta dict."""
    t, v = rec.present.shape
    grid = tuple(backbone.grid)
    p = grid[0] * grid[1]
    feats = backbone_features(backbone, rec.images.reshape(t * v, *rec.images.shape[2:]))
    arrays = {"feats": feats.reshape(t, v, p, -1), "present": rec.present.astype(bool),
              "stamps": np.asarray(rec.stamps, dtype=np.int64)}
    arrays["visibility"] = (rec.visibility if rec.visibility is not None else np.zeros((t, v, 2))).astype(np.float32)
    if rec.masks is not None:
        valid = rec.mask_present.astype(bool) & rec.present
        arrays["priv_frac"] = patch_fractions(rec.masks.reshape(t * v, *rec.masks.shape[2:]), grid).reshape(
            t, v, p, NUM_LABELS).astype(np.float16)
        arrays["mask_valid"] = valid
        if split == "train":
            anchors, a_valid = weak_anchors(rec.masks, valid, anchor_seed)
            arrays["anchor_frac"] = patch_fractions(anchors.reshape(t * v, *anchors.shape[2:]), grid).reshape(
                t, v, p, NUM_LABELS).astype(np.float16)
            arrays["anchor_valid"] = a_valid
    meta = {"recording_id": rec_id, "split": split, "backbone_id": backbone.backbone_id, "grid": list(grid),
            "feature_dim": int(feats.shape[-1]), "cameras": list(rec.cameras), "anchor_seed": anchor_seed,
            "num_states": t, "stats": {k: v for k, v in rec.stats.items() if isinstance(v, (int, float, str))}}
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(out_path.name + ".tmp.npz")
    np.savez(tmp, meta=np.array(json.dumps(meta)), **arrays)
    tmp.replace(out_path)
    return meta


def cache_release_features(release_dir: str | Path, backbone, out_dir: str | Path,
                           splits: tuple[str, ...] = ("train", "val", "test"), overwrite: bool = False) -> list[dict]:
    """Cache features for every recording of the given splits; skips up-to-date files."""
    from c3jepa_ros.data.recording import load_recording

    release_dir, out_dir = Path(release_dir), Path(out_dir)
    manifest = load_manifest(release_dir / "manifest.json")
    metas = []
    entries = [r for r in manifest.recordings if r.split in splits]
    for entry in tqdm(entries, desc="feature cache", dynamic_ncols=True):
        out = out_dir / f"{entry.id}.npz"
        if out.exists() and not overwrite:
            try:
                meta = read_meta(out)
                if meta["backbone_id"] == backbone.backbone_id and meta["split"] == entry.split:
                    metas.append(meta)
                    continue
            except (FeatureCacheError, KeyError):
                pass  # unreadable or stale: rebuild it
        rec = load_recording(release_dir / entry.path, cameras=tuple(manifest.cameras), state_dt=manifest.state_dt)
        metas.append(cache_recording(backbone, rec, entry.id, entry.split, out, anchor_seed=int(entry.seed)))
    return metas


def read_meta(path: str | Path) -> dict:
    try:
        with np.load(path) as z:
            return json.loads(str(z["meta"]))
    except (OSError, ValueError, KeyError) as exc:
        raise FeatureCacheError(f"feature cache {path} is unreadable: {exc}") from exc


def load_cache(path: str | Path, backbone_id: str | None = None) -> dict[str, np.ndarray]:
    """Load one cache file into memory (feats kept fp16); checks the backbone id when given."""
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise FeatureCacheError(f"feature cache {path} is unreadable: {exc}") from exc
    data["meta"] = json.loads(str(data["meta"]))
    if backbone_id is not None and data["meta"]["backbone_id"] != backbone_id:
        raise FeatureCacheError(f"feature cache {path} is from backbone {data['meta']['backbone_id']}, "
                                f"expected {backbone_id}; rebuild it")
    return data


def cache_tokens(encoder_stem: str | Path, release_dir: str | Path, out_dir: str | Path,
                 feature_dir: str | Path | None = None) -> list[str]:
    """Encode every recording of a release into ``<out>/<id>.npz`` (tokens [T, 5, 128]) and write READY.

    When ``feature_dir`` holds caches from the encoder's backbone they are reused (same
    numbers as encoding the images, without recomputing the backbone).
    """
    from c3jepa_ros.data.recording import load_recording
    from c3jepa_ros.model.encoder import load_encoder

    enc = load_encoder(encoder_stem)
    release_dir, out_dir = Path(release_dir), Path(out_dir)
    manifest = load_manifest(release_dir / "manifest.json")
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "READY").unlink(missing_ok=True)
    done = []
    for entry in tqdm(manifest.recordings, desc="token cache", dynamic_ncols=True):
        cached = Path(feature_dir) / f"{entry.id}.npz" if feature_dir else None
        if cached is not None and cached.exists() and read_meta(cached)["backbone_id"] == enc.backbone_id:
            data = load_cache(cached, enc.backbone_id)
            present, stamps = data["present"], data["stamps"]
            tokens = enc.encode_feature_sequence(torch.from_numpy(data["feats"]).float(), present)
        else:
            rec = load_recording(release_dir / entry.path, cameras=tuple(manifest.cameras),
                                 state_dt=manifest.state_dt, privileged=False)
            present, stamps = rec.present, rec.stamps
            tokens = enc.encode_sequence(rec.images, present)
        np.savez(out_dir / f"{entry.id}.npz", tokens=tokens.numpy().astype(np.float32), present=present,
                 stamps=np.asarray(stamps, dtype=np.int64), encoder_model_id=np.array(enc.model_id),
                 split=np.array(entry.split))
        done.append(entry.id)
    (out_dir / "READY").write_text(json.dumps({"encoder_model_id": enc.model_id, "backbone_id": enc.backbone_id,
                                               "recordings": len(done), "time": time.time()}) + "\n")
    return done


def main(argv: list[str] | None = None) -> int:
    """``python -m c3jepa_ros.data.features ...``: the same as ``c3jepa cache features ...``."""
    import sys

    from c3jepa_ros.cli import main as cli_main

    return cli_main(["cache", "features", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
