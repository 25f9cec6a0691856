"""The seed paper's household experiments: Fig 3, Fig 4, Table II and LLM-as-policy.

Each experiment is a grid of training runs (task x agent x seed [x critic]). A run lives in its own
directory ``<out>/runs/<critic>/<task>/<agent>/seed<k>/`` and is complete once ``result.json`` is
there, so an interrupted experiment resumes where it stopped and experiments share runs (Fig 4
reuses Fig 3's VIAS runs; Table II reuses the default critic's). Runs go to a process pool
(``--workers``), one torch thread each. Every experiment writes a CSV, a PNG and a markdown table
under ``<out>/<experiment>/``.

Every ``sim-*`` critic is SIMULATED: values computed by the world's planner from privileged
simulator state, passed through the noise model of vias.training.critic. It is not an LLM.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
import time
import types
import typing
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from vias.training.files import replacing, write_text_atomic
from vias.training.household.train import Args, ArgsError, agent_revision, critic_mode, steps_to
from vias.training.household.world import TASKS

TASK_TITLES = {"setup_table": "Setup Table", "prepare_food": "Prepare Food", "turn_on_tv": "Turn on TV"}
AGENT_LABELS = {"tdqn": "TDQN", "rshape": "R Shaping", "qshape": "Q Shaping", "vias": "VIAS",
                "vias_no_as": "VIAS w/o AS", "vias_no_vi": "VIAS w/o VI"}
# Environment-step budgets per task, all agents alike. Chosen so that Fig 3 (5 seeds, 2 workers) fits
# its 60-minute budget; raised from 8k/12k/12k when one Prepare Food seed was still learning at 12k.
TASK_STEPS = {"setup_table": 10_000, "prepare_food": 16_000, "turn_on_tv": 14_000}
REAL_BACKENDS = {  # used in Table II only when one of its keys is in the environment (the backends' own variables)
    ("OPENAI_API_KEY",): "openai:gpt-4o",
    ("GEMINI_API_KEY", "GOOGLE_API_KEY"): "gemini:gemini-1.5-pro",
    ("ANTHROPIC_API_KEY",): "anthropic:claude-3-5-sonnet-latest",
}
SIM_CRITICS = ("sim-clean", "sim-noisy", "sim-poor")
# Args fields that name a run (its folder and what it is labelled): the grid sets them, never an override
IDENTITY_KEYS = ("seed", "task", "agent", "critic", "out", "critic_cache")


@dataclass
class Grid:
    out: str = "results/household"
    tasks: tuple[str, ...] = TASKS
    seeds: int = 5
    seed_start: int = 0
    """first seed: the runs use seeds seed_start .. seed_start + seeds - 1"""
    critic: str = "sim-noisy"
    workers: int = 1
    steps_scale: float = 1.0
    """multiply every task's step budget (smoke tests use a tiny value)"""
    overrides: dict = field(default_factory=dict)
    """extra Args fields for every run (e.g. {"eval_episodes": 2})"""
    force: bool = False

    def __post_init__(self) -> None:
        if problem := grid_problem(self):
            raise ArgsError(problem)

    @property
    def seed_list(self) -> range:
        return range(self.seed_start, self.seed_start + self.seeds)

    def folder(self, name: str, subset: str = "") -> Path:
        """An experiment's output folder; one run on other seeds than 0.. gets its own (fig3_seeds10-19),
        and so does one with another critic than the default (fig3_sim-clean) or on a subset of the
        experiment's agents (``subset``, e.g. fig3_agents-rshape): a second experiment in the same
        --out must not replace the first one's figures. Table II names its critics itself."""
        tag = "" if self.seed_start == 0 else f"_seeds{self.seed_start}-{self.seed_start + self.seeds - 1}"
        crit = "" if self.critic == Grid.critic or name == "table2" else f"_{self.critic}"
        return Path(self.out) / f"{name}{subset}{crit}{tag}"

    @property
    def seeds_text(self) -> str:
        return f"{self.seeds} seeds" + ("" if self.seed_start == 0 else f" ({self.seed_start}-{self.seed_start + self.seeds - 1})")


def grid_problem(g: Grid) -> str | None:
    """The first setting of the grid no experiment can use, as a one-line message (None: all usable)."""
    if not g.tasks:
        return "no task given (tasks: " + ", ".join(TASKS) + ")"
    if bad := [t for t in g.tasks if t not in TASK_STEPS]:
        return f"unknown task {bad[0]!r} (tasks: {', '.join(TASKS)})"
    if twice := _repeated(g.tasks):
        return f"task {twice!r} is listed twice: each (task, agent, seed) is one run, and would be trained and counted twice"
    if g.seeds < 1:
        return f"seeds must be >= 1, got {g.seeds}"
    if g.seed_start < 0:
        return f"seed_start must be >= 0, got {g.seed_start}"
    if g.workers < 1:
        return f"workers must be >= 1, got {g.workers}"
    if not g.steps_scale > 0:
        return f"steps_scale must be > 0, got {g.steps_scale}"
    return overrides_problem(g.overrides)


