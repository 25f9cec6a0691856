"""The runtime end to end: CLI, Rerun log, determinism, faults, interruption, bad input."""

import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vias.runtime.config import PROFILE_DIR, REPO_ROOT, load_profile
from vias.runtime.loop import load_policies, run
from vias.runtime.recorder import read_scalars



def cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "vias.runtime.cli", *args], capture_output=True, text=True, timeout=timeout, cwd=REPO_ROOT)


@pytest.fixture(scope="module")
def tiny_profile(tmp_path_factory):
    """ned_sim with freshly trained tiny policies (independent of the shipped files)."""
    from vias.training.ppo_ned import Args, train

    tmp = tmp_path_factory.mktemp("rt")
    paths = {}
    for task in ("grab", "put"):
        a = Args(task=task, total_timesteps=128, n_envs=1, n_steps=128, batch_size=64, n_epochs=1, max_ticks=10,
                 eval_every=0, final_eval_episodes=1, out=str(tmp / f"{task}.onnx"), run_dir=str(tmp / task), progress=False)
        paths[task] = train(a)["onnx"]
    text = (PROFILE_DIR / "ned_sim.toml").read_text()
    text = re.sub(r'(?m)^grab = "[^"]+"', f'grab = "{paths["grab"]}"', text)
    text = re.sub(r'(?m)^put = "[^"]+"', f'put = "{paths["put"]}"', text)
    assert paths["grab"] in text and paths["put"] in text
    text = text.replace("max_ticks = 100", "max_ticks = 30")
    p = tmp / "tiny.toml"
    p.write_text(text)
    return p


def test_a_rows_tcp_is_the_forward_kinematics_of_its_joints(tiny_profile, tmp_path):
    """Row k holds the state after tick k; tcp/position was the controller's TCP before the tick, 4 mm
    behind the joints beside it (a review: FK(joints[k]) equalled tcp/position[k + 1])."""
    from vias.runtime.kinematics import ArmKinematics

    prof = load_profile(str(tiny_profile))
    s = run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / "a.rrd"))
    _, q = read_scalars(tmp_path / "a.rrd", "joints/position")
    _, tcp = read_scalars(tmp_path / "a.rrd", "tcp/position")
    assert len(q) == len(tcp) == s.ticks > 10
    kin = ArmKinematics(prof.resolve(prof.robot.kinematics), prof.robot.tcp_frame)
    fk = np.array([kin.tcp_position(qk) for qk in q])
    np.testing.assert_allclose(tcp, fk, atol=1e-9)


def test_two_runs_same_seed_give_bit_identical_logged_trajectories(tiny_profile, tmp_path):
    prof = load_profile(str(tiny_profile))
    a = run(prof, seed=0, episodes=2, rrd_path=str(tmp_path / "a.rrd"))
    b = run(prof, seed=0, episodes=2, rrd_path=str(tmp_path / "b.rrd"))
    c = run(prof, seed=1, episodes=2, rrd_path=str(tmp_path / "c.rrd"))
    assert a.ticks == b.ticks > 0
    for entity in ("joints/position", "joints/command", "tcp/position", "policy/action", "block/position"):
        ta, va = read_scalars(tmp_path / "a.rrd", entity)
        tb, vb = read_scalars(tmp_path / "b.rrd", entity)
        assert len(ta) == a.ticks
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(va, vb)  # bit-identical
    _, vc = read_scalars(tmp_path / "c.rrd", "block/position")
    assert vc.shape != va.shape or not np.array_equal(vc, va)  # another seed is another run
    # the data replay; the recording ids do not, so the viewer shows two runs opened together as two
    from rerun.chunk import RrdReader

    ids = [RrdReader(str(tmp_path / f"{k}.rrd")).recordings()[0].recording_id for k in "ab"]
    assert ids[0] != ids[1] and all(i.startswith(f"{prof.name}-seed0-") for i in ids), ids


def test_log_contains_everything(tiny_profile, tmp_path):
    from rerun.chunk import RrdReader

    prof = load_profile(str(tiny_profile))
    s = run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / "r.rrd"))
    entities = {c.entity_path for c in RrdReader(str(tmp_path / "r.rrd")).stream()}
    for e in ("/joints/position", "/joints/velocity", "/joints/command", "/tcp/position", "/tcp/target",
              "/policy/observation", "/policy/action", "/trajectory/setpoint_velocity", "/camera/workspace_cam",
              "/world/tcp", "/world/planned_tcp_path", "/events/task", "/run/profile", "/run/policy/grab", "/run/policy/put"):
        assert e in entities, e
    _, obs = read_scalars(tmp_path / "r.rrd", "policy/observation")
    assert obs.shape == (s.ticks, 23)
    # the same rows on the sim_time timeline, in seconds: row k holds the state after tick k
    ticks, q = read_scalars(tmp_path / "r.rrd", "joints/position")
    t, q_sim = read_scalars(tmp_path / "r.rrd", "joints/position", timeline="sim_time")
    np.testing.assert_array_equal(q_sim, q)
    np.testing.assert_allclose(t, (ticks + 1) * prof.rates.ctrl_dt, rtol=0, atol=1e-9)
    assert t[-1] == pytest.approx(s.sim_time, abs=1e-9)


def _image_ticks(path) -> list[int]:
    from rerun.chunk import RrdReader

    ticks = []
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path == "/camera/workspace_cam":
            ticks += chunk.to_record_batch().column("tick").to_pylist()
    return sorted(ticks)


def test_camera_images_keep_their_rate_through_the_hand_over_hold(tmp_path):
    """Images went out on policy ticks only: a hand-over hold or homing left a gap in the camera
    stream. The shipped pair, so that Grab succeeds and the hold before Put happens."""
    prof = load_profile("ned_sim")
    prof = dataclasses.replace(prof, logging=dataclasses.replace(prof.logging, camera_hz=12.5))  # every 2nd tick
    s = run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / "cam.rrd"))
    assert [o.task for o in s.outcomes] == ["grab", "put"] and s.outcomes[0].success
    rows, task = read_scalars(tmp_path / "cam.rrd", "task/index")
    held = rows[task[:, 0] == -1]
    assert len(held) == prof.task.settle_ticks
    assert _image_ticks(tmp_path / "cam.rrd") == [int(r) for r in rows if r % 2 == 0]
    assert any(r % 2 == 0 for r in held)


