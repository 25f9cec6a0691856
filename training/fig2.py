"""Fig 2 of the paper: learning curves of PPO vs VIAS-PPO (AS) on Grab and Put.

    vias-fig2 --seeds 5 --total-timesteps 150000 --workers 2

Each (task, agent, seed) run trains in its own process and writes ``<out>/<task>_<agent>_seed<k>/``
(``train_curve.csv`` with the learning curve, ``result.json`` when complete). A rerun skips completed
runs, so the command is resumable; a run folder is locked while it trains, so a second invocation on
the same ``--out`` is refused that run instead of training it twice at once. At the end the curves are aggregated into

- ``fig2.csv``: mean and std over seeds of the mean accumulated episode reward at each grid point;
- ``fig2.png``: the two panels with mean +- std bands, and (train curve) a row of training-success panels;
- ``fig2.md``: final returns, the steps VIAS needs to reach PPO's final mean return and their ratio,
  and (train curve) a training-success table: successful episodes and the steps to success 0.5 and 0.9.

Evaluation grid: the paper evaluated every 100 timesteps. By default (``--curve train``) a point
is recorded at the end of every PPO rollout (n_steps x n_envs = 1,024 steps): the mean
accumulated reward of the training episodes that finished in it (~10 episodes, the stochastic
policy, raw environment reward). It costs no extra environment steps, which keeps 20 runs within
the 2-core budget. ``--curve eval --eval-every N`` uses deterministic evaluations on separate
seeded episodes instead (each costs ``eval_episodes`` x 100 extra steps). The critic is whatever
``--critic`` names; by default the SIMULATED ``sim-noisy`` critic (privileged simulator state plus
noise), not an LLM.
"""

from __future__ import annotations

import csv
import io
import json
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from .ned_domain import gamma_c_problem
from .files import replacing, usage_error, write_json_atomic, write_text_atomic
from .vias_ppo import Args as VArgs
from .vias_ppo import critic_problem, f_map_text, vias_args_problem


@dataclass
class Args:
    tasks: tuple[str, ...] = ("grab", "put")
    """skills to learn: grab, put"""
    agents: tuple[str, ...] = ("ppo", "vias")
    """ppo (plain PPO), vias (VIAS-PPO: Adaptive Shaping of V by the critic) and/or vias_vi (the same
    with Value Initialization of V first, --vi-samples states; not in the paper's Fig 2)"""
    seeds: int = 5
    """seeds per (task, agent)"""
    seed_start: int = 0
    """first seed: runs use seeds seed_start .. seed_start + seeds - 1"""
    total_timesteps: int = 150_000
    """environment steps per run"""
    curve: Literal["train", "eval"] = "train"
    """"train": mean reward of the training episodes finished in each rollout (every n_steps*n_envs
    steps, 1,024 by default; free); "eval": deterministic evaluation every --eval-every steps"""
    eval_every: int = 0
    """deterministic evaluation grid [steps] (0: none; needed for --curve eval)"""
    eval_episodes: int = 5
    """episodes per point of --curve eval"""
    smooth_points: int = 10
    """curve points in the trailing moving average behind 'final return' and 'steps to reach'"""
    critic: str = "sim-noisy"
    """VIAS's critic: sim-clean | sim-noisy | sim-poor (SIMULATED from privileged state) or openai:<model>, ..."""
    critic_gamma: float = VArgs.critic_gamma
    """per-tick discount of the simulated critic's value (VIAS only)"""
    workers: int = 2
    """runs trained in parallel, one process each"""
    out: str = "results/fig2"
    """folder of the run folders and fig2.{csv,png,md}; rerunning the command there resumes"""
    aggregate_only: bool = False
    """only rebuild fig2.{csv,png,md} from the completed runs under --out"""
    n_envs: int = 4
    """parallel environments per run"""
    gae_lambda: float = 0.95
    """GAE lambda, the same for both agents"""
    every_m: int = VArgs.every_m
    """VIAS: query the critic every M steps of each env"""
    beta0: float = VArgs.beta0
    """VIAS: initial shaping weight"""
    beta_decay_fraction: float = VArgs.beta_decay_fraction
    """VIAS: beta falls linearly to 0 over this fraction of training (> 1: still above 0 at the end)"""
    shape_gae: bool = VArgs.shape_gae
    """VIAS: shape V inside GAE instead of its regression target (see vias-train-vias-ppo --help)"""
    f_map: Literal["affine", "calibrated", "fixed"] = VArgs.f_map
    """affine | calibrated | fixed: how VIAS maps f onto the return scale"""
    f_scale: float = VArgs.f_scale
    """--f-map fixed: the return f = 1 stands for [raw reward units]"""
    reward: Literal["dense", "sparse"] = VArgs.reward
    """the reward both agents learn from: the tasks' dense reward, or success bonus/failure penalty only"""
    norm_reward: bool = VArgs.norm_reward
    """VecNormalize reward scaling, for both agents"""
    layout: Literal["random", "fixed"] = VArgs.layout
    """block and placement point drawn every episode, or fixed at their regions' centres (the seed paper's set-up), for both agents"""
    invalid_feedback: Literal["fallback", "skip"] = VArgs.invalid_feedback
    """VIAS: shape with an unparsed answer's fallback 0 (the issue's rule), or skip that state"""
    vi_samples: int = 4096
    """vias_vi: random-action states labelled by the critic for Value Initialization"""


