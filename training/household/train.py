"""One training run on one household task: Template-DQN with or without critic feedback.

Reads top to bottom: arguments, seeding, env and critic, value initialization (VI), the learning
loop with adaptive shaping (AS), evaluation. Every agent of the paper's household experiments is
this file with a different ``--agent``:

    tdqn        plain Template-DQN
    rshape      R Shaping: critic V values as a potential, r + lam * (gamma * phi(o') - phi(o))
    qshape      Q Shaping: critic Q values cut into two categories (f >= threshold -> 1, else 0),
                pulled on only in early learning
    vias        VI + AS
    vias_no_as  VI only
    vias_no_vi  AS only

VI (seed paper eq. 1): D0 = |D0| (o, a) pairs from randomly generated observations (world states
drawn at random, and random walks in freshly drawn episodes; neither uses the training environment,
so D0 costs no environment steps, as in the paper),
labelled by the critic; Q is pre-trained on mean((f - Q(o, a))^2).
AS: every M environment steps the critic is asked about the executed action; the replay buffer
stores (o, a, r, o', f) and the loss is

    mean((y - Q(o, a))^2) + beta_t * mean_{f known}((f - Q(o, a))^2),   y = r + gamma * max_a' Q_target(o', a')

the least-squares form of the paper's update Q <- Q + alpha * TD + beta * (f - Q), with beta_t
decaying (``beta_schedule``). Each term is a mean (TD over the batch, shaping over the items with
f), so per labelled item the shaping weighs beta_t / p against its TD term, p the fraction of the
batch with f (about 2 beta_t at M = 2); the README says so, and every committed run was made so. The critic is asked during learning only where the answer is used
(``queries_critic``): every M steps for the AS agents, only inside its window for Q Shaping, never
for VI-only, and every step for R Shaping (its potential-based bonus must be on every transition).

The critic is whatever ``--critic`` names; the experiment defaults are SIMULATED critics
(privileged planner values plus seeded noise, see vias.training.critic), not an LLM.

    vias-household train --task setup_table --agent vias --total-steps 10000
"""

from __future__ import annotations

import copy
import csv
import math
import random
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from vias.training.critic import CriticItem, CriticMode
from vias.training.files import write_json_atomic
from vias.training.household.domain import HouseholdDomain
from vias.training.household.env import HouseholdEnv, Snapshot
from vias.training.household.world import OK, TASKS
from vias.training.tdqn import ReplayBuffer, beta_schedule, linear_schedule, make_tdqn, masked_q

AGENTS = ("tdqn", "rshape", "qshape", "vias", "vias_no_as", "vias_no_vi")
# Bumped when an agent learns differently with the same settings, so that an experiment does not
# reuse its older runs as if they were current (``result.json`` records it; missing means 1).
# rshape 2: the critic is asked on every step, so its bonus is on every transition (queries_critic).
AGENT_REVISION = {"rshape": 2}


def agent_revision(agent: str) -> int:
    return AGENT_REVISION.get(agent, 1)
Agent = Literal["tdqn", "rshape", "qshape", "vias", "vias_no_as", "vias_no_vi"]
Task = Literal["setup_table", "prepare_food", "turn_on_tv"]
EVAL_SEED_BASE = 1_000_000  # evaluation episodes are the same for every agent and run seed
FINAL_SEED_BASE = 3_000_000  # the 100 final-evaluation episodes (not the curve's, not LLM-as-policy's)


class ArgsError(ValueError):
    """A setting no run can use (a zero period, an empty evaluation, an unknown task, ...)."""