class EveryKth:
    """A Grab policy whose every k-th answer is replaced by ``bad(answer)``; counts its calls."""

    task = "grab"

    def __init__(self, real, k, bad):
        self.real, self.k, self.bad, self.n = real, k, bad, 0

    def __call__(self, obs):
        self.n += 1
        a = self.real(obs)
        return self.bad(a) if self.n % self.k == 0 else a


def test_nan_policy_is_held_logged_and_the_loop_survives(tiny_profile, tmp_path):
    prof = load_profile(str(tiny_profile))
    real = load_policies(prof)
    flaky = EveryKth(real["grab"], 3, lambda a: np.full(4, np.nan, np.float32))
    s = run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / "n.rrd"), policies={"grab": flaky, "put": real["put"]})
    assert s.faults.get("nan_action", 0) == flaky.n // 3 >= 10  # every third Grab action, each one a fault
    assert s.ticks >= 30
    from rerun.chunk import RrdReader

    assert "/events/nan_action" in {c.entity_path for c in RrdReader(str(tmp_path / "n.rrd")).stream()}
    _, q = read_scalars(tmp_path / "n.rrd", "joints/command")
    assert np.all(np.isfinite(q))


class Fixed:
    """A policy that always answers the same action."""

    def __init__(self, task, action):
        self.task, self.action = task, np.asarray(action, np.float32)

    def __call__(self, obs):
        return self.action


def test_a_failed_grab_skips_put_and_the_next_episode_starts(tiny_profile):
    """Put needs Grab's end state: an episode whose Grab fails (here: a policy that never moves, to
    the tick limit) runs no Put, and the next episode starts with Grab again."""
    prof = load_profile(str(tiny_profile))
    real = load_policies(prof)
    s = run(prof, seed=0, episodes=2, rrd_path=None, policies={"grab": Fixed("grab", [0, 0, 0, -1]), "put": real["put"]})
    got = [(o.episode, o.task, o.success, o.ticks) for o in s.outcomes]
    assert got == [(0, "grab", False, prof.task.max_ticks), (1, "grab", False, prof.task.max_ticks)]
    assert s.ticks == 2 * prof.task.max_ticks and s.episodes == 2


def test_put_ends_when_the_block_is_dropped(tiny_profile):
    """After a Grab (the scripted reference controller), a Put policy that opens the gripper at once
    drops the block away from the point: Put ends as failed, long before its tick limit."""
    from vias.runtime.tasks.scripted import CONTROLLERS

    prof = load_profile(str(tiny_profile))
    prof = dataclasses.replace(prof, task=dataclasses.replace(prof.task, max_ticks=150))
    s = run(prof, seed=0, episodes=1, rrd_path=None,
            policies={"grab": _Scripted("grab", CONTROLLERS["grab"]), "put": Fixed("put", [0, 0, 0, -1])})
    (grab, put) = s.outcomes
    assert grab.task == "grab" and grab.success
    assert put.task == "put" and not put.success and put.ticks < 40


class _Scripted:
    def __init__(self, task, fn):
        self.task, self.fn = task, fn

    def __call__(self, obs):
        return np.asarray(self.fn(obs), np.float32)


def test_wrong_shaped_action_is_held_and_logged_as_nan(tiny_profile, tmp_path):
    """A policy answering 3 numbers instead of 4: each such tick is a held fault, and the log keeps
    one 4-wide action row per tick (NaN where the action had the wrong shape)."""
    prof = load_profile(str(tiny_profile))
    real = load_policies(prof)
    short = EveryKth(real["grab"], 4, lambda a: a[:3])
    s = run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / "w.rrd"), policies={"grab": short, "put": real["put"]})
    assert s.faults.get("bad_action_shape", 0) == short.n // 4 >= 5
    ticks, a = read_scalars(tmp_path / "w.rrd", "policy/action")
    assert a.shape == (s.ticks, 4)
    grab_ticks = a[: short.n]  # the first episode's Grab ticks, in call order
    is_short = np.arange(1, short.n + 1) % 4 == 0
    assert np.isnan(grab_ticks[is_short]).all() and np.isfinite(grab_ticks[~is_short]).all()


def test_recorder_never_logs_a_half_written_tick(tiny_profile, tmp_path):
    """An exception in the middle of log_tick (here a wrong-sized observation; Ctrl-C could land
    anywhere too) leaves that tick out of the log: no row with another tick's values."""
    from vias.runtime.cell import NedCell
    from vias.runtime.recorder import RunRecorder

    prof = load_profile(str(tiny_profile))
    cell = NedCell(prof)
    cell.open(0)
    obs = cell.reset("grab", np.random.default_rng(0))
    rec = RunRecorder(tmp_path / "h.rrd", recording_id="h", flush_ticks=3)
    a = np.array([0.5, 0.0, 0.0, -1.0], np.float32)
    for tick in range(5):
        res = cell.step(a)
        if tick == 4:
            with pytest.raises(ValueError):
                rec.log_tick(tick, cell.t, obs[:5], a, res, 0)  # the observation row cannot take 5 values
        else:
            rec.log_tick(tick, cell.t, obs, a, res, 0)
        obs = res.obs
    rec.close()
    cell.close()
    for entity in ("policy/observation", "joints/position", "policy/action"):
        ticks, vals = read_scalars(tmp_path / "h.rrd", entity)
        assert list(ticks) == [0, 1, 2, 3], entity  # tick 4 was never completed
        assert np.isfinite(vals).all()


