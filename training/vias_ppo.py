"""VIAS for PPO with GAE on the Ned skills: Adaptive Shaping of V(s) by critic feedback.

    vias-train-vias-ppo --task grab --total-timesteps 400000 --seed 0 --critic sim-noisy

How the shaping enters Stable-Baselines3's PPO (no copy of its training loop)
-----------------------------------------------------------------------------
Every ``every_m`` environment steps the callback asks the critic for V feedback ``f`` in [0, 1]
on the states just visited (all parallel envs, one batched query). When the rollout is complete,
SB3 has computed GAE advantages and the value targets ``R`` (= advantage + V). For each state
with feedback we replace the target by

    R' = (R + beta * f_hat) / (1 + beta)

which is the minimiser over V of ``(R - V)^2 + beta * (f_hat - V)^2``: PPO's value loss on R'
has the same gradient direction as the shaped loss "TD + beta * (f - V)" of the paper, up to the
constant factor (1 + beta). That holds state by state, so for the whole regression only when every
state has feedback (``every_m = 1``, the default); with M > 1 the unqueried states keep weight 1
against the queried states' 1 + beta in the shaped loss, but equal weight here.
We chose the shaped *target* over a second loss term because it needs only the ``on_rollout_end``
callback hook, leaves SB3's loss, clipping and logging untouched, and
keeps the advantages (and so the policy gradient of this rollout) exactly PPO's: the critic acts
on V, as the paper prescribes for GAE, and reaches the policy through better V in later rollouts.
The regression over many states also averages the critic's per-state noise.

``--shape-gae`` is the other reading: put the shaped estimate ``V' = (V + beta f_hat)/(1 + beta)``
of the queried states into GAE at once (advantages recomputed, targets A' + V'). Since
``A'_t = r_t + gamma V'_{t+1} + gamma lambda A'_{t+1} - V'_t``, the V'_t term cancels out of state
t's own target ``A'_t + V'_t``: f_t reaches the target of state t - 1 (one step earlier) and the
advantages, and the first state of an episode's f reaches no value target at all. Its weight there
is small: V'_t enters state t - 1's advantage and target with gamma (1 - lambda) (about 0.05 at
PPO's 0.98 and 0.95), and earlier states' with further factors gamma lambda; in state t's own
advantage it enters as -V'_t, a function of the state alone (a baseline), which moves the policy
gradient only through noise, not in expectation. It acts on this rollout's policy gradient, noise
included; in our pilot (Grab, seed 0, 150k steps) it ended below the default (smoothed return 0.3
vs 0.9 with beta0 1), so it is off by default.

``f`` lives in [0, 1] while PPO's V is in (VecNormalize-scaled) return units, so ``f`` is mapped
onto the return scale; the paper does not say how it scaled f for PPO. ``--f-map affine`` (default):
``f_hat = lo + f * (hi - lo)`` with ``lo``, ``hi`` running (EMA) 5th and 95th percentiles of R.
``--f-map calibrated``: ``f_hat = E[R | f]``, a monotone piecewise-linear map through running (EMA)
means of R in ten bins of f, fitted on the (f, R) pairs of the rollouts so far (parsed answers
only: an answer with no number says nothing about its state's return). The critic audit
motivated it: on Grab the mean return is flat for f < 0.5 and steep above 0.6, so an affine map
pulls V along a slope the returns do not have; a calibrated map shapes V only with what f
actually predicts about R.
``--f-map fixed``: ``f_hat = f * f_scale`` (divided by VecNormalize's return scale when rewards are
normalised), with ``f_scale`` the return that f = 1 stands for. It is the map for the sparse reward
(``--reward sparse``): until the first successes every return is 0, so the affine and calibrated
maps, which are fitted to the returns, would map every f to 0 and shape nothing.

``beta`` decays linearly from ``beta0`` to ``beta_min`` over the first ``beta_decay_fraction`` of
training (a ``Schedule`` in SB3's sense, fed ``progress_remaining``). A fraction above 1 sets the
slope only: beta has not reached ``beta_min`` when training ends, so a run of N steps with fraction
``k * F`` has, at every step, the beta of a run of ``k * N`` steps with fraction F, up to float
rounding (~1e-16; e.g. 500k steps with 1.6 follows the schedule of 1M steps with the default 0.8
up to 500k).

Defaults (``every_m=1``, ``beta0=3``, linear decay to 0 over 80 % of training) come from a
one-seed pilot on Grab and Put at 150k steps (training/results/README.md, "Pilot: the shaping defaults"): with beta0 = 1, 3, 10 and
M = 1, beta0 = 3 was the only setting that reached PPO's final Grab return clearly sooner; on Put
none did. The paper does not give its M or beta for PPO.

Value Initialization is not used for on-policy PPO (as in the paper), but stays available with
``--vi-samples N``: N states from random-action rollouts are labelled by the critic, f is mapped
onto the return scale by the same ``--f-map``, fitted on those rollouts' returns, and V is
regressed onto it before learning (:func:`value_initialization`).

The critic's statistics (queries, cache hits, invalid answers) and f against the learned V are
printed every rollout, written to a critic log (``vias-critic audit`` reads it), to
``critic_history.json`` and to a Rerun recording of the training run (``critic.rrd``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro
from stable_baselines3.common.callbacks import BaseCallback

from vias.runtime.config import load_profile
from vias.runtime.tasks import ned
from vias.training.critic import CriticItem, CriticLogWriter, CriticMode, make_critic

from .ned_domain import GAMMA_C, NedDomain, gamma_c_problem
from .ppo_ned import Args as PPOArgs
from .files import usage_error, write_json_atomic
from .ppo_ned import default_run_dir, ppo_args_problem, train


@dataclass
class Args(PPOArgs):
    critic: str = "sim-noisy"
    """critic spec: sim-clean | sim-noisy | sim-poor (SIMULATED from privileged state) or openai:gpt-4o, ..."""
    critic_seed: int = 0
    critic_gamma: float = GAMMA_C
    """per-tick discount of the simulated critic's value (GAMMA_C = 0.9, every committed run; PPO's own gamma is 0.98)"""
    every_m: int = 1
    """query the critic every M steps of each env (the paper's M)"""
    beta0: float = 3.0
    """initial shaping weight"""
    beta_min: float = 0.0
    beta_decay_fraction: float = 0.8
    """beta falls linearly from beta0 to beta_min over this fraction of training (> 1: still above beta_min at the end)"""
    f_map: Literal["affine", "calibrated", "fixed"] = "affine"
    """how f in [0, 1] is mapped onto the return scale (see the module docstring)"""
    f_scale: float = ned.SUCCESS_BONUS
    """--f-map fixed: the return that f = 1 stands for, in raw reward units (the success bonus)"""
    invalid_feedback: Literal["fallback", "skip"] = "fallback"
    """an answer that did not parse: "fallback" shapes with the fallback value 0 (the issue's rule);
    "skip" shapes nothing at that state (as the household learners do). A failed request, where
    no answer came at all, is never feedback"""
    shape_gae: bool = False
    """instead of shaping V's regression target, put the shaped value estimate
    V' = (V + beta f_hat) / (1 + beta) of the states with feedback into GAE (advantages recomputed,
    targets = A' + V'). V'_t cancels out of state t's own target A'_t + V'_t: f reaches the
    previous state's target (through gamma V'_t) and this rollout's advantages, not its own state's"""
    vi_samples: int = 0
    """Value Initialization states (0: off, as in the paper for on-policy PPO)"""
    vi_epochs: int = 20
    """VI: passes over the labelled states"""
    vi_batch_size: int = 256
    vi_lr: float = 1e-3
    cache: str = ""
    """critic cache (SQLite); default <run_dir>/critic.sqlite"""
    rerun: bool = True
    """write <run_dir>/critic.rrd with critic statistics over training"""
    critic_after_decay: bool = False
    """keep asking the critic once beta is 0 for good (after the decay to beta_min 0: by default the
    last 20 % of training).
    Those answers shape nothing; they only extend the f-against-V statistics to the end of training.
    Off by default, so a paid LLM critic is asked only where its answer is used, as the household
    learners do. The committed runs were made before this option, with the queries: the flag gives
    their critic statistics again. The networks are the same either way"""


def f_map_text(f_map: str, f_scale: float) -> str:
    """The f map as run metadata and summaries name it: "fixed (f_scale 10)", else just the map."""
    return f"{f_map} (f_scale {f_scale:g})" if f_map == "fixed" else f_map


class FCalibration:
    """A monotone map f -> E[R | f]: EMA means of R in ``bins`` equal bins of f, linearly interpolated
    between the centres of the bins seen so far and made non-decreasing (running maximum), since a
    higher critic value should never predict a lower return."""

    def __init__(self, bins: int = 10, ema: float = 0.1) -> None:
        self.edges = np.linspace(0.0, 1.0, bins + 1)
        self.centres = 0.5 * (self.edges[:-1] + self.edges[1:])
        self.means = np.full(bins, np.nan)
        self.ema = ema

    def update(self, f: np.ndarray, R: np.ndarray) -> None:
        idx = np.clip(np.digitize(f, self.edges[1:-1]), 0, len(self.centres) - 1)
        for b in np.unique(idx):
            m = float(R[idx == b].mean())
            self.means[b] = m if np.isnan(self.means[b]) else (1 - self.ema) * self.means[b] + self.ema * m

    @property
    def fitted(self) -> bool:
        """Whether any bin has a mean yet (before that the map is undefined)."""
        return bool((~np.isnan(self.means)).any())

    def __call__(self, f: np.ndarray) -> np.ndarray:
        seen = ~np.isnan(self.means)
        if not seen.any():
            raise RuntimeError("FCalibration used before any update")
        return np.interp(f, self.centres[seen], np.maximum.accumulate(self.means[seen]))


def linear_beta(args: Args):
    def schedule(progress_remaining: float) -> float:
        done = 1.0 - progress_remaining
        if done >= args.beta_decay_fraction:
            return args.beta_min
        return args.beta0 + (args.beta_min - args.beta0) * done / args.beta_decay_fraction

    return schedule


def feedback_mask(res, invalid_feedback: str) -> np.ndarray:
    """Which of a critic result's values are feedback to shape with: every parsed answer; an
    unparsed answer's fallback only with ``invalid_feedback == "fallback"``; never the fallback of a
    request that got no answer (a transport failure: an outage is no statement about the state)."""
    prov = res.provenance
    if len(prov) != len(res.values):
        raise ValueError(f"critic result has {len(res.values)} values but {len(prov)} provenance records")
    return np.array([p.parsed or (invalid_feedback == "fallback" and p.raw_answer is not None) for p in prov], bool)


def shaped_target(x: np.ndarray, f_hat: np.ndarray, beta: float) -> np.ndarray:
    """(x + beta f_hat) / (1 + beta): the minimiser over V of (x - V)^2 + beta (f_hat - V)^2. With x
    the value target R it is the shaped target R'; with x the value estimate V, ``--shape-gae``'s V'."""
    return (x + beta * f_hat) / (1.0 + beta)


class AdaptiveShaping(BaseCallback):
    """AS on V: query f every M steps, shape the value targets at rollout end."""

    def __init__(self, args: Args, critic, run_dir: Path) -> None:
        super().__init__()
        self.args, self.critic = args, critic
        self.history_path = run_dir / "critic_history.json"  # rewritten (atomically) after every rollout
        self.beta = linear_beta(args)
        self.lo = self.hi = None
        self.calibration = FCalibration() if args.f_map == "calibrated" else None
        self.pending: list[tuple] = []  # (buffer pos, CriticResult over envs, V[n_envs], timestep)
        self._calls = 0
        self.history: list[dict] = []
        self.log = CriticLogWriter(run_dir / "critic_log.jsonl", append=False)
        self.rr = None
        if args.rerun:
            import rerun as rr

            self.rr = rr.RecordingStream("vias-train", recording_id=f"{args.task}-vias-seed{args.seed}", send_properties=False)
            self.rr.set_sinks(rr.FileSink(str(run_dir / "critic.rrd")))
            rr.set_log_time_enabled(False, recording=self.rr)

    def _on_training_start(self) -> None:
        self._raw_last = self.model.get_env().get_original_obs().copy()

    def _on_rollout_start(self) -> None:
        self.pending.clear()

    def _on_step(self) -> bool:
        raw_now = self._raw_last  # s_t: the state rollout_buffer.add stores right after this call
        self._raw_last = self.model.get_env().get_original_obs().copy()
        self._calls += 1
        if self._calls % self.args.every_m:
            return True
        if not self.args.critic_after_decay and self.args.beta_min == 0.0 and self.beta(self.model._current_progress_remaining) == 0.0:
            # beta is 0 for good (beta_min 0; SB3 updates the progress after each rollout, so this is the
            # beta the rollout end shapes with). With beta_min > 0 a beta of 0 (beta0 0) is followed by
            # shaping, and a calibrated f map learns from these answers, so they are asked for
            return True
        res = self.critic.evaluate([CriticItem(o.astype(np.float64)) for o in raw_now])
        v = self.locals["values"].detach().cpu().numpy().reshape(-1)
        self.pending.append((self.model.rollout_buffer.pos, res, v.copy(), self.num_timesteps))
        return True

    def _on_rollout_end(self) -> None:
        buf = self.model.rollout_buffer
        R = buf.returns
        lo, hi = np.percentile(R, 5), np.percentile(R, 95)
        self.lo = lo if self.lo is None else 0.9 * self.lo + 0.1 * lo
        self.hi = hi if self.hi is None else 0.9 * self.hi + 0.1 * hi
        beta = self.beta(self.model._current_progress_remaining)
        masks = [feedback_mask(res, self.args.invalid_feedback) for _, res, _, _ in self.pending]
        # the calibrated map is fitted on this rollout's unshaped targets first, and on parsed answers
        # only: a fallback f (an answer with no number) says nothing about its state, so in the f = 0
        # bin it would pull E[R | f = 0] toward the mean return (it may still shape, by the mode)
        fits = [feedback_mask(res, "skip") for _, res, _, _ in self.pending] if self.calibration is not None else []
        if any(m.any() for m in fits):
            self.calibration.update(np.concatenate([res.values[m] for (_, res, _, _), m in zip(self.pending, fits)]).astype(np.float64),
                                    np.concatenate([R[pos][m] for (pos, _, _, _), m in zip(self.pending, fits)]).astype(np.float64))
        # with the calibrated map and no parsed answer yet (e.g. a critic whose every answer so far had
        # no number) there is no map to shape with: the rollout is left unshaped
        mappable = self.calibration is None or self.calibration.fitted
        fs, f_hats, vs = [], [], []
        for (pos, res, v, step), m in zip(self.pending, masks):
            # the critic log keeps the prompt link (provenance), the learned V at query time and the
            # rollout's unshaped lambda-return target as the observed return (every answer, used or not)
            self.log.write_result(step, res, learned_values=v.tolist(), observed_returns=R[pos].astype(float).tolist())
            if not m.any() or not mappable:
                continue
            f = res.values.astype(np.float64)[m]
            f_hat = self._f_hat(f)
            if beta > 0:
                shaped = buf.values if self.args.shape_gae else R  # V inside GAE, or V's regression target
                shaped[pos, m] = shaped_target(shaped[pos, m], f_hat, beta)
            fs.append(f)
            f_hats.append(f_hat)
            vs.append(v[m])
        if beta > 0 and self.args.shape_gae and self.pending:
            # GAE again with the shaped V of the visited states; SB3 sets returns = advantages + values
            buf.compute_returns_and_advantage(last_values=self.locals["values"], dones=self.locals["dones"])
        stats = self.critic.stats()
        row = {"timesteps": self.num_timesteps, "beta": beta, "queries": stats.get("queries", 0), "cache_hits": stats.get("cache_hits", 0),
               "invalid": stats.get("invalid", 0)}
        if fs:
            f_all, v_all = np.concatenate(fs), np.concatenate(vs)
            row["corr_f_V"] = float(np.corrcoef(f_all, v_all)[0, 1]) if f_all.std() > 0 and v_all.std() > 0 else float("nan")
            row["mean_f"] = float(f_all.mean())
            # f mapped onto the return scale next to the learned V it shapes: the "f against V" curve
            row["mean_f_hat"] = float(np.concatenate(f_hats).mean())
            row["mean_V"] = float(v_all.mean())
        self.history.append(row)
        self.write_history()  # an interrupted run keeps the statistics of its finished rollouts
        if self.args.progress:
            idle = not self.pending  # every_m > rollout length, or beta 0 without --critic-after-decay
            print(f"[{self.args.task}/vias] step {self.num_timesteps:>8d}  beta {beta:.3f}  critic queries {row['queries']:.0f} "
                  f"hits {row['cache_hits']:.0f} invalid {row['invalid']:.0f}  " +
                  ("critic not asked this rollout" if idle else
                   f"corr(f, V) {row.get('corr_f_V', float('nan')):+.2f}  "
                   f"mean f_hat {row.get('mean_f_hat', float('nan')):+.2f} vs V {row.get('mean_V', float('nan')):+.2f}"), flush=True)
        if self.rr is not None:
            self.rr.set_time("timesteps", sequence=self.num_timesteps)
            import rerun as rr

            for k, val in row.items():
                if k != "timesteps" and np.isfinite(val):
                    self.rr.log(f"critic/{k}", rr.Scalars(float(val)))

    def write_history(self) -> None:
        write_json_atomic(self.history_path, self.history, indent=1)

    def _f_hat(self, f: np.ndarray) -> np.ndarray:
        return map_f(self.args, f, self.lo, self.hi, self.calibration, return_scale(self.model.get_env()))

    def _on_training_end(self) -> None:
        self.log.close()
        if self.rr is not None:
            self.rr.flush()
            self.rr.disconnect()


def discounted_returns(rewards: np.ndarray, dones: np.ndarray, gamma: float) -> np.ndarray:
    """Returns-to-go ``G_t = r_t + gamma (1 - done_t) G_{t+1}`` of [steps, envs] arrays, 0 after the
    last step. An episode's end, terminal or time limit, ends its return (a random policy has no V
    to bootstrap a time limit with)."""
    G = np.zeros(rewards.shape, np.float64)
    nxt = np.zeros(rewards.shape[1], np.float64)
    for t in range(len(rewards) - 1, -1, -1):
        nxt = rewards[t] + gamma * (1.0 - dones[t]) * nxt
        G[t] = nxt
    return G


def map_f(args: Args, f: np.ndarray, lo: float, hi: float, calibration, return_scale: float) -> np.ndarray:
    """f in [0, 1] onto the return scale by ``--f-map`` (module docstring): the one map that both the
    shaping (fitted on each rollout's targets) and Value Initialization (fitted on its random
    rollouts' returns) use."""
    if args.f_map == "calibrated":
        return calibration(f)
    if args.f_map == "fixed":
        return f * (args.f_scale / return_scale)
    return lo + f * (hi - lo)


def return_scale(env) -> float:
    """VecNormalize's divisor of the rewards (1 when rewards are not normalised)."""
    return float(np.sqrt(env.ret_rms.var + env.epsilon)) if getattr(env, "norm_reward", False) else 1.0


def value_initialization(model, critic, args: Args) -> dict:
    """Optional VI for PPO (off by default, as in the paper): regress V onto critic feedback on the
    states of random-action rollouts before learning.

    V is in (normalised) return units and f in [0, 1], so the labels are f mapped by the same
    ``--f-map`` as the shaping, fitted to what those states' returns are: the discounted returns-to-go
    ``G`` of the random rollouts (PPO's gamma, rewards normalised with VecNormalize's statistics at
    the end of the rollouts; ``max_ticks`` more steps per env, so the last labels see a whole
    episode). Affine: ``lo, hi`` = 5th / 95th percentiles of ``G``, as the shaping takes them of
    each rollout's targets; calibrated: E[G | f] in bins of f (parsed answers only); fixed: ``f * f_scale / scale``.
    Observations are normalised with the statistics at the end of the rollouts, the ones learning
    starts with. Only the states whose answer is feedback (:func:`feedback_mask`) are labels. The
    shaping's own map is not seeded from VI's: it is fitted on the first rollout as without VI.
    VI with AS still differs from AS alone in more than the V that learning starts from: VI's
    random steps also update VecNormalize's observation and return statistics (kept, since V was
    fitted on observations normalised with them), and learning starts from other episodes."""
    env = model.get_env()
    n = env.num_envs
    labelled_steps = -(-args.vi_samples // n)
    rng = np.random.default_rng(args.seed)
    env.reset()
    raws, rewards, dones = [], [], []
    for _ in range(labelled_steps + args.max_ticks):
        raws.append(env.get_original_obs().copy())
        _, _, done, _ = env.step(rng.uniform(-1, 1, size=(n, 4)).astype(np.float32))
        rewards.append(env.get_original_reward().astype(np.float64))
        dones.append(done.astype(np.float64))
    norm_rewards = np.asarray(env.normalize_reward(np.stack(rewards)), np.float64)  # elementwise, so all steps at once
    G = discounted_returns(norm_rewards, np.stack(dones), model.gamma)[:labelled_steps].reshape(-1)[: args.vi_samples]
    raw = np.concatenate(raws[:labelled_steps])[: args.vi_samples]
    res = critic.evaluate([CriticItem(o.astype(np.float64)) for o in raw])
    # the same rule as the shaping: a request that got no answer is no label, an unparsed answer's
    # fallback 0 only with --invalid-feedback fallback
    keep = feedback_mask(res, args.invalid_feedback)
    lo, hi = float(np.percentile(G, 5)), float(np.percentile(G, 95))
    calibration = None
    parsed = feedback_mask(res, "skip")  # the calibrated map is fitted on parsed answers only, as in the shaping
    if args.f_map == "calibrated":
        if parsed.any():
            calibration = FCalibration()
            calibration.update(res.values.astype(np.float64)[parsed], G[parsed])
        else:  # no parsed answer: no map, so no label (V is left as it is, as after an outage)
            keep = np.zeros_like(keep)
    f = res.values.astype(np.float64)[keep]
    scale = return_scale(env)
    y = torch.as_tensor(map_f(args, f, lo, hi, calibration, scale) if keep.any() else np.zeros(0), dtype=torch.float32)
    x = torch.as_tensor(np.asarray(env.normalize_obs(raw), np.float32)[keep])

    def mse(xb=x, yb=y) -> torch.Tensor:
        return ((model.policy.predict_values(xb).squeeze(-1) - yb) ** 2).mean()

    with torch.no_grad():
        initial = float(mse()) if len(y) else float("nan")
    opt = torch.optim.Adam(model.policy.parameters(), lr=args.vi_lr)
    gen = torch.Generator().manual_seed(args.seed)
    for _ in range(args.vi_epochs if len(y) else 0):  # no label at all (e.g. an outage): V is left as it is
        for idx in torch.randperm(len(y), generator=gen).split(args.vi_batch_size):
            loss = mse(x[idx], y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    # SB3 took its first observation before the callbacks started; VI's random steps moved the envs
    # on, so learning starts from a fresh reset, and SB3 must start from that one too (else the first
    # transition of each env pairs the old observation with the new state)
    model._last_obs = env.reset()
    model._last_episode_starts = np.ones((env.num_envs,), dtype=bool)
    with torch.no_grad():
        final = float(mse()) if len(y) else float("nan")
    if not len(y):
        print(f"[{args.task}/vias] Value Initialization skipped: none of the {len(raw)} critic answers is feedback", flush=True)
    corr = float(np.corrcoef(f, G[keep])[0, 1]) if keep.sum() > 1 and f.std() > 0 and G[keep].std() > 0 else float("nan")
    out = {"vi_samples": len(raw), "vi_labels": int(keep.sum()), "vi_initial_mse": initial, "vi_final_mse": final,
           "vi_return_mean": float(G.mean()), "vi_corr_f_return": corr, "vi_return_scale": scale, "vi_label_mean": float(y.mean()) if len(y) else float("nan")}
    if args.f_map == "affine":
        out |= {"vi_map_lo": lo, "vi_map_hi": hi}
    if args.progress:
        print(f"[{args.task}/vias] Value Initialization: {out['vi_labels']} labels on {len(raw)} random-action states, "
              f"f map {f_map_text(args.f_map, args.f_scale)}, corr(f, return) {corr:+.2f}, MSE {initial:.3f} -> {final:.3f}", flush=True)
    return out


class _VIAtStart(BaseCallback):
    def __init__(self, critic, args: Args) -> None:
        super().__init__()
        self.critic, self.args, self.result = critic, args, {}

    def _on_training_start(self) -> None:
        self.result = value_initialization(self.model, self.critic, self.args)

    def _on_step(self) -> bool:
        return True


def ned_domain_for(args: Args) -> NedDomain:
    """The critic's domain for a run: its task and critic gamma, and the TCP step of a unit action and
    the gripper's travel per tick of the profile the envs run (``--profile``), so the simulated value
    counts ticks at those rates."""
    prof = load_profile(args.profile)
    return NedDomain(args.task, args.critic_gamma, ee_step=prof.limits.ee_step,
                     grip_step=prof.limits.gripper_speed * prof.rates.ctrl_dt)


def train_vias(args: Args) -> dict:
    run_dir = Path(args.run_dir or default_run_dir(args, "vias_ppo"))
    run_dir.mkdir(parents=True, exist_ok=True)
    args.run_dir = str(run_dir)
    critic = make_critic(args.critic, ned_domain_for(args), CriticMode.V, seed=args.critic_seed, cache_path=args.cache or run_dir / "critic.sqlite")
    shaping = AdaptiveShaping(args, critic, run_dir)
    callbacks = [shaping]
    vi = None
    if args.vi_samples > 0:
        vi = _VIAtStart(critic, args)
        callbacks.insert(0, vi)
    meta = {"vias.critic": critic.backend_name, "vias.critic_simulated": str(critic.backend_name.startswith("simulated:")).lower(),
            "vias.shaping": f"AS on V: every_m={args.every_m}, beta0={args.beta0}, beta_min={args.beta_min}, decay_fraction={args.beta_decay_fraction}, "
                            f"f_map={f_map_text(args.f_map, args.f_scale)}, shape_gae={args.shape_gae}, critic_gamma={args.critic_gamma}, "
                            f"invalid_feedback={args.invalid_feedback}; "
                            f"VI samples={args.vi_samples}"}
    result = train(args, algo_name="vias_ppo", callbacks=callbacks, extra_metadata=meta)
    result["critic"] = critic.backend_name
    result["critic_stats"] = critic.stats()
    if vi is not None:
        result.update(vi.result)
    shaping.write_history()
    write_json_atomic(run_dir / "result.json", result)
    print(critic.summary_table())
    if hasattr(critic, "close"):
        critic.close()
    return result


def shaping_problem(f_map: str, reward: str, norm_reward: bool) -> str | None:
    """Why these settings cannot shape V sensibly, or None. ``--f-map fixed`` divides f by
    VecNormalize's return scale; with the sparse reward every return is 0 until the first success,
    that scale collapses (a variance of 1e-7 after 256 updates) and f_hat grows to ~3e4 f, while the
    normalised rewards it competes with are clipped at 10."""
    if f_map == "fixed" and reward == "sparse" and norm_reward:
        return "--f-map fixed with --reward sparse needs --no-norm-reward (the return scale it divides by is ~0 before the first success)"
    return None


def vias_args_problem(a) -> str | None:
    """Why these shaping settings cannot train, or None; checked before any run folder is made, so a
    bad value is one line at the start, not an exception at the first step of every VIAS run.
    ``a`` is this module's :class:`Args` or ``vias-fig2``'s (which has no ``beta_min`` / ``vi_*``)."""
    if problem := gamma_c_problem(a.critic_gamma, "--critic-gamma"):
        return problem
    if a.every_m < 1:
        return f"--every-m must be >= 1 (query the critic every M steps), got {a.every_m}"
    for flag, value in (("--beta0", a.beta0), ("--beta-min", getattr(a, "beta_min", 0.0))):
        if not (np.isfinite(value) and value >= 0):  # beta = -1 would divide by zero in shaped_target
            return f"{flag} must be a finite number >= 0, got {value!r}"
    if not (np.isfinite(a.beta_decay_fraction) and a.beta_decay_fraction >= 0):
        return f"--beta-decay-fraction must be a finite number >= 0 (a fraction of training; > 1 leaves beta above beta_min at the end), got {a.beta_decay_fraction!r}"
    if a.f_map == "fixed" and not (np.isfinite(a.f_scale) and a.f_scale > 0):
        return f"--f-scale must be a finite number > 0 with --f-map fixed, got {a.f_scale!r}"
    if isinstance(a, Args) and a.vi_samples < 0:  # vias-fig2 checks its own --vi-samples for the vias_vi agent
        return f"--vi-samples must be >= 0 (0: no Value Initialization), got {a.vi_samples}"
    return shaping_problem(a.f_map, a.reward, a.norm_reward)


def critic_problem(spec: str, critic_gamma: float = GAMMA_C, cache: str = "") -> str | None:
    """Why the critic ``spec`` cannot be made (unknown spec, missing key or SDK), or its ``--cache``
    file opened, or None. The critic is built once, with no cache file and no request sent, so a
    typo or a missing key is one line before any run folder is made or any PPO run trains."""
    from vias.training.critic import BackendConfigError, CacheError, CriticCache

    try:
        critic = make_critic(spec, NedDomain("grab", critic_gamma), CriticMode.V, cache_path=None)
    except (ValueError, TypeError, BackendConfigError) as e:
        return f"--critic {spec}: {e}"
    critic.close()
    if cache:
        try:
            CriticCache(cache).close()
        except CacheError as e:
            return f"--cache {cache}: {e}"
    return None


def main() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = tyro.cli(Args)
    # before any run folder is made
    if problem := ppo_args_problem(args) or vias_args_problem(args) or critic_problem(args.critic, args.critic_gamma, args.cache):
        usage_error("vias-train-vias-ppo", problem)
    train_vias(args)


if __name__ == "__main__":
    main()
