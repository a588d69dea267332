"""How much an rclpy executor in the same process slows a predictor rollout on a worker thread.

    python tools/executor_gil_probe.py idle
    python tools/executor_gil_probe.py single 100   # SingleThreadedExecutor, 2 pub/sub pairs at 100 Hz
    python tools/executor_gil_probe.py events 100   # rclpy.experimental.EventsExecutor, same load

Runs 20 rollouts of 32 candidates x 12 steps of the shipped predictor on one torch thread in
a worker thread (as mpc_node plans), while the main thread spins the executor with two
publisher/subscriber pairs at the given rate (a 12-float and a 640-float message), and prints
the rollouts' median and p95. Run it in a private domain (ROS_DOMAIN_ID) on an otherwise
idle machine, and alternate the modes: this VM drifts. Used for docs/RESULTS.md, "MPC latency".
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
import torch

from c3jepa_ros.checkpoints import default_stem
from c3jepa_ros.model.predictor import load_predictor


def main() -> int:
    mode = sys.argv[1] if len(sys.argv) > 1 else "idle"
    rate = float(sys.argv[2]) if len(sys.argv) > 2 else 100.0
    if mode not in ("idle", "single", "events"):
        raise SystemExit("mode: idle | single | events")
    torch.set_num_threads(1)
    model = load_predictor(default_stem("predictor"))
    g = torch.Generator().manual_seed(0)
    hist = torch.randn(1, 4, 5, 128, generator=g)  # [B, H, K, D]
    hist_c = torch.rand(1, 4, 18, generator=g) * 2 - 1  # [B, H, C]
    fut = torch.rand(1, 32, 12, 18, generator=g) * 2 - 1  # [B, N, F, C]
    times: list[float] = []

    def work() -> None:
        for _ in range(3):
            model.rollout(hist, hist_c, fut)
        for _ in range(20):
            t0 = time.perf_counter()
            model.rollout(hist, hist_c, fut)
            times.append(time.perf_counter() - t0)

    worker = threading.Thread(target=work)
    received = 0
    if mode == "idle":
        worker.start()
        worker.join()
    else:
        import rclpy
        from std_msgs.msg import Float64MultiArray

        rclpy.init()
        node = rclpy.create_node("executor_gil_probe")

        def count(_msg) -> None:
            nonlocal received
            received += 1

        for topic, size in (("/probe_small", 12), ("/probe_large", 640)):
            pub = node.create_publisher(Float64MultiArray, topic, 10)
            node.create_subscription(Float64MultiArray, topic, count, 10)
            node.create_timer(1.0 / rate, lambda pub=pub, size=size: pub.publish(Float64MultiArray(data=[0.0] * size)))
        if mode == "events":
            from rclpy.experimental import EventsExecutor
            executor = EventsExecutor()
        else:
            from rclpy.executors import SingleThreadedExecutor
            executor = SingleThreadedExecutor()
        executor.add_node(node)
        worker.start()
        while worker.is_alive():
            executor.spin_once(timeout_sec=0.1)
        worker.join()
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown()
    ms = 1e3 * np.asarray(times)  # the same statistics as c3jepa bench
    print(f"{mode} rate {rate:g} Hz: rollout median {np.median(ms):.1f} ms, "
          f"p95 {np.percentile(ms, 95):.1f} ms, messages received {received}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