def test_a_signal_during_a_flush_neither_duplicates_nor_drops_rows(tiny_profile, tmp_path):
    """A SIGTERM (the runtime's handler raises) that lands between two of a flush's sends used to
    leave the streams sent so far in the buffer, sent again at close: ticks 0-2 twice (found by a
    review). Now the flush finishes first and the interrupt follows it."""
    import os
    import signal

    from vias.runtime.cell import NedCell
    from vias.runtime.loop import Terminated
    from vias.runtime.recorder import RunRecorder

    prof = load_profile(str(tiny_profile))
    cell = NedCell(prof)
    cell.open(0)
    obs = cell.reset("grab", np.random.default_rng(0))
    rec = RunRecorder(tmp_path / "s.rrd", recording_id="s", flush_ticks=3)
    real_send, sends = rec.rec.send_columns, []

    def send(*a, **kw):
        sends.append(a[0])
        if len(sends) == 5:
            os.kill(os.getpid(), signal.SIGTERM)  # delivered now, unless held
        return real_send(*a, **kw)

    def stop(signum, frame):
        raise Terminated()

    rec.rec.send_columns = send
    before = signal.signal(signal.SIGTERM, stop)
    a = np.array([0.5, 0.0, 0.0, -1.0], np.float32)
    try:
        with pytest.raises(Terminated):
            for tick in range(5):
                res = cell.step(a)
                rec.log_tick(tick, cell.t, obs, a, res, 0)
                obs = res.obs
    finally:
        signal.signal(signal.SIGTERM, before)
    assert tick == 2  # it came at the first flush, as the third tick was logged
    rec.close()
    cell.close()
    for entity in ("joints/position", "joints/velocity", "joints/command", "gripper/opening", "policy/observation", "tcp/target"):
        ticks, vals = read_scalars(tmp_path / "s.rrd", entity)
        assert list(ticks) == [0, 1, 2], entity  # each once: the whole first batch, nothing sent twice
        assert np.isfinite(vals).all()


def test_rrd_digest_tool_finds_identical_and_different_runs(tiny_profile, tmp_path):
    prof = load_profile(str(tiny_profile))
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        run(prof, seed=seed, episodes=1, rrd_path=str(tmp_path / f"{name}.rrd"))
    tool = [sys.executable, str(REPO_ROOT / "tools" / "rrd_digest.py")]
    same = subprocess.run([*tool, tmp_path / "a.rrd", tmp_path / "b.rrd"], capture_output=True, text=True, timeout=120)
    assert same.returncode == 0, same.stdout + same.stderr
    assert re.search(r"(\d+) of \1 scalar streams bit-identical$", same.stdout.strip())
    other = subprocess.run([*tool, tmp_path / "a.rrd", tmp_path / "c.rrd"], capture_output=True, text=True, timeout=120)
    assert other.returncode == 1 and "block/position" in other.stdout and "differ" in other.stdout
    one = subprocess.run([*tool, tmp_path / "a.rrd"], capture_output=True, text=True, timeout=120)
    assert one.returncode == 0 and re.search(r"(?m)^joints/position\s+\d+ rows\s+[0-9a-f]{16}$", one.stdout)
    some = subprocess.run([*tool, tmp_path / "a.rrd", "--ignore", "joints/"], capture_output=True, text=True, timeout=120)
    assert some.returncode == 0 and "joints/" not in some.stdout and "tcp/position" in some.stdout
    # comparing nothing said "0 of 0 scalar streams bit-identical" and exit 0
    empty = subprocess.run([*tool, tmp_path / "a.rrd", tmp_path / "c.rrd", "--ignore", "/"], capture_output=True, text=True, timeout=120)
    assert empty.returncode == 2 and "--ignore needs an entity prefix" in empty.stderr
    import rerun as rr

    for name in ("x", "y"):  # two recordings with no tick-timeline scalars (a training critic.rrd's shape)
        rec = rr.RecordingStream("t", recording_id=name)
        rec.set_sinks(rr.FileSink(str(tmp_path / f"{name}.rrd")))
        rec.set_time("timesteps", sequence=1)
        rec.log("critic/beta", rr.Scalars(1.0 if name == "x" else 2.0))
        rec.flush()
        rec.disconnect()
    none = subprocess.run([*tool, tmp_path / "x.rrd", tmp_path / "y.rrd"], capture_output=True, text=True, timeout=120)
    assert none.returncode == 1 and "nothing compared" in none.stdout, none.stdout + none.stderr


def test_interrupted_run_leaves_a_readable_log(tiny_profile, tmp_path):
    prof = load_profile(str(tiny_profile))
    prof = dataclasses.replace(prof, logging=dataclasses.replace(prof.logging, flush_ticks=1000))
    real = load_policies(prof)
    calls = {"n": 0}

    class CtrlC:
        task = "grab"

        def __call__(self, obs):
            calls["n"] += 1
            if calls["n"] == 18:
                raise KeyboardInterrupt
            return real["grab"](obs)

    s = run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / "i.rrd"), policies={"grab": CtrlC(), "put": real["put"]})
    assert s.interrupted == "Ctrl-C"
    ticks, q = read_scalars(tmp_path / "i.rrd", "joints/position")
    assert len(ticks) == 17 and q.shape == (17, 6)  # everything before Ctrl-C, flushed at close
    assert s.ticks == 17  # the summary counts them too (it said 0: it counted only finished tasks)
    assert s.sim_time == pytest.approx(17 * prof.rates.ctrl_dt)


def test_a_ctrl_c_in_the_camera_render_keeps_the_tick_count_equal_to_the_rows(tiny_profile, tmp_path, monkeypatch):
    """The row of a camera tick was logged before the render, the tick counted after it: a Ctrl-C
    in the render (about 3/4 of a camera tick's time) left the summary one tick short of the log."""
    from vias.runtime.backends.mujoco_twin import MujocoTwin

    prof = load_profile(str(tiny_profile))
    prof = dataclasses.replace(prof, logging=dataclasses.replace(prof.logging, flush_ticks=1000))
    renders = {"n": 0}
    real_render = MujocoTwin.render

    def render(self, *a, **k):
        renders["n"] += 1
        if renders["n"] == 2:  # the second camera tick
            raise KeyboardInterrupt
        return real_render(self, *a, **k)

    monkeypatch.setattr(MujocoTwin, "render", render)
    s = run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / "c.rrd"))
    assert s.interrupted == "Ctrl-C" and renders["n"] == 2
    ticks, _ = read_scalars(tmp_path / "c.rrd", "joints/position")
    assert s.ticks == len(ticks) > 1


