"""Arm kinematics on Pinocchio, built from the same MJCF file the MuJoCo scene includes.

IK is damped least squares (after Pinocchio's ``examples/inverse-kinematics.py``), warm-started
from the current configuration, bounded in iterations and joint-limit aware (every iterate is
projected back into the limits). It always reports whether it converged and the residual: a
caller never receives a silent wrong answer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

ARM_JOINTS = tuple(f"joint_{i}" for i in range(1, 7))


def published_velocity_limits(mjcf_path: str | Path) -> np.ndarray:
    """Per-joint max velocity [rad/s] from the model's ``<custom><numeric name="max_vel_joint_i">``.

    MJCF has no joint velocity limit and Pinocchio's MJCF parser leaves them infinite, so the
    model file stores the published figures as custom numerics; read them with MuJoCo's parser.
    """
    import mujoco

    m = mujoco.MjModel.from_xml_path(str(mjcf_path))
    try:
        v = np.array([m.numeric(f"max_vel_{j}").data[0] for j in ARM_JOINTS])
    except KeyError as e:
        raise ValueError(f"{mjcf_path}: missing <numeric name='max_vel_...'>: {e}") from None
    if not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise ValueError(f"{mjcf_path}: velocity limits must be positive and finite, got {v}")
    return v


def joint_ranges(mjcf_path: str | Path, joints: tuple[str, ...] = ARM_JOINTS) -> np.ndarray:
    """[len(joints), 2] position limits (lower, upper) of the named joints, read from the model file
    (radians for hinges, metres for slides): what a hardware backend clips its set-points to."""
    import mujoco

    m = mujoco.MjModel.from_xml_path(str(mjcf_path))
    out = []
    for name in joints:
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        if j < 0:
            raise ValueError(f"{mjcf_path}: no joint '{name}'")
        out.append(m.jnt_range[j].copy())
    return np.array(out)


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray  # [6] best configuration found (within limits)
    success: bool
    pos_err: float  # [m] residual position error
    rot_err: float  # [rad] residual orientation error
    iters: int


class ArmKinematics:
    def __init__(self, mjcf_path: str | Path, tcp_frame: str = "tcp") -> None:
        full = pin.buildModelFromMJCF(str(mjcf_path))
        lock = [full.getJointId(n) for n in full.names[1:] if n not in ARM_JOINTS]
        self.model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
        names = list(self.model.names[1:])
        if names != list(ARM_JOINTS):
            raise ValueError(f"{mjcf_path}: expected arm joints {ARM_JOINTS}, got {names}")
        self.data = self.model.createData()
        if not self.model.existFrame(tcp_frame):
            raise ValueError(f"{mjcf_path}: no frame '{tcp_frame}'")
        self.tcp_id = self.model.getFrameId(tcp_frame)
        self.q_min = self.model.lowerPositionLimit.copy()
        self.q_max = self.model.upperPositionLimit.copy()
        self.v_max = published_velocity_limits(mjcf_path)
        self._pose_q: np.ndarray | None = None
        self._pose: tuple[np.ndarray, np.ndarray] | None = None

    def fk(self, q: np.ndarray) -> pin.SE3:
        """oMtcp: the TCP pose in the base (world) frame."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.tcp_id].copy()

    def tcp_position(self, q: np.ndarray) -> np.ndarray:
        return self.tcp_pose(q)[0]

    def tcp_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position [3], rotation [3, 3]) of the TCP in the base frame.

        The control loop asks for the pose of the same measured configuration several times a tick
        (observation, action target); the last answer is kept and returned for an identical ``q``."""
        if self._pose_q is not None and np.array_equal(q, self._pose_q):
            return self._pose[0].copy(), self._pose[1].copy()
        pin.forwardKinematics(self.model, self.data, q)
        oMtcp = pin.updateFramePlacement(self.model, self.data, self.tcp_id)
        self._pose_q = np.array(q, dtype=float)
        self._pose = (oMtcp.translation.copy(), oMtcp.rotation.copy())
        return self._pose[0].copy(), self._pose[1].copy()

    def solve(
        self,
        oMdes: pin.SE3,
        q0: np.ndarray,
        *,
        max_iters: int = 60,
        eps_pos: float = 1e-4,
        eps_rot: float = 1e-3,
        damping: float = 1e-4,
        step: float = 1.0,
        rot_weight: float = 0.5,
    ) -> IKResult:
        model, data, fid = self.model, self.data, self.tcp_id
        q_min, q_max = self.q_min, self.q_max
        # np.minimum(np.maximum()) is np.clip for these arrays, without its per-call overhead (the
        # hot path: several clips per tick); likewise sqrt(x . x) is what np.linalg.norm computes
        q = np.minimum(np.maximum(np.asarray(q0, float), q_min), q_max)
        w = np.array([1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight])
        w_col = w[:, None]
        best = (np.inf, q.copy(), np.inf, np.inf)
        pos_err = rot_err = np.inf
        it = 0
        eye6 = damping * np.eye(6)
        err = np.empty(6)
        R_des, p_des = oMdes.rotation, oMdes.translation
        for it in range(1, max_iters + 1):
            # one pass computes joint placements and Jacobians; the frame is updated from them
            pin.computeJointJacobians(model, data, q)
            oMtcp = pin.updateFramePlacement(model, data, fid)
            # error in the world frame at the TCP (LOCAL_WORLD_ALIGNED)
            dp = p_des - oMtcp.translation
            dr = pin.log3(R_des @ oMtcp.rotation.T)
            pos_err, rot_err = math.sqrt(dp.dot(dp)), math.sqrt(dr.dot(dr))
            if pos_err < eps_pos and rot_err < eps_rot:
                return IKResult(q.copy(), True, pos_err, rot_err, it)
            score = pos_err + 0.05 * rot_err
            if score < best[0]:
                best = (score, q.copy(), pos_err, rot_err)
            J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
            err[:3] = dp
            err[3:] = dr
            err *= w
            Jw = J * w_col
            dq = Jw.T @ np.linalg.solve(Jw @ Jw.T + eye6, err)
            q = np.minimum(np.maximum(q + step * dq, q_min), q_max)
        _, q_best, pos_err, rot_err = best
        return IKResult(q_best, False, pos_err, rot_err, it)


def tcp_down_rotation(yaw: float, approach_axis: np.ndarray, heading_axis: np.ndarray) -> np.ndarray:
    """oRtcp with the TCP's ``approach_axis`` (a unit axis of the TCP frame) pointing along gravity
    and its ``heading_axis`` pointing horizontally at angle ``yaw``: the gripper kept vertical."""
    local = np.column_stack([approach_axis, heading_axis, np.cross(approach_axis, heading_axis)])
    return down_heading_frame(yaw) @ local.T


def down_heading_frame(yaw: float) -> np.ndarray:
    """World frame whose columns are (down, heading, down x heading) for heading angle ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    # columns: down = (0, 0, -1), heading = (c, s, 0), down x heading = (s, -c, 0)
    return np.array([[0.0, c, s], [0.0, s, -c], [-1.0, 0.0, 0.0]])
