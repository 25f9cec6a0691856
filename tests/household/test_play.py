"""vias-household play: an exported policy.onnx acts in the text world through ONNX Runtime alone."""

import json
from pathlib import Path

import numpy as np
import onnx
import pytest

from vias.runtime.config import REPO_ROOT
from vias.training.household.cli import main
from vias.training.household.env import HouseholdEnv
from vias.training.household.export import export_run
from vias.training.household.play import HouseholdOnnxPolicy, HouseholdPolicyError, play
from vias.training.household.train import FINAL_SEED_BASE, Args, greedy_action, train

FINAL_EPISODES = 12


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    run = tmp_path_factory.mktemp("play") / "run"
    # big enough to succeed on some final episodes and fail on others (0.75 with this seed)
    res = train(Args(task="setup_table", agent="vias", seed=1, total_steps=5000, learning_starts=50, eval_every=1000, eval_episodes=2,
                     final_eval_episodes=FINAL_EPISODES, d0_size=1024, vi_updates=1000, batch_size=32, buffer_size=5000, hidden=64,
                     critic_batch=32, out=str(run)))
    rep = export_run(run)
    return run, res, Path(rep["onnx"])


def test_play_reproduces_the_runs_final_evaluation_action_for_action(exported):
    """On the training's final-evaluation episodes the ONNX policy takes the torch policy's actions
    step for step, so its success rate is the run's final_success_100; and it is deterministic."""
    run, res, onnx_path = exported
    policy = HouseholdOnnxPolicy(onnx_path)
    out = play(policy, FINAL_EPISODES, FINAL_SEED_BASE)
    assert out["task"] == "setup_table" and out["agent"] == "vias" and out["episodes"] == FINAL_EPISODES
    assert out["success_rate"] == res["final_success_100"]
    assert 0 < out["successes"] < FINAL_EPISODES  # both outcomes occur, so the equality says something
    q = res["model"].eval()
    env = HouseholdEnv("setup_table")
    steps = 0
    for lg in out["logs"]:
        obs, _ = env.reset(options={"episode_seed": lg.episode_seed})
        torch_actions = []
        for _ in range(env.world.step_limit):
            a = greedy_action(q, obs["tokens"], obs["action_mask"])
            torch_actions.append(a)
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
        assert lg.actions == torch_actions and lg.success == bool(term)
        steps += len(torch_actions)
    assert steps > FINAL_EPISODES  # the check compared whole episodes, not just first actions
    again = play(HouseholdOnnxPolicy(onnx_path), FINAL_EPISODES, FINAL_SEED_BASE)
    assert [lg.actions for lg in again["logs"]] == [lg.actions for lg in out["logs"]]


def test_play_cli_prints_transcripts_and_a_summary_and_writes_json(exported, capsys, tmp_path):
    _, res, onnx_path = exported
    main(["play", "--policy", str(onnx_path), "--episodes", "3", "--show", "1", "--out", str(tmp_path / "play.json")])
    text = capsys.readouterr().out
    assert text.startswith(f"--- episode seed {FINAL_SEED_BASE}: ")
    assert "[1] " in text and "    -> " in text
    summary = json.loads((tmp_path / "play.json").read_text())
    last = text.strip().splitlines()[-1]
    assert last.startswith(f"setup_table: {summary['successes']}/3 episodes succeeded") and "critic simulated:" in last
    assert "(SIMULATED)" in last
    assert len(summary["episode_success"]) == 3 and len(summary["shown"]) == 1
    shown = summary["shown"][0]
    assert len(shown["transcript"]) == shown["steps"] == len(shown["actions"])


def _one_line_error(capsys, argv, *words):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and err.startswith("vias-household: error: --policy ") and "\n" not in err, err
    for w in words:
        assert w in err, err


def test_files_that_cannot_act_in_the_household_world_are_refused_with_one_line(exported, capsys, tmp_path):
    _, _, onnx_path = exported
    _one_line_error(capsys, ["play", "--policy", str(tmp_path / "none.onnx")], "no such file", "vias-household export")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    _one_line_error(capsys, ["play", "--policy", str(tmp_path / "junk.onnx")], "not an ONNX model")
    _one_line_error(capsys, ["play", "--policy", str(REPO_ROOT / "models/policies/grab_vias_ppo.onnx")],
                    "metadata format is None", "vias-household-tdqn-v1")
    model = onnx.load(str(onnx_path))
    meta = {m.key: m for m in model.metadata_props}
    actions = json.loads(meta["actions"].value)
    meta["actions"].value = json.dumps(actions[:3] + ["walk to the moon"] + actions[4:])
    onnx.save(model, str(tmp_path / "other_world.onnx"))
    _one_line_error(capsys, ["play", "--policy", str(tmp_path / "other_world.onnx")], "first difference at index 3",
                    "exported for another world")
    meta["actions"].value = json.dumps(actions)
    meta["task"].value = "prepare_food"
    onnx.save(model, str(tmp_path / "other_task.onnx"))
    _one_line_error(capsys, ["play", "--policy", str(tmp_path / "other_task.onnx")], "not this prepare_food world's")
    with pytest.raises(SystemExit):
        main(["play", "--policy", str(onnx_path), "--episodes", "0"])
    assert "--episodes must be >= 1, got 0" in capsys.readouterr().err


def test_an_action_the_graph_chooses_outside_the_mask_is_refused_at_load(exported, tmp_path, monkeypatch):
    """The probe at load: a graph whose chosen action is not valid in the probe state is no policy
    for this world (here simulated by a session that answers an invalid index)."""
    _, _, onnx_path = exported
    policy = HouseholdOnnxPolicy(onnx_path)
    obs, _ = policy.env.reset(options={"episode_seed": 0})
    invalid = int(np.flatnonzero(obs["action_mask"] == 0)[0])
    monkeypatch.setattr(HouseholdOnnxPolicy, "act", lambda self, t, m: invalid)
    with pytest.raises(HouseholdPolicyError, match=f"chose action {invalid}, which is not valid"):
        HouseholdOnnxPolicy(onnx_path)


def test_a_policy_trained_without_a_critic_says_so(exported, capsys, tmp_path):
    """export writes a run's missing critic (TDQN) as the string "None"; play names it "none" (null in its JSON)."""
    _, _, onnx_path = exported
    model = onnx.load(str(onnx_path))
    next(m for m in model.metadata_props if m.key == "critic").value = "None"
    onnx.save(model, str(tmp_path / "tdqn.onnx"))
    main(["play", "--policy", str(tmp_path / "tdqn.onnx"), "--episodes", "1", "--out", str(tmp_path / "tdqn.json")])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.endswith("critic none)") and "SIMULATED" not in last
    assert json.loads((tmp_path / "tdqn.json").read_text())["critic"] is None
