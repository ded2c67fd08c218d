"""Progress of a long loop on stderr: a tqdm bar on a terminal, one line per stage elsewhere.

Redirected to a file or a CI log, a bar would write a carriage-return frame per update;
there a stage writes one line when it starts, one when it ends, and between them one every
``HEARTBEAT_S`` seconds at most, so a log of a long run (an epoch of half an hour) shows how
far it is. Nothing goes to stdout, which stays a command's result (``--json``).
"""
from __future__ import annotations

import sys
import time

HEARTBEAT_S = 60.0  # the least time between two progress lines of one stage off a terminal


def progress(iterable=None, *, total: int | None = None, desc: str = "", unit: str = "it",
             enabled: bool = True):
    """Wrap ``iterable`` (or count ``update()`` calls up to ``total``) with progress on stderr.

    Returns a tqdm bar when stderr is a terminal, else a :class:`StageLines`; both iterate,
    and have ``update()``, ``set_postfix(**values)`` and ``close()``. ``enabled=False``
    shows nothing.
    """
    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = len(iterable)
    if enabled and sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit)
    return StageLines(iterable, total=total, desc=desc, unit=unit, enabled=enabled)


class StageLines:
    """The progress of one stage as plain lines on stderr: its start, its end, and its count
    every ``HEARTBEAT_S`` seconds in between."""

    def __init__(self, iterable=None, *, total: int | None, desc: str, unit: str,
                 enabled: bool = True):
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.enabled, self.n, self.postfix = enabled, 0, {}
        self._start_s, self._closed = time.monotonic(), False
        self._last_s = self._start_s
        of = f" of {total} {unit}" if total is not None else ""
        self._write(f"{desc}: started{of}")

    def __iter__(self):
        try:
            for item in self.iterable:
                yield item
                self.n += 1
                self._heartbeat()
        finally:
            self.close()

    def update(self, n: int = 1) -> None:
        """Count ``n`` more items (when not iterating)."""
        self.n += n
        self._heartbeat()

    def _heartbeat(self) -> None:
        """A line with the count so far (and the time left, with a total) when the last line
        is ``HEARTBEAT_S`` or more old."""
        now = time.monotonic()
        if now - self._last_s < HEARTBEAT_S:
            return
        self._last_s, elapsed = now, now - self._start_s
        of, left = "", ""
        if self.total:
            of = f" of {self.total}"
            if 0 < self.n < self.total:
                left = f", about {elapsed * (self.total - self.n) / self.n:.0f} s left"
        self._write(f"{self.desc}: {self.n}{of} {self.unit} in {elapsed:.0f} s{left}")

    def set_postfix(self, refresh: bool = True, **values) -> None:
        """Values for the end line (``refresh``: accepted as tqdm does, unused)."""
        self.postfix.update(values)

    def close(self) -> None:
        """Write the end line, once: the count, the time taken and the postfix values."""
        if self._closed:
            return
        self._closed = True
        extra = "".join(f", {name} {value}" for name, value in self.postfix.items())
        self._write(f"{self.desc}: {self.n} {self.unit} in "
                    f"{time.monotonic() - self._start_s:.1f} s{extra}")

    def _write(self, line: str) -> None:
        if self.enabled:
            print(line, file=sys.stderr, flush=True)
