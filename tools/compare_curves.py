"""Fig 2's measures for any two groups of training runs (e.g. runs made outside ``vias-fig2``).

    .venv/bin/python tools/compare_curves.py --ppo RUN_DIR... --vias RUN_DIR... [--smooth 10] [--md FILE]

Each RUN_DIR is a ``vias-train-ppo`` / ``vias-train-vias-ppo`` run folder (its ``train_curve.csv``
and ``result.json``), one per seed. The measures are ``vias-fig2``'s, computed by its own functions:
the seed-mean training curve smoothed by a trailing moving average of ``--smooth`` points; PPO's
final mean return (its last smoothed point) and half of PPO's gain (half-way from PPO's first
smoothed point to it), the first step each group's curve reaches them and the ratio to PPO's; the
final policy's success (``eval_success_rate``, seed mean); the training success table (successful /
finished training episodes, first step the smoothed success reaches 0.5 and 0.9). The seeds'
curves must be recorded at the same steps (``vias-fig2``'s rule); a run folder without them is one
error line, exit 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from vias.training.fig2 import SUCCESS_LEVELS, CurveMismatch, final_spread, read_columns, smooth, stack_seeds, steps_cell, steps_to_reach


def load_group(dirs: list[str]) -> tuple[np.ndarray, dict, int, int, list[float]]:
    per_seed, names, succ = [], [], []
    for d in dirs:
        p = Path(d)
        curve, result = p / "train_curve.csv", p / "result.json"
        if not curve.is_file() or not result.is_file():
            raise FileNotFoundError(f"{d}: not a finished run folder (needs train_curve.csv and result.json)")
        per_seed.append(read_columns(curve))
        names.append(p.name)
        succ.append(float(json.loads(result.read_text()).get("eval_success_rate", float("nan"))))
    steps, cols, won, total = stack_seeds(per_seed, "mean_return", "success_rate", names=names)
    return steps, cols, won, total, succ


def ratio_text(t: float, t_ppo: float) -> str:
    r = t / t_ppo if np.isfinite(t) and np.isfinite(t_ppo) and t_ppo > 0 else float("nan")
    return f"{r:.2f}" if np.isfinite(r) else "-"


def report(groups: dict[str, list[str]], k: int) -> str:
    data = {name: load_group(dirs) for name, dirs in groups.items()}
    steps_p, cols_p = data["ppo"][0], data["ppo"][1]
    sm_p = smooth(cols_p["mean_return"].mean(0), k)
    level, start = float(sm_p[-1]), float(sm_p[0])
    half = start + 0.5 * (level - start)
    t_level_p, t_half_p = steps_to_reach(steps_p, cols_p["mean_return"].mean(0), level, k), steps_to_reach(steps_p, cols_p["mean_return"].mean(0), half, k)
    lines = [f"Curves: mean accumulated reward of the training episodes finished in each rollout, seed mean, {k}-point trailing "
             f"moving average. PPO's final mean return {level:.2f}; half of PPO's gain {half:.2f} (from {start:.2f}).", "",
             "| agent | seeds | last step | final mean return +- seed std | final-policy success per seed (mean) | steps to PPO's final "
             "return (ratio) | steps to half of PPO's gain (ratio) |", "|---|---|---|---|---|---|---|"]
    for name, (steps, cols, won, total, succ) in data.items():
        ys = cols["mean_return"]
        t_level, t_half = steps_to_reach(steps, ys.mean(0), level, k), steps_to_reach(steps, ys.mean(0), half, k)
        lines.append(f"| {name} | {ys.shape[0]} | {int(steps[-1]):,} | {smooth(ys.mean(0), k)[-1]:.2f} +- {final_spread(ys, k):.2f} | "
                     f"{' / '.join(f'{s:.2f}' for s in succ)} ({np.mean(succ):.2f}) | {steps_cell(t_level, steps)} ({ratio_text(t_level, t_level_p)}) | "
                     f"{steps_cell(t_half, steps)} ({ratio_text(t_half, t_half_p)}) |")
    lines += ["", "| agent | successful / finished training episodes | final training success | "
              + " | ".join(f"steps to success {lv}" for lv in SUCCESS_LEVELS) + " |", "|---|---|---|" + "---|" * len(SUCCESS_LEVELS)]
    for name, (steps, cols, won, total, _) in data.items():
        rate = cols["success_rate"].mean(0)
        cells = [steps_cell(steps_to_reach(steps, rate, lv, k), steps) for lv in SUCCESS_LEVELS]
        lines.append(f"| {name} | {won:,} / {total:,} | {smooth(rate, k)[-1]:.2f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ppo", nargs="+", required=True, help="the plain-PPO run folders, one per seed")
    ap.add_argument("--vias", nargs="+", required=True, help="the VIAS-PPO run folders, one per seed")
    ap.add_argument("--smooth", type=int, default=10, help="points of the trailing moving average (vias-fig2's default 10)")
    ap.add_argument("--md", default="", help="also write the tables to this markdown file")
    a = ap.parse_args(argv)
    if a.smooth < 1:
        ap.error(f"--smooth must be >= 1, got {a.smooth}")
    try:
        text = report({"ppo": a.ppo, "vias": a.vias}, a.smooth)
    except (FileNotFoundError, CurveMismatch, KeyError, ValueError) as e:
        print(f"compare_curves: error: {e}", file=sys.stderr)
        return 2
    print(text, end="")
    if a.md:
        Path(a.md).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
