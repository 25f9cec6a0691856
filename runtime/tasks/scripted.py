"""Hand-written reference controllers for Grab and Put, using only the observation.

They prove each task is solvable through the same action pipeline (tests), and generate realistic
Put start states: the pose at the end of a real Grab (``NedCell.reset_put_after_grab``).
"""

from __future__ import annotations

import numpy as np

from . import ned

STEP = 0.015  # [m] ned_sim's ee_step, the default ``step``: a unit action moves the TCP this far


def grab(obs: np.ndarray, step: float = STEP) -> np.ndarray:
    """``step``: the profile's ``limits.ee_step``; the moves are ``distance / step`` (clipped), so a
    profile with another step needs its own, or the TCP overshoots (at twice the step it oscillates)."""
    o = ned.split_observation(obs)
    d = o["block_pos"] - o["tcp_pos"]
    if o["gripper"][0] < 0.0135 and np.linalg.norm(d) < 0.012:
        return np.r_[0.0, 0.0, 1.0, 1.0]  # holding: lift
    if np.linalg.norm(d[:2]) > 0.004:
        return np.r_[np.clip(np.r_[d[:2], d[2] + 0.03] / step, -1, 1), -1.0]  # over the block, 3 cm up
    if d[2] < -0.003:
        return np.r_[np.clip(d / step, -1, 1), -1.0]  # descend with the gripper open
    return np.r_[0.0, 0.0, 0.0, 1.0]  # close


def put(obs: np.ndarray, step: float = STEP) -> np.ndarray:
    o = ned.split_observation(obs)
    goal = o["place_pos"].copy()
    goal[2] = ned.BLOCK_HALF
    d = goal - o["block_pos"]
    if np.linalg.norm(d[:2]) > 0.004:
        return np.r_[np.clip(np.r_[d[:2], 0.0] / step, -1, 1), 1.0]
    if d[2] < -0.001:
        return np.r_[np.clip(d / step, -1, 1), 1.0]
    return np.r_[0.0, 0.0, 0.0, -1.0]


CONTROLLERS = {"grab": grab, "put": put}
