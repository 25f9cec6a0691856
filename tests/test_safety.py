"""Safety layer: NaN actions, IK failures and limit violations hold the arm and log a fault."""

import dataclasses

import numpy as np
import pytest

from vias.runtime.cell import NedCell
from vias.runtime.config import load_profile
from vias.runtime.safety import check_setpoint, validate_action


def mock_cell(**limits):
    p = load_profile("ned_sim")
    p = dataclasses.replace(p, backend=dataclasses.replace(p.backend, type="mirror_mock"))
    if limits:
        p = dataclasses.replace(p, limits=dataclasses.replace(p.limits, **limits))
    cell = NedCell(p)
    cell.open(0)
    cell.reset("grab", np.random.default_rng(0))
    return cell


@pytest.mark.parametrize("bad", [[np.nan, 0, 0, 0], [0, np.inf, 0, 1], [0, 0, -np.inf, 0]])
def test_nan_action_holds_and_records_fault(bad):
    cell = mock_cell()
    q_before = cell.state.joint_pos.copy()
    r = cell.step(np.array(bad))
    assert [f.kind for f in r.tick.faults] == ["nan_action"]
    np.testing.assert_allclose(r.state.joint_pos, q_before, atol=1e-12)  # at rest, a hold stays put
    r2 = cell.step(np.array([0.5, 0, 0, 0]))  # the loop carries on
    assert r2.tick.faults == [] and np.linalg.norm(r2.state.joint_pos - q_before) > 0


def test_wrong_action_shape_is_a_fault_not_a_crash():
    cell = mock_cell()
    r = cell.step(np.zeros(3))
    assert r.tick.faults[0].kind == "bad_action_shape"


def test_ik_failure_holds_and_records_residual():
    # a workspace far larger than the arm lets the target leave the reachable set
    cell = mock_cell(workspace_min=[-2.0, -2.0, -1.0], workspace_max=[2.0, 2.0, 2.0], ee_step=0.5)
    kinds = []
    for _ in range(6):
        r = cell.step(np.array([1.0, 0, 0, 0]))
        kinds += [f.kind for f in r.tick.faults]
        assert np.all(np.isfinite(r.state.joint_pos))
    assert "ik_failure" in kinds
    ev = next(e for e in cell.ctrl.faults.events if e.kind == "ik_failure")
    assert "residual" in ev.detail and "mm" in ev.detail


def test_on_an_ik_failure_the_arm_holds_and_the_gripper_follows_the_action():
    """README, Safety: only the arm's target was unreachable, so the gripper keeps following a[3]
    (the training envs share this controller, so the shipped policies were trained with it)."""
    cell = mock_cell(workspace_min=[-2.0, -2.0, -1.0], workspace_max=[2.0, 2.0, 2.0], ee_step=0.5)
    closed, g_step = cell.ctrl.gripper_closed, cell.profile.limits.gripper_speed * cell.ctrl.ctrl_dt
    moved_while_failed = 0
    for _ in range(12):
        g_before = cell.ctrl._gripper_cmd
        r = cell.step(np.array([1.0, 0, 0, 1.0]))  # far out, and close the gripper
        if "ik_failure" in [f.kind for f in r.tick.faults]:
            assert r.tick.command.gripper == pytest.approx(g_before + np.clip(closed - g_before, -g_step, g_step))
            moved_while_failed += r.tick.command.gripper != g_before
    assert moved_while_failed >= 1


def test_workspace_clamp_keeps_target_in_box():
    cell = mock_cell()
    for _ in range(40):
        r = cell.step(np.array([0.0, 0.0, -1.0, 0.0]))  # push down into the table
        assert r.tick.tcp_target[2] >= cell.ctrl.ws_min[2] - 1e-12
    assert r.tick.workspace_clamped


