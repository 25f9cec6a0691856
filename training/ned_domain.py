"""The Ned arm as a critic domain: state-to-text templates, few-shot examples, privileged V.

The critic is asked for V-values (PPO with GAE needs V, not Q; paper section IV.A). Descriptions
come from :func:`vias.runtime.tasks.ned.describe_observation`, the same text the runtime can log.

The simulated critic's privileged value is ``GAMMA_C ** remaining`` where ``remaining`` is the
number of control ticks a scripted controller would still need from this state (move over the
block, descend, close, lift for Grab; carry over the point, lower, open for Put), computed from
the simulator state: block, TCP and placement positions and the grasp. Moves count at the
training profile's ``limits.ee_step`` per tick and the gripper at its ``gripper_speed`` x
``ctrl_dt``. In this domain the observation carries that state, so the value is a function of
the observation. A dropped block (Put failed) is worth 0, a finished task 1.

A known simplification (found by a review on 17 Dec, left as is so that the committed VIAS runs and
the shipped Put policy stay reproducible): a Put state whose block was let go close to the point,
inside the drop radius but outside the success radius, is valued as if the block were still held
there. The re-grasp a scripted controller would need first is not counted, so the simulated
critic overvalues letting go near the point (e.g. 3 cm off: 0.9^4 = 0.66, the value of holding
the block right above the point).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from vias.runtime.controller import GRIPPER_CLOSED, GRIPPER_OPEN
from vias.runtime.tasks import ned
from vias.training.critic import CriticItem, CriticMode, FewShotExample

GAMMA_C = 0.9  # per-tick discount of the privileged value
EE_STEP = 0.015  # [m] per tick at full action: ned_sim's limits.ee_step, the default of NedDomain's ee_step
GRIP_STEP = 0.008  # [m] gripper set-point travel per tick: ned_sim's limits.gripper_speed 0.2 m/s x ctrl_dt 0.04 s
GRIP_HOLD_SETPOINT = 0.011  # [m] a closing set-point at which the twin's fingers hold the 25 mm cube (see close_ticks)


def close_ticks(grip_step: float = GRIP_STEP) -> int:
    """Ticks counted for closing the gripper on the block: the closing set-point's ticks to
    ``GRIP_HOLD_SETPOINT``, plus 1.

    Measured on the twin (the scripted Grab, 4 seeds, 25 Dec): from the close command to ``is_held``
    takes 2, 3, 2 and 5 ticks at gripper speeds 0.2, 0.1, 0.125 and 0.05 m/s (ctrl_dt 0.04 s);
    ``ceil((0.02 - s) / step)`` gives exactly these for s in [0.010, 0.012), hence 0.011. The + 1
    is the tick the constant used before this was derived (3 at ned_sim, one more than measured)
    counted; it is kept so that ned_sim's values, and every committed run, stay as they were."""
    return math.ceil((GRIPPER_OPEN - GRIP_HOLD_SETPOINT) / grip_step - 1e-9) + 1


def open_ticks(grip_step: float = GRIP_STEP) -> int:
    """Ticks counted for letting go of the block: a closed set-point's ticks to the block's half
    width.

    Measured on the twin (the scripted Put, same runs): from the open command to ``put_success``
    takes 3, 5, 4 and 8 ticks at the speeds above, this count + 1 at each (the fingers lag the
    set-point by a tick, and success needs the observed opening past 0.015 m). The constant used
    before (2 at ned_sim) was one under in the same way; kept, as above."""
    return math.ceil((ned.BLOCK_HALF - GRIPPER_CLOSED) / grip_step - 1e-9)


CLOSE_TICKS = close_ticks()
OPEN_TICKS = open_ticks()

TASK_TEXT = {
    "grab": "Grab: move the gripper to the red block, close the gripper around it and lift it at least 3 cm off the table.",
    "put": "Put: carry the held red block to the green placement point, lower it onto the table there and open the gripper.",
}


def remaining_ticks(obs: np.ndarray, task: str, ee_step: float = EE_STEP, grip_step: float = GRIP_STEP) -> float:
    """Ticks a scripted controller still needs, moving at most ``ee_step`` metres per tick (the
    profile's ``limits.ee_step``) and the gripper set-point ``grip_step`` metres per tick (its
    ``limits.gripper_speed`` x ``rates.ctrl_dt``); ``inf`` when the task can no longer succeed."""
    o = ned.split_observation(obs)
    block, tcp, place = o["block_pos"], o["tcp_pos"], o["place_pos"]
    steps = lambda dist: math.ceil(max(0.0, dist) / ee_step - 1e-9)  # noqa: E731
    if task == "grab":
        if ned.grab_success(obs):
            return 0
        lift = float(block[2]) - ned.BLOCK_HALF
        lift_ticks = steps(ned.LIFT_HEIGHT - lift) + 1
        if ned.is_held(obs):
            return lift_ticks
        d_xy = float(np.linalg.norm(tcp[:2] - block[:2]))
        dz = abs(float(tcp[2] - block[2]))
        return steps(d_xy) + steps(dz) + close_ticks(grip_step) + lift_ticks
    if task == "put":
        if ned.put_success(obs):
            return 0
        if ned.put_dropped(obs):
            return math.inf
        d_xy = float(np.linalg.norm(block[:2] - place[:2]))
        dz = max(0.0, float(block[2]) - ned.BLOCK_HALF)
        return steps(d_xy) + steps(dz) + open_ticks(grip_step)
    raise ValueError(f"unknown task {task!r}")