VIAS_AGENTS = ("vias", "vias_vi")  # the agents shaped by the critic
AGENTS = ("ppo", *VIAS_AGENTS)


def uses_critic(agents) -> bool:
    return bool(set(VIAS_AGENTS) & set(agents))


# Options added after the first runs, with the value every run made before the option existed had.
# Such an option enters a run's settings only when it differs from this value, so the earlier runs
# stay reusable. These are fixed values, not the options' current defaults: if a default ever
# changes, a new run at the new default still records it, and is never matched with an old run.
SETTINGS_BEFORE_OPTION = {"reward": "dense", "norm_reward": True, "layout": "random", "f_map": "affine", "critic_gamma": 0.9,
                          "invalid_feedback": "fallback"}


def run_settings(task: str, agent: str, seed: int, a: Args) -> dict:
    """Everything that determines one run's result; a completed run is reused only if these match."""
    common = dict(task=task, seed=seed, total_timesteps=a.total_timesteps, eval_every=a.eval_every, eval_episodes=a.eval_episodes,
                  n_envs=a.n_envs, gae_lambda=a.gae_lambda)
    shaped = agent in VIAS_AGENTS
    later = ("reward", "norm_reward", "layout") + (("f_map", "critic_gamma", "invalid_feedback") if shaped else ())
    if shaped:
        common |= dict(critic=a.critic, critic_seed=seed, every_m=a.every_m, beta0=a.beta0, beta_decay_fraction=a.beta_decay_fraction,
                       shape_gae=a.shape_gae)
    for name in later:
        if getattr(a, name) != SETTINGS_BEFORE_OPTION[name]:
            common[name] = getattr(a, name)
    if shaped and a.f_map == "fixed":
        common["f_scale"] = a.f_scale
    if agent == "vias_vi":
        common["vi_samples"] = a.vi_samples
    return common


def run_path(out: Path, task: str, agent: str, seed: int) -> Path:
    """The folder of one run under ``--out``: what resuming and aggregation look for."""
    return out / f"{task}_{agent}_seed{seed}"


def finished(done: Path) -> dict | None:
    """A run's final ``result.json``, or None while it is unfinished. Training writes a result.json
    of its own before ``run_one`` adds the settings; a run stopped in between is unfinished, not a
    run "made with other settings"."""
    if not done.exists():
        return None
    res = json.loads(done.read_text())
    return res if "settings" in res else None


def run_one(task: str, agent: str, seed: int, a: Args) -> dict:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    run_dir = run_path(Path(a.out), task, agent, seed)
    with run_lock(run_dir):
        return _run_one_locked(run_dir, task, agent, seed, a)


@contextmanager
def run_lock(run_dir: Path):
    """Hold ``run_dir`` for one process: a second ``vias-fig2`` on the same ``--out`` (other
    settings, or the same command twice) would train the same unfinished run at the same time and
    leave curves, critic log and ONNX file from one and result.json from the other. The lock is
    the kernel's (flock), so a killed process never leaves it held."""
    import fcntl

    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / LOCK_NAME, "a") as fd:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(f"{run_dir} is being trained by another process (it holds {run_dir / LOCK_NAME}); "
                               "wait for it, or use another --out") from None
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)