def test_setpoint_checks():
    lo, hi, v = -np.ones(6), np.ones(6), np.full(6, 1.0)
    q = np.zeros(6)
    assert check_setpoint(q, q, 0.04, lo, hi, v) == (None, "")
    kind, detail = check_setpoint(np.array([1.5, 0, 0, 0, 0, 0]), q, 0.04, lo, hi, v)
    assert kind == "joint_limit" and "joint_1" in detail
    kind, detail = check_setpoint(np.array([0, 0.1, 0, 0, 0, 0]), q, 0.04, lo, hi, v)
    assert kind == "velocity_limit" and "joint_2" in detail
    kind, _ = check_setpoint(np.full(6, np.nan), q, 0.04, lo, hi, v)
    assert kind == "trajectory"
    a, kind, _ = validate_action(np.array([3.0, -3.0, 0.2, 0.0]), 4)
    assert kind is None
    np.testing.assert_array_equal(a, [1.0, -1.0, 0.2, 0.0])


def test_action_semantics_tcp_displacement_and_gripper_rate():
    """a[0:3] moves the TCP target by a * ee_step from the measured TCP; a[3] > 0 closes the gripper
    at the profile's rate limit, a[3] <= 0 opens it the same way."""
    cell = mock_cell()
    lim, dt = cell.profile.limits, cell.ctrl.ctrl_dt
    g_step = lim.gripper_speed * dt
    a = np.array([0.5, -0.25, 0.75, 1.0])
    grip = [cell.ctrl._gripper_cmd]
    for _ in range(3):
        tcp_now = cell.kin.tcp_position(cell.state.joint_pos)
        r = cell.step(a)
        assert not r.tick.workspace_clamped
        np.testing.assert_allclose(r.tick.tcp_target, tcp_now + a[:3] * lim.ee_step, rtol=0, atol=1e-15)
        grip.append(r.tick.command.gripper)
    # closing, one rate step a tick, stopping at closed
    expected = [max(grip[0] - k * g_step, cell.ctrl.gripper_closed) for k in range(4)]
    np.testing.assert_allclose(grip, expected, rtol=0, atol=1e-15)
    assert grip[1] < grip[0] and grip[-1] == cell.ctrl.gripper_closed
    r = cell.step(np.array([0.0, 0.0, 0.0, -0.2]))
    assert r.tick.command.gripper == pytest.approx(grip[-1] + g_step)  # a[3] <= 0: back toward open


def test_a_setpoint_over_the_velocity_limit_is_not_sent_and_the_arm_holds():
    """The last check before the backend: a set-point faster than the safety layer's velocity limit
    (here the limit is cut below what the trajectory generator was built with) is not sent; the last
    set-point is repeated, tick after tick, however often the policy asks to move."""
    cell = mock_cell()
    cell.ctrl.v_max = cell.ctrl.v_max * 1e-3
    q_sent = np.array(cell.ctrl.tg.q)
    for _ in range(4):
        r = cell.step(np.array([1.0, 0.0, 0.0, 0.0]))
        assert [f.kind for f in r.tick.faults] == ["velocity_limit"]
        np.testing.assert_array_equal(r.tick.command.joint_pos, q_sent)  # it moved 5-61 mrad before the fix
        np.testing.assert_array_equal(r.state.joint_pos, q_sent)  # the mirror mock applies exactly that
    cell.ctrl.v_max = cell.ctrl.v_max * 1e3
    r = cell.step(np.array([1.0, 0.0, 0.0, 0.0]))  # limits restored: it moves again, from rest
    assert r.tick.faults == [] and np.abs(r.tick.command.joint_pos - q_sent).max() > 0


class _RefusingRuckig:
    def update(self, inp, out):
        import ruckig

        raise ruckig.RuckigError("stubbed refusal")


