"""``vias-household``: train one agent, or run one of the seed paper's household experiments.

    vias-household train --task setup_table --agent vias --total-steps 10000 --out results/household/one
    vias-household fig3 --seeds 5 --workers 2          # TDQN, R Shaping, Q Shaping, VIAS on 3 tasks
    vias-household fig4 --seeds 5 --workers 2          # VIAS vs w/o AS vs w/o VI (reuses fig3's VIAS runs)
    vias-household ratio --seeds 5 --workers 2         # steps to 0.9: fig3's VIAS vs TDQN given 3x the budget
    vias-household table2 --seeds 3 --workers 2        # VIAS under sim-clean / sim-noisy / sim-poor (+ real LLMs if keys)
    vias-household llm-policy --episodes 100           # LLM-as-policy vs the VIAS-trained policy
    vias-household export --run results/household/runs/sim-noisy/setup_table/vias/seed0
    vias-household play --policy results/household/runs/sim-noisy/setup_table/vias/seed0/export/policy.onnx
    vias-household bench                               # text-world steps/s

Experiments are resumable: rerun the same command and completed runs are skipped. Outputs go under
``--out`` (default results/household). The default critic ``sim-noisy`` is SIMULATED (privileged
planner values plus noise), not an LLM.

A setting no run can use (``--as-every 0``, an unknown ``--tasks`` name, ``--set`` of an unknown
key, of a run's identity (seed, task, agent, critic, out, critic_cache) or of a value of the wrong
type) is a one-line ``vias-household: error: ...`` and exit status 2, before anything runs.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from dataclasses import dataclass, field
from typing import Annotated

import tyro

from vias.training.household.experiments import Grid, fig3, fig4, llm_policy, parse_overrides, ratio_experiment, table2
from vias.training.household.train import FINAL_SEED_BASE, Args, ArgsError, train
from vias.training.household.world import TASKS


@dataclass
class GridArgs:
    """What every experiment takes: where, which seeds and tasks, the runs' settings."""

    out: str = "results/household"
    """output root: runs/, critic_cache.sqlite and one folder per experiment"""
    seeds: int = 5
    """seeds per (task, agent); the paper used 10"""
    seed_start: int = 0
    """first seed (e.g. --seed-start 10 --seeds 10: a fresh set 10-19; outputs go to <experiment>_seeds10-19)"""
    tasks: tuple[str, ...] = TASKS
    steps_scale: float = 1.0
    """multiply each task's environment-step budget"""
    set: tuple[str, ...] = ()
    """extra train Args for every run, as key=value, read by the field's type (e.g. --set eval_episodes=5
    beta0=0.5 double_dqn=true); seed, task, agent, critic, out and critic_cache are the grid's"""

    def grid(self) -> Grid:
        # only the experiments that train have workers and force, only those of one critic a critic
        overrides = parse_overrides(self.set)
        return Grid(out=self.out, tasks=tuple(self.tasks), seeds=self.seeds, seed_start=self.seed_start,
                    critic=getattr(self, "critic", Grid.critic), workers=getattr(self, "workers", 1),
                    steps_scale=self.steps_scale, overrides=overrides, force=getattr(self, "force", False))


@dataclass
class TrainingGridArgs(GridArgs):
    workers: int = 1
    """training processes in parallel (one torch thread each)"""
    force: bool = False
    """rerun runs that are already complete"""


@dataclass
class ExperimentArgs(TrainingGridArgs):
    critic: str = "sim-noisy"
    """critic spec (sim-* are SIMULATED)"""


@dataclass
class CurveArgs(ExperimentArgs):
    agents: tuple[str, ...] = ()
    """only these of the experiment's agents (default: all), e.g. --agents rshape to rerun one baseline;
    the outputs then show only them and go to their own folder (fig3_agents-rshape), beside the whole figure's"""


@dataclass
class Table2Args(TrainingGridArgs):  # its critics are --critics, so no --critic
    seeds: int = 3
    critics: tuple[str, ...] = ()
    """critic specs to compare (default: real LLMs whose API key is set, then sim-clean, sim-noisy, sim-poor)"""


@dataclass
class RatioArgs(ExperimentArgs):
    mult: float = 3.0
    """TDQN's budget as a multiple of each task's Fig 3 budget (3 = enough to test the 1/3 target)"""
    all_tasks: bool = False
    """also run TDQN on tasks where VIAS's mean curve never reached 0.9 (no ratio exists there)"""


@dataclass
class PolicyArgs(GridArgs):  # trains nothing, so no --workers or --force
    critic: str = "sim-noisy"
    """the critic of the Fig 3 VIAS runs whose policies are compared (sim-* are SIMULATED)"""
    episodes: int = 100
    """episodes per task for each policy"""
    choosers: tuple[str, ...] = ()
    """LLM-as-policy backends (default: --critic and sim-clean)"""


@dataclass
class ExportArgs:
    run: str
    """a run directory holding model.pt and result.json"""
    out: str | None = None
    """output folder (default: <run>/export)"""


