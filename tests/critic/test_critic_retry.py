"""The retry policy on its own: bounded, exponential, jittered, Retry-After aware."""

from __future__ import annotations

import random

import pytest

from vias.training.critic.backends import (
    BackendConfigError,
    RequestFailed,
    TransientError,
    classify_status,
    parse_retry_after,
)
from vias.training.critic.retry import RetriesExhausted, RetriesStopped, RetryPolicy, call_with_retries


def test_delays_grow_exponentially_with_jitter_and_a_cap():
    policy = RetryPolicy(max_retries=10, backoff_base_s=0.5, backoff_max_s=4.0)
    rng = random.Random(0)
    for k in range(8):
        d = min(4.0, 0.5 * 2**k)
        samples = [policy.delay_s(k, None, rng) for _ in range(200)]
        assert min(samples) >= d / 2 and max(samples) <= d
        assert max(samples) - min(samples) > d / 4  # it is actually jittered
    assert policy.delay_s(0, 2.0, rng) == 2.0  # Retry-After beats a shorter backoff
    assert policy.delay_s(0, 100.0, rng) == 4.0  # ...but not the cap


def test_call_with_retries_counts_and_bounds():
    attempts, sleeps = [], []

    def always_busy():
        raise TransientError("busy", retry_after_s=0.25)

    with pytest.raises(RetriesExhausted) as err:
        call_with_retries(always_busy, RetryPolicy(max_retries=3, backoff_base_s=0.01), random.Random(0),
                          on_attempt=attempts.append, sleep=sleeps.append)
    assert attempts == [0, 1, 2, 3] and err.value.attempts == 4
    assert sleeps == [0.25, 0.25, 0.25]

    results = iter([TransientError("x"), "ok"])

    def flaky():
        r = next(results)
        if isinstance(r, Exception):
            raise r
        return r

    assert call_with_retries(flaky, RetryPolicy(backoff_base_s=0.0), random.Random(0), sleep=lambda s: None) == "ok"


def test_non_transient_errors_are_not_retried():
    calls = []

    def bad_request():
        calls.append(1)
        raise RequestFailed("400")

    with pytest.raises(RequestFailed):
        call_with_retries(bad_request, RetryPolicy(), random.Random(0), sleep=lambda s: None)
    assert calls == [1]


@pytest.mark.parametrize("status, kind", [(429, TransientError), (500, TransientError), (503, TransientError),
                                          (529, TransientError), (408, TransientError), (400, RequestFailed),
                                          (422, RequestFailed), (401, BackendConfigError),
                                          (403, BackendConfigError), (404, BackendConfigError)])
def test_status_classification(status, kind):
    assert isinstance(classify_status(status, "m"), kind)


def test_retry_after_header_forms():
    assert parse_retry_after({"retry-after": "2"}) == 2.0
    assert parse_retry_after({"retry-after-ms": "250"}) == 0.25
    assert parse_retry_after({"retry-after": "Wed, 21 Oct 2015 07:28:00 GMT"}) == 0.0  # in the past
    assert parse_retry_after({"retry-after": "soon"}) is None
    assert parse_retry_after({}) is None and parse_retry_after(None) is None


def test_a_stop_sends_nothing_more_and_ends_the_backoff_wait():
    import threading
    import time

    stop, calls = threading.Event(), []
    stop.set()
    with pytest.raises(RetriesStopped) as err:
        call_with_retries(lambda: calls.append(1), RetryPolicy(), random.Random(0), stop=stop)
    assert calls == [] and err.value.attempts == 0  # set before the first attempt: nothing is sent

    stop = threading.Event()

    def busy():
        calls.append(1)
        threading.Timer(0.2, stop.set).start()  # the interrupt comes during the backoff
        raise TransientError("busy")

    t0 = time.monotonic()
    with pytest.raises(RetriesStopped) as err:
        call_with_retries(busy, RetryPolicy(max_retries=3, backoff_base_s=60.0, backoff_max_s=60.0), random.Random(0), stop=stop)
    assert calls == [1] and err.value.attempts == 1
    assert time.monotonic() - t0 < 20.0  # the 30-60 s backoff was cut short, and no retry was sent
    assert isinstance(err.value, RetriesExhausted)  # callers that handle a spent request handle this too
