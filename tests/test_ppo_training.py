"""PPO training: same seed -> identical weights; exported ONNX agrees with torch; metadata complete."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecNormalize

from vias.runtime.config import REPO_ROOT
from vias.runtime.policy import OnnxPolicy, PolicyError, PolicySpec
from vias.runtime.controller import ACTION_DIM, ACTION_SEMANTICS
from vias.runtime.tasks import OBS_LAYOUT
from vias.training.export import torch_actions
from vias.training.ppo_ned import Args, train


def tiny(tmp_path, name, **kw):
    return Args(
        task="grab", total_timesteps=256, n_envs=2, n_steps=64, batch_size=64, n_epochs=2, max_ticks=20,
        eval_every=0, final_eval_episodes=2, out=str(tmp_path / f"{name}.onnx"), run_dir=str(tmp_path / name), progress=False, **kw,
    )


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ppo")
    return tmp, train(tiny(tmp, "a")), train(tiny(tmp, "b"))


def test_same_seed_gives_identical_weights(two_runs):
    tmp, a, b = two_runs
    pa = PPO.load(f"{a['run_dir']}/model.zip", device="cpu").policy.state_dict()
    pb = PPO.load(f"{b['run_dir']}/model.zip", device="cpu").policy.state_dict()
    assert pa.keys() == pb.keys()
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    # and training did change them (the check is not vacuous)
    fresh = PPO("MlpPolicy", _env(), seed=0, device="cpu")  # same seed, untrained
    assert any(not torch.equal(pa[k], fresh.policy.state_dict()[k]) for k in pa)


def _env():
    from stable_baselines3.common.env_util import make_vec_env

    from vias.runtime.tasks.env import NedSkillEnv

    return make_vec_env(NedSkillEnv, n_envs=1, seed=0, env_kwargs={"task": "grab", "max_ticks": 10})


def test_onnx_matches_torch_eager(two_runs):
    tmp, a, _ = two_runs
    model = PPO.load(f"{a['run_dir']}/model.zip", device="cpu")
    vn = VecNormalize.load(f"{a['run_dir']}/vecnormalize.pkl", _env())
    pol = OnnxPolicy(a["onnx"])
    rng = np.random.default_rng(0)
    obs = (vn.obs_rms.mean + rng.normal(size=(64, 23)) * np.sqrt(vn.obs_rms.var) * 2).astype(np.float32)
    ref = torch_actions(model, vn, obs)
    got = np.stack([pol(o) for o in obs])
    np.testing.assert_allclose(got, ref, atol=1e-5)
    assert np.all(np.abs(got) <= 1.0)  # clipping is inside the graph
    # observations far outside the training statistics: VecNormalize clips the normalised value at
    # +-clip_obs, and so must the graph (these inputs lie 50 sigma out; unclipped they act otherwise)
    far = (vn.obs_rms.mean + rng.choice([-50.0, 50.0], size=(16, 23)) * np.sqrt(vn.obs_rms.var + vn.epsilon)).astype(np.float32)
    np.testing.assert_allclose(np.stack([pol(o) for o in far]), torch_actions(model, vn, far), atol=1e-5)
    with torch.no_grad():
        unclipped = (far - vn.obs_rms.mean) / np.sqrt(vn.obs_rms.var + vn.epsilon)
        act, _, _ = model.policy(torch.as_tensor(unclipped, dtype=torch.float32), deterministic=True)
    assert np.abs(np.clip(act.numpy(), -1, 1) - torch_actions(model, vn, far)).max() > 1e-3  # the clip mattered


def test_metadata_records_command_seed_steps_and_success(two_runs):
    _, a, _ = two_runs
    assert "VIAS_CODE_VERSION" not in os.environ  # the fixture's trainings would have recorded it
    meta = {p.key: p.value for p in onnx.load(a["onnx"]).metadata_props}
    for key in ("vias.task", "vias.obs_layout", "vias.action_semantics", "vias.command", "vias.seed", "vias.total_timesteps", "vias.eval_success_rate", "vias.eval_protocol"):
        assert key in meta, key
    assert meta["vias.task"] == "grab" and meta["vias.seed"] == "0" and meta["vias.total_timesteps"] == "256"
    assert json.loads(meta["vias.obs_layout"]) == [list(x) for x in OBS_LAYOUT]
    assert float(meta["vias.eval_success_rate"]) == pytest.approx(a["eval_success_rate"], abs=5e-4)  # written as %.3f
    # the code it was trained with: this checkout's commit (tests run from a git clone)
    head = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    assert meta["vias.code_version"] in (head, head + "+changes")


def test_code_version_names_the_commit_or_the_override(monkeypatch, tmp_path, tmp_path_factory):
    from vias.training import ppo_ned

    monkeypatch.setenv("VIAS_CODE_VERSION", "f7b0bd9 (exported tree)")
    assert ppo_ned.code_version() == "f7b0bd9 (exported tree)"
    monkeypatch.delenv("VIAS_CODE_VERSION")
    # a checkout: clean, then changed in a code path (+changes), but not by training's output
    git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], capture_output=True, text=True, check=True).stdout.strip()
    (tmp_path / "training").mkdir()
    (tmp_path / "models" / "policies").mkdir(parents=True)
    (tmp_path / "training" / "x.py").write_text("a = 1\n")
    (tmp_path / "models" / "policies" / "p.onnx").write_text("v1")
    git("init", "-q")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    monkeypatch.setattr(ppo_ned, "REPO_ROOT", tmp_path)
    head = git("rev-parse", "--short=12", "HEAD")
    (tmp_path / "models" / "policies" / "p.onnx").write_text("v2")  # a training just wrote its file
    assert ppo_ned.code_version() == head
    for results in ("training/results/new_fig", "training/household/results/runs"):  # an experiment's outputs there
        (tmp_path / results).mkdir(parents=True)
        (tmp_path / results / "train_curve.csv").write_text("timesteps\n")
    assert ppo_ned.code_version() == head
    (tmp_path / "training" / "new.py").write_text("b = 2\n")  # new code, not yet committed
    assert ppo_ned.code_version() == head + "+changes"
    outside = tmp_path_factory.mktemp("plain")  # a folder in no git checkout
    monkeypatch.setattr(ppo_ned, "REPO_ROOT", outside)
    assert ppo_ned.code_version() == "unknown"


def test_policy_validation_refuses_mismatches(two_runs, tmp_path):
    _, a, _ = two_runs
    spec = PolicySpec("grab", OBS_LAYOUT, ACTION_DIM, ACTION_SEMANTICS)
    OnnxPolicy(a["onnx"], expect=spec)  # the right file loads
    with pytest.raises(PolicyError, match="for task 'grab', expected 'put'"):
        OnnxPolicy(a["onnx"], expect=dataclasses.replace(spec, task="put"))
    with pytest.raises(PolicyError, match="observation layout"):
        OnnxPolicy(a["onnx"], expect=dataclasses.replace(spec, obs_layout=OBS_LAYOUT[:-1] + (("gripper", 2),)))
    with pytest.raises(PolicyError, match="action semantics"):
        OnnxPolicy(a["onnx"], expect=dataclasses.replace(spec, action_semantics="joint_velocity"))
    with pytest.raises(PolicyError, match="not found"):
        OnnxPolicy(tmp_path / "missing.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not an onnx file")
    with pytest.raises(PolicyError, match="not a loadable ONNX model"):
        OnnxPolicy(junk)
    stripped = onnx.load(a["onnx"])
    del stripped.metadata_props[:]
    onnx.save(stripped, tmp_path / "nometa.onnx")
    with pytest.raises(PolicyError, match="missing metadata"):
        OnnxPolicy(tmp_path / "nometa.onnx")
    wrong = onnx.load(a["onnx"])
    next(m for m in wrong.metadata_props if m.key == "vias.action_dim").value = "3"  # the graph's output is 4 wide
    onnx.save(wrong, tmp_path / "wrong_width.onnx")
    with pytest.raises(PolicyError, match=r"output 'actions' shape \['batch', 4\] does not match action_dim 3"):
        OnnxPolicy(tmp_path / "wrong_width.onnx")

    def edited(name, edit):
        m = onnx.load(a["onnx"])
        edit(m)
        onnx.save(m, tmp_path / name)
        return tmp_path / name

    def meta_set(key, value):
        return lambda m: setattr(next(p for p in m.metadata_props if p.key == key), "value", value)

    def rename_input(m):
        m.graph.input[0].name = "x"
        for node in m.graph.node:
            node.input[:] = ["x" if i == "obs" else i for i in node.input]

    with pytest.raises(PolicyError, match=r"expected one input named 'obs', got \['x'\]"):
        OnnxPolicy(edited("renamed.onnx", rename_input))
    with pytest.raises(PolicyError, match=r"input 'obs' shape \['batch', 23\] does not match obs_dim 22"):
        OnnxPolicy(edited("obs_dim.onnx", meta_set("vias.obs_dim", "22")))
    short_layout = json.dumps([list(x) for x in OBS_LAYOUT[:-1]])  # 22 of the 23 entries
    with pytest.raises(PolicyError, match="obs_layout sums to 22, not obs_dim 23"):
        OnnxPolicy(edited("layout.onnx", meta_set("vias.obs_layout", short_layout)))
    # malformed metadata is a PolicyError (one line in the CLI), not a JSONDecodeError / TypeError / ValueError
    # a fractional slice size was rounded down by int(): every size + 0.9 still "matched" the runtime's layout
    fractional = json.dumps([[n, k + 0.9] for n, k in OBS_LAYOUT])
    zero = json.dumps([[n, k] for n, k in OBS_LAYOUT] + [["spare", 0]])
    for i, (key, value) in enumerate([("vias.obs_layout", "not json"), ("vias.obs_layout", "[1, 2]"), ("vias.obs_dim", "23.0"),
                                      ("vias.obs_layout", fractional), ("vias.obs_layout", zero),
                                      ("vias.action_scale", "[0.015]"), ("vias.action_scale", '{"ee_step_m": "big"}')]):
        with pytest.raises(PolicyError, match="malformed metadata"):
            OnnxPolicy(edited(f"malformed{i}.onnx", meta_set(key, value)))
    # an observation of the wrong shape is refused, not broadcast to every input
    pol = OnnxPolicy(a["onnx"])
    for bad in (np.zeros(1, np.float32), np.zeros(22, np.float32), np.float32(0.0), np.zeros((1, 23), np.float32)):
        with pytest.raises(PolicyError, match="observation of shape"):
            pol(bad)


def test_policy_files_that_would_fail_at_run_time_are_refused_at_load(two_runs, tmp_path):
    """What the declared shapes leave open is tried at load with one call on a zero observation
    (found by a review: each of these files loaded, then failed on the first tick, or gave a
    mis-shaped or NaN action to hold on at every tick)."""
    from onnx import TensorProto, helper, numpy_helper

    _, a, _ = two_runs
    meta = {p.key: p.value for p in onnx.load(a["onnx"]).metadata_props}  # a real file's contract: 23 in, 4 out

    def graph_file(name, in_shape, weight, out_shape, nan=False):
        nodes = [helper.make_node("MatMul", ["obs", "w"], ["y" if nan else "actions"])]
        if nan:  # 0 / 0 for every input
            nodes.append(helper.make_node("Div", ["y", "y"], ["actions"]))
        g = helper.make_graph(nodes, name, [helper.make_tensor_value_info("obs", TensorProto.FLOAT, in_shape)],
                              [helper.make_tensor_value_info("actions", TensorProto.FLOAT, out_shape)],
                              initializer=[numpy_helper.from_array(weight.astype(np.float32), "w")])
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
        m.ir_version = 8
        helper.set_model_props(m, meta)
        onnx.save(m, tmp_path / name)
        return tmp_path / name

    w = np.full((23, 4), 0.01)
    OnnxPolicy(graph_file("ok.onnx", ["b", 23], w, ["b", 4]))  # the contract met: loads
    symbolic = OnnxPolicy(graph_file("symbolic.onnx", ["b", "n"], w, ["b", "m"]))  # widths only the probe pins down
    obs = np.linspace(-1.0, 1.0, 23, dtype=np.float32)
    np.testing.assert_array_equal(symbolic(obs), symbolic.session.run(["actions"], {"obs": obs[None]})[0][0])  # bound, same answer
    with pytest.raises(PolicyError, match=r"input 'obs' has a fixed batch of 2; the runtime feeds one observation at a time, \[1, 23\]"):
        OnnxPolicy(graph_file("batch2.onnx", [2, 23], w, [2, 4]))
    with pytest.raises(PolicyError, match=r"the graph does not run on one observation of shape \[1, 23\]"):
        OnnxPolicy(graph_file("width22.onnx", ["b", "n"], np.full((22, 4), 0.01), ["b", 4]))
    with pytest.raises(PolicyError, match=r"output 'actions' for one observation is float32 \(1, 5\), expected float32 \(1, 4\)"):
        OnnxPolicy(graph_file("five.onnx", ["b", 23], np.full((23, 5), 0.01), ["b", 4]))
    with pytest.raises(PolicyError, match=r"output 'actions' is not finite for an all-zero observation: \[nan, nan, nan, nan\]"):
        OnnxPolicy(graph_file("nan.onnx", ["b", 23], np.zeros((23, 4)), ["b", 4], nan=True))


def test_bound_policy_call_is_session_run_bit_for_bit(two_runs):
    """The runtime calls the policy through an I/O binding to fixed buffers; it must give exactly what
    session.run gives, and each call's answer must be its own array (not the reused buffer)."""
    _, a, _ = two_runs
    pol = OnnxPolicy(a["onnx"])
    assert pol._binding is not None  # every loaded file runs through the binding (the probe fixed its width)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(20, 23)).astype(np.float32)
    answers = [pol(o) for o in obs]
    for o, got in zip(obs, answers):
        want = pol.session.run(["actions"], {"obs": o[None]})[0][0]
        assert got.dtype == np.float32 and got.shape == (4,)
        np.testing.assert_array_equal(got, want)
    assert not np.array_equal(answers[0], answers[1])  # earlier answers were not overwritten by later calls