def test_mirror_mock_profile_runs_the_whole_pipeline(tiny_profile, tmp_path):
    prof = load_profile(str(tiny_profile))
    prof = dataclasses.replace(prof, backend=dataclasses.replace(prof.backend, type="mirror_mock"))
    s = run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / "m.rrd"))
    assert s.backend == "mirror_mock" and s.ticks > 0
    _, q = read_scalars(tmp_path / "m.rrd", "joints/position")
    _, cmd = read_scalars(tmp_path / "m.rrd", "joints/command")
    np.testing.assert_array_equal(q, cmd)  # the mock mirrors commands to states


def test_the_summary_says_when_a_skill_was_not_run_after_the_one_before_failed():
    """ned_mock grasps nothing, so Put never runs; the summary showed only "success grab 0/2" and no
    Put line at all, which read as a broken run."""
    from vias.runtime.loop import RunSummary, TaskOutcome

    s = RunSummary(profile="p", backend="b", seed=0, episodes=3)
    s.policies = {"grab": "g.onnx", "put": "p.onnx"}
    s.outcomes = [TaskOutcome(0, "grab", True, 10), TaskOutcome(0, "put", True, 9), TaskOutcome(1, "grab", False, 100),
                  TaskOutcome(2, "grab", False, 100)]
    text = s.format()
    assert "  success grab    1/3\n" in text
    assert "  success put     1/1 (not run in 2 episode(s): the skill before it failed)" in text
    s.outcomes = [TaskOutcome(0, "grab", True, 10), TaskOutcome(0, "put", False, 9)]
    assert "  success put     0/1\n" in s.format() and "not run" not in s.format()


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--profile", "nope"], "no such profile"),
        (["--profile", "BAD"], "unknown field 'rates.ctrl_hz'"),
        (["--profile", "MISSING_POLICY"], "policy file not found"),
        # a relative path is the repository root's, not the profile folder's: the error says so
        (["--profile", "RELATIVE_POLICY"], "a relative policy path is taken from the repository root"),
        (["--profile", "WRONG_POLICY"], "policy is for task 'put', expected 'grab'"),
        (["--profile", "TINY", "--seed", "-1"], "--seed must be >= 0, got -1"),  # a traceback after activation before
        (["--profile", "TINY", "--episodes", "0"], "--episodes must be at least 1, got 0"),
        (["--profile", "UNREACHABLE_HOME"], "cannot reach the home pose"),
    ],
)
def test_bad_input_gives_one_clear_line(args, needle, tmp_path, tiny_profile):
    text = tiny_profile.read_text()
    if args[1] == "BAD":
        p = tmp_path / "bad.toml"
        p.write_text(text.replace("[rates]\n", "[rates]\nctrl_hz = 25\n"))
        args = ["--profile", str(p)]
    elif args[1] == "MISSING_POLICY":
        p = tmp_path / "missing.toml"
        p.write_text(text.replace(str(tiny_profile.parent / "grab.onnx"), str(tmp_path / "nowhere.onnx")))
        args = ["--profile", str(p)]
    elif args[1] == "RELATIVE_POLICY":
        p = tmp_path / "relative.toml"
        p.write_text(text.replace(str(tiny_profile.parent / "grab.onnx"), "my_runs/grab.onnx"))
        args = ["--profile", str(p)]
    elif args[1] == "WRONG_POLICY":
        p = tmp_path / "wrong.toml"
        p.write_text(text.replace(str(tiny_profile.parent / "grab.onnx"), str(tiny_profile.parent / "put.onnx")))
        args = ["--profile", str(p)]
    elif args[1] == "TINY":
        args = ["--profile", str(tiny_profile), *args[2:]]
    elif args[1] == "UNREACHABLE_HOME":  # an arm model that cannot reach the home pose: every link 1/10 as long
        import re

        model = (REPO_ROOT / "models/ned/ned2.xml").read_text()
        small = re.sub(r'pos="([^"]+)"', lambda m: 'pos="' + " ".join(f"{0.1 * float(v):g}" for v in m.group(1).split()) + '"', model)
        (tmp_path / "small.xml").write_text(small)
        p = tmp_path / "small.toml"
        p.write_text(text.replace('kinematics = "models/ned/ned2.xml"', f'kinematics = "{tmp_path / "small.xml"}"'))
        args = ["--profile", str(p)]
    r = cli(*args, "--no-log", "--quiet")
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vias-runtime: error:") and needle in err[0], r.stderr


@pytest.mark.parametrize(
    "edit, extra, needle",
    [
        # fields that only Pinocchio or MuJoCo can judge: a traceback (ValueError/RuntimeError) before
        (('tcp_frame = "tcp"', 'tcp_frame = "tcp_typo"'), [], "no frame 'tcp_typo'"),
        (('kinematics = "models/ned/ned2.xml"', 'kinematics = "models/ned/scene.xml"'), [], "do not make an arm model"),
        (('kinematics = "models/ned/ned2.xml"', 'kinematics = "README.md"'), [], "do not make an arm model"),
        (('scene = "models/ned/scene.xml"', 'scene = "README.md"'), [], "MuJoCo cannot load it"),
        (None, ["--realtime", "--no-realtime"], "--realtime and --no-realtime contradict each other"),
        (None, ["--spawn-viewer", "--no-spawn-viewer"], "contradict each other"),
        (None, ["--rrd", "x.rrd", "--no-log"], "asks for a recording, but logging is off (--no-log)"),
    ],
)
def test_bad_robot_fields_and_flag_clashes_give_one_clear_line(edit, extra, needle, tmp_path, tiny_profile):
    text = tiny_profile.read_text()
    if edit is not None:
        assert edit[0] in text
        text = text.replace(edit[0], edit[1])
    p = tmp_path / "p.toml"
    p.write_text(text)
    r = cli("--profile", str(p), "--quiet", *(extra or ["--no-log"]))
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vias-runtime: error:") and needle in err[0], r.stderr


