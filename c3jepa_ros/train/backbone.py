"""``c3jepa train backbone``: self-supervised pretraining of the built-in small backbone.

Objective: masked denoising autoencoding on sim camera frames. Random 8x8 blocks (one
per output patch) are blanked and the image gets Gaussian noise; the stride-8 CNN trunk
(model/backbone.py) encodes it and a light upsampling decoder must reconstruct the clean
image, with extra weight on the blanked blocks so features have to carry context from
neighbouring patches. No labels are used for training. Afterwards the per-channel
feature mean/std is measured on training frames and stored in the checkpoint.

Diagnostic only (never a training signal for the backbone): a linear probe from patch
features to the majority privileged label (background, target, gripper, frame), fit on
train-split frames and scored on val-split frames, reported in the checkpoint JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from c3jepa_ros.data.features import patch_fractions
from c3jepa_ros.model.backbone import DEFAULT_SMALL_CHECKPOINT, SMALL_DEFAULTS, SmallBackbone
from c3jepa_ros.model.checkpoint import save_checkpoint
from c3jepa_ros.train.common import load_config, progress, seed_everything

DEFAULTS: dict = {
    "release": "/work/data/release-dev", "out": str(DEFAULT_SMALL_CHECKPOINT),
    "model": dict(SMALL_DEFAULTS), "steps": 1200, "batch": 32, "lr": 2e-3, "weight_decay": 1e-4,
    "mask_ratio": 0.4, "noise_std": 0.03, "masked_weight": 2.0, "max_recordings": 24, "frames_per_recording": 160,
    "probe_recordings": 6, "threads": 2, "seed": 0, "time_budget_s": 540,
}


class PixelDecoder(nn.Module):
    """Feature map [B, d_p, h, w] -> image [B, 3, 8h, 8w] by three x2 upsampling stages."""

    def __init__(self, feature_dim: int) -> None:
        super().__init__()
        chans = [feature_dim, 64, 32, 16]
        layers: list[nn.Module] = [nn.Conv2d(feature_dim, 64, 3, padding=1), nn.GELU()]
        for c_in, c_out in zip(chans[1:], chans[2:] + [16]):
            layers += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(c_in, c_out, 3, padding=1), nn.GELU()]
        layers += [nn.Conv2d(16, 3, 3, padding=1)]
        self.net = nn.Sequential(*layers)

    def forward(self, fmap: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(fmap))  # [B, 3, H, W]


def corrupt(images: torch.Tensor, mask_ratio: float, noise_std: float, block: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    """Blank random blocks and add noise. images [B, 3, H, W] -> (corrupted, block mask [B, 1, H, W])."""
    b, _, h, w = images.shape
    blocks = (torch.rand(b, 1, h // block, w // block) < mask_ratio).float()  # [B, 1, h, w]
    mask = F.interpolate(blocks, size=(h, w), mode="nearest")  # [B, 1, H, W]
    fill = images.mean(dim=(2, 3), keepdim=True)  # per-image mean colour
    x = images * (1 - mask) + fill * mask + noise_std * torch.randn_like(images)
    return x.clamp(0, 1), mask


def load_frames(release: Path, split: str, max_recordings: int, per_recording: int, seed: int,
                with_masks: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Sample camera frames (uint8 [N, H, W, 3]) and optionally privileged masks from one split."""
    from c3jepa_ros.data.manifest import load_manifest
    from c3jepa_ros.data.recording import load_recording

    manifest = load_manifest(release / "manifest.json")
    entries = [r for r in manifest.recordings if r.split == split]
    if not entries:
        raise RuntimeError(f"release {release} has no {split!r} recordings")
    rng = np.random.default_rng(seed)
    entries = [entries[i] for i in rng.permutation(len(entries))[:max_recordings]]
    images, masks = [], []
    for entry in progress(entries, desc=f"load {split} frames"):
        rec = load_recording(release / entry.path, cameras=tuple(manifest.cameras), state_dt=manifest.state_dt,
                             privileged=with_masks)
        ok = rec.present if not with_masks or rec.masks is None else rec.present & rec.mask_present
        t_idx, v_idx = np.nonzero(ok)
        pick = rng.permutation(len(t_idx))[:per_recording]
        images.append(rec.images[t_idx[pick], v_idx[pick]])
        if with_masks and rec.masks is not None:
            masks.append(rec.masks[t_idx[pick], v_idx[pick]])
    imgs = np.concatenate(images, axis=0)
    return imgs, (np.concatenate(masks, axis=0) if with_masks and masks else None)


@torch.no_grad()
def encode(backbone: SmallBackbone, images: np.ndarray, batch: int = 128) -> torch.Tensor:
    out = [backbone(torch.from_numpy(images[i:i + batch]).permute(0, 3, 1, 2).float() / 255.0)
           for i in range(0, len(images), batch)]
    return torch.cat(out, dim=0)  # [N, P, d_p]