LOCK_NAME = ".fig2.lock"


def _run_one_locked(run_dir: Path, task: str, agent: str, seed: int, a: Args) -> dict:
    done = run_dir / "result.json"
    settings = run_settings(task, agent, seed, a)
    if (old := finished(done)) is not None:
        if old.get("settings") != settings:
            raise RuntimeError(f"{run_dir} was made with other settings ({old.get('settings')}); "
                               "use another --out or delete that run to retrain it")
        return old | {"skipped": True}
    paths = dict(export=True, out=str(run_dir / f"{task}_{agent}.onnx"), progress=False, run_dir=str(run_dir))
    t0 = time.perf_counter()
    if agent == "ppo":
        from .ppo_ned import Args as PA
        from .ppo_ned import train

        res = train(PA(**settings, **paths))
    elif agent in VIAS_AGENTS:
        from .vias_ppo import Args as VA
        from .vias_ppo import train_vias

        res = train_vias(VA(**settings, **paths, rerun=False))
    else:
        raise ValueError(f"unknown agent {agent!r}")
    res["wall_seconds"] = time.perf_counter() - t0
    res["settings"] = settings
    write_json_atomic(done, res)  # last: its presence with the settings marks the run complete
    return res


def curve_file(a: Args) -> str:
    return "train_curve.csv" if a.curve == "train" else "curve.csv"


def read_columns(path: Path) -> dict[str, np.ndarray]:
    """A curve file (``train_curve.csv`` or ``curve.csv``) as one float array per column."""
    with path.open() as f:
        rows = list(csv.DictReader(f))
    return {name: np.array([float(r[name]) for r in rows]) for name in (rows[0] if rows else ())}


def load_curve(path: Path) -> tuple[np.ndarray, np.ndarray]:
    c = read_columns(path)
    return c["timesteps"].astype(int), c["mean_return"]


def seed_range(a: Args) -> range:
    return range(a.seed_start, a.seed_start + a.seeds)


def complete_seeds(out: Path, task: str, a: Args, other_settings: list[str] | None = None) -> list[int]:
    """The seeds for which every agent's run of ``task`` completed with this invocation's settings
    (the comparison is paired). A completed run made with other settings is left out, never
    aggregated under this invocation's header; its run folder's name is appended to ``other_settings``."""
    seeds = []
    for s in seed_range(a):
        ok = True
        for ag in a.agents:
            done = run_path(out, task, ag, s) / "result.json"
            if (res := finished(done)) is None:
                ok = False
            elif res.get("settings") != run_settings(task, ag, s, a):
                ok = False
                if other_settings is not None:
                    other_settings.append(done.parent.name)
        if ok:
            seeds.append(s)
    return seeds


def run_code_version(run_dir: Path, result: dict) -> str:
    """The code a run was trained by: its result.json's ``code_version``, else (runs made before
    result.json recorded it) the ``vias.code_version`` in the run's exported policy, else "not recorded"."""
    if "code_version" in result:
        return str(result["code_version"])
    for onnx_file in sorted(run_dir.glob("*.onnx")):
        import onnx

        meta = {p.key: p.value for p in onnx.load(str(onnx_file), load_external_data=False).metadata_props}
        if "vias.code_version" in meta:
            return meta["vias.code_version"]
    return "not recorded"


SUCCESS_LEVELS = (0.5, 0.9)
LABELS = {"ppo": "PPO", "vias": "VIAS (AS)", "vias_vi": "VIAS (VI + AS)"}


def success_curves(out: Path, task: str, agents: tuple[str, ...], seeds: list[int]) -> dict:
    """Per agent: steps, the per-seed training success rates [seeds, points], and the successful and
    finished training episodes summed over seeds."""
    curves = {}
    for agent in agents:
        per_seed = [read_columns(run_path(out, task, agent, s) / "train_curve.csv") for s in seeds]
        if per_seed:
            steps, stacked, won, total = stack_seeds(per_seed, "success_rate", names=[f"{task}/{agent}/seed{s}" for s in seeds])
            curves[agent] = (steps, stacked["success_rate"], won, total)
    return curves


