"""Safety layer: validate actions and set-points, record faults, never stop the loop.

Any NaN/inf action, IK failure or limit violation turns into a *hold* plus a :class:`FaultEvent`.
After a bad action or an IK failure the trajectory target is set to the current set-point, so the
arm comes to a jerk-limited stop. A set-point that breaks a joint or velocity limit is not sent:
the generator goes back to the state last sent and plans a jerk-limited stop from there, never
from the state that produced the bad set-point; only if that stop fails the checks too is the last
set-point repeated, the generator restarting at rest on it (``ArmController._checked``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class FaultEvent:
    tick: int
    t: float  # [s] loop time
    kind: str  # "nan_action", "bad_action_shape", "ik_failure", "joint_limit", "velocity_limit", "trajectory", "dead_stop"
    detail: str


@dataclass
class FaultLog:
    events: list[FaultEvent] = field(default_factory=list)

    def record(self, tick: int, t: float, kind: str, detail: str) -> FaultEvent:
        ev = FaultEvent(tick, t, kind, detail)
        self.events.append(ev)
        return ev

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for e in self.events:
            out[e.kind] = out.get(e.kind, 0) + 1
        return out


def validate_action(action: np.ndarray, dim: int) -> tuple[np.ndarray | None, str | None, str]:
    """Return (clipped action, None, "") or (None, fault kind, detail). Only real numbers are an
    action: strings ("1"), complex values (whose imaginary part a cast drops) or a ragged list are
    a bad action, held like a wrong shape, not cast or raised."""
    try:
        raw = np.asarray(action)
        if raw.dtype.kind not in "fiub":
            return None, "bad_action_shape", f"expected {dim} real numbers, got dtype {raw.dtype}"
        a = raw.astype(np.float64, copy=False)
    except (TypeError, ValueError) as e:
        return None, "bad_action_shape", f"expected {dim} real numbers, got {type(action).__name__} ({e})"
    if a.shape != (dim,):
        return None, "bad_action_shape", f"expected shape ({dim},), got {a.shape}"
    vals = a.tolist()  # a handful of floats: Python's min/max/isfinite cost less than NumPy's calls
    if not all(map(math.isfinite, vals)):
        return None, "nan_action", f"non-finite action {np.array2string(a, precision=3)}"
    return np.array([min(max(v, -1.0), 1.0) for v in vals]), None, ""


def check_setpoint(
    q: np.ndarray, q_prev: np.ndarray, dt: float, q_min: np.ndarray, q_max: np.ndarray, v_max: np.ndarray
) -> tuple[str | None, str]:
    """Joint and velocity limits on a set-point about to be sent. Tolerances cover float round-off only."""
    if not np.isfinite(q).all():
        return "trajectory", "non-finite set-point"
    tol = 1e-9
    out = (q < q_min - tol) | (q > q_max + tol)
    if out.any():  # the index is looked up only for the message (hot path: any() is the cheap test)
        j = int(np.flatnonzero(out)[0])
        return "joint_limit", f"joint_{j + 1} set-point {q[j]:.4f} outside [{q_min[j]:.4f}, {q_max[j]:.4f}]"
    v = np.abs(q - q_prev) / dt
    fast = v > v_max * (1 + 1e-6) + 1e-9
    if fast.any():
        j = int(np.flatnonzero(fast)[0])
        return "velocity_limit", f"joint_{j + 1} {v[j]:.3f} rad/s above {v_max[j]:.3f}"
    return None, ""


def clamp_workspace(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, bool]:
    c = np.minimum(np.maximum(p, lo), hi)
    return c, bool(np.any(c != p))
