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
