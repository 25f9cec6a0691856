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

    def reset(self, q: np.ndarray) -> None:
        """Start at rest at ``q`` (e.g. the measured configuration)."""
        self.inp.current_position = np.asarray(q, float).tolist()
        self.inp.current_velocity = [0.0] * self.n
        self.inp.current_acceleration = [0.0] * self.n
        self.inp.target_position = np.asarray(q, float).tolist()
        self.q = np.asarray(q, float).copy()
        self.qd = np.zeros(self.n)
        self.qdd = np.zeros(self.n)

    def step(self, q_target: np.ndarray) -> TrajectoryStep:
        self.inp.target_position = np.asarray(q_target, float).tolist()
        res = self.otg.update(self.inp, self.out)
        if res not in (ruckig.Result.Working, ruckig.Result.Finished):
            return TrajectoryStep(self.q.copy(), self.qd.copy(), self.qdd.copy(), 0.0, False, False)
        self.out.pass_to_input(self.inp)
        self.q = np.array(self.out.new_position)
        self.qd = np.array(self.out.new_velocity)
        self.qdd = np.array(self.out.new_acceleration)
        remaining = max(0.0, self.out.trajectory.duration - self.out.time)
        return TrajectoryStep(self.q.copy(), self.qd.copy(), self.qdd.copy(), remaining, True, bool(self.out.new_calculation))

    def sample(self, n_points: int) -> np.ndarray:
        """[n_points, 6] positions along the current trajectory, from now to its end (for logging)."""
        traj = self.out.trajectory
        t0, t1 = self.out.time, max(self.out.time, traj.duration)
        ts = np.linspace(t0, t1, n_points)
        return np.array([traj.at_time(float(t))[0] for t in ts])
