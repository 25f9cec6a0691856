"""Gymnasium environments for the Ned2 Grab and Put skills.

``vias/NedGrab-v0`` and ``vias/NedPut-v0`` run a :class:`~vias.runtime.cell.NedCell` on the
MuJoCo twin: the same model, IK, Ruckig, safety layer and action semantics as the runtime. See
:mod:`vias.runtime.tasks.ned` for the observation layout, reward and success.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from ..cell import NedCell
from ..config import Profile, load_profile
from ..controller import ACTION_DIM, policy_spec
from . import ned

PUT_STARTS = ("synthetic", "after_grab", "after_policy_grab")


def grab_policy_path(profile: Profile, grab_policy: str | None = None) -> Path:
    """The Grab ONNX file that ``put_start="after_policy_grab"`` runs: ``grab_policy``, else the profile's."""
    return profile.resolve(grab_policy or profile.policy.grab)


class NedSkillEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(
        self,
        task: str = "grab",
        profile: str | Profile = "ned_sim",
        max_ticks: int | None = None,
        render_mode: str | None = None,
        put_start: str = "synthetic",
        grab_policy: str | None = None,
        reward: str = "dense",
        layout: str = "random",
    ) -> None:
        """``put_start`` (Put only): "synthetic" samples a held block directly (fast); "after_grab" starts
        each episode from the end of a scripted Grab episode; "after_policy_grab" from the end of an
        episode of the Grab ONNX policy ``grab_policy`` (default: the profile's ``policy.grab``), which is
        exactly how the runtime chains Grab and Put. ``reward``: "dense" (the task's shaped reward, as the
        runtime logs it) or "sparse" (success bonus and failure penalty only), see :mod:`.ned`.
        ``layout``: "random" (block and placement point drawn each episode, as the runtime does) or
        "fixed" (both at their regions' centres, the seed paper's set-up; ``ned.LAYOUTS``)."""
        ned.check_layout(layout)  # before the cell is built
        self.layout = layout
        if reward not in ned.REWARD_KINDS:
            raise ValueError(f"reward must be one of {', '.join(map(repr, ned.REWARD_KINDS))}, got {reward!r}")
        self.reward_kind = reward
        if put_start not in PUT_STARTS:
            raise ValueError(f"put_start must be one of {', '.join(map(repr, PUT_STARTS))}, got {put_start!r}")
        self.put_start = put_start
        if task not in ned.TASKS:
            raise ValueError(f"unknown task {task!r} (known: {', '.join(ned.TASKS)})")
        self.task = task
        self.profile = load_profile(profile) if isinstance(profile, str) else profile
        if self.profile.backend.type != "mujoco":
            raise ValueError("training environments run on the MuJoCo twin (backend.type = 'mujoco')")
        if max_ticks is not None and max_ticks < 1:  # 0 became the profile's length, -1 ended every episode at once
            raise ValueError(f"max_ticks must be >= 1 (None: the profile's {self.profile.task.max_ticks}), got {max_ticks}")
        self.max_ticks = self.profile.task.max_ticks if max_ticks is None else int(max_ticks)
        self.render_mode = render_mode
        self.cell = NedCell(self.profile)
        self.cell.open()
        self.grab_policy = None
        if task == "put" and put_start == "after_policy_grab":
            from ..policy import OnnxPolicy  # noqa: PLC0415

            self.grab_policy = OnnxPolicy(grab_policy_path(self.profile, grab_policy), expect=policy_spec("grab", self.profile))
        hi = np.full(ned.OBS_DIM, np.inf, dtype=np.float32)
        self.observation_space = gym.spaces.Box(-hi, hi, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        self._ticks = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._ticks = 0
        self.cell.ctrl.faults.events.clear()
        if self.task == "put" and self.put_start != "synthetic":
            obs = self.cell.reset_put_after_grab(self.np_random, settle_ticks=self.profile.task.settle_ticks,
                                                 grab_policy=self.grab_policy, layout=self.layout)
        else:
            obs = self.cell.reset(self.task, self.np_random, self.layout)
        return obs, {"success": False}

    def step(self, action):
        r = self.cell.step(np.asarray(action, dtype=np.float64))
        self._ticks += 1
        terminated = r.success or r.failed
        truncated = self._ticks >= self.max_ticks and not terminated
        info = {"success": r.success, "failed": r.failed, "faults": len(r.tick.faults)}
        reward = r.reward if self.reward_kind == "dense" else ned.sparse_reward(r.obs, r.success, r.failed)
        return r.obs, reward, terminated, truncated, info

    def render(self):
        if self.render_mode == "rgb_array":
            lg = self.profile.logging
            return self.cell.backend.render("workspace_cam", lg.camera_width, lg.camera_height)
        return None

    def close(self):
        self.cell.close()

    def describe(self, obs: np.ndarray) -> str:
        return ned.describe_observation(obs, self.task)