@pytest.mark.parametrize("task", ["grab", "put"])
def test_evaluate_scores_known_policies(task):
    """The success rate written into every policy file's metadata comes from ppo_ned.evaluate: it
    gives the scripted reference controller 1.0 and a policy that never moves (gripper open) 0.0,
    and the mean return of the two is ordered accordingly."""
    from vias.runtime.tasks.scripted import CONTROLLERS
    from vias.training.ppo_ned import evaluate

    args = Args(task=task, put_start="synthetic")
    ret_ok, succ_ok = evaluate(CONTROLLERS[task], args, episodes=3, seed0=100)
    idle = np.array([0.0, 0.0, 0.0, 1.0 if task == "put" else -1.0], np.float32)  # Put: keep holding, never place
    ret_idle, succ_idle = evaluate(lambda obs: idle, dataclasses.replace(args, max_ticks=40), episodes=2, seed0=100)
    assert succ_ok == 1.0 and succ_idle == 0.0
    assert ret_ok > ret_idle


def test_a_file_is_evaluated_before_it_replaces_the_previous_one(tmp_path, monkeypatch):
    """An interrupted evaluation used to leave a new file without its evaluation metadata in place of
    the shipped one. The file is now staged and evaluated in the run folder first."""
    import vias.training.ppo_ned as ppo_ned

    args = dataclasses.replace(tiny(tmp_path, "x"), total_timesteps=200)  # not a multiple of the 128-step rollout
    previous = b"the shipped policy"
    (tmp_path / "x.onnx").write_bytes(previous)
    seen = {}

    def interrupted(policy, *a, **kw):
        seen.update(policy.metadata)
        raise KeyboardInterrupt

    monkeypatch.setattr(ppo_ned, "evaluate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train(args)
    assert (tmp_path / "x.onnx").read_bytes() == previous  # untouched
    assert not list(tmp_path.glob("*.tmp"))
    assert not (tmp_path / "x" / "result.json").exists()
    # SB3 finishes whole rollouts: 200 asked for, 256 run; the file records both
    assert (seen["vias.total_timesteps"], seen["vias.timesteps_run"]) == ("200", "256")


def test_a_failed_export_leaves_the_previous_file(two_runs, tmp_path, monkeypatch):
    from vias.training import export

    tmp, a, _ = two_runs
    model = PPO.load(f"{a['run_dir']}/model.zip", device="cpu")
    vn = VecNormalize.load(f"{a['run_dir']}/vecnormalize.pkl", _env())
    out = tmp_path / "p.onnx"
    out.write_bytes(b"old")

    def broken(m):
        raise onnx.checker.ValidationError("broken graph")

    monkeypatch.setattr(export.onnx.checker, "check_model", broken)
    with pytest.raises(onnx.checker.ValidationError):
        export.export_ppo(model, vn, out, {"vias.task": "grab"})
    assert out.read_bytes() == b"old" and not list(tmp_path.glob("*.tmp"))


def test_command_line_of_a_module_launch_is_a_runnable_command(monkeypatch):
    import sys
    import types

    from vias.training.ppo_ned import command_line

    main = types.ModuleType("__main__")
    main.__spec__ = types.SimpleNamespace(name="vias.training.ppo_ned")
    monkeypatch.setitem(sys.modules, "__main__", main)
    monkeypatch.setattr(sys, "argv", ["/work/main/training/ppo_ned.py", "--task", "put"])
    assert command_line().endswith("-m vias.training.ppo_ned --task put")
    monkeypatch.setattr(sys, "argv", ["/usr/bin/vias-train-ppo", "--seed", "1"])
    assert command_line() == "vias-train-ppo --seed 1"


def test_a_training_records_the_machine_it_ran_on(tmp_path):
    """Training is deterministic per machine (torch's CPU kernels differ between machines), so the
    result and the exported file name the CPU and torch's CPU kernel level."""
    import torch

    from vias.runtime.policy import OnnxPolicy

    res = train(tiny(tmp_path, "p"))
    assert torch.backends.cpu.get_cpu_capability() in res["platform"] and "torch " + torch.__version__ in res["platform"]
    assert OnnxPolicy(res["onnx"]).metadata["vias.platform"] == res["platform"]


def test_a_training_without_out_writes_into_its_run_folder_not_over_a_shipped_policy(tmp_path):
    """The default output used to be models/policies/<task>_<algo>.onnx: the README's bare
    `vias-train-vias-ppo --task grab` replaced the Grab file the ned_sim demo runs."""
    import hashlib

    from vias.runtime.config import REPO_ROOT

    shipped = sorted((REPO_ROOT / "models" / "policies").glob("*.onnx"))
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in shipped}
    args = tiny(tmp_path, "run")
    args.out = ""
    res = train(args)
    assert Path(res["onnx"]) == tmp_path / "run" / "grab_ppo.onnx" and Path(res["onnx"]).is_file()
    assert {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in shipped} == before


