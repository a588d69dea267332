"""``c3jepa bench sim --json PATH``: simulator four-camera frames per second, end to end.

A run records ``workers`` recordings in parallel (spawned processes, as the release does):
physics, rendering with label masks, camera model, JPEG/PNG encoding and bag writing are
all inside the timed region. Frames/s = four-camera sets written by all workers together
/ wall time. The median over ``--runs`` runs is reported, with the spread, plus the
fraction of worker time spent rendering and the projected time of a 200 x 30 s release.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import tempfile
import time
from pathlib import Path

from c3jepa_ros.sim.release import _record_job, recording_seed

BENCH_BEHAVIOURS = ("auto_grasp", "teleop_wander", "interaction", "gripper_motion")


def bench(workers: int = 2, runs: int = 3, duration: float = 10.0, image_size: int = 96,
          image_format: str = "jpeg", tessellation: str = "fine") -> dict:
    results = []
    ctx = mp.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="c3jepa_bench_") as tmp, ctx.Pool(workers) as pool:
        # warm-up: import cost and GL context creation are paid once per worker, not per frame
        pool.map(_record_job, [_job(tmp, f"warm{i}", i, 1.0, image_size, image_format, tessellation) for i in range(workers)])
        for r in range(runs):
            jobs = [_job(tmp, f"run{r}_{i}", 100 * r + i, duration, image_size, image_format, tessellation) for i in range(workers)]
            t0 = time.perf_counter()
            summaries = pool.map(_record_job, jobs)
            wall = time.perf_counter() - t0
            frames = sum(s["frames"] for s in summaries)
            results.append({"wall_s": wall, "frames": frames, "fps": frames / wall,
                            "render_fraction": sum(s["render_s"] for s in summaries) / sum(s["wall_s"] for s in summaries)})
    fps = [r["fps"] for r in results]
    median = statistics.median(fps)
    return {"metric": "four-camera frames per second, end to end (physics, render incl. masks, camera model, "
                      "encode, bag write), all workers together",
            "workers": workers, "runs": runs, "duration_s": duration, "image_size": image_size,
            "image_format": image_format, "tessellation": tessellation, "median_fps": median, "min_fps": min(fps), "max_fps": max(fps),
            "median_render_fraction": statistics.median(r["render_fraction"] for r in results),
            "projected_release_200x30s_min": 200 * 30 * 4 / median / 60.0, "per_run": results}


def _job(tmp: str, name: str, i: int, duration: float, image_size: int, image_format: str,
         tessellation: str = "fine") -> dict:
    return {"index": i, "id": name, "behaviour": BENCH_BEHAVIOURS[i % len(BENCH_BEHAVIOURS)],
            "seed": recording_seed(12345, i), "out": tmp, "duration": duration, "image_size": image_size,
            "camera_rate": 4.0, "image_format": image_format, "current_max": 0.0, "tessellation": tessellation}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, help="write the figures as JSON here")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--duration", type=float, default=10.0, help="sim seconds per worker per run")
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--image-format", choices=("jpeg", "png", "rgb8"), default="jpeg")
    parser.add_argument("--tessellation", choices=("fine", "fast"), default="fine")


def main(args: argparse.Namespace) -> int:
    import os

    load_before = os.getloadavg()[0]
    out = bench(args.workers, args.runs, args.duration, args.image_size, args.image_format, args.tessellation)
    # the machine may be shared: the load average says how much of it the bench had
    out["load_average_1min_before"] = load_before
    out["load_average_1min_after"] = os.getloadavg()[0]
    text = json.dumps(out, indent=1)
    print(text)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    return 0
