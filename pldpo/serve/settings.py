"""The ``serve:`` section of the agent config (``pldpo serve --config agent.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ServeSettings"]


@dataclass
class ServeSettings:
    """Micro-batching, sessions and the latency log of ``pldpo serve``."""

    # how long the first query of a batch waits for others [ms] (0: no waiting)
    batch_wait_ms: float = 5.0
    # most prompts in one model call [-]
    max_batch_size: int = 8
    # most vehicles (request "session" ids) with supervisor state; the least recently seen is dropped [-]
    max_sessions: int = 64
    # JSONL file of per-request latency (empty: no file; the summary on shutdown is printed either way)
    latency_log: str = "serve_latency.jsonl"

    def check(self) -> list[str]:
        problems = []
        if not 0 <= self.batch_wait_ms <= 1000:
            problems.append(f"batch_wait_ms must be in [0, 1000], got {self.batch_wait_ms}")
        for name in ("max_batch_size", "max_sessions"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        return problems
