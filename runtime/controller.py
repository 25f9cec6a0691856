"""The arm controller: policy action -> safety -> IK -> Ruckig -> joint command.

This is the one code path shared by the runtime loop and the Gymnasium training environments, so
a policy is trained on exactly the action semantics it is later run with.

Action semantics (``ACTION_SEMANTICS``), a float vector of 4 in [-1, 1]::

    a[0:3]  TCP displacement in the base frame, scaled by ``limits.ee_step`` metres per tick
    a[3]    gripper: > 0 close, <= 0 open

The TCP target is the measured TCP position plus the displacement, clamped to the workspace box.
Orientation is kept gripper-down with its heading pointing radially away from the base.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from .backends.base import BackendError, JointCommand, RobotState
from .config import Profile
from .kinematics import ArmKinematics, IKResult, arm_kinematics, down_heading_frame
from .policy import PolicySpec
from .safety import FaultEvent, FaultLog, check_setpoint, clamp_workspace, validate_action
from .tasks.ned import OBS_LAYOUT
from .trajectory import JointTrajectoryGenerator, TrajectoryStep

ACTION_DIM = 4
GRIPPER_OPEN = 0.02  # [m] the gripper set-point when open
GRIPPER_CLOSED = 0.0  # [m] the gripper set-point when closed
ACTION_SEMANTICS = "tcp_delta_xyz_base_frame[3]*ee_step_m + gripper[1](>0 close); range [-1,1]"
# The profile values that give an action its size: a policy trained with one set moves otherwise
# under another (twice the TCP step, or the same step at twice the rate). Recorded in the ONNX
# metadata (``vias.action_scale``) and compared with the running profile's at load.
ACTION_SCALE_FIELDS = (("ee_step_m", "limits", "ee_step"), ("ctrl_dt_s", "rates", "ctrl_dt"),
                       ("gripper_speed_mps", "limits", "gripper_speed"))


def action_scale(profile: Profile) -> dict[str, float]:
    """The profile's action scale, as recorded in a policy's ``vias.action_scale``."""
    return {key: float(getattr(getattr(profile, table), name)) for key, table, name in ACTION_SCALE_FIELDS}


def policy_spec(task: str, profile: Profile) -> PolicySpec:
    """What a policy for ``task`` must be to run under ``profile``: the observation layout and this
    controller's action contract, its scale included (checked when the file loads)."""
    return PolicySpec(task, OBS_LAYOUT, ACTION_DIM, ACTION_SEMANTICS, action_scale(profile))


START_LIMIT_TOL = 0.005  # [rad] a measured start this far past a joint limit is clamped onto it; further is refused


class Stopwatch:
    """Accumulates per-stage wall time for the benchmark. Disabled (a no-op) in normal runs, so the
    sim path never depends on the wall clock."""

    def __init__(self, enabled: bool = False) -> None:
        self.enabled = enabled
        self.samples: dict[str, list[float]] = defaultdict(list)
        self.tick_starts: list[float] = []  # one per tick(): consecutive differences are whole ticks
        self._t0 = 0.0

    def start(self) -> None:
        if self.enabled:
            self._t0 = time.perf_counter()

    def tick(self) -> None:
        """start() at the top of a control tick; also records the tick's start time."""
        if self.enabled:
            self._t0 = time.perf_counter()
            self.tick_starts.append(self._t0)

    def lap(self, name: str) -> None:
        if self.enabled:
            t = time.perf_counter()
            self.samples[name].append(t - self._t0)
            self._t0 = t

    @contextmanager
    def paused(self):
        """No laps inside: ticks the policy does not drive (hand-over holds, homing) have no
        tick() start, so their first lap would take in the previous tick's logging and their own
        controller work as "physics". The stage figures are those of policy ticks only."""
        was, self.enabled = self.enabled, False
        try:
            yield
        finally:
            self.enabled = was


@dataclass
class TickOutput:
    command: JointCommand  # what to send to the backend
    tcp_target: np.ndarray  # [3] clamped TCP target [m]
    tcp_now: np.ndarray  # [3] measured TCP position [m]
    ik: IKResult | None
    traj: TrajectoryStep | None
    faults: list[FaultEvent] = field(default_factory=list)
    workspace_clamped: bool = False