@dataclass
class Args:
    task: Task = "setup_table"
    """household task"""
    agent: Agent = "vias"
    """which learner (see module docstring)"""
    seed: int = 0
    """seeds python, numpy, torch, the training episodes and the critic's noise"""
    total_steps: int = 15000
    """environment steps"""
    critic: str = "sim-noisy"
    """critic spec for make_critic: sim-clean | sim-noisy | sim-poor | openai:<model> | ... (sim-* are SIMULATED)"""
    critic_cache: str | None = None
    """SQLite answer cache shared across runs (None: in-memory for this run)"""
    out: str | None = None
    """run directory: curve.csv, result.json, model.pt, critic_log.jsonl"""

    # Template-DQN
    hidden: int = 64
    lr: float = 5e-4
    gamma: float = 0.9
    batch_size: int = 64
    buffer_size: int = 20000
    learning_starts: int = 500
    train_freq: int = 2
    """one gradient step every this many environment steps"""
    target_update: int = 500
    """environment steps between target-network syncs"""
    n_step: int = 1
    """n-step TD targets: r_t + ... + gamma^(n-1) r_(t+n-1) + gamma^n Q_target(o_(t+n)), cut at the episode's end"""
    double_dqn: bool = False
    """double DQN: the online network picks the bootstrap action, the target network scores it"""
    eps_start: float = 1.0
    eps_end: float = 0.05
    exploration_fraction: float = 0.3
    """fraction of total_steps over which epsilon decays linearly"""
    explore_repeats: bool = True
    """training only: when the greedy action was already taken from the same simulator snapshot in
    this episode (the agent is going round in a loop), take a random other valid action instead"""
    repeat_key: Literal["observation", "situation"] = "observation"
    """what counts as the same for loop breaking: "observation" is the full Snapshot (goal, whole world
    state, last action and its outcome; finer than the observation text, which shows only the agent's
    room), "situation" the goal and world state alone (the same state reached by another move)"""
    subgoal_reward: float = 0.0
    """extra reward per newly satisfied goal predicate (0: sparse reward, 1 only at the goal)"""
    max_grad_norm: float = 10.0

    # evaluation (seed paper: every 1,000 steps, 10 greedy episodes)
    eval_every: int = 1000
    eval_episodes: int = 10
    final_eval_episodes: int = 100
    """greedy episodes after training (Table II, LLM-as-policy comparison), distinct from the curve's episodes"""

    # VI
    d0_size: int = 6000
    """|D0|: (o, a) pairs labelled by the critic before learning"""
    d0_actions_per_obs: int = 8
    """valid actions labelled per random observation"""
    d0_by_template: bool = False
    """pick D0's actions spread over the verb templates (else uniformly over the valid actions)"""
    vi_updates: int = 3000
    """pre-training gradient steps on D0"""
    vi_batch_size: int = 64
    """minibatch size of the pre-training steps"""
    vi_holdout: float = 0.0
    """fraction of D0 held out of pre-training; the weights with the lowest held-out MSE are kept (0: off)"""
    vi_eps_start: float = 0.2
    """initial epsilon for agents with VI: exploration starts from the warm-started Q"""

    # AS
    as_every: int = 2
    """M: query the critic about the executed action every M environment steps (AS agents; Q Shaping
    inside its window only; VI-only agents never; R Shaping every step whatever M, see queries_critic)"""
    beta0: float = 1.0
    beta_schedule: Literal["exp", "linear", "const"] = "exp"
    beta_half_life: int = 4000
    """exp schedule: beta halves every this many environment steps"""
    beta_duration: int = 10000
    """linear schedule: beta reaches 0 after this many environment steps"""

    # baselines
    rshape_scale: float = 1.0
    """R Shaping: lam in r + lam * (gamma * phi(o') - phi(o))"""
    qshape_threshold: float = 0.5
    """Q Shaping: f >= threshold is the positive category (target 1), else negative (target 0)"""
    qshape_beta: float = 1.0
    qshape_fraction: float = 0.3
    """Q Shaping is applied during this fraction of total_steps"""
    critic_batch: int = 16
    """critic items per request"""

    def check(self) -> None:
        """Raise ArgsError (one line) for settings a run cannot use. train() calls it before touching
        any file; the CLI and the experiment grids call it before anything runs. (Not a __post_init__:
        tyro would turn its error into a box of its own instead of the CLI's one-line error.)"""
        if problem := args_problem(self):
            raise ArgsError(problem)


