"""Bad settings are one-line errors, run folders are complete or not, experiment outputs are written
atomically, the curve ends at the last step, and LLM-as-policy only uses runs made with its settings."""

import json
import os
from dataclasses import asdict, replace

import pytest

from vias.training.files import write_json_atomic, write_text_atomic
from vias.training.household import experiments as E
from vias.training.household.cli import ExperimentArgs, main
from vias.training.household.experiments import Grid, run_args, run_dir
from vias.training.household.train import Args, agent_revision, train
from vias.training.tdqn import beta_schedule

TINY = dict(total_steps=300, learning_starts=50, eval_every=100, eval_episodes=2, final_eval_episodes=3,
            d0_size=64, vi_updates=20, batch_size=16, buffer_size=1000, hidden=32, critic_batch=8)
GRID_SET = dict(eval_every=100, eval_episodes=2, final_eval_episodes=2, d0_size=64, vi_updates=10,
                learning_starts=50, hidden=32, batch_size=16)


# fig3 options that keep a grid tiny (were a check missing, the test would finish fast, and fail)
SMALL = ["--tasks", "setup_table", "--seeds", "1", "--steps-scale", "0.001", "--set", "d0_size=64", "vi_updates=10",
         "eval_episodes=1", "final_eval_episodes=1", "learning_starts=5", "hidden=16"]


def _tiny(**kw):
    return Args(**{**TINY, **kw})


def _one_line_error(capsys, argv, *words):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2, err
    assert err.startswith("vias-household: error: ") and "\n" not in err, err
    for w in words:
        assert w in err, err
    return err


# --- fix 1: a folder is complete only with its own run's result.json ----------------------------
class _Stop(Exception):
    pass


def test_an_interrupted_rerun_leaves_no_old_result_json(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "result.json").write_text(json.dumps({"stale": True}))

    def stop(step, total):
        raise _Stop

    with pytest.raises(_Stop):  # interrupted at the first evaluation, before any file of its own is written
        train(_tiny(agent="vias", out=str(out)), progress=stop)
    assert not (out / "result.json").exists()


# --- fix 2: --set reads values by the field's type and keeps the grid's identity ----------------
def test_set_values_are_read_by_their_field_type():
    g = ExperimentArgs(set=("double_dqn=false", "explore_repeats=No", "d0_by_template=TRUE", "eval_episodes=5",
                            "beta0=0.5", "subgoal_reward=1", "repeat_key=situation")).grid()
    assert g.overrides == {"double_dqn": False, "explore_repeats": False, "d0_by_template": True,
                           "eval_episodes": 5, "beta0": 0.5, "subgoal_reward": 1.0, "repeat_key": "situation"}
    assert type(g.overrides["double_dqn"]) is bool and type(g.overrides["subgoal_reward"]) is float


@pytest.mark.parametrize("kv", ["seed=3", "task=prepare_food", "agent=tdqn", "critic=sim-clean", "out=/tmp/x",
                                "critic_cache=x.sqlite"])
def test_set_refuses_the_runs_identity(kv):
    with pytest.raises(ValueError, match="cannot be overridden"):
        ExperimentArgs(set=(kv,)).grid()


@pytest.mark.parametrize("kv, words", [("no_such_key=1", "unknown train setting"), ("eval_episodes=1.5", "integer"),
                                       ("double_dqn=maybe", "true or false"), ("beta0=lots", "number"),
                                       ("repeat_key=state", "observation, situation"), ("eval_episodes", "key=value")])
def test_set_wrong_key_or_value_is_a_one_line_error(kv, words, capsys, tmp_path):
    _one_line_error(capsys, ["fig3", "--out", str(tmp_path), *SMALL, kv], words)
    assert not any(tmp_path.iterdir())  # nothing ran


