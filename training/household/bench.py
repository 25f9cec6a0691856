"""Throughput of the household text world, printed as figures (no timed unit tests).

Three numbers per task, each over a random valid-action policy with resets at episode end:

    world    World.valid_actions + World.apply on state tuples (the symbolic core)
    env      HouseholdEnv.step: transition, reward, observation text, clause tokens, action mask
             (text, tokens and masks cached per state, as in training)
    env-cold the same with the env's per-state caches cleared at every step (every observation rendered
             and its clauses looked up; the tokenizer's per-clause rows stay cached, as in training)
"""

from __future__ import annotations

import platform
import time

import numpy as np

from vias.training.household.env import HouseholdEnv
from vias.training.household.world import TASKS, load_world


def bench_world(task: str, steps: int, seed: int = 0) -> float:
    w = load_world(task)
    rng = np.random.default_rng(seed)
    ep = w.sample_episode(seed)
    s, t = ep.initial_state, 0
    t0 = time.perf_counter()
    for n in range(steps):
        valid = w.valid_actions(s)
        s, _ = w.apply(s, valid[int(rng.integers(len(valid)))])
        t += 1
        if t >= w.step_limit or w.is_goal(ep.goal, s):
            ep = w.sample_episode(seed + n)
            s, t = ep.initial_state, 0
    return steps / (time.perf_counter() - t0)


def bench_env(task: str, steps: int, seed: int = 0, cold: bool = False) -> float:
    env = HouseholdEnv(task)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        if cold:
            env._obs_cache.clear()
            env._mask_cache.clear()
        valid = np.flatnonzero(obs["action_mask"])
        obs, _, term, trunc, _ = env.step(int(valid[int(rng.integers(len(valid)))]))
        if term or trunc:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - t0)


def main(steps: int = 100_000) -> dict:
    print(f"household text world, random valid actions, {steps} steps per task; "
          f"python {platform.python_version()}, {platform.processor() or platform.machine()}")
    print(f"{'task':<14}{'world steps/s':>16}{'env steps/s':>14}{'env-cold steps/s':>18}")
    out = {}
    for task in TASKS:
        row = (bench_world(task, steps), bench_env(task, steps), bench_env(task, max(1, steps // 5), cold=True))
        out[task] = dict(zip(("world", "env", "env_cold"), row))
        print(f"{task:<14}{row[0]:>16,.0f}{row[1]:>14,.0f}{row[2]:>18,.0f}")
    return out