def _repeated(names: Sequence[str]) -> str | None:
    """The first name that ``names`` lists more than once (None: all distinct)."""
    seen: set[str] = set()
    return next((n for n in names if n in seen or seen.add(n)), None)


def critic_problem(spec: str) -> str | None:
    """Why the critic ``spec`` cannot be made (unknown spec, missing key or SDK), or None. It is built
    once, with no cache file and no request sent: a typo is one line before any run of a grid trains
    (a grid found it only at its first critic run, after the TDQN runs before it)."""
    from vias.training.critic import BackendConfigError, CriticMode, make_critic  # noqa: PLC0415
    from vias.training.household.domain import HouseholdDomain  # noqa: PLC0415

    try:
        make_critic(spec, HouseholdDomain(TASKS[0]), CriticMode.Q, cache_path=None).close()
    except (ValueError, TypeError, BackendConfigError) as e:
        return f"--critic {spec}: {e}"
    return None


def overrides_problem(overrides: dict) -> str | None:
    known = {f.name for f in fields(Args)}
    for k in overrides:
        if k in IDENTITY_KEYS:
            return (f"{k} cannot be overridden: the grid sets it for every run (it names the run's folder); "
                    "use the experiment's own options (--seeds, --seed-start, --tasks, --critic, --out)")
        if k not in known:
            return f"unknown train setting {k!r} (see vias-household train --help; names use underscores)"
    return None


_TRUE, _FALSE = ("true", "1", "yes"), ("false", "0", "no")


def _convert(name: str, text: str, tp):
    """``text`` as a value of the annotation ``tp`` (raises ValueError with a one-line message)."""
    origin, targs = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if type(None) in targs and text.strip().lower() in ("none", "null"):
            return None
        rest = [t for t in targs if t is not type(None)]
        errors = []
        for t in rest:
            try:
                return _convert(name, text, t)
            except ValueError as exc:
                errors.append(str(exc))
        raise ValueError(errors[0] if len(errors) == 1 else f"{name}: cannot read {text!r} as any of {tp}")
    if origin is typing.Literal:
        for choice in targs:
            if text == str(choice):
                return choice
        raise ValueError(f"{name} must be one of {', '.join(map(str, targs))}, got {text!r}")
    if origin is tuple:
        parts = [x for x in text.split(",") if x.strip()] if text.strip() else []
        inner = targs[:1] if len(targs) == 2 and targs[1] is Ellipsis else targs
        if len(targs) != 2 or targs[1] is not Ellipsis:
            if len(parts) != len(inner):
                raise ValueError(f"{name} needs {len(inner)} comma-separated values, got {text!r}")
            return tuple(_convert(name, x.strip(), t) for x, t in zip(parts, inner))
        return tuple(_convert(name, x.strip(), inner[0]) for x in parts)
    if tp is bool:
        low = text.strip().lower()
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise ValueError(f"{name} must be true or false (or yes/no, 1/0), got {text!r}")
    if tp is int:
        try:
            return int(text.strip())
        except ValueError:
            raise ValueError(f"{name} must be an integer, got {text!r}") from None
    if tp is float:
        try:
            return float(text.strip())
        except ValueError:
            raise ValueError(f"{name} must be a number, got {text!r}") from None
    if tp is str:
        return text
    raise ValueError(f"{name}: settings of type {tp} cannot be given with --set")


def parse_overrides(pairs: Sequence[str]) -> dict:
    """``--set key=value ...`` as Args overrides, each value read by its field's declared type (bool:
    true/false, yes/no, 1/0 in any case). Raises ArgsError (one line) on a malformed pair, an unknown
    or identity key, or a value of the wrong type."""
    hints = typing.get_type_hints(Args)
    out = {}
    for kv in pairs:
        k, eq, v = kv.partition("=")
        k = k.strip()
        if not eq or not k:
            raise ArgsError(f"--set expects key=value, got {kv!r}")
        if problem := overrides_problem({k: v}):
            raise ArgsError(f"--set {problem}")
        try:
            out[k] = _convert(k, v, hints[k])
        except ValueError as exc:
            raise ArgsError(f"--set {exc}") from None
    return out


def critic_dirname(spec: str) -> str:
    return spec.replace(":", "_").replace("/", "_")


def run_dir(grid: Grid, critic: str, task: str, agent: str, seed: int) -> Path:
    return Path(grid.out) / "runs" / critic_dirname(critic) / task / agent / f"seed{seed}"


def run_args(grid: Grid, critic: str, task: str, agent: str, seed: int) -> Args:
    steps = max(1, round(TASK_STEPS[task] * grid.steps_scale))  # round: int() made 0.57 x 10,000 = 5,699
    args = Args(task=task, agent=agent, seed=seed, total_steps=steps, critic=critic,
                critic_cache=str(Path(grid.out) / "critic_cache.sqlite"),
                out=str(run_dir(grid, critic, task, agent, seed)))
    args = replace(args, **grid.overrides)
    args.check()
    return args


def _run_one(args_dict: dict) -> dict:
    from vias.training.household.train import train  # noqa: PLC0415 - imported in the worker process

    res = train(Args(**args_dict))
    res.pop("model", None)
    return res


