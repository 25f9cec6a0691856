"""Jerk-limited joint trajectories with Ruckig (online mode, one update per control tick).

Each tick the generator receives the latest IK target and returns the next set-point ``ctrl_dt``
ahead on a time-optimal, jerk-limited trajectory from the current commanded state (position,
velocity, acceleration) to the target at rest. No intermediate waypoints: the free Ruckig build
would send those to a cloud API, which fails offline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import ruckig


@dataclass
class TrajectoryStep:
    q: np.ndarray  # [6] set-point at t + ctrl_dt
    qd: np.ndarray
    qdd: np.ndarray
    duration: float  # [s] time remaining to reach the target
    ok: bool  # False: Ruckig rejected the input (the caller holds)
    new_calculation: bool


def _snap(values, eps: float = 1e-12) -> list[float]:
    return [0.0 if abs(v) < eps else v for v in values]


class JointTrajectoryGenerator:
    def __init__(self, ctrl_dt: float, v_max: np.ndarray, a_max: np.ndarray, j_max: np.ndarray) -> None:
        self.ctrl_dt = ctrl_dt
        self.n = len(v_max)
        self.v_max, self.a_max, self.j_max = (np.asarray(x, float) for x in (v_max, a_max, j_max))
        self.otg = ruckig.Ruckig(self.n, ctrl_dt)
        self.inp = ruckig.InputParameter(self.n)
        self.out = ruckig.OutputParameter(self.n)
        self.inp.max_velocity = self.v_max.tolist()
        self.inp.max_acceleration = self.a_max.tolist()
        self.inp.max_jerk = self.j_max.tolist()
        self.inp.target_velocity = [0.0] * self.n
        self.inp.target_acceleration = [0.0] * self.n
        self.reset(np.zeros(self.n))

    def stop_at(self, q: np.ndarray, ok: bool = True) -> TrajectoryStep:
        """Restart at rest at ``q`` and return that as the step: a set-point that repeats ``q``
        exactly, with nothing derived from the generator's state before (which the caller rejects)."""
        self.reset(q)
        return TrajectoryStep(self.q.copy(), np.zeros(self.n), np.zeros(self.n), 0.0, ok, False)

    def reset(self, q: np.ndarray) -> None:
        """Start at rest at ``q`` (e.g. the measured configuration)."""
        self.inp.current_position = np.asarray(q, float).tolist()
        self.inp.current_velocity = [0.0] * self.n
        self.inp.current_acceleration = [0.0] * self.n
        self.inp.target_position = np.asarray(q, float).tolist()
        self.q = np.asarray(q, float).copy()
        self.qd = np.zeros(self.n)
        self.qdd = np.zeros(self.n)
        self.planned = False  # no trajectory since the reset: nothing for sample() to show

    def restore(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> None:
        """Go back to a commanded state (the set-point last sent, with its velocity and
        acceleration), e.g. to plan a stop from it after a set-point planned later was rejected."""
        self.inp.current_position = np.asarray(q, float).tolist()
        self.inp.current_velocity = _snap(np.asarray(qd, float).tolist())  # as step() leaves them
        self.inp.current_acceleration = _snap(np.asarray(qdd, float).tolist())
        self.q, self.qd, self.qdd = q, qd, qdd
        self.planned = False

    def step(self, q_target: np.ndarray) -> TrajectoryStep:
        self.inp.target_position = np.asarray(q_target, float).tolist()
        try:
            res = self.otg.update(self.inp, self.out)
        except ruckig.RuckigError:
            res = ruckig.Result.Error
        if res not in (ruckig.Result.Working, ruckig.Result.Finished):
            # Ruckig refused this input (it raises on some numerically degenerate states). Stay at
            # the current set-point, at rest; the caller records the fault and holds.
            return self.stop_at(self.q, ok=False)
        self.out.pass_to_input(self.inp)
        # round-off leaves velocities/accelerations of ~1e-17 at rest, an input on which Ruckig can
        # fail ("error in step 2"); snap them to exact zero
        self.inp.current_velocity = _snap(self.inp.current_velocity)
        self.inp.current_acceleration = _snap(self.inp.current_acceleration)
        out = self.out
        self.q = np.array(out.new_position)
        self.qd = np.array(out.new_velocity)
        self.qdd = np.array(out.new_acceleration)
        self.planned = True
        remaining = max(0.0, out.trajectory.duration - out.time)
        # the step shares the fresh arrays (they are replaced, never written in place, next tick);
        # the set-point is read-only so that no consumer can alter the generator's state through it
        self.q.flags.writeable = False
        return TrajectoryStep(self.q, self.qd, self.qdd, remaining, True, bool(out.new_calculation))

    def sample(self, n_points: int) -> np.ndarray | None:
        """[n_points, 6] positions along the current trajectory, from now to its end (for logging);
        None after a reset or stop, when Ruckig's last trajectory is no longer the plan."""
        if not self.planned:
            return None
        traj = self.out.trajectory
        t0, t1 = self.out.time, max(self.out.time, traj.duration)
        ts = np.linspace(t0, t1, n_points)
        return np.array([traj.at_time(float(t))[0] for t in ts])
