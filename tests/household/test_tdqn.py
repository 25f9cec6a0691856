"""Template-DQN pieces and the VIAS terms: encoder paths, VI, AS loss, beta schedule, R shaping."""

import math

import numpy as np
import pytest
import torch

from vias.training.critic import CriticMode
from vias.training.household.domain import HouseholdDomain
from vias.training.household.env import HouseholdEnv
from vias.training.household.train import as_loss, build_d0, pretrain_q, seed_everything, shaped_reward
from vias.training.tdqn import beta_schedule, linear_schedule, make_tdqn, masked_q


def _batch(env, n, seed=0):
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    toks, masks = [], []
    for _ in range(n):
        toks.append(np.array(obs["tokens"]))
        masks.append(np.array(obs["action_mask"]))
        valid = np.flatnonzero(obs["action_mask"])
        obs, _, term, trunc, _ = env.step(int(valid[rng.integers(len(valid))]))
        if term or trunc:
            obs, _ = env.reset()
    return torch.from_numpy(np.stack(toks)), torch.from_numpy(np.stack(masks))


def test_packed_encoder_equals_dense_reference_and_q_is_additive():
    env = HouseholdEnv("turn_on_tv")
    torch.manual_seed(0)
    q = make_tdqn(env.world, env.tokenizer, 32)
    tokens, _ = _batch(env, 50)
    torch.testing.assert_close(q.pooled_packed(tokens), q.pooled_dense(tokens), rtol=1e-5, atol=1e-5)
    qv, q0, q1 = q.heads(tokens)
    w = env.world
    a = 17
    v, x, y = w.actions[a]
    n_args = len(w.names) + 1
    expect = qv[:, v] + q0[:, v * n_args + x + 1] + q1[:, v * n_args + y + 1]
    torch.testing.assert_close(q(tokens)[:, a], expect)


def test_masked_q_never_picks_invalid():
    env = HouseholdEnv("setup_table")
    q = make_tdqn(env.world, env.tokenizer, 32)
    tokens, masks = _batch(env, 40)
    best = masked_q(q(tokens), masks).argmax(1)
    assert bool(masks[torch.arange(40), best].all())


def test_value_initialization_reduces_mse_to_critic_labels(exact_critic):
    seed_everything(0)
    env = HouseholdEnv("setup_table")
    dom = HouseholdDomain("setup_table")
    rng = np.random.default_rng(0)
    items, tokens = build_d0(env, 600, 6, rng)
    f = exact_critic(dom, CriticMode.Q).evaluate(items).values
    q = make_tdqn(env.world, env.tokenizer, 64)
    opt = torch.optim.Adam(q.parameters(), lr=1e-3)
    before, after = pretrain_q(q, opt, tokens, np.array([it.action for it in items]), f, 300, 32, rng)
    assert after < 0.25 * before
    # and it generalises: held-out random observations are fitted better than before training
    items2, tokens2 = build_d0(env, 300, 6, np.random.default_rng(9))
    f2 = torch.from_numpy(exact_critic(dom, CriticMode.Q).evaluate(items2).values)
    with torch.no_grad():
        pred = q(torch.from_numpy(tokens2.astype(np.int64))).gather(1, torch.tensor([[it.action] for it in items2]))[:, 0]
    assert float(((pred - f2) ** 2).mean()) < 0.5 * before


def test_as_loss_math():
    q = torch.tensor([0.2, 0.5, 0.9, 0.1])
    f = torch.tensor([0.6, float("nan"), 0.4, float("nan")])
    # beta * mean over items with f of (f - q)^2
    assert float(as_loss(q, f, 0.5)) == pytest.approx(0.5 * ((0.4**2 + 0.5**2) / 2))
    assert float(as_loss(q, torch.full((4,), float("nan")), 1.0)) == 0.0
    assert float(as_loss(q, f, 0.0)) == 0.0
    # gradient is beta * (Q - f) per item with f, i.e. the paper's update direction beta * (f - Q) on descent
    qq = q.clone().requires_grad_(True)
    as_loss(qq, f, 1.0).backward()
    torch.testing.assert_close(qq.grad, torch.tensor([2 * (0.2 - 0.6) / 2, 0.0, 2 * (0.9 - 0.4) / 2, 0.0]))


