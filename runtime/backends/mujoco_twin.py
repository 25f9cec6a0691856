"""The MuJoCo digital twin of the Ned2 workcell.

``write`` advances physics by ``dt`` in ``n = dt / sim_dt`` substeps, ramping the position
set-point linearly from the previous command to the new one, so a 25 Hz command stream drives a
500 Hz simulation without steps in the actuator reference. Nothing here reads the wall clock.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from ..config import ProfileError, blamed, parse_table
from .base import Backend, BackendError, JointCommand, RobotState


@dataclass(frozen=True)
class TwinOptions:
    """``[backend.options]`` of the MuJoCo twin (the scene and rates come from the profile)."""

    read_delay_ticks: int = 0
    """hand out each reading this many control periods late (0: fresh). 1 is what a CAN bus whose
    drives sample their position at SYNC gives the runtime today (see the CAN backend in README), so
    a policy can be tried, or trained, with that latency"""

ARM_JOINTS = tuple(f"joint_{i}" for i in range(1, 7))
FINGER_JOINTS = ("finger_left", "finger_right")
ARM_ACTUATORS = tuple(f"act_joint_{i}" for i in range(1, 7))
FINGER_ACTUATORS = ("act_finger_left", "act_finger_right")
REF_SEGMENTS = 4


def _mean2(x: np.ndarray) -> float:
    """float(x.mean()) of the two finger positions (FINGER_JOINTS), as NumPy computes it, without its call overhead."""
    return float((x[0] + x[1]) / 2.0)


def _as_slice(idx: np.ndarray) -> slice | np.ndarray:
    """``idx`` as the equivalent slice when its entries are consecutive, else ``idx`` itself."""
    idx = np.asarray(idx)
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return slice(int(idx[0]), int(idx[0]) + idx.size)
    return idx


class MujocoTwin(Backend):
    name = "mujoco"
    simulated = True

    def __init__(self, profile) -> None:
        super().__init__(profile)
        # a typo (or a table inherited from another backend) is an error, not ignored
        src = profile.path or profile.name
        with blamed(profile):
            self.opts = parse_table(TwinOptions, dict(profile.backend.options), "backend.options", src)
            if self.opts.read_delay_ticks < 0:
                raise ProfileError(f"{src}: field 'backend.options.read_delay_ticks' must be >= 0, got {self.opts.read_delay_ticks}")
        self._delay = self.opts.read_delay_ticks
        self._late: deque[RobotState] = deque(maxlen=max(1, self._delay))  # readings taken before the last writes
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self._renderer = None

    # -- lifecycle ------------------------------------------------------------------------------
    def _connect(self) -> None:
        path = self.profile.resolve(self.profile.robot.scene)
        if not path.exists():
            raise BackendError(f"MuJoCo scene not found: {path}")
        try:
            self.model = mujoco.MjModel.from_xml_path(str(path))
        except ValueError as e:  # MuJoCo's parser and compiler errors
            raise BackendError(f"robot.scene {path}: MuJoCo cannot load it: {' '.join(str(e).split())}") from None
        m = self.model
        if abs(m.opt.timestep - self.profile.rates.sim_dt) > 1e-12:
            m.opt.timestep = self.profile.rates.sim_dt
        self.data = mujoco.MjData(m)
        def named(kind: str, name: str) -> int:
            """The id of a named element the twin needs; mj_name2id's -1 for a missing one indexed the
            last element (a scene without 'place_point' moved the TCP site), so it is an error."""
            i = mujoco.mj_name2id(m, getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}"), name)
            if i < 0:
                raise BackendError(f"robot.scene {path}: no {kind} named {name!r}, which the twin needs")
            return i

        jid = lambda n: named("joint", n)  # noqa: E731
        aid = lambda n: named("actuator", n)  # noqa: E731
        self.arm_qadr = np.array([m.jnt_qposadr[jid(n)] for n in ARM_JOINTS])
        self.arm_vadr = np.array([m.jnt_dofadr[jid(n)] for n in ARM_JOINTS])
        self.finger_qadr = np.array([m.jnt_qposadr[jid(n)] for n in FINGER_JOINTS])
        self.finger_vadr = np.array([m.jnt_dofadr[jid(n)] for n in FINGER_JOINTS])
        self.arm_act = np.array([aid(n) for n in ARM_ACTUATORS])
        self.finger_act = np.array([aid(n) for n in FINGER_ACTUATORS])
        block_j = jid("block_free")
        self.block_qadr = m.jnt_qposadr[block_j]
        self.block_vadr = m.jnt_dofadr[block_j]
        self.block_body = named("body", "block")
        self.place_site = named("site", "place_point")
        self.tcp_site = named("site", self.profile.robot.tcp_frame)
        # the hot path indexes with slices where the addresses are consecutive (they are in the
        # shipped model): a slice is a view, where an index array costs a gather and a copy
        self._arm_q, self._arm_v, self._fin_q = (_as_slice(a) for a in (self.arm_qadr, self.arm_vadr, self.finger_qadr))
        self._arm_u, self._fin_u = _as_slice(self.arm_act), _as_slice(self.finger_act)
        self.arm_range = m.jnt_range[[jid(n) for n in ARM_JOINTS]].copy()
        self._arm_lo, self._arm_hi = self.arm_range[:, 0].copy(), self.arm_range[:, 1].copy()
        self.finger_range = m.jnt_range[jid(FINGER_JOINTS[0])].copy()
        self._last_cmd: JointCommand | None = None

    def _activate(self, seed: int | None) -> None:
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        self._last_cmd = self._measured_command()
        self._late.clear()

    def _disconnect(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.model = self.data = None

    # -- sim-only scene control (used by task resets; hardware has no equivalent) --------------
    def set_scene(
        self,
        joint_pos: np.ndarray,
        gripper: float,
        block_pos: np.ndarray,
        place_pos: np.ndarray,
        block_quat: np.ndarray | None = None,
        gripper_command: float | None = None,
    ) -> None:
        """Reset the scene. ``gripper_command`` (default: ``gripper``) is the finger set-point, e.g.
        0 to squeeze a block placed between fingers that are at ``gripper``."""
        g_cmd = float(gripper) if gripper_command is None else float(gripper_command)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self.arm_qadr] = joint_pos
        d.qpos[self.finger_qadr] = gripper
        d.qpos[self.block_qadr : self.block_qadr + 3] = block_pos
        d.qpos[self.block_qadr + 3 : self.block_qadr + 7] = (1, 0, 0, 0) if block_quat is None else block_quat
        m.site_pos[self.place_site] = place_pos  # the marker is a world-fixed site
        d.ctrl[self.arm_act] = joint_pos
        d.ctrl[self.finger_act] = g_cmd
        mujoco.mj_forward(m, d)
        self._last_cmd = JointCommand(np.asarray(joint_pos, float).copy(), g_cmd)
        self._late.clear()  # a reset is instantaneous: no reading from before it is handed out

    def set_place_point(self, place_pos: np.ndarray) -> None:
        """Move the placement marker, leaving the arm and the block as they are. Delayed readings
        (``read_delay_ticks``) show the new point too: it is part of the scene's reset, and a
        Put episode after a Grab began with the Grab's point for read_delay_ticks ticks."""
        self.model.site_pos[self.place_site] = place_pos
        mujoco.mj_forward(self.model, self.data)
        point = self.data.site_xpos[self.place_site]
        for i, late in enumerate(self._late):  # new readings, not edits of ones handed out already
            self._late[i] = replace(late, objects={**late.objects, "place_point": point.copy()})

    def settle(self, seconds: float) -> None:
        """Step physics with the current set-points held (used to settle a grasp at reset)."""
        for _ in range(int(round(seconds / self.model.opt.timestep))):
            mujoco.mj_step(self.model, self.data)
        self._late.clear()  # part of a reset

    def tcp_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.tcp_site].copy()

    def block_height(self) -> float:
        return float(self.data.xpos[self.block_body][2])

    def finger_contacts_block(self) -> tuple[bool, bool]:
        """Whether each finger pad touches the block (used for the grasp predicate)."""
        m, d = self.model, self.data
        left = right = False
        for i in range(d.ncon):
            c = d.contact[i]
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            if self.block_body not in (b1, b2):
                continue
            other = b2 if b1 == self.block_body else b1
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, other) or ""
            left |= "left" in name
            right |= "right" in name
        return left, right

    def render(self, camera: str, width: int, height: int) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, height=height, width=width)
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render()

    # -- read / write -------------------------------------------------------------------------
    def _measured_command(self) -> JointCommand:
        d = self.data
        return JointCommand(d.qpos[self.arm_qadr].copy(), float(d.qpos[self.finger_qadr].mean()))

    def _read(self, t: float, dt: float) -> RobotState:
        if self._delay and self._late:
            return replace(self._late[0], t=t)  # the oldest kept: taken before the write read_delay_ticks ago
        return self._read_now(t)

    def _read_now(self, t: float) -> RobotState:
        d = self.data
        return RobotState(
            t=t,
            joint_pos=d.qpos[self._arm_q].copy(),
            joint_vel=d.qvel[self._arm_v].copy(),
            gripper=_mean2(d.qpos[self._fin_q]),
            objects={
                "block": d.xpos[self.block_body].copy(),
                "place_point": d.site_xpos[self.place_site].copy(),
            },
        )

    def _write(self, t: float, dt: float, command: JointCommand) -> JointCommand:
        if self._delay:
            self._late.append(self._read_now(t))
        m, d = self.model, self.data
        q_new = np.minimum(np.maximum(command.joint_pos, self._arm_lo), self._arm_hi)  # np.clip, minus its call overhead
        g_new = float(min(max(float(command.gripper), self.finger_range[0]), self.finger_range[1]))
        if not (math.isfinite(g_new) and np.isfinite(q_new).all()):  # clipping passes NaN through
            raise BackendError(f"command not applied: not finite (joints {command.joint_pos}, gripper {command.gripper})")
        q_old, g_old = self._last_cmd.joint_pos, self._last_cmd.gripper
        dq, dg = q_new - q_old, g_new - g_old
        n = max(1, int(round(dt / m.opt.timestep)))
        # the reference ramps in REF_SEGMENTS pieces (100 Hz at 25 Hz control over 500 Hz physics),
        # each run as one mj_step call with nstep: fine enough to avoid steps in the reference,
        # coarse enough to keep Python out of the physics loop
        seg = max(1, n // REF_SEGMENTS)
        ctrl, arm_u, fin_u = d.ctrl, self._arm_u, self._fin_u
        done = 0
        while done < n:
            k = min(seg, n - done)
            a = (done + k) / n
            ctrl[arm_u] = q_old + a * dq
            ctrl[fin_u] = g_old + a * dg
            mujoco.mj_step(m, d, k)
            done += k
        applied = JointCommand(q_new, g_new)
        self._last_cmd = applied
        return applied
