"""Tests for the project's Niryo Ned2 model (models/ned/ned2.xml, models/ned/scene.xml).

Real MuJoCo and real Pinocchio: kinematic agreement between the two loaders and an independent FK
written here from the published table, limits, grasp physics, and camera rendering.
"""

from __future__ import annotations

import importlib.util
import math
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402
import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NED2_XML = ROOT / "models" / "ned" / "ned2.xml"
SCENE_XML = ROOT / "models" / "ned" / "scene.xml"
GENERATOR = ROOT / "tools" / "gen_ned_model.py"

ARM = [f"joint_{i}" for i in range(1, 7)]
FINGERS = ["finger_left", "finger_right"]

# The published table (/work/shared/NED2_KINEMATICS.md), typed in again here on purpose so the
# reference FK below does not share code with the generator.
PI = math.pi
TABLE = {
    # joint: (xyz, rpy, lower deg, upper deg, max vel rad/s, effort N m)
    "joint_1": ((0, 3.7961e-05, 0.1013), (0, 0, 0), -169.03, 169.03, 2.2, 10),
    "joint_2": ((0, 0, 0.065), (PI / 2, -PI / 2, 0), -119.75, 34.96, 2.2, 10),
    "joint_3": ((0.221, -0.012, 0), (0, 0, -PI / 2), -76.78, 89.96, 2.0, 7),
    "joint_4": ((0.065, 0.0325, 0), (0, PI / 2, 0), -119.75, 119.75, 2.0, 7),
    "joint_5": ((0, 0, 0.17), (PI, -PI / 2, PI), -110.01, 60.17, 2.0, 6),
    "joint_6": ((0.0197, 0.00925, 0), (0, PI / 2, 0), -144.96, 144.96, 2.0, 5),
}
TOOL = ((0, 0, 0.0215), (-PI / 2, -PI / 2, 0))
TCP_OFFSET = 0.065  # tool -> tcp along the tool's approach axis (+x), documented in models/ned/README.md

# tcp 0.15 m above the block's default position, approach axis pointing down, fingers closing along world y
HOME = np.array([-1.51844e-04, -0.0998798, -0.5499070, 0.0, -0.9210095, -1.51844e-04])
R_DOWN = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # tool axes as world columns


# ----------------------------------------------------------------------------------------------
# independent reference FK