# --- fix 4: settings no run can use -------------------------------------------------------------
@pytest.mark.parametrize("kw, name", [
    (dict(agent="vias_no_vi", as_every=0), "as_every"), (dict(train_freq=0), "train_freq"),
    (dict(eval_every=0), "eval_every"), (dict(target_update=0), "target_update"),
    (dict(eval_episodes=0), "eval_episodes"), (dict(final_eval_episodes=0), "final_eval_episodes"),
    (dict(agent="vias_no_vi", beta_half_life=0), "beta_half_life"), (dict(agent="vias", d0_size=0), "d0_size"),
    (dict(agent="vias_no_as", d0_size=0), "d0_size"),
    # from a review (18 Dec): a negative lr reached Adam after result.json was deleted, a traceback
    (dict(lr=-1.0), "lr must be a positive number"), (dict(lr=float("nan")), "lr must be a positive number"),
    (dict(seed=-1), "seed must be >= 0"), (dict(gamma=0.0), "gamma must be in"),
    (dict(agent="vias", buffer_size=7, critic_batch=8, as_every=1), r"buffer_size must be >= critic_batch \* as_every = 8 for agent vias"),
])
def test_unusable_settings_fail_before_any_file_is_touched(kw, name, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "result.json").write_text("{}")
    with pytest.raises(ValueError, match=name):
        train(_tiny(**{"agent": "tdqn", **kw}, out=str(out)))
    assert [p.name for p in out.iterdir()] == ["result.json"]


def test_d0_size_only_matters_for_agents_with_vi():
    assert train(_tiny(agent="tdqn", d0_size=0, total_steps=100))["curve"]


def test_beta_schedule_refuses_a_zero_period():
    with pytest.raises(ValueError, match="half-life"):
        beta_schedule("exp", 1.0, 10, half_life=0)
    with pytest.raises(ValueError, match="duration"):
        beta_schedule("linear", 1.0, 10, duration=0)


def test_cli_train_bad_setting_is_a_one_line_error(capsys, tmp_path):
    _one_line_error(capsys, ["train", "--agent", "tdqn", "--target-update", "0", "--out", str(tmp_path / "r")],
                    "target_update")
    assert not (tmp_path / "r").exists()


def test_cli_train_with_a_critic_that_cannot_be_made_keeps_the_finished_run(capsys, tmp_path, monkeypatch):
    """A typo in --critic or an LLM critic without its key was a traceback, after the run folder's
    result.json (a finished run's completion mark) had been deleted."""
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    run = tmp_path / "r"
    run.mkdir()
    write_json_atomic(run / "result.json", {"finished": True})
    for spec, says in (("openai:gpt-4o", "needs an API key"), ("sim-nosy", "unknown critic spec")):
        _one_line_error(capsys, ["train", "--agent", "vias", "--critic", spec, "--out", str(run)], f"--critic {spec}", says)
        assert json.loads((run / "result.json").read_text()) == {"finished": True}
        assert sorted(p.name for p in run.iterdir()) == ["result.json"]


def test_export_of_a_folder_that_is_no_finished_run_is_a_one_line_error(capsys, tmp_path):
    _one_line_error(capsys, ["export", "--run", str(tmp_path / "missing")], "no result.json there")
    run = tmp_path / "run"
    run.mkdir()
    (run / "model.pt").write_bytes(b"")
    (run / "result.json").write_text("{not json")
    _one_line_error(capsys, ["export", "--run", str(run)], "result.json is not a training result")


def test_llm_policy_without_vias_runs_says_so(capsys, tmp_path):
    """The VIAS rows were dropped silently when --out held no Fig 3 runs."""
    main(["llm-policy", "--out", str(tmp_path), "--tasks", "setup_table", "--episodes", "1"])
    assert "no finished Fig 3 VIAS run" in capsys.readouterr().err
    md = (tmp_path / "llm_policy" / "llm_policy.md").read_text()
    assert "No finished VIAS run was found for setup_table" in md and "VIAS-trained TDQN" not in md.split("|---")[-1]


