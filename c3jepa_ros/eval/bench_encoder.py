"""``c3jepa bench encoder``: OCPD state steps per second and per-step latency on this CPU.

    c3jepa bench encoder --json PATH [--checkpoint STEM] [--threads 2] [--runs 5] [--steps 40]

Each step is ``OcpdEncoder.step`` on a full camera set (uint8 [V, H, W, 3] in, state out):
uint8 conversion, backbone on every present view, slot attention, identity, visibility,
fusion and state assembly, i.e. everything the encoder node does per state except
message conversion and publishing. Frames come from the sample bag when one is given
(``--bag``), else uniform noise (the compute does not depend on content). Reported:
median over runs of steps/s, and p50/p95 latency over all timed steps; also the same with
one camera missing (degraded set).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from c3jepa_ros.model.backbone import DEFAULT_SMALL_CHECKPOINT, load_backbone
from c3jepa_ros.model.encoder import OcpdEncoder, OcpdModel, load_encoder

DEFAULT_ENCODER = DEFAULT_SMALL_CHECKPOINT.parent / "encoder"


def time_steps(enc: OcpdEncoder, frames: np.ndarray, present: np.ndarray, runs: int, steps: int,
               warmup: int = 5) -> dict:
    """frames uint8 [N, V, H, W, 3] cycled; returns rate and latency statistics."""
    state = enc.init_state()
    for i in range(warmup):
        _, _, _, state = enc.step(frames[i % len(frames)], present, state)
    rates, lat = [], []
    for _ in range(runs):
        t_run = time.perf_counter()
        for i in range(steps):
            t0 = time.perf_counter()
            _, _, _, state = enc.step(frames[i % len(frames)], present, state)
            lat.append(time.perf_counter() - t0)
        rates.append(steps / (time.perf_counter() - t_run))
    ms = np.array(lat) * 1e3
    return {"steps_per_s_median": float(np.median(rates)), "steps_per_s_runs": [round(r, 2) for r in rates],
            "latency_ms_p50": float(np.percentile(ms, 50)), "latency_ms_p95": float(np.percentile(ms, 95)),
            "latency_ms_max": float(ms.max()), "timed_steps": int(len(ms))}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=str(DEFAULT_ENCODER), help="encoder checkpoint stem")
    parser.add_argument("--random-weights", action="store_true",
                        help="untrained encoder + random small backbone (no checkpoint needed; same compute)")
    parser.add_argument("--bag", type=Path, default=None, help="take frames from this recording")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--size", type=int, nargs=2, default=[96, 96], metavar=("H", "W"))
    parser.add_argument("--json", type=Path, default=None)


def main(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    if args.random_weights:
        backbone = load_backbone("small", checkpoint="random")
        enc = OcpdEncoder(OcpdModel({"feature_dim": backbone.feature_dim, "grid": list(backbone.grid)}), backbone)
    else:
        enc = load_encoder(args.checkpoint)
    v = len(enc.cameras)
    if args.bag is not None:
        from c3jepa_ros.data.recording import load_recording

        rec = load_recording(args.bag, cameras=tuple(enc.cameras), privileged=False)
        frames = rec.images[: max(8, min(64, len(rec.images)))]
    else:
        frames = np.random.default_rng(0).integers(0, 256, (16, v, *args.size, 3), dtype=np.uint8)
    full = time_steps(enc, frames, np.ones(v, bool), args.runs, args.steps)
    degraded_present = np.ones(v, bool)
    degraded_present[0] = False
    degraded = time_steps(enc, frames, degraded_present, max(1, args.runs // 2), args.steps)
    result = {"model_id": enc.model_id, "backbone_id": enc.backbone_id, "cameras": enc.cameras,
              "image_size": list(frames.shape[2:4]), "threads": args.threads, "runs": args.runs,
              "steps_per_run": args.steps, "cpu": platform.processor() or platform.machine(),
              "cpu_count": os.cpu_count(), "load_avg_1min": os.getloadavg()[0],
              "all_cameras": full, f"without_{enc.cameras[0]}": degraded,
              "targets": {"steps_per_s_min": 8.0, "latency_ms_p95_max": 60.0},
              "pass": full["steps_per_s_median"] >= 8.0 and full["latency_ms_p95"] <= 60.0}
    text = json.dumps(result, indent=2)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    print(text)
    return 0
