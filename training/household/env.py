"""Gymnasium wrapper of the household world: text observations as clause tensors plus a valid-action mask.

Observation (``Dict``)::

    tokens       int64 [CLAUSES, WORDS]  # clause word ids of the observation text (tokenizer.py)
    action_mask  int8  [n_actions]       # 1 where the grounded action's preconditions hold

Action: ``Discrete(n_actions)``, an index into ``world.actions`` (``<verb, arg0, arg1>``). An
invalid action is allowed: it changes nothing, costs a step, and the next observation says why.
Reward: ``1 - subgoal_reward`` when every goal predicate holds (the episode terminates), plus
``subgoal_reward / n_goals`` for each predicate newly made true (minus that when one is undone), so
the undiscounted return of a success is 1 whatever ``subgoal_reward`` is (0: purely sparse). Episodes truncate at the task's step limit. ``info["text"]`` is the observation text.

Observation text, tokens and masks are cached per state, so stepping is mostly dictionary lookups.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from vias.training.household.tokenizer import Tokenizer
from vias.training.household.world import OK, Episode, World, join_sections, load_world

_CACHE_MAX = 200_000


@dataclass(frozen=True)
class Snapshot:
    """What the critic sees: one observation of one episode. Hashable and cheap to pickle."""

    task: str
    goal_index: int
    state: tuple
    last_action: int = -1
    reason: int = OK


class HouseholdEnv(gym.Env):
    metadata = {"render_modes": ["ansi"]}

    def __init__(self, task: str = "setup_table", subgoal_reward: float = 0.0, tokenizer: Tokenizer | None = None):
        self.world: World = load_world(task)
        self.task = task
        self.subgoal_reward = float(subgoal_reward)
        self.tokenizer = tokenizer or _default_tokenizer()
        w = self.world
        self.observation_space = gym.spaces.Dict(
            {
                "tokens": gym.spaces.Box(0, len(self.tokenizer.vocab) - 1, (self.tokenizer.clauses, self.tokenizer.words), np.int64),
                "action_mask": gym.spaces.MultiBinary(w.n_actions),
            }
        )
        self.action_space = gym.spaces.Discrete(w.n_actions)
        self._obs_cache: dict[tuple, tuple[np.ndarray, str]] = {}
        self._mask_cache: dict[tuple, np.ndarray] = {}
        self.episode: Episode | None = None
        self.state: tuple = ()
        self.t = 0

    # --- cached views ----------------------------------------------------------------------------
    def encode(self, snap: Snapshot) -> tuple[np.ndarray, str]:
        key = (snap.goal_index, snap.state, snap.last_action, snap.reason)
        hit = self._obs_cache.get(key)
        if hit is None:
            if len(self._obs_cache) > _CACHE_MAX:
                self._obs_cache.clear()
            w = self.world
            sections = w.render_sections(w.goals[snap.goal_index], snap.state, snap.last_action, snap.reason)
            tokens = self.tokenizer.encode_sections(sections)
            text = join_sections(sections)
            tokens.flags.writeable = False
            hit = self._obs_cache[key] = (tokens, text)
        return hit

    def mask(self, state: tuple) -> np.ndarray:
        m = self._mask_cache.get(state)
        if m is None:
            if len(self._mask_cache) > _CACHE_MAX:
                self._mask_cache.clear()
            m = np.zeros(self.world.n_actions, np.int8)
            m[self.world.valid_actions(state)] = 1
            m.flags.writeable = False
            self._mask_cache[state] = m
        return m

    def snapshot(self, last_action: int = -1, reason: int = OK) -> Snapshot:
        return Snapshot(self.task, self.episode.goal_index, self.state, last_action, reason)

    def _obs(self, last_action: int, reason: int) -> tuple[dict, dict]:
        self.last_snapshot = self.snapshot(last_action, reason)
        tokens, text = self.encode(self.last_snapshot)
        # fresh arrays each call (gymnasium's contract); the cached originals stay read-only
        return {"tokens": tokens.copy(), "action_mask": self.mask(self.state).copy()}, {"text": text}

    # --- gymnasium API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        episode_seed = int(options["episode_seed"]) if options and "episode_seed" in options else int(self.np_random.integers(2**31 - 1))
        self.episode = self.world.sample_episode(episode_seed)
        self.state = self.episode.initial_state
        self.t = 0
        obs, info = self._obs(-1, OK)
        info["episode_seed"] = self.episode.seed
        return obs, info

    def step(self, action):
        a = int(action)
        w, goal = self.world, self.episode.goal
        prev = self.state
        self.state, reason = w.apply(prev, a)
        self.t += 1
        success = reason == OK and w.is_goal(goal, self.state)
        reward = (1.0 - self.subgoal_reward) if success else 0.0
        if self.subgoal_reward and reason == OK:
            reward += self.subgoal_reward * (w.n_satisfied(goal, self.state) - w.n_satisfied(goal, prev)) / len(goal)
        truncated = not success and self.t >= w.step_limit
        obs, info = self._obs(a, reason)
        info["success"] = success
        info["failed_reason"] = "" if reason == OK else w.reason_text(a, reason)
        return obs, reward, success, truncated, info

    def render(self):
        return self.encode(self.last_snapshot)[1]


_TOKENIZER: Tokenizer | None = None


def _default_tokenizer() -> Tokenizer:
    global _TOKENIZER
    if _TOKENIZER is None:
        _TOKENIZER = Tokenizer.default()
    return _TOKENIZER