def test_beta_and_epsilon_schedules():
    assert beta_schedule("exp", 1.0, 0, half_life=4000) == 1.0
    assert beta_schedule("exp", 1.0, 4000, half_life=4000) == pytest.approx(0.5)
    assert beta_schedule("exp", 2.0, 8000, half_life=4000) == pytest.approx(0.5)
    assert beta_schedule("linear", 1.0, 2500, duration=10000) == pytest.approx(0.75)
    assert beta_schedule("linear", 1.0, 20000, duration=10000) == 0.0
    assert beta_schedule("const", 0.3, 10**6) == 0.3
    with pytest.raises(ValueError):
        beta_schedule("cosine", 1.0, 0)
    assert linear_schedule(1.0, 0.05, 100, 50) == pytest.approx(0.525)
    assert linear_schedule(1.0, 0.05, 100, 500) == 0.05
    assert all(beta_schedule("exp", 1.0, t) >= beta_schedule("exp", 1.0, t + 100) for t in range(0, 20000, 500))
    assert math.isclose(beta_schedule("exp", 1.0, 10**6), 0.0, abs_tol=1e-12)


def test_r_shaping_is_potential_based():
    r = torch.tensor([0.0, 0.0, 1.0, 0.0])
    phi = torch.tensor([0.5, 0.5, 0.9, float("nan")])
    phi2 = torch.tensor([0.6, 0.4, 1.0, 0.3])
    done = torch.tensor([0.0, 0.0, 1.0, 0.0])
    out = shaped_reward(r, phi, phi2, done, 0.9, 1.0)
    torch.testing.assert_close(out, torch.tensor([0.9 * 0.6 - 0.5, 0.9 * 0.4 - 0.5, 1.0 - 0.9, 0.0]))


def test_replay_n_step_chains_stop_at_episode_end_and_newest_transition():
    from vias.training.tdqn import ReplayBuffer

    rb = ReplayBuffer(8, (1, 1), 2, seed=0)
    # episode A: 3 steps, terminated; episode B: 2 steps so far (in progress)
    for t, (r, done, end) in enumerate([(0.0, 0, 0), (0.0, 0, 0), (1.0, 1, 1), (0.0, 0, 0), (0.5, 0, 0)]):
        rb.add(np.full((1, 1), t), 0, r, np.full((1, 1), t + 1), bool(done), np.ones(2, bool), boundary=bool(end))
    rb.rng = np.random.default_rng(1)
    b = rb.sample(64, n_step=3)
    start = b["obs"][:, 0, 0].numpy()
    expect_len = {0: 3, 1: 2, 2: 1, 3: 2, 4: 1}
    for i, s in enumerate(start):
        n = expect_len[int(s)]
        assert int(b["n_used"][i]) == n
        assert b["cont"][i].tolist() == [1.0] * n + [0.0] * (3 - n)
        assert int(b["last_next_obs"][i, 0, 0]) == s + n  # bootstraps from o' of the chain's last step
        assert float(b["last_done"][i]) == (1.0 if s + n == 3 else 0.0)
    assert set(start.tolist()) == set(expect_len)
    # wrapped buffer: a chain never runs from the newest transition into the oldest
    for t in range(5, 12):
        rb.add(np.full((1, 1), t), 0, 0.0, np.full((1, 1), t + 1), False, np.ones(2, bool))
    b = rb.sample(256, n_step=4)
    for s, n in zip(b["obs"][:, 0, 0].tolist(), b["n_used"].tolist()):
        assert n == min(4, 12 - s)


def test_td_target_n_step_and_double_dqn():
    from vias.training.household.train import td_target

    class Fixed(torch.nn.Module):
        def __init__(self, q):
            super().__init__()
            self.q = torch.tensor(q)

        def forward(self, obs):
            return self.q.expand(obs.shape[0], -1)

    online, target = Fixed([[1.0, 0.0, 5.0]]), Fixed([[0.2, 0.6, 0.4]])
    b = {"cont": torch.tensor([[1.0, 1.0, 0.0], [1.0, 1.0, 1.0]]), "n_used": torch.tensor([2, 3]),
         "last_next_obs": torch.zeros(2, 1, 1, dtype=torch.long),
         "last_next_mask": torch.tensor([[True, True, False], [True, True, False]]),
         "last_done": torch.tensor([1.0, 0.0])}
    r = torch.tensor([[0.0, 1.0, 7.0], [0.0, 0.0, 0.0]])
    y = td_target(online, target, b, r, 0.9, double=False)
    torch.testing.assert_close(y, torch.tensor([0.9, 0.9**3 * 0.6]))  # the masked-out reward 7 is not counted
    y = td_target(online, target, b, r, 0.9, double=True)  # online argmax over valid actions is 0
    torch.testing.assert_close(y, torch.tensor([0.9, 0.9**3 * 0.2]))