class CurveMismatch(ValueError):
    """Seeds' curves that cannot be averaged point by point."""


class NothingToAggregate(ValueError):
    """No complete seed of the requested settings in --out: no summary to write."""


def common_steps(step_columns: list[np.ndarray], names: list[str] | None = None) -> tuple[np.ndarray, int]:
    """The steps shared by several seeds' curves, cut to the shortest, and its length. The curves
    are averaged row by row, so row k must be the same step in every seed: a rollout in which no
    episode finished writes no row (e.g. rollouts shorter than an episode), and runs with another
    rollout size have other steps; such curves are refused, not averaged at the first seed's steps."""
    n = min(len(s) for s in step_columns)
    first = np.asarray(step_columns[0][:n])
    for i, s in enumerate(step_columns[1:], 1):
        if not np.array_equal(np.asarray(s[:n]), first):
            k = int(np.flatnonzero(np.asarray(s[:n]) != first)[0])
            who = f"{names[0]} and {names[i]}" if names else f"seed curves 0 and {i}"
            raise CurveMismatch(f"{who} are recorded at different steps (row {k}: {first[k]:.0f} against {s[k]:.0f}); "
                                "they cannot be averaged point by point")
    return first.astype(int), n


def stack_seeds(per_seed: list[dict[str, np.ndarray]], *columns: str,
                names: list[str] | None = None) -> tuple[np.ndarray, dict[str, np.ndarray], int, int]:
    """Train curves of several seeds (:func:`read_columns` of each ``train_curve.csv``) cut to the
    shortest: (steps, each of ``columns`` as [seeds, points], successful and finished training
    episodes summed over the seeds, from every row)."""
    steps, n = common_steps([c["timesteps"] for c in per_seed], names)
    return (steps, {name: np.stack([c[name][:n] for c in per_seed]) for name in columns},
            sum(int(np.rint(c["success_rate"] * c["episodes"]).sum()) for c in per_seed),
            sum(int(c["episodes"].sum()) for c in per_seed))


def success_lines(curves: dict, task: str, k: int) -> list[str]:
    """Rows of the training-success table: how many training episodes succeeded, and when the
    ``k``-point smoothed seed-mean success rate first reached each of ``SUCCESS_LEVELS``. Unlike the
    return-based columns this measure does not depend on PPO's own final return, so it still says
    something when PPO never succeeds (e.g. with the sparse reward)."""
    lines = []
    for agent, (steps, rates, won, total) in curves.items():
        rate = rates.mean(0)
        cells = [steps_cell(steps_to_reach(steps, rate, level, k), steps) for level in SUCCESS_LEVELS]
        lines.append(f"| {task} | {agent} | {rates.shape[0]} | {won:,} / {total:,} | {smooth(rate, k)[-1]:.2f} | " + " | ".join(cells) + " |")
    return lines


def smooth(curve: np.ndarray, k: int) -> np.ndarray:
    """Trailing moving average (the first points average what exists so far)."""
    c = np.cumsum(np.insert(np.asarray(curve, float), 0, 0.0))
    idx = np.arange(1, len(curve) + 1)
    lo = np.maximum(0, idx - k)
    return (c[idx] - c[lo]) / (idx - lo)


def steps_to_reach(steps: np.ndarray, curve: np.ndarray, level: float, k: int) -> float:
    """First step at which the ``k``-point smoothed curve reaches ``level`` (nan if it never does)."""
    hit = np.flatnonzero(smooth(curve, k) >= level)
    return float(steps[hit[0]]) if hit.size else float("nan")


def steps_cell(t: float, steps: np.ndarray) -> str:
    """A table cell for a step count from :func:`steps_to_reach`: the count, or "never (> last step)"."""
    return f"{t:.0f}" if np.isfinite(t) else f"never (> {int(steps[-1])})"


def _reach_cells(steps, mean, steps_p, mean_p, level: float, k: int, is_ppo: bool) -> tuple[str, str]:
    """Table cells for one level: the agent's steps to reach it ("never (> last)") and the ratio to PPO's."""
    t, t_ppo = steps_to_reach(steps, mean, level, k), steps_to_reach(steps_p, mean_p, level, k)
    # PPO against itself is 1; a level PPO never reaches (NaN) gives no ratio, shown as "-" (it read 1.00)
    ratio = 1.0 if is_ppo else (t / t_ppo if t_ppo > 0 else float("nan"))
    return steps_cell(t, steps), f"{ratio:.2f}" if np.isfinite(ratio) else "-"