def _rpy(r, p, y):
    """URDF: R = Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _h(xyz, rpy):
    t = np.eye(4)
    t[:3, :3] = _rpy(*rpy)
    t[:3, 3] = xyz
    return t


def _rotz(q):
    t = np.eye(4)
    c, s = np.cos(q), np.sin(q)
    t[:2, :2] = [[c, -s], [s, c]]
    return t


def reference_tool(q6):
    t = np.eye(4)
    for name, qi in zip(ARM, q6):
        xyz, rpy = TABLE[name][:2]
        t = t @ _h(xyz, rpy) @ _rotz(qi)
    return t @ _h(*TOOL)


# ----------------------------------------------------------------------------------------------
# fixtures / helpers


@pytest.fixture(scope="module")
def mj():
    model = mujoco.MjModel.from_xml_path(str(SCENE_XML))
    return model, mujoco.MjData(model)


@pytest.fixture(scope="module")
def pmodel():
    model = pin.buildModelFromMJCF(str(NED2_XML))
    return model, model.createData()


def qadr(model, names):
    return np.array([model.jnt_qposadr[model.joint(n).id] for n in names])


def dadr(model, names):
    return np.array([model.jnt_dofadr[model.joint(n).id] for n in names])


def act_ids(model, names):
    return np.array([model.actuator(f"act_{n}").id for n in names])


def site_pose(model, data, name):
    sid = model.site(name).id
    return data.site_xpos[sid].copy(), data.site_xmat[sid].reshape(3, 3).copy()


def random_q(model, rng, names):
    ids = [model.joint(n).id for n in names]
    return rng.uniform(model.jnt_range[ids, 0], model.jnt_range[ids, 1])


def solve_tcp(model, data, target_pos, target_rot, q0, iters=100):
    """Damped least squares on the tcp site Jacobian (position + orientation)."""
    qa, da = qadr(model, ARM), dadr(model, ARM)
    ids = [model.joint(n).id for n in ARM]
    lo, hi = model.jnt_range[ids, 0], model.jnt_range[ids, 1]
    sid = model.site("tcp").id
    q = np.array(q0, dtype=float)
    jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for _ in range(iters):
        data.qpos[qa] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        rot = data.site_xmat[sid].reshape(3, 3)
        e_rot = 0.5 * sum(np.cross(rot[:, i], target_rot[:, i]) for i in range(3))
        err = np.r_[target_pos - data.site_xpos[sid], e_rot]
        if np.linalg.norm(err) < 1e-10:
            break
        mujoco.mj_jacSite(model, data, jp, jr, sid)
        jac = np.r_[jp, jr][:, da]
        q = np.clip(q + jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), err), lo, hi)
    return q, float(np.linalg.norm(err))


# ----------------------------------------------------------------------------------------------
# files and names


def test_generator_output_matches_committed_files():
    spec = importlib.util.spec_from_file_location("gen_ned_model", GENERATOR)
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    assert gen.build_ned2() == NED2_XML.read_text(), "ned2.xml differs: run tools/gen_ned_model.py"
    assert gen.build_scene() == SCENE_XML.read_text(), "scene.xml differs: run tools/gen_ned_model.py"


def test_standalone_arm_loads_in_mujoco_and_pinocchio(pmodel):
    arm = mujoco.MjModel.from_xml_path(str(NED2_XML))
    assert arm.opt.timestep == pytest.approx(0.002)
    assert arm.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert arm.opt.gravity[2] == pytest.approx(-9.81)
    model, _ = pmodel
    assert list(model.names)[1:] == ARM + FINGERS
    assert model.nq == 8 and model.nv == 8
    for f in ("tool", "tcp"):
        assert model.existFrame(f)


def test_name_contract(mj):
    model, _ = mj
    for n in ARM:
        j = model.joint(n)
        assert j.type[0] == mujoco.mjtJoint.mjJNT_HINGE and j.limited[0]
        np.testing.assert_allclose(j.axis, [0, 0, 1])
        assert j.damping[0] > 0 and j.armature[0] > 0
    for n in FINGERS:
        j = model.joint(n)
        assert j.type[0] == mujoco.mjtJoint.mjJNT_SLIDE and j.limited[0]
        np.testing.assert_allclose(j.range, [0.0, 0.02])
    for n in ARM + FINGERS:
        a = model.actuator(f"act_{n}")
        assert a.trntype[0] == mujoco.mjtTrn.mjTRN_JOINT and a.trnid[0] == model.joint(n).id
        assert a.gainprm[0] > 0 and a.biasprm[1] == -a.gainprm[0]  # position servo
    for n in FINGERS:
        np.testing.assert_allclose(model.actuator(f"act_{n}").ctrlrange, [0.0, 0.02])
    for s in ("tool", "tcp", "place_point"):
        model.site(s)
    model.camera("workspace_cam")
    assert model.vis.global_.offwidth >= 320 and model.vis.global_.offheight >= 240
    blk = model.joint("block_free")
    assert blk.type[0] == mujoco.mjtJoint.mjJNT_FREE
    assert model.body("block").mass[0] == pytest.approx(0.03, rel=0.05)
    np.testing.assert_allclose(model.qpos0[blk.qposadr[0]:blk.qposadr[0] + 3], [0.25, 0.0, 0.0125])
    geom = model.geom("block_geom")
    np.testing.assert_allclose(geom.size, [0.0125] * 3)
    np.testing.assert_allclose(model.site("place_point").pos, [0.22, 0.15, 0.0005])


def test_table_top_at_zero_and_base_at_origin(mj):
    model, data = mj
    mujoco.mj_resetData(model, data)
    mujoco.mj_forward(model, data)
    gid = model.geom("table_top").id
    assert data.geom_xpos[gid][2] + model.geom_size[gid][2] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(data.xpos[model.body("base_link").id], 0.0, atol=1e-12)


# ----------------------------------------------------------------------------------------------
# kinematics


def test_pinocchio_matches_mujoco_sites(mj, pmodel):
    model, data = mj
    pm, pd = pmodel
    names = ARM + FINGERS
    mj_adr = qadr(model, names)
    pin_adr = np.array([pm.idx_qs[pm.getJointId(n)] for n in names])
    frames = {s: pm.getFrameId(s) for s in ("tool", "tcp")}
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(250):
        q = random_q(model, rng, names)
        data.qpos[mj_adr] = q
        mujoco.mj_kinematics(model, data)
        qp = np.zeros(pm.nq)
        qp[pin_adr] = q
        pin.framesForwardKinematics(pm, pd, qp)
        for s, fid in frames.items():
            pos, rot = site_pose(model, data, s)
            worst = max(worst, np.abs(pos - pd.oMf[fid].translation).max(),
                        np.abs(rot - pd.oMf[fid].rotation).max())
    assert worst < 1e-6


def test_model_reproduces_published_chain(mj, pmodel):
    model, data = mj
    pm, pd = pmodel
    adr = qadr(model, ARM)
    fid = pm.getFrameId("tool")
    pin_adr = np.array([pm.idx_qs[pm.getJointId(n)] for n in ARM])
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(250):
        q = random_q(model, rng, ARM)
        ref = reference_tool(q)
        data.qpos[adr] = q
        mujoco.mj_kinematics(model, data)
        pos, rot = site_pose(model, data, "tool")
        qp = np.zeros(pm.nq)
        qp[pin_adr] = q
        pin.framesForwardKinematics(pm, pd, qp)
        worst = max(worst, np.abs(pos - ref[:3, 3]).max(), np.abs(rot - ref[:3, :3]).max(),
                    np.abs(pd.oMf[fid].homogeneous - ref).max())
    assert worst < 1e-6


def test_tcp_is_on_tool_approach_axis(mj):
    model, data = mj
    rng = np.random.default_rng(1)
    adr = qadr(model, ARM)
    for _ in range(20):
        data.qpos[adr] = random_q(model, rng, ARM)
        mujoco.mj_kinematics(model, data)
        p_tool, r_tool = site_pose(model, data, "tool")
        p_tcp, r_tcp = site_pose(model, data, "tcp")
        np.testing.assert_allclose(p_tcp, p_tool + TCP_OFFSET * r_tool[:, 0], atol=1e-9)
        np.testing.assert_allclose(r_tcp, r_tool, atol=1e-9)


def test_zero_pose_and_reach(mj):
    model, data = mj
    adr = qadr(model, ARM)
    data.qpos[adr] = 0.0
    mujoco.mj_kinematics(model, data)
    p_tool, _ = site_pose(model, data, "tool")
    assert p_tool[0] > 0.1 and p_tool[2] > 0.3  # in front of and above the base
    assert abs(p_tool[1]) < 1e-3

    j2 = model.joint("joint_2").id
    j5 = model.joint("joint_5").id
    rng = np.random.default_rng(0)
    reach_tool = reach_wrist = 0.0
    for _ in range(2000):
        data.qpos[adr] = random_q(model, rng, ARM)
        mujoco.mj_kinematics(model, data)
        anchor, axis = data.xanchor[j2], data.xaxis[j2]
        for p, which in ((data.site_xpos[model.site("tool").id], 0), (data.xanchor[j5], 1)):
            v = p - anchor
            dist = np.linalg.norm(v - axis * (v @ axis))
            if which == 0:
                reach_tool = max(reach_tool, dist)
            else:
                reach_wrist = max(reach_wrist, dist)
    # The published "reach about 440 mm" matches the wrist centre (joint_5 axis): 0.2213 + 0.2372 m.
    assert reach_wrist == pytest.approx(0.44, abs=0.05)
    # The tool frame adds the wrist offset and flange (0.042 m) on top: ~0.50 m when stretched out.
    stretched = (math.hypot(0.221, 0.012) + math.hypot(0.065 + 0.17, 0.0325)
                 + math.hypot(0.0197 + 0.0215, 0.00925))
    assert reach_tool == pytest.approx(stretched, abs=0.01)


def test_limits_match_table(mj, pmodel):
    model, _ = mj
    pm, _ = pmodel
    numeric = {model.numeric(i).name: model.numeric(i).data.copy() for i in range(model.nnumeric)}
    for i, n in enumerate(ARM):
        _xyz, _rpy, lo, hi, vel, eff = TABLE[n]
        rng = np.radians([lo, hi])
        np.testing.assert_allclose(model.joint(n).range, rng, atol=1e-12)
        a = model.actuator(f"act_{n}")
        np.testing.assert_allclose(a.ctrlrange, rng, atol=1e-12)
        np.testing.assert_allclose(a.forcerange, [-eff, eff])
        assert a.forcelimited[0] and a.ctrllimited[0]
        np.testing.assert_allclose(numeric[f"max_vel_{n}"], [vel])
        jid = pm.getJointId(n)
        k = pm.idx_qs[jid]
        np.testing.assert_allclose([pm.lowerPositionLimit[k], pm.upperPositionLimit[k]], rng, atol=1e-12)
        np.testing.assert_allclose(model.jnt_actfrcrange[model.joint(n).id], [-eff, eff])
        assert pm.effortLimit[pm.idx_vs[jid]] == pytest.approx(eff)


# ----------------------------------------------------------------------------------------------
# physics


def test_home_pose_is_above_block_pointing_down(mj):
    model, data = mj
    data.qpos[qadr(model, ARM)] = HOME
    mujoco.mj_kinematics(model, data)
    pos, rot = site_pose(model, data, "tcp")
    np.testing.assert_allclose(pos, [0.25, 0.0, 0.0125 + 0.15], atol=1e-5)
    np.testing.assert_allclose(rot, R_DOWN, atol=1e-5)


def test_stable_at_rest_holding_home(mj):
    model, data = mj
    mujoco.mj_resetData(model, data)
    adr, arm_act = qadr(model, ARM), act_ids(model, ARM)
    data.qpos[adr] = HOME
    data.ctrl[arm_act] = HOME
    data.ctrl[act_ids(model, FINGERS)] = data.qpos[qadr(model, FINGERS)]
    for _ in range(1000):  # 2 s
        mujoco.mj_step(model, data)
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))
    assert np.abs(data.qvel[dadr(model, ARM)]).max() < 1e-3
    # position servos without gravity feed-forward sag a little under gravity (kp 300 on joint_2)
    assert np.abs(data.qpos[adr] - HOME).max() < 0.02
    assert np.abs(data.qpos[qadr(model, FINGERS)]).max() < 1e-3
    blk = model.jnt_qposadr[model.joint("block_free").id]
    np.testing.assert_allclose(data.qpos[blk:blk + 3], [0.25, 0.0, 0.0125], atol=1e-3)  # block rests on the table


def test_grasp_and_lift_block(mj):
    model, data = mj
    mujoco.mj_resetData(model, data)
    adr, arm_act, fin_adr, fin_act = qadr(model, ARM), act_ids(model, ARM), qadr(model, FINGERS), act_ids(model, FINGERS)
    blk = model.jnt_qposadr[model.joint("block_free").id]
    tcp = model.site("tcp").id

    # tcp at the block centre (a hair above it so the fingertips clear the table), pointing down
    target = np.array([0.25, 0.0, 0.015])
    q_grasp, err = solve_tcp(model, data, target, R_DOWN, HOME)
    assert err < 1e-6
    mujoco.mj_resetData(model, data)
    data.qpos[adr] = q_grasp
    data.ctrl[arm_act] = q_grasp
    data.qpos[fin_adr] = 0.02
    data.ctrl[fin_act] = 0.02
    mujoco.mj_forward(model, data)
    data.qpos[blk:blk + 7] = [*data.site_xpos[tcp], 1, 0, 0, 0]
    data.qpos[blk + 2] = 0.0125  # resting on the table between the open pads
    mujoco.mj_forward(model, data)
    for _ in range(100):
        mujoco.mj_step(model, data)

    data.ctrl[fin_act] = 0.0  # close
    for _ in range(250):
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(data.qpos[fin_adr], 0.0125, atol=0.0015)  # stopped by the 25 mm cube
    z0, tcp_z0 = data.qpos[blk + 2], data.site_xpos[tcp][2]

    q_lift = q_grasp.copy()
    q_lift[1] += 0.35  # joint_2 back
    q_lift[2] -= 0.10  # joint_3 up
    for i in range(500):  # 1 s, ramped targets
        data.ctrl[arm_act] = q_grasp + (q_lift - q_grasp) * min(1.0, i / 300)
        mujoco.mj_step(model, data)

    assert np.all(np.isfinite(data.qpos))
    assert data.site_xpos[tcp][2] - tcp_z0 > 0.03
    assert data.qpos[blk + 2] - z0 > 0.03
    assert np.linalg.norm(data.qpos[blk:blk + 3] - data.site_xpos[tcp]) < 0.01


# ----------------------------------------------------------------------------------------------
# rendering


def test_workspace_camera_renders(mj):
    model, data = mj
    mujoco.mj_resetData(model, data)
    data.qpos[qadr(model, ARM)] = HOME
    mujoco.mj_forward(model, data)
    # set-up installs the GL libraries for headless rendering, so a failure to create the context is a failure
    renderer = mujoco.Renderer(model, height=240, width=320)
    try:
        renderer.update_scene(data, camera="workspace_cam")
        img = renderer.render().copy()
        data.qpos[qadr(model, ARM)] = HOME + np.array([0.8, 0.0, 0.0, 0.0, 0.0, 0.0])  # swing the arm about its base
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera="workspace_cam")
        moved = renderer.render().copy()
    finally:
        renderer.close()
    assert img.shape == (240, 320, 3)
    assert img.std() > 5  # not a blank frame
    changed = np.any(np.abs(img.astype(int) - moved.astype(int)) > 30, axis=2)
    assert 0.005 < changed.mean() < 0.5  # the camera sees the arm move (6.9 % of the pixels), not the whole scene
