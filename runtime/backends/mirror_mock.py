"""Mirror mock: commands are mirrored to states, after ros2_control's mock_components.

Registered like a real backend, so the whole loop (policy, IK, trajectories, safety, logging) runs
without physics or hardware. Objects stay where the profile's task put them; nothing is grasped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config import blamed, parse_table
from .base import Backend, JointCommand, RobotState, check_points


@dataclass(frozen=True)
class MockOptions:
    """``[backend.options]`` of the mirror mock: the object positions it reports (it has no scene)."""

    block: list[float] = field(default_factory=lambda: [0.25, 0.0, 0.0125])
    place_point: list[float] = field(default_factory=lambda: [0.22, 0.15, 0.0])

# Published Ned2 joint limits [rad] (see models/ned/); the mock has no model file to read them from.
NED2_LIMITS_DEG = np.array(
    [[-169.03, 169.03], [-119.75, 34.96], [-76.78, 89.96], [-119.75, 119.75], [-110.01, 60.17], [-144.96, 144.96]]
)


class MirrorMock(Backend):
    name = "mirror_mock"
    simulated = True

    def __init__(self, profile) -> None:
        super().__init__(profile)
        src = profile.path or profile.name
        with blamed(profile):
            self.opts = parse_table(MockOptions, dict(profile.backend.options), "backend.options", src)
            check_points(self.opts, ("block", "place_point"), src)

    def _connect(self) -> None:
        self.arm_range = np.deg2rad(NED2_LIMITS_DEG)
        self.finger_range = np.array([0.0, 0.02])
        self._objects = {"block": np.asarray(self.opts.block, float), "place_point": np.asarray(self.opts.place_point, float)}

    def _activate(self, seed: int | None) -> None:
        self._q = np.zeros(6)
        self._qd = np.zeros(6)
        self._g = 0.02

    def set_scene(self, joint_pos, gripper, block_pos, place_pos, block_quat=None, gripper_command=None) -> None:
        self._q = np.asarray(joint_pos, float).copy()
        self._qd = np.zeros(6)
        self._g = float(gripper)
        self._objects = {"block": np.asarray(block_pos, float).copy(), "place_point": np.asarray(place_pos, float).copy()}

    def _read(self, t: float, dt: float) -> RobotState:
        return RobotState(t, self._q.copy(), self._qd.copy(), self._g, {k: v.copy() for k, v in self._objects.items()})

    def _write(self, t: float, dt: float, command: JointCommand) -> JointCommand:
        q = np.clip(command.joint_pos, self.arm_range[:, 0], self.arm_range[:, 1])
        g = float(np.clip(command.gripper, *self.finger_range))
        self._qd = (q - self._q) / dt
        self._q, self._g = q.copy(), g
        return JointCommand(q, g)
