"""Grab and Put on the Ned2: observation layout, initial states, reward and success.

Used by both the Gymnasium environments (training) and the runtime loop (execution), so the
observation a policy sees in training is built by the same function as on the robot.

Observation, 23 floats (``OBS_LAYOUT``), base frame, SI units, after the seed paper::

    obs[0:3]    block position                      # 3  [m]
    obs[3:6]    TCP (end-effector) position         # 3  [m]
    obs[6:9]    placement point position            # 3  [m]
    obs[9]      TCP gravity-aligned angle           # 1  [rad] approach axis vs gravity, 0 = pointing down
    obs[10:16]  arm joint positions                 # 6  [rad]
    obs[16:22]  arm joint velocities                # 6  [rad/s]
    obs[22]     gripper opening (per finger)        # 1  [m] 0 = closed, 0.02 = open

Grab: start from a fixed home pose (small joint noise), gripper open, block at a randomized spot
on the table. Success: the block is lifted ``LIFT_HEIGHT`` above its rest height, held between
the fingers (opening between ``GRIP_MIN`` and ``GRIP_MAX``) and within ``HOLD_RADIUS`` of the TCP.

Put: start holding the block off the table (the state Grab ends in), placement point randomized.
Success: the block rests on the table within ``PLACE_RADIUS`` (horizontal) of the placement point
and the gripper is open.

Put fails (episode ends, ``FAIL_PENALTY``) when the block rests on the table, not held, more than
``2 * PLACE_RADIUS`` (horizontal) from the placement point. A block let go between ``PLACE_RADIUS``
and ``2 * PLACE_RADIUS`` from it, or resting on an edge, is neither: the episode goes on (it can be
grasped again) until it succeeds or runs out of ticks, without the penalty.

Reward (dense, per tick): ``-distance`` between the quantity being driven and its goal (TCP to
block for Grab; block to its resting pose on the placement point for Put). Grab adds a small bonus
while the block is held that grows with the lift, bounded so that holding forever is worth less
than succeeding. ``SUCCESS_BONUS`` comes on the success tick, which ends the episode.

``reward="sparse"`` (a training option, :func:`sparse_reward`) keeps only the success bonus and the
failure penalty: the setting in which critic feedback has the most to add (paper section III.B).

Success predicates use only what ``RobotState`` carries (joint state, gripper, perceived object
positions), so they are computed identically in sim and on hardware.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..backends.base import RobotState

OBS_LAYOUT: tuple[tuple[str, int], ...] = (
    ("block_pos", 3),
    ("tcp_pos", 3),
    ("place_pos", 3),
    ("tcp_gravity_angle", 1),
    ("joint_pos", 6),
    ("joint_vel", 6),
    ("gripper", 1),
)
OBS_DIM = sum(n for _, n in OBS_LAYOUT)
assert OBS_DIM == 23

BLOCK_HALF = 0.0125  # [m] half side of the cube
LIFT_HEIGHT = 0.03  # [m]
GRIP_MIN, GRIP_MAX = 0.004, 0.0135  # [m] per-finger opening when closed on the 25 mm cube
HOLD_RADIUS = 0.02  # [m]
PLACE_RADIUS = 0.02  # [m]
SUCCESS_BONUS = 10.0
FAIL_PENALTY = -10.0
# Grab's holding shaping is kept small enough that holding forever never beats succeeding:
# (GRAB_HOLD_BONUS + GRAB_LIFT_GAIN * LIFT_CAP) / (1 - gamma=0.98) = 7.5 < SUCCESS_BONUS.
# The lift term saturates above the success height, so its gradient leads across the threshold.
GRAB_HOLD_BONUS = 0.05
GRAB_LIFT_GAIN = 2.0
LIFT_CAP = 0.05
GRIPPER_OPEN = 0.02

# workspace regions (base frame, metres)
BLOCK_REGION = ((0.22, 0.28), (-0.04, 0.04))
PLACE_REGION = ((0.20, 0.25), (0.10, 0.14))
PUT_START_HEIGHT = (0.045, 0.08)  # TCP height range for Put's initial held pose (Grab's end state)
# Put's initial TCP area: the block area widened by where the trained Grab policy ends (it drifts
# up to ~2 cm outward while lifting; measured through vias-runtime)
PUT_START_REGION = ((0.20, 0.31), (-0.06, 0.06))
# Where episodes put the block and the placement point (and Put's synthetic start): "random" draws
# them from the regions above (every committed policy and run); "fixed" puts each at its region's
# centre every episode, the seed paper's arm set-up ("the position of the target and Placement
# point are fixed throughout the task"). Grab's start-pose jitter is drawn in both; Put's synthetic
# start (held TCP position and grasp offset) is fixed too, so those episodes all start alike.
LAYOUTS = ("random", "fixed")


def region_centre(region) -> tuple[float, ...]:
    return tuple(0.5 * (lo + hi) for lo, hi in region)


def check_layout(layout: str) -> None:
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(map(repr, LAYOUTS))}, got {layout!r}")


def _norm(x: np.ndarray) -> float:
    """np.linalg.norm of a 1-D vector, computed as it does (sqrt of x . x, in x's dtype), without its overhead."""
    return float(np.sqrt(x.dot(x)))


def build_observation(state: RobotState, tcp_pos: np.ndarray, tcp_gravity_angle: float) -> np.ndarray:
    obs = np.empty(OBS_DIM, dtype=np.float32)
    obs[0:3] = state.objects["block"]  # 3
    obs[3:6] = tcp_pos  # 3
    obs[6:9] = state.objects["place_point"]  # 3
    obs[9] = tcp_gravity_angle  # 1
    obs[10:16] = state.joint_pos  # 6
    obs[16:22] = state.joint_vel  # 6
    obs[22] = state.gripper  # 1
    return obs


def _layout_slices() -> tuple[tuple[str, slice], ...]:
    out, i = [], 0
    for name, n in OBS_LAYOUT:
        out.append((name, slice(i, i + n)))
        i += n
    return tuple(out)


_SLICES = _layout_slices()


def split_observation(obs: np.ndarray) -> dict[str, np.ndarray]:
    """{slice name: view of ``obs``} after ``OBS_LAYOUT``."""
    obs = np.asarray(obs)
    return {name: obs[sl] for name, sl in _SLICES}


# The predicates and rewards below come in two forms: on an observation (the public functions) and
# on its split (``_..._o``), so one tick's success, failure and reward share one split
# (:meth:`TaskDef.evaluate`, the control loop's hot path).
Split = dict[str, np.ndarray]


def _held_o(o: Split) -> bool:
    g = float(o["gripper"][0])
    return GRIP_MIN <= g <= GRIP_MAX and _norm(o["block_pos"] - o["tcp_pos"]) < HOLD_RADIUS


def _grab_success_o(o: Split) -> bool:
    return _held_o(o) and float(o["block_pos"][2]) > BLOCK_HALF + LIFT_HEIGHT


def _put_success_o(o: Split) -> bool:
    d_xy = _norm(o["block_pos"][:2] - o["place_pos"][:2])
    on_table = float(o["block_pos"][2]) < BLOCK_HALF + 0.004
    return d_xy < PLACE_RADIUS and on_table and float(o["gripper"][0]) > 0.015


def _grab_reward_o(o: Split, success: bool, failed: bool = False) -> float:
    d = _norm(o["tcp_pos"] - o["block_pos"])
    lift = max(0.0, float(o["block_pos"][2]) - BLOCK_HALF)
    r = -d + (GRAB_HOLD_BONUS + GRAB_LIFT_GAIN * min(lift, LIFT_CAP) if _held_o(o) else 0.0)
    return r + (SUCCESS_BONUS if success else 0.0)


def _put_dropped_o(o: Split) -> bool:
    d_xy = _norm(o["block_pos"][:2] - o["place_pos"][:2])
    on_table = float(o["block_pos"][2]) < BLOCK_HALF + 0.004
    return on_table and not _held_o(o) and d_xy > 2 * PLACE_RADIUS


def _put_reward_o(o: Split, success: bool, failed: bool = False) -> float:
    goal = o["place_pos"].copy()
    goal[2] = BLOCK_HALF
    d = _norm(o["block_pos"] - goal)
    return -d + (SUCCESS_BONUS if success else 0.0) + (FAIL_PENALTY if failed else 0.0)


def _never_o(o: Split) -> bool:
    return False


def is_held(obs: np.ndarray) -> bool:
    """The block is between the closed fingers, at the TCP."""
    return _held_o(split_observation(obs))


def grab_success(obs: np.ndarray) -> bool:
    return _grab_success_o(split_observation(obs))


def put_success(obs: np.ndarray) -> bool:
    return _put_success_o(split_observation(obs))


def grab_reward(obs: np.ndarray, success: bool, failed: bool = False) -> float:
    return _grab_reward_o(split_observation(obs), success, failed)


def put_dropped(obs: np.ndarray) -> bool:
    """The block was let go (or fell) away from the placement point: Put has failed."""
    return _put_dropped_o(split_observation(obs))


def put_reward(obs: np.ndarray, success: bool, failed: bool = False) -> float:
    return _put_reward_o(split_observation(obs), success, failed)


def sparse_reward(obs: np.ndarray, success: bool, failed: bool = False) -> float:
    """The sparse alternative (training option ``reward="sparse"``): ``SUCCESS_BONUS`` on the success
    tick, ``FAIL_PENALTY`` when Put fails, 0 on every other tick. The runtime logs the dense reward."""
    return (SUCCESS_BONUS if success else 0.0) + (FAIL_PENALTY if failed else 0.0)


REWARD_KINDS = ("dense", "sparse")


@dataclass(frozen=True)
class TaskDef:
    """A task's success and failure predicates and its dense reward, each on a split observation."""

    name: str
    success_o: Callable[[Split], bool]
    failure_o: Callable[[Split], bool]
    reward_o: Callable[[Split, bool, bool], float]

    def evaluate(self, obs: np.ndarray) -> tuple[bool, bool, float]:
        """(success, failed, dense reward) of one observation; failure only counts without success."""
        o = split_observation(obs)
        success = bool(self.success_o(o))
        failed = not success and bool(self.failure_o(o))
        return success, failed, float(self.reward_o(o, success, failed))


TASKS = {
    "grab": TaskDef("grab", _grab_success_o, _never_o, _grab_reward_o),
    "put": TaskDef("put", _put_success_o, _put_dropped_o, _put_reward_o),
}


def describe_observation(obs: np.ndarray, task: str | None = None) -> str:
    """A short natural-language description of a Ned observation (used in critic prompts)."""
    o = split_observation(obs)
    b, p, t = o["block_pos"], o["place_pos"], o["tcp_pos"]
    cm = lambda v: f"({v[0] * 100:.1f}, {v[1] * 100:.1f}, {v[2] * 100:.1f}) cm"  # noqa: E731
    d_block = _norm(t - b) * 100
    d_place = _norm(b[:2] - p[:2]) * 100
    g = float(o["gripper"][0])
    grip = "open" if g > 0.015 else ("closed on the block" if is_held(obs) else "closed")
    tilt = np.degrees(float(o["tcp_gravity_angle"][0]))
    lines = []
    if task:
        lines.append(f"Task: {task}.")
    lines += [
        f"The block is at {cm(b)}, {max(0.0, (b[2] - BLOCK_HALF) * 100):.1f} cm above the table.",
        f"The gripper centre is at {cm(t)}, {d_block:.1f} cm from the block, tilted {tilt:.0f} degrees from vertical.",
        f"The gripper is {grip}.",
        f"The placement point is at {cm(p)}, {d_place:.1f} cm (horizontally) from the block.",
    ]
    return " ".join(lines)