class ArmController:
    def __init__(self, profile: Profile, kinematics: ArmKinematics | None = None, stopwatch: Stopwatch | None = None) -> None:
        self.profile = profile
        self.kin = kinematics or arm_kinematics(profile)
        lim = profile.limits
        self.ctrl_dt = profile.rates.ctrl_dt
        self.v_max = self.kin.v_max * lim.joint_vel_scale
        self.tg = JointTrajectoryGenerator(self.ctrl_dt, self.v_max, np.array(lim.joint_acc), np.array(lim.joint_jerk))
        self.ws_min = np.array(lim.workspace_min)
        self.ws_max = np.array(lim.workspace_max)
        self.faults = FaultLog()
        self._pending: list[FaultEvent] = []  # recorded outside a tick (a clamped start), reported with the next one
        self.sw = stopwatch or Stopwatch(False)
        self.approach_axis, self.heading_axis = self._tcp_axes()
        a, h = self.approach_axis, self.heading_axis
        self._local_T = np.column_stack([a, h, np.cross(a, h)]).T  # TCP-frame axes, constant
        self._approach_index = int(np.flatnonzero(a)[0])
        self._approach_sign = float(a[self._approach_index])
        self.gripper_open = GRIPPER_OPEN
        self.gripper_closed = GRIPPER_CLOSED
        self.tick = 0
        self._gripper_cmd = self.gripper_open

    def _tcp_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """Which TCP-frame axes are the approach (from the tool flange to the TCP) and the heading.
        Read off the model once, so the controller makes no assumption about the frame convention."""
        m, d = self.kin.model, self.kin.data
        q = pin.neutral(m)
        pin.framesForwardKinematics(m, d, q)
        oMtcp = d.oMf[self.kin.tcp_id]
        parent = m.frames[self.kin.tcp_id].parentJoint
        flange = d.oMi[parent].translation
        v = oMtcp.rotation.T @ (oMtcp.translation - flange)
        ax = int(np.argmax(np.abs(v)))
        approach = np.zeros(3)
        approach[ax] = np.sign(v[ax])
        # heading: the remaining TCP axis most aligned with world +x at the neutral pose. On the Ned
        # model the approach axis is world +x there, so both other axes are orthogonal to it: a tie,
        # which round-off used to settle (4.2e-15 against -1.4e-15; re-written quaternions with the
        # same pose flipped it, turning home's joint_6 by pi/2). Rounded, a tie goes to the first
        # of the two, tool y: the finger-travel axis (models/ned/README.md), as before.
        others = [i for i in range(3) if i != ax]
        dots = np.round([abs(oMtcp.rotation[0, i]) for i in others], 9)
        hx = others[int(np.argmax(dots))]  # argmax: the first on a tie
        heading = np.zeros(3)
        heading[hx] = 1.0
        return approach, heading

    # -- lifecycle ------------------------------------------------------------------------------
    def reset(self, state: RobotState, tick: int = 0, setpoint: JointCommand | None = None) -> None:
        """Start at rest at ``setpoint``, the command the joints are holding (e.g. a scene just set),
        or, without one, at the measured state (first contact with a cell whose command is unknown).
        Not between skills: a set-point sent is continued from, never replaced by the measured
        joints, which lag it by the servo's tracking error (6.6 mrad after Grab on the twin).

        A measured start must lie within the joint limits: every set-point is checked against them,
        so from outside no motion could pass the check, and a hold would repeat the unchecked start.
        Up to ``START_LIMIT_TOL`` past a limit (encoder round-off, a joint resting on its stop) the
        start is clamped onto the limit and a ``start_clamped`` fault goes out with the next tick;
        further out it raises :class:`BackendError` and nothing is sent."""
        start = state if setpoint is None else setpoint
        what = "measured" if setpoint is None else "set-point"
        q_in, g_in = np.asarray(start.joint_pos, float), float(start.gripper)
        # a non-finite start passed every check below (NaN compares false), and each later set-point,
        # refused as non-finite, fell back to a dead stop at that same start: NaN sent every tick
        if not (np.isfinite(q_in).all() and math.isfinite(g_in)):
            raise BackendError(f"the start state is not finite ({what} joints {np.array2string(q_in, precision=4)}, "
                               f"gripper {g_in}): the controller does not start a motion from it")
        q = self._measured_start(q_in, tick, state.t) if setpoint is None else q_in
        self.tg.reset(q)
        self._gripper_cmd = g_in
        self.tick = tick

    def _measured_start(self, q: np.ndarray, tick: int, t: float) -> np.ndarray:
        lo, hi = self.kin.q_min, self.kin.q_max
        past = np.maximum(lo - q, q - hi)  # > 0: outside, by that much
        j = int(np.argmax(past))
        if past[j] > START_LIMIT_TOL:
            raise BackendError(f"joint_{j + 1} is measured at {q[j]:.4f} rad, {past[j]:.4f} rad outside its limits "
                               f"[{lo[j]:.4f}, {hi[j]:.4f}]: the controller does not start a motion from outside the joint "
                               f"limits; bring the joint back into its range (e.g. with the drive's own tools) and start again")
        if past[j] > 0.0:
            inside = np.minimum(np.maximum(q, lo), hi)
            for i in np.flatnonzero(past > 0.0):
                self._pending.append(self.faults.record(tick, t, "start_clamped", f"joint_{i + 1} measured {past[i] * 1e3:.2f} mrad "
                                                        f"outside its limits at the start; started from the limit {inside[i]:.4f} rad"))
            return inside
        return q

    def _take_pending(self) -> list[FaultEvent]:
        out, self._pending = self._pending, []
        return out

    def tcp_rotation_for(self, p: np.ndarray) -> np.ndarray:
        """Gripper down, heading radially away from the base (the hot path: one small matmul)."""
        return down_heading_frame(math.atan2(p[1], p[0])) @ self._local_T

    def gravity_angle(self, q: np.ndarray) -> float:
        """Angle [rad] between the TCP approach axis and gravity: 0 when the gripper points straight down."""
        return self.gravity_angle_of(self.kin.fk(q).rotation)

    def gravity_angle_of(self, oRtcp: np.ndarray) -> float:
        # (oRtcp @ approach_axis)[2], with the approach axis a signed unit axis: one entry of oRtcp
        c = min(max(-self._approach_sign * float(oRtcp[2, self._approach_index]), -1.0), 1.0)
        return float(np.arccos(c))

    @property
    def gripper_closing(self) -> bool:
        """True when the last gripper command was toward closed."""
        return self._gripper_cmd < 0.5 * self.gripper_open

    def hold(self) -> TrajectoryStep:
        return self.tg.step(self.tg.q)

    def move_tick(self, state: RobotState, q_goal: np.ndarray, t: float) -> TickOutput:
        """A tick toward a joint configuration with no policy (e.g. homing a hardware arm before an
        episode): Ruckig toward ``q_goal`` within the limits, the set-point checked like any other,
        the gripper rate-limited toward open."""
        tick = self.tick
        self.tick += 1
        tcp_now = self.kin.tcp_position(state.joint_pos)
        sent = self._sent()
        traj = self.tg.step(np.minimum(np.maximum(np.asarray(q_goal, float), self.kin.q_min), self.kin.q_max))
        faults: list[FaultEvent] = self._take_pending()
        traj = self._checked(traj, sent, tick, t, faults)
        self._gripper_toward(self.gripper_open)
        return TickOutput(JointCommand(traj.q, self._gripper_cmd), tcp_now.copy(), tcp_now, None, traj, faults)

    def _sent(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The commanded state last sent: set-point, velocity, acceleration (replaced, never written
        in place, by the generator, so holding the references is enough)."""
        tg = self.tg
        return tg.q, tg.qd, tg.qdd

    def _checked(self, traj: TrajectoryStep, sent: tuple, tick: int, t: float, faults: list[FaultEvent]) -> TrajectoryStep:
        """The safety check on a set-point about to be sent. A Ruckig refusal, or a set-point outside
        the joint or velocity limits, is recorded and nothing of it is sent: the generator goes back to
        the state last sent (``sent``) and plans a jerk-limited stop from there; should that stop's
        first set-point fail the check too, the last set-point is repeated and the generator restarts
        at rest on it: a dead stop, which breaks the acceleration and jerk limits to stay on a checked
        set-point, so when the arm was moving it is recorded as a fault of its own ("dead_stop").
        Never a stop planned from the state that produced the bad set-point: that
        carries its motion on (measured before this was fixed: with the check's velocity limit cut
        1000x, the "held" arm kept moving 5, 20, 35, 61 mrad over four ticks)."""
        q_prev = sent[0]
        if traj.ok:
            kind, detail = self._limit_fault(traj.q, q_prev)
            if kind is None:
                return traj
            faults.append(self.faults.record(tick, t, kind, detail))
        else:  # a refusal, like a rejected set-point, is followed by a stop planned from the state last sent
            faults.append(self.faults.record(tick, t, "trajectory", "Ruckig rejected the input"))
        self.tg.restore(*sent)
        stop = self.tg.step(q_prev)
        if not stop.ok:
            if traj.ok:  # a refusal of the stop after a refused input is the same fault again
                faults.append(self.faults.record(tick, t, "trajectory", "Ruckig rejected the stop after a limit fault"))
        elif self._limit_fault(stop.q, q_prev)[0] is None:
            return stop
        speed = float(np.max(np.abs(sent[1])))
        accel = float(np.max(np.abs(sent[2])))
        if speed > 1e-9 or accel > 1e-9:  # not the round-off Ruckig leaves at rest
            # halting in one tick takes the velocity to 0 (an acceleration of at least v / dt) and the
            # acceleration to 0 (a jerk of at least a / dt): the limits those lower bounds break, if any
            dt, tg = self.ctrl_dt, self.tg
            broken = [name for name, need, lim in (("acceleration", np.abs(sent[1]) / dt, tg.a_max), ("jerk", np.abs(sent[2]) / dt, tg.j_max))
                      if np.any(need > lim)]
            over = f"over the {' and '.join(broken)} limit{'s' if len(broken) > 1 else ''}" if broken else "not a planned stop"
            faults.append(self.faults.record(tick, t, "dead_stop", f"no stop within the limits: halted from {speed:.3f} rad/s "
                                             f"and {accel:.3f} rad/s^2 in one tick, {over}"))
        return self.tg.stop_at(q_prev)

    def _limit_fault(self, q: np.ndarray, q_prev: np.ndarray) -> tuple[str | None, str]:
        """check_setpoint with this controller's joint and velocity limits."""
        return check_setpoint(q, q_prev, self.ctrl_dt, self.kin.q_min, self.kin.q_max, self.v_max)

    def _checked_hold(self, tick: int, t: float, faults: list[FaultEvent]) -> TrajectoryStep:
        """A hold (jerk-limited stop at the current set-point) through the same checks as any set-point."""
        sent = self._sent()
        return self._checked(self.hold(), sent, tick, t, faults)

    def _gripper_toward(self, goal: float) -> None:
        """Rate-limited gripper set-point toward ``goal``."""
        g_step = self.profile.limits.gripper_speed * self.ctrl_dt
        self._gripper_cmd = float(self._gripper_cmd + min(max(goal - self._gripper_cmd, -g_step), g_step))

    def hold_tick(self, state: RobotState, t: float) -> TickOutput:
        """A tick with no policy action: come to rest at the current set-point, gripper as it is."""
        tick = self.tick
        self.tick += 1
        tcp_now = self.kin.tcp_position(state.joint_pos)
        faults: list[FaultEvent] = self._take_pending()
        traj = self._checked_hold(tick, t, faults)
        return TickOutput(JointCommand(traj.q, self._gripper_cmd), tcp_now.copy(), tcp_now, None, traj, faults)

    # -- one control tick ---------------------------------------------------------------------
    def step(self, state: RobotState, action: np.ndarray, t: float) -> TickOutput:
        ik_cfg = self.profile.ik
        faults: list[FaultEvent] = self._take_pending()
        tick = self.tick
        self.tick += 1
        self.sw.start()
        tcp_now = self.kin.tcp_position(state.joint_pos)
        a, kind, detail = validate_action(action, ACTION_DIM)
        self.sw.lap("safety")
        if a is None:
            faults.append(self.faults.record(tick, t, kind, detail))
            traj = self._checked_hold(tick, t, faults)
            self.sw.lap("ruckig")
            return TickOutput(JointCommand(traj.q, self._gripper_cmd), tcp_now.copy(), tcp_now, None, traj, faults)

        target, clamped = clamp_workspace(tcp_now + a[:3] * self.profile.limits.ee_step, self.ws_min, self.ws_max)
        ik = self.kin.solve_rp(
            self.tcp_rotation_for(target),
            target,
            state.joint_pos,
            max_iters=ik_cfg.max_iters,
            eps_pos=ik_cfg.eps_pos,
            eps_rot=ik_cfg.eps_rot,
            damping=ik_cfg.damping,
            step=ik_cfg.step,
            rot_weight=ik_cfg.rot_weight,
        )
        self.sw.lap("ik")
        sent = self._sent()  # the state sent last tick
        if ik.success:
            traj = self.tg.step(ik.q)
        else:
            faults.append(
                self.faults.record(
                    tick, t, "ik_failure", f"target {np.round(target, 4).tolist()} residual {ik.pos_err * 1e3:.2f} mm / {ik.rot_err:.3f} rad"
                )
            )
            traj = self.hold()
        self.sw.lap("ruckig")
        traj = self._checked(traj, sent, tick, t, faults)
        # gripper: rate-limited toward open/closed
        self._gripper_toward(self.gripper_closed if a[3] > 0 else self.gripper_open)
        self.sw.lap("safety")
        return TickOutput(JointCommand(traj.q, self._gripper_cmd), target, tcp_now, ik, traj, faults, clamped)