@pytest.mark.parametrize("path", ["hold_tick", "nan_action", "policy_tick"])
def test_a_ruckig_refusal_is_a_fault_on_every_path(path):
    """Holds (the hand-over ticks, a NaN action) go through the same set-point checks as a policy
    tick: a Ruckig refusal there is recorded too, and the arm stays on the last set-point."""
    cell = mock_cell()
    q_sent = np.array(cell.ctrl.tg.q)
    cell.ctrl.tg.otg = _RefusingRuckig()
    r = cell.hold() if path == "hold_tick" else cell.step(np.array([np.nan, 0, 0, 0] if path == "nan_action" else [0.5, 0, 0, 0]))
    assert "trajectory" in [f.kind for f in r.tick.faults]
    np.testing.assert_array_equal(r.tick.command.joint_pos, q_sent)


def _moving_mock_cell(ticks=8):
    cell = mock_cell()
    for _ in range(ticks):
        cell.step(np.array([1.0, 0.0, 0.0, 0.0]))
    assert np.abs(cell.ctrl.tg.qd).max() > 0.05
    return cell


def test_a_ruckig_refusal_while_moving_is_followed_by_a_smooth_stop():
    """Refused while moving at speed: the stop is planned from the state last sent (the arm used to
    stop dead in one tick, 0.66 rad/s to 0 in 40 ms, recorded only as "trajectory")."""
    cell = _moving_mock_cell()
    q_sent, qd_sent = np.array(cell.ctrl.tg.q), np.array(cell.ctrl.tg.qd)
    real = cell.ctrl.tg.otg

    class RefuseOnce:  # refuses the motion, plans the stop
        calls = 0

        def update(self, inp, out):
            RefuseOnce.calls += 1
            return _RefusingRuckig().update(inp, out) if RefuseOnce.calls == 1 else real.update(inp, out)

    cell.ctrl.tg.otg = RefuseOnce()
    r = cell.step(np.array([1.0, 0.0, 0.0, 0.0]))
    assert [f.kind for f in r.tick.faults] == ["trajectory"]
    dt, a_max = cell.ctrl.ctrl_dt, np.array(cell.profile.limits.joint_acc)
    assert np.all(np.abs(r.tick.traj.qd - qd_sent) <= a_max * dt * (1 + 1e-6))  # decelerating within the limit
    assert np.abs(r.tick.command.joint_pos - q_sent).max() > 0  # still moving, slower: not a dead stop


def test_a_ruckig_refusal_while_moving_with_no_stop_possible_is_a_dead_stop_fault():
    cell = _moving_mock_cell()
    q_sent = np.array(cell.ctrl.tg.q)
    cell.ctrl.tg.otg = _RefusingRuckig()  # the stop is refused too
    r = cell.step(np.array([1.0, 0.0, 0.0, 0.0]))
    assert [f.kind for f in r.tick.faults] == ["trajectory", "dead_stop"]
    np.testing.assert_array_equal(r.tick.command.joint_pos, q_sent)


@pytest.mark.parametrize("acc, over", [(5.0, "over the jerk limit"), (0.5, "not a planned stop")])
def test_a_refusal_at_zero_velocity_while_accelerating_is_a_dead_stop_fault(acc, over):
    """At a reversal point the set-point is at rest in velocity but still accelerating: halting
    there in one tick is not a planned stop, and it was not reported when only the velocity was
    looked at. It breaks the jerk limit (60 rad/s^3) when a / dt does: 5 / 0.04 does, 0.5 / 0.04
    does not."""
    cell = mock_cell()
    tg = cell.ctrl.tg
    q = np.array(tg.q)
    tg.restore(q, np.zeros_like(q), np.full_like(q, acc))
    tg.otg = _RefusingRuckig()
    r = cell.step(np.array([1.0, 0.0, 0.0, 0.0]))
    assert [f.kind for f in r.tick.faults] == ["trajectory", "dead_stop"]
    assert r.tick.faults[-1].detail.endswith(f"halted from 0.000 rad/s and {acc:.3f} rad/s^2 in one tick, {over}")
    np.testing.assert_array_equal(r.tick.command.joint_pos, q)
    assert np.all(r.tick.traj.qdd == 0)


