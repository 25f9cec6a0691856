#!/usr/bin/env python
"""Time the control loop of a git revision against the working tree, in interleaved rounds.

    .venv/bin/python tools/bench_compare.py --base REV [--rounds 4] [--episodes 4] [--profile ned_sim]

This machine's speed drifts by 2x or more over a day, so a figure measured at one time cannot be
compared with one measured at another. This runs ``tools/bench_runtime.py --loop-only`` on ``REV``
(exported with ``git archive`` into a temporary folder and imported from there as ``vias``) and on
the working tree, alternately, ``--rounds`` times, and prints each round and the median ratio
(working tree / base) of the median tick, the wall-time tick, the training env step and each stage,
and ``control_over_physics``: the non-physics stages' time per tick over the physics stage's, within
one run. Physics code is the same on both sides, so that ratio is the comparison that survives the
machine speeding up or slowing down between runs.
The models and profiles are REV's own on its side, so the two sides run the same episodes only if
REV's policies and profiles are the working tree's; check that with ``tools/rrd_digest.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = ("runtime", "training", "models", "hw_profiles")


def export_revision(rev: str, dest: Path) -> Path:
    """REV's package folders as an importable ``vias`` package under ``dest``; returns the path entry."""
    pkg = dest / "vias"
    pkg.mkdir(parents=True)
    archive = dest / "rev.tar"
    with open(archive, "wb") as f:
        subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", rev, *PACKAGE_DIRS], stdout=f, check=True)
    with tarfile.open(archive) as t:
        t.extractall(pkg, filter="data")
    (pkg / "__init__.py").touch()
    return dest


def bench_once(pythonpath: str | None, args, out: Path) -> dict:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    cmd = [sys.executable, str(REPO / "tools" / "bench_runtime.py"), "--loop-only", "--episodes", str(args.episodes),
           "--profile", args.profile, "--json", str(out)]
    # run from a neutral folder, so that the working tree's folders are not importable by accident
    r = subprocess.run(cmd, env=env, cwd=out.parent, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"bench_compare: bench_runtime failed ({'base' if pythonpath else 'working tree'}):\n{r.stderr[-2000:]}")
    return json.loads(out.read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="git revision to compare against (e.g. HEAD~1, a commit id)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--profile", default="ned_sim")
    args = ap.parse_args()
    rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", args.base], capture_output=True, text=True)
    if rev.returncode != 0:
        raise SystemExit(f"bench_compare: unknown revision {args.base!r}")
    rev = rev.stdout.strip()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base_path = str(export_revision(rev, tmp / "base"))
        rows: dict[str, list[dict]] = {"base": [], "work": []}
        print(f"# bench_compare: {rev} (base) vs the working tree, profile {args.profile}, {args.rounds} interleaved rounds")
        for r in range(1, args.rounds + 1):
            order = (("base", base_path), ("work", None))
            for side, pp in order if r % 2 else order[::-1]:  # alternate who goes first
                fig = bench_once(pp, args, tmp / f"{side}{r}.json")
                rows[side].append(fig)
                print(f"round {r} {side:<4}: median tick {fig['tick_median_us']:7.1f} us, wall/tick {fig['tick_wall_us']:7.1f} us, "
                      f"env step {fig['env_step_us']:6.1f} us, bare mj_step {fig['bare_us']:6.1f} us, "
                      f"control / physics {fig['control_over_physics']:.3f}", flush=True)
    keys = [k for k in rows["base"][0] if k in rows["work"][0]]
    print(f"\n{'figure':<34} {'base (median)':>14} {'work (median)':>14} {'work/base':>10}")
    for k in keys:
        b = float(np.median([f[k] for f in rows["base"]]))
        w = float(np.median([f[k] for f in rows["work"]]))
        # per round, the ratio of the two adjacent runs; the median over rounds
        per_round = np.median([fw[k] / fb[k] for fb, fw in zip(rows["base"], rows["work"]) if fb[k]])
        print(f"{k:<34} {b:14.3f} {w:14.3f} {per_round:10.2f}" if k == "control_over_physics" else
              f"{k:<34} {b:14.1f} {w:14.1f} {per_round:10.2f}")
    print("\nThe absolute figures move with the machine's speed from minute to minute; control_over_physics "
          "(all non-physics stages / the physics stage, within each run) is the drift-robust comparison.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
