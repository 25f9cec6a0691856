"""Damped least-squares IK: convergence on reachable targets, honest failure on unreachable ones."""

import numpy as np
import pinocchio as pin
import pytest

from vias.runtime.cell import NedCell
from vias.runtime.config import load_profile
from vias.runtime.kinematics import ArmKinematics


def kin():
    p = load_profile("ned_sim")
    return ArmKinematics(p.resolve(p.robot.kinematics), p.robot.tcp_frame)


def test_warm_started_ik_converges_on_reachable_targets():
    """Targets are FK of configurations near a random start, so each is reachable by construction."""
    k = kin()
    rng = np.random.default_rng(0)
    n, ok = 300, 0
    failures = []
    for i in range(n):
        q0 = rng.uniform(k.q_min * 0.8, k.q_max * 0.8)
        q_goal = np.clip(q0 + rng.normal(0, 0.05, 6), k.q_min, k.q_max)
        res = k.solve(k.fk(q_goal), q0, max_iters=60, eps_pos=1e-4, eps_rot=1e-3)
        if res.success:
            ok += 1
            oMtcp = k.fk(res.q)
            assert np.linalg.norm(oMtcp.translation - k.fk(q_goal).translation) < 1e-4
            assert np.all(res.q >= k.q_min) and np.all(res.q <= k.q_max)
        else:
            failures.append((i, res.pos_err))
    assert ok / n >= 0.99, f"converged on {ok}/{n}; first failures {failures[:5]}"


def test_unreachable_target_reports_failure_with_residual():
    k = kin()
    q0 = np.zeros(6)
    far = pin.SE3(np.eye(3), np.array([1.5, 0.0, 0.2]))  # beyond the ~0.5 m reach
    res = k.solve(far, q0, max_iters=60)
    assert not res.success
    assert res.pos_err > 0.5
    assert np.all(res.q >= k.q_min) and np.all(res.q <= k.q_max)


def test_home_pose_is_gripper_down():
    cell = NedCell(load_profile("ned_sim"))
    p, R = cell.kin.tcp_pose(cell.q_home)
    np.testing.assert_allclose(p, [0.25, 0.0, 0.08], atol=1e-5)
    assert cell.ctrl.gravity_angle_of(R) < 1e-3


def test_the_heading_is_the_finger_travel_axis_pointing_radially():
    """The controller reads the approach and heading axes off the model. The heading was a tie at the
    neutral pose settled by round-off (a review flipped it with re-written quaternions of the same
    pose, turning home's joint_6 by pi/2 and the fingers by 90 degrees). Pinned: approach tool +x,
    heading tool y (the finger-travel axis), radial at home, joint_6 near +pi/2."""
    cell = NedCell(load_profile("ned_sim"))
    np.testing.assert_array_equal(cell.ctrl.approach_axis, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(cell.ctrl.heading_axis, [0.0, 1.0, 0.0])
    _, R = cell.kin.tcp_pose(cell.q_home)
    np.testing.assert_allclose(R[:, 1], [1.0, 0.0, 0.0], atol=1e-3)  # fingers travel along world x at y = 0: radial
    assert abs(cell.q_home[5] - np.pi / 2) < 0.01


def test_fast_tcp_rotation_equals_the_reference_construction():
    from vias.runtime.kinematics import tcp_down_rotation

    cell = NedCell(load_profile("ned_sim"))
    c = cell.ctrl
    for yaw in np.linspace(-3, 3, 13):
        p = np.array([np.cos(yaw), np.sin(yaw), 0.1]) * 0.25
        R = c.tcp_rotation_for(p)
        np.testing.assert_allclose(R, tcp_down_rotation(float(np.arctan2(p[1], p[0])), c.approach_axis, c.heading_axis), atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        # independently of both constructions: approach axis straight down, heading radial at yaw
        np.testing.assert_allclose(R @ c.approach_axis, [0.0, 0.0, -1.0], atol=1e-12)
        np.testing.assert_allclose(R @ c.heading_axis, [np.cos(yaw), np.sin(yaw), 0.0], atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R @ c.approach_axis, [0, 0, -1], atol=1e-12)  # gripper points down


def test_hot_path_linear_solve_is_numpy_solve_bit_for_bit():
    """IK's 6x6 solve skips np.linalg.solve's wrapper; the answers must be the same bits."""
    from vias.runtime.kinematics import _solve

    rng = np.random.default_rng(0)
    for _ in range(200):
        J = rng.normal(size=(6, 6)) * rng.uniform(0.01, 1.0)
        A = J @ J.T + 1e-4 * np.eye(6)
        b = rng.normal(size=6)
        np.testing.assert_array_equal(_solve(A, b), np.linalg.solve(A, b))


def test_gravity_angle_is_the_angle_between_approach_axis_and_gravity():
    """The hot path reads one entry of the rotation; check it against the full vector formula."""
    cell = NedCell(load_profile("ned_sim"))
    c, k = cell.ctrl, cell.kin
    rng = np.random.default_rng(1)
    for _ in range(50):
        R = k.fk(rng.uniform(k.q_min * 0.8, k.q_max * 0.8)).rotation
        v = R @ c.approach_axis
        assert c.gravity_angle_of(R) == float(np.arccos(np.clip(-v[2], -1.0, 1.0)))


def test_ik_result_and_pose_cache_do_not_alias_caller_arrays():
    k = kin()
    q0 = np.array([0.1, -0.3, -0.5, 0.0, -0.6, 0.0])
    p, R = k.tcp_pose(q0)
    p[:] = 0.0  # the caller's copy: the cache must still answer the true pose
    np.testing.assert_array_equal(k.tcp_pose(q0)[0], k.fk(q0).translation)
    q1 = q0.copy()
    q1[0] += 1e-3  # another configuration (by one bit would do): not served from the cache
    assert not np.array_equal(k.tcp_pose(q1)[0], k.tcp_pose(q0)[0])
    res = k.solve(k.fk(q1), q0)
    assert res.success
    np.testing.assert_array_equal(q0, [0.1, -0.3, -0.5, 0.0, -0.6, 0.0])  # the warm start is not modified


def test_failed_ik_returns_the_best_iterate_with_its_true_residual():
    """On failure the solver returns the best configuration it visited (position error + 0.05 x
    rotation error): the residual it reports must be that configuration's own, and a longer run
    can only return a configuration at least as good."""
    k = kin()
    far = pin.SE3(np.eye(3), np.array([0.6, 0.2, 0.3]))  # beyond the reach: never converges
    q0 = np.array([0.3, -0.2, -0.4, 0.1, -0.5, 0.2])
    scores = []
    for n in (1, 2, 3, 5, 8, 13, 30):
        res = k.solve(far, q0, max_iters=n)
        assert not res.success and res.iters == n
        oM = k.fk(res.q)
        pos = float(np.linalg.norm(far.translation - oM.translation))
        rot = float(np.linalg.norm(pin.log3(far.rotation @ oM.rotation.T)))
        assert res.pos_err == pytest.approx(pos, abs=1e-12) and res.rot_err == pytest.approx(rot, abs=1e-12)
        scores.append(res.pos_err + 0.05 * res.rot_err)
    assert all(b <= a for a, b in zip(scores, scores[1:])), scores
    assert scores[-1] < scores[0]  # the iterations did improve on the warm start