def test_a_rejected_setpoint_while_moving_is_followed_by_a_smooth_stop():
    """Moving at speed when a set-point is rejected: the stop is planned from the state last sent,
    so the command keeps within the acceleration limit instead of stopping dead in one tick."""
    cell = mock_cell()
    for _ in range(8):  # get moving
        cell.step(np.array([1.0, 0.0, 0.0, 0.0]))
    q_sent, qd_sent = np.array(cell.ctrl.tg.q), np.array(cell.ctrl.tg.qd)
    assert np.abs(qd_sent).max() > 0.05
    v_max = cell.ctrl.v_max.copy()
    cell.ctrl.v_max = np.abs(qd_sent) * 1.001 + 1e-6  # the next, faster set-point breaks the limit
    r = cell.step(np.array([1.0, 0.0, 0.0, 0.0]))
    cell.ctrl.v_max = v_max
    kinds = [f.kind for f in r.tick.faults]
    assert kinds == ["velocity_limit"], kinds
    dt, a_max = cell.ctrl.ctrl_dt, np.array(cell.profile.limits.joint_acc)
    v_new = (r.tick.command.joint_pos - q_sent) / dt
    assert np.all(np.abs(r.tick.traj.qd - qd_sent) <= a_max * dt * (1 + 1e-6))  # decelerating within the limit
    assert np.abs(v_new).max() > 0  # not a dead stop: still moving, slower


def test_a_refused_stop_after_a_limit_fault_is_recorded_and_the_setpoint_repeated():
    cell = mock_cell()
    for _ in range(3):
        cell.step(np.array([1.0, 0.0, 0.0, 0.0]))
    q_sent = np.array(cell.ctrl.tg.q)
    speed = float(np.abs(cell.ctrl.tg.qd).max())
    assert speed > 0.01
    cell.ctrl.v_max = cell.ctrl.v_max * 1e-3  # the next set-point breaks the limit
    real = cell.ctrl.tg.otg

    class ThenRefuse:  # plans the (rejected) set-point, then refuses the stop
        calls = 0

        def update(self, inp, out):
            ThenRefuse.calls += 1
            if ThenRefuse.calls == 1:
                return real.update(inp, out)
            return _RefusingRuckig().update(inp, out)

    cell.ctrl.tg.otg = ThenRefuse()
    r = cell.step(np.array([1.0, 0.0, 0.0, 0.0]))
    # moving when it stops dead: the broken acceleration limit is on record too, with the speed
    assert [f.kind for f in r.tick.faults] == ["velocity_limit", "trajectory", "dead_stop"]
    assert f"halted from {speed:.3f} rad/s" in r.tick.faults[-1].detail
    np.testing.assert_array_equal(r.tick.command.joint_pos, q_sent)
    assert np.all(r.tick.traj.qd == 0)


def test_what_is_commanded_stays_in_the_workspace_box_on_every_side():
    """The clamp bounds what the arm is sent, not only the logged target: pushed against each face
    of the box (and into its corners) for many ticks, the TCP of the IK solution handed to Ruckig
    stays in the box to the IK's tolerance, and so does the TCP of the commanded set-points, by
    forward kinematics. The set-points themselves are not checked against the box (README): on the
    joint-space path between two IK goals they can bow out of it, measured up to 0.23 mm against a
    face and 5.6 mm into a corner, so inside a move they get 1 mm and 1 cm; at rest, 0.5 mm."""
    cell = mock_cell()
    lo, hi = cell.ctrl.ws_min, cell.ctrl.ws_max
    fk = cell.kin.tcp_position

    def outside(p):  # > 0: this far outside the box [m]
        return max(float(np.max(lo - p)), float(np.max(p - hi)))

    faces = [s * np.eye(3)[i] for i in range(3) for s in (1.0, -1.0)]
    corners = [np.array([sx, sy, sz]) for sx in (1.0, -1.0) for sy in (1.0, -1.0) for sz in (1.0, -1.0)]
    for push in faces + corners:
        cell.reset("grab", np.random.default_rng(0))
        on_path_tol = 1e-3 if np.count_nonzero(push) == 1 else 1e-2
        for _ in range(80):
            r = cell.step(np.r_[push, 0.0])
            assert r.tick.faults == [] and r.tick.ik.success, push
            assert outside(fk(r.tick.ik.q)) < 5e-4, (push, fk(r.tick.ik.q))  # the goal IK was given
            assert outside(fk(r.tick.command.joint_pos)) < on_path_tol, (push, fk(r.tick.command.joint_pos))
        p = fk(r.tick.command.joint_pos)
        assert r.tick.workspace_clamped and r.tick.traj.duration == 0.0, push  # at rest, still pushing out
        assert outside(p) < 5e-4, (push, p)
        # not vacuous: the arm did get to every face it was pushed against
        bound = np.where(push > 0, hi, lo)
        np.testing.assert_allclose(p[push != 0], bound[push != 0], atol=1e-3, err_msg=str(push))


