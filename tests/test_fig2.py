"""Fig 2 runner: the real CLI with tiny budgets; outputs written, reruns resume."""

import json
import subprocess
import sys

import numpy as np

from vias.runtime.config import REPO_ROOT


def test_fig2_smoke_and_resume(tmp_path):
    args = [sys.executable, "-m", "vias.training.fig2", "--tasks", "grab", "--seeds", "1", "--total-timesteps", "512",
            "--eval-every", "256", "--eval-episodes", "1", "--n-envs", "2", "--workers", "1", "--out", str(tmp_path)]
    r = subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    for name in ("fig2.csv", "fig2.png", "fig2.md"):
        assert (tmp_path / name).stat().st_size > 0, name
    md = (tmp_path / "fig2.md").read_text()
    assert "SIMULATED" in md and "| grab | ppo | 1 |" in md and "| grab | vias | 1 |" in md
    rows = (tmp_path / "fig2.csv").read_text().splitlines()
    # default curve: training episodes per rollout; 2 envs x 256 steps = one rollout of 512 steps
    assert rows[0].startswith("task,agent,timesteps,mean_return,std_return") and len(rows) == 1 + 2 * 1
    train_rows = (tmp_path / "grab_ppo_seed0" / "train_curve.csv").read_text().splitlines()
    assert train_rows[0] == "timesteps,mean_return,success_rate,episodes" and train_rows[1].startswith("512,")
    assert int(train_rows[1].split(",")[-1]) == 4  # 100-tick episodes: 2 finished in each env
    from matplotlib.image import imread

    assert imread(tmp_path / "fig2.png").shape[0] == 2 * 4 * 120  # two rows of panels: return, training success
    # the deterministic-evaluation grid is still written, and --curve eval aggregates it instead
    # (aggregation takes the runs' settings flags too: runs made with other settings are left out)
    ev = subprocess.run([*args, "--aggregate-only", "--curve", "eval"], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert ev.returncode == 0, ev.stderr[-2000:]
    rows = (tmp_path / "fig2.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 3  # 2 agents x evaluations at 0, 256, 512
    assert imread(tmp_path / "fig2.png").shape[0] == 4 * 120  # the evaluation grid has no success curve: one row
    again = subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)
    assert again.returncode == 0
    assert (again.stdout + again.stderr).count("skipped (done)") == 2  # resumed: nothing retrained


def test_aggregate_only_trains_nothing(tmp_path):
    """With no finished run there is nothing to aggregate: one error line, no run folder, no empty
    summary (it used to write empty fig2.{md,csv,png})."""
    r = subprocess.run([sys.executable, "-m", "vias.training.fig2", "--aggregate-only", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert r.returncode == 1 and r.stderr.startswith("vias-fig2: no complete seed with these settings"), r.stderr[-2000:]
    assert r.stderr.count("\n") == 1
    assert not list(tmp_path.iterdir())  # no run directories, no summary


def test_a_completed_run_with_other_settings_is_not_reused(tmp_path):
    base = [sys.executable, "-m", "vias.training.fig2", "--tasks", "grab", "--agents", "ppo", "--seeds", "1", "--total-timesteps", "256",
            "--n-envs", "2", "--workers", "1", "--out", str(tmp_path)]
    r = subprocess.run(base, capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    other = subprocess.run([*base, "--gae-lambda", "0.9"], capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)
    out = other.stdout + other.stderr
    assert "was made with other settings" in out and "skipped (done)" not in out
    assert other.returncode == 1 and "1 of 1 runs failed" in other.stderr  # a failed run fails the command
    assert "made with other settings: use another --out or delete those run folders" in other.stderr
    # nothing was made with the new settings: the summary of the finished run is kept, not replaced
    # by an empty one (it was), and the output names the run left out
    assert "no complete seed with these settings" in other.stdout and "left out, made with other settings: grab/ppo/seed0" in other.stdout
    kept = {name: (tmp_path / name).read_bytes() for name in ("fig2.md", "fig2.csv", "fig2.png")}
    assert b"gae_lambda 0.95;" in kept["fig2.md"]  # the first run's settings (the default), not 0.9
    again = subprocess.run([sys.executable, "-m", "vias.training.fig2", "--aggregate-only", "--tasks", "grab", "--agents", "ppo",
                            "--seeds", "1", "--gae-lambda", "0.9", "--out", str(tmp_path)], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert again.returncode == 1 and "grab/ppo/seed0" in again.stderr
    assert {name: (tmp_path / name).read_bytes() for name in kept} == kept


def test_reward_options_enter_the_settings_only_off_their_defaults():
    """Runs made before --reward/--norm-reward existed stay reusable; a sparse run is never mistaken for one."""
    from vias.training.fig2 import Args, run_settings

    dense = run_settings("put", "vias", 0, Args())
    assert "reward" not in dense and "norm_reward" not in dense and "f_scale" not in dense
    sparse = run_settings("put", "vias", 0, Args(reward="sparse", norm_reward=False, f_map="fixed", f_scale=10.0))
    assert sparse["reward"] == "sparse" and sparse["norm_reward"] is False
    assert sparse["f_map"] == "fixed" and sparse["f_scale"] == 10.0
    assert run_settings("put", "ppo", 0, Args(reward="sparse", norm_reward=False))["reward"] == "sparse"  # both agents
    assert "critic_gamma" not in dense and run_settings("grab", "vias", 0, Args(critic_gamma=0.98))["critic_gamma"] == 0.98
    assert "critic_gamma" not in run_settings("grab", "ppo", 0, Args(critic_gamma=0.98))  # PPO has no critic
    assert "layout" not in dense  # every committed run: the random layout
    for agent in ("ppo", "vias", "vias_vi"):
        assert run_settings("grab", agent, 0, Args(layout="fixed"))["layout"] == "fixed"


def test_a_later_change_of_a_default_never_matches_old_runs(monkeypatch):
    """An option added later is left out of the settings at the value every earlier run had, a fixed
    value, not the option's current default: were the default changed, the new runs would record it
    and never be reused for (or aggregated with) the old ones."""
    from vias.training import vias_ppo
    from vias.training.fig2 import SETTINGS_BEFORE_OPTION, Args, run_settings

    monkeypatch.setattr(vias_ppo.Args, "critic_gamma", 0.98)  # as if the default had moved
    monkeypatch.setattr(vias_ppo.Args, "invalid_feedback", "skip")
    new = run_settings("grab", "vias", 0, Args(critic_gamma=0.98, invalid_feedback="skip"))
    assert new["critic_gamma"] == 0.98 and new["invalid_feedback"] == "skip"
    old = run_settings("grab", "vias", 0, Args(critic_gamma=0.9, invalid_feedback="fallback"))
    assert "critic_gamma" not in old and "invalid_feedback" not in old
    assert SETTINGS_BEFORE_OPTION == {"reward": "dense", "norm_reward": True, "layout": "random", "f_map": "affine", "critic_gamma": 0.9,
                                      "invalid_feedback": "fallback"}


def test_a_run_folder_held_by_another_process_is_not_trained_again(tmp_path):
    """Two vias-fig2 on one --out would train the same unfinished run at once; the second is refused
    while the first holds the run's lock, and the run is usable again once it is released."""
    import pytest

    from vias.training.fig2 import Args, run_lock, run_one, run_path

    a = Args(tasks=("put",), agents=("ppo",), seeds=1, out=str(tmp_path))
    _fake_run(tmp_path, "put", "ppo", [0.0] * 3, args=a)
    with run_lock(run_path(tmp_path, "put", "ppo", 0)):  # another fd: flock conflicts even within one process
        with pytest.raises(RuntimeError, match="being trained by another process"):
            run_one("put", "ppo", 0, a)
    assert run_one("put", "ppo", 0, a)["skipped"] is True


def _fake_run(out, task, agent, success_rates, episodes=10, seed=0, args=None):
    """A finished run with known curves, recorded with the settings ``args`` (default: Args()) give."""
    from vias.training.fig2 import Args, run_settings

    d = out / f"{task}_{agent}_seed{seed}"
    d.mkdir(parents=True)
    rows = ["timesteps,mean_return,success_rate,episodes"]
    rows += [f"{(i + 1) * 1024},{10.0 * r:.1f},{r},{episodes}" for i, r in enumerate(success_rates)]
    (d / "train_curve.csv").write_text("\n".join(rows) + "\n")
    settings = run_settings(task, agent, seed, args or Args())
    (d / "result.json").write_text(json.dumps({"eval_success_rate": success_rates[-1], "wall_seconds": 1.0, "settings": settings}))


def test_training_success_table_counts_successes_and_steps_to_each_level(tmp_path):
    """Known curves in, known table rows out: PPO never succeeds, VIAS succeeds in every episode from
    rollout 11 on, so its 10-point average reaches 0.5 at rollout 15 and 0.9 at rollout 19."""
    from vias.training.fig2 import Args, aggregate

    _fake_run(tmp_path, "put", "ppo", [0.0] * 20)
    _fake_run(tmp_path, "put", "vias", [0.0] * 10 + [1.0] * 10)
    md = aggregate(Args(tasks=("put",), seeds=1, out=str(tmp_path)))
    assert "| put | ppo | 1 | 0 / 200 | 0.00 | never (> 20480) | never (> 20480) |" in md
    assert f"| put | vias | 1 | 100 / 200 | 1.00 | {15 * 1024} | {19 * 1024} |" in md


def test_half_of_ppos_gain_is_not_a_level_when_ppo_gained_nothing(tmp_path):
    """PPO ending lower than it began made "half of PPO's gain" a level below its start, reached by
    both agents at the first point: a ratio of 1.00 that said nothing (from a review)."""
    from vias.training.fig2 import Args, aggregate

    _fake_run(tmp_path, "put", "ppo", [0.5] * 10 + [0.1] * 10)  # mean return 5 falling to 1
    _fake_run(tmp_path, "put", "vias", [0.5] * 20)
    md = aggregate(Args(tasks=("put",), seeds=1, out=str(tmp_path)))
    row = next(line for line in md.splitlines() if line.startswith("| put | vias |"))
    assert row.endswith("| - (PPO gained nothing: 3.00) | - |"), row
    _fake_run(tmp_path / "up", "put", "ppo", [0.0] * 10 + [0.5] * 10)  # and a PPO that learns keeps the column
    _fake_run(tmp_path / "up", "put", "vias", [0.0] * 5 + [0.5] * 15)
    md = aggregate(Args(tasks=("put",), seeds=1, out=str(tmp_path / "up")))
    assert "| put | vias | 1 | 5.00 +- 0.00 | 0.50 | 15360 | 0.75 | 10240 (2.50) | 0.67 |" in md, md


def test_seed_start_selects_the_seeds_aggregated(tmp_path):
    from vias.training.fig2 import Args, aggregate

    for agent in ("ppo", "vias"):
        _fake_run(tmp_path, "put", agent, [0.0] * 20, seed=0)
        _fake_run(tmp_path, "put", agent, [1.0] * 20, seed=1)
    md = aggregate(Args(tasks=("put",), seeds=1, seed_start=1, out=str(tmp_path)))
    assert "1 seed requested (1..1)" in md
    assert "| put | vias | 1 | 200 / 200 | 1.00 |" in md  # seed 1's runs, not seed 0's


def test_a_bad_critic_gamma_is_refused_before_any_run(tmp_path):
    for module in ("vias.training.fig2", "vias.training.vias_ppo"):
        r = subprocess.run([sys.executable, "-m", module, "--critic-gamma", "1.5", "--run-dir" if module.endswith("ppo") else "--out",
                            str(tmp_path / module)], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
        assert r.returncode == 2 and "--critic-gamma must be in (0, 1], got 1.5" in r.stderr, (module, r.stderr[-500:])
        assert not (tmp_path / module).exists() or not any((tmp_path / module).iterdir())  # nothing trained


def test_settings_that_cannot_make_a_figure_are_refused_before_any_run(tmp_path):
    from vias.training.fig2 import Args, args_problem

    assert args_problem(Args()) is None
    assert "--eval-every" in args_problem(Args(curve="eval"))  # it used to fail only after all the training
    assert args_problem(Args(curve="eval", eval_every=256)) is None
    sparse_fixed = dict(reward="sparse", f_map="fixed")
    assert "--no-norm-reward" in args_problem(Args(**sparse_fixed))  # f_hat would be divided by a ~0 return scale
    assert args_problem(Args(**sparse_fixed, norm_reward=False)) is None
    assert args_problem(Args(**sparse_fixed, agents=("ppo",))) is None  # PPO alone maps no f
    # each used to pass: M = 0 failed at the first step of every VIAS run (modulo by zero) while the
    # PPO runs trained; beta0 = -1 divides by zero; 0 smoothing points made every table cell nan
    for bad, flag in ((dict(every_m=0), "--every-m"), (dict(every_m=-2), "--every-m"), (dict(beta0=-1.0), "--beta0"),
                      (dict(beta0=float("nan")), "--beta0"), (dict(beta_decay_fraction=-0.5), "--beta-decay-fraction"),
                      (dict(beta_decay_fraction=float("inf")), "--beta-decay-fraction"),
                      (dict(f_map="fixed", f_scale=0.0), "--f-scale"), (dict(smooth_points=0), "--smooth-points"),
                      (dict(seeds=0), "--seeds"), (dict(workers=0), "--workers"), (dict(total_timesteps=0), "--total-timesteps"),
                      # from a review: the training scripts refuse these, but fig2 calls train() directly, so they
                      # passed (-1 evaluated at every step; 0 episodes made every point NaN; a negative seed failed
                      # in every worker; a repeated task trained each run twice at once)
                      (dict(eval_every=-1), "--eval-every"), (dict(eval_every=256, eval_episodes=0), "--eval-episodes"),
                      (dict(seed_start=-3), "--seed-start"), (dict(seed_start=2**32 - 2, seeds=5), "--seed-start"),
                      (dict(tasks=("grab", "grab")), "--tasks"), (dict(agents=("ppo", "vias", "ppo")), "--agents")):
        assert flag in (args_problem(Args(**bad)) or ""), bad
    assert args_problem(Args(eval_every=0, eval_episodes=0)) is None  # no evaluation grid: the episodes are unused
    assert args_problem(Args(every_m=0, agents=("ppo",))) is None  # PPO alone queries no critic
    assert args_problem(Args(beta0=0.0, beta_decay_fraction=0.0)) is None  # beta = 0 is plain PPO: allowed
    assert args_problem(Args(beta_decay_fraction=1.6)) is None  # a slope only: beta above 0 at the end
    for module, flag in (("vias.training.fig2", "--out"), ("vias.training.vias_ppo", "--run-dir")):
        r = subprocess.run([sys.executable, "-m", module, "--reward", "sparse", "--f-map", "fixed", flag, str(tmp_path / module)],
                           capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
        assert r.returncode == 2 and "needs --no-norm-reward" in r.stderr, (module, r.stderr[-500:])
        assert not (tmp_path / module).exists() or not any((tmp_path / module).iterdir())


def test_a_level_ppo_never_reaches_has_no_ratio():
    """It read 1.00 (NaN > 0 is false, so the fallback for PPO itself applied)."""
    from vias.training.fig2 import _reach_cells

    steps = np.array([1024, 2048, 3072])
    _, ratio = _reach_cells(steps, np.array([0.0, 1.0, 2.0]), steps, np.array([0.0, np.nan, np.nan]), 1.5, 1, is_ppo=False)
    assert ratio == "-"
    _, ratio = _reach_cells(steps, np.array([0.0, 1.0, 2.0]), steps, np.array([0.0, 2.0, 2.0]), 1.5, 1, is_ppo=False)
    assert ratio == "1.50"  # VIAS at 3072, PPO at 2048
    assert _reach_cells(steps, np.array([0.0, 1.0, 2.0]), steps, np.array([0.0, 1.0, 2.0]), 1.5, 1, is_ppo=True)[1] == "1.00"


def test_vias_training_refuses_bad_shaping_settings_before_making_a_run_folder(tmp_path):
    from vias.training.vias_ppo import Args, vias_args_problem

    assert vias_args_problem(Args()) is None
    assert "--beta-min" in vias_args_problem(Args(beta_min=-0.5))
    assert "--vi-samples" in vias_args_problem(Args(vi_samples=-1))
    r = subprocess.run([sys.executable, "-m", "vias.training.vias_ppo", "--every-m", "0", "--run-dir", str(tmp_path / "run")],
                       capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert r.returncode == 2 and "--every-m must be >= 1" in r.stderr, r.stderr[-500:]
    assert not (tmp_path / "run").exists()


def test_a_run_stopped_before_fig2_recorded_its_settings_is_retrained_not_refused(tmp_path):
    """Training writes its own result.json first; fig2 adds the settings after. A run killed between
    the two is unfinished: retrained on resume, and neither aggregated nor reported as made with
    other settings."""
    import pytest

    from vias.training.fig2 import Args, NothingToAggregate, aggregate, complete_seeds, run_one

    a = Args(tasks=("grab",), agents=("ppo",), seeds=1, total_timesteps=256, n_envs=2, workers=1, out=str(tmp_path))
    d = tmp_path / "grab_ppo_seed0"
    d.mkdir()
    (d / "result.json").write_text(json.dumps({"task": "grab", "algo": "ppo", "seed": 0}))  # as train() leaves it
    other = []
    assert complete_seeds(tmp_path, "grab", a, other) == [] and other == []
    with pytest.raises(NothingToAggregate) as nothing:  # unfinished: nothing to aggregate, and not "other settings"
        aggregate(a)
    assert "left out" not in str(nothing.value)
    res = run_one("grab", "ppo", 0, a)
    assert not res.get("skipped") and res["settings"]["total_timesteps"] == 256
    assert json.loads((d / "result.json").read_text())["settings"] == res["settings"]
    assert not list(d.glob("*.tmp"))  # written through a temporary file, renamed over the old one
    assert complete_seeds(tmp_path, "grab", a) == [0]
    md = aggregate(a)
    assert f"Code version of the runs (`vias.code_version`): {res['code_version']} (1 runs)." in md


def test_the_summary_says_when_the_runs_were_trained_by_different_code(tmp_path):
    from vias.training.fig2 import Args, aggregate

    _fake_run(tmp_path, "put", "ppo", [0.0] * 20)
    _fake_run(tmp_path, "put", "vias", [1.0] * 20)
    r = tmp_path / "put_vias_seed0" / "result.json"
    r.write_text(json.dumps(json.loads(r.read_text()) | {"code_version": "abc123"}))
    md = aggregate(Args(tasks=("put",), seeds=1, out=str(tmp_path)))
    assert "abc123 (1 runs), not recorded (1 runs) -- **more than one: the runs were trained by different code**." in md
    # a run whose result.json predates the key: the version its exported policy records
    import onnx
    from onnx import TensorProto, helper

    g = helper.make_graph([helper.make_node("Identity", ["obs"], ["actions"])], "g",
                          [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, 2])],
                          [helper.make_tensor_value_info("actions", TensorProto.FLOAT, [1, 2])])
    m = helper.make_model(g)
    helper.set_model_props(m, {"vias.code_version": "abc123"})
    onnx.save(m, str(tmp_path / "put_ppo_seed0" / "put_ppo.onnx"))
    md = aggregate(Args(tasks=("put",), seeds=1, out=str(tmp_path)))
    assert "Code version of the runs (`vias.code_version`): abc123 (2 runs)." in md


def test_wall_time_and_code_version_count_only_the_runs_aggregated(tmp_path):
    """A one-seed summary over an --out that holds more seeds sums that seed's runs only."""
    from vias.training.fig2 import Args, aggregate

    for seed in (0, 1, 2):
        for agent in ("ppo", "vias"):
            _fake_run(tmp_path, "put", agent, [0.0] * 20, seed=seed)
    md = aggregate(Args(tasks=("put",), seeds=1, seed_start=1, out=str(tmp_path)))
    assert "Sum of per-run wall time: 0.0 min over 2 runs." in md
    assert "Code version of the runs (`vias.code_version`): not recorded (2 runs)." in md
    md = aggregate(Args(tasks=("put",), seeds=3, out=str(tmp_path)))
    assert "over 6 runs." in md


def test_an_aggregation_without_ppo_still_reports_each_agents_return_and_success(tmp_path):
    """``--agents vias`` alone (e.g. VIAS under another critic, PPO's runs being unchanged by it) has
    no PPO level to reach, but its final return and final-policy success belong in the table."""
    from vias.training.fig2 import Args, aggregate

    _fake_run(tmp_path, "put", "vias", [0.0] * 10 + [1.0] * 10, args=Args(agents=("vias",)))
    md = aggregate(Args(tasks=("put",), agents=("vias",), seeds=1, out=str(tmp_path)))
    assert "| put | vias | 1 | 10.00 +- 0.00 | 1.00 | - | - | - | - |" in md


def test_the_final_returns_spread_is_over_the_seeds_smoothed_finals_and_the_header_names_the_critic(tmp_path):
    """The +- beside the (smoothed) final mean return is the std of the seeds' smoothed finals, the
    same measure; it used to be the std of the last raw points. Seed 0's return is 0 for 19 rollouts,
    then 10; seed 1's is 1 throughout. Both 10-point smoothed finals are 1.0 (spread 0), where the
    last raw points (10 and 1) have std 4.5."""
    from vias.training.fig2 import Args, aggregate, final_spread

    _fake_run(tmp_path, "put", "vias", [0.0] * 19 + [1.0], seed=0, args=Args(agents=("vias",), critic="sim-clean"))
    _fake_run(tmp_path, "put", "vias", [0.1] * 20, seed=1, args=Args(agents=("vias",), critic="sim-clean"))
    md = aggregate(Args(tasks=("put",), agents=("vias",), seeds=2, critic="sim-clean", out=str(tmp_path)))
    assert "| put | vias | 2 | 1.00 +- 0.00 |" in md
    assert final_spread(__import__("numpy").array([[0.0, 2.0], [0.0, 4.0]]), 1) == 1.0
    head = md.splitlines()[0]
    # sim-clean has no noise beyond rounding; the arm's domain has no confusable states
    assert "`sim-clean` (SIMULATED from privileged simulator state, not an LLM: sigma 0, bias +0, answers rounded to 0.01" in head
    assert "noise" not in head and "confusion" not in head

    def summary(name, **kw):  # a run made with these settings, in a folder of its own, aggregated
        a = Args(tasks=("put",), agents=("vias",), seeds=1, out=str(tmp_path / name), **kw)
        _fake_run(tmp_path / name, "put", "vias", [0.1] * 20, args=a)
        return aggregate(a)

    noisy = summary("noisy").splitlines()[0]
    assert "sigma 0.1" in noisy and "confusion rate (5%) has no effect on the arm" in noisy
    llm = summary("llm", critic="openai:gpt-4o").splitlines()[0]
    assert "`openai:gpt-4o` (an LLM backend)" in llm and "SIMULATED" not in llm
    assert "every 2,048 steps" in summary("wide", n_envs=8)


def test_plot_curves_overlays_groups_and_prints_their_figures(tmp_path):
    """tools/plot_curves.py: known curves in, known table rows and a PNG out; bad input is one line."""
    for seed in (0, 1):
        _fake_run(tmp_path / "a", "put", "vias", [0.0] * 10 + [1.0] * 10, seed=seed)
        _fake_run(tmp_path / "b", "put", "vias", [0.0] * 20, seed=seed)
    tool = [sys.executable, str(REPO_ROOT / "tools" / "plot_curves.py")]
    png = tmp_path / "cmp.png"
    r = subprocess.run([*tool, "--out", str(png), f"good={tmp_path}/a/*/train_curve.csv", f"flat, f = 0={tmp_path}/b/*/train_curve.csv"],
                       capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert r.returncode == 0, r.stderr
    assert f"| good | 2 | 200 / 400 | 10.00 | 1.00 | {15 * 1024} | {19 * 1024} |" in r.stdout
    # a label may hold an "=" (the group splits at the last one)
    assert "| flat, f = 0 | 2 | 0 / 400 | 0.00 | 0.00 | never (> 20480) | never (> 20480) |" in r.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for bad, says in ((["--out", str(png), f"x={tmp_path}/none*"], "no file matches"), (["--out", str(png), "nolabel"], "LABEL=GLOB"),
                      (["--out", str(tmp_path / "x.jpg"), f"x={tmp_path}/a/*/train_curve.csv"], ".png")):
        r = subprocess.run([*tool, *bad], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
        assert r.returncode != 0 and says in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_seeds_recorded_at_different_steps_are_refused_not_averaged(tmp_path):
    """A rollout in which no episode finished writes no curve row, so two seeds' row k can be
    different steps; they were averaged at the first seed's steps (a 'steps to success' at a step
    one seed has no data for). fig2 and plot_curves now refuse them with one line."""
    import pytest

    from vias.training.fig2 import Args, CurveMismatch, aggregate

    _fake_run(tmp_path, "put", "ppo", [0.0] * 5, seed=0)
    _fake_run(tmp_path, "put", "ppo", [0.0] * 5, seed=1)
    d = tmp_path / "put_ppo_seed1" / "train_curve.csv"
    rows = d.read_text().splitlines()
    d.write_text("\n".join([rows[0], *(r.replace(r.split(",")[0], str(int(r.split(",")[0]) + 2048), 1) for r in rows[1:])]) + "\n")
    with pytest.raises(CurveMismatch, match="put/ppo/seed0 and put/ppo/seed1 are recorded at different steps"):
        aggregate(Args(tasks=("put",), agents=("ppo",), seeds=2, out=str(tmp_path)))
    r = subprocess.run([sys.executable, str(REPO_ROOT / "tools" / "plot_curves.py"), "--out", str(tmp_path / "x.png"),
                        f"a={tmp_path}/put_ppo_seed*/train_curve.csv"], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert r.returncode == 1 and "recorded at different steps" in r.stderr and "Traceback" not in r.stderr
    assert "put_ppo_seed0/train_curve.csv and " in r.stderr  # the files, not list positions


def test_the_summary_names_the_machines_the_runs_were_trained_on(tmp_path):
    """Torch training is deterministic per machine only (the same code gave Fig 2 another first
    rollout on another VM), so a summary over runs from two machines says they are not paired."""
    from vias.training.fig2 import Args, aggregate

    for agent, machine in (("ppo", "cpu A, AVX512"), ("vias", "cpu B, AVX2")):
        _fake_run(tmp_path, "put", agent, [0.0] * 3)
        res = tmp_path / f"put_{agent}_seed0" / "result.json"
        res.write_text(json.dumps(json.loads(res.read_text()) | {"platform": machine}))
    md = aggregate(Args(tasks=("put",), seeds=1, out=str(tmp_path)))
    assert "Machine of the runs (`platform`): cpu A, AVX512 (1 runs), cpu B, AVX2 (1 runs) -- **more than one" in md


def test_the_headline_columns_from_known_curves(tmp_path):
    """Steps to PPO's final mean return, steps to half of PPO's gain and both ratios, worked out by
    hand. 3-point trailing average. PPO's return is 0.5 i at rollout i = 0..19: smoothed final 9.0,
    half of the gain 4.5, reached at i = 19 and i = 10. VIAS's is min(i, 10): smoothed 9.0 first at
    i = 10 (8, 9, 10), 4.5 at i = 6 (4, 5, 6). Raw points would give i = 9 and i = 5."""
    from vias.training.fig2 import Args, aggregate

    _fake_run(tmp_path, "grab", "ppo", [0.05 * i for i in range(20)])
    _fake_run(tmp_path, "grab", "vias", [min(i, 10) / 10 for i in range(20)])
    md = aggregate(Args(tasks=("grab",), seeds=1, smooth_points=3, out=str(tmp_path)))
    step = lambda i: (i + 1) * 1024  # noqa: E731 - rollout i ends at this step
    assert f"| grab | ppo | 1 | 9.00 +- 0.00 | 0.95 | {step(19)} | 1.00 | {step(10)} (4.50) | 1.00 |" in md
    vias_row = f"| grab | vias | 1 | 10.00 +- 0.00 | 1.00 | {step(10)} | {step(10) / step(19):.2f} | {step(6)} (4.50) | {step(6) / step(10):.2f} |"
    assert vias_row in md, md
    assert vias_row == "| grab | vias | 1 | 10.00 +- 0.00 | 1.00 | 11264 | 0.55 | 7168 (4.50) | 0.64 |"
    # an agent that never reaches PPO's final return: "never", and no ratio
    _fake_run(tmp_path, "put", "ppo", [0.05 * i for i in range(20)])
    _fake_run(tmp_path, "put", "vias", [0.02 * i for i in range(20)])
    md = aggregate(Args(tasks=("put",), seeds=1, smooth_points=3, out=str(tmp_path)))
    assert f"| put | vias | 1 | 3.60 +- 0.00 | 0.38 | never (> {step(19)}) | - |" in md


def test_a_simulated_critic_spec_is_never_labelled_an_llm(tmp_path):
    from vias.training.fig2 import critic_text

    assert "SIMULATED" in critic_text("simulated") and "LLM backend" not in critic_text("simulated")
    assert "(an LLM backend)" in critic_text("anthropic:claude-x")


def test_a_critic_that_cannot_be_made_is_refused_before_any_run(tmp_path, monkeypatch):
    """A typo in --critic, or an LLM critic without its key, failed every VIAS run after the PPO runs
    had trained (vias-fig2), or left an empty run folder and a traceback (vias-train-vias-ppo)."""
    env = {k: v for k, v in __import__("os").environ.items() if k != "OPENAI_API_KEY"}
    for spec, says in (("sim-nosy", "unknown critic spec 'sim-nosy'"), ("openai:gpt-4o", "needs an API key")):
        r = subprocess.run([sys.executable, "-m", "vias.training.vias_ppo", "--critic", spec, "--run-dir", str(tmp_path / "run")],
                           capture_output=True, text=True, timeout=120, cwd=REPO_ROOT, env=env)
        assert r.returncode == 2 and r.stderr.startswith(f"vias-train-vias-ppo: error: --critic {spec}: ") and says in r.stderr, r.stderr[-800:]
        assert "Traceback" not in r.stderr and not (tmp_path / "run").exists()
        r = subprocess.run([sys.executable, "-m", "vias.training.fig2", "--critic", spec, "--seeds", "1", "--total-timesteps", "256",
                            "--out", str(tmp_path / "fig")], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT, env=env)
        assert r.returncode == 2 and f"vias-fig2: error: --critic {spec}: " in r.stderr and "Traceback" not in r.stderr, r.stderr[-800:]
        assert not any((tmp_path / "fig").glob("*_seed0"))  # no run was trained
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"garbage" * 1000)
    r = subprocess.run([sys.executable, "-m", "vias.training.vias_ppo", "--cache", str(junk), "--run-dir", str(tmp_path / "run")],
                       capture_output=True, text=True, timeout=120, cwd=REPO_ROOT, env=env)
    assert r.returncode == 2 and f"vias-train-vias-ppo: error: --cache {junk}: " in r.stderr and "Traceback" not in r.stderr, r.stderr[-800:]
    assert not (tmp_path / "run").exists()


def test_ctrl_c_is_one_line_and_keeps_the_runs_for_a_resume(tmp_path):
    """Ctrl-C printed three chained tracebacks (21 frames) from the process pool."""
    import os
    import signal
    import time

    p = subprocess.Popen([sys.executable, "-m", "vias.training.fig2", "--tasks", "grab", "--agents", "ppo", "--seeds", "2",
                          "--total-timesteps", "200000", "--n-envs", "2", "--workers", "2", "--out", str(tmp_path)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True, cwd=REPO_ROOT)
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob("grab_ppo_seed*")) and time.monotonic() < deadline:  # the runs have started
        time.sleep(0.5)
    time.sleep(3)
    os.killpg(p.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
    _, err = p.communicate(timeout=120)
    assert p.returncode == 1 and "Traceback" not in err, err[-3000:]
    assert err.strip().splitlines()[-1] == ("vias-fig2: interrupted; every finished run is kept, and the same command resumes "
                                           "with the rest")


def test_unknown_tasks_or_agents_are_refused_before_any_run_and_make_no_folder(tmp_path):
    """--tasks grap started the pool, failed every run one by one and left their folders behind."""
    for flags, says in ((["--tasks", "grap"], "--tasks: unknown 'grap' (known: grab, put)"),
                        (["--agents", "foo"], "--agents: unknown 'foo' (known: ppo, vias, vias_vi)")):
        r = subprocess.run([sys.executable, "-m", "vias.training.fig2", *flags, "--seeds", "1", "--out", str(tmp_path / "out")],
                           capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
        assert r.returncode == 2 and r.stderr.strip() == f"vias-fig2: error: {says}", r.stderr[-800:]
        assert not (tmp_path / "out").exists()


def test_the_vias_vi_agent_initializes_v_before_the_same_shaping(tmp_path):
    """--agents vias_vi: VIAS with Value Initialization of V on --vi-samples states; the count is part
    of the run's settings, the VI fit is in result.json and the summary names it. With
    --vi-samples 0 it would be the vias agent under another name, and is refused."""
    base = [sys.executable, "-m", "vias.training.fig2", "--tasks", "grab", "--agents", "vias_vi", "--seeds", "1", "--total-timesteps", "512",
            "--n-envs", "2", "--workers", "1", "--out", str(tmp_path / "out")]
    r = subprocess.run([*base, "--vi-samples", "64"], capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((tmp_path / "out" / "grab_vias_vi_seed0" / "result.json").read_text())
    assert res["settings"]["vi_samples"] == 64 and res["vi_labels"] == 64 and res["vi_final_mse"] < res["vi_initial_mse"]
    assert res["critic_stats"]["queries"] == 64 + 512  # VI's labels, then AS on every step
    md = (tmp_path / "out" / "fig2.md").read_text()
    assert "| grab | vias_vi | 1 |" in md and "Value Initialization on 64 random-action states" in md
    bad = subprocess.run([*base, "--vi-samples", "0"], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert bad.returncode == 2 and bad.stderr.strip() == "vias-fig2: error: --vi-samples must be >= 1 for the vias_vi agent, got 0"



def test_plot_curves_reference_gives_vias_fig2s_figures_for_any_runs(tmp_path):
    """tools/plot_curves.py --reference ppo on the committed fixed-layout pilot's run folders gives
    the numbers of that pilot's own fig2.md (vias-fig2's summary of the same runs): final return and
    spread, final-policy success, steps to PPO's final return and to half its gain, the ratio there.
    A --reference that names no group is one error line."""
    import re

    tool = [sys.executable, str(REPO_ROOT / "tools" / "plot_curves.py")]
    res = REPO_ROOT / "training" / "results" / "fig2_fixed_pilot"
    groups = [f"{agent}={res}/per_run/grab_{agent}_seed*/train_curve.csv" for agent in ("ppo", "vias")]
    out = subprocess.run([*tool, "--out", str(tmp_path / "c.png"), "--reference", "ppo", *groups], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "c.png").stat().st_size > 0
    fig2 = (res / "fig2.md").read_text()
    for agent in ("ppo", "vias"):
        want = re.search(rf"^\| grab \| {agent} \| 3 \| ([-\d.]+ \+- [\d.]+) \| ([\d.]+) \| (\d+|never \(> \d+\)) \| ([-\d.]+) \| (\d+) \([-\d.]+\) \| ([\d.]+) \|", fig2, re.M)
        got = re.search(rf"^\| {agent} \| [\d,]+ \| ([-\d.]+ \+- [\d.]+) \| ([\d.]+) \(.*\) \| (\d+|never \(> \d+\)) \(([-\d.]+)\) \| (\d+) \(([\d.]+)\) \|", out.stdout, re.M)
        assert want and got, out.stdout
        assert got.groups() == want.groups()
    assert "| vias | 150,528 | 10.17 +- 0.11 | 1.00 (1.00 / 1.00 / 1.00) | never (> 150528) (-) | 71680 (1.35) |" in out.stdout
    bad = subprocess.run([*tool, "--out", str(tmp_path / "d.png"), "--reference", "PPO", *groups], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--reference 'PPO' is not one of the groups' labels" in bad.stderr


def test_plot_curves_reference_on_known_curves(tmp_path):
    """--reference on known curves: a reference that rises from 0 to 10 (return = 10 x success)
    gives its final level 10 and half-gain level 5; a group that reaches 10 at rollout 15 (smoothed
    over 10 points) against the reference's 20 has ratio 0.75; a flat reference gained nothing, so
    no half-gain column; a seed without result.json shows "-" for the final-policy success."""
    tool = [sys.executable, str(REPO_ROOT / "tools" / "plot_curves.py")]
    for seed in (0, 1):
        _fake_run(tmp_path / "ref", "put", "ppo", [0.0] * 10 + [1.0] * 10, seed=seed)
        _fake_run(tmp_path / "fast", "put", "vias", [0.0] * 5 + [1.0] * 15, seed=seed)
        _fake_run(tmp_path / "flat", "put", "ppo", [0.0] * 20, seed=seed)
    (tmp_path / "fast" / "put_vias_seed1" / "result.json").unlink()
    r = subprocess.run([*tool, "--out", str(tmp_path / "a.png"), "--reference", "ref", f"ref={tmp_path}/ref/*/train_curve.csv",
                        f"fast={tmp_path}/fast/*/train_curve.csv"], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert r.returncode == 0, r.stderr
    assert "ref's final mean return 10.00; half of its gain 5.00 (from 0.00)" in r.stdout
    assert f"| ref | 20,480 | 10.00 +- 0.00 | 1.00 (1.00 / 1.00) | {20 * 1024} (1.00) | {15 * 1024} (1.00) |" in r.stdout
    assert f"| fast | 20,480 | 10.00 +- 0.00 | - | {15 * 1024} (0.75) | {10 * 1024} (0.67) |" in r.stdout
    r = subprocess.run([*tool, "--out", str(tmp_path / "b.png"), "--reference", "flat", f"flat={tmp_path}/flat/*/train_curve.csv",
                        f"ref={tmp_path}/ref/*/train_curve.csv"], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert r.returncode == 0, r.stderr
    assert "flat's final mean return 0.00; half of its gain 0.00 (from 0.00): it gained nothing" in r.stdout
    assert f"| ref | 20,480 | 10.00 +- 0.00 | 1.00 (1.00 / 1.00) | {1 * 1024} (1.00) | - |" in r.stdout
