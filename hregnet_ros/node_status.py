"""Counters and timings of the registration node, reported as diagnostic_msgs/DiagnosticArray."""
from __future__ import annotations

import os
import threading
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Header

COUNTERS = ("received", "processed", "dropped", "bad_clouds", "out_of_order", "duplicates",
            "fallbacks", "errors", "resets")
STATUS_NAME = "hregnet_ros: registration_node"


def rss_mb() -> float:
    """Resident memory of this process in MB (Linux /proc; 0 where unavailable)."""
    try:
        with open("/proc/self/statm") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError):
        return 0.0


class NodeStatus:
    """Thread-safe counts (see COUNTERS) and the latencies of the last ``window`` scans."""

    def __init__(self, device: str, weights: str, window: int = 100):
        self.device, self.weights = device, weights
        self._lock = threading.Lock()
        self.counts = dict.fromkeys(COUNTERS, 0)
        self._reported = dict(self.counts)
        self._latency_ms = deque(maxlen=window)
        self._registration_ms = deque(maxlen=window)
        self.last_fallback = ""

    def count(self, name: str) -> None:
        with self._lock:
            self.counts[name] += 1

    def processed(self, step, registration_ms: float, latency_ms: float) -> None:
        """A scan was published; ``latency_ms`` from its arrival to its publication."""
        with self._lock:
            self.counts["processed"] += 1
            self._latency_ms.append(latency_ms)
            self._registration_ms.append(registration_ms)
            if step.fallback:
                self.counts["fallbacks"] += 1
                self.last_fallback = f"scan {step.index}: {step.reason}"

    def diagnostics(self, stamp) -> DiagnosticArray:
        """One DiagnosticStatus; WARN while scans are skipped or fall back, ERROR on errors."""
        with self._lock:
            new = {k: self.counts[k] - self._reported[k] for k in COUNTERS}
            self._reported = dict(self.counts)
            values = {name: str(n) for name, n in self.counts.items()}
            for name, series in (("latency_ms", self._latency_ms),
                                 ("registration_ms", self._registration_ms)):
                if series:
                    values[f"{name}_mean"] = f"{np.mean(series):.1f}"
                    values[f"{name}_max"] = f"{np.max(series):.1f}"
            values.update(device=self.device, weights=self.weights,
                          last_fallback=self.last_fallback, rss_mb=f"{rss_mb():.1f}")
        if new["errors"]:
            level, message = DiagnosticStatus.ERROR, f"{new['errors']} scans failed with errors"
        elif new["fallbacks"] or new["bad_clouds"]:
            level = DiagnosticStatus.WARN
            message = f"{new['fallbacks']} fallbacks, {new['bad_clouds']} bad clouds"
        else:
            level, message = DiagnosticStatus.OK, f"{new['processed']} scans processed"
        status = DiagnosticStatus(level=level, name=STATUS_NAME, message=message,
                                  hardware_id=self.device,
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        return DiagnosticArray(header=Header(stamp=stamp), status=[status])
