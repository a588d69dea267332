"""Core of encoder_node: camera sets in, one OCPD state per state step out.

Flow: ``add_image`` (decoded RGB per camera, from the node's image callbacks) feeds the
shared approximate-time synchronizer; every synchronized (or, for a missing camera,
partial) set that is the first at or near the next time of the state grid is put on a
bounded queue; ``process_next`` (the node's worker thread) encodes the oldest queued set
with the recurrent slot state and returns a ``StateOutput``. Sets between state steps are
skipped by design (cameras run at or above the state rate) and counted as ``skipped``;
sets pushed out of a full queue because encoding fell behind are counted as ``dropped``.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from c3jepa_ros.data.sync import ApproximateTimeSynchronizer, SyncedSet
from c3jepa_ros.runtime.stats import RateMeter, RollingStats

NS = 1_000_000_000


@dataclass
class StateOutput:
    stamp_ns: int
    tokens: np.ndarray  # [5, D] float32
    visibility: np.ndarray  # [2, V] float32
    present: np.ndarray  # [V] bool
    degraded: bool
    encode_time_s: float
    sequence: int
    masks: np.ndarray | None = None  # [V, K, h, w] float32 slot masks, for debug overlays
    images: list[np.ndarray | None] = field(default_factory=list)  # the set's RGB frames


class EncoderPipeline:
    """Synchronize, gate to the state step, encode. Thread-safe between add and process."""

    def __init__(self, encoder: Any, cameras: list[str], state_dt: float = 0.25,
                 slop: float | None = None, queue_size: int = 8, max_wait: float | None = None,
                 backlog: int = 2, reset_gap_steps: float = 2.5) -> None:
        self.encoder = encoder
        self.cameras = list(cameras)
        self.state_dt_ns = int(round(state_dt * NS))
        slop = state_dt / 2 if slop is None else slop
        # A camera is declared missing for a set once the others are this far ahead.
        max_wait = 1.5 * state_dt if max_wait is None else max_wait
        self.sync = ApproximateTimeSynchronizer(
            len(self.cameras), queue_size, slop, allow_partial=True, max_wait=max_wait,
            jump_threshold=max(1.0, 4 * state_dt))
        self._queue: deque[SyncedSet] = deque()
        self._backlog = max(1, int(backlog))
        self._lock = threading.Lock()
        self._ready = threading.Condition(self._lock)
        self._next_due: int | None = None  # grid time of the next state (ns)
        self._last_encoded: int | None = None
        self._slot_state = encoder.init_state()
        self._reset_gap_ns = int(reset_gap_steps * self.state_dt_ns)
        self.sequence = 0
        self.counts = {"sets": 0, "partial_sets": 0, "skipped": 0, "dropped": 0,
                       "clock_resets": 0, "slot_resets": 0, "encode_errors": 0}
        self.encode_time = RollingStats()
        self.publish_rate = RateMeter()

    # -- producer side (image callbacks) ------------------------------------------------
    def add_image(self, camera_index: int, stamp_ns: int, rgb: np.ndarray) -> None:
        for synced in self.sync.add(camera_index, rgb, stamp_ns):
            self._offer(synced)

    def _offer(self, synced: SyncedSet) -> None:
        with self._lock:
            self.counts["sets"] += 1
            self.counts["partial_sets"] += int(synced.partial)
            due = self._next_due
            if due is not None and synced.stamp < due - self.state_dt_ns - self.sync.jump_ns:
                # Clock jumped backwards (bag loop, simulator restart): start a new grid.
                self.counts["clock_resets"] += 1
                due = None
            # States follow a grid of state steps anchored at the first set; the first set
            # within a quarter step of the next grid time is taken, the others skipped.
            tolerance = self.state_dt_ns // 4
            if due is not None and synced.stamp < due - tolerance:
                self.counts["skipped"] += 1
                return
            if due is None:
                due = synced.stamp
            steps_late = max(0, (synced.stamp - due + tolerance) // self.state_dt_ns)
            self._next_due = due + (steps_late + 1) * self.state_dt_ns
            if len(self._queue) >= self._backlog:
                self._queue.popleft()
                self.counts["dropped"] += 1
            self._queue.append(synced)
            self._ready.notify()

    # -- consumer side (worker thread) ---------------------------------------------------
    def wait_next(self, timeout: float) -> SyncedSet | None:
        with self._ready:
            if not self._queue:
                self._ready.wait(timeout)
            return self._queue.popleft() if self._queue else None

    def process_next(self, timeout: float = 0.0) -> StateOutput | None:
        synced = self.wait_next(timeout)
        return None if synced is None else self.encode(synced)

    def encode(self, synced: SyncedSet) -> StateOutput:
        present = np.array(synced.present, dtype=bool)  # [V]
        shape = next(m.shape for m in synced.msgs if m is not None)
        # Missing views get a black frame; the encoder leaves them out of fusion.
        images = np.stack([m if m is not None else np.zeros(shape, np.uint8)
                           for m in synced.msgs])  # [V, H, W, 3]
        if self._last_encoded is not None and (
                synced.stamp - self._last_encoded > self._reset_gap_ns or synced.stamp < self._last_encoded):
            self._slot_state = self.encoder.init_state()  # a gap: slots from t-1 are stale
            self.counts["slot_resets"] += 1
        started = time.perf_counter()
        tokens, visibility, masks, self._slot_state = self.encoder.step(images, present, self._slot_state)
        elapsed = time.perf_counter() - started
        self._last_encoded = synced.stamp
        self.encode_time.add(elapsed)
        self.publish_rate.tick(time.monotonic())
        self.sequence += 1
        return StateOutput(
            stamp_ns=synced.stamp, tokens=np.asarray(tokens, np.float32),
            visibility=np.asarray(visibility, np.float32), present=present,
            degraded=not bool(present.all()), encode_time_s=elapsed, sequence=self.sequence,
            masks=None if masks is None else np.asarray(masks, np.float32), images=list(synced.msgs))

    def diagnostics(self) -> dict[str, Any]:
        with self._lock:
            out = dict(self.counts)
            out["queued"] = len(self._queue)
        out["sync"] = self.sync.stats.as_dict()
        out["encode_ms"] = self.encode_time.summary(1e3)
        out["rate_hz"] = self.publish_rate.rate()
        return out
