"""Training runs end to end: determinism, every agent runs, the CLI with tiny budgets, ONNX export."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import vias.training.household.train as T
from vias.training.household.domain import HouseholdDomain
from vias.training.household.train import AGENTS, Args, train

TINY = dict(total_steps=300, learning_starts=50, eval_every=100, eval_episodes=2, final_eval_episodes=3,
            d0_size=64, vi_updates=20, batch_size=16, buffer_size=1000, hidden=32, critic_batch=8)
VENV_BIN = Path(sys.executable).parent


def _tiny(**kw):
    return Args(**{**TINY, **kw})


def test_same_seed_same_weights_different_seed_different():
    a = train(_tiny(agent="vias", seed=3, critic="sim-noisy"))
    b = train(_tiny(agent="vias", seed=3, critic="sim-noisy"))
    c = train(_tiny(agent="vias", seed=4, critic="sim-noisy"))
    sa, sb, sc = (r["model"].state_dict() for r in (a, b, c))
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    assert any(not torch.equal(sa[k], sc[k]) for k in sa)
    strip = lambda curve: [{k: v for k, v in r.items() if k != "wall_s"} for r in curve]  # noqa: E731 - wall time is not deterministic
    assert len(a["curve"]) > 0 and strip(a["curve"]) == strip(b["curve"])


@pytest.fixture(scope="module")
def every_agent(tmp_path_factory):
    """Each agent trained once on the same seed and task: {agent: (result, out dir)}."""
    root = tmp_path_factory.mktemp("agents")
    return {agent: (train(_tiny(agent=agent, task="turn_on_tv", out=str(root / agent))), root / agent) for agent in AGENTS}


def test_the_agents_learn_differently(every_agent):
    """Same seed, same task, same budget: each agent's update rule (critic shaping of rewards or of
    Q, VI, AS) leaves it with weights of its own; none is plain TDQN under another name."""
    weights = {agent: res["model"].state_dict() for agent, (res, _) in every_agent.items()}
    for i, a in enumerate(AGENTS):
        for b in AGENTS[i + 1:]:
            assert any(not torch.equal(weights[a][k], weights[b][k]) for k in weights[a]), (a, b)


@pytest.mark.parametrize("agent", AGENTS)
def test_every_agent_trains_and_reports(agent, every_agent):
    res, out = every_agent[agent]
    for name in ("result.json", "curve.csv", "model.pt"):
        assert (out / name).exists()
    saved = json.loads((out / "result.json").read_text())
    assert [r["step"] for r in saved["curve"]] == [0, 100, 200, 300]
    if agent == "tdqn":
        assert saved["critic"] is None and not (out / "critic_log.jsonl").exists()
    else:
        assert saved["critic"] == "simulated:sim-noisy" and saved["critic_simulated"]
        lines = (out / "critic_log.jsonl").read_text().splitlines()
        assert lines and all(0.0 <= json.loads(x)["f"] <= 1.0 for x in lines)
    if agent in ("vias", "vias_no_as"):
        assert saved["vi"]["d0_size"] == 64 and saved["vi"]["d0_mse_after"] < saved["vi"]["d0_mse_before"]
    assert saved["curve"] == json.loads(json.dumps(res["curve"]))  # the file holds the run's own curve
    if agent == "qshape":  # its weight as applied: qshape_beta inside the first 30 % of steps, then 0 (was 0 throughout)
        assert [(r["step"], r["beta"]) for r in saved["curve"]] == [(0, 1.0), (100, 0.0), (200, 0.0), (300, 0.0)]


def _cli(*args, cwd, hash_seed="0"):
    exe = VENV_BIN / "vias-household"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "vias.training.household.cli"]
    env = {**os.environ, "PYTHONHASHSEED": hash_seed}
    return subprocess.run(cmd + list(args), cwd=cwd, capture_output=True, text=True, timeout=240, env=env)


def test_cli_fig3_tiny_resumable_and_warm_cache(tmp_path):
    common = ["--out", str(tmp_path / "res"), "--seeds", "1", "--tasks", "setup_table", "--steps-scale", "0.02",
              "--set", "eval_every=100", "eval_episodes=2", "final_eval_episodes=2", "d0_size=64", "vi_updates=10",
              "learning_starts=50", "hidden=32", "batch_size=16"]
    p = _cli("fig3", *common, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    fig = tmp_path / "res" / "fig3"
    for name in ("fig3.csv", "fig3.png", "fig3.md"):
        assert (fig / name).stat().st_size > 0
    md = (fig / "fig3.md").read_text()
    assert "SIMULATED" in md and "TDQN" in md and "VIAS" in md
    # rerun: everything is complete, nothing trains
    p2 = _cli("fig3", *common, cwd=tmp_path)
    assert p2.returncode == 0 and "0 to do" in p2.stdout
    # forced rerun with the warm cache: same results, zero backend calls
    vias_run = tmp_path / "res" / "runs" / "sim-noisy" / "setup_table" / "vias" / "seed0"
    first = json.loads((vias_run / "result.json").read_text())
    assert first["critic_stats"]["backend_calls"] > 0
    # (with another str-hash seed: a result that hung on set or dict order of strings would differ)
    p3 = _cli("fig3", *common, "--force", cwd=tmp_path, hash_seed="4242")
    assert p3.returncode == 0, p3.stderr[-3000:]
    again = json.loads((vias_run / "result.json").read_text())
    assert again["critic_stats"]["backend_calls"] == 0
    assert again["critic_stats"]["cache_hits"] == again["critic_stats"]["queries"] > 0
    assert len(again["curve"]) == len(first["curve"]) > 0
    assert again["curve"] == [dict(r, wall_s=s["wall_s"]) for r, s in zip(first["curve"], again["curve"])]
    # LLM-as-policy on the same grid: simulated choosers and the VIAS run's policy, same episodes
    p4 = _cli("llm-policy", *common, "--episodes", "3", cwd=tmp_path)  # the grid's settings: it checks them
    assert p4.returncode == 0, p4.stderr[-3000:]
    rows = (tmp_path / "res" / "llm_policy" / "llm_policy.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 and "SIMULATED" in (tmp_path / "res" / "llm_policy" / "llm_policy.md").read_text()
    # step ratio: reuses the VIAS run above; that tiny run never reaches 0.9, so no ratio and no TDQN run
    ratio_dir = tmp_path / "res" / "ratio"
    p5 = _cli("ratio", *common, "--mult", "2", cwd=tmp_path)
    assert p5.returncode == 0, p5.stderr[-3000:]
    assert "1 runs: 1 complete, 0 to do" in p5.stdout  # the VIAS run
    assert json.loads((vias_run / "result.json").read_text())["steps_to_0.9"] is None
    assert not (ratio_dir / "runs").exists()
    assert "| Setup Table | never (200) | not run | VIAS never reached 0.9 | NO |" in (ratio_dir / "ratio.md").read_text()
    # --all-tasks trains TDQN alone with twice the budget in its own folder
    p5 = _cli("ratio", *common, "--mult", "2", "--all-tasks", cwd=tmp_path)
    assert p5.returncode == 0, p5.stderr[-3000:]
    long_run = json.loads((tmp_path / "res" / "ratio" / "runs" / "sim-noisy" / "setup_table" / "tdqn" / "seed0"
                           / "result.json").read_text())
    assert long_run["args"]["total_steps"] == 2 * first["args"]["total_steps"]
    ratio_rows = (tmp_path / "res" / "ratio" / "ratio.csv").read_text().splitlines()
    assert len(ratio_rows) == 2 and ratio_rows[1].startswith("setup_table,")
    assert (tmp_path / "res" / "ratio" / "ratio.png").stat().st_size > 0
    assert "TDQN (2x budget)" in (tmp_path / "res" / "ratio" / "ratio.md").read_text()
    # another seed set: its own run folders and its own output folder; the seeds-0.. outputs are untouched
    fig3_md = (fig / "fig3.md").read_text()
    p6 = _cli("fig3", *common, "--seed-start", "3", cwd=tmp_path)
    assert p6.returncode == 0, p6.stderr[-3000:]
    assert "4 runs: 0 complete, 4 to do" in p6.stdout
    assert json.loads((tmp_path / "res" / "runs" / "sim-noisy" / "setup_table" / "vias" / "seed3" / "result.json")
                      .read_text())["seed"] == 3
    assert (tmp_path / "res" / "fig3_seeds3-3" / "fig3.md").stat().st_size > 0
    assert (fig / "fig3.md").read_text() == fig3_md
    # another critic in the same --out: its own output folder too (it replaced fig3/ before)
    p7 = _cli("fig3", *common, "--critic", "sim-clean", cwd=tmp_path)
    assert p7.returncode == 0, p7.stderr[-3000:]
    assert "sim-clean" in (tmp_path / "res" / "fig3_sim-clean" / "fig3.md").read_text()
    assert (fig / "fig3.md").read_text() == fig3_md


def test_fig3_agents_subset_and_runs_of_an_older_agent_revision_are_not_reused(tmp_path):
    """``--agents`` reruns part of an experiment; a complete run made by an earlier revision of its
    agent (R Shaping before it was asked on every step) is refused, not silently reused, while the
    agents that did not change keep their runs (a result.json without the key is revision 1)."""
    from vias.training.household.experiments import Grid, fig3
    from vias.training.household.train import AGENT_REVISION

    assert AGENT_REVISION["rshape"] == 2
    over = dict(eval_every=100, eval_episodes=2, final_eval_episodes=2, learning_starts=50, hidden=32, batch_size=16)
    grid = Grid(out=str(tmp_path / "res"), tasks=("setup_table",), seeds=1, steps_scale=0.02, overrides=over)
    out = fig3(grid, ["rshape", "tdqn"])
    assert [r["agent"] for r in out["results"]] == ["tdqn", "rshape"]  # the experiment's order
    md = (tmp_path / "res" / "fig3_agents-tdqn-rshape" / "fig3.md").read_text()  # a subset's own folder
    assert "R Shaping" in md and "Q Shaping" not in md and "| VIAS |" not in md
    runs = tmp_path / "res" / "runs" / "sim-noisy" / "setup_table"
    for agent, rev in (("tdqn", 1), ("rshape", 2)):
        res = json.loads((runs / agent / "seed0" / "result.json").read_text())
        assert res["agent_revision"] == rev
        del res["agent_revision"]  # as written before the key existed
        (runs / agent / "seed0" / "result.json").write_text(json.dumps(res))
    assert len(fig3(grid, ["tdqn"])["results"]) == 1  # tdqn's run is still current
    with pytest.raises(SystemExit, match=r"revision 1 of agent 'rshape'.*current revision 2"):
        fig3(grid, ["rshape"])
    p = _cli("fig3", "--out", str(tmp_path / "res"), "--agents", "vias_no_as", cwd=tmp_path)
    assert p.returncode == 2 and "fig3 has no agent 'vias_no_as' (its agents: tdqn, rshape, qshape, vias)" in p.stderr


def test_llm_policy_counts_its_fallbacks_and_uses_the_runs_discount(tmp_path, monkeypatch):
    """An unparsed choice falls back to the first valid action; the table now says how often (it was
    silent). The chooser's domain takes the runs' gamma (a --set gamma=... was ignored there)."""
    import vias.training.household.domain as D
    from vias.training.household.experiments import Grid, llm_policy

    gammas = []

    class Recording(D.HouseholdDomain):
        def __init__(self, task, gamma=0.9, **kw):
            gammas.append(gamma)
            super().__init__(task, gamma=gamma, **kw)

    monkeypatch.setattr(D, "HouseholdDomain", Recording)
    grid = Grid(out=str(tmp_path / "res"), tasks=("setup_table",), seeds=1, critic="sim-poor", overrides={"gamma": 0.8})
    rows = llm_policy(grid, episodes=4, choosers=["sim-poor"])["rows"]
    assert gammas and set(gammas) == {0.8}  # the up-front check of the chooser, then its run
    (row,) = rows
    unparsed, decisions = (int(x) for x in row["unparsed_answers"].split(" / "))
    assert decisions == round(row["avg_steps"] * 4)  # one decision per step of the 4 episodes
    assert 0 < unparsed < decisions  # sim-poor leaves 10 % of its answers unparseable
    md = (tmp_path / "res" / "llm_policy_sim-poor" / "llm_policy.md").read_text()  # a non-default critic's own folder
    assert "unparsed answers (fallback) / decisions" in md and f"| {unparsed} / {decisions} |" in md


@pytest.mark.parametrize("argv, needle", [(["llm-policy", "--workers", "2"], "--workers"),
                                          (["llm-policy", "--force"], "--force"),
                                          (["table2", "--critic", "sim-clean"], "--critic")])
def test_options_an_experiment_would_ignore_are_refused(argv, needle, tmp_path):
    p = _cli(*argv, "--out", str(tmp_path / "res"), cwd=tmp_path)
    assert p.returncode == 2 and needle in p.stderr, p.stderr[-2000:]


def test_a_run_without_the_100_episode_evaluation_is_refused_not_relabelled():
    from vias.training.household.experiments import curves_table, final_success_100

    run = {"task": "setup_table", "agent": "tdqn", "curve": [{"step": 0, "success_rate": 0.0}], "steps_to_0.9": None,
           "final_success": 0.3, "wall_s": 1.0, "critic": None, "args": {"out": "runs/x/seed0"}}
    with pytest.raises(SystemExit, match=r"runs/x/seed0: made before the 100-episode final evaluation"):
        curves_table([run], key=lambda r: r["agent"])
    assert curves_table([{**run, "final_success_100": 0.25}], key=lambda r: r["agent"])[("setup_table", "tdqn")]["final"].tolist() == [0.25]
    with pytest.raises(SystemExit, match="made before the 100-episode"):  # what table2 reads too
        final_success_100(run)


def test_the_household_cli_runs_as_a_module_too(tmp_path):
    """``python -m vias.training.household.cli`` (the tests' fallback when the console script is not
    installed) used to import the module and exit 0 without running anything."""
    p = subprocess.run([sys.executable, "-m", "vias.training.household.cli", "fig3", "--agents", "nobody",
                        "--out", str(tmp_path)], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "fig3 has no agent 'nobody'" in p.stderr, (p.returncode, p.stderr[-2000:])


def test_table2_takes_a_real_llm_column_for_any_of_its_backend_s_keys(monkeypatch):
    """The Gemini backend reads GEMINI_API_KEY or GOOGLE_API_KEY; Table II looked for the first only."""
    from vias.training.household.experiments import table2_critics

    for k in ("OPENAI_API_KEY", "GEMINI_API_KEY", "GOOGLE_API_KEY", "ANTHROPIC_API_KEY"):
        monkeypatch.delenv(k, raising=False)
    assert table2_critics() == ["sim-clean", "sim-noisy", "sim-poor"]
    monkeypatch.setenv("GOOGLE_API_KEY", "x")
    assert table2_critics() == ["gemini:gemini-1.5-pro", "sim-clean", "sim-noisy", "sim-poor"]


def test_step_ratio_measured_bound_and_missing():
    from vias.training.household.experiments import step_ratio

    assert step_ratio(3000, 12000, 30000) == {"ratio": 0.25, "bound": False, "met": True, "text": "0.25"}
    assert step_ratio(6000, 12000, 30000)["met"] is False  # 0.5 > 1/3
    b = step_ratio(9000, None, 30000)  # TDQN never reached 0.9 in 30k: ratio < 0.3
    assert b["bound"] and b["ratio"] == pytest.approx(0.3) and b["met"] and b["text"] == "< 0.30 (bound)"
    assert step_ratio(12000, None, 30000)["met"] is False  # a bound of 0.4 proves nothing about 1/3
    # a bound is rounded up, never down to a tighter one; an exact hundredth stays as it is
    assert step_ratio(14000, None, 48000)["text"] == "< 0.30 (bound)"  # 0.2917
    assert step_ratio(9000, None, 42000)["text"] == "< 0.22 (bound)"  # 0.2143
    assert step_ratio(12000, None, 48000)["text"] == "< 0.25 (bound)"  # 0.25 exactly
    assert step_ratio(6000, None, 30000)["text"] == "< 0.20 (bound)"  # 0.2, which float division leaves at 0.2
    assert step_ratio(None, 5000, 30000) == {"ratio": None, "bound": False, "met": False,
                                              "text": "VIAS never reached 0.9"}


def test_cli_train_and_export_torch_ort_agree(tmp_path):
    out = tmp_path / "run"
    p = _cli("train", "--task", "prepare_food", "--agent", "vias", "--total-steps", "200", "--learning-starts", "50",
             "--eval-every", "100", "--eval-episodes", "2", "--final-eval-episodes", "2", "--d0-size", "64",
             "--vi-updates", "10", "--hidden", "32", "--out", str(out), cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    p = _cli("export", "--run", str(out), cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    rep = json.loads(p.stdout[p.stdout.index("{"):])
    assert rep["argmax_agreement"] == 1.0 and rep["max_abs_dq_valid"] < 1e-4
    import onnx

    from vias.training.household.tokenizer import Tokenizer

    model = onnx.load(rep["onnx"])
    meta = {m.key: m.value for m in model.metadata_props}
    assert meta["task"] == "prepare_food" and meta["critic"].startswith("simulated")
    tok = Tokenizer.from_json(Path(rep["tokenizer"]).read_text())
    assert tok.vocab == Tokenizer.default().vocab
    assert len(json.loads(Path(rep["actions"]).read_text())) == len(json.loads(meta["actions"]))
    shutil.rmtree(out)


def _watch_envs(monkeypatch, on_step):
    """Replace train's HouseholdEnv by one that calls ``on_step(env, obs, action, next_snapshot)`` on
    every step; returns the list of envs train() makes ([training env, evaluation env] per run)."""
    envs = []

    class Env(T.HouseholdEnv):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            envs.append(self)

        def reset(self, **kw):
            self.obs_now, info = super().reset(**kw)
            return self.obs_now, info

        def step(self, action):
            before, obs = self.last_snapshot, self.obs_now
            out = super().step(action)
            on_step(self, obs, before, int(action), self.last_snapshot)
            self.obs_now = out[0]
            return out

    monkeypatch.setattr(T, "HouseholdEnv", Env)
    return envs


def test_loop_breaking_is_training_exploration_only(monkeypatch):
    """Training breaks loops (the agent deviates from its greedy action); evaluation never does:
    every evaluation step (curve and final episodes) is the greedy action of the network as it is."""
    nets = []
    real_make = T.make_tdqn
    monkeypatch.setattr(T, "make_tdqn", lambda *a, **k: nets.append(real_make(*a, **k)) or nets[-1])
    seen = {"eval_steps": 0, "eval_not_greedy": 0}

    def on_step(env, obs, before, action, after):
        if env is envs[-1]:  # the evaluation env of the run in progress
            seen["eval_steps"] += 1
            seen["eval_not_greedy"] += action != T.greedy_action(nets[-1], obs["tokens"], obs["action_mask"])

    envs = _watch_envs(monkeypatch, on_step)
    on = train(_tiny(agent="vias_no_as", task="prepare_food", explore_repeats=True))
    assert on["train_loop_breaks"] > 0
    assert seen["eval_steps"] > 0 and seen["eval_not_greedy"] == 0
    off = train(_tiny(agent="vias_no_as", task="prepare_food", explore_repeats=False))
    assert off["train_loop_breaks"] == 0


class _RecordingCritic:
    def __init__(self, critic):
        self.critic, self.calls, self.backend_name = critic, [], critic.backend_name

    def evaluate(self, items):
        self.calls.append(list(items))
        return self.critic.evaluate(items)

    def stats(self):
        return self.critic.stats()


@pytest.mark.parametrize("agent", [a for a in AGENTS if a != "tdqn"])
def test_critic_is_asked_exactly_where_its_answer_is_used(agent, exact_critic, monkeypatch):
    """During learning the critic gets the transition of every M-th step and no other: for the AS agents
    the whole run, for Q Shaping only inside its window, for VIAS w/o AS never (its only request is
    D0's). R Shaping gets every step (V of o and o'), so its potential-based bonus is on every
    transition and telescopes; on every M-th step only, the labelled steps kept one parity in every
    episode (found by a review)."""
    steps = []  # (snapshot, action, next snapshot) of every training step

    def on_step(env, obs, before, action, after):
        if env is envs[0]:
            steps.append((before, action, after))

    envs = _watch_envs(monkeypatch, on_step)
    args = _tiny(agent=agent, task="setup_table", as_every=3, total_steps=300, qshape_fraction=0.4)
    critic = _RecordingCritic(exact_critic(HouseholdDomain("setup_table", gamma=args.gamma), T.critic_mode(agent)))
    train(args, critic=critic)
    assert len(steps) == 300
    calls = critic.calls
    if T.uses_vi(agent):
        assert len(calls[0]) == args.d0_size
        calls = calls[1:]
    asked = [it for c in calls for it in c]
    end = {"qshape": 120, "vias_no_as": 0}.get(agent, 301)  # qshape: steps < 0.4 * 300
    want_steps = [s for s in range(3, end, 3)]
    if agent == "rshape":  # V mode: the potentials of o and o', in pairs, on every step (whatever M)
        want = [(x, None) for s in range(1, 301) for x in (steps[s - 1][0], steps[s - 1][2])]
    else:
        want = [(steps[s - 1][0], steps[s - 1][1]) for s in want_steps]
    assert [(it.observation, it.action) for it in asked] == want
    assert all(len(c) <= args.critic_batch * (2 if agent == "rshape" else 1) for c in calls)


def test_adaptive_shaping_pulls_q_toward_the_critic_values(exact_critic, monkeypatch):
    """AS's update is Q <- Q + alpha * [TD + beta * (f - Q)]: the critic term must move Q(o, a) toward
    f. The same AS-only run (same seed, task, steps, critic) once with a constant beta = 1 and once with
    beta = 0 (the loss is then the TD term alone, through the same train() loop); the mean |Q(o, a) - f|
    over the critic-labelled replay items of both runs, scored by each run's final network, must be
    much smaller with the AS term on. A flipped sign of the term in train() (Q pushed away from f) makes
    it grow instead. (Checking as_loss alone, or only that the weights differ, misses that.)"""
    bufs = []

    class Buffer(T.ReplayBuffer):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            bufs.append(self)

    monkeypatch.setattr(T, "ReplayBuffer", Buffer)
    task = "turn_on_tv"
    runs = {}
    for beta in (1.0, 0.0):
        args = _tiny(agent="vias_no_vi", task=task, seed=0, total_steps=200, eval_every=200, eval_episodes=1,
                     final_eval_episodes=1, target_update=50, beta_schedule="const", beta0=beta)
        critic = exact_critic(HouseholdDomain(task, gamma=args.gamma), T.critic_mode("vias_no_vi"))
        res = train(args, critic=critic)
        assert [r["beta"] for r in res["curve"]] == [beta, beta]
        runs[beta] = (res["model"], bufs[-1])
    # every (o, a, f) the critic labelled, in either run
    labelled = [np.flatnonzero(~np.isnan(rb.f[:len(rb)])) for _, rb in runs.values()]
    obs = torch.from_numpy(np.concatenate([rb.obs[i] for (_, rb), i in zip(runs.values(), labelled)]).astype(np.int64))
    act = torch.from_numpy(np.concatenate([rb.action[i] for (_, rb), i in zip(runs.values(), labelled)]))
    f = torch.from_numpy(np.concatenate([rb.f[i] for (_, rb), i in zip(runs.values(), labelled)]))
    assert len(f) >= 150 and float(f.std()) > 0.0  # labels of both runs, not all one value

    def gap(net):
        with torch.no_grad():
            return float((net(obs).gather(1, act[:, None])[:, 0] - f).abs().mean())

    with_as, td_only = gap(runs[1.0][0]), gap(runs[0.0][0])
    assert with_as < 0.5 * td_only, (with_as, td_only)
