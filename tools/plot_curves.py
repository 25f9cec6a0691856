#!/usr/bin/env python
"""Overlay the training curves of several groups of runs, e.g. one agent under two critics.

    .venv/bin/python tools/plot_curves.py --out compare.png [--title T] [--smooth-points 10] \\
        "VIAS, sim-noisy=training/results/fig2_sparse_pilot/put_seed*_450k_handover_vias_train_curve.csv" \\
        "VIAS, sim-poor=runs/poor/out/put_vias_seed*/train_curve.csv"

Each group is LABEL=GLOB (split at the last "=") over ``train_curve.csv`` files as PPO and VIAS-PPO write them (columns
timesteps, mean_return, success_rate, episodes); one file is one seed. The figure has two panels,
mean accumulated episode reward and training success, each with the group's seed-mean curve
(trailing moving average, as in vias-fig2's summary) over thin per-seed curves. A table of the
same figures is printed: seeds, successful / finished training episodes, final smoothed return and
success, and the steps at which the smoothed seed-mean success first reaches 0.5 and 0.9.

``--reference LABEL`` adds vias-fig2's comparison measures against that group (e.g. plain PPO),
computed as its summary computes them: the reference's final mean return (its last smoothed
seed-mean point) and half of its gain (half-way there from its first smoothed point), the first
step each group reaches them and the ratio to the reference's step; the final return's spread over
seeds; and the final policy's success (``eval_success_rate`` of the ``result.json`` beside each
curve, seed mean; "-" when a seed has none). So runs made outside vias-fig2 (``vias-train-ppo``,
``vias-train-vias-ppo``) can be read with Fig 2's measures.

vias-fig2 compares agents within one set of settings; this compares any runs, so it checks nothing
about their settings: the labels are the reader's only guide, and the caller's responsibility.
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
from pathlib import Path

import numpy as np

from vias.training.fig2 import SUCCESS_LEVELS, CurveMismatch, final_spread, read_columns, smooth, stack_seeds, steps_cell, steps_to_reach
from vias.training.files import replacing


def load_group(pattern: str) -> tuple[list[Path], np.ndarray, np.ndarray, np.ndarray, int, int]:
    """(files, steps [n], returns [seeds, n], success [seeds, n], successful, finished episodes),
    cut to the shortest curve of the group."""
    files = sorted(Path(p) for p in glob.glob(pattern))
    if not files:
        raise SystemExit(f"plot_curves: no file matches {pattern!r}")
    cols = []
    for f in files:
        c = read_columns(f)
        missing = {"timesteps", "mean_return", "success_rate", "episodes"} - set(c)
        if missing:
            raise SystemExit(f"plot_curves: {f} is not a train_curve.csv (no column {', '.join(sorted(missing))})")
        if not len(c["timesteps"]):
            raise SystemExit(f"plot_curves: {f} has no rows")
        cols.append(c)
    try:
        steps, stacked, won, total = stack_seeds(cols, "mean_return", "success_rate", names=[str(f) for f in files])
    except CurveMismatch as e:
        raise SystemExit(f"plot_curves: group {pattern!r}: {e}") from None
    return files, steps, stacked["mean_return"], stacked["success_rate"], won, total


def final_policy_success(files: list[Path]) -> str:
    """Seed mean of ``eval_success_rate`` from the result.json beside each curve, with the seeds' values."""
    vals = []
    for f in files:
        res = f.with_name("result.json")
        v = json.loads(res.read_text()).get("eval_success_rate") if res.is_file() else None
        if v is None:
            return "-"
        vals.append(float(v))
    return f"{np.mean(vals):.2f} ({' / '.join(f'{v:.2f}' for v in vals)})"


