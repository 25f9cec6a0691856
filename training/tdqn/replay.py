"""A uniform replay buffer for (o, a, r, o', done, mask', f) with an optional critic value per slot.

``f`` is NaN until the critic's answer for that transition arrives (queries are batched), and
stays NaN for transitions the critic was never asked about (or whose answer could not be parsed);
learners weight the shaping term by ``has_f`` only.

Transitions are stored in the order they happen, with ``boundary`` set on the last transition of
an episode (terminated or truncated), so :meth:`sample` can also return the ``n_step`` transitions
that follow each sampled one in the same episode (n-step returns; ``n_step=1`` is plain DQN).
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
        self.done = np.zeros(capacity, np.float32)  # terminated (no bootstrap)
        self.boundary = np.zeros(capacity, np.bool_)  # last transition of its episode (terminated or truncated)
        self.f = np.full(capacity, np.nan, np.float32)
        self.aux = np.full(capacity, np.nan, np.float32)  # a second critic value (R shaping: potential of o')
        self.pos = 0
        self.full = False
        self.rng = np.random.default_rng([seed, 0x5EED])

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add(self, obs, action: int, reward: float, next_obs, done: bool, next_mask, boundary: bool | None = None) -> int:
        i = self.pos
        self.obs[i] = obs
        self.next_obs[i] = next_obs
        self.next_mask[i] = next_mask
        self.action[i] = action
        self.reward[i] = reward
        self.done[i] = float(done)
        self.boundary[i] = bool(done) if boundary is None else bool(boundary)
        self.f[i] = np.nan
        self.aux[i] = np.nan
        self.pos = (self.pos + 1) % self.capacity
        self.full = self.full or self.pos == 0
        return i

    def sample(self, batch_size: int, n_step: int = 1) -> dict[str, torch.Tensor]:
        """A batch of transitions i and, for n-step returns, the chain i, i+1, ..., i+n-1 cut at the
        end of i's episode and at the newest transition:

        ``obs``, ``action``, ``f`` [B]: transition i itself (what Q(o, a) and the shaping terms use);
        ``reward_n``, ``f_n``, ``aux_n``, ``done_n`` [B, n]: per chain step; ``cont`` [B, n]: 1 while
        the chain is still in i's episode (``cont[:, 0] == 1``); ``last_next_obs``, ``last_next_mask``,
        ``last_done``: o', mask' and done of the chain's last transition (what the target bootstraps
        from); ``n_used`` [B]: the chain's length.
        """
        idx = self.rng.integers(len(self), size=batch_size)
        chain = [idx]
        cont = [np.ones(batch_size, bool)]
        for _ in range(1, max(1, int(n_step))):
            prev = chain[-1]
            nxt = (prev + 1) % self.capacity
            cont.append(cont[-1] & ~self.boundary[prev] & (nxt != self.pos))
            chain.append(np.where(cont[-1], nxt, prev))
        chain_a, cont_a = np.stack(chain, 1), np.stack(cont, 1)
        n_used = cont_a.sum(1)
        last = chain_a[np.arange(batch_size), n_used - 1]
        return {
            "obs": torch.from_numpy(self.obs[idx].astype(np.int64)),
            "action": torch.from_numpy(self.action[idx]),
            "f": torch.from_numpy(self.f[idx]),
            "reward_n": torch.from_numpy(self.reward[chain_a]),
            "f_n": torch.from_numpy(self.f[chain_a]),
            "aux_n": torch.from_numpy(self.aux[chain_a]),
            "done_n": torch.from_numpy(self.done[chain_a]),
            "cont": torch.from_numpy(cont_a.astype(np.float32)),
            "n_used": torch.from_numpy(n_used.astype(np.int64)),
            "last_next_obs": torch.from_numpy(self.next_obs[last].astype(np.int64)),
            "last_next_mask": torch.from_numpy(self.next_mask[last]),
            "last_done": torch.from_numpy(self.done[last]),
        }
