"""encoder_node: synchronized cameras -> /ocpd/state, debug overlays and /diagnostics.

Thin ROS glue around ``runtime.encoder_pipeline.EncoderPipeline``: image callbacks decode
and feed the synchronizer (fast, on the executor thread); one worker thread encodes the
queued camera sets with the slot encoder so a slow step never blocks the subscriptions.
Bad images (wrong encoding or size, undecodable data) are counted per camera and logged
(throttled); a camera that stops publishing degrades the state, flagged in the message,
and never stops the node.
"""

from __future__ import annotations

import argparse
import threading
import time
from typing import Any

import numpy as np

NODE_NAME = "encoder_node"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default="", help="encoder checkpoint stem (default: the shipped one)")
    parser.add_argument("--params-file", default="", help="ROS parameter YAML (default params/encoder_node.yaml)")


def _make_node(overrides: dict[str, Any], parameters: dict[str, Any] | None = None, context: Any = None):
    """Build the node. ``overrides["checkpoint"]`` (CLI) wins over the parameter;
    ``parameters`` are ROS parameter overrides (in-process use, tests); ``context`` an rclpy Context."""
    from c3jepa_msgs.msg import OcpdState
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, qos_profile_sensor_data
    from sensor_msgs.msg import CompressedImage, Image

    from c3jepa_ros.data.images import ImageError, decode_image, encode_image
    from c3jepa_ros.model.encoder import load_encoder
    from c3jepa_ros.nodes.convert import diagnostic_status, ocpd_to_msg, rclpy_class, time_ns
    from c3jepa_ros.nodes.params import declare
    from c3jepa_ros.runtime.encoder_pipeline import EncoderPipeline
    from c3jepa_ros.runtime.overlay import slot_overlay
    from c3jepa_ros.runtime.stats import RollingStats
    from c3jepa_ros.checkpoints import default_stem

    class EncoderNode(Node):
        def __init__(self) -> None:
            super().__init__(NODE_NAME, context=context,
                             parameter_overrides=[Parameter(k, value=v) for k, v in (parameters or {}).items()])
            p = lambda *a, **k: declare(self, *a, **k)  # noqa: E731
            self.cameras = list(p("cameras", ["front", "right", "bottom", "rear"], "camera names, encoder order"))
            topic_fmt = p("image_topic", "/rov/camera/{camera}/image_raw", "camera topic; {camera} is replaced")
            compressed = p("compressed", False, "subscribe to <image_topic>/compressed (CompressedImage)")
            checkpoint = overrides.get("checkpoint") or p("checkpoint", "", "encoder checkpoint stem; empty: shipped")
            state_dt = p("state_dt", 0.25, "state step (s)", min_value=0.01, max_value=10.0)
            slop = p("slop", 0.125, "approximate-time sync slop (s)", min_value=0.0, max_value=5.0)
            max_wait = p("max_wait", 0.375, "declare a camera missing once others are this far ahead (s)",
                         min_value=0.0, max_value=10.0)
            queue_size = p("queue_size", 8, "sync queue per camera", min_value=1, max_value=1000)
            width = p("image_width", 0, "expected image width (0: the model's)", min_value=0, max_value=4096)
            height = p("image_height", 0, "expected image height (0: the model's)", min_value=0, max_value=4096)
            self.publish_overlay = p("publish_overlay", False, "publish /ocpd/overlay/<camera> debug images")
            self.frame_id = p("frame_id", "base_link", "frame_id of the published state")
            diag_period = p("diagnostics_period", 1.0, "diagnostics period (s)", min_value=0.1, max_value=60.0)
            threads = p("torch_threads", 2, "torch intra-op threads", min_value=1, max_value=64)

            import torch

            torch.set_num_threads(int(threads))
            self.encoder = load_encoder(checkpoint or default_stem("encoder"))
            if len(self.cameras) != len(self.encoder.cameras):
                raise ValueError(f"encoder_node: parameter cameras {self.cameras} has {len(self.cameras)} entries; "
                                 f"encoder {self.encoder.model_id} was trained on {self.encoder.cameras}")
            if self.cameras != self.encoder.cameras:  # renamed rig: order is what binds views to the model
                self.get_logger().warning(f"camera names {self.cameras} differ from the encoder's "
                                          f"{self.encoder.cameras}; views are matched by position")
            # The backbone resizes any input, but the model saw only its input size in training:
            # other sizes are refused unless image_width/height say what the rig sends.
            h, w = self.encoder.backbone.input_size
            self.expected_size = (height or h, width or w)
            self.pipeline = EncoderPipeline(self.encoder, self.cameras, state_dt=state_dt, slop=slop,
                                            queue_size=queue_size, max_wait=max_wait)
            self.bad_images = {c: 0 for c in self.cameras}
            self.received = {c: 0 for c in self.cameras}
            self.last_stamp: dict[str, int | None] = {c: None for c in self.cameras}
            self.last_error = ""
            self.last_error_at = float("-inf")  # monotonic s of the last bad image
            self.last_rx = float("-inf")  # monotonic s of the last good image, any camera
            # A bad image keeps the status at WARN this long (counts stay in the values).
            self.error_hold_s = max(5.0, 2 * diag_period)
            self.latency = RollingStats()

            self.state_pub = self.create_publisher(OcpdState, "/ocpd/state", QoSProfile(depth=10))
            self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", QoSProfile(depth=10))
            self.overlay_pubs = {}
            if self.publish_overlay:
                self.overlay_pubs = {c: self.create_publisher(Image, f"/ocpd/overlay/{c}", qos_profile_sensor_data)
                                     for c in self.cameras}
            msg_type = CompressedImage if compressed else Image
            for index, cam in enumerate(self.cameras):
                topic = topic_fmt.format(camera=cam) + ("/compressed" if compressed else "")
                self.create_subscription(msg_type, topic, self._image_cb(index, cam, topic), qos_profile_sensor_data)
            self.create_timer(diag_period, self._publish_diagnostics)
            self._stop = threading.Event()
            self._worker = threading.Thread(target=self._work, name="encoder-worker", daemon=True)
            self._worker.start()
            self.get_logger().info(
                f"encoder {self.encoder.model_id} (backbone {self.encoder.backbone_id}) on cameras {self.cameras}, "
                f"state step {state_dt} s, images {self.expected_size}")

        def _image_cb(self, index: int, cam: str, topic: str):
            def callback(msg: Any) -> None:
                t_ns = time_ns(msg.header.stamp)
                self.received[cam] += 1
                try:
                    rgb = decode_image(msg, topic=topic, t_ns=t_ns, expected_size=self.expected_size)
                except ImageError as exc:
                    self.bad_images[cam] += 1
                    self.last_error, self.last_error_at = str(exc), time.monotonic()
                    self.get_logger().warning(str(exc), throttle_duration_sec=5.0)
                    return
                self.last_stamp[cam] = t_ns
                self.last_rx = time.monotonic()
                self.pipeline.add_image(index, t_ns, rgb)
            return callback

        def _work(self) -> None:
            while not self._stop.is_set():
                try:
                    out = self.pipeline.process_next(timeout=0.2)
                except Exception as exc:  # keep the node alive; the diagnostic says why
                    self.pipeline.counts["encode_errors"] += 1
                    self.last_error = f"encode failed: {exc}"
                    self.get_logger().error(self.last_error, throttle_duration_sec=5.0)
                    continue
                if out is None:
                    continue
                latency = max(0.0, time.time() - out.stamp_ns / 1e9) if not self._use_sim_time() else \
                    max(0.0, (self.get_clock().now().nanoseconds - out.stamp_ns) / 1e9)
                self.latency.add(latency)
                self.state_pub.publish(ocpd_to_msg(out, self.cameras, self.frame_id, self.encoder.model_id,
                                                   self.encoder.backbone_id, latency))
                if self.overlay_pubs and out.masks is not None:
                    for v, cam in enumerate(self.cameras):
                        if out.images[v] is None:
                            continue
                        over = slot_overlay(out.images[v], out.masks[v])  # [H, W, 3]
                        self.overlay_pubs[cam].publish(encode_image(over, out.stamp_ns, cam, factory=rclpy_class))

        def _use_sim_time(self) -> bool:
            return bool(self.get_parameter("use_sim_time").value)

        def _publish_diagnostics(self) -> None:
            diag = self.pipeline.diagnostics()
            newest = max((s for s in self.last_stamp.values() if s is not None), default=None)
            silent = [c for c, s in self.last_stamp.items()
                      if newest is not None and (s is None or newest - s > 2 * self.pipeline.state_dt_ns)]
            level, message = DiagnosticStatus.OK, "ok"
            if silent:
                level, message = DiagnosticStatus.WARN, f"camera(s) missing or late: {silent}; state degraded"
            if self.last_error and time.monotonic() - self.last_error_at < self.error_hold_s:
                level, message = DiagnosticStatus.WARN, f"{message}; last bad input: {self.last_error}"
            quiet_s = time.monotonic() - self.last_rx
            if newest is None:
                level, message = DiagnosticStatus.WARN, "no camera images received yet"
            elif quiet_s > 4 * self.pipeline.state_dt_ns / 1e9:
                level, message = DiagnosticStatus.ERROR, f"no valid camera image for {quiet_s:.1f} s; no states"
            values = {"encoder_model_id": self.encoder.model_id, "backbone_id": self.encoder.backbone_id,
                      "received": self.received, "bad_images": self.bad_images, "missing_cameras": ",".join(silent),
                      "latency_ms": self.latency.summary(1e3), **diag}
            array = DiagnosticArray()
            array.header.stamp = self.get_clock().now().to_msg()
            array.status = [diagnostic_status(f"{self.get_name()}: ocpd encoder", "c3jepa_ros", level, message, values)]
            self.diag_pub.publish(array)

        def destroy_node(self) -> None:
            self._stop.set()
            self._worker.join(timeout=2.0)
            super().destroy_node()

    return EncoderNode()


def main(args: argparse.Namespace) -> int:
    from c3jepa_ros.nodes.spin import spin_node

    return spin_node(args, _make_node, "encoder_node.yaml")
