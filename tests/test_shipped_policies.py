"""The shipped ONNX policies in models/policies/: what their metadata and the README claim of them
still holds on the current code (tasks, controller, physics)."""

import dataclasses
import json

import pytest

from vias.runtime.config import REPO_ROOT, load_profile
from vias.runtime.loop import run
from vias.runtime.policy import OnnxPolicy
from vias.training.ppo_ned import Args, evaluate

SHIPPED = sorted((REPO_ROOT / "models" / "policies").glob("*.onnx"))
ARGS_FIELDS = {f.name for f in dataclasses.fields(Args)}  # the recorded options plain training knows (not the critic's)


def test_the_four_policies_are_shipped():
    assert [p.name for p in SHIPPED] == ["grab_ppo.onnx", "grab_vias_ppo.onnx", "put_ppo.onnx", "put_vias_ppo.onnx"]


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_a_shipped_file_still_scores_what_its_metadata_records(path):
    """The file's recorded evaluation, re-run with its recorded protocol (its own env, 50 seeded
    episodes) on the current code, to the last printed digit. A change that moves a shipped
    policy's figure fails here: the 17 Dec hand-over fix moved the old put_ppo.onnx's mean return
    from 6.179 to 6.165 with its success unchanged, which a tolerance would have let through.
    Exact agreement holds for the pinned mujoco / onnxruntime builds on this machine type (CI's);
    a CPU with other float kernels can differ by an episode (a 1e-7 relative change of put_ppo's
    actions moves it from 45/50 to 46/50, found by a review)."""
    pol = OnnxPolicy(path)
    m = pol.metadata
    assert m["vias.eval_protocol"].startswith("50 randomized episodes, seeds 10000..10049, exported ONNX policy")
    recorded = json.loads(m["vias.args"])
    args = Args(**{k: v for k, v in recorded.items() if k in ARGS_FIELDS})
    ret, succ = evaluate(pol, args, 50, seed0=10_000)
    assert (f"{succ:.3f}", f"{ret:.3f}") == (m["vias.eval_success_rate"], m["vias.eval_mean_return"])
    assert succ >= 0.9  # issue 2's target for a shipped policy, in its own env


def test_the_default_pair_meets_the_success_target_in_the_runtime():
    """Issue 5's target for the VIAS-trained pair that ned_sim runs: Grab then Put through the
    runtime, each skill >= 90 % of 50 randomized episodes (Put over the episodes whose Grab
    succeeded), on seed 0, the README's first row (deterministic: the same episodes every run)."""
    prof = load_profile("ned_sim")
    prof = dataclasses.replace(prof, logging=dataclasses.replace(prof.logging, enabled=False))
    s = run(prof, seed=0, episodes=50)
    grabs = [o.success for o in s.outcomes if o.task == "grab"]
    puts = [o.success for o in s.outcomes if o.task == "put"]
    assert len(grabs) == 50 and len(puts) == sum(grabs) and s.faults == {}
    assert sum(grabs) >= 45 and sum(puts) >= 0.9 * len(puts), (sum(grabs), sum(puts), len(puts))
