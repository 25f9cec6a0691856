"""Ruckig online trajectories: invariants on randomized targets (fixed seed)."""

import numpy as np

from vias.runtime.trajectory import JointTrajectoryGenerator


def test_random_targets_respect_limits_and_arrive_at_rest():
    rng = np.random.default_rng(0)
    dt = 0.04
    v = np.array([1.1, 1.1, 1.0, 1.0, 1.0, 1.0])
    a = np.array([6.0, 6, 6, 8, 8, 8])
    j = np.array([60.0, 60, 60, 80, 80, 80])
    tg = JointTrajectoryGenerator(dt, v, a, j)
    for trial in range(20):
        q0 = rng.uniform(-1, 1, 6)
        target = rng.uniform(-1, 1, 6)
        tg.reset(q0)
        prev = q0.copy()
        for k in range(400):
            step = tg.step(target)
            assert step.ok, (trial, q0, target)
            assert np.all(np.isfinite(step.q))
            assert np.all(np.abs(step.qd) <= v * (1 + 1e-9) + 1e-9), (trial, k)
            assert np.all(np.abs(step.qdd) <= a * (1 + 1e-9) + 1e-9), (trial, k)
            assert np.all(np.abs(step.q - prev) / dt <= v * (1 + 1e-6)), (trial, k)
            prev = step.q
            if step.duration == 0.0:
                break
        np.testing.assert_allclose(step.q, target, atol=1e-9, err_msg=f"trial {trial}")
        np.testing.assert_allclose(step.qd, 0.0, atol=1e-9)


def test_sampled_path_starts_near_the_setpoint_and_ends_at_target():
    tg = JointTrajectoryGenerator(0.04, np.ones(6), np.full(6, 5.0), np.full(6, 50.0))
    tg.reset(np.zeros(6))
    target = np.full(6, 0.5)
    tg.step(target)
    path = tg.sample(10)
    assert path.shape == (10, 6)
    np.testing.assert_allclose(path[-1], target, atol=1e-9)
    np.testing.assert_allclose(path[0], tg.q, atol=1e-9)
    # after a reset or a stop the last trajectory is no longer the plan: nothing to show
    tg.stop_at(tg.q)
    assert tg.sample(10) is None
    tg.step(np.zeros(6))
    assert tg.sample(10).shape == (10, 6)
    tg.reset(np.zeros(6))
    assert tg.sample(10) is None


def test_degenerate_rest_state_from_a_long_training_run_is_handled():
    """The input on which Ruckig raised "error in step 2" during a 400k-step training run."""
    q = np.array([-0.1158379297224911, -0.4679920945912992, -0.6513956032765673, -3.102040627909625e-06, -0.4470967594368385, 1.570644280052257])
    v = [1.1, 1.1, 1, 1, 1, 1]
    tg = JointTrajectoryGenerator(0.04, np.array(v), np.array([6.0, 6, 6, 8, 8, 8]), np.array([60.0, 60, 60, 80, 80, 80]))
    tg.reset(q)
    tg.inp.current_velocity = [6.310887241768094e-30, -6.505213034913027e-19, 0, -3.683434997087787e-18, 1.690730772199028e-17, -2.872612131471107e-18]
    tg.inp.current_acceleration = [0, 0, 0, 0, -2.220446049250313e-16, 0]
    step = tg.step(q)  # hold at the current position
    assert np.all(np.isfinite(step.q))
    np.testing.assert_allclose(step.q, q, atol=1e-12)
    # whatever Ruckig made of it, the generator is usable again afterwards
    nxt = tg.step(q + 0.01)
    assert nxt.ok and np.all(np.isfinite(nxt.q))


def test_targets_within_the_joint_limits_never_carry_a_setpoint_past_them():
    """Ruckig's free build takes no position limits, so a stop from a moving state can overshoot a
    limit if that state cannot brake before it. The controller never plans such a state: every
    target is within the limits (IK clamps its solution, homing clamps its goal), Ruckig plans to
    stop at it, and the shortest stop from a planned state is no longer than the planned one. This
    pins that on the shipped profile's limits: from random starts at rest, targets at the limits
    (half the time) or inside them, each held 1-39 ticks, so that joints run into a limit at speed
    and are then sent elsewhere. No set-point may pass a limit by more than check_setpoint's
    round-off tolerance."""
    from vias.runtime.config import load_profile
    from vias.runtime.controller import ArmController

    c = ArmController(load_profile("ned_sim"))
    tg, q_min, q_max = c.tg, c.kin.q_min, c.kin.q_max
    rng = np.random.default_rng(0)
    ticks, near_and_fast, at_a_limit = 0, 0, 0
    for trial in range(300):
        tg.reset(rng.uniform(q_min, q_max))
        for _ in range(12):
            target = np.where(rng.random(6) < 0.5, q_max, q_min) if rng.random() < 0.5 else rng.uniform(q_min, q_max)
            for _ in range(int(rng.integers(1, 40))):
                step = tg.step(target)
                assert step.ok
                assert np.all(step.q <= q_max + 1e-9) and np.all(step.q >= q_min - 1e-9), (trial, step.q - q_max, q_min - step.q)
                margin = np.minimum(q_max - step.q, step.q - q_min)
                ticks += 1
                near_and_fast += bool(np.any((margin < 0.05) & (np.abs(step.qd) > 0.3)))
                at_a_limit += bool(np.any(margin < 1e-6))
    # the limits were met, and approached at speed, not avoided (measured: 68 and 42 of 72,320 ticks)
    assert ticks > 50_000 and near_and_fast > 30 and at_a_limit > 20


def test_setpoints_respect_the_jerk_limit_and_use_it():
    """The finite-difference jerk of the set-points stays within j_max: both the change of the
    commanded acceleration over a tick and the third difference of the positions (a weighted mean
    of the jerk over three ticks, so bounded by it too), on the shipped profile's limits, with
    targets changed while the arm is still moving. And the limit is what shapes the motion: the
    jerk gets to it (else the check would pass on any acceleration-limited profile)."""
    from vias.runtime.config import load_profile

    lim = load_profile("ned_sim").limits
    dt = 0.04
    v = np.array([1.1, 1.1, 1.0, 1.0, 1.0, 1.0])
    a, j = np.array(lim.joint_acc), np.array(lim.joint_jerk)
    tg = JointTrajectoryGenerator(dt, v, a, j)
    rng = np.random.default_rng(1)
    tg.reset(np.zeros(6))
    qs, qdds = [tg.q.copy()], [tg.qdd.copy()]
    for hold in (30, 7, 4, 12, 60):  # later targets arrive mid-motion
        target = rng.uniform(-1, 1, 6)
        for _ in range(hold):
            step = tg.step(target)
            assert step.ok
            qs.append(step.q.copy())
            qdds.append(step.qdd.copy())
    qs, qdds = np.array(qs), np.array(qdds)
    jerk_acc = np.abs(np.diff(qdds, axis=0)) / dt  # mean jerk over each tick
    jerk_pos = np.abs(np.diff(qs, n=3, axis=0)) / dt**3
    assert np.all(jerk_acc <= j * (1 + 1e-6) + 1e-6), jerk_acc.max(axis=0) / j
    assert np.all(jerk_pos <= j * (1 + 1e-6) + 1e-6), jerk_pos.max(axis=0) / j
    assert np.all(jerk_acc.max(axis=0) >= 0.95 * j), jerk_acc.max(axis=0) / j  # every joint at the limit
