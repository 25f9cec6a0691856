"""Bounded exponential backoff with jitter, the one retry policy for every real backend."""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

from vias.training.critic.backends import TransientError

T = TypeVar("T")


@dataclass(frozen=True)
class RetryPolicy:
    max_retries: int = 4  # re-sends after the first attempt; then the request's items fall back
    backoff_base_s: float = 1.0  # delay before retry k is drawn from [d/2, d], d = base * 2**k
    backoff_max_s: float = 30.0  # cap on any single delay, a server's Retry-After included

    def __post_init__(self) -> None:
        if self.max_retries < 0 or self.backoff_base_s < 0 or self.backoff_max_s < 0:
            raise ValueError(f"retry policy values must be >= 0: {self}")

    def delay_s(self, retry_index: int, retry_after_s: float | None, rng: random.Random) -> float:
        d = min(self.backoff_max_s, self.backoff_base_s * (2.0**retry_index))
        jittered = rng.uniform(d / 2.0, d)  # "equal jitter": spread out, but never a zero wait
        if retry_after_s is not None:
            jittered = max(jittered, retry_after_s)
        return min(self.backoff_max_s, jittered)


class RetriesExhausted(Exception):
    def __init__(self, attempts: int, last: TransientError | None):
        super().__init__(f"gave up after {attempts} attempts: {last}")
        self.attempts = attempts
        self.last = last


class RetriesStopped(RetriesExhausted):
    """The caller stopped (Ctrl-C) while this request waited to be sent or re-sent: it is not sent."""

    def __init__(self, attempts: int, last: TransientError | None):
        Exception.__init__(self, f"stopped after {attempts} attempt(s): the caller was interrupted")
        self.attempts = attempts
        self.last = last


def call_with_retries(
    fn: Callable[[], T],
    policy: RetryPolicy,
    rng: random.Random,
    *,
    on_attempt: Callable[[int], None] = lambda attempt: None,
    sleep: Callable[[float], None] = time.sleep,
    stop: threading.Event | None = None,
) -> T:
    """Call ``fn`` until it succeeds, retrying :class:`TransientError` up to ``policy.max_retries`` times.

    ``on_attempt(k)`` is called before attempt k (0 = the first try), so callers can count
    requests and retries. Other exceptions propagate at once. Once ``stop`` is set (the caller
    was interrupted), no attempt is started and a backoff wait ends at once: :class:`RetriesStopped`.
    A request already sent is not cut off; it ends with its own timeout.
    """
    attempt = 0
    last: TransientError | None = None
    while True:
        if stop is not None and stop.is_set():
            raise RetriesStopped(attempt, last)
        on_attempt(attempt)
        try:
            return fn()
        except TransientError as exc:
            last = exc
            if attempt >= policy.max_retries:
                raise RetriesExhausted(attempt + 1, exc) from exc
            delay = policy.delay_s(attempt, exc.retry_after_s, rng)
            if stop is None:
                sleep(delay)
            elif stop.wait(delay):
                raise RetriesStopped(attempt + 1, exc) from exc
            attempt += 1
