"""The workcell: one backend + the arm controller + the task definitions.

Both the runtime loop and the Gymnasium environments drive a :class:`NedCell`; neither has a copy
of the action pipeline. The cell owns loop time: ``t`` advances by ``ctrl_dt`` per tick and is
passed to every component.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from .backends import make_backend
from .backends.base import Backend, BackendError, JointCommand, RobotState
from .config import Profile, ProfileError
from .controller import ArmController, Stopwatch, TickOutput
from .kinematics import arm_kinematics
from .tasks import ned

HOME_TCP = np.array([0.25, 0.0, 0.08])  # [m] Grab's start: above the block region, gripper down
# Seed configuration for the home IK solve (elbow up, wrist down); refined once by IK at start-up.
HOME_SEED = np.array([0.0, -0.35, -0.55, 0.0, -0.65, 0.0])
HOME_TOL = 0.02  # [rad] homing is done when every joint is this close (Grab's sim starts vary by +-0.03)


@dataclass
class StepResult:
    obs: np.ndarray
    reward: float
    success: bool
    failed: bool
    state: RobotState
    tick: TickOutput
    applied: JointCommand  # what the backend applied (after its clipping and, on a bus, the wire's rounding)


class NedCell:
    def __init__(self, profile: Profile, backend: Backend | None = None, stopwatch: Stopwatch | None = None) -> None:
        self.profile = profile
        self.sw = stopwatch or Stopwatch(False)
        self.backend = backend or make_backend(profile)
        kin = arm_kinematics(profile)
        self.ctrl = ArmController(profile, kin, self.sw)
        self.kin = kin
        self.ctrl_dt = profile.rates.ctrl_dt
        self.t = 0.0
        self.task = "grab"
        self.state: RobotState | None = None
        self._engaged_on = -1  # the backend's activation count when the controller was last started
        self.q_home = self._solve_home()

    def _solve_home(self) -> np.ndarray:
        oMdes = pin.SE3(self.ctrl.tcp_rotation_for(HOME_TCP), HOME_TCP)
        res = self.kin.solve(oMdes, HOME_SEED, max_iters=500, eps_pos=1e-6, eps_rot=1e-5)
        if not res.success:
            raise ProfileError(f"{self.profile.path or self.profile.name}: the arm model {self.profile.robot.kinematics} cannot reach "
                               f"the home pose {HOME_TCP.tolist()} (IK residual {res.pos_err:.2e} m, {res.rot_err:.2e} rad)")
        return res.q

    def solve_tcp(self, p: np.ndarray, q_seed: np.ndarray) -> np.ndarray:
        res = self.kin.solve(pin.SE3(self.ctrl.tcp_rotation_for(p), p), q_seed, max_iters=300, eps_pos=1e-6, eps_rot=1e-5)
        if not res.success:
            raise ProfileError(f"{self.profile.path or self.profile.name}: the arm model {self.profile.robot.kinematics} cannot reach "
                               f"the initial TCP position {p.tolist()} (IK residual {res.pos_err:.2e} m)")
        return res.q

    # -- lifecycle ------------------------------------------------------------------------------
    def open(self, seed: int | None = None) -> None:
        if not self.backend.is_connected:
            self.backend.connect()
        if not self.backend.is_active:
            self.backend.activate(seed)

    def close(self) -> None:
        self.backend.disconnect()

    # -- episodes -------------------------------------------------------------------------------
    @staticmethod
    def place_point(rng: np.random.Generator, layout: str = "random") -> np.ndarray:
        """A placement point: drawn from ``ned.PLACE_REGION``, or its centre with ``layout="fixed"``
        (the draw is made either way, so both layouts use the generator alike)."""
        ned.check_layout(layout)
        (px0, px1), (py0, py1) = ned.PLACE_REGION
        xy = np.array([rng.uniform(px0, px1), rng.uniform(py0, py1)])
        if layout == "fixed":
            xy = np.array(ned.region_centre(ned.PLACE_REGION))
        return np.array([xy[0], xy[1], 0.0005])

    def sample_initial(self, task: str, rng: np.random.Generator, layout: str = "random") -> dict:
        """Initial conditions for a task episode (sim resets only): block, placement point and Put's
        held start drawn from their regions (``layout="random"``), or each at its region's centre
        (``"fixed"``, the seed paper's set-up; Put's held start and grasp offset too). Grab's start-pose
        jitter is drawn in both. The same numbers are drawn in both layouts, so a seed gives both the
        same jitter."""
        fixed = layout == "fixed"
        (bx0, bx1), (by0, by1) = ned.BLOCK_REGION
        place = self.place_point(rng, layout)
        if task == "grab":
            block = np.array([rng.uniform(bx0, bx1), rng.uniform(by0, by1), ned.BLOCK_HALF])
            if fixed:
                block[:2] = ned.region_centre(ned.BLOCK_REGION)
            q = self.q_home + rng.uniform(-0.03, 0.03, size=6)
            q = np.clip(q, self.kin.q_min, self.kin.q_max)
            return dict(task=task, joint_pos=q, gripper=ned.GRIPPER_OPEN, block=block, place=place, held=False)
        if task == "put":
            (sx0, sx1), (sy0, sy1) = ned.PUT_START_REGION
            tcp = np.array([rng.uniform(sx0, sx1), rng.uniform(sy0, sy1), rng.uniform(*ned.PUT_START_HEIGHT)])
            if fixed:
                tcp = np.array([*ned.region_centre(ned.PUT_START_REGION), *ned.region_centre((ned.PUT_START_HEIGHT,))])
            q = self.solve_tcp(tcp, self.q_home)
            # where the block sits between the pads varies from grasp to grasp (measured after real
            # Grab episodes: up to ~1 cm sideways along the pads and ~1.3 cm below the TCP)
            yaw = float(np.arctan2(tcp[1], tcp[0]))
            tangential = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
            side, drop = rng.uniform(-0.008, 0.008), rng.uniform(-0.013, 0.0)
            if fixed:
                side, drop = 0.0, -0.0065
            block = tcp + tangential * side + np.array([0.0, 0.0, drop])
            return dict(task=task, joint_pos=q, gripper=ned.BLOCK_HALF, block=block, place=place, held=True)
        raise ValueError(f"unknown task {task!r}")

    def reset(self, task: str, rng: np.random.Generator, layout: str = "random") -> np.ndarray:
        """Put the (simulated) cell in a new initial state for ``task`` (:meth:`sample_initial`);
        returns the observation."""
        init = self.sample_initial(task, rng, layout)
        yaw = float(np.arctan2(init["block"][1], init["block"][0]))
        quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])  # block faces aligned with the fingers
        if not hasattr(self.backend, "set_scene"):
            raise BackendError(f"backend '{self.backend.name}' cannot reset the scene to a task state (a hardware cell has no software reset)")
        # a held block: fingers at the block's width, commanded closed, so they squeeze it
        g_cmd = 0.0 if init["held"] else float(init["gripper"])
        self.backend.set_scene(init["joint_pos"], init["gripper"], init["block"], init["place"], quat, gripper_command=g_cmd)
        if init["held"] and hasattr(self.backend, "settle"):
            self.backend.settle(0.3)  # let the grasp settle before the episode starts
        self.task = task
        self.state = self.backend.read(self.t, self.ctrl_dt)
        # the controller starts from the scene's set-points, not the settled (sagged, squeezed) state
        self.ctrl.reset(self.state, self.ctrl.tick, JointCommand(np.asarray(init["joint_pos"], float), g_cmd))
        self._engaged_on = self.backend.activations
        return self.observe(self.state)

    def reset_put_after_grab(self, rng: np.random.Generator, settle_ticks: int = 10, max_ticks: int = 150,
                             grab_policy: Callable[[np.ndarray], np.ndarray] | None = None, layout: str = "random") -> np.ndarray:
        """Put's start as the paper defines it, the pose at the end of Grab: a Grab episode through the
        full pipeline, run by ``grab_policy`` (obs -> action, e.g. the shipped Grab ONNX policy, as the
        runtime chains the skills) or by the scripted controller, then the same hand-over hold as the
        runtime and a fresh placement point. A failed Grab is replaced by a new one (10 tries).

        Two ways this is not exactly the runtime's chain, kept because the shipped Put policies were
        trained with them: the Grab is given ``max_ticks`` = 150 ticks where the runtime's profile
        gives it task.max_ticks (100; a review counted 1 of 100 shipped-policy Grabs succeeding
        at ticks 101-150), and the placement point is drawn anew after the Grab, where the runtime's
        Put keeps the one the Grab saw."""
        from .tasks import scripted

        step = self.profile.limits.ee_step
        act = grab_policy or (lambda o: scripted.grab(o, step))
        for _ in range(10):
            obs = self.reset("grab", rng, layout)
            for _ in range(max_ticks):
                r = self.step(act(obs))
                obs = r.obs
                if r.success:
                    break
            if r.success:
                break
        else:
            who = "the Grab policy" if grab_policy else "the scripted Grab"
            raise RuntimeError(f"{who} failed 10 times in a row")
        for _ in range(settle_ticks):
            self.hold()
        self.backend.set_place_point(self.place_point(rng, layout))
        return self.begin("put")

    def home(self, task: str, max_ticks: int):
        """Move the arm to the home pose through the controller, gripper opening, objects left as
        they are: how an episode starts on a cell that cannot be reset by software. Yields each
        tick's :class:`StepResult`; stops at the home pose (every joint within ``HOME_TOL``, the
        trajectory finished, the gripper open) or raises :class:`BackendError` after ``max_ticks``."""
        self.task = task
        self.state = self.backend.read(self.t, self.ctrl_dt)
        self._engage()
        for _ in range(max_ticks):
            res = self._advance(self.ctrl.move_tick(self.state, self.q_home, self.t))
            yield res
            err = float(np.max(np.abs(res.state.joint_pos - self.q_home)))
            if err < HOME_TOL and res.tick.traj.duration == 0.0 and res.state.gripper > ned.GRIPPER_OPEN - 1e-3:
                return
        raise BackendError(f"homing: the arm is not at the home pose after {max_ticks} ticks "
                           f"(largest joint error {err:.3f} rad, tolerance {HOME_TOL} rad)")

    def begin(self, task: str) -> np.ndarray:
        """Start ``task`` from whatever state the cell is in (e.g. Put right after Grab). The
        controller carries on from what it last sent: the same set-point, velocity and gripper
        command, so the hand-over neither moves the arm nor eases the grip. Only after an activation
        of the drives does it start from the measured state."""
        self.task = task
        self.state = self.backend.read(self.t, self.ctrl_dt)
        self._engage()
        return self.observe(self.state)

    def _engage(self) -> None:
        """Before a task or homing: the controller carries on from what it last sent, unless the
        drives were activated since (by open() or on the backend directly). Those hold what they
        read, not that command, so the controller starts at rest at the measured state."""
        if self._engaged_on != self.backend.activations:
            self.ctrl.reset(self.state, self.ctrl.tick)
            self._engaged_on = self.backend.activations

    def observe(self, state: RobotState) -> np.ndarray:
        tcp, R = self.kin.tcp_pose(state.joint_pos)
        return ned.build_observation(state, tcp, self.ctrl.gravity_angle_of(R))

    def step(self, action: np.ndarray) -> StepResult:
        return self._advance(self.ctrl.step(self.state, action, self.t))

    def hold(self) -> StepResult:
        """One tick of holding still (jerk-limited stop at the current set-point, gripper unchanged)."""
        return self._advance(self.ctrl.hold_tick(self.state, self.t))

    def _advance(self, out: TickOutput) -> StepResult:
        applied = self.backend.write(self.t, self.ctrl_dt, out.command)
        self.sw.lap("physics")
        self.t += self.ctrl_dt
        self.state = self.backend.read(self.t, self.ctrl_dt)
        obs = self.observe(self.state)
        success, failed, reward = ned.TASKS[self.task].evaluate(obs)
        self.sw.lap("task")
        return StepResult(obs, reward, success, failed, self.state, out, applied)
