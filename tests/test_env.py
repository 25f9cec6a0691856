"""Grab/Put Gymnasium environments: API conformance, no NaN, solvable, same pipeline as the runtime."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import vias.runtime.tasks  # noqa: F401  (registers the envs)
from vias.runtime.cell import NedCell
from vias.runtime.tasks import ENV_IDS, ned
from vias.runtime.tasks.env import NedSkillEnv
from vias.runtime.tasks.scripted import CONTROLLERS


def scripted(task):
    return CONTROLLERS[task]


@pytest.mark.parametrize("task", ["grab", "put"])
def test_check_env(task):
    env = gym.make(ENV_IDS[task])
    check_env(env.unwrapped, skip_render_check=False)
    assert env.observation_space.shape == (23,)
    assert env.action_space.shape == (4,)
    env.close()


@pytest.mark.parametrize("task", ["grab", "put"])
def test_random_rollouts_have_no_nan_and_layout_matches(task):
    env = NedSkillEnv(task, max_ticks=40)
    rng = np.random.default_rng(1)
    for ep in range(3):
        obs, _ = env.reset(seed=ep)
        for _ in range(40):
            obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
            assert np.all(np.isfinite(obs)) and np.isfinite(r)
            o = ned.split_observation(obs)
            assert 0.0 <= o["gripper"][0] <= 0.0201
            # each slice is the quantity the layout names, read from the state the step ended in
            cell = env.cell
            st = cell.state
            want = {"block_pos": st.objects["block"], "tcp_pos": cell.kin.tcp_position(st.joint_pos),
                    "place_pos": st.objects["place_point"], "tcp_gravity_angle": [cell.ctrl.gravity_angle(st.joint_pos)],
                    "joint_pos": st.joint_pos, "joint_vel": st.joint_vel, "gripper": [st.gripper]}
            assert list(o) == [name for name, _ in ned.OBS_LAYOUT]
            for name, value in want.items():
                np.testing.assert_allclose(o[name], np.asarray(value, np.float32), rtol=0, atol=1e-6, err_msg=name)
            if term or trunc:
                break
    env.close()


@pytest.mark.parametrize("task", ["grab", "put"])
def test_scripted_controller_solves_the_task(task):
    env = NedSkillEnv(task)
    pol = scripted(task)
    wins = 0
    for ep in range(5):
        obs, _ = env.reset(seed=100 + ep)
        for _ in range(env.max_ticks):
            obs, r, term, trunc, info = env.step(pol(obs))
            if term or trunc:
                break
        wins += info["success"]
        if info["success"]:
            assert r > ned.SUCCESS_BONUS - 1.0  # the success tick carries the bonus
    assert wins == 5
    env.close()


@pytest.mark.parametrize("task", ["grab", "put"])
def test_scripted_controller_moves_at_the_profiles_step(task, tmp_path):
    """The scripted controllers size their moves by the profile's ee_step (``step``). On a profile
    with twice ned_sim's step they solve every episode when given that step (sized for 0.015 m they
    overshoot and oscillate: 9 of 10 Grabs and 5 of 10 Puts on seeds 100-109, measured 25 Dec)."""
    prof = tmp_path / "coarse.toml"
    prof.write_text('extends = "ned_sim"\n[limits]\nee_step = 0.03\n')
    env = NedSkillEnv(task, profile=str(prof))
    assert env.profile.limits.ee_step == 0.03
    wins = 0
    for ep in range(5):
        obs, _ = env.reset(seed=100 + ep)
        for _ in range(env.max_ticks):
            obs, r, term, trunc, info = env.step(CONTROLLERS[task](obs, 0.03))
            if term or trunc:
                break
        wins += info["success"]
    env.close()
    assert wins == 5


def test_put_after_a_scripted_grab_runs_the_grab_at_the_profiles_step(tmp_path, monkeypatch):
    """put_start "after_grab": the cell's scripted Grab is given the profile's ee_step."""
    from vias.runtime.tasks import scripted as scripted_mod

    prof = tmp_path / "coarse.toml"
    prof.write_text('extends = "ned_sim"\n[limits]\nee_step = 0.03\n')
    steps, real = [], scripted_mod.grab

    def spy(obs, step=scripted_mod.STEP):
        steps.append(step)
        return real(obs, step)

    monkeypatch.setattr(scripted_mod, "grab", spy)
    env = NedSkillEnv("put", profile=str(prof), put_start="after_grab")
    obs, _ = env.reset(seed=0)
    env.close()
    assert steps and set(steps) == {0.03}
    assert ned.is_held(obs)


def test_same_seed_same_episode():
    a, b = NedSkillEnv("grab"), NedSkillEnv("grab")
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    np.testing.assert_array_equal(oa, ob)
    act = np.array([0.3, -0.2, -0.5, 1.0], dtype=np.float32)
    for _ in range(20):
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
    np.testing.assert_array_equal(oa, ob)
    assert ra == rb


def test_env_uses_the_runtime_cell():
    env = NedSkillEnv("grab")
    assert isinstance(env.cell, NedCell)  # one code path: the runtime's cell, controller and backend
    env.close()


def test_describe_observation_mentions_the_scene():
    env = NedSkillEnv("put")
    obs, _ = env.reset(seed=3)
    text = env.describe(obs)
    assert "block" in text and "placement point" in text and "closed on the block" in text
    assert text.startswith("Task: put.")
    env.close()


def test_put_after_grab_starts_from_a_real_grasp():
    env = NedSkillEnv("put", put_start="after_grab")
    obs, _ = env.reset(seed=5)
    assert ned.is_held(obs)
    o = ned.split_observation(obs)
    assert o["block_pos"][2] > ned.BLOCK_HALF + ned.LIFT_HEIGHT - 0.005  # lifted by the Grab
    assert np.max(np.abs(o["joint_vel"])) < 0.05  # at rest after the hand-over hold
    pol = scripted("put")
    for _ in range(env.max_ticks):
        obs, r, term, trunc, info = env.step(pol(obs))
        if term or trunc:
            break
    assert info["success"]
    with pytest.raises(ValueError):
        NedSkillEnv("put", put_start="teleport")


def test_put_after_policy_grab_starts_where_the_shipped_grab_policy_ends():
    from vias.runtime.config import load_profile
    from vias.runtime.policy import PolicyError

    a, b = NedSkillEnv("put", put_start="after_policy_grab"), NedSkillEnv("put", put_start="after_policy_grab")
    assert a.grab_policy.path.name == load_profile("ned_sim").policy.grab.split("/")[-1]
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    np.testing.assert_array_equal(oa, ob)  # deterministic per seed
    assert ned.is_held(oa)
    o = ned.split_observation(oa)
    assert o["block_pos"][2] > ned.BLOCK_HALF + ned.LIFT_HEIGHT - 0.005  # lifted by the policy's Grab
    assert np.max(np.abs(o["joint_vel"])) < 0.05  # at rest after the hand-over hold
    oc, _ = a.reset(seed=4)
    assert not np.array_equal(oa, oc)
    a.close(), b.close()
    with pytest.raises(PolicyError, match="task"):  # a Put file is not a Grab policy
        NedSkillEnv("put", put_start="after_policy_grab", grab_policy="models/policies/put_ppo.onnx")
    import dataclasses

    prof = load_profile("ned_sim")
    coarse = dataclasses.replace(prof, limits=dataclasses.replace(prof.limits, ee_step=0.03))
    with pytest.raises(PolicyError, match="another action scale"):  # the Grab file was trained at ee_step 0.015
        NedSkillEnv("put", profile=coarse, put_start="after_policy_grab")


@pytest.mark.parametrize("task", ["grab", "put"])
def test_sparse_reward_is_the_bonus_on_the_same_episode(task):
    """reward="sparse" changes the reward and nothing else: same seed, same actions, same
    observations; 0 on every tick but the success tick, which carries exactly SUCCESS_BONUS."""
    dense, sparse = NedSkillEnv(task), NedSkillEnv(task, reward="sparse")
    pol = scripted(task)
    od, _ = dense.reset(seed=7)
    os_, _ = sparse.reset(seed=7)
    rewards = []
    for _ in range(dense.max_ticks):
        od, rd, td, _, info_d = dense.step(pol(od))
        os_, rs, ts, _, info_s = sparse.step(pol(os_))
        assert np.array_equal(od, os_) and td == ts
        rewards.append(rs)
        if td:
            break
    assert info_s["success"] and info_d["success"]
    assert rewards[-1] == ned.SUCCESS_BONUS and all(r == 0.0 for r in rewards[:-1])
    assert len(rewards) > 5
    dense.close()
    sparse.close()


def test_put_fails_when_the_block_is_let_go_away_from_the_point():
    """Opening the gripper at Put's start (always away from the point) drops the block: the episode
    ends as failed, not successful, with FAIL_PENALTY on that tick in both reward kinds."""
    dense, sparse = NedSkillEnv("put"), NedSkillEnv("put", reward="sparse")
    od, _ = dense.reset(seed=3)
    os_, _ = sparse.reset(seed=3)
    assert ned.is_held(od) and not ned.put_dropped(od)
    let_go = np.array([0.0, 0.0, 0.0, -1.0], np.float32)
    for k in range(dense.max_ticks):
        od, rd, td, trd, info_d = dense.step(let_go)
        os_, rs, ts, _, info_s = sparse.step(let_go)
        if td or trd:
            break
    assert td and not trd and k < 40  # ended by the drop, long before the tick limit
    assert info_d["failed"] and not info_d["success"] and info_s["failed"] and ts
    assert ned.put_dropped(od)
    assert rs == ned.FAIL_PENALTY
    assert rd < ned.FAIL_PENALTY  # -distance + FAIL_PENALTY
    dense.close()
    sparse.close()


def test_unknown_reward_kind_is_refused():
    with pytest.raises(ValueError, match="reward must be one of 'dense', 'sparse'"):
        NedSkillEnv("grab", reward="shaped")


def _grab_then_hold(cell, rng):
    obs = cell.reset("grab", rng)
    grab = scripted("grab")
    for _ in range(150):
        r = cell.step(grab(obs))
        obs = r.obs
        if r.success:
            break
    assert r.success
    for _ in range(cell.profile.task.settle_ticks):
        r = cell.hold()
    return r.tick.command


def test_the_hand_over_to_put_neither_moves_the_arm_nor_eases_the_grip():
    """Between skills the controller carries on from what it sent. The measured joints lag the
    set-point (servo tracking error under gravity) and the fingers stop at the block's width, so a
    restart from the measured state would step the joint command and open the grip to the block."""
    from vias.runtime.config import load_profile

    cell = NedCell(load_profile("ned_sim"))
    cell.open(0)
    sent = _grab_then_hold(cell, np.random.default_rng(0))
    # the lag this guards against is there, so the test can tell the two behaviours apart
    assert np.max(np.abs(cell.state.joint_pos - sent.joint_pos)) > 1e-3
    assert sent.gripper == 0.0 and cell.state.gripper > 0.5 * ned.BLOCK_HALF
    cell.begin("put")
    r = cell.hold()
    np.testing.assert_allclose(r.tick.command.joint_pos, sent.joint_pos, rtol=0, atol=1e-12)
    assert r.tick.command.gripper == 0.0
    assert ned.is_held(r.obs)


def test_a_put_reset_starts_the_controller_on_the_scene_setpoints_and_a_fresh_activation_on_the_measured_state():
    from vias.runtime.config import load_profile

    cell = NedCell(load_profile("ned_sim"))
    cell.open(0)
    cell.reset("put", np.random.default_rng(1))
    tw = cell.backend
    scene_q = tw.data.ctrl[tw.arm_act].copy()  # the joint set-points the scene was set with
    assert np.max(np.abs(cell.state.joint_pos - scene_q)) > 1e-3  # the grasp settled below them
    r = cell.hold()
    np.testing.assert_allclose(r.tick.command.joint_pos, scene_q, rtol=0, atol=1e-12)
    assert r.tick.command.gripper == 0.0  # still squeezing, not eased to the block's width
    # disconnected and activated again, the controller assumes nothing it sent before
    cell.close()
    cell.open(0)
    cell.begin("grab")
    np.testing.assert_array_equal(cell.ctrl.tg.q, cell.state.joint_pos)


def test_drives_activated_again_on_the_backend_itself_are_not_driven_from_the_old_setpoint():
    """Not only NedCell.open(): a deactivate/activate straight on the backend (a driver's own
    recovery, a tool) also makes the controller start from what the drives read."""
    from vias.runtime.config import load_profile

    cell = NedCell(load_profile("ned_sim"))
    cell.open(0)
    _grab_then_hold(cell, np.random.default_rng(0))
    before = cell.backend.activations
    cell.backend.deactivate()
    cell.backend.activate(3)  # the twin's activation resets its state: the arm is elsewhere now
    assert cell.backend.activations == before + 1
    cell.begin("grab")
    np.testing.assert_array_equal(cell.ctrl.tg.q, cell.state.joint_pos)
    assert cell.ctrl._gripper_cmd == cell.state.gripper
    # and with no new activation, the next skill carries on from what was sent
    r = cell.hold()
    cell.begin("put")
    np.testing.assert_allclose(cell.hold().tick.command.joint_pos, r.tick.command.joint_pos, rtol=0, atol=1e-9)


def _activated_with_joint_at(cell, joint: int, q_joint: float):
    """The twin activated again (as after a power cycle) and its joint ``joint`` put at ``q_joint``."""
    import mujoco

    tw = cell.backend
    tw.deactivate()
    tw.activate(0)
    tw.data.qpos[tw.arm_qadr[joint]] = q_joint
    mujoco.mj_forward(tw.model, tw.data)


def test_a_measured_start_outside_the_joint_limits_is_refused_before_anything_is_sent():
    """Every set-point is checked against the joint limits, so a start measured outside them could
    never move, and a hold would repeat that unchecked start (found by a review: the CAN backend
    then clipped it onto the limit in one tick). Such a start is one clear error; nothing is sent."""
    from vias.runtime.backends import BackendError
    from vias.runtime.config import load_profile

    cell = NedCell(load_profile("ned_sim"))
    cell.open(0)
    lo = cell.kin.q_min[1]
    _activated_with_joint_at(cell, 1, lo - 0.05)
    ctrl_before = cell.backend.data.ctrl.copy()
    with pytest.raises(BackendError, match=r"joint_2 is measured at .* 0\.0500 rad outside its limits .* does not start a motion"):
        cell.begin("grab")
    np.testing.assert_array_equal(cell.backend.data.ctrl, ctrl_before)


def test_a_measured_start_just_past_a_limit_starts_from_the_limit_and_says_so():
    from vias.runtime.config import load_profile
    from vias.runtime.controller import START_LIMIT_TOL

    cell = NedCell(load_profile("ned_sim"))
    cell.open(0)
    hi = cell.kin.q_max[2]
    _activated_with_joint_at(cell, 2, hi + 0.5 * START_LIMIT_TOL)
    cell.begin("grab")
    assert cell.ctrl.tg.q[2] == hi  # the set-point starts on the limit, not past it
    r = cell.hold()
    assert [f.kind for f in r.tick.faults] == ["start_clamped"] and "joint_3" in r.tick.faults[0].detail
    assert np.all(r.tick.command.joint_pos <= cell.kin.q_max) and np.all(r.tick.command.joint_pos >= cell.kin.q_min)
    assert cell.hold().tick.faults == []  # reported once
    assert cell.ctrl.faults.counts() == {"start_clamped": 1}


def _put_released_at(offset: float, seed: int = 3):
    """A Put episode whose block is lowered held to just above the table, the placement point then
    moved to ``offset`` [m] from it (sideways, along the fingers' pads), and the block let go, the
    arm rising away from it. Returns the env and the (obs, reward, terminated, truncated, info) of
    every tick after the release, up to the end of the episode or 30 ticks."""
    env = NedSkillEnv("put")
    obs, _ = env.reset(seed=seed)
    for _ in range(20):  # down, gripper kept closed on the block
        obs, _, term, _, _ = env.step(np.array([0.0, 0.0, -1.0, 1.0], np.float32))
        assert not term and ned.is_held(obs)
        if ned.split_observation(obs)["block_pos"][2] < ned.BLOCK_HALF + 0.006:
            break
    b = ned.split_observation(obs)["block_pos"].astype(float)
    yaw = np.arctan2(b[1], b[0])
    env.cell.backend.set_place_point(np.array([b[0] - offset * np.sin(yaw), b[1] + offset * np.cos(yaw), 0.0005]))
    ticks = []
    for k in range(30):  # open; after 5 ticks, rise away from the released block
        ticks.append(env.step(np.array([0.0, 0.0, 0.0 if k < 5 else 1.0, -1.0], np.float32)))
        if ticks[-1][2] or ticks[-1][3]:
            break
    return env, ticks


def test_put_a_block_let_go_between_the_success_and_drop_radii_does_not_end_the_episode():
    """The documented band: a block resting, let go, more than PLACE_RADIUS (2 cm) but less than
    2 * PLACE_RADIUS (4 cm) from the point is neither a success nor a drop; the episode goes on,
    without the penalty."""
    env, ticks = _put_released_at(0.03)
    assert len(ticks) == 30  # never terminated nor truncated
    for obs, reward, term, trunc, info in ticks:
        assert not term and not trunc and not info["failed"] and not info["success"]
        assert not ned.put_dropped(obs) and reward > -1.0  # -distance, no FAIL_PENALTY
    obs = ticks[-1][0]
    o = ned.split_observation(obs)
    d = float(np.linalg.norm(o["block_pos"][:2] - o["place_pos"][:2]))
    # the state really is in the band: resting on the table, let go, gripper open, 3 cm out
    assert o["block_pos"][2] < ned.BLOCK_HALF + 0.004 and not ned.is_held(obs) and o["gripper"][0] > 0.015
    assert ned.PLACE_RADIUS + 0.005 < d < 2 * ned.PLACE_RADIUS - 0.005, d
    env.close()


def test_put_a_block_let_go_past_the_drop_radius_ends_the_episode_as_a_drop():
    env, ticks = _put_released_at(0.05)
    obs, reward, term, trunc, info = ticks[-1]
    assert term and not trunc and info["failed"] and not info["success"] and len(ticks) < 10
    assert ned.put_dropped(obs) and reward < ned.FAIL_PENALTY
    o = ned.split_observation(obs)
    d = float(np.linalg.norm(o["block_pos"][:2] - o["place_pos"][:2]))
    assert 2 * ned.PLACE_RADIUS + 0.005 < d < 0.06, d
    env.close()


def test_with_read_latency_a_put_after_grab_sees_its_own_placement_point_from_the_first_tick():
    """The marker moved after the Grab, but the delayed readings still held the Grab's point: with
    read_delay_ticks >= 1 the first Put observation showed it (1.4 cm off, then a jump)."""
    from vias.runtime.config import load_profile

    env = NedSkillEnv("put", profile=load_profile("ned_sim_bus_latency"), put_start="after_grab")
    obs, _ = env.reset(seed=0)
    truth = env.cell.backend.data.site_xpos[env.cell.backend.place_site]
    np.testing.assert_allclose(obs[6:9], truth, rtol=0, atol=1e-6)  # float32 observation; the bug was 1.4 cm
    obs, *_ = env.step(np.zeros(4, np.float32))
    np.testing.assert_allclose(obs[6:9], truth, rtol=0, atol=1e-6)
    env.close()


@pytest.mark.parametrize("task,put_start", [("grab", "synthetic"), ("put", "synthetic"), ("put", "after_grab")])
def test_fixed_layout_puts_block_and_point_at_the_regions_centres_with_the_same_start_jitter(task, put_start):
    """layout="fixed" (the seed paper's set-up): the same block and placement point every episode, at
    their regions' centres; Grab's start jitter is drawn as in the random layout, so a seed gives
    both layouts the same Grab start pose and Grab episodes still differ from seed to seed. Put's
    synthetic start (TCP and grasp offset) is fixed too."""
    fixed, rand = NedSkillEnv(task, layout="fixed", put_start=put_start), NedSkillEnv(task, put_start=put_start)
    place = np.array(ned.region_centre(ned.PLACE_REGION))
    blocks, joints = [], []
    for seed in range(3):
        of = ned.split_observation(fixed.reset(seed=seed)[0])
        orand = ned.split_observation(rand.reset(seed=seed)[0])
        np.testing.assert_allclose(of["place_pos"][:2], place, atol=1e-6)
        assert np.linalg.norm(orand["place_pos"][:2] - place) > 1e-4  # the random layout draws it
        if task == "grab":
            np.testing.assert_allclose(of["block_pos"][:2], ned.region_centre(ned.BLOCK_REGION), atol=1e-6)
            np.testing.assert_array_equal(of["joint_pos"], orand["joint_pos"])
        else:
            assert ned.is_held(fixed.cell.observe(fixed.cell.state))
        blocks.append(of["block_pos"])
        joints.append(of["joint_pos"])
    # the same block place every seed, to 3 mm after a settle or a scripted Grab (random layout: cm apart)
    assert max(np.linalg.norm(b[:2] - blocks[0][:2]) for b in blocks) < 3e-3
    spread = max(np.abs(j - joints[0]).max() for j in joints)
    if put_start == "synthetic" and task == "put":
        assert spread == 0.0  # Put's synthetic start has no joint jitter: every fixed-layout episode starts alike
    else:
        assert spread > 1e-3  # Grab's start jitter (also the Grab before a Put) still differs per seed
    fixed.close()
    rand.close()


def test_unknown_layout_is_refused():
    with pytest.raises(ValueError, match="layout must be one of 'random', 'fixed'"):
        NedSkillEnv("grab", layout="centre")


def test_the_random_layout_draws_what_it_drew_before_the_layout_option():
    """The numbers seed 0 gave before ``layout`` existed (431a522), to the printed digit: the random
    layout draws the same values in the same order, so every committed run and policy replays."""
    cell = NedSkillEnv("grab").cell
    grab = cell.sample_initial("grab", np.random.default_rng(0))
    np.testing.assert_allclose(grab["block"], [0.222458411, -0.038677789, 0.0125], atol=1e-9)
    np.testing.assert_allclose(grab["place"], [0.231848084, 0.110791469, 0.0005], atol=1e-9)
    np.testing.assert_allclose(grab["joint_pos"], [0.018644474, -0.336330206, -0.648350926, 0.013769802, -0.552334095, 1.596748936], atol=1e-9)
    put = cell.sample_initial("put", np.random.default_rng(0))
    np.testing.assert_allclose(put["block"], [0.206309479, -0.051663308, 0.068350723], atol=1e-9)
    np.testing.assert_allclose(put["place"], grab["place"], atol=0)
