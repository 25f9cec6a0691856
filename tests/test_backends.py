"""Backend seam: lifecycle, features while disconnected, clipping, registry, lazy driver imports."""

import subprocess
import sys

import numpy as np
import pytest

from vias.runtime.backends import BackendError, JointCommand, available, make_backend
from vias.runtime.config import load_profile


@pytest.fixture(params=["mujoco", "mirror_mock"])
def backend(request):
    import dataclasses

    prof = load_profile("ned_sim")
    prof = dataclasses.replace(prof, backend=dataclasses.replace(prof.backend, type=request.param))
    return make_backend(prof)


def test_registry_lists_sim_backends():
    assert {"mujoco", "mirror_mock"} <= set(available())
    import dataclasses

    prof = load_profile("ned_sim")
    with pytest.raises(BackendError, match="unknown backend type 'nope'"):
        make_backend(dataclasses.replace(prof, backend=dataclasses.replace(prof.backend, type="nope")))


def test_features_readable_while_disconnected(backend):
    assert not backend.is_connected
    assert backend.observation_features["joint_pos"].shape == (6,)
    assert backend.action_features["joint_pos"].unit == "rad"
    with pytest.raises(BackendError, match="not connected"):
        backend.read(0.0, 0.04)


def test_lifecycle_and_write_returns_clipped_command(backend):
    backend.connect()
    with pytest.raises(BackendError, match="not active"):
        backend.read(0.0, 0.04)
    backend.activate(0)
    s = backend.read(0.0, 0.04)
    assert s.joint_pos.shape == (6,) and np.all(np.isfinite(s.joint_pos))
    wild = JointCommand(np.array([10.0, -10.0, 0.1, 0.0, 0.0, 0.0]), 0.5)
    applied = backend.write(0.0, 0.04, wild)
    lo, hi = backend.arm_range[:, 0], backend.arm_range[:, 1]
    assert applied.joint_pos[0] == pytest.approx(hi[0]) and applied.joint_pos[1] == pytest.approx(lo[1])
    assert applied.joint_pos[2] == pytest.approx(0.1)
    assert applied.gripper == pytest.approx(0.02)
    backend.disconnect()
    assert not backend.is_connected and not backend.is_active


def test_mirror_mock_mirrors_commands():
    import dataclasses

    prof = load_profile("ned_sim")
    b = make_backend(dataclasses.replace(prof, backend=dataclasses.replace(prof.backend, type="mirror_mock")))
    b.connect()
    b.activate(0)
    q = np.array([0.1, -0.2, 0.3, 0.0, -0.5, 0.2])
    b.write(0.0, 0.04, JointCommand(q, 0.01))
    s = b.read(0.04, 0.04)
    np.testing.assert_array_equal(s.joint_pos, q)
    np.testing.assert_allclose(s.joint_vel, q / 0.04)
    assert s.gripper == 0.01


def test_twin_tracks_a_position_command():
    b = make_backend(load_profile("ned_sim"))
    b.connect()
    b.activate(0)
    q = np.array([0.2, -0.3, -0.4, 0.1, -0.6, 0.3])
    for k in range(50):  # 2 s
        b.write(k * 0.04, 0.04, JointCommand(q, 0.02))
    s = b.read(2.0, 0.04)
    assert np.max(np.abs(s.joint_pos - q)) < 0.02  # position servo with gravity sag of a few mrad


def test_sim_backends_do_not_import_hardware_libraries():
    code = (
        "import sys, vias.runtime.loop, vias.runtime.tasks.env\n"
        "from vias.runtime.backends import make_backend\n"
        "from vias.runtime.config import load_profile\n"
        "b = make_backend(load_profile('ned_sim')); b.connect(); b.activate(0)\n"
        "bad = [m for m in ('can',) if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
