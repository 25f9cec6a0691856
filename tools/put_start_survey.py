#!/usr/bin/env python
"""Where the profile's Grab policy leaves the arm, and how its Put policy does from there.

    .venv/bin/python tools/put_start_survey.py --profile ned_sim --episodes 30 --seed 0

Runs Grab with the profile's policy through the runtime's NedCell, holds for the hand-over ticks as
``vias-runtime`` does, then runs Put. For each episode it prints the TCP position at Put's start,
the block's offset from the TCP (sideways along the pads and vertically), and how Put ended (ok,
dropped, timeout) with the final horizontal distance to the placement point. Compare the TCP range
with ``ned.PUT_START_REGION`` (where synthetic Put starts are sampled).
"""

import argparse

import numpy as np

from vias.runtime.cell import NedCell
from vias.runtime.config import load_profile
from vias.runtime.loop import load_policies
from vias.runtime.tasks import ned


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", default="ned_sim")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    prof = load_profile(a.profile)
    pol = load_policies(prof)
    cell = NedCell(prof)
    cell.open(a.seed)
    rng = np.random.default_rng(a.seed)
    tcps, outcomes = [], []
    for ep in range(a.episodes):
        obs = cell.reset("grab", rng)
        grabbed = False
        for _ in range(prof.task.max_ticks):
            r = cell.step(pol["grab"](obs))
            obs = r.obs
            if r.success:
                grabbed = True
                break
        if not grabbed:
            print(f"{ep:3d} grab failed")
            continue
        for _ in range(prof.task.settle_ticks):
            cell.hold()
        obs = cell.begin("put")
        o = ned.split_observation(obs)
        t, off = o["tcp_pos"].copy(), o["block_pos"] - o["tcp_pos"]
        yaw = np.arctan2(t[1], t[0])
        sideways = float(off @ np.array([-np.sin(yaw), np.cos(yaw), 0.0]))
        end = "timeout"
        for k in range(1, prof.task.max_ticks + 1):
            r = cell.step(pol["put"](obs))
            obs = r.obs
            if r.success or r.failed:
                end = "ok" if r.success else "dropped"
                break
        o = ned.split_observation(obs)
        d_xy = float(np.linalg.norm(o["block_pos"][:2] - o["place_pos"][:2]))
        tcps.append(t)
        outcomes.append(end)
        print(f"{ep:3d} put {end:<8} {k:3d} ticks  start TCP ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) m  "
              f"block {sideways * 1e3:+.1f} mm sideways, {off[2] * 1e3:+.1f} mm vertical  end d_xy {d_xy * 100:.1f} cm")
    cell.close()
    if tcps:
        T = np.array(tcps)
        (sx0, sx1), (sy0, sy1) = ned.PUT_START_REGION
        print(f"\nPut start TCP: x {T[:, 0].min():.3f}..{T[:, 0].max():.3f}, y {T[:, 1].min():.3f}..{T[:, 1].max():.3f} m "
              f"(synthetic starts: x {sx0}..{sx1}, y {sy0}..{sy1}); Put ok {outcomes.count('ok')}/{len(outcomes)}")


if __name__ == "__main__":
    main()