def reference_table(groups: list, reference: str, k: int) -> str:
    """vias-fig2's return-based measures of every group against the ``reference`` group."""
    _, steps_r, ret_r, *_ = dict(groups)[reference]
    sm_r = smooth(ret_r.mean(0), k)
    level, start = float(sm_r[-1]), float(sm_r[0])
    half = start + 0.5 * (level - start)

    def reach(steps, ret, lv):
        t, t_r = steps_to_reach(steps, ret.mean(0), lv, k), steps_to_reach(steps_r, ret_r.mean(0), lv, k)
        r = t / t_r if np.isfinite(t) and np.isfinite(t_r) and t_r > 0 else float("nan")
        return f"{steps_cell(t, steps)} ({f'{r:.2f}' if np.isfinite(r) else '-'})"

    gained = half > start
    lines = [f"\n{reference}'s final mean return {level:.2f}; half of its gain {half:.2f} (from {start:.2f})" + ("" if gained else ": it gained nothing"),
             f"| group | last step | final mean return +- seed std | final-policy success (per seed) | steps to {reference}'s final return (ratio) "
             f"| steps to half of {reference}'s gain (ratio) |", "|---|---|---|---|---|---|"]
    for label, (files, steps, ret, *_rest) in groups:
        lines.append(f"| {label} | {int(steps[-1]):,} | {smooth(ret.mean(0), k)[-1]:.2f} +- {final_spread(ret, k):.2f} | {final_policy_success(files)} | "
                     f"{reach(steps, ret, level)} | {reach(steps, ret, half) if gained else '-'} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("groups", nargs="+", help="LABEL=GLOB of train_curve.csv files, one file a seed (split at the last '=')")
    ap.add_argument("--out", required=True, help="PNG to write")
    ap.add_argument("--title", default="training curves")
    ap.add_argument("--smooth-points", type=int, default=10)
    ap.add_argument("--reference", default="", help="the LABEL of the group the others are measured against (vias-fig2's "
                    "steps to its final return and to half its gain, with ratios)")
    a = ap.parse_args(argv)
    if a.smooth_points < 1:
        ap.error("--smooth-points must be >= 1")
    if Path(a.out).suffix.lower() != ".png":
        ap.error(f"--out must name a .png file, got {a.out!r}")
    groups = []
    for g in a.groups:
        label, sep, pattern = g.rpartition("=")  # at the last "=": labels may hold one ("beta=3"), globs seldom do
        if not sep or not label or not pattern:
            ap.error(f"a group is LABEL=GLOB, got {g!r}")
        groups.append((label, load_group(pattern)))
    if a.reference and a.reference not in [label for label, _ in groups]:
        ap.error(f"--reference {a.reference!r} is not one of the groups' labels ({', '.join(repr(label) for label, _ in groups)})")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = a.smooth_points
    ncol = 1 if max(len(label) for label, _ in groups) > 45 else 2  # long labels: one per row
    rows = -(-len(groups) // ncol)
    legend_h = 0.3 * rows  # [in] below the panels
    fig, axes = plt.subplots(1, 2, figsize=(11, 4 + legend_h))
    print(f"| group | seeds | successful / finished training episodes | final return | final training success | "
          + " | ".join(f"steps to success {lv}" for lv in SUCCESS_LEVELS) + " |")
    print("|---|---|---|---|---|" + "---|" * len(SUCCESS_LEVELS))
    for i, (label, (files, steps, ret, succ, won, total)) in enumerate(groups):
        color = f"C{i}"
        for ax, ys in ((axes[0], ret), (axes[1], succ)):
            for y in ys:
                ax.plot(steps, smooth(y, k), color=color, alpha=0.25, lw=0.8)
            ax.plot(steps, smooth(ys.mean(0), k), color=color, lw=2, label=f"{label} (n={len(files)})")
        rate = succ.mean(0)
        reach = [steps_cell(steps_to_reach(steps, rate, lv, k), steps) for lv in SUCCESS_LEVELS]
        print(f"| {label} | {len(files)} | {won:,} / {total:,} | {smooth(ret.mean(0), k)[-1]:.2f} | {smooth(rate, k)[-1]:.2f} | "
              + " | ".join(reach) + " |")
    if a.reference:
        print(reference_table(groups, a.reference, k), end="")
    axes[0].set_ylabel("mean accumulated episode reward")
    axes[1].set_ylabel("training success rate")
    axes[1].set_ylim(-0.02, 1.02)
    for ax in axes:
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
    # one legend for both panels, below them: inside an axes, long labels covered the curves
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=ncol, frameon=False)
    fig.suptitle(f"{a.title} ({k}-point moving average; thin: single seeds)")
    fig.tight_layout(rect=(0, legend_h / fig.get_figheight() + 0.02, 1, 1))
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with replacing(out) as tmp:  # a reader sees the old figure or the whole new one
        fig.savefig(tmp, format="png", dpi=120)
    print(f"\nwrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
