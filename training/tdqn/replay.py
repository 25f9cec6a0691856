"""A uniform replay buffer for (o, a, r, o', done, mask', f) with an optional critic value per slot.

``f`` is NaN until the critic's answer for that transition arrives (queries are batched), and
stays NaN for transitions the critic was never asked about; learners weight the shaping term by
``has_f`` only.
"""

from __future__ import annotations

import numpy as np
import torch


class ReplayBuffer:
    def __init__(self, capacity: int, obs_shape: tuple[int, ...], n_actions: int, seed: int):
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, *obs_shape), np.int16)
        self.next_obs = np.zeros((capacity, *obs_shape), np.int16)
        self.next_mask = np.zeros((capacity, n_actions), np.bool_)
        self.action = np.zeros(capacity, np.int64)
        self.reward = np.zeros(capacity, np.float32)
        self.done = np.zeros(capacity, np.float32)
        self.f = np.full(capacity, np.nan, np.float32)
        self.aux = np.full(capacity, np.nan, np.float32)  # a second critic value (R shaping: potential of o')
        self.pos = 0
        self.full = False
        self.rng = np.random.default_rng([seed, 0x5EED])

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add(self, obs, action: int, reward: float, next_obs, done: bool, next_mask) -> int:
        i = self.pos
        self.obs[i] = obs
        self.next_obs[i] = next_obs
        self.next_mask[i] = next_mask
        self.action[i] = action
        self.reward[i] = reward
        self.done[i] = float(done)
        self.f[i] = np.nan
        self.aux[i] = np.nan
        self.pos = (self.pos + 1) % self.capacity
        self.full = self.full or self.pos == 0
        return i

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        idx = self.rng.integers(len(self), size=batch_size)
        return {
            "obs": torch.from_numpy(self.obs[idx].astype(np.int64)),
            "next_obs": torch.from_numpy(self.next_obs[idx].astype(np.int64)),
            "next_mask": torch.from_numpy(self.next_mask[idx]),
            "action": torch.from_numpy(self.action[idx]),
            "reward": torch.from_numpy(self.reward[idx]),
            "done": torch.from_numpy(self.done[idx]),
            "f": torch.from_numpy(self.f[idx]),
            "aux": torch.from_numpy(self.aux[idx]),
        }
