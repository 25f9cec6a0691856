"""Schedules as plain functions of the environment step (SB3 style: ``Schedule = Callable[[int], float]``)."""

from __future__ import annotations

import math


def linear_schedule(start: float, end: float, duration: int, t: int) -> float:
    """``start`` at t=0, ``end`` from t=duration on, linear between."""
    if duration <= 0 or t >= duration:
        return end
    return start + (end - start) * min(1.0, t / duration)


def beta_schedule(kind: str, beta0: float, t: int, *, half_life: int = 5000, duration: int = 10000) -> float:
    """Weight of the adaptive-shaping term at environment step ``t``.

    exp:    beta0 * 0.5 ** (t / half_life)
    linear: beta0 * max(0, 1 - t / duration)
    const:  beta0
    """
    if kind == "exp":
        if half_life <= 0:
            raise ValueError(f"beta half-life must be > 0 environment steps, got {half_life}")
        return beta0 * math.pow(0.5, t / half_life)
    if kind == "linear":
        if duration <= 0:
            raise ValueError(f"beta duration must be > 0 environment steps, got {duration}")
        return beta0 * max(0.0, 1.0 - t / duration)
    if kind == "const":
        return beta0
    raise ValueError(f"unknown beta schedule {kind!r}: exp | linear | const")