def args_problem(a: Args) -> str | None:
    """The first setting of ``a`` that a run cannot use, as a one-line message (None: all usable)."""
    if a.task not in TASKS:
        return f"unknown task {a.task!r} (tasks: {', '.join(TASKS)})"
    if a.agent not in AGENTS:
        return f"unknown agent {a.agent!r} (agents: {', '.join(AGENTS)})"
    if a.repeat_key not in ("observation", "situation"):
        return f"repeat_key must be observation or situation, not {a.repeat_key!r}"
    if a.beta_schedule not in ("exp", "linear", "const"):
        return f"beta_schedule must be exp, linear or const, not {a.beta_schedule!r}"
    positive = ["as_every", "train_freq", "eval_every", "target_update", "eval_episodes", "final_eval_episodes",
                "batch_size", "buffer_size", "n_step", "critic_batch", "hidden", "beta_half_life", "beta_duration"]
    if uses_vi(a.agent):
        positive += ["d0_size", "d0_actions_per_obs", "vi_batch_size"]
    for name in positive:
        if getattr(a, name) < 1:
            why = f" for agent {a.agent} (it uses VI)" if name in ("d0_size", "d0_actions_per_obs", "vi_batch_size") else ""
            return f"{name} must be >= 1{why}, got {getattr(a, name)}"
    for name in ("total_steps", "learning_starts", "vi_updates"):
        if getattr(a, name) < 0:
            return f"{name} must be >= 0, got {getattr(a, name)}"
    if not 0.0 <= a.vi_holdout < 1.0:
        return f"vi_holdout must be in [0, 1), got {a.vi_holdout}"
    if a.seed < 0:
        return f"seed must be >= 0, got {a.seed}"
    if not (math.isfinite(a.lr) and a.lr > 0):
        return f"lr must be a positive number, got {a.lr}"
    if not 0.0 < a.gamma <= 1.0:
        return f"gamma must be in (0, 1], got {a.gamma}"
    if uses_as(a.agent) and a.buffer_size < a.critic_batch * a.as_every:
        # AS answers are written back to the replay slots their questions were asked for, up to
        # critic_batch * as_every steps later: a buffer that wraps sooner would give them to newer steps
        return (f"buffer_size must be >= critic_batch * as_every = {a.critic_batch * a.as_every} for agent {a.agent} "
                f"(it uses AS), got {a.buffer_size}")
    return None


def uses_vi(agent: str) -> bool:
    return agent in ("vias", "vias_no_as")


def uses_as(agent: str) -> bool:
    return agent in ("vias", "vias_no_vi")


def critic_mode(agent: str) -> CriticMode | None:
    if agent == "tdqn":
        return None
    return CriticMode.V if agent == "rshape" else CriticMode.Q


def queries_critic(args: Args, step: int) -> bool:
    """Whether the transition of environment step ``step`` goes to the critic: only for the agents
    that use its answer then. R Shaping every step: its bonus gamma * phi(o') - phi(o) is
    potential-based (leaves the optimal policy alone) only if every transition carries it, so that
    it telescopes along an episode. On every M-th step only, it did not: the step limits are even and
    the labelled steps fell on the same parity of every episode, so on a loop A -> B -> A only A -> B
    was ever shaped, and a noisy critic could pay for going round. The AS agents every M steps
    throughout, Q Shaping every M steps while its term is on; VI-only agents never (their critic is
    D0's). A transition of step s is only ever sampled at steps >= s, so skipping the others changes
    nothing the agent learns."""
    if args.agent == "rshape":
        return True
    if step % args.as_every:
        return False
    if uses_as(args.agent):
        return True
    if args.agent == "qshape":
        return qshape_on(args, step)
    return False


def qshape_on(args: Args, step: int) -> bool:
    """Q Shaping's term is in the loss at this step (its early-learning window)."""
    return step < args.qshape_fraction * args.total_steps


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(1)  # CPU kernels are then sequential and deterministic (tested)


def greedy_action(q_net, tokens: np.ndarray, mask: np.ndarray) -> int:
    with torch.no_grad():
        q = q_net(torch.from_numpy(np.array(tokens, np.int64))[None])
        return int(masked_q(q, torch.from_numpy(np.array(mask, bool))[None]).argmax(1))


def evaluate(q_net, env: HouseholdEnv, n_episodes: int, seed_base: int = EVAL_SEED_BASE) -> tuple[float, float]:
    """Success rate and mean episode length of the greedy policy (epsilon 0) on fixed episodes."""
    wins, lengths = 0, []
    for i in range(n_episodes):
        obs, _ = env.reset(options={"episode_seed": seed_base + i})
        for t in range(1, env.world.step_limit + 1):
            obs, _, term, trunc, _ = env.step(greedy_action(q_net, obs["tokens"], obs["action_mask"]))
            if term or trunc:
                break
        wins += bool(term)
        lengths.append(t)
    return wins / n_episodes, float(np.mean(lengths))


