"""Rate-limited logging and counters: what the network sends must not decide how much a process writes.

A node refuses what it cannot use (a sample on a key that is not one of ours, a payload that does not
validate, a pump command the gate refuses). Each refusal is counted; a log line is written for the first
of a reason and then at most once per `interval_s` per reason, naming how many were suppressed since the
last line. A flood of any size thus costs a bounded number of lines (one per reason per interval) and
a fixed amount of memory (at most `max_reasons` reasons are tracked; beyond that they share one).
"""
from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from mcps.core.errors import McpsError

DEFAULT_INTERVAL_S = 10.0
DEFAULT_MAX_REASONS = 256
OTHER_REASONS = "(other reasons)"  # the reason every reason beyond max_reasons is counted under


class RateLimitError(McpsError, ValueError):
    """A rate-limited log that cannot work as configured."""

    def __init__(self, interval_s: float, max_reasons: int) -> None:
        super().__init__(f"a rate-limited log needs interval_s >= 0 and max_reasons >= 1, got {interval_s} s and "
                         f"{max_reasons}")


@dataclass
class _Reason:
    total: int = 0
    suppressed: int = 0  # since the last line written
    last_line_s: float = float("-inf")


class RateLimitedLog:
    """Counts refusals per reason and writes at most one log line per reason per `interval_s`.

    `clock` (seconds, monotonic) is injectable for tests. Thread-safe: zenoh calls back from several
    threads."""

    def __init__(self, logger: logging.Logger, interval_s: float = DEFAULT_INTERVAL_S,
                 max_reasons: int = DEFAULT_MAX_REASONS, clock: Callable[[], float] = time.monotonic) -> None:
        if interval_s < 0 or max_reasons < 1:
            raise RateLimitError(interval_s, max_reasons)
        self.logger, self.interval_s, self.max_reasons, self.clock = logger, interval_s, max_reasons, clock
        self._reasons: dict[str, _Reason] = {}
        self._lock = threading.Lock()
        self.lines = 0  # log lines written

    def __call__(self, reason: str, level: int, msg: str, *args: object) -> bool:
        """Count one occurrence of `reason`; log `msg % args` at `level` if this reason's interval has
        passed (with the count suppressed since its last line). True if a line was written."""
        now = self.clock()
        with self._lock:
            r = self._reasons.get(reason)
            if r is None:
                if len(self._reasons) >= self.max_reasons:
                    reason = OTHER_REASONS
                    r = self._reasons.setdefault(reason, _Reason())
                else:
                    r = self._reasons[reason] = _Reason()
            r.total += 1
            if now - r.last_line_s < self.interval_s:
                r.suppressed += 1
                return False
            suppressed, r.suppressed, r.last_line_s = r.suppressed, 0, now
            self.lines += 1
        if suppressed:
            self.logger.log(level, msg + " (%d more like it suppressed in the last %.0f s)", *args, suppressed,
                            self.interval_s)
        else:
            self.logger.log(level, msg, *args)
        return True

    def count(self, reason: str) -> int:
        """How many times `reason` occurred (0 if never, or if it was counted under OTHER_REASONS)."""
        with self._lock:
            r = self._reasons.get(reason)
            return 0 if r is None else r.total

    @property
    def totals(self) -> collections.Counter[str]:
        """Occurrences per reason so far."""
        with self._lock:
            return collections.Counter({k: r.total for k, r in self._reasons.items()})

    @property
    def total(self) -> int:
        """Occurrences of every reason so far."""
        with self._lock:
            return sum(r.total for r in self._reasons.values())
