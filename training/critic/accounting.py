"""Counting what the critic did and estimating what it cost.

PRICES ARE ESTIMATES: list prices in USD per million tokens as published by the vendors around
the time this table was written. They change, differ by region, tier and batch discounts, and do
not cover local servers. Use the figure to compare runs, not to reconcile an invoice.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

# model-name prefix -> (USD per 1M input tokens, USD per 1M output tokens). Longest prefix wins.
PRICE_PER_MTOK_USD: dict[str, tuple[float, float]] = {
    "gpt-4o-mini": (0.15, 0.60),
    "gpt-4o": (2.50, 10.00),
    "gpt-4.1-nano": (0.10, 0.40),
    "gpt-4.1-mini": (0.40, 1.60),
    "gpt-4.1": (2.00, 8.00),
    "gpt-4-turbo": (10.00, 30.00),
    "gpt-3.5-turbo": (0.50, 1.50),
    "o3-mini": (1.10, 4.40),
    "o4-mini": (1.10, 4.40),
    "claude-3-haiku": (0.25, 1.25),
    "claude-3-5-haiku": (0.80, 4.00),
    "claude-haiku-4": (1.00, 5.00),
    "claude-3-5-sonnet": (3.00, 15.00),
    "claude-3-7-sonnet": (3.00, 15.00),
    "claude-sonnet-4": (3.00, 15.00),
    "claude-opus-4": (15.00, 75.00),
    "gemini-1.5-flash": (0.075, 0.30),
    "gemini-1.5-pro": (1.25, 5.00),
    "gemini-2.0-flash": (0.10, 0.40),
    "gemini-2.5-flash": (0.30, 2.50),
    "gemini-2.5-pro": (1.25, 10.00),
}


def price_for(model: str) -> tuple[float, float] | None:
    """(input, output) USD per 1M tokens for a model name, or None if the table does not know it."""
    best = None
    for prefix, price in PRICE_PER_MTOK_USD.items():
        if model.startswith(prefix) and (best is None or len(prefix) > len(best[0])):
            best = (prefix, price)
    return None if best is None else best[1]


def estimate_cost_usd(price: tuple[float, float] | None, tokens_in: int, tokens_out: int) -> float:
    if price is None:
        return 0.0
    return (tokens_in * price[0] + tokens_out * price[1]) / 1e6


@dataclass
class CriticStats:
    """Running totals for one critic or action chooser. Thread-safe increments via :meth:`add`."""

    backend: str = ""
    price_per_mtok_usd: tuple[float, float] | None = None  # None: unknown price, cost reads 0
    queries: int = 0  # items asked about (V/Q values, or choices)
    cache_hits: int = 0  # items answered from the cache
    backend_calls: int = 0  # requests sent to the backend, retries included
    invalid: int = 0  # items that got the fallback (bad answer, wrong count, or request failure)
    retries: int = 0  # requests re-sent after a transient failure
    failed_requests: int = 0  # requests abandoned after the retry bound (their items fell back)
    tokens_in: int = 0
    tokens_out: int = 0
    latency_s: float = 0.0  # wall time spent waiting for the backend, summed over requests
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    COUNTERS = ("queries", "cache_hits", "backend_calls", "invalid", "retries", "failed_requests",
                "tokens_in", "tokens_out", "latency_s")

    def add(self, **deltas: float) -> None:
        with self._lock:
            for name, delta in deltas.items():
                if name not in self.COUNTERS:
                    raise KeyError(f"unknown critic counter {name!r}")
                setattr(self, name, getattr(self, name) + delta)

    @property
    def simulated(self) -> bool:
        return self.backend.startswith("simulated")

    @property
    def cost_usd(self) -> float:
        return estimate_cost_usd(self.price_per_mtok_usd, self.tokens_in, self.tokens_out)

    def as_dict(self) -> dict[str, float]:
        """Flat numeric dict (the Critic.stats() contract); also usable directly as Rerun scalars."""
        with self._lock:
            d = {name: float(getattr(self, name)) for name in self.COUNTERS}
        d["cost_usd"] = self.cost_usd
        d["cost_known"] = float(self.price_per_mtok_usd is not None)
        d["simulated"] = float(self.simulated)  # 1: not an LLM (so a Rerun log says so too)
        d["cache_hit_rate"] = d["cache_hits"] / d["queries"] if d["queries"] else 0.0
        d["invalid_rate"] = d["invalid"] / d["queries"] if d["queries"] else 0.0
        return d

    def rerun_scalars(self, prefix: str = "critic/") -> dict[str, float]:
        """``{"critic/queries": ..., ...}``: log each with ``rr.log(k, rr.Scalars(v))``."""
        return {f"{prefix}{k}": v for k, v in self.as_dict().items()}

    def summary_table(self) -> str:
        """A plain-text table for the end of a training run."""
        d = self.as_dict()
        price = "unknown (cost shown as 0)" if self.price_per_mtok_usd is None else (
            f"${self.price_per_mtok_usd[0]:g} in / ${self.price_per_mtok_usd[1]:g} out per 1M tokens (estimate)")
        rows = [
            ("backend", self.backend),
            ("queries", f"{int(d['queries'])}"),
            ("cache hits", f"{int(d['cache_hits'])} ({100 * d['cache_hit_rate']:.1f} %)"),
            ("backend calls", f"{int(d['backend_calls'])}"),
            ("retries", f"{int(d['retries'])}"),
            ("failed requests", f"{int(d['failed_requests'])}"),
            ("invalid -> fallback", f"{int(d['invalid'])} ({100 * d['invalid_rate']:.1f} %)"),
            ("tokens in / out", f"{int(d['tokens_in'])} / {int(d['tokens_out'])}"),
            ("backend wait", f"{d['latency_s']:.2f} s"),
            ("price", price),
            ("estimated cost", f"${d['cost_usd']:.4f}"),
        ]
        width = max(len(k) for k, _ in rows)
        lines = [f"critic summary ({self.backend})"]
        if self.simulated:
            lines.append("SIMULATED critic: privileged simulator state through a noise model, not an LLM")
        lines.append("-" * (width + 30))
        lines += [f"{k.ljust(width)}  {v}" for k, v in rows]
        return "\n".join(lines)