def pick_actions(world, valid: list[int], k: int, rng: np.random.Generator, by_template: bool) -> list[int]:
    """Up to ``k`` distinct valid actions: uniformly at random, or (``by_template``) spread over the
    verb templates first (one action of each template present, in random order, then again), so the
    few grab/put/open/switch actions are not drowned by the many walk actions."""
    if len(valid) <= k:
        return list(valid)
    if not by_template:
        return [int(a) for a in rng.choice(valid, size=k, replace=False)]
    groups: dict[int, list[int]] = {}
    for a in valid:
        groups.setdefault(int(world.action_verb[a]), []).append(int(a))
    queues = [list(rng.permutation(g)) for g in groups.values()]
    out: list[int] = []
    while len(out) < k:
        for qi in rng.permutation(len(queues)):
            if queues[qi] and len(out) < k:
                out.append(int(queues[qi].pop()))
    return out


def build_d0(env: HouseholdEnv, n_pairs: int, per_obs: int, rng: np.random.Generator, walk_fraction: float = 0.5,
             by_template: bool = False):
    """The unlabelled part of D0: randomly generated observations and, for each, up to ``per_obs``
    random valid actions. Observations come from two generators: ``World.random_state`` (objects,
    doors, switches and the agent placed at random) and, for ``walk_fraction`` of them, a random
    walk of random length from a freshly sampled episode (states that look like the start of a task).
    Neither touches the training environment, so D0 costs no environment steps."""
    w = env.world
    items, tokens = [], []
    while len(items) < n_pairs:
        last, reason = -1, OK
        if rng.random() < walk_fraction:
            ep = w.sample_episode(int(rng.integers(2**31 - 1)))
            goal_index, state = ep.goal_index, ep.initial_state
            for _ in range(int(rng.integers(0, w.step_limit // 2))):
                valid = w.valid_actions(state)
                last = valid[int(rng.integers(len(valid)))]
                state, reason = w.apply(state, last)
        else:
            goal_index, state = w.random_state(rng)
        if w.is_goal(w.goals[goal_index], state):
            continue
        snap = Snapshot(w.task, goal_index, state, last, reason)
        tok = env.encode(snap)[0]
        valid = w.valid_actions(state)
        for a in pick_actions(w, valid, per_obs, rng, by_template):
            items.append(CriticItem(snap, int(a)))
            tokens.append(tok)
    return items[:n_pairs], np.stack(tokens[:n_pairs])


def pretrain_q(q_net, optimizer, tokens: np.ndarray, actions: np.ndarray, f: np.ndarray, updates: int,
               batch_size: int, rng: np.random.Generator, holdout: float = 0.0, check_every: int = 250,
               info: dict | None = None) -> tuple[float, float]:
    """VI: minimise mean((f - Q(o, a))^2) over D0. Returns the D0 MSE before and after.

    With ``holdout`` > 0 that fraction of D0 is kept out of the gradient steps and the weights with the
    lowest held-out MSE (checked every ``check_every`` steps) are kept: the critic's noise is independent
    per item, so the held-out MSE is noise variance + error against the noise-free value, and stopping
    there keeps the network from memorising the noise of the items it was fitted on."""
    tok_t, act_t, f_t = torch.from_numpy(tokens.astype(np.int64)), torch.from_numpy(actions), torch.from_numpy(f)

    def mse(sel=None) -> float:
        with torch.no_grad():
            t, a, y = (tok_t, act_t, f_t) if sel is None else (tok_t[sel], act_t[sel], f_t[sel])
            return float(sum(((q_net(t[i:i + 4096]).gather(1, a[i:i + 4096, None])[:, 0] - y[i:i + 4096]) ** 2).sum()
                             for i in range(0, len(y), 4096)) / max(1, len(y)))

    before = mse()
    n_val = int(holdout * len(f)) if holdout > 0 else 0
    if n_val:
        perm = torch.from_numpy(rng.permutation(len(f)))
        val, train_idx = perm[:n_val], perm[n_val:]
    else:
        val, train_idx = None, torch.arange(len(f))
    best, best_state, best_step = float("inf"), None, 0
    for u in range(1, updates + 1):
        idx = train_idx[torch.from_numpy(rng.integers(len(train_idx), size=batch_size))]
        q_sa = q_net(tok_t[idx]).gather(1, act_t[idx, None])[:, 0]
        loss = F.mse_loss(q_sa, f_t[idx])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if n_val and (u % check_every == 0 or u == updates):
            m = mse(val)
            if m < best:
                best, best_state, best_step = m, copy.deepcopy(q_net.state_dict()), u
    if best_state is not None:
        q_net.load_state_dict(best_state)
    if info is not None and n_val:
        info.update(vi_holdout_mse=best, vi_best_step=best_step)
    return before, mse()


def as_loss(q_sa: torch.Tensor, f: torch.Tensor, beta: float) -> torch.Tensor:
    """beta * mean over items with a critic value of (f - Q)^2 (0 when none has one). Against the TD
    mean over the whole batch, one labelled item weighs beta * batch / labelled (module docstring)."""
    has_f = ~torch.isnan(f)
    if beta == 0.0 or not bool(has_f.any()):
        return q_sa.new_zeros(())
    return beta * ((torch.where(has_f, f, q_sa) - q_sa) ** 2).sum() / has_f.sum()


def shaped_reward(reward: torch.Tensor, phi: torch.Tensor, phi_next: torch.Tensor, done: torch.Tensor,
                  gamma: float, scale: float) -> torch.Tensor:
    """R Shaping: r + scale * (gamma * phi(o') - phi(o)), phi(terminal) = 0; r where phi is unknown."""
    known = ~(torch.isnan(phi) | torch.isnan(phi_next))
    bonus = scale * (gamma * (1.0 - done) * torch.nan_to_num(phi_next) - torch.nan_to_num(phi))
    return reward + torch.where(known, bonus, torch.zeros_like(bonus))


def parsed_mask(result) -> np.ndarray:
    """True for the critic's answers that parsed to a number (the rest carry the fallback value)."""
    if not result.provenance:
        return np.ones(len(result.values), bool)
    return np.array([p.parsed for p in result.provenance], bool)


def td_target(q_net, target_net, b: dict, reward_n: torch.Tensor, gamma: float, double: bool) -> torch.Tensor:
    """y = sum_k gamma^k r_(t+k) over the sampled chain + gamma^n (1 - done) Q_target(o_(t+n), a*), with
    a* = argmax of the target network (DQN) or of the online network (double DQN), over valid actions."""
    disc = gamma ** torch.arange(reward_n.shape[1], dtype=reward_n.dtype)
    ret = (reward_n * b["cont"] * disc).sum(1)
    with torch.no_grad():
        q_t = masked_q(target_net(b["last_next_obs"]), b["last_next_mask"])
        if double:
            a_star = masked_q(q_net(b["last_next_obs"]), b["last_next_mask"]).argmax(1, keepdim=True)
            q_next = q_t.gather(1, a_star)[:, 0]
        else:
            q_next = q_t.max(1).values
        return ret + gamma ** b["n_used"].to(ret.dtype) * (1.0 - b["last_done"]) * q_next


def steps_to(curve: list[dict], threshold: float = 0.9) -> int | None:
    """First evaluation step whose success rate reaches ``threshold`` (None: never)."""
    return next((row["step"] for row in curve if row["success_rate"] >= threshold), None)


def train(args: Args, critic=None, progress=None) -> dict:
    """Run one training; returns the result dict (also written to ``args.out`` when set).

    ``critic`` replaces ``make_critic(args.critic, ...)`` (tests pass a small double); ``progress``
    is called with (step, total) after every evaluation.
    """
    args.check()  # before any file is touched
    t_start = time.perf_counter()
    seed_everything(args.seed)
    rng = np.random.default_rng([args.seed, 1])
    out = Path(args.out) if args.out else None

    env = HouseholdEnv(args.task, subgoal_reward=args.subgoal_reward)
    eval_env = HouseholdEnv(args.task, tokenizer=env.tokenizer)
    world = env.world
    domain = HouseholdDomain(args.task, gamma=args.gamma)

    mode = critic_mode(args.agent)
    log = None
    if mode is not None and critic is None:
        from vias.training.critic import BackendConfigError, CacheError, make_critic  # noqa: PLC0415

        try:  # before the run folder is touched: a bad spec or a missing key leaves a finished run as it is
            critic = make_critic(args.critic, domain, mode, seed=args.seed, cache_path=args.critic_cache,
                                 batch_size=args.critic_batch)
        except (ValueError, TypeError, BackendConfigError, CacheError) as e:
            raise ArgsError(f"--critic {args.critic}: {e}") from None
    if out:
        out.mkdir(parents=True, exist_ok=True)
        # first: the folder is complete only once this run writes its own result.json (last, below), so
        # an interrupted rerun over a complete folder never leaves the old one beside this run's files
        (out / "result.json").unlink(missing_ok=True)
    if mode is not None and out:
        from vias.training.critic import CriticLogWriter  # noqa: PLC0415

        log = CriticLogWriter(out, append=False)

    q_net = make_tdqn(world, env.tokenizer, args.hidden)
    optimizer = torch.optim.Adam(q_net.parameters(), lr=args.lr, foreach=True)
    rb = ReplayBuffer(args.buffer_size, env.observation_space["tokens"].shape, world.n_actions, args.seed)

    # --- VI: value initialization from critic-labelled random observations -----------------------
    vi = {}
    if uses_vi(args.agent):
        items, d0_tokens = build_d0(env, args.d0_size, args.d0_actions_per_obs, rng,
                                   by_template=args.d0_by_template)
        result = critic.evaluate(items)
        d0_actions = np.array([it.action for it in items], np.int64)
        ok = parsed_mask(result)  # an unparseable answer is no label (not the critic's fallback value)
        if not ok.any():
            raise ArgsError(f"--critic {args.critic}: none of the {len(items)} Value Initialization answers parsed as a "
                            f"value in [0, 1] (first: {result.provenance[0].raw_answer if result.provenance else None!r}); there is nothing to pre-train on")
        before, after = pretrain_q(q_net, optimizer, d0_tokens[ok], d0_actions[ok], result.values[ok],
                                   args.vi_updates, args.vi_batch_size, rng, holdout=args.vi_holdout, info=vi)
        vi |= {"d0_size": len(items), "d0_mse_before": before, "d0_mse_after": after,
              "d0_invalid": int((~ok).sum())}
        if log:
            log.write_result(0, result)
    target_net = copy.deepcopy(q_net)

    # --- learning loop ---------------------------------------------------------------------------
    eps_start = args.vi_eps_start if uses_vi(args.agent) else args.eps_start
    eps_steps = int(args.exploration_fraction * args.total_steps)
    pending: list[tuple[int, CriticItem, CriticItem | None]] = []  # (replay slot, item, item for o')

    def flush(step: int) -> None:
        if not pending:
            return
        if mode is CriticMode.V:  # R shaping: potentials of o and o' in one request
            items = [it for _, a, b in pending for it in (a, b)]
            vals = critic.evaluate(items)
            v = np.where(parsed_mask(vals), vals.values, np.nan)
            for k, (slot, _, _) in enumerate(pending):
                rb.f[slot], rb.aux[slot] = v[2 * k], v[2 * k + 1]
            if log:
                log.write_result(step, vals)
        else:
            res = critic.evaluate([it for _, it, _ in pending])
            slots = np.array([s for s, _, _ in pending])
            rb.f[slots] = np.where(parsed_mask(res), res.values, np.nan)
            if log:
                with torch.no_grad():
                    learned = q_net(torch.from_numpy(rb.obs[slots].astype(np.int64)))
                    learned = learned.gather(1, torch.from_numpy(rb.action[slots])[:, None])[:, 0].tolist()
                log.write_result(step, res, learned_values=learned)
        pending.clear()

    curve = []

    def record(step: int) -> None:
        success, length = evaluate(q_net, eval_env, args.eval_episodes)
        curve.append({"step": step, "success_rate": success, "avg_steps": length,
                      "epsilon": linear_schedule(eps_start, args.eps_end, eps_steps, step),
                      "beta": beta_now(step), "wall_s": round(time.perf_counter() - t_start, 2)})
        if progress:
            progress(step, args.total_steps)

    def beta_now(step: int) -> float:
        """The weight of the critic term at this step (logged in the curve): AS's schedule, Q Shaping's
        constant inside its window (it was logged as 0 there)."""
        if args.agent == "qshape":
            return args.qshape_beta if qshape_on(args, step) else 0.0
        if not uses_as(args.agent):
            return 0.0
        return beta_schedule(args.beta_schedule, args.beta0, step, half_life=args.beta_half_life,
                             duration=args.beta_duration)

    record(0)
    obs, _ = env.reset(seed=args.seed)
    episodes, successes, loop_breaks = 0, 0, 0
    taken: set[tuple] = set()  # (observation, action) pairs already taken in this training episode
    for step in range(1, args.total_steps + 1):
        eps = linear_schedule(eps_start, args.eps_end, eps_steps, step)
        snap = env.last_snapshot
        seen_key = snap if args.repeat_key == "observation" else (snap.goal_index, snap.state)
        if rng.random() < eps:
            valid = np.flatnonzero(obs["action_mask"])
            action = int(valid[rng.integers(len(valid))])
        else:
            action = greedy_action(q_net, obs["tokens"], obs["action_mask"])
            if args.explore_repeats and (seen_key, action) in taken:
                valid = np.flatnonzero(obs["action_mask"])
                others = valid[valid != action]
                if len(others):
                    action = int(others[rng.integers(len(others))])
                    loop_breaks += 1
        taken.add((seen_key, action))
        next_obs, reward, term, trunc, _ = env.step(action)
        slot = rb.add(obs["tokens"], action, reward, next_obs["tokens"], term, next_obs["action_mask"],
                      boundary=term or trunc)
        if mode is not None and queries_critic(args, step):
            nxt = CriticItem(env.last_snapshot) if mode is CriticMode.V else None
            pending.append((slot, CriticItem(snap) if mode is CriticMode.V else CriticItem(snap, action), nxt))
            if len(pending) >= args.critic_batch:
                flush(step)
        obs = next_obs
        if term or trunc:
            episodes += 1
            successes += bool(term)
            taken.clear()
            obs, _ = env.reset()

        if step > args.learning_starts and step % args.train_freq == 0:
            b = rb.sample(args.batch_size, args.n_step)
            reward_n = b["reward_n"]  # [B, n]: the chain's rewards
            if args.agent == "rshape":
                reward_n = shaped_reward(reward_n, b["f_n"], b["aux_n"], b["done_n"], args.gamma, args.rshape_scale)
            y = td_target(q_net, target_net, b, reward_n, args.gamma, args.double_dqn)
            q_sa = q_net(b["obs"]).gather(1, b["action"][:, None])[:, 0]
            loss = F.mse_loss(q_sa, y)
            if uses_as(args.agent):
                loss = loss + as_loss(q_sa, b["f"], beta_now(step))
            elif args.agent == "qshape" and qshape_on(args, step):
                label = torch.where(torch.isnan(b["f"]), b["f"], (b["f"] >= args.qshape_threshold).float())
                loss = loss + as_loss(q_sa, label, args.qshape_beta)
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(q_net.parameters(), args.max_grad_norm)
            optimizer.step()
        if step % args.target_update == 0:
            target_net.load_state_dict(q_net.state_dict())
        if step % args.eval_every == 0:
            flush(step)
            record(step)
    flush(args.total_steps)
    if curve[-1]["step"] < args.total_steps:  # total_steps not a multiple of eval_every: the curve ends at the end
        record(args.total_steps)
    final_success, final_steps = evaluate(q_net, eval_env, args.final_eval_episodes, seed_base=FINAL_SEED_BASE)

    stats = critic.stats() if critic is not None else {}
    result = {
        "task": args.task, "agent": args.agent, "agent_revision": agent_revision(args.agent), "seed": args.seed,
        "critic": getattr(critic, "backend_name", None) if critic is not None else None,
        "critic_simulated": bool(critic is not None and str(getattr(critic, "backend_name", "")).startswith("sim")),
        "final_success": curve[-1]["success_rate"], "final_success_100": final_success,
        "final_avg_steps_100": final_steps, "best_success": max(r["success_rate"] for r in curve),
        "steps_to_0.9": steps_to(curve), "train_episodes": episodes, "train_successes": successes,
        "train_loop_breaks": loop_breaks,
        "wall_s": round(time.perf_counter() - t_start, 2), "vi": vi, "critic_stats": stats,
        "args": asdict(args), "curve": curve,
    }
    if log:
        log.close() if hasattr(log, "close") else None
    if out:
        torch.save(q_net.state_dict(), out / "model.pt")
        with (out / "curve.csv").open("w", newline="") as fh:
            wr = csv.DictWriter(fh, fieldnames=list(curve[0]))
            wr.writeheader()
            wr.writerows(curve)
        write_json_atomic(out / "result.json", result, indent=1)  # last: its presence marks the run complete
    result["model"] = q_net
    return result