def _same_config(a: dict, b: dict) -> bool:
    ignore = {"out", "critic_cache"}
    return {k: v for k, v in a.items() if k not in ignore} == {k: v for k, v in b.items() if k not in ignore}


def _not_current(res: dict, args: Args) -> str | None:
    """Why a complete run's ``result.json`` is not a run of ``args`` as the code trains it now (other
    settings, or an older revision of its agent, train.AGENT_REVISION), or None when it is."""
    if not _same_config(res["args"], asdict(args)):
        return "was made with other settings"
    if (old := res.get("agent_revision", 1)) != (now := agent_revision(args.agent)):
        return (f"was made by revision {old} of agent {args.agent!r}, which learns differently from the current "
                f"revision {now} (train.AGENT_REVISION)")
    return None


def run_grid(grid: Grid, jobs: Sequence[tuple[str, str, str, int]], log: Callable[[str], None] = print) -> list[dict]:
    """Run every (critic, task, agent, seed) job not already complete; return all results."""
    from tqdm import tqdm  # noqa: PLC0415

    todo, results = [], {}
    for job in jobs:
        args = run_args(grid, *job)
        done = Path(args.out) / "result.json"
        if done.exists() and not grid.force:
            res = json.loads(done.read_text())
            if why := _not_current(res, args):
                raise SystemExit(f"{done} {why}; pass --force or another --out")
            results[job] = res
        else:
            todo.append((job, args))
    # the critics of the runs to train (only those: figures rebuilt from complete runs need no key)
    for spec in dict.fromkeys(job[0] for job, _ in todo if critic_mode(job[2]) is not None):
        if problem := critic_problem(spec):
            raise ArgsError(problem)
    log(f"{len(jobs)} runs: {len(results)} complete, {len(todo)} to do, {grid.workers} worker(s)")
    if todo:
        t0 = time.perf_counter()
        bar = tqdm(total=len(todo), desc="runs", unit="run", dynamic_ncols=True)
        if grid.workers <= 1:
            for job, args in todo:
                results[job] = _run_one(asdict(args))
                bar.set_postfix_str(_short(results[job]))
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=grid.workers) as pool:
                futs = {pool.submit(_run_one, asdict(args)): job for job, args in todo}
                pending = set(futs)
                try:
                    while pending:
                        finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                        for fu in finished:
                            results[futs[fu]] = fu.result()
                            bar.set_postfix_str(_short(results[futs[fu]]))
                            bar.update()
                except BaseException:
                    # the runs not started are not started (the pool's exit waited for every queued
                    # one); those running finish, each a complete run of its own
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
        bar.close()
        log(f"ran {len(todo)} runs in {time.perf_counter() - t0:.0f} s")
    return [results[j] for j in jobs]


def _short(res: dict) -> str:
    """A finished run's progress line; its success is the summaries' figure, from the final
    episodes after training (a run made before they existed shows its curve's last point, marked so)."""
    if "final_success_100" in res:
        final = f"final success {res['final_success_100']:.2f} ({res.get('args', {}).get('final_eval_episodes', 100)} episodes)"
    else:
        final = f"last curve point {res['final_success']:.2f}"
    return f"{res['task']}/{res['agent']}/s{res['seed']}: {final} ({res['wall_s']:.0f}s)"


# --- aggregation --------------------------------------------------------------------------------
def final_success_100(r: dict) -> float:
    """A run's final success over the 100 evaluation episodes, which the tables' columns name: never
    the 10-episode last curve point in its place (a run made before the 100-episode evaluation)."""
    if "final_success_100" not in r:
        raise SystemExit(f"{r['args'].get('out', '?')}: made before the 100-episode final evaluation was recorded "
                         "(final_success_100); rerun it (--force) or use another --out")
    return r["final_success_100"]


def curves_table(results: list[dict], key: Callable[[dict], str]) -> dict[tuple[str, str], dict]:
    """(task, label) -> steps, per-seed success matrix, mean, std, per-seed steps to 0.9."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in results:
        groups.setdefault((r["task"], key(r)), []).append(r)
    out = {}
    for (task, label), rs in groups.items():
        steps = [row["step"] for row in rs[0]["curve"]]
        mat = np.array([[row["success_rate"] for row in r["curve"]] for r in rs])
        mean = mat.mean(0)
        out[(task, label)] = {
            "steps": steps, "success": mat, "mean": mean, "std": mat.std(0),
            "seed_steps_to_0.9": [r["steps_to_0.9"] for r in rs],
            # with a tolerance: a mean of exactly 0.9 over 10 seeds can add up to 0.8999999999999998
            "mean_curve_steps_to_0.9": next((s for s, m in zip(steps, mean) if m >= 0.9 - 1e-9), None),
            "final": np.array([final_success_100(r) for r in rs]),
            "wall_s": float(sum(r["wall_s"] for r in rs)), "n": len(rs),
            "critic": rs[0]["critic"],
        }
    return out


def _write_csv_atomic(path: Path, rows: Sequence[Sequence]) -> None:
    """csv.writer's bytes (\\r\\n line ends) for ``rows``, written atomically (temp file + os.replace)."""
    buf = io.StringIO(newline="")
    csv.writer(buf).writerows(rows)
    write_text_atomic(path, buf.getvalue(), newline="")