def critic_text(spec: str) -> str:
    """What the summary says the critic is: a simulated preset with its noise, or an LLM backend."""
    from .critic.factory import is_simulated_spec
    from .critic.noise import PRESETS, NoiseModel

    if not is_simulated_spec(spec):
        return f"`{spec}` (an LLM backend)"
    noise = PRESETS.get(spec, NoiseModel())  # "simulated" without overrides: no noise
    parts = [f"sigma {noise.sigma:g}", f"bias {noise.bias:+g}", f"answers rounded to {noise.quant_step:g}",
             f"{noise.invalid_rate:.0%} unparseable answers"]
    text = f"`{spec}` (SIMULATED from privileged simulator state, not an LLM: {', '.join(parts)}"
    if noise.confusion_rate > 0:  # NedDomain has no confusable_variants, so the simulated critic never confuses an arm state
        text += f"; its confusion rate ({noise.confusion_rate:.0%}) has no effect on the arm, whose domain has no confusable states"
    return text + ")"


def final_spread(ys: np.ndarray, k: int) -> float:
    """The spread over seeds (std) of each seed's own ``k``-point smoothed final return: the same
    measure as the seed-mean "final mean return" it stands beside, seed by seed."""
    return float(np.std([smooth(y, k)[-1] for y in ys]))