def test_export_refuses_an_action_space_other_than_the_clip_it_writes(tmp_path):
    """The graph clips actions to [-1, 1] (the Ned action Box); for another Box SB3's predict would
    clip elsewhere and the file would act unlike the policy, so the export refuses it."""
    import types

    from gymnasium.spaces import Box

    from vias.training.export import export_ppo

    model = types.SimpleNamespace(action_space=Box(-2.0, 2.0, (4,), np.float32))
    with pytest.raises(ValueError, match=r"clips actions to \[-1, 1\]"):
        export_ppo(model, None, tmp_path / "x.onnx", {})
    assert not (tmp_path / "x.onnx").exists()


def test_a_different_seed_gives_different_weights(two_runs, tmp_path, monkeypatch):
    """The seed reaches the training (a mutation audit hard-coded seed=0 in ppo_ned and every test
    passed: the determinism test above only compares seed 0 with seed 0). Same-seed identity is
    that test's; here seed 1 must train another network than seed 0, and each place the seed goes
    gets it: the seeding of torch / numpy, SB3's PPO (initial weights, action sampling), and the
    env resets (env i of the vec env starts from reset(seed=seed + i))."""
    from vias.training import ppo_ned

    _, a, _ = two_runs
    seeded = []
    real_seed_everything = ppo_ned.seed_everything
    monkeypatch.setattr(ppo_ned, "seed_everything", lambda s: (seeded.append(s), real_seed_everything(s)))
    c = train(tiny(tmp_path, "seed1", seed=1, export=False))
    sd = lambda r: PPO.load(f"{r['run_dir']}/model.zip", device="cpu")  # noqa: E731
    pa, model_c = sd(a).policy.state_dict(), sd(c)
    pc = model_c.policy.state_dict()
    assert pa.keys() == pc.keys()
    differ = [k for k in pa if not torch.equal(pa[k], pc[k])]
    assert any(k.startswith("action_net") for k in differ) and any(k.startswith("value_net") for k in differ), differ
    assert seeded == [1]  # torch / numpy
    assert c["seed"] == 1 and model_c.seed == 1  # SB3's own seed
    from vias.runtime.tasks.env import NedSkillEnv

    args = tiny(tmp_path, "env", seed=7)
    obs = ppo_ned.make_env(args).reset()
    for i in range(args.n_envs):
        np.testing.assert_array_equal(obs[i], NedSkillEnv("grab", max_ticks=args.max_ticks, **ppo_ned.env_options(args)).reset(seed=7 + i)[0])
    assert not np.array_equal(obs[0], NedSkillEnv("grab", max_ticks=args.max_ticks).reset(seed=0)[0])  # the seed matters to a reset