def test_unknown_task_is_a_one_line_error(capsys, tmp_path):
    with pytest.raises(ValueError, match="setup-table"):
        Grid(tasks=("setup-table",))
    _one_line_error(capsys, ["fig3", "--out", str(tmp_path), "--tasks", "setup-table"], "unknown task", "setup_table")
    _one_line_error(capsys, ["fig3", "--out", str(tmp_path), *SMALL, "eval_every=0"], "eval_every")
    assert not any(tmp_path.iterdir())


# --- fix 7: the curve ends at the last step -----------------------------------------------------
def test_curve_ends_at_total_steps_when_not_a_multiple_of_eval_every():
    res = train(_tiny(agent="tdqn", total_steps=250))
    assert [r["step"] for r in res["curve"]] == [0, 100, 200, 250]
    assert res["final_success"] == res["curve"][-1]["success_rate"]


# --- fix 5: LLM-as-policy uses complete runs made with the grid's settings ----------------------
def test_llm_policy_uses_only_complete_runs_with_the_grids_settings(tmp_path):
    grid = Grid(out=str(tmp_path), tasks=("setup_table",), seeds=1, steps_scale=0.02, overrides=GRID_SET)
    train(run_args(grid, grid.critic, "setup_table", "vias", 0))
    rows = E.llm_policy(grid, episodes=2, choosers=["sim-clean"])["rows"]
    assert [r["policy"] for r in rows] == ["LLM-as-policy (sim-clean)", "VIAS-trained TDQN (1 seeds)"]
    # the same folder under other settings: refused, not mixed in
    other = replace(grid, overrides={**GRID_SET, "eval_episodes": 3})
    with pytest.raises(SystemExit, match="other settings"):
        E.llm_policy(other, episodes=2, choosers=["sim-clean"])
    # model.pt without result.json is an unfinished run: not a policy, and no crash
    (run_dir(grid, grid.critic, "setup_table", "vias", 0) / "result.json").unlink()
    rows = E.llm_policy(grid, episodes=2, choosers=["sim-clean"])["rows"]
    assert [r["policy"] for r in rows] == ["LLM-as-policy (sim-clean)"]


# --- fix 8: experiment outputs are replaced atomically ------------------------------------------
def _fake_runs(grid, jobs):
    """result.json files that run_grid takes as complete runs (no training)."""
    for critic, task, agent, seed in jobs:
        args = run_args(grid, critic, task, agent, seed)
        curve = [{"step": s, "success_rate": 0.5 * s / args.total_steps} for s in (0, args.total_steps)]
        res = {"task": task, "agent": agent, "agent_revision": agent_revision(agent), "seed": seed,
               "critic": f"simulated:{critic}", "curve": curve,
               "steps_to_0.9": None, "final_success": curve[-1]["success_rate"], "final_success_100": 0.5,
               "wall_s": 1.0, "args": asdict(args)}
        os.makedirs(args.out)
        write_json_atomic(os.path.join(args.out, "result.json"), res)


def test_experiment_outputs_are_replaced_atomically(tmp_path):
    grid = Grid(out=str(tmp_path), tasks=("setup_table",), seeds=1, overrides=GRID_SET)
    critics = ["sim-clean", "sim-noisy"]
    _fake_runs(grid, [(grid.critic, "setup_table", a, 0) for a in ("tdqn", "rshape", "qshape", "vias")]
               + [("sim-clean", "setup_table", "vias", 0)])

    def run_all():
        E.fig3(grid)
        E.table2(grid, critics)
        E.ratio_experiment(grid, mult=2)  # VIAS never reaches 0.9 here: no TDQN run

    run_all()
    names = {"fig3": ["fig3.csv", "fig3.md", "fig3.png"], "table2": ["table2.csv", "table2.md", "table2.png"],
             "ratio": ["ratio.csv", "ratio.md", "ratio.png", "ratio_curves.csv"]}
    paths = [tmp_path / d / n for d, ns in names.items() for n in ns]
    for p in paths:  # a reader holding the old file (here: a hard link to it) keeps the whole old file
        os.link(p, p.with_name(p.name + ".old"))
    old = {p: p.read_bytes() for p in paths}
    run_all()
    for p in paths:
        assert os.stat(p).st_ino != os.stat(p.with_name(p.name + ".old")).st_ino, f"{p.name} was rewritten in place"
        assert p.with_name(p.name + ".old").read_bytes() == old[p]
    assert not list(tmp_path.rglob("*.tmp"))
    assert (tmp_path / "fig3" / "fig3.csv").read_bytes().count(b"\r\n") == 1 + 4 * 2  # csv's line ends, kept