def test_a_bad_profile_file_gives_one_clear_line(tmp_path, monkeypatch):
    """A folder, a file that is not UTF-8, or an unreadable one: one line each, not a traceback. A
    folder that happens to be called like a shipped profile does not hide it."""
    from vias.runtime.cli import main

    import contextlib
    import io

    def run_main(argv):
        buf_err, buf_out = io.StringIO(), io.StringIO()
        with contextlib.redirect_stderr(buf_err), contextlib.redirect_stdout(buf_out):
            code = main([*argv, "--no-log", "--quiet", "--episodes", "1"])
        return code, buf_err.getvalue().strip().splitlines()

    code, err = run_main(["--profile", str(tmp_path)])
    assert code == 2 and len(err) == 1 and "is a folder, not a profile file" in err[0], err
    bad = tmp_path / "latin1.toml"
    bad.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    code, err = run_main(["--profile", str(bad)])
    assert code == 2 and len(err) == 1 and "not a text file in UTF-8" in err[0], err
    from vias.runtime.config import resolve_profile_path

    monkeypatch.chdir(tmp_path)
    (tmp_path / "ned_sim").mkdir()
    assert resolve_profile_path("ned_sim") == PROFILE_DIR / "ned_sim.toml"


def test_extends_by_path_is_taken_from_the_profile_s_own_folder(tmp_path, monkeypatch):
    from vias.runtime.config import ProfileError

    d = tmp_path / "profiles"
    d.mkdir()
    (d / "base.toml").write_text('extends = "ned_sim"\n[task]\nepisodes = 7\n')
    (d / "child.toml").write_text('extends = "base.toml"\n[task]\nseed = 3\n')
    monkeypatch.chdir(tmp_path)  # base.toml is not here, only beside child.toml
    prof = load_profile(str(d / "child.toml"))
    assert (prof.task.episodes, prof.task.seed) == (7, 3)
    (d / "orphan.toml").write_text('extends = "nowhere.toml"\n')
    with pytest.raises(ProfileError, match=re.escape(f"{d / 'nowhere.toml'}: profile file not found")):
        load_profile(str(d / "orphan.toml"))


def test_a_rerun_keeps_the_previous_recording_and_warns_on_a_folder(tiny_profile, tmp_path):
    """Rerunning a command (the demo twice, or --episodes 50 after it) must not truncate the first
    run's log: it is moved aside, named with its time, and the new run writes the path asked for."""
    rrd = tmp_path / "r.rrd"
    first = cli("--profile", str(tiny_profile), "--episodes", "1", "--rrd", str(rrd))
    assert first.returncode == 0, first.stderr
    before = rrd.read_bytes()
    second = cli("--profile", str(tiny_profile), "--episodes", "1", "--rrd", str(rrd))
    assert second.returncode == 0, second.stderr
    kept = [p for p in tmp_path.glob("r.*.rrd")]
    assert len(kept) == 1 and kept[0].read_bytes() == before, kept
    assert rrd.exists() and f"was kept as {kept[0]}" in second.stderr
    assert f"earlier log     kept as {kept[0]}" in second.stdout  # in the summary too, which --quiet keeps
    r = cli("--profile", str(tiny_profile), "--episodes", "1", "--rrd", str(tmp_path), "--quiet")
    assert r.returncode == 2 and "is a folder; give the recording's file name" in r.stderr
    rel = subprocess.run([sys.executable, "-m", "vias.runtime.cli", "--profile", str(tiny_profile), "--episodes", "1",
                          "--rrd", "rel.rrd", "--quiet"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert rel.returncode == 0 and f"rerun log       {tmp_path / 'rel.rrd'}" in rel.stdout, rel.stdout  # absolute
    r = cli("--profile", str(tiny_profile), "--episodes", "1", "--rrd", str(tiny_profile / "x.rrd"), "--quiet")
    assert r.returncode == 2 and "is a file, so the recording's folder cannot be made" in r.stderr and "Traceback" not in r.stderr
    # a run refused at start (here: a policy file that is not there) leaves the recording where it was
    bad = tmp_path / "bad.toml"
    bad.write_text(tiny_profile.read_text().replace(str(tiny_profile.parent / "grab.onnx"), str(tmp_path / "nowhere.onnx")))
    now = rrd.read_bytes()
    r = cli("--profile", str(bad), "--episodes", "1", "--rrd", str(rrd), "--quiet")
    assert r.returncode == 2 and "policy file not found" in r.stderr
    assert rrd.read_bytes() == now and len(list(tmp_path.glob("r.*.rrd"))) == 1
    # only a regular file is moved: a symlink (like /dev/null, a device) is written through as asked
    target = tmp_path / "target.rrd"
    target.write_bytes(b"")
    link = tmp_path / "link.rrd"
    link.symlink_to(target)
    r = cli("--profile", str(tiny_profile), "--episodes", "1", "--rrd", str(link), "--quiet")
    assert r.returncode == 0 and link.is_symlink() and target.stat().st_size > 0 and "earlier log" not in r.stdout


def test_a_run_stopped_by_an_error_still_prints_its_summary(tiny_profile, tmp_path):
    """An error in the loop (here: homing given too few ticks to reach the home pose) ends with the
    one error line, and the figures of what ran before it are printed, not thrown away."""
    text = tiny_profile.read_text()
    p = tmp_path / "home.toml"
    assert 'start = "reset"' in text
    p.write_text(text.replace('start = "reset"', 'start = "home"\nhome_ticks = 1'))
    r = cli("--profile", str(p), "--quiet", "--rrd", str(tmp_path / "h.rrd"))
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "homing" in err[0], r.stderr
    assert "stopped by" in r.stdout and "homing" in r.stdout and f"rerun log       {tmp_path / 'h.rrd'}" in r.stdout, r.stdout


def test_no_flags_override_a_profile_that_turns_pacing_and_the_viewer_on(tmp_path, monkeypatch):
    """--no-realtime and --no-spawn-viewer used to be accepted and ignored: the CLI passed
    ``args.realtime or None`` and ``args.spawn_viewer or profile...``, so a profile's true won."""
    from vias.runtime import cli, loop

    text = (PROFILE_DIR / "ned_sim.toml").read_text()
    assert "realtime = false" in text and "spawn_viewer = false" in text
    p = tmp_path / "paced.toml"
    p.write_text(text.replace("realtime = false", "realtime = true").replace("spawn_viewer = false", "spawn_viewer = true"))
    seen = []

    def fake_run(profile, **kw):
        seen.append((kw["realtime"], kw["spawn"]))
        return loop.RunSummary(profile.name, "stub", kw["seed"])

    monkeypatch.setattr(loop, "run", fake_run)
    for flags, expect in [([], (None, True)), (["--no-realtime", "--no-spawn-viewer"], (False, False)),
                          (["--realtime", "--spawn-viewer"], (True, True))]:
        assert cli.main(["--profile", str(p), "--no-log", "--quiet", *flags]) == 0
        assert seen[-1] == expect, (flags, seen[-1])


def test_a_recorder_warning_is_in_the_summary_even_when_quiet(tiny_profile, tmp_path, monkeypatch):
    """--quiet silences progress lines; a warning (no live viewer) still reaches the user, in the
    summary on stdout."""
    from vias.runtime import loop

    class NoViewer(loop.RunRecorder):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.warning = "live viewer not started (test); recording to file only"

    monkeypatch.setattr(loop, "RunRecorder", NoViewer)
    prof = load_profile(str(tiny_profile))
    summary = run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / "w.rrd"), progress=None)
    assert summary.warnings == ["live viewer not started (test); recording to file only"]
    assert "  warning         live viewer not started (test)" in summary.format()


