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


def _twin(**options):
    import dataclasses

    prof = load_profile("ned_sim")
    return make_backend(dataclasses.replace(prof, backend=dataclasses.replace(prof.backend, options=options)))


def test_twin_read_delay_hands_out_the_reading_from_before_the_last_writes():
    """``read_delay_ticks = N``: each reading is the fresh reading taken N writes earlier (the
    latency of a bus whose drives sample at SYNC is N = 1); 0 is the fresh twin, bit for bit."""
    fresh, late1, late2 = _twin(), _twin(read_delay_ticks=1), _twin(read_delay_ticks=2)
    for b in (fresh, late1, late2):
        b.connect()
        b.activate(0)
    q0 = fresh.read(0.0, 0.04).joint_pos
    readings = [fresh.read(0.0, 0.04)]
    got1, got2 = [late1.read(0.0, 0.04)], [late2.read(0.0, 0.04)]
    for k in range(6):
        cmd = JointCommand(q0 + 0.05 * (k + 1), 0.01)
        t = 0.04 * (k + 1)
        for b, out in ((fresh, readings), (late1, got1), (late2, got2)):
            b.write(t - 0.04, 0.04, cmd)
            out.append(b.read(t, 0.04))
    for k in range(1, 7):
        np.testing.assert_array_equal(got1[k].joint_pos, readings[k - 1].joint_pos)
        np.testing.assert_array_equal(got1[k].objects["block"], readings[k - 1].objects["block"])
        np.testing.assert_array_equal(got2[k].joint_pos, readings[max(0, k - 2)].joint_pos)
        assert got1[k].t == readings[k].t  # stamped with the time it was asked for
    assert not np.array_equal(readings[6].joint_pos, readings[5].joint_pos)  # the arm did move
    late1.set_scene(q0, 0.01, np.array([0.25, 0.0, 0.0125]), np.array([0.2, 0.1, 0.0005]))
    np.testing.assert_array_equal(late1.read(0.3, 0.04).joint_pos, q0)  # a reset hands out no older reading


def test_twin_options_are_checked():
    from vias.runtime.config import ProfileError

    with pytest.raises(ProfileError, match=r"'backend.options.read_delay_ticks' must be >= 0, got -1"):
        _twin(read_delay_ticks=-1)
    with pytest.raises(ProfileError, match=r"unknown field 'backend.options.delay'"):
        _twin(delay=1)


@pytest.mark.parametrize("kind, name, renamed", [("site", "place_point", 'name="place_point"'),
                                                 ("body", "block", 'name="block"'),
                                                 ("actuator", "act_joint_3", 'name="act_joint_3"')])
def test_a_scene_without_an_element_the_twin_needs_is_one_error_naming_it(tmp_path, kind, name, renamed):
    """mj_name2id's -1 for a missing name indexed the last element: a scene whose place_point site
    was renamed made set_scene move the TCP site, with no error."""
    import dataclasses
    import shutil

    prof = load_profile("ned_sim")
    src = prof.resolve(prof.robot.scene)
    shutil.copytree(src.parent, tmp_path / "ned")
    scene = tmp_path / "ned" / src.name
    files = [p for p in (tmp_path / "ned").glob("*.xml") if renamed in p.read_text()]
    assert files, f"no file of the scene names {renamed}"
    for p in files:
        p.write_text(p.read_text().replace(renamed, renamed[:-1] + '_x"'))
    prof = dataclasses.replace(prof, robot=dataclasses.replace(prof.robot, scene=str(scene)))
    b = make_backend(prof)
    with pytest.raises(BackendError, match=rf"robot.scene .*: no {kind} named '{name}', which the twin needs"):
        b.connect()
