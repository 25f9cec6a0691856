"""Profiles: typed validation with one-line errors naming the file and the field."""

import pytest

from vias.runtime.config import PROFILE_DIR, ProfileError, load_profile


def write(tmp_path, text, name="p.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def base_text():
    return (PROFILE_DIR / "ned_sim.toml").read_text()


def test_ned_sim_loads_by_name_and_by_path():
    a = load_profile("ned_sim")
    b = load_profile(str(PROFILE_DIR / "ned_sim.toml"))
    assert a.rates.ctrl_dt == pytest.approx(0.04) and a.rates.sim_dt == pytest.approx(0.002)
    assert a.n_substeps == 20
    assert a.backend.type == "mujoco"
    assert a.task.sequence == ["grab", "put"]
    assert a == b


@pytest.mark.parametrize(
    "edit, field",
    [
        (lambda s: s.replace("[rates]\n", "[rates]\nctrl_hz = 25\n"), "rates.ctrl_hz"),  # unknown
        (lambda s: s.replace("sim_dt = 0.002", ""), "rates.sim_dt"),  # missing
        (lambda s: s.replace("ctrl_dt = 0.04", 'ctrl_dt = "fast"'), "rates.ctrl_dt"),  # mistyped
        (lambda s: s.replace('type = "mujoco"', "type = 3"), "backend.type"),
        (lambda s: s.replace("joint_acc = [6.0,", 'joint_acc = ["x",'), "limits.joint_acc[0]"),
        (lambda s: s.replace("episodes = 5", "episodes = true"), "task.episodes"),
        (lambda s: s.replace("ctrl_dt = 0.04", "ctrl_dt = 0.0041"), "rates.ctrl_dt"),  # not a multiple
        (lambda s: s.replace('sequence = ["grab", "put"]', 'sequence = ["grab", "fly"]'), "task.sequence"),
        (lambda s: s + "\n[extra]\nx = 1\n", "extra"),
        (lambda s: s.replace("damping = 1e-4", "damping = 0.0"), "ik.damping"),  # the IK's matrix would be singular
        (lambda s: s.replace("flush_ticks = 250", "flush_ticks = 0"), "logging.flush_ticks"),
        # values of the right type that would invert, freeze or poison control (TOML has nan and inf)
        (lambda s: s.replace("ee_step = 0.015", "ee_step = -0.015"), "limits.ee_step"),
        (lambda s: s.replace("gripper_speed = 0.2", "gripper_speed = -0.2"), "limits.gripper_speed"),
        (lambda s: s.replace("workspace_max = [0.36, 0.22, 0.25]", "workspace_max = [0.36, nan, 0.25]"), "limits.workspace_max[1]"),
        (lambda s: s.replace("eps_pos = 1e-4", "eps_pos = inf"), "ik.eps_pos"),
        (lambda s: s.replace("ctrl_dt = 0.04", "ctrl_dt = nan"), "rates.ctrl_dt"),
        (lambda s: s.replace("max_ticks = 100", "max_ticks = 0"), "task.max_ticks"),
        (lambda s: s.replace("episodes = 5", "episodes = 0"), "task.episodes"),
        (lambda s: s.replace("settle_ticks = 10", "settle_ticks = -1"), "task.settle_ticks"),
        (lambda s: s.replace("camera_hz = 1.0", "camera_hz = -1.0"), "logging.camera_hz"),
        (lambda s: s.replace('rrd_path = "runs/{profile}_seed{seed}.rrd"', 'rrd_path = "runs/{name}.rrd"'), "logging.rrd_path"),
        (lambda s: s.replace('rrd_path = "runs/{profile}_seed{seed}.rrd"', 'rrd_path = "runs/{seed.x}.rrd"'), "logging.rrd_path"),
        # found by a review: these ended in a traceback after the backend had been started, or ran nothing
        (lambda s: s.replace('sequence = ["grab", "put"]', "sequence = []"), "task.sequence"),
        (lambda s: s.replace("seed = 0", "seed = -1", 1), "task.seed"),
        (lambda s: s.replace('kinematics = "models/ned/ned2.xml"', 'kinematics = "models/ned/nope.xml"'), "robot.kinematics"),
        (lambda s: s.replace('scene = "models/ned/scene.xml"', 'scene = "models/ned/nope.xml"'), "robot.scene"),
        (lambda s: s.replace('type = "mujoco"', 'type = "mujoco"\noptions = { channel = "can0" }'), "backend.options.channel"),
        (lambda s: s.replace('type = "mujoco"', 'type = "mirror_mock"\noptions = { block = [0.2, 0.0] }'), "backend.options.block"),
    ],
)
def test_bad_field_gives_one_line_naming_file_and_field(tmp_path, edit, field):
    from vias.runtime.backends import make_backend

    path = write(tmp_path, edit(base_text()))
    with pytest.raises(ProfileError) as e:
        make_backend(load_profile(path))  # a backend's options are its own table, checked when it is made
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(path)
    assert f"'{field}'" in msg


def test_missing_table(tmp_path):
    text = base_text()
    start = text.index("[ik]")
    end = text.index("[policy]")
    # [ik] has defaults for every field, so removing it is fine; removing [rates] is not
    load_profile(write(tmp_path, text[:start] + text[end:]))
    start, end = text.index("[rates]"), text.index("[limits]")
    with pytest.raises(ProfileError, match="missing field 'rates'"):
        load_profile(write(tmp_path, text[:start] + text[end:], "q.toml"))


def test_invalid_toml_and_unknown_names(tmp_path):
    with pytest.raises(ProfileError, match="not valid TOML"):
        load_profile(write(tmp_path, "[rates\nctrl_dt = 1"))
    with pytest.raises(ProfileError, match="no such profile.*known: .*ned_sim"):
        load_profile("no_such_profile")
    with pytest.raises(ProfileError, match="not found"):
        load_profile(str(tmp_path / "absent.toml"))


def test_ned_sim_ppo_extends_ned_sim_with_only_the_policies_changed():
    base, ppo = load_profile("ned_sim"), load_profile("ned_sim_ppo")
    assert ppo.name == "ned_sim_ppo"
    assert ppo.policy.grab.endswith("grab_ppo.onnx") and ppo.policy.put.endswith("put_ppo.onnx")
    assert ppo.policy != base.policy
    for part in ("robot", "backend", "rates", "limits", "ik", "task", "logging"):
        assert getattr(ppo, part) == getattr(base, part), part


def test_ned_sim_250hz_changes_only_the_physics_step_and_the_twin_uses_it():
    from vias.runtime.backends import make_backend

    base, fast = load_profile("ned_sim"), load_profile("ned_sim_250hz")
    assert fast.rates.sim_dt == 0.004 and fast.rates.ctrl_dt == base.rates.ctrl_dt and fast.n_substeps == 10
    for part in ("robot", "backend", "limits", "ik", "policy", "task", "logging"):
        assert getattr(fast, part) == getattr(base, part), part
    twin = make_backend(fast)
    twin.connect()
    assert twin.model.opt.timestep == 0.004
    twin.disconnect()


def test_extends_overrides_key_by_key_and_reports_errors_in_the_child(tmp_path):
    child = write(tmp_path, 'extends = "ned_sim"\n[task]\nepisodes = 2\n', "child.toml")
    p = load_profile(child)
    assert p.task.episodes == 2 and p.task.sequence == ["grab", "put"] and p.name == "child"
    bad = write(tmp_path, 'extends = "ned_sim"\n[task]\nepisodes = "two"\n', "bad.toml")
    with pytest.raises(ProfileError, match=r"bad\.toml: field 'task\.episodes'"):
        load_profile(bad)
    with pytest.raises(ProfileError, match=r"field 'extends': no_such: no such profile"):
        load_profile(write(tmp_path, 'extends = "no_such"\n', "orphan.toml"))


def test_an_error_set_in_a_base_profile_names_the_base(tmp_path):
    """The merged table was checked as the derived file's: an unknown field in a base was reported
    as the derived file's, which does not contain it."""
    write(tmp_path, 'extends = "ned_sim"\n[rates]\nctrl_hz = 25\n[limits]\njoint_vel_scale = 2.0\n', "base.toml")
    child = write(tmp_path, 'extends = "base.toml"\n', "child.toml")
    with pytest.raises(ProfileError, match=r"child\.toml: unknown field 'rates\.ctrl_hz' .*\(set in .*base\.toml, which child\.toml extends\)$"):
        load_profile(child)
    fixed = write(tmp_path, 'extends = "base.toml"\n[rates]\nctrl_dt = 0.04\n', "fixed.toml")
    write(tmp_path, 'extends = "ned_sim"\n[limits]\njoint_vel_scale = 2.0\n', "base.toml")
    with pytest.raises(ProfileError, match=r"field 'limits\.joint_vel_scale' must be in \(0, 1\] \(set in .*base\.toml"):
        load_profile(fixed)  # a semantic check too
    own = write(tmp_path, 'extends = "base.toml"\n[limits]\njoint_vel_scale = 3.0\n', "own.toml")
    with pytest.raises(ProfileError) as e:
        load_profile(own)
    assert "set in" not in str(e.value) and "own.toml: field 'limits.joint_vel_scale'" in str(e.value)
    # a message about two fields set in two files names both (it blamed the first field's file alone)
    write(tmp_path, 'extends = "ned_sim"\n[rates]\nctrl_dt = 0.04\n', "rates.toml")
    two = write(tmp_path, 'extends = "rates.toml"\n[rates]\nsim_dt = 0.003\n', "two.toml")
    with pytest.raises(ProfileError, match=r"must be an integer multiple of rates\.sim_dt \(set in: rates\.ctrl_dt in "
                                          r".*rates\.toml, rates\.sim_dt in this file; two\.toml extends the others\)$"):
        load_profile(two)
    sub = tmp_path / "run[1]"  # a bracket in the path is not a field
    sub.mkdir()
    with pytest.raises(ProfileError, match=r"\(set in .*base\.toml, which c\.toml extends\)$"):
        load_profile(write(sub, 'extends = "../base.toml"\n', "c.toml"))


@pytest.mark.parametrize("backend", ["mujoco", "can", "mirror_mock"])
def test_a_bad_backend_option_set_in_a_base_profile_names_the_base(tmp_path, backend):
    """backend.options are checked by the backend, after loading: their errors named the loaded
    file even when a base profile set the field."""
    from vias.runtime.backends import make_backend

    base = {"mujoco": "ned_sim", "can": "ned_can_sim", "mirror_mock": "ned_mock"}[backend]
    bad = {"mujoco": "read_delay_ticks = -1", "can": "bitrate = 0", "mirror_mock": "block = [0.1, 0.2]"}[backend]
    field_ = bad.split(" ")[0]
    write(tmp_path, f'extends = "{base}"\n[backend.options]\n{bad}\n', "base.toml")
    child = load_profile(write(tmp_path, 'extends = "base.toml"\n[task]\nepisodes = 2\n', "child.toml"))
    with pytest.raises(ProfileError, match=rf"child\.toml: field 'backend\.options\.{field_}' .*"
                                          rf"\(set in .*base\.toml, which child\.toml extends\)$"):
        make_backend(child)
    own = load_profile(write(tmp_path, f'extends = "base.toml"\n[backend.options]\n{bad}\n', "own.toml"))
    with pytest.raises(ProfileError) as e:  # set in the loaded file itself: nothing to add
        make_backend(own)
    assert "set in" not in str(e.value) and f"own.toml: field 'backend.options.{field_}'" in str(e.value)


def test_a_cross_field_backend_option_error_names_the_file_of_each_field(tmp_path):
    """The user's own `drives` edit against the base's `perception`: the message sent them to the
    base alone, since it named the second field without its table."""
    from vias.runtime.backends import make_backend

    child = load_profile(write(tmp_path, 'extends = "ned_can_sim"\n[backend.options]\ndrives = "hardware"\n', "child.toml"))
    with pytest.raises(ProfileError, match=r"needs backend\.options\.drives = 'simulated' \(set in: backend\.options\.perception in "
                                          r".*ned_can_sim\.toml, backend\.options\.drives in this file; child\.toml extends the others\)$"):
        make_backend(child)


def test_a_profile_that_changes_backend_type_starts_its_options_afresh(tmp_path):
    """TOML cannot empty a table, so a base's backend.options merged into another backend type's
    were unknown fields of it: no CAN profile could extend the bus-latency twin profile."""
    from vias.runtime.backends.can_drives import parse_options

    can = write(tmp_path, 'extends = "ned_sim_bus_latency"\n[backend]\ntype = "can"\n[backend.options]\n'
                          'drives = "simulated"\nperception = "simulated"\n', "lat_can.toml")
    p = load_profile(can)
    assert p.backend.type == "can" and dict(p.backend.options) == {"drives": "simulated", "perception": "simulated"}
    assert parse_options(p).drives == "simulated"
    twin = load_profile(write(tmp_path, 'extends = "ned_can_sim"\n[backend]\ntype = "mujoco"\n', "twin.toml"))
    assert twin.backend.type == "mujoco" and dict(twin.backend.options) == {}
    same = load_profile(write(tmp_path, 'extends = "ned_can_sim"\n[backend.options]\nsync_timeout_ms = 80.0\n', "same.toml"))
    assert same.backend.options["sync_timeout_ms"] == 80.0 and same.backend.options["drives"] == "simulated"  # same type: merged


def test_extends_cycle_is_refused(tmp_path):
    a = tmp_path / "a.toml"
    b = tmp_path / "b.toml"
    a.write_text(f'extends = "{b}"\n')
    b.write_text(f'extends = "{a}"\n')
    with pytest.raises(ProfileError, match="cycle"):
        load_profile(str(a))


@pytest.mark.parametrize("path", sorted(PROFILE_DIR.glob("*.toml")), ids=lambda p: p.stem)
def test_every_shipped_profile_loads_and_builds_its_backend(path):
    """A shipped profile that no longer validates (a renamed field, a removed option) fails here,
    not on a user's first run. Building the backend checks its [backend.options]; nothing connects."""
    from vias.runtime.backends import make_backend

    prof = load_profile(path.stem)
    assert prof.name == path.stem
    assert not make_backend(prof).is_connected