def _savefig_atomic(fig, path: Path, **kw) -> None:
    with replacing(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip("."), **kw)


def write_curves_csv(path: Path, table: dict) -> None:
    rows: list[list] = [["task", "agent", "step", "success_mean", "success_std", "n_seeds"]]
    for (task, label), t in table.items():
        for i, s in enumerate(t["steps"]):
            rows.append([task, label, s, f"{t['mean'][i]:.4f}", f"{t['std'][i]:.4f}", t["n"]])
    _write_csv_atomic(path, rows)


def plot_curves(path: Path, table: dict, labels: Sequence[str], title: str, note: str) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    tasks = [t for t in TASKS if any(k[0] == t for k in table)]
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.6 * len(tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for label in labels:
            t = table.get((task, label))
            if t is None:
                continue
            x = np.array(t["steps"]) / 1000
            ax.plot(x, t["mean"], label=label, lw=1.8)
            ax.fill_between(x, np.clip(t["mean"] - t["std"], 0, 1), np.clip(t["mean"] + t["std"], 0, 1), alpha=0.18)
        ax.set_title(TASK_TITLES[task])
        ax.set_xlabel("environment steps (x1000)")
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success rate (10 greedy episodes)")
    axes[0][-1].legend(loc="lower right", fontsize=8)
    fig.suptitle(title, fontsize=11)
    fig.text(0.5, 0.005, note, ha="center", fontsize=7.5, style="italic")
    fig.tight_layout(rect=(0, 0.04, 1, 0.96))
    _savefig_atomic(fig, path, dpi=120)
    plt.close(fig)


def _fmt_steps(seed_steps: list, total: int) -> str:
    reached = [s for s in seed_steps if s is not None]
    if not reached:
        return f"never (> {total})"
    txt = f"{np.mean(reached):.0f}"
    return txt if len(reached) == len(seed_steps) else f"{txt} ({len(reached)}/{len(seed_steps)} seeds)"


RATIO_TARGET = 1 / 3


def step_ratio(vias_steps: int | None, tdqn_steps: int | None, tdqn_budget: int | None,
               target: float = RATIO_TARGET) -> dict:
    """VIAS's steps to 0.9 over TDQN's, or an upper bound when TDQN never got there within its budget.

    When TDQN has not reached 0.9 after ``tdqn_budget`` steps, its true steps-to-0.9 is larger than the
    budget, so VIAS/TDQN < vias_steps / tdqn_budget: the bound is reported and counts as meeting the
    target only if the bound itself is <= target.
    """
    if vias_steps is None:
        return {"ratio": None, "bound": False, "met": False, "text": "VIAS never reached 0.9"}
    if tdqn_steps is None:
        r = vias_steps / tdqn_budget
        # an upper bound is rounded up: 14,000 / 48,000 = 0.2917 is "< 0.30", not "< 0.29" (the text
        # rounded to nearest until 25 Dec, which stated a tighter bound than the runs support)
        return {"ratio": r, "bound": True, "met": r <= target, "text": f"< {math.ceil(round(r * 100, 9)) / 100:.2f} (bound)"}
    r = vias_steps / tdqn_steps
    return {"ratio": r, "bound": False, "met": r <= target, "text": f"{r:.2f}"}


def curves_markdown(table: dict, labels: Sequence[str], baseline: str | None, critic_note: str) -> str:
    lines = [critic_note, "",
             "| task | agent | final success (100 ep.) | mean-curve steps to 0.9 | per-seed steps to 0.9 (mean) | seeds |",
             "|---|---|---|---|---|---|"]
    ratios = []
    for task in TASKS:
        for label in labels:
            t = table.get((task, label))
            if t is None:
                continue
            total = t["steps"][-1]
            mc = t["mean_curve_steps_to_0.9"]
            lines.append(f"| {TASK_TITLES[task]} | {label} | {t['final'].mean():.2f} ± {t['final'].std():.2f} | "
                         f"{mc if mc is not None else f'never (> {total})'} | "
                         f"{_fmt_steps(t['seed_steps_to_0.9'], total)} | {t['n']} |")
        if baseline and (task, "VIAS") in table and (task, baseline) in table:
            v, b = table[(task, "VIAS")]["mean_curve_steps_to_0.9"], table[(task, baseline)]["mean_curve_steps_to_0.9"]
            total = table[(task, baseline)]["steps"][-1]
            if v is None:
                ratios.append(f"| {TASK_TITLES[task]} | VIAS never reached 0.9 | | |")
            elif b == 0:
                ratios.append(f"| {TASK_TITLES[task]} | {v} | {b} | n/a |")
            else:
                ratios.append(f"| {TASK_TITLES[task]} | {v} | {b if b is not None else f'never (> {total})'} | "
                              f"{step_ratio(v, b, total)['text']} |")
    if ratios:
        lines += ["", f"Steps to reach 0.9 success on the mean curve, VIAS vs {baseline} (target ratio <= 1/3):", "",
                  f"| task | VIAS steps | {baseline} steps | ratio |", "|---|---|---|---|"] + ratios
    return "\n".join(lines) + "\n"


def critic_note(spec: str) -> str:
    if spec.startswith("sim") or spec == "simulated":
        return (f"Critic: `{spec}`, a SIMULATED critic (planner values from privileged simulator state, plus the "
                f"preset's noise), not GPT-4o and not any LLM.")
    return f"Critic: `{spec}` (real LLM backend)."


def curve_experiment(name: str, grid: Grid, agents: Sequence[str], baseline: str | None, title: str) -> dict:
    jobs = [(grid.critic, task, agent, seed) for task in grid.tasks for agent in agents for seed in grid.seed_list]
    t0 = time.perf_counter()
    results = run_grid(grid, jobs)
    wall = time.perf_counter() - t0
    table = curves_table(results, key=lambda r: AGENT_LABELS[r["agent"]])
    # a subset of the agents (one baseline rerun) writes its own folder, not over the whole figure
    subset = "" if tuple(agents) == EXPERIMENT_AGENTS[name] else "_agents-" + "-".join(agents)
    out = grid.folder(name, subset)
    out.mkdir(parents=True, exist_ok=True)
    labels = [AGENT_LABELS[a] for a in agents]
    note = critic_note(grid.critic)
    write_curves_csv(out / f"{name}.csv", table)
    plot_curves(out / f"{name}.png", table, labels, f"{title}: mean ± std over {grid.seeds_text}", note)
    md = curves_markdown(table, labels, AGENT_LABELS.get(baseline) if baseline else None, note)
    run_s = sum(r["wall_s"] for r in results)
    md += (f"\nWall time of this invocation: {wall:.0f} s with {grid.workers} worker(s) "
           f"(sum of run wall times: {run_s:.0f} s; runs already complete were not rerun).\n")
    write_text_atomic(out / f"{name}.md", md)
    print(md)
    return {"table": table, "wall_s": wall, "results": results}


FIG3_AGENTS = ("tdqn", "rshape", "qshape", "vias")
FIG4_AGENTS = ("vias", "vias_no_as", "vias_no_vi")
EXPERIMENT_AGENTS = {"fig3": FIG3_AGENTS, "fig4": FIG4_AGENTS}


def _pick(name: str, all_agents: Sequence[str], only: Sequence[str] | None) -> tuple[str, ...]:
    """``only`` of an experiment's agents, in the experiment's order (None or empty: all)."""
    if not only:
        return tuple(all_agents)
    if bad := [a for a in only if a not in all_agents]:
        raise ArgsError(f"{name} has no agent {bad[0]!r} (its agents: {', '.join(all_agents)})")
    return tuple(a for a in all_agents if a in only)


def fig3(grid: Grid, agents: Sequence[str] | None = None) -> dict:
    """``agents``: a subset (e.g. one baseline rerun after a fix); its outputs then show only those."""
    chosen = _pick("fig3", FIG3_AGENTS, agents)
    return curve_experiment("fig3", grid, chosen, "tdqn" if "tdqn" in chosen else None,
                            "Fig 3: success rate vs environment steps")


def fig4(grid: Grid, agents: Sequence[str] | None = None) -> dict:
    return curve_experiment("fig4", grid, _pick("fig4", FIG4_AGENTS, agents), None,
                            "Fig 4: ablation, VIAS vs w/o AS vs w/o VI")


def ratio_experiment(grid: Grid, mult: float = 3.0, all_tasks: bool = False) -> dict:
    """The step-ratio target: Fig 3's VIAS runs against TDQN given ``mult`` x each task's budget.

    In Fig 3 every agent gets the same budget, and plain TDQN does not reach 0.9 within it, so Fig 3 can
    only bound the ratio by VIAS-steps / budget. Here TDQN alone runs ``mult`` times longer (its epsilon
    schedule stretches with it: ``exploration_fraction`` of its own budget), in its own folder
    ``<out>/ratio/runs``; the VIAS runs are Fig 3's (trained here if missing). Tasks on which VIAS's mean
    curve never reaches 0.9 admit no ratio: TDQN is not run there (unless ``all_tasks``) and the row says so.
    """
    if not mult > 0:
        raise ArgsError(f"mult must be > 0, got {mult}")
    vias_jobs = [(grid.critic, task, "vias", s) for task in grid.tasks for s in grid.seed_list]
    long_grid = replace(grid, out=str(Path(grid.out) / "ratio"), steps_scale=grid.steps_scale * mult)
    t0 = time.perf_counter()
    vias_res = run_grid(grid, vias_jobs)
    vias_table = curves_table(vias_res, key=lambda r: "VIAS")
    # a ratio needs VIAS to reach 0.9; where its mean curve never does, TDQN's long runs are skipped
    reached = [t for t in grid.tasks if all_tasks or vias_table[(t, "VIAS")]["mean_curve_steps_to_0.9"] is not None]
    tdqn_jobs = [(grid.critic, task, "tdqn", s) for task in reached for s in grid.seed_list]
    tdqn_res = run_grid(long_grid, tdqn_jobs) if tdqn_jobs else []
    wall = time.perf_counter() - t0
    tdqn_label = f"TDQN ({mult:g}x budget)"
    table = {**vias_table, **curves_table(tdqn_res, key=lambda r: tdqn_label)}
    out = grid.folder("ratio")
    out.mkdir(parents=True, exist_ok=True)
    note = critic_note(grid.critic)
    labels = ["VIAS", tdqn_label]
    write_curves_csv(out / "ratio_curves.csv", table)
    plot_curves(out / "ratio.png", table, labels,
                f"Steps to 0.9: VIAS vs TDQN with {mult:g}x the budget, mean ± std over {grid.seeds_text}", note)
    rows = []
    for task in grid.tasks:
        v, b = table[(task, "VIAS")], table.get((task, tdqn_label))  # b is None: TDQN not run (VIAS never reached 0.9)
        row = {"task": task, "vias_steps": v["mean_curve_steps_to_0.9"], "vias_budget": v["steps"][-1],
               "tdqn_steps": b["mean_curve_steps_to_0.9"] if b else None, "tdqn_budget": b["steps"][-1] if b else None}
        rows.append(row | step_ratio(row["vias_steps"], row["tdqn_steps"], row["tdqn_budget"]))
    _write_csv_atomic(out / "ratio.csv", [
        ["task", "vias_steps_to_0.9", "vias_budget", "tdqn_steps_to_0.9", "tdqn_budget", "ratio",
         "ratio_is_upper_bound", "target_met"],
        *([r["task"], r["vias_steps"], r["vias_budget"], r["tdqn_steps"], r["tdqn_budget"],
           "" if r["ratio"] is None else f"{r['ratio']:.4f}", r["bound"], r["met"]] for r in rows)])
    md = curves_markdown(table, labels, None, note)
    md += ("\nSteps to 0.9 success on the mean curve (target: VIAS needs <= 1/3 of TDQN's steps). A bound means "
           "TDQN never reached 0.9 within its budget, so its steps are larger than the budget and the true ratio "
           "is below the bound.\n\n| task | VIAS steps (budget) | TDQN steps (budget) | ratio | target met |\n"
           "|---|---|---|---|---|\n")
    for r in rows:
        v = "never" if r["vias_steps"] is None else r["vias_steps"]
        b = ("not run" if r["tdqn_budget"] is None else
             f"{'never' if r['tdqn_steps'] is None else r['tdqn_steps']} ({r['tdqn_budget']})")
        md += (f"| {TASK_TITLES[r['task']]} | {v} ({r['vias_budget']}) | {b} | {r['text']} | "
               f"{'yes' if r['met'] else 'NO'} |\n")
    run_s = sum(r["wall_s"] for r in tdqn_res)
    md += (f"\nWall time of this invocation: {wall:.0f} s with {grid.workers} worker(s) (TDQN runs: {run_s:.0f} s "
           "summed; runs already complete, including Fig 3's VIAS runs, were not rerun).\n")
    write_text_atomic(out / "ratio.md", md)
    print(md)
    return {"table": table, "rows": rows, "wall_s": wall}


def table2_critics(include_real: bool = True) -> list[str]:
    specs = list(SIM_CRITICS)
    if include_real:
        specs = [spec for keys, spec in REAL_BACKENDS.items() if any(os.environ.get(k) for k in keys)] + specs
    return specs


def table2(grid: Grid, critics: Sequence[str] | None = None) -> dict:
    critics = list(critics or table2_critics())
    if twice := _repeated(critics):
        raise ArgsError(f"--critics lists {twice!r} twice")
    jobs = [(c, task, "vias", seed) for c in critics for task in grid.tasks for seed in grid.seed_list]
    t0 = time.perf_counter()
    results = run_grid(grid, jobs)
    by = {}
    for (c, task, _, _), r in zip(jobs, results):
        by.setdefault((task, c), []).append(final_success_100(r))
    out = grid.folder("table2")
    out.mkdir(parents=True, exist_ok=True)
    _write_csv_atomic(out / "table2.csv", [
        ["task", "critic", "simulated", "success_mean", "success_std", "n_seeds"],
        *([task, c, c.startswith("sim"), f"{np.mean(v):.4f}", f"{np.std(v):.4f}", len(v)] for (task, c), v in by.items())])
    head = " | ".join(f"`{c}`" + (" (SIMULATED)" if c.startswith("sim") else "") for c in critics)
    lines = ["Final success rate of VIAS (greedy, 100 evaluation episodes at the end of training), mean ± std over "
             f"{grid.seeds_text}. Every `sim-*` column is a SIMULATED critic (planner values from privileged "
             "state plus noise of increasing strength: clean < noisy < poor), not an LLM."
             + ("" if any(not c.startswith("sim") for c in critics) else
                " No LLM API key was present, so no real-LLM column was run."), "",
             f"| task | {head} |", "|---|" + "---|" * len(critics)]
    for task in grid.tasks:
        cells = [f"{np.mean(by[(task, c)]):.2f} ± {np.std(by[(task, c)]):.2f}" for c in critics]
        lines.append(f"| {TASK_TITLES[task]} | " + " | ".join(cells) + " |")
    md = "\n".join(lines) + f"\n\nWall time of this invocation: {time.perf_counter() - t0:.0f} s.\n"
    write_text_atomic(out / "table2.md", md)
    _plot_table2(out / "table2.png", by, grid.tasks, critics)
    print(md)
    return {"by": by}


def _plot_table2(path: Path, by: dict, tasks: Sequence[str], critics: Sequence[str]) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(7, 3.4))
    width = 0.8 / len(critics)
    for k, c in enumerate(critics):
        m = [np.mean(by[(t, c)]) for t in tasks]
        s = [np.std(by[(t, c)]) for t in tasks]
        ax.bar(np.arange(len(tasks)) + k * width, m, width, yerr=s, capsize=3,
               label=c + (" (simulated)" if c.startswith("sim") else ""))
    ax.set_xticks(np.arange(len(tasks)) + width * (len(critics) - 1) / 2, [TASK_TITLES[t] for t in tasks])
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("VIAS final success")
    ax.set_title("Table II: VIAS under different critics (sim-* are SIMULATED, not LLMs)", fontsize=9)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    _savefig_atomic(fig, path, dpi=120)
    plt.close(fig)