def test_the_exported_graph_clips_actions_outside_the_box(two_runs, tmp_path):
    """The clip to [-1, 1] inside the graph. The trained tiny policy's actions are ~0.03, far inside
    the box, so the ONNX-vs-torch test cannot see the clip; here the action net is scaled up until
    many raw actions leave the box, and the file must give exactly the clipped torch action."""
    import onnxruntime as ort

    from vias.training.export import export_ppo

    _, a, _ = two_runs
    model = PPO.load(f"{a['run_dir']}/model.zip", device="cpu")
    vn = VecNormalize.load(f"{a['run_dir']}/vecnormalize.pkl", _env())
    with torch.no_grad():
        model.policy.action_net.weight.mul_(200.0)
        model.policy.action_net.bias.copy_(torch.tensor([1.5, -1.5, 0.0, 0.3]))
    path = export_ppo(model, vn, tmp_path / "loud.onnx", {"vias.task": "grab"})
    rng = np.random.default_rng(1)
    obs = (vn.obs_rms.mean + rng.normal(size=(128, 23)) * np.sqrt(vn.obs_rms.var)).astype(np.float32)
    with torch.no_grad():
        raw, _, _ = model.policy(torch.as_tensor(vn.normalize_obs(obs), dtype=torch.float32), deterministic=True)
    raw = raw.numpy()
    # the check can fail: many raw actions are well outside the box, and many inside it (not all saturated)
    assert (raw > 1.2).mean() > 0.1 and (raw < -1.2).mean() > 0.1 and (np.abs(raw) < 0.9).mean() > 0.1
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(["actions"], {"obs": obs})[0]
    np.testing.assert_allclose(got, np.clip(raw, -1.0, 1.0), atol=1e-5)
    np.testing.assert_allclose(got, torch_actions(model, vn, obs), atol=1e-5)
    assert got.max() == pytest.approx(1.0) and got.min() == pytest.approx(-1.0)