@dataclass
class PlayArgs:
    policy: str
    """an exported policy.onnx (vias-household export); task, tokenizer and actions come from its metadata"""
    episodes: int = 100
    """greedy episodes to run"""
    seed_base: int = FINAL_SEED_BASE
    """first episode seed (default: the training's final-evaluation episodes, so the success rate is
    the run's final_success_100)"""
    show: int = 0
    """print the transcript (observation text, chosen action) of the first N episodes"""
    out: str | None = None
    """also write the summary and the shown transcripts as JSON to this file"""


@dataclass
class BenchArgs:
    steps: int = 100_000
    """environment steps per task"""


def main(argv: list[str] | None = None) -> None:
    try:
        cmd = tyro.extras.subcommand_cli_from_dict(
            {
                "train": Args,
                "fig3": CurveArgs,
                "fig4": CurveArgs,
                "ratio": RatioArgs,
                "table2": Table2Args,
                "llm-policy": PolicyArgs,
                "export": ExportArgs,
                "play": PlayArgs,
                "bench": BenchArgs,
            },
            args=argv,
            description=__doc__.replace("``", ""),  # the module docstring, without its reST literal marks
            prog="vias-household",
        )
        _dispatch(cmd, argv)
    except ArgsError as exc:  # a setting no run can use (Args / Grid checks): one line, like argparse
        print(f"vias-household: error: {exc}", file=sys.stderr)
        sys.exit(2)


def _dispatch(cmd, argv) -> None:
    name = _subcommand(argv)
    if isinstance(cmd, Args):
        # train() checks the settings before anything else (ArgsError, caught in main)
        if not cmd.out:
            print("vias-household train: no --out given, so the model and result.json are not saved "
                  "(only printed below)", file=sys.stderr)
        res = train(cmd, progress=lambda s, n: print(f"step {s}/{n}", flush=True))
        res.pop("model")
        print(json.dumps({k: v for k, v in res.items() if k not in ("curve", "args")}, indent=1))
    elif isinstance(cmd, Table2Args):
        table2(cmd.grid(), list(cmd.critics) or None)
    elif isinstance(cmd, RatioArgs):
        ratio_experiment(cmd.grid(), cmd.mult, cmd.all_tasks)
    elif isinstance(cmd, PolicyArgs):
        llm_policy(cmd.grid(), cmd.episodes, list(cmd.choosers) or None)
    elif isinstance(cmd, CurveArgs):
        (fig3 if name == "fig3" else fig4)(cmd.grid(), cmd.agents)
    elif isinstance(cmd, ExportArgs):
        from vias.training.household.export import export_run  # noqa: PLC0415

        print(json.dumps(export_run(cmd.run, cmd.out), indent=1))
    elif isinstance(cmd, PlayArgs):
        _play(cmd)
    elif isinstance(cmd, BenchArgs):
        from vias.training.household.bench import main as bench  # noqa: PLC0415

        bench(cmd.steps)


def _play(cmd: PlayArgs) -> None:
    from vias.training.household.play import HouseholdOnnxPolicy, HouseholdPolicyError, play  # noqa: PLC0415

    for flag, value, least in (("--episodes", cmd.episodes, 1), ("--show", cmd.show, 0), ("--seed-base", cmd.seed_base, 0)):
        if value < least:
            raise ArgsError(f"{flag} must be >= {least}, got {value}")
    try:
        policy = HouseholdOnnxPolicy(cmd.policy)
    except HouseholdPolicyError as e:
        raise ArgsError(f"--policy {e}") from None
    from tqdm import tqdm  # noqa: PLC0415

    with tqdm(total=cmd.episodes, desc=f"play {policy.task}", unit="ep", file=sys.stderr, leave=False) as bar:
        res = play(policy, cmd.episodes, cmd.seed_base, record=cmd.show, progress=lambda i, n: bar.update(1))
    for lg in res["logs"][: cmd.show]:
        print(f"--- episode seed {lg.episode_seed}: {'success' if lg.success else 'no success'} in {lg.steps} steps")
        for t, (text, action) in enumerate(lg.transcript, 1):
            print(f"[{t}] " + text.replace("\n", "\n    "))
            print(f"    -> {action}")
    critic = res["critic"] or "none"
    simulated = " (SIMULATED)" if critic.startswith("sim") else ""
    steps = f", {res['mean_steps_success']:.1f} steps per success" if res["successes"] else ""
    print(f"{res['task']}: {res['successes']}/{res['episodes']} episodes succeeded ({res['success_rate']:.2f}), episode seeds "
          f"{res['seed_base']}..{res['seed_base'] + res['episodes'] - 1}{steps}; policy {res['policy']} (agent {res['agent']}, "
          f"seed {res['seed']}, critic {critic}{simulated})")
    if cmd.out:
        from dataclasses import asdict  # noqa: PLC0415

        from vias.training.files import write_json_atomic  # noqa: PLC0415

        summary = {k: v for k, v in res.items() if k != "logs"}
        summary["shown"] = [asdict(lg) for lg in res["logs"][: cmd.show]]
        summary["episode_success"] = [lg.success for lg in res["logs"]]
        write_json_atomic(Path(cmd.out), summary, indent=1)


def _subcommand(argv) -> str:
    args = sys.argv[1:] if argv is None else argv
    return next((a for a in args if not a.startswith("-")), "")


__all__ = ["main"]
_ = (Annotated, field)

if __name__ == "__main__":  # python -m vias.training.household.cli, as the other CLIs allow
    main()