@pytest.mark.parametrize("bad", [["1", "0", "0", "1"], np.array([0, 0, 0, 1j]), [0, 0, [0], 0]],
                         ids=["strings", "complex", "ragged"])
def test_an_action_that_is_not_real_numbers_is_held_not_cast_or_raised(bad):
    """A ragged list raised out of the loop; strings were cast to numbers; a complex value lost its
    imaginary part, turning "close" into "open" (a review, 18 Dec)."""
    a, kind, detail = validate_action(bad, 4)
    assert a is None and kind == "bad_action_shape" and "real numbers" in detail
    cell = mock_cell()
    r = cell.step(bad)
    assert [f.kind for f in r.tick.faults] == ["bad_action_shape"]
    assert np.all(np.isfinite(r.tick.command.joint_pos))


@pytest.mark.parametrize("joint, gripper", [(np.nan, 0.0), (0.0, np.nan), (np.inf, 0.0)])
def test_a_start_state_that_is_not_finite_is_refused(joint, gripper):
    """A NaN measured start passed every check (NaN compares false), and every later set-point,
    refused as non-finite, fell back to a dead stop at that same start: NaN was sent every tick."""
    from vias.runtime.backends import BackendError, JointCommand, RobotState
    from vias.runtime.controller import ArmController

    p = load_profile("ned_sim")
    ctrl = ArmController(p)
    q = np.array([0.0, -0.35, 0.3, 0.0, -0.65, 0.0])
    q[2] = joint if np.isnan(joint) or np.isinf(joint) else q[2]
    state = RobotState(t=0.0, joint_pos=q, joint_vel=np.zeros(6), gripper=gripper,
                       objects={"block": np.zeros(3), "place_point": np.zeros(3)})
    with pytest.raises(BackendError, match="the start state is not finite"):
        ctrl.reset(state)
    with pytest.raises(BackendError, match="set-point joints"):
        ctrl.reset(dataclasses.replace(state, joint_pos=np.zeros(6), gripper=0.0), setpoint=JointCommand(q, gripper))


def test_the_twin_refuses_a_command_that_is_not_finite():
    """Clipping passed NaN through to MuJoCo, which reset its state and wrote MUJOCO_LOG.TXT."""
    from vias.runtime.backends import BackendError, JointCommand, make_backend

    b = make_backend(load_profile("ned_sim"))
    b.connect()
    b.activate(0)
    try:
        s = b.read(0.0, 0.04)
        for q, g in ((np.array([0, 0, np.nan, 0, 0, 0.0]), 0.0), (s.joint_pos, np.nan)):
            with pytest.raises(BackendError, match="not finite"):
                b.write(0.0, 0.04, JointCommand(q, g))
        np.testing.assert_array_equal(b.read(0.0, 0.04).joint_pos, s.joint_pos)
    finally:
        b.disconnect()