def _profile(tmp_path, name, option_line):
    path = tmp_path / f"{name}.toml"
    path.write_text(f'extends = "ned_sim"\n[backend.options]\n{option_line}\n')
    return str(path)


def test_settings_that_cannot_train_are_one_line_errors_before_any_run_folder(tmp_path):
    """--n-envs 0 was an IndexError traceback, a missing Grab file for --put-start after_policy_grab
    a FileNotFoundError traceback (after the run folder was made), --max-ticks 0 silently became the
    profile's 100 (recorded as 0) and -1 ended every episode after one tick."""
    from vias.runtime.tasks.env import NedSkillEnv
    from vias.training.ppo_ned import Args, ppo_args_problem

    assert ppo_args_problem(Args()) is None
    assert ppo_args_problem(Args(task="put", put_start="after_policy_grab")) is None  # the profile's Grab file
    for kw, says in ((dict(n_envs=0), "--n-envs must be >= 1"), (dict(max_ticks=0), "--max-ticks must be >= 1"),
                     (dict(max_ticks=-1), "--max-ticks must be >= 1"), (dict(batch_size=0), "--batch-size"),
                     (dict(eval_every=5, eval_episodes=0), "--eval-episodes"), (dict(final_eval_episodes=0), "--final-eval-episodes"),
                     (dict(grab_policy="g.onnx"), "--grab-policy is read only by"),
                     (dict(seed=-1), "--seed must be in 0 .. 2**32 - 1"), (dict(out=str(tmp_path)), "is a folder"),
                     (dict(out=str(Path(__file__) / "x.onnx")), "is a file"),
                     (dict(task="put", put_start="after_policy_grab", grab_policy=str(tmp_path / "none.onnx")), "none.onnx is not one"),
                     (dict(profile="ned_simm"), "--profile: ned_simm: no such profile"),
                     (dict(profile="ned_can_sim"), "training runs on the MuJoCo twin, and this profile's backend is 'can'"),
                     (dict(profile=_profile(tmp_path, "typo", "read_delay_tick = 2")), "unknown field 'backend.options.read_delay_tick'"),
                     (dict(profile=_profile(tmp_path, "neg", "read_delay_ticks = -1")), "'backend.options.read_delay_ticks' must be >= 0")):
        assert says in (ppo_args_problem(Args(**kw)) or ""), kw
    for module, prog in (("vias.training.ppo_ned", "vias-train-ppo"), ("vias.training.vias_ppo", "vias-train-vias-ppo")):
        r = subprocess.run([sys.executable, "-m", module, "--n-envs", "0", "--run-dir", str(tmp_path / "run")],
                           capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
        assert r.returncode == 2 and r.stderr.strip() == f"{prog}: error: --n-envs must be >= 1, got 0", r.stderr[-800:]
        assert not (tmp_path / "run").exists()
    for bad in (0, -1):
        with pytest.raises(ValueError, match="max_ticks must be >= 1"):
            NedSkillEnv("grab", max_ticks=bad)
    env = NedSkillEnv("grab")
    assert env.max_ticks == env.profile.task.max_ticks
    env.close()


def test_the_evaluation_curve_starts_with_the_untrained_policy_at_step_0(tmp_path, capsys):
    """The first deterministic evaluation is of the untrained policy and is logged as step 0 (it
    ran at the first env step and was logged as step n_envs, before any update)."""
    import csv

    train(dataclasses.replace(tiny(tmp_path, "ev"), eval_every=128, eval_episodes=1, progress=True))
    rows = list(csv.DictReader(open(tmp_path / "ev" / "curve.csv")))
    assert [int(r["timesteps"]) for r in rows] == [0, 128, 256]
    assert "[grab] step        0  return" in capsys.readouterr().out
    # evaluating (on its own env, deterministic actions) leaves the training itself untouched
    plain = train(tiny(tmp_path, "plain"))
    pa = PPO.load(f"{plain['run_dir']}/model.zip", device="cpu").policy.state_dict()
    pb = PPO.load(f"{tmp_path}/ev/model.zip", device="cpu").policy.state_dict()
    assert all(torch.equal(pa[k], pb[k]) for k in pa)


def _record_envs(monkeypatch) -> list:
    """Every NedSkillEnv the training code makes from now on (training envs, evaluations), in order."""
    from vias.training import ppo_ned

    made = []

    class Recording(ppo_ned.NedSkillEnv):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(ppo_ned, "NedSkillEnv", Recording)
    return made


def _weights(result) -> dict:
    return PPO.load(f"{result['run_dir']}/model.zip", device="cpu").policy.state_dict()


def test_a_fixed_layout_training_trains_evaluates_and_says_so_in_its_file(tmp_path, monkeypatch):
    """--layout fixed trains and evaluates with the block and placement point at their regions'
    centres (every env the training makes, the final evaluation's included, is made with it); the
    file's evaluation protocol says so (a random-layout file says "randomized"), and the layout
    changes what is learned (other weights than the random layout's, same seed)."""
    made = _record_envs(monkeypatch)
    fixed = train(tiny(tmp_path, "fixed", layout="fixed"))
    assert len(made) == 3 and {env.layout for env in made} == {"fixed"}  # 2 training envs and the final evaluation's
    monkeypatch.undo()
    meta = {p.key: p.value for p in onnx.load(fixed["onnx"]).metadata_props}
    assert "fixed at their regions' centres" in meta["vias.eval_protocol"] and "randomized" not in meta["vias.eval_protocol"]
    assert json.loads(meta["vias.args"])["layout"] == "fixed"
    from vias.runtime.loop import policy_provenance

    # the runtime's summary says so: its own episodes always draw the block and the point
    assert policy_provenance(OnnxPolicy(fixed["onnx"])).endswith(", trained on the fixed layout (block and placement point in one place)")
    rand = train(tiny(tmp_path, "rand"))
    assert "randomized" in {p.key: p.value for p in onnx.load(rand["onnx"]).metadata_props}["vias.eval_protocol"]
    a, b = _weights(fixed), _weights(rand)
    assert any(not torch.equal(a[k], b[k]) for k in a)


def test_training_on_another_profile_runs_its_twin_everywhere_and_says_so(tmp_path, monkeypatch):
    """--profile ned_sim_bus_latency: every env of the training, the final evaluation's included,
    runs that profile's twin (readings one control period late), the file's evaluation protocol
    names it, and what is learned differs from ned_sim's (same seed)."""
    made = _record_envs(monkeypatch)
    late = train(dataclasses.replace(tiny(tmp_path, "late", profile="ned_sim_bus_latency"), eval_every=128, eval_episodes=1))
    assert len(made) >= 4 and {env.profile.name for env in made} == {"ned_sim_bus_latency"}  # 2 training envs, the curve's evaluations, the final one
    assert all(env.cell.backend.opts.read_delay_ticks == 1 for env in made)
    monkeypatch.undo()
    meta = {p.key: p.value for p in onnx.load(late["onnx"]).metadata_props}
    assert meta["vias.eval_protocol"].endswith(", profile ned_sim_bus_latency")
    assert meta["vias.train_profile"].startswith("ned_sim_bus_latency (ned_sim_bus_latency.toml, sha256 ")
    assert json.loads(meta["vias.args"])["profile"] == "ned_sim_bus_latency"
    fresh = train(tiny(tmp_path, "fresh"))
    from vias.runtime.loop import policy_provenance

    assert policy_provenance(OnnxPolicy(late["onnx"])).endswith(", trained on profile ned_sim_bus_latency")
    assert "trained on" not in policy_provenance(OnnxPolicy(fresh["onnx"]))  # ned_sim, randomized: as every shipped file
    for shipped in sorted((REPO_ROOT / "models" / "policies").glob("*.onnx")):
        assert "trained on" not in policy_provenance(OnnxPolicy(shipped)), shipped.name
    fresh_meta = {p.key: p.value for p in onnx.load(fresh["onnx"]).metadata_props}
    assert "profile" not in fresh_meta["vias.eval_protocol"] and fresh_meta["vias.train_profile"].startswith("ned_sim (ned_sim.toml, ")
    a, b = _weights(late), _weights(fresh)
    assert any(not torch.equal(a[k], b[k]) for k in a)


def test_a_put_after_policy_grab_on_another_profile_runs_that_profiles_grab_file():
    """--profile ned_sim_ppo names grab_ppo.onnx as its Grab: the check before training and the
    file's metadata both take the Grab from the training profile, not from ned_sim."""
    from vias.training.ppo_ned import ppo_args_problem, put_start_text

    a = Args(task="put", put_start="after_policy_grab", profile="ned_sim_ppo")
    assert ppo_args_problem(a) is None
    assert "grab_ppo.onnx" in put_start_text(a) and "grab_vias_ppo.onnx" in put_start_text(Args(task="put", put_start="after_policy_grab"))


def test_a_run_on_another_profile_or_layout_gets_its_own_default_folder():
    from vias.training.ppo_ned import default_run_dir

    assert default_run_dir(Args(task="put", seed=3), "ppo").name == "put_ppo_seed3"  # as before the options
    assert default_run_dir(Args(profile="ned_sim_bus_latency"), "vias_ppo").name == "grab_vias_ppo_ned_sim_bus_latency_seed0"
    assert default_run_dir(Args(layout="fixed"), "ppo").name == "grab_ppo_fixed_seed0"


def test_the_weights_digest_sees_through_metadata_and_tells_networks_apart(two_runs):
    """tools/onnx_weights_digest.py: the fixture's two trainings (one seed, other output paths, so
    other recorded commands) have other bytes but the same weights digest; another network differs."""
    tmp, a, b = two_runs
    tool = str(REPO_ROOT / "tools" / "onnx_weights_digest.py")
    assert Path(a["onnx"]).read_bytes() != Path(b["onnx"]).read_bytes()
    same = subprocess.run([sys.executable, tool, a["onnx"], b["onnx"], "--compare"], capture_output=True, text=True, timeout=60)
    assert same.returncode == 0 and same.stdout.strip().endswith("same weights"), same.stdout + same.stderr
    other = str(REPO_ROOT / "models" / "policies" / "grab_vias_ppo.onnx")
    diff = subprocess.run([sys.executable, tool, a["onnx"], other, "--compare"], capture_output=True, text=True, timeout=60)
    assert diff.returncode == 1 and diff.stdout.strip().endswith("weights differ")
    missing = subprocess.run([sys.executable, tool, str(tmp / "none.onnx")], capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and missing.stderr.count("\n") == 1 and "none.onnx" in missing.stderr