def test_write_text_atomic_keeps_the_old_file_when_writing_fails(tmp_path):
    p = tmp_path / "x.md"
    write_text_atomic(p, "old\n")
    with pytest.raises(TypeError):
        write_text_atomic(p, 123)  # fails while writing the temporary file
    assert p.read_text() == "old\n" and sorted(q.name for q in tmp_path.iterdir()) == ["x.md"]
    write_text_atomic(p, "a\r\nb\n", newline="")
    assert p.read_bytes() == b"a\r\nb\n"


# --- from a review of the household code (18 Dec) ----------------------------------------------
class _GarbageCritic:
    """A critic whose every answer failed to parse."""

    def __init__(self, domain, mode):
        self.domain, self.mode = domain, mode

    def evaluate(self, items):
        import numpy as np

        from vias.training.critic.base import CriticResult, Provenance

        provs = [Provenance("p", "I cannot say", 0.0, False, False, "garbage", "garbage", "v", 0.0, 0, 0, "no number")
                 for _ in items]
        return CriticResult(np.zeros(len(items), np.float32), provs)

    def stats(self):
        return {}


def test_a_critic_that_never_answers_in_form_is_one_error_not_a_crash_in_pretraining():
    from vias.training.household.domain import HouseholdDomain
    from vias.training.critic import CriticMode
    from vias.training.household.train import ArgsError

    critic = _GarbageCritic(HouseholdDomain("setup_table"), CriticMode.Q)
    with pytest.raises(ArgsError, match=r"none of the 64 Value Initialization answers parsed .*'I cannot say'"):
        train(_tiny(agent="vias"), critic=critic)


def test_a_grid_checks_its_critic_before_any_run_trains(capsys, tmp_path, monkeypatch):
    """A bad --critic was found at the grid's first critic run, after the TDQN runs before it."""
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    _one_line_error(capsys, ["fig3", "--out", str(tmp_path), *SMALL, "--critic", "sim-nosy"], "--critic sim-nosy", "unknown critic spec")
    _one_line_error(capsys, ["fig3", "--out", str(tmp_path), *SMALL, "--critic", "openai:gpt-4o"], "needs an API key")
    assert not (tmp_path / "runs").exists()  # no TDQN run trained first


def test_llm_policy_with_a_chooser_that_cannot_be_made_is_one_line(capsys, tmp_path):
    _one_line_error(capsys, ["llm-policy", "--out", str(tmp_path), "--tasks", "setup_table", "--episodes", "1",
                             "--choosers", "bogus"], "--choosers bogus", "unknown critic spec")
    _one_line_error(capsys, ["llm-policy", "--out", str(tmp_path), "--tasks", "setup_table", "--episodes", "1",
                             "--critic", "bogus"], "--critic bogus")
    _one_line_error(capsys, ["llm-policy", "--out", str(tmp_path), "--tasks", "setup_table", "--episodes", "1",
                             "--choosers", "sim-clean", "sim-clean"], "lists 'sim-clean' twice")


def test_a_task_listed_twice_is_refused_not_trained_and_counted_twice(capsys, tmp_path):
    _one_line_error(capsys, ["fig3", "--out", str(tmp_path), *SMALL, "--tasks", "setup_table", "setup_table"],
                    "'setup_table' is listed twice")
    with pytest.raises(ValueError, match="lists 'sim-clean' twice"):
        E.table2(Grid(out=str(tmp_path), tasks=("setup_table",), seeds=1), ["sim-clean", "sim-clean"])
    assert not (tmp_path / "runs").exists()


