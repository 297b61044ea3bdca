"""Per-request latency: one JSONL line per request, and a summary (p50 / p90 / p99, errors) per endpoint.

The summary keeps a log-spaced histogram per endpoint (1 % wide bins from 0.01 ms), so its
memory stays flat however long the server runs; percentiles are the bins' upper edges (within 1 %).
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from pathlib import Path

__all__ = ["LatencyLog"]

BIN_RATIO = 1.01  # [-] ratio of neighbouring histogram bin edges
BIN_FLOOR_MS = 0.01  # [ms] lower edge of the first bin


class _Histogram:
    def __init__(self):
        self.bins: Counter[int] = Counter()
        self.count = 0
        self.max_ms = 0.0

    def add(self, ms: float) -> None:
        self.bins[max(0, int(math.log(max(ms, BIN_FLOOR_MS) / BIN_FLOOR_MS, BIN_RATIO)))] += 1
        self.count += 1
        self.max_ms = max(self.max_ms, ms)

    def quantile(self, q: float) -> float:
        rank, seen = q * self.count, 0
        for b in sorted(self.bins):
            seen += self.bins[b]
            if seen >= rank:
                return min(self.max_ms, BIN_FLOOR_MS * BIN_RATIO ** (b + 1))
        return self.max_ms


class LatencyLog:
    """Records requests: ``record(endpoint, status, seconds, session)``; ``summary()`` per endpoint."""

    def __init__(self, path: str | Path | None = None):
        self.path = Path(path) if path else None
        self._fh = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "a", encoding="utf-8", buffering=1)  # noqa: SIM115 - closed in close()
        self._hist: dict[str, _Histogram] = {}
        self._errors: Counter[str] = Counter()

    def record(self, endpoint: str, status: int, seconds: float, session: str | None = None) -> None:
        ms = 1000.0 * seconds
        self._hist.setdefault(endpoint, _Histogram()).add(ms)
        if status >= 400:
            self._errors[endpoint] += 1
        if self._fh is not None:
            self._fh.write(json.dumps({"t": round(time.time(), 3), "endpoint": endpoint, "status": status,
                                       "ms": round(ms, 3), "session": session}) + "\n")

    def summary(self) -> dict:
        """``{endpoint: {"requests", "errors", "p50_ms", "p90_ms", "p99_ms", "max_ms"}}``."""
        return {ep: {"requests": h.count, "errors": self._errors[ep], "p50_ms": round(h.quantile(0.5), 2),
                     "p90_ms": round(h.quantile(0.9), 2), "p99_ms": round(h.quantile(0.99), 2),
                     "max_ms": round(h.max_ms, 2)} for ep, h in sorted(self._hist.items())}

    def summary_lines(self) -> list[str]:
        return [f"{ep}: {s['requests']} requests, {s['errors']} errors, p50 {s['p50_ms']} ms, "
                f"p90 {s['p90_ms']} ms, p99 {s['p99_ms']} ms, max {s['max_ms']} ms"
                for ep, s in self.summary().items()]

    def close(self, write_summary: bool = False) -> None:
        """Close the log, after a last ``{"event": "summary", ...}`` line when ``write_summary``."""
        if self._fh is not None:
            if write_summary:
                self._fh.write(json.dumps({"event": "summary", "endpoints": self.summary()}) + "\n")
            self._fh.close()
            self._fh = None