def linear_probe(train_x: torch.Tensor, train_y: torch.Tensor, test_x: torch.Tensor, test_y: torch.Tensor,
                 classes: int = 4, steps: int = 300) -> dict:
    """Class-balanced logistic regression; returns per-class recall and mean IoU on the test set."""
    probe = nn.Linear(train_x.shape[1], classes)
    counts = torch.bincount(train_y, minlength=classes).float().clamp_min(1)
    opt = torch.optim.Adam(probe.parameters(), lr=0.05)
    for _ in range(steps):
        opt.zero_grad()
        F.cross_entropy(probe(train_x), train_y, weight=counts.sum() / counts).backward()
        opt.step()
    pred = probe(test_x).argmax(1)
    names = ["background", "target", "gripper", "frame"]
    out = {"test_patches": int(len(test_y))}
    ious = []
    for c in range(classes):
        tp = int(((pred == c) & (test_y == c)).sum())
        n_true, n_pred = int((test_y == c).sum()), int((pred == c).sum())
        out[f"recall_{names[c]}"] = tp / n_true if n_true else float("nan")
        if n_true:
            ious.append(tp / max(1, n_true + n_pred - tp))
    out["mean_iou"] = float(np.mean(ious)) if ious else float("nan")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None, help="YAML (params/backbone.yaml)")
    parser.add_argument("--release", type=Path, default=None, help="sim release directory (overrides config)")
    parser.add_argument("--out", type=Path, default=None, help="checkpoint stem (overrides config)")
    parser.add_argument("--steps", type=int, default=None)


def main(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, DEFAULTS)
    for key in ("release", "out", "steps"):
        if getattr(args, key, None) is not None:
            cfg[key] = str(getattr(args, key)) if key != "steps" else args.steps
    torch.set_num_threads(int(cfg["threads"]))
    seed_everything(int(cfg["seed"]))
    release = Path(cfg["release"])
    images, _ = load_frames(release, "train", cfg["max_recordings"], cfg["frames_per_recording"], cfg["seed"])
    print(f"pretraining on {len(images)} train frames of {images.shape[1:3]}")
    backbone = SmallBackbone(cfg["model"])
    decoder = PixelDecoder(backbone.feature_dim)
    params = list(backbone.trunk.parameters()) + list(decoder.parameters())
    opt = torch.optim.AdamW(params, lr=cfg["lr"], weight_decay=cfg["weight_decay"])
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg["lr"], total_steps=cfg["steps"], pct_start=0.1)
    backbone.trunk.train()
    t0, step, last = time.time(), 0, {}
    bar = progress(range(cfg["steps"]), desc="backbone")
    for step in bar:
        idx = np.random.randint(0, len(images), cfg["batch"])
        x = backbone.resize(torch.from_numpy(images[idx]).permute(0, 3, 1, 2).float() / 255.0)  # [B, 3, H, W]
        x = torch.where(torch.rand(x.shape[0], 1, 1, 1) < 0.5, x, x.flip(-1))  # horizontal flip augmentation
        xc, m = corrupt(x, cfg["mask_ratio"], cfg["noise_std"])
        recon = decoder(backbone.trunk(xc))
        err = (recon - x).square().mean(dim=1, keepdim=True)  # [B, 1, H, W]
        loss = (err * (1 + (cfg["masked_weight"] - 1) * m)).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        last = {"loss": float(loss), "masked_mse": float((err * m).sum() / m.sum().clamp_min(1))}
        bar.set_postfix(loss=f"{last['loss']:.4f}")
        if time.time() - t0 > cfg["time_budget_s"]:
            print(f"time budget {cfg['time_budget_s']} s reached at step {step + 1}")
            break
    train_s = time.time() - t0
    backbone.freeze()
    # Per-channel standardisation measured on (a sample of) the training frames.
    with torch.no_grad():
        sample = images[np.random.permutation(len(images))[:512]]
        feats = encode(backbone, sample).reshape(-1, backbone.feature_dim)  # [N*P, d_p]
        backbone.feat_mean.copy_(feats.mean(0))
        backbone.feat_std.copy_(feats.std(0).clamp_min(1e-4))
    probe = {}
    try:
        tr_img, tr_mask = load_frames(release, "train", cfg["probe_recordings"], 60, cfg["seed"] + 1, with_masks=True)
        va_img, va_mask = load_frames(release, "val", cfg["probe_recordings"], 60, cfg["seed"] + 2, with_masks=True)
        if tr_mask is not None and va_mask is not None:
            def xy(img, msk):
                x = encode(backbone, img).reshape(-1, backbone.feature_dim)
                y = torch.from_numpy(patch_fractions(msk, backbone.grid)).reshape(-1, 4).argmax(1)
                return x, y
            probe = linear_probe(*xy(tr_img, tr_mask), *xy(va_img, va_mask))
    except RuntimeError as exc:  # e.g. no val split: the probe is a diagnostic, training still counts
        probe = {"skipped": str(exc)}
    model_id = save_checkpoint(cfg["out"], backbone.state_dict(), backbone.config,
                               {"kind": "small", "objective": "masked denoising autoencoder (pixels)",
                                "train": {"steps": step + 1, "seconds": round(train_s, 1), "frames": int(len(images)),
                                          "release": str(release), **last},
                                "linear_probe_val": probe})
    print(json.dumps({"model_id": model_id, "out": cfg["out"], "train_s": round(train_s, 1), "probe": probe}, indent=1))
    return 0
