"""Small bounded statistics used by the node cores for /diagnostics."""

from __future__ import annotations

from collections import deque

import numpy as np


class RollingStats:
    """Last ``window`` samples of a quantity (latency, period) with percentiles."""

    def __init__(self, window: int = 200) -> None:
        self._values: deque[float] = deque(maxlen=window)
        self.count = 0

    def add(self, value: float) -> None:
        self._values.append(float(value))
        self.count += 1

    def percentile(self, q: float) -> float:
        return float(np.percentile(self._values, q)) if self._values else float("nan")

    def summary(self, scale: float = 1.0) -> dict[str, float]:
        return {"count": self.count, "p50": self.percentile(50) * scale,
                "p95": self.percentile(95) * scale,
                "max": (max(self._values) * scale) if self._values else float("nan")}


class RateMeter:
    """Event rate over the last ``window`` events, from the times they happened (s)."""

    def __init__(self, window: int = 50) -> None:
        self._times: deque[float] = deque(maxlen=window)

    def tick(self, t: float) -> None:
        self._times.append(float(t))

    def rate(self) -> float:
        if len(self._times) < 2 or self._times[-1] <= self._times[0]:
            return 0.0
        return (len(self._times) - 1) / (self._times[-1] - self._times[0])