# --- LLM as policy ------------------------------------------------------------------------------
POLICY_SEED_BASE = 2_000_000


def llm_policy(grid: Grid, episodes: int = 100, choosers: Sequence[str] | None = None) -> dict:
    """The critic backend prompted to pick the action directly vs the VIAS-trained TDQN policy
    (the seed-k VIAS runs of Fig 3), on the same ``episodes`` episodes per task. Only complete runs
    (result.json) count; one made with other settings than this grid's is refused (SystemExit)."""
    import torch  # noqa: PLC0415

    from vias.training.critic import make_action_chooser  # noqa: PLC0415
    from vias.training.household.domain import HouseholdDomain  # noqa: PLC0415
    from vias.training.household.env import HouseholdEnv  # noqa: PLC0415
    from vias.training.household.train import greedy_action, seed_everything  # noqa: PLC0415
    from vias.training.tdqn import make_tdqn  # noqa: PLC0415

    if episodes < 1:
        raise ArgsError(f"episodes must be >= 1, got {episodes}")
    specs = list(choosers or dict.fromkeys([grid.critic, "sim-clean"]))
    if twice := _repeated(specs):
        raise ArgsError(f"--choosers lists {twice!r} twice")
    from vias.training.critic import BackendConfigError  # noqa: PLC0415

    gamma = run_args(grid, grid.critic, grid.tasks[0], "vias", grid.seed_start).gamma
    for spec in specs:  # before any episode: a typo or a missing key is one line, not a traceback
        try:
            make_action_chooser(spec, HouseholdDomain(grid.tasks[0], gamma=gamma), seed=0, cache_path=None).close()
        except (ValueError, TypeError, BackendConfigError) as e:
            raise ArgsError(f"{'--choosers' if choosers else '--critic'} {spec}: {e}") from None
    # the VIAS policies: complete Fig 3 runs (result.json written last) made with this grid's settings
    policies = {task: [] for task in grid.tasks}
    for task in grid.tasks:
        for seed in grid.seed_list:
            args = run_args(grid, grid.critic, task, "vias", seed)
            done = Path(args.out) / "result.json"
            if not done.exists():
                continue  # not trained, or not finished: not a policy to compare
            res = json.loads(done.read_text())
            if why := _not_current(res, args):
                raise SystemExit(f"{done} {why}; pass the settings it was trained with (--steps-scale, --set), "
                                 "retrain it, or use another --out")
            policies[task].append((Path(args.out) / "model.pt", res["args"]["hidden"]))
    missing = [task for task, found in policies.items() if not found]
    if missing:  # the comparison is the point: say so, in the output and in the table's header
        print(f"llm-policy: no finished Fig 3 VIAS run in {grid.out} for {', '.join(missing)}: those tasks get the "
              "LLM-as-policy rows only (run `vias-household fig3` with this --out first)", file=sys.stderr)
    seed_everything(0)
    rows = []
    for task in grid.tasks:
        # the domain with the runs' discount (a --set gamma=... reaches the chooser's values too)
        domain = HouseholdDomain(task, gamma=run_args(grid, grid.critic, task, "vias", grid.seed_start).gamma)
        env = HouseholdEnv(task)
        for spec in specs:
            chooser = make_action_chooser(spec, domain, seed=0,
                                          cache_path=str(Path(grid.out) / "critic_cache.sqlite"))
            stats = {"success": [], "steps": [], "oscillation": 0, "unparsed": 0, "decisions": 0}

            def choose(obs, chooser=chooser, stats=stats) -> int:
                cands = [int(a) for a in np.flatnonzero(obs["action_mask"])]
                k, prov = chooser.choose(env.last_snapshot, cands)
                stats["decisions"] += 1
                stats["unparsed"] += not prov.parsed  # the answer fell back to index 0, the first valid action
                return cands[k] if 0 <= k < len(cands) else cands[0]

            _run_episodes(env, episodes, choose, stats)
            rows.append(_policy_row(task, f"LLM-as-policy ({spec})", stats))
        # VIAS-trained policies, one per available seed
        vstats = {"success": [], "steps": [], "oscillation": 0}
        n_models = 0
        for path, hidden in policies[task]:
            n_models += 1
            q = make_tdqn(env.world, env.tokenizer, hidden)
            q.load_state_dict(torch.load(path, weights_only=True))
            q.eval()
            _run_episodes(env, episodes, lambda obs, q=q: greedy_action(q, obs["tokens"], obs["action_mask"]), vstats)
        if n_models:
            rows.append(_policy_row(task, f"VIAS-trained TDQN ({n_models} seeds)", vstats))
    out = grid.folder("llm_policy")
    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(out / "llm_policy.csv", buf.getvalue(), newline="")
    notes = " ".join(critic_note(spec).replace("Critic:", "Chooser:") for spec in specs)
    lines = [notes + " A simulated chooser takes the argmax of the simulated critic's (noisy) Q values over the "
             "valid actions; it has no memory of earlier steps. The VIAS-trained policies are the Fig 3 VIAS runs "
             f"(critic `{grid.critic}`), run greedily."
             + (f" **No finished VIAS run was found for {', '.join(missing)}: no VIAS row there.**" if missing else ""), "",
             f"{episodes} episodes per task (same episodes for both policies); steps are averaged over all "
             "episodes, failures count the step limit.", "",
             "An answer that does not parse is the fallback, index 0: the first valid action (counted in the last "
             "column; answers are cached per state, so a state that got one gets the same one again).", "",
             "| task | policy | success rate | avg steps (all) | avg steps (successes) | failures ending in an A-B-A-B loop "
             "| unparsed answers (fallback) / decisions |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {TASK_TITLES[r['task']]} | {r['policy']} | {r['success_rate']:.2f} | {r['avg_steps']:.1f} ± "
                     f"{r['std_steps']:.1f} | {r['avg_steps_success']} | {r['oscillating_failures']} | {r['unparsed_answers']} |")
    md = "\n".join(lines) + "\n"
    write_text_atomic(out / "llm_policy.md", md)
    _plot_policy(out / "llm_policy.png", rows)
    print(md)
    return {"rows": rows}