def test_a_live_viewer_without_a_display_is_a_warning_not_a_traceback(tmp_path, monkeypatch):
    """--spawn-viewer on a headless machine: the viewer started, failed to open a window and exited;
    the log's last flush then raised after 7 s of gRPC retries, so the run ended on a traceback and
    no summary (a new user's walkthrough). Without a display nothing is spawned; a viewer that is
    gone by the end is a warning, and the file is still closed."""
    import rerun as rr

    from vias.runtime import loop
    from vias.runtime.recorder import RunRecorder

    for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(var, raising=False)

    def no_spawn(self, *a, **k):
        raise AssertionError("spawned a viewer with no display")

    monkeypatch.setattr(rr.RecordingStream, "spawn", no_spawn)
    rec = RunRecorder(tmp_path / "v.rrd", recording_id="v", spawn=True)
    assert "no display" in rec.warning and "recording to file only" in rec.warning
    rec.close()
    assert rec.close_warning is None and (tmp_path / "v.rrd").stat().st_size > 0

    class GoneViewer:  # the stream whose live sink cannot be reached at the end
        def __init__(self, real):
            self.real = real

        def flush(self):
            raise RuntimeError("gRPC has been unable to connect for 7s\nmore")

        def disconnect(self):
            self.real.disconnect()

    for live in (True, False):
        rec = RunRecorder(tmp_path / f"g{live}.rrd", recording_id="g")
        rec._live, rec.rec = live, GoneViewer(rec.rec)
        if live:
            rec.close()
            assert rec.close_warning == "live viewer unreachable at the end (gRPC has been unable to connect for 7s); the file is complete"
        else:  # no live viewer: a failing flush is the file's, and stays an error
            with pytest.raises(RuntimeError):
                rec.close()
        assert rec._closed

    class Gone(loop.RunRecorder):
        def close(self):
            super().close()
            self.close_warning = "live viewer unreachable at the end (test); the file is complete"

    monkeypatch.setattr(loop, "RunRecorder", Gone)
    summary = run(load_profile("ned_sim"), seed=0, episodes=1, rrd_path=str(tmp_path / "w.rrd"), progress=None)
    assert summary.warnings == ["live viewer unreachable at the end (test); the file is complete"]
    assert "  warning         live viewer unreachable at the end (test)" in summary.format()


@pytest.mark.parametrize("which", ["shipped", "trained"])
@pytest.mark.parametrize("edit", [("ee_step = 0.015", "ee_step = 0.03"), ("ctrl_dt = 0.04", "ctrl_dt = 0.02"),
                                  ("gripper_speed = 0.2", "gripper_speed = 0.1")])
def test_a_policy_refuses_a_profile_that_changes_what_its_actions_mean(which, edit, tiny_profile, tmp_path):
    """The action is a TCP step of ``a * ee_step`` per ``ctrl_dt`` tick and a gripper rate: a profile
    with other values would run the policy at another scale, silently. Files record their training's
    values (``vias.action_scale``); the shipped ones, exported before that, are known to have
    ned_sim's (since 30c8ca4; see policy.LEGACY_ACTION_SCALE)."""
    from vias.runtime.policy import LEGACY_ACTION_SCALE, OnnxPolicy, PolicyError

    base = PROFILE_DIR / "ned_sim.toml" if which == "shipped" else tiny_profile
    text = base.read_text()
    prof = load_profile(str(base))
    pol = load_policies(prof)["grab"]  # the unchanged profile loads
    if which == "trained":
        assert "vias.action_scale" in pol.metadata
        assert pol.action_scale == {"ee_step_m": 0.015, "ctrl_dt_s": 0.04, "gripper_speed_mps": 0.2}
    else:
        assert "vias.action_scale" not in pol.metadata and pol.action_scale == LEGACY_ACTION_SCALE
    assert edit[0] in text
    p = tmp_path / "scaled.toml"
    p.write_text(text.replace(edit[0], edit[1]))
    with pytest.raises(PolicyError, match=r"trained with another action scale than the profile gives"):
        load_policies(load_profile(str(p)))
    r = cli("--profile", str(p), "--no-log", "--quiet")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "another action scale" in r.stderr, r.stderr
    assert isinstance(pol, OnnxPolicy)


def test_the_logged_profile_holds_the_settings_in_effect_not_only_the_child_file():
    """ned_sim_ppo's own file sets only the policies; the log must still show the rates and limits
    it ran with (they come from ned_sim through extends)."""
    import json as _json

    from vias.runtime.loop import _profile_text

    prof = load_profile("ned_sim_ppo")
    own = (PROFILE_DIR / "ned_sim_ppo.toml").read_text()
    assert "ctrl_dt" not in own and "ee_step" not in own
    text = _profile_text(prof)
    assert own in text
    effective = _json.loads(text.split("```json\n", 1)[1].rsplit("\n```", 1)[0])
    assert effective["rates"]["ctrl_dt"] == 0.04 and effective["limits"]["ee_step"] == 0.015
    assert effective["policy"]["grab"] == prof.policy.grab
    # and the run's command-line values (what vias-runtime --seed 3 --episodes 2 --realtime logs)
    from vias.runtime.loop import _as_run

    ran = _json.loads(_profile_text(_as_run(prof, 3, 2, True, False)).split("```json\n", 1)[1].rsplit("\n```", 1)[0])
    assert (ran["task"]["seed"], ran["task"]["episodes"], ran["backend"]["realtime"]) == (3, 2, True)