def aggregate(a: Args) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(a.out)
    rows, lines, success_rows = [], [], []
    n_rows = 2 if a.curve == "train" else 1  # the second row: training success rate
    fig, axes = plt.subplots(n_rows, len(a.tasks), figsize=(5.5 * len(a.tasks), 4 * n_rows), squeeze=False)
    lines.append(f"# Fig 2: PPO vs VIAS-PPO (AS on V), critic {critic_text(a.critic)}\n")
    grid = (f"mean accumulated reward of the training episodes finished in each rollout (every {a.n_envs * VArgs.n_steps:,} steps)"
            if a.curve == "train"
            else f"deterministic evaluation every {a.eval_every} steps on {a.eval_episodes} episodes")
    seed_text = f"{a.seeds} seed{'s' if a.seeds != 1 else ''} requested" + (f" ({a.seed_start}..{a.seed_start + a.seeds - 1})" if a.seed_start else "")
    vi_text = (f"; vias_vi: Value Initialization on {a.vi_samples} random-action states (labels: f by the same f map, fitted on "
               "their returns), then the same AS" if "vias_vi" in a.agents else "")
    lines.append(f"{seed_text}, {a.total_timesteps} steps per run; curve: {grid}. Shared PPO settings: gae_lambda "
                 f"{a.gae_lambda}; VIAS: every_m {a.every_m}, beta0 {a.beta0}, beta decays linearly to 0 over {a.beta_decay_fraction} of "
                 f"training{' (a slope only: above 0 at the end)' if a.beta_decay_fraction > 1 else ''}, shape_gae {a.shape_gae}, f_map {f_map_text(a.f_map, a.f_scale)}, critic gamma {a.critic_gamma}"
                 f"{vi_text}; reward {a.reward}, "
                 f"norm_reward {a.norm_reward}" + (f", layout {a.layout} (block and placement point at their regions' centres)" if a.layout != "random" else "")
                 + f". 'Final mean return' and 'steps to reach' use a {a.smooth_points}-point trailing moving average of the "
                 "seed-mean curve, and the +- beside the final mean return is the std over seeds of each seed's final return smoothed the same "
                 "way; only seeds whose runs completed for every agent are counted (column 'seeds').\n")
    lines.append("| task | agent | seeds | final mean return +- seed std | success of the final policy (50 episodes) | steps to PPO's final mean return | ratio to PPO "
                 "| steps to half of PPO's gain | ratio there |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    other_settings: list[str] = []
    aggregated: list[Path] = []  # the run folders this summary is made of
    for ti, task in enumerate(a.tasks):
        ax = axes[0, ti]
        curves = {}
        seeds = complete_seeds(out, task, a, other_settings)
        aggregated += [run_path(out, task, agent, s) for s in seeds for agent in a.agents]
        for agent in a.agents:
            per_seed = [load_curve(run_path(out, task, agent, s) / curve_file(a)) for s in seeds]
            if not per_seed:
                continue
            steps, n = common_steps([c[0] for c in per_seed], [f"{task}/{agent}/seed{s}" for s in seeds])
            ys = np.stack([c[1][:n] for c in per_seed])
            curves[agent] = (steps, ys)
            mean, std = ys.mean(0), ys.std(0)
            for k in range(n):
                rows.append({"task": task, "agent": agent, "timesteps": int(steps[k]), "mean_return": mean[k], "std_return": std[k], "seeds": len(per_seed)})
            ax.plot(steps, mean, label=f"{LABELS.get(agent, agent)} (n={len(per_seed)})")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ax.set_title(task.capitalize())
        ax.set_xlabel("environment steps")
        ax.set_ylabel("mean accumulated episode reward")
        ax.grid(alpha=0.3)
        if curves:  # a task with no complete seed has nothing to label
            ax.legend()
        k = a.smooth_points
        if "ppo" in curves:
            steps_p, ys_p = curves["ppo"]
            sm_p = smooth(ys_p.mean(0), k)
            level = float(sm_p[-1])  # PPO's final mean return, smoothed over the last points
            # a second, less end-sensitive level: half-way from PPO's first smoothed point to its final one
            half = float(sm_p[0]) + 0.5 * (level - float(sm_p[0]))
        for agent, (steps, ys) in curves.items():
            if "ppo" in curves:
                t, r = _reach_cells(steps, ys.mean(0), steps_p, ys_p.mean(0), level, k, agent == "ppo")
                if half <= float(sm_p[0]):  # PPO ended no higher than it started: no gain to go half of
                    half_cells = f"- (PPO gained nothing: {half:.2f}) | -"
                else:
                    t_h, r_h = _reach_cells(steps, ys.mean(0), steps_p, ys_p.mean(0), half, k, agent == "ppo")
                    half_cells = f"{t_h} ({half:.2f}) | {r_h}"
                reach = f"{t} | {r} | {half_cells}"
            else:  # PPO not in this aggregation: no level to reach, but the agent's own figures still count
                reach = "- | - | - | -"
            succ = [float(json.loads((run_path(out, task, agent, s) / "result.json").read_text()).get("eval_success_rate", float("nan")))
                    for s in seeds]
            lines.append(f"| {task} | {agent} | {ys.shape[0]} | {smooth(ys.mean(0), k)[-1]:.2f} +- {final_spread(ys, k):.2f} | {np.mean(succ):.2f} | "
                         f"{reach} |")
        if a.curve == "train":
            s_curves = success_curves(out, task, a.agents, seeds)
            success_rows += success_lines(s_curves, task, a.smooth_points)
            ax = axes[1, ti]
            for agent, (steps, rates, _, _) in s_curves.items():
                ax.plot(steps, smooth(rates.mean(0), a.smooth_points), label=f"{LABELS.get(agent, agent)} (n={rates.shape[0]})")
            ax.set_title(f"{task.capitalize()}: training success")
            ax.set_xlabel("environment steps")
            ax.set_ylabel(f"success rate ({a.smooth_points}-point moving average)")
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
            if s_curves:
                ax.legend()
    if a.curve == "train":
        lines.append(f"\nTraining success: the fraction of the training episodes finished in each rollout that succeeded (the stochastic "
                     f"policy), seed-mean, {a.smooth_points}-point trailing moving average; episodes summed over seeds.\n")
        lines.append("| task | agent | seeds | successful / finished training episodes | final training success | "
                     + " | ".join(f"steps to success {lv}" for lv in SUCCESS_LEVELS) + " |")
        lines.append("|---|---|---|---|---|" + "---|" * len(SUCCESS_LEVELS))
        lines += success_rows
    from .critic.factory import is_simulated_spec

    fig.suptitle(f"PPO vs VIAS-PPO, critic {a.critic}" + (" (simulated)" if is_simulated_spec(a.critic) else "")
                 + (f", {a.reward} reward" if a.reward != "dense" else "") + (f", {a.layout} layout" if a.layout != "random" else ""))
    if not aggregated:
        # nothing of these settings in --out (e.g. a mistyped flag): keep the summary that is there
        plt.close(fig)
        left = (f"; left out, made with other settings: {', '.join(n.replace('_', '/') for n in other_settings)}"
                if other_settings else "")
        raise NothingToAggregate(f"no complete seed with these settings in {out}{left}; "
                                 "fig2.{md,csv,png} there, if any, were left as they are")
    fig.tight_layout()
    with replacing(out / "fig2.png", "fig2.tmp.png") as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    buf = io.StringIO(newline="")
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    write_text_atomic(out / "fig2.csv", buf.getvalue(), newline="")
    if other_settings:
        shown = ", ".join(name.replace("_", "/") for name in other_settings)  # grab_ppo_seed0 -> grab/ppo/seed0
        lines.append(f"\n**Left out, made with other settings than the ones above:** {shown} "
                     "(rerun with their settings, or use another --out).")
    # only the runs aggregated above: other seeds or tasks in the same --out are not this summary's
    results = {d: finished(d / "result.json") for d in sorted(aggregated)}
    walls = [r.get("wall_seconds", 0.0) for r in results.values()]
    lines.append(f"\nSum of per-run wall time: {sum(walls) / 60:.1f} min over {len(walls)} runs.")
    # which machine and which code trained the aggregated runs: one line each, flagged when mixed
    for what, counts, mixed in (
        ("Machine of the runs (`platform`)", Counter(str(r.get("platform", "not recorded")) for r in results.values()),
         "torch training is deterministic per machine, so the runs are not paired bit for bit"),
        ("Code version of the runs (`vias.code_version`)", Counter(run_code_version(d, r) for d, r in results.items()),
         "the runs were trained by different code"),
    ):
        if counts:
            shown = ", ".join(f"{v} ({n} runs)" for v, n in sorted(counts.items()))
            lines.append(f"\n{what}: {shown}" + (f" -- **more than one: {mixed}**." if len(counts) > 1 else "."))
    md = "\n".join(lines) + "\n"
    write_text_atomic(out / "fig2.md", md)
    return md


def args_problem(a: Args) -> str | None:
    """Why these settings cannot make a figure, found before any run starts, not inside a worker
    or after all the training."""
    if problem := gamma_c_problem(a.critic_gamma, "--critic-gamma"):
        return problem
    from vias.runtime.tasks import ned  # noqa: PLC0415

    for flag, given, known in (("--tasks", a.tasks, ned.TASKS), ("--agents", a.agents, AGENTS)):
        if unknown := [x for x in given if x not in known]:
            return f"{flag}: unknown {', '.join(map(repr, unknown))} (known: {', '.join(known)})"
        if not given:
            return f"{flag} needs at least one of: {', '.join(known)}"
        if dup := sorted({x for x in given if given.count(x) > 1}):
            return f"{flag}: {', '.join(map(repr, dup))} given twice (each run would be trained twice at once)"
    if uses_critic(a.agents) and (problem := vias_args_problem(a)):
        return problem
    if "vias_vi" in a.agents and a.vi_samples < 1:
        return f"--vi-samples must be >= 1 for the vias_vi agent, got {a.vi_samples}"
    for flag, value in (("--seeds", a.seeds), ("--smooth-points", a.smooth_points), ("--workers", a.workers),
                        ("--total-timesteps", a.total_timesteps), ("--n-envs", a.n_envs)):
        if value < 1:
            return f"{flag} must be >= 1, got {value}"
    if not (0 <= a.seed_start and a.seed_start + a.seeds - 1 < 2**32):
        return f"--seed-start: seeds must be in 0 .. 2**32 - 1 (numpy's seed range), got {a.seed_start} .. {a.seed_start + a.seeds - 1}"
    # the training scripts' own checks on the settings the runs share (the runs call train()
    # directly, so vias-train-ppo's check never saw them: --eval-every -1 evaluated every step)
    from .ppo_ned import Args as PA
    from .ppo_ned import ppo_args_problem

    for task in a.tasks:
        if problem := ppo_args_problem(PA(**run_settings(task, "ppo", a.seed_start, a))):
            return problem
    if a.curve == "eval" and a.eval_every <= 0:
        return "--curve eval needs --eval-every N > 0 (the deterministic evaluation grid it plots)"
    return None


def _aggregate_or_exit(a: Args) -> str:
    """aggregate(), with curves that cannot be averaged, or nothing to aggregate, as one error line
    (the runs, and a summary already there, are kept)."""
    try:
        return aggregate(a)
    except (CurveMismatch, NothingToAggregate) as e:
        raise SystemExit(f"vias-fig2: {e}") from None


def main() -> None:
    a = tyro.cli(Args)
    if problem := args_problem(a):
        usage_error("vias-fig2", problem)
    if a.aggregate_only:  # nothing is made in --out unless there is something to aggregate
        print(_aggregate_or_exit(a))
        return
    if uses_critic(a.agents) and (problem := critic_problem(a.critic, a.critic_gamma)):  # not needed to aggregate
        usage_error("vias-fig2", problem)
    Path(a.out).mkdir(parents=True, exist_ok=True)
    # seed-major order: an interrupted run still leaves complete (task, agent) pairs for the first seeds
    jobs = [(t, ag, s) for s in seed_range(a) for t in a.tasks for ag in a.agents]
    t0 = time.perf_counter()
    failed = []
    try:
        _run_jobs(a, jobs, failed)
    except KeyboardInterrupt:  # one line, not the pool's chained tracebacks; the finished runs are on disk
        raise SystemExit("vias-fig2: interrupted; every finished run is kept, and the same command resumes "
                         "with the rest") from None
    md = None
    try:
        md = aggregate(a)
    except NothingToAggregate as e:  # every run failed: the failures below say why
        print(f"vias-fig2: {e}")
    except CurveMismatch as e:
        raise SystemExit(f"vias-fig2: {e}") from None
    if md is not None:
        print(md)
    _finish(a, jobs, failed, md, t0)


def _run_jobs(a: Args, jobs: list, failed: list) -> None:
    from tqdm import tqdm

    # one fresh process per run: no module or RNG state carries over between runs
    with ProcessPoolExecutor(max_workers=a.workers, max_tasks_per_child=1) as ex:
        futs = {ex.submit(run_one, t, ag, s, a): (t, ag, s) for t, ag, s in jobs}
        with tqdm(total=len(jobs), desc="fig2 runs") as bar:
            for fut in as_completed(futs):
                t, ag, s = futs[fut]
                try:
                    res = fut.result()
                except Exception as e:  # one broken run must not lose the others
                    failed.append((t, ag, s, repr(e)))
                    bar.write(f"{t}/{ag}/seed{s}: FAILED {e!r}")
                    bar.update()
                    continue
                status = "skipped (done)" if res.get("skipped") else f"{res.get('wall_seconds', 0.0):.0f} s"
                bar.write(f"{t}/{ag}/seed{s}: {status}")
                bar.update()


def _finish(a: Args, jobs: list, failed: list, md: str | None, t0: float) -> None:
    for t, ag, s, e in failed:
        print(f"run {t}/{ag}/seed{s} failed: {e}")
    wall = time.perf_counter() - t0
    if md is not None:
        write_text_atomic(Path(a.out) / "fig2.md", md + f"Wall time of this invocation: {wall:.0f} s = {wall / 60:.1f} min with "
                          f"{a.workers} worker(s) (runs already complete were not rerun).\n")
    print(f"fig2 wall time {wall:.0f} s; " + (f"outputs in {a.out}/fig2.{{csv,png,md}}" if md is not None
                                                else "no summary written (nothing to aggregate)"))
    if failed:
        # a figure with runs missing is not a finished job: say so in the exit status, so a script
        # or CI step running this does not take the partial figure for the whole
        clash = sum("was made with other settings" in e for *_, e in failed)
        advice = ("the same command reruns only those, reusing the finished runs" if not clash else
                  f"{clash} of them were made with other settings: use another --out or delete those run folders; "
                  "the same command then reruns only what is missing")
        raise SystemExit(f"{len(failed)} of {len(jobs)} runs failed (listed above); {advice}")


if __name__ == "__main__":
    main()