def _loops(history: list[int]) -> bool:
    """The episode ended in behavioural oscillation: its last 6 actions alternate A-B-A-B-A-B."""
    h = history[-6:]
    return len(h) == 6 and len(set(h[0::2])) == 1 and len(set(h[1::2])) == 1 and h[0] != h[1]


def _run_episodes(env, episodes: int, act: Callable[[dict], int], stats: dict) -> None:
    """``episodes`` seeded episodes (the same ones for every policy) of ``act(obs) -> action``, added
    to ``stats``: success, steps (the step limit for a failure) and failures ending in a loop."""
    for i in range(episodes):
        obs, _ = env.reset(options={"episode_seed": POLICY_SEED_BASE + i})
        history = []
        for t in range(1, env.world.step_limit + 1):
            history.append(act(obs))
            obs, _, term, trunc, _ = env.step(history[-1])
            if term or trunc:
                break
        stats["success"].append(bool(term))
        stats["steps"].append(t)
        stats["oscillation"] += (not term) and _loops(history)


def _policy_row(task: str, policy: str, st: dict) -> dict:
    succ = np.array(st["success"], bool)
    steps = np.array(st["steps"], float)
    return {"task": task, "policy": policy, "episodes": len(succ), "success_rate": float(succ.mean()),
            "avg_steps": float(steps.mean()), "std_steps": float(steps.std()),
            "avg_steps_success": f"{steps[succ].mean():.1f}" if succ.any() else "-",
            "oscillating_failures": int(st["oscillation"]),
            # LLM-as-policy: answers that did not parse and fell back to the first valid action
            "unparsed_answers": f"{st['unparsed']} / {st['decisions']}" if "unparsed" in st else "-"}