def test_the_drives_are_taken_down_before_the_log_is_flushed(tiny_profile, tmp_path, monkeypatch):
    """On the way out the cell is closed first (hardware drives back to pre-operational), then the
    log: a flush can take a while, and the drives should not wait for it (found by a review)."""
    from vias.runtime import loop
    from vias.runtime.cell import NedCell

    order = []
    for cls, name in ((NedCell, "cell"), (loop.RunRecorder, "log")):
        monkeypatch.setattr(cls, "close", lambda self, _c=cls.close, _n=name: (order.append(_n), _c(self))[1])
    prof = load_profile(str(tiny_profile))
    real = load_policies(prof)

    def stop(obs):
        raise KeyboardInterrupt

    s = run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / "o.rrd"), policies={"grab": stop, "put": real["put"]})
    assert order == ["cell", "log"]
    assert s.interrupted == "Ctrl-C"


@pytest.mark.parametrize("sig, code, name", [("SIGINT", 130, "Ctrl-C"), ("SIGTERM", 143, "SIGTERM")])
def test_a_signal_flushes_and_closes_the_log(tiny_profile, tmp_path, sig, code, name):
    """A real Ctrl-C (SIGINT), or a SIGTERM (``kill``, ``docker stop``, a service manager), to a
    paced run: exit 130 or 143, summary printed, the .rrd readable. Without the handler a SIGTERM
    ended the process at once: no summary, the drives left as they were, the log unflushed."""
    import signal
    import time

    rrd = tmp_path / "sigint.rrd"
    proc = subprocess.Popen([sys.executable, "-m", "vias.runtime.cli", "--profile", str(tiny_profile), "--realtime", "--episodes", "50",
                             "--rrd", str(rrd)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO_ROOT,
                            # as from a terminal: a suite started in the background of a non-interactive shell
                            # inherits SIGINT ignored, and Python then never raises KeyboardInterrupt
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    first = proc.stderr.readline()  # the progress line printed when the loop starts
    assert "Ctrl-C stops and keeps the log" in first, first
    time.sleep(3.0)  # paced to real time: ~75 ticks
    proc.send_signal(getattr(signal, sig))
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert f"interrupted     yes ({name})" in out
    ticks, q = read_scalars(rrd, "joints/position")
    assert len(ticks) > 10 and np.all(np.isfinite(q))
    np.testing.assert_array_equal(ticks, np.arange(len(ticks)))  # nothing lost before the interrupt


class _FakeClock:
    """A monotonic clock that only moves when the pacer sleeps or the test says work took time."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        assert s >= 0.0
        self.t += s


def test_pacer_counts_deadline_misses():
    """The schedule's logic on a fake clock (exact, whatever the machine's load): one stall of five
    periods is one miss, and the ticks after it are a period apart again, not sent back to back to
    catch up on the old grid."""
    import time

    from vias.runtime.loop import Pacer

    clock = _FakeClock()
    p = Pacer(0.02, clock=clock, sleep=clock.sleep)
    stamps = []
    for k in range(8):
        clock.t += 0.004  # the tick's own work
        if k == 2:
            clock.t += 0.1  # a stall: five periods
        p.wait()
        stamps.append(clock.t)
    assert p.misses == 1 and len(p.lateness) == 8
    # tick 3's deadline was 0.06 s in; the stall ended it at 0.144 s: 0.084 s late, the only late tick
    assert p.lateness[2] == pytest.approx(0.084, abs=1e-9)
    assert max(p.lateness[:2] + p.lateness[3:]) < 1e-9
    gaps = np.diff(stamps)
    assert gaps == pytest.approx([0.02, 0.104, 0.02, 0.02, 0.02, 0.02, 0.02], abs=1e-9), gaps
    # with the real clock, on time: the ticks really are paced (a pacer that never sleeps fails
    # this; a sleep can only run long, so a loaded machine cannot fail it)
    p = Pacer(0.05)
    t0 = time.monotonic()
    for _ in range(5):
        p.wait()
    assert time.monotonic() - t0 >= 5 * 0.05 - 1e-3


def test_cli_ned_sim_with_shipped_policies_is_deterministic(tmp_path):
    outs = []
    for name in ("a", "b"):
        rrd = tmp_path / f"{name}.rrd"
        r = cli("--profile", "ned_sim", "--seed", "0", "--episodes", "2", "--rrd", str(rrd))
        assert r.returncode == 0, r.stderr
        for word in ("episodes", "success grab", "success put", "ticks", "real-time factor", "faults", str(rrd)):
            assert word in r.stdout, r.stdout
        assert r.stdout.startswith("vias-runtime: profile ned_sim (robot ned2, backend mujoco), seed 0\n"), r.stdout
        # the summary names the policies and how they were trained; the default ones are VIAS-trained
        assert re.search(r"policy grab +grab_vias_ppo\.onnx, vias_ppo, critic simulated:sim-noisy \(SIMULATED\)", r.stdout), r.stdout
        assert re.search(r"policy put +put_vias_ppo\.onnx, vias_ppo, critic simulated:sim-noisy \(SIMULATED\)", r.stdout), r.stdout
        outs.append(rrd)
    for entity in ("joints/position", "joints/command", "policy/observation", "policy/action"):
        ta, va = read_scalars(outs[0], entity)
        tb, vb = read_scalars(outs[1], entity)
        assert len(ta) > 0
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(va, vb)


def test_cli_ned_sim_ppo_runs_the_plain_ppo_policies(tmp_path):
    r = cli("--profile", "ned_sim_ppo", "--seed", "0", "--episodes", "1", "--rrd", str(tmp_path / "p.rrd"))
    assert r.returncode == 0, r.stderr
    assert re.search(r"policy grab +grab_ppo\.onnx, ppo, 400,000 steps", r.stdout), r.stdout
    assert "critic" not in r.stdout.split("episodes")[0]  # plain PPO: no critic in its provenance


def test_a_stale_planned_path_is_cleared_in_the_log(tiny_profile, tmp_path):
    """After a stop there is no plan; the scene log clears the last planned path, or the viewer (which
    shows an entity's latest value) would keep drawing it."""
    from rerun.chunk import RrdReader

    from vias.runtime.cell import NedCell
    from vias.runtime.loop import _tcp_path
    from vias.runtime.recorder import RunRecorder

    prof = load_profile(str(tiny_profile))
    cell = NedCell(prof)
    cell.open(0)
    cell.reset("grab", np.random.default_rng(0))
    rec = RunRecorder(tmp_path / "p.rrd", recording_id="p", flush_ticks=10)
    res = cell.step(np.array([1.0, 0.0, 0.0, -1.0], np.float32))
    path = _tcp_path(cell)
    assert path is not None and path.shape == (8, 3)
    rec.log_scene(0, cell.t, res, path)
    cell.ctrl.tg.stop_at(cell.ctrl.tg.q)
    assert _tcp_path(cell) is None
    rec.log_scene(1, cell.t, res, _tcp_path(cell))
    rec.close()
    cell.close()
    columns = [f.name for c in RrdReader(str(tmp_path / "p.rrd")).stream() if c.entity_path == "/world/planned_tcp_path"
               for f in c.to_record_batch().schema]
    assert any("LineStrips3D" in n for n in columns) and any("Clear" in n for n in columns), columns


def test_a_target_clamped_into_the_workspace_is_logged_tick_by_tick(tmp_path):
    """Pushing out of the workspace box along +x: the clamp is on the log, 0 before it bites, 1 after."""
    from vias.runtime.cell import NedCell
    from vias.runtime.recorder import RunRecorder

    cell = NedCell(load_profile("ned_sim"))
    cell.open(0)
    obs = cell.reset("grab", np.random.default_rng(0))
    rec = RunRecorder(tmp_path / "w.rrd", recording_id="w", flush_ticks=4)
    up = np.array([1.0, 0.0, 0.0, 1.0], np.float32)
    clamped = []
    for tick in range(40):
        res = cell.step(up)
        rec.log_tick(tick, cell.t, obs, up, res, 0)
        clamped.append(res.tick.workspace_clamped)
        obs = res.obs
    rec.close()
    cell.close()
    assert not clamped[0] and clamped[-1]  # from x = 0.25 m at the start to the box's edge at 0.36 m
    ticks, vals = read_scalars(tmp_path / "w.rrd", "safety/workspace_clamped")
    assert list(ticks) == list(range(40))
    np.testing.assert_array_equal(vals.ravel(), np.array(clamped, float))


def test_the_benchmark_stopwatch_times_policy_ticks_only():
    """Hand-over hold ticks have no tick() start: their first lap used to take in the previous
    tick's logging and the hold's own Ruckig work as "physics" (one extra physics sample per hold
    tick, settle_ticks = 10 per hand-over, each about 15 % slower than a policy tick's). Now each stage has one sample per policy
    tick, and the hand-over's ticks are counted in the run but not in the stage figures."""
    from vias.runtime.controller import Stopwatch

    prof = load_profile("ned_sim")
    sw = Stopwatch(True)
    s = run(prof, seed=0, episodes=1, rrd_path=None, stopwatch=sw)
    grab = next(o for o in s.outcomes if o.task == "grab")
    assert grab.success  # so the hand-over's hold ticks ran
    policy_ticks = sum(o.ticks for o in s.outcomes)
    assert len(sw.tick_starts) == policy_ticks and s.ticks == policy_ticks + prof.task.settle_ticks
    for stage in ("policy", "physics", "task", "logging"):
        assert len(sw.samples[stage]) == policy_ticks, stage


def test_rrd_digest_names_a_nan_against_a_number(tmp_path):
    """A stream whose only difference is a NaN where the other log has a number used to read
    "max |diff| 0"."""
    import rerun as rr

    def write(path, values):
        rec = rr.RecordingStream("t", recording_id="t", send_properties=False)
        rec.set_sinks(rr.FileSink(str(path)))
        rr.set_log_time_enabled(False, recording=rec)
        for i, v in enumerate(values):
            rec.set_time("tick", sequence=i)
            rec.log("x", rr.Scalars(v))
        rec.flush()
        rec.disconnect()

    write(tmp_path / "a.rrd", [1.0, 2.0, float("nan"), 4.0])
    write(tmp_path / "b.rrd", [1.0, 2.0, 3.0, 4.0])
    write(tmp_path / "c.rrd", [1.0, float("inf"), 3.0, 4.0])
    tool = [sys.executable, str(REPO_ROOT / "tools" / "rrd_digest.py")]
    r = subprocess.run([*tool, tmp_path / "a.rrd", tmp_path / "b.rrd"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "1 of 4 rows differ; first at tick 2, 1 NaN against a number" in r.stdout, r.stdout
    assert "max |diff| 0" not in r.stdout
    r = subprocess.run([*tool, tmp_path / "c.rrd", tmp_path / "b.rrd"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "first at tick 1, 1 infinity against another value" in r.stdout, r.stdout


def test_a_signal_while_starting_is_one_line_and_the_signal_exit_code(tiny_profile, monkeypatch, capsys):
    """SIGTERM (or Ctrl-C) while the policies load or the cell is built, before the loop's own handler
    takes over, was a traceback with exit 1; nothing has been sent to a robot at that point."""
    from vias.runtime import cli as runtime_cli
    from vias.runtime import loop
    from vias.runtime.loop import Terminated

    for exc, code, name in ((Terminated(), 143, "SIGTERM"), (KeyboardInterrupt(), 130, "Ctrl-C")):
        def boom(profile, exc=exc):
            raise exc

        monkeypatch.setattr(loop, "load_policies", boom)
        assert runtime_cli.main(["--profile", str(tiny_profile), "--episodes", "1", "--no-log"]) == code
        err = capsys.readouterr().err
        assert err.strip() == f"vias-runtime: stopped by {name} while starting, before the run began (nothing was sent to the robot)"