def gamma_c_problem(gamma_c: float, name: str = "gamma_c") -> str | None:
    """Why ``gamma_c`` cannot be the simulated value's discount, or None if it can."""
    return None if 0.0 < gamma_c <= 1.0 else f"{name} must be in (0, 1], got {gamma_c!r}"


def step_problem(name: str, step: float) -> str | None:
    """Why ``step`` (``ee_step``: the TCP's, ``grip_step``: the gripper set-point's travel per tick)
    cannot be a per-tick step of the simulated value, or None if it can."""
    return None if math.isfinite(step) and step > 0 else f"{name} must be a positive length [m], got {step!r}"


def privileged_v(obs: np.ndarray, task: str, gamma_c: float = GAMMA_C, ee_step: float = EE_STEP,
                 grip_step: float = GRIP_STEP) -> float:
    r = remaining_ticks(obs, task, ee_step, grip_step)
    return 0.0 if math.isinf(r) else float(gamma_c**r)


class NedDomain:
    """CriticDomain for one Ned skill (V mode). It has no ``confusable_variants`` (there is no
    look-alike object on the arm's table), so a simulated critic's ``confusion_rate`` never changes
    an answer here: on the arm the presets differ in noise, bias, rounding and unparseable answers."""

    def __init__(self, task: str, gamma_c: float = GAMMA_C, ee_step: float = EE_STEP, grip_step: float = GRIP_STEP) -> None:
        """``gamma_c``: the per-tick discount of the simulated value (and of the few-shot examples'
        values, which the prompt shows); 0.9 by default, every committed run's value.
        ``ee_step``: the TCP step of a unit action [m], the training profile's ``limits.ee_step``, by
        which the value counts the ticks still needed and the action text gives centimetres; 0.015
        by default, ned_sim's and every shipped profile's.
        ``grip_step``: the gripper set-point's travel per tick [m], the profile's
        ``limits.gripper_speed`` x ``rates.ctrl_dt``, by which the value counts the ticks to close
        or open the gripper; 0.008 by default, ned_sim's."""
        if task not in TASK_TEXT:
            raise ValueError(f"unknown task {task!r}")
        if problem := gamma_c_problem(gamma_c) or step_problem("ee_step", ee_step) or step_problem("grip_step", grip_step):
            raise ValueError(problem)
        self.task = task
        self.gamma_c = float(gamma_c)
        self.ee_step = float(ee_step)
        self.grip_step = float(grip_step)
        self.name = (f"ned-{task}" + ("" if gamma_c == GAMMA_C else f"-g{gamma_c:g}")
                     + ("" if ee_step == EE_STEP else f"-step{ee_step:g}")
                     + ("" if math.isclose(grip_step, GRIP_STEP, rel_tol=1e-9) else f"-grip{grip_step:g}"))
        self._examples = self._make_examples()

    def task_text(self) -> str:
        return TASK_TEXT[self.task]

    def describe_observation(self, observation) -> str:
        return ned.describe_observation(np.asarray(observation, dtype=np.float64))

    def describe_action(self, action) -> str:
        a = np.clip(np.asarray(action, dtype=np.float64), -1, 1)
        d = a[:3] * self.ee_step * 100
        return f"move the gripper by ({d[0]:.1f}, {d[1]:.1f}, {d[2]:.1f}) cm and {'close' if a[3] > 0 else 'open'} it"

    def few_shot_examples(self, mode: CriticMode) -> Sequence[FewShotExample]:
        if mode != CriticMode.V:
            raise ValueError("the Ned domain provides V-value feedback only (PPO with GAE)")
        return self._examples

    def privileged_value(self, item: CriticItem, mode: CriticMode) -> float:
        return privileged_v(np.asarray(item.observation, dtype=np.float64), self.task, self.gamma_c, self.ee_step, self.grip_step)

    # three annotated examples, built from synthetic states so their values are exact
    def _make_examples(self) -> list[FewShotExample]:
        def obs(block, tcp, gripper, place=(0.22, 0.12, 0.0005)):
            o = np.zeros(ned.OBS_DIM)
            o[0:3], o[3:6], o[6:9], o[22] = block, tcp, place, gripper
            return o

        h = ned.BLOCK_HALF
        if self.task == "grab":
            cases = [
                (obs((0.25, 0.0, h), (0.25, 0.0, 0.08), 0.02), "far above the block with the gripper open: several moves remain"),
                (obs((0.25, 0.0, h), (0.25, 0.0, h + 0.002), 0.02), "the open gripper surrounds the block: close and lift remain"),
                (obs((0.25, 0.0, h + 0.02), (0.25, 0.0, h + 0.02), 0.0118), "the block is held 2 cm up: one more short lift"),
            ]
        else:
            cases = [
                (obs((0.25, -0.02, 0.06), (0.25, -0.02, 0.06), 0.0118), "holding the block far from the point: carry, lower, open remain"),
                (obs((0.22, 0.12, h + 0.03), (0.22, 0.12, h + 0.03), 0.0118), "holding the block right above the point: lower and open remain"),
                (obs((0.30, -0.05, h), (0.30, -0.05, 0.05), 0.02), "the block was dropped away from the point: the task has failed"),
            ]
        return [FewShotExample(self.describe_observation(o), round(privileged_v(o, self.task, self.gamma_c, self.ee_step, self.grip_step), 2), None, why)
                for o, why in cases]