def _plot_policy(path: Path, rows: list[dict]) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    kinds = list(dict.fromkeys(r["policy"].split(" (")[0] + (" (" + r["policy"].split(" (")[1] if r["policy"].startswith("LLM") else "") for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    width = 0.8 / len(kinds)
    for k, kind in enumerate(kinds):
        sel = {r["task"]: r for r in rows if r["policy"].startswith(kind)}
        x = np.arange(len(tasks)) + k * width
        axes[0].bar(x, [sel[t]["success_rate"] if t in sel else 0 for t in tasks], width, label=kind)
        axes[1].bar(x, [sel[t]["avg_steps"] if t in sel else 0 for t in tasks], width,
                    yerr=[sel[t]["std_steps"] if t in sel else 0 for t in tasks], capsize=3)
    for ax, yl in zip(axes, ("success rate", "avg steps per episode")):
        ax.set_xticks(np.arange(len(tasks)) + width * (len(kinds) - 1) / 2, [TASK_TITLES[t] for t in tasks], fontsize=8)
        ax.set_ylabel(yl)
    axes[0].set_ylim(0, 1.05)
    axes[0].legend(fontsize=7, loc="lower left")
    fig.suptitle("LLM-as-policy (SIMULATED choosers, not LLMs) vs VIAS-trained policy", fontsize=10)
    fig.tight_layout()
    _savefig_atomic(fig, path, dpi=120)
    plt.close(fig)
