"""Counters and timings of the registration node, reported as diagnostic_msgs/DiagnosticArray."""
from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import asdict, is_dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Header

from hregnet_core.runtime import rss_mb

COUNTERS = ("received", "processed", "dropped", "bad_clouds", "out_of_order", "duplicates",
            "waiting_for_mount", "fallbacks", "errors", "resets")
# what the online schedule adds: the share of scans with a frame-gap constraint, the
# network's lag behind the front end, the front end's and the network's mean time
ONLINE_VALUES = ("frame_gap_coverage", "network_lag_scans", "network_lag_max",
                 "registration_ms_mean", "network_ms_mean")
STATUS_SUFFIX = ": odometry"
# what the node reports of its Registrar and FrameGapOdometry, read back from the objects
REGISTRAR_SETTINGS = ("num_points", "voxel_size", "min_range", "max_range", "matcher_precision",
                      "feature_precision", "refinement")
ODOMETRY_SETTINGS = ("limits", "verification")  # dataclasses of limits, reported field by field


def status_name(node_fully_qualified_name: str) -> str:
    """The diagnostic_updater convention: the node's name, so that two instances differ."""
    return node_fully_qualified_name + STATUS_SUFFIX


def effective_settings(registrar, odometry) -> dict[str, str]:
    """The settings the registrar and the odometry run with, as diagnostic values."""
    values = {name: str(getattr(registrar, name)) for name in REGISTRAR_SETTINGS
              if hasattr(registrar, name)}
    values["frame_gap"] = str(odometry.frame_gap)
    for group in ODOMETRY_SETTINGS:
        limits = getattr(odometry, group, None)
        if is_dataclass(limits):
            values.update((name, str(value)) for name, value in asdict(limits).items())
    return values


class NodeStatus:
    """Thread-safe counts (see COUNTERS), the latencies of the last ``window`` scans, and the
    health they add up to.

    WARN when no cloud arrived for ``stale_input_s`` (0: never) or scans were skipped or fell
    back since the last report; ERROR on errors, or once ``error_after_failures`` scans in a
    row failed (fell back or raised). ``hardware_id`` may be set later (the LiDAR frame,
    known at the first cloud).
    """

    def __init__(self, name: str, device: str, weights: str, *, hardware_id: str = "",
                 stale_input_s: float = 0.0, error_after_failures: int = 0, window: int = 100):
        self.name, self.device, self.weights, self.hardware_id = name, device, weights, hardware_id
        self.stale_input_s, self.error_after_failures = stale_input_s, error_after_failures
        self._lock = threading.Lock()
        self.counts = dict.fromkeys(COUNTERS, 0)
        self.constraints: dict[str, int] = {}  # published_*, won_*_*, gated_* (odometry steps)
        self._reported = dict(self.counts)
        self._latency_ms = deque(maxlen=window)
        self._registration_ms = deque(maxlen=window)
        self._network_ms = deque(maxlen=window)
        self.network_counts: dict[str, int] = {}  # network_<source> (online schedule)
        self.frame_gap_coverage: float | None = None
        self.network_lag_scans = self.network_lag_max = 0
        self.last_fallback = ""
        self.failures_in_a_row = 0
        self._last_input_s = time.monotonic()  # from the start: no input at all is stale too

    def count(self, name: str) -> None:
        """Add one to the counter ``name`` (one of COUNTERS)."""
        with self._lock:
            self.counts[name] += 1
            if name == "received":
                self._last_input_s = time.monotonic()
            elif name == "errors":
                self.failures_in_a_row += 1

    def processed(self, step, registration_ms: float, latency_ms: float) -> None:
        """A scan is about to be published; ``latency_ms`` from its arrival to then."""
        with self._lock:
            self.counts["processed"] += 1
            self._latency_ms.append(latency_ms)
            self._registration_ms.append(registration_ms)
            # how the published pose was made, which guess won each constraint, what was gated
            for key in step.tallies():
                self.constraints[key] = self.constraints.get(key, 0) + 1
            if step.fallback:
                self.counts["fallbacks"] += 1
                self.failures_in_a_row += 1
                self.last_fallback = f"scan {step.index}: {step.reason}"
            else:
                self.failures_in_a_row = 0

    def network(self, correction, coverage: float, network_ms: float) -> None:
        """The online network's run ended (``correction``: hregnet_core.online.Correction);
        ``coverage``: the share of scans that have received a frame-gap constraint."""
        with self._lock:
            key = f"network_{correction.source}"
            self.network_counts[key] = self.network_counts.get(key, 0) + 1
            self._network_ms.append(network_ms)
            self.frame_gap_coverage = coverage
            if correction.source != "none" or correction.lag_scans:
                self.network_lag_scans = correction.lag_scans
                self.network_lag_max = max(self.network_lag_max, correction.lag_scans)

    def diagnostics(self, stamp, settings: dict[str, str] | None = None) -> DiagnosticArray:
        """One DiagnosticStatus: the counts, timings, device and ``settings`` as values."""
        with self._lock:
            new = {k: self.counts[k] - self._reported[k] for k in COUNTERS}
            self._reported = dict(self.counts)
            values = {name: str(n) for name, n in (*self.counts.items(),
                                                    *sorted(self.constraints.items()))}
            values.update((name, str(n)) for name, n in sorted(self.network_counts.items()))
            if self.frame_gap_coverage is not None:
                values["frame_gap_coverage"] = f"{self.frame_gap_coverage:.3f}"
                values["network_lag_scans"] = str(self.network_lag_scans)
                values["network_lag_max"] = str(self.network_lag_max)
            for name, series in (("latency_ms", self._latency_ms),
                                 ("registration_ms", self._registration_ms),
                                 ("network_ms", self._network_ms)):
                if series:
                    values[f"{name}_mean"] = f"{np.mean(series):.1f}"
                    values[f"{name}_max"] = f"{np.max(series):.1f}"
            values.update(device=self.device, weights=self.weights,
                          last_fallback=self.last_fallback, rss_mb=f"{rss_mb():.1f}",
                          failures_in_a_row=str(self.failures_in_a_row), **(settings or {}))
            level, message = self._health(new, time.monotonic() - self._last_input_s)
        status = DiagnosticStatus(level=level, name=self.name, message=message,
                                  hardware_id=self.hardware_id,
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        return DiagnosticArray(header=Header(stamp=stamp), status=[status])

    def _health(self, new: dict[str, int], input_age_s: float) -> tuple[bytes, str]:
        """(level, message) from the counts since the last report and the input's age."""
        if self.error_after_failures and self.failures_in_a_row >= self.error_after_failures:
            return DiagnosticStatus.ERROR, (f"{self.failures_in_a_row} scans in a row failed "
                                            f"(last: {self.last_fallback or 'an error'})")
        if new["errors"]:
            return DiagnosticStatus.ERROR, f"{new['errors']} scans failed with errors"
        if self.stale_input_s and input_age_s > self.stale_input_s:
            return DiagnosticStatus.WARN, (f"no cloud received for {input_age_s:.1f} s "
                                           f"(stale_input_s {self.stale_input_s})")
        skipped = {name: new[name] for name in ("fallbacks", "bad_clouds", "out_of_order",
                                                "duplicates", "waiting_for_mount") if new[name]}
        if skipped:
            return DiagnosticStatus.WARN, ", ".join(f"{n} {name.replace('_', ' ')}"
                                                    for name, n in skipped.items())
        return DiagnosticStatus.OK, f"{new['processed']} scans processed"
