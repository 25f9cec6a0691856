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
