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
        self._pose_q: bytes | None = None
        self._pose: tuple[np.ndarray, np.ndarray] | None = None
        self._weight_cache: dict[tuple[float, float], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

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
        q = np.asarray(q, dtype=float)
        key = q.tobytes()  # the exact bits: a cheaper test than np.array_equal on the hot path
        if key == self._pose_q:
            return self._pose[0].copy(), self._pose[1].copy()
        pin.forwardKinematics(self.model, self.data, q)
        oMtcp = pin.updateFramePlacement(self.model, self.data, self.tcp_id)
        self._pose_q = key
        self._pose = (oMtcp.translation.copy(), oMtcp.rotation.copy())
        return self._pose[0].copy(), self._pose[1].copy()

    def solve(self, oMdes: pin.SE3, q0: np.ndarray, **settings) -> IKResult:
        """IK toward the pose ``oMdes``; ``settings`` as for :meth:`solve_rp`."""
        return self.solve_rp(oMdes.rotation, oMdes.translation, q0, **settings)

    def solve_rp(
        self,
        R_des: np.ndarray,
        p_des: np.ndarray,
        q0: np.ndarray,
        *,
        max_iters: int = 60,
        eps_pos: float = 1e-4,
        eps_rot: float = 1e-3,
        damping: float = 1e-4,
        step: float = 1.0,
        rot_weight: float = 0.5,
    ) -> IKResult:
        """IK toward the TCP rotation ``R_des`` [3, 3] and position ``p_des`` [3] (base frame), from
        ``q0``. The control loop's hot path: it calls this directly, without building an SE3."""
        model, data, fid = self.model, self.data, self.tcp_id
        q_min, q_max = self.q_min, self.q_max
        # np.minimum(np.maximum()) is np.clip for these arrays, without its per-call overhead (the
        # hot path: several clips per tick); likewise sqrt(x . x) is what np.linalg.norm computes
        q = np.minimum(np.maximum(np.asarray(q0, float), q_min), q_max)
        w, w_col, eye6 = self._weights(rot_weight, damping)
        best = (np.inf, q, np.inf, np.inf)
        pos_err = rot_err = np.inf
        it = 0
        err = np.empty(6)
        for it in range(1, max_iters + 1):
            # one pass computes joint placements and Jacobians; the frame is updated from them
            pin.computeJointJacobians(model, data, q)
            oMtcp = pin.updateFramePlacement(model, data, fid)
            # error in the world frame at the TCP (LOCAL_WORLD_ALIGNED)
            dp = p_des - oMtcp.translation
            dr = pin.log3(R_des @ oMtcp.rotation.T)
            pos_err, rot_err = math.sqrt(dp.dot(dp)), math.sqrt(dr.dot(dr))
            if pos_err < eps_pos and rot_err < eps_rot:
                return IKResult(q, True, pos_err, rot_err, it)
            score = pos_err + 0.05 * rot_err
            if score < best[0]:
                best = (score, q, pos_err, rot_err)  # q is never modified in place: no copy needed
            J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
            err[:3] = dp
            err[3:] = dr
            err *= w
            Jw = J * w_col
            dq = Jw.T @ _solve(Jw @ Jw.T + eye6, err)
            q = np.minimum(np.maximum(q + step * dq, q_min), q_max)
        _, q_best, pos_err, rot_err = best
        return IKResult(q_best, False, pos_err, rot_err, it)

    def _weights(self, rot_weight: float, damping: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(task weights [6], the same as a column [6, 1], damping * I [6, 6]), kept per setting."""
        key = (rot_weight, damping)
        got = self._weight_cache.get(key)
        if got is None:
            w = np.array([1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight])
            got = self._weight_cache[key] = (w, w[:, None].copy(), damping * np.eye(6))
            for a in got:
                a.setflags(write=False)
        return got


try:
    # np.linalg.solve for a square matrix and a vector is this LAPACK gufunc (dgesv) wrapped in
    # input checks and an errstate context that cost ~4x the 6x6 solve itself. The damped matrix
    # J J^T + damping I is symmetric positive definite, so the singular-matrix check it skips cannot
    # trigger. Same routine, same bits (tested against np.linalg.solve); the public function is the
    # fallback if a NumPy release moves it.
    from numpy.linalg import _umath_linalg

    def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return _umath_linalg.solve1(a, b, signature="dd->d")

    _solve(np.eye(2), np.ones(2))
except Exception:  # pragma: no cover - depends on the NumPy build
    _solve = np.linalg.solve


def arm_kinematics(profile) -> ArmKinematics:
    """The profile's arm model (``robot.kinematics`` with its ``robot.tcp_frame``). A file that is not
    a usable MJCF arm, or a frame it lacks, is a :class:`~vias.runtime.config.ProfileError` naming
    both fields, not a traceback from Pinocchio or MuJoCo."""
    from .config import ProfileError

    path = profile.resolve(profile.robot.kinematics)
    try:
        return ArmKinematics(path, profile.robot.tcp_frame)
    except (ValueError, RuntimeError) as e:  # MuJoCo raises ValueError, Pinocchio's parser RuntimeError
        raise ProfileError(f"{profile.path or profile.name}: fields 'robot.kinematics' ({path}) and 'robot.tcp_frame' "
                           f"({profile.robot.tcp_frame!r}) do not make an arm model: {' '.join(str(e).split())}") from None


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