def test_export_of_a_run_whose_model_does_not_load_is_a_one_line_error(capsys, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "model.pt").write_bytes(b"not a torch file")
    write_json_atomic(run / "result.json", {"args": {"task": "setup_table", "hidden": 32}})
    _one_line_error(capsys, ["export", "--run", str(run)], "model.pt is not a TDQN model")
    write_json_atomic(run / "result.json", {"args": {"task": "no_such_task", "hidden": 32}})
    _one_line_error(capsys, ["export", "--run", str(run)], "names task 'no_such_task'")


def test_steps_scale_rounds_the_budget():
    g = Grid(steps_scale=0.57, tasks=("setup_table",))
    assert run_args(g, "sim-noisy", "setup_table", "tdqn", 0).total_steps == 5700  # int() made it 5,699


def test_a_mean_curve_of_exactly_0_9_reaches_0_9():
    """Ten per-seed rates whose mean is 0.9 can add up to 0.8999999999999998 in floating point."""
    rates = [0.8, 0.9, 0.9, 1.0, 1.0, 0.8, 1.0, 1.0, 1.0, 0.6]
    assert sum(rates) / 10 < 0.9  # the round-off this guards against
    rs = [{"task": "setup_table", "agent": "vias", "critic": "sim-noisy", "wall_s": 1.0, "final_success_100": r,
           "steps_to_0.9": None, "curve": [{"step": 0, "success_rate": 0.0}, {"step": 100, "success_rate": r}]}
          for r in rates]
    t = E.curves_table(rs, key=lambda r: r["agent"])[("setup_table", "vias")]
    assert t["mean_curve_steps_to_0.9"] == 100


def test_a_subset_of_agents_writes_its_own_folder_not_over_the_whole_figure(capsys, tmp_path):
    (tmp_path / "fig3").mkdir()
    (tmp_path / "fig3" / "fig3.md").write_text("the whole figure")
    main(["fig3", "--out", str(tmp_path), *SMALL, "--agents", "tdqn"])
    assert (tmp_path / "fig3" / "fig3.md").read_text() == "the whole figure"
    assert "| TDQN |" in (tmp_path / "fig3_agents-tdqn" / "fig3.md").read_text()


def test_rebuilding_figures_from_complete_runs_needs_no_critic(capsys, tmp_path, monkeypatch):
    """The up-front critic check covers only the runs to train: a figure rebuilt from complete runs
    of an LLM critic must not ask for its key."""
    main(["fig3", "--out", str(tmp_path), *SMALL, "--agents", "qshape"])
    capsys.readouterr()
    calls = []
    monkeypatch.setattr(E, "critic_problem", lambda spec: calls.append(spec) or "needs an API key")
    main(["fig3", "--out", str(tmp_path), *SMALL, "--agents", "qshape"])  # complete: nothing to train
    assert calls == []
    _one_line_error(capsys, ["fig3", "--out", str(tmp_path), *SMALL, "--agents", "qshape", "--force"], "needs an API key")
    assert calls == ["sim-noisy"]


def test_cli_help_is_plain_text_without_rest_literal_marks(capsys):
    """The module docstring is the --help text; its reST ``literal`` marks are left out there."""
    with pytest.raises(SystemExit) as ex:
        main(["--help"])
    assert ex.value.code == 0
    out = capsys.readouterr().out
    assert "vias-household: train one agent" in out and "--out (default results/household)" in out
    assert "``" not in out


def test_a_finished_runs_progress_line_shows_the_summaries_final_success():
    """The line showed the curve's last point (10 episodes) under the name "final", while the
    summaries' final success is the 100 final episodes."""
    res = {"task": "setup_table", "agent": "vias", "seed": 0, "final_success": 0.9, "final_success_100": 0.97, "wall_s": 12.3,
           "args": {"final_eval_episodes": 100}}
    assert E._short(res) == "setup_table/vias/s0: final success 0.97 (100 episodes) (12s)"
    old = {k: v for k, v in res.items() if k != "final_success_100"}
    assert E._short(old) == "setup_table/vias/s0: last curve point 0.90 (12s)"
