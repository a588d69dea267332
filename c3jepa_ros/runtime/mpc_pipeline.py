"""Core of mpc_node: state history, command validation, faults, and the call to the planner.

``on_command`` keeps the current 18-channel command (zero-order hold, as in training);
``on_state`` appends (state, command in effect) to a 4-state history and plans when the
history is complete, contiguous, fresh and from the encoder the predictor was trained on.
Anything else yields no setpoint and a ``Fault`` with a reason the node reports in
/diagnostics; nothing here raises on bad input.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from c3jepa_ros.runtime.stats import RateMeter, RollingStats

NS = 1_000_000_000
N_THRUSTERS, N_GRIPPER = 12, 6


@dataclass
class Fault:
    reason: str  # stale_state | history_gap | warming_up | model_mismatch | no_goal | bad_state | clock_reset
    detail: str


class MpcPipeline:
    def __init__(self, planner: Any, encoder_model_id: str, state_dt: float = 0.25, history: int = 4,
                 stale_after: float = 1.0, gap_factor: float = 1.6) -> None:
        self.planner = planner
        self.encoder_model_id = encoder_model_id
        self.state_dt_ns = int(round(state_dt * NS))
        self.history_len = history
        self.stale_ns = int(round(stale_after * NS))
        self.gap_ns = int(round(gap_factor * state_dt * NS))
        self.history: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=history)
        self.command = np.zeros(N_THRUSTERS + N_GRIPPER, np.float32)  # [18] current command
        self.goal: np.ndarray | None = None  # [5, D]
        self.goal_source = ""
        self.latest_tokens: np.ndarray | None = None
        self.counts = {"states": 0, "plans": 0, "overruns": 0, "qp_fallbacks": 0,
                       "commands": 0, "commands_rejected_nan": 0, "commands_clipped": 0,
                       "commands_bad_length": 0}
        self.faults: dict[str, int] = {}
        self.last_fault: Fault | None = None
        self.plan_time = RollingStats()
        self.plan_rate = RateMeter()

    # -- inputs -----------------------------------------------------------------------
    def on_command(self, kind: str, values: Any) -> str | None:
        """Update the held command from a thruster (12) or gripper (6) message; returns a
        warning string when the message was rejected or clipped."""
        n, offset = (N_THRUSTERS, 0) if kind == "thrusters" else (N_GRIPPER, N_THRUSTERS)
        data = np.asarray(values, dtype=np.float64)
        self.counts["commands"] += 1
        if data.shape != (n,):
            self.counts["commands_bad_length"] += 1
            return f"{kind} command has {data.size} channels, expected {n}: ignored"
        if not np.isfinite(data).all():
            self.counts["commands_rejected_nan"] += 1
            return f"{kind} command has non-finite values {data.tolist()}: ignored, previous command held"
        warning = None
        if np.abs(data).max() > 1.0:
            self.counts["commands_clipped"] += 1
            warning = f"{kind} command outside [-1, 1] (max |u| = {np.abs(data).max():.3g}): clipped"
            data = np.clip(data, -1.0, 1.0)
        self.command[offset:offset + n] = data
        return warning

    def set_goal(self, tokens: np.ndarray, source: str) -> None:
        tokens = np.asarray(tokens, np.float32)
        if not np.isfinite(tokens).all():
            raise ValueError("goal state has non-finite tokens")
        self.goal, self.goal_source = tokens, source

    def capture_goal(self) -> bool:
        if self.latest_tokens is None:
            return False
        self.set_goal(self.latest_tokens.copy(), "captured")
        return True

    def _fault(self, reason: str, detail: str) -> Fault:
        self.faults[reason] = self.faults.get(reason, 0) + 1
        self.last_fault = Fault(reason, detail)
        return self.last_fault

    def on_state(self, stamp_ns: int, tokens: np.ndarray, model_id: str, now_ns: int,
                 deadline_s: float | None = None) -> Any:
        """Returns the planner's result, or a Fault (no setpoint must be published)."""
        self.counts["states"] += 1
        if model_id != self.encoder_model_id:
            return self._fault("model_mismatch", f"state from encoder {model_id!r}, predictor trained on "
                                                 f"{self.encoder_model_id!r}")
        tokens = np.asarray(tokens, np.float32)
        if not np.isfinite(tokens).all():
            return self._fault("bad_state", "state tokens are not finite")
        self.latest_tokens = tokens
        if now_ns - stamp_ns > self.stale_ns:
            return self._fault("stale_state", f"state is {(now_ns - stamp_ns) / 1e9:.2f} s old "
                                              f"(limit {self.stale_ns / 1e9:.2f} s)")
        if self.history:
            last = self.history[-1][0]
            if stamp_ns <= last:
                self.history.clear()
                self.history.append((stamp_ns, tokens, self.command.copy()))
                return self._fault("clock_reset", "state stamp went backwards; history restarted")
            if stamp_ns - last > self.gap_ns:
                self.history.clear()
                self.history.append((stamp_ns, tokens, self.command.copy()))
                return self._fault("history_gap", f"{(stamp_ns - last) / 1e9:.2f} s since the previous state "
                                                  f"(> {self.gap_ns / 1e9:.2f} s); history restarted")
        self.history.append((stamp_ns, tokens, self.command.copy()))
        if len(self.history) < self.history_len:
            return self._fault("warming_up", f"{len(self.history)}/{self.history_len} states in history")
        if self.goal is None:
            return self._fault("no_goal", "no goal set (goal topic, capture service or goal_bag parameter)")
        states = np.stack([h[1] for h in self.history])  # [H, 5, D]
        controls = np.stack([h[2] for h in self.history])  # [H, 18]
        deadline = self.state_dt_ns / NS if deadline_s is None else deadline_s
        result = self.planner.plan(states, controls, self.command.copy(), self.goal, deadline_s=deadline)
        self.counts["plans"] += 1
        self.counts["overruns"] += int(bool(getattr(result, "deadline_overrun", False)))
        self.counts["qp_fallbacks"] += int(getattr(result, "setpoint_status", "ok") != "ok")
        self.plan_time.add(getattr(result, "latency_s", float("nan")))
        self.plan_rate.tick(now_ns / NS)
        self.last_fault = None
        return result

    def diagnostics(self) -> dict[str, Any]:
        return {**self.counts, "faults": dict(self.faults),
                "last_fault": f"{self.last_fault.reason}: {self.last_fault.detail}" if self.last_fault else "",
                "history": len(self.history), "goal": self.goal_source or "none",
                "plan_ms": self.plan_time.summary(1e3), "rate_hz": self.plan_rate.rate()}
