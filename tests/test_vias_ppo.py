"""VIAS for PPO: the Ned critic domain, the shaped value target, determinism with a critic."""

import dataclasses
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from vias.runtime.tasks import ned
from vias.runtime.tasks.env import NedSkillEnv
from vias.training.critic import CriticItem, CriticMode, make_critic
from vias.training.ned_domain import NedDomain, privileged_v
from vias.training.vias_ppo import Args, linear_beta, shaped_target, train_vias, vias_args_problem
from test_env import scripted


@pytest.mark.parametrize("task", ["grab", "put"])
def test_privileged_value_rises_along_a_successful_scripted_episode(task):
    env = NedSkillEnv(task)
    pol = scripted(task)
    obs, _ = env.reset(seed=3)
    values = [privileged_v(obs, task)]
    for _ in range(env.max_ticks):
        obs, r, term, trunc, info = env.step(pol(obs))
        values.append(privileged_v(obs, task))
        if term or trunc:
            break
    assert info["success"] and values[-1] == 1.0
    assert values[0] < 0.5
    v = np.array(values)
    assert np.mean(np.diff(v) >= -1e-9) > 0.8  # mostly monotone: progress is rewarded by the critic
    assert np.all((v >= 0) & (v <= 1))


def test_the_arm_domain_is_never_confused():
    """Documented in fig2's header and the README: the presets' confusion rate does nothing on the arm."""
    from vias.training.critic import ConfusableDomain

    assert not isinstance(NedDomain("grab"), ConfusableDomain) and not isinstance(NedDomain("put"), ConfusableDomain)


def test_dropped_block_is_worth_zero():
    o = np.zeros(23)
    o[0:3] = (0.30, -0.05, ned.BLOCK_HALF)
    o[3:6] = (0.30, -0.05, 0.06)
    o[6:9] = (0.22, 0.12, 0.0)
    o[22] = 0.02
    assert privileged_v(o, "put") == 0.0


@pytest.mark.parametrize("task", ["grab", "put"])
def test_domain_renders_prompts_and_three_examples(task):
    dom = NedDomain(task)
    ex = dom.few_shot_examples(CriticMode.V)
    assert len(ex) == 3 and all(0.0 <= e.value <= 1.0 for e in ex)
    assert len({e.value for e in ex}) == 3
    critic = make_critic("sim-clean", dom, CriticMode.V, seed=0)
    env = NedSkillEnv(task)
    obs, _ = env.reset(seed=0)
    res = critic.evaluate([CriticItem(obs.astype(np.float64))])
    prov = res.provenance[0]
    assert dom.describe_observation(obs) in prov.prompt and dom.task_text() in prov.prompt
    assert prov.backend.startswith("simulated:")
    assert abs(res.values[0] - privileged_v(obs, task)) <= 0.006  # sim-clean quantises to 0.01
    with pytest.raises(ValueError):
        dom.few_shot_examples(CriticMode.Q)


def test_beta_schedule_decays_linearly_then_holds():
    b = linear_beta(Args(beta0=1.0, beta_min=0.1, beta_decay_fraction=0.5))
    assert b(1.0) == pytest.approx(1.0)
    assert b(0.75) == pytest.approx(0.55)
    assert b(0.5) == pytest.approx(0.1) and b(0.0) == pytest.approx(0.1)


def test_a_decay_fraction_above_one_is_the_longer_runs_schedule():
    """Fraction 1.6 over N steps is, step for step, fraction 0.8 over 2N steps: beta still 1.125 of 3
    at the end. It used to be refused (only [0, 1]), so no run could follow a longer run's beta."""
    slow, long_run = linear_beta(Args(beta_decay_fraction=1.6)), linear_beta(Args(beta_decay_fraction=0.8))
    for done in np.linspace(0.0, 1.0, 21):
        assert slow(1.0 - done) == pytest.approx(long_run(1.0 - done / 2)), done
    assert slow(0.0) == pytest.approx(3.0 * (1 - 1 / 1.6))
    assert vias_args_problem(Args(beta_decay_fraction=1.6)) is None
    for bad in (-0.1, float("nan"), float("inf")):
        assert "--beta-decay-fraction" in (vias_args_problem(Args(beta_decay_fraction=bad)) or ""), bad


def test_shaped_target_minimises_the_shaped_value_loss():
    """The design claim in vias_ppo's docstring, on the function the callback uses: the shaped target
    is where gradient descent on (R - V)^2 + beta (f - V)^2 ends."""
    rng = np.random.default_rng(0)
    R, f, beta = rng.normal(size=50), rng.uniform(size=50), 0.7
    target = shaped_target(R, f, beta)
    V = torch.zeros(50, requires_grad=True)
    opt = torch.optim.SGD([V], lr=0.1)
    for _ in range(500):
        loss = ((torch.tensor(R) - V) ** 2 + beta * (torch.tensor(f) - V) ** 2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    np.testing.assert_allclose(V.detach().numpy(), target, atol=1e-6)


def tiny(tmp_path, name, **kw):
    return Args(task="grab", total_timesteps=512, n_envs=2, n_steps=128, batch_size=128, n_epochs=2, max_ticks=20, eval_every=0,
                final_eval_episodes=1, out=str(tmp_path / f"{name}.onnx"), run_dir=str(tmp_path / name), progress=False,
                critic="sim-noisy", every_m=2, rerun=True, **kw)


def test_vias_training_is_deterministic_and_logs_the_critic(tmp_path):
    a = train_vias(tiny(tmp_path, "a"))
    b = train_vias(tiny(tmp_path, "b"))
    pa = PPO.load(f"{a['run_dir']}/model.zip", device="cpu").policy.state_dict()
    pb = PPO.load(f"{b['run_dir']}/model.zip", device="cpu").policy.state_dict()
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    assert a["critic"] == "simulated:sim-noisy"
    assert a["critic_stats"]["queries"] == 512 // 2  # every 2nd step of each of 2 envs
    hist = json.loads((tmp_path / "a" / "critic_history.json").read_text())
    assert len(hist) == 2 and hist[0]["beta"] > hist[1]["beta"]
    lines = (tmp_path / "a" / "critic_log.jsonl").read_text().splitlines()
    assert len(lines) == 256
    # the training recording holds the critic statistics and f against the learned V over time
    from vias.runtime.recorder import read_scalars

    rrd = tmp_path / "a" / "critic.rrd"
    steps, queries = read_scalars(rrd, "critic/queries", timeline="timesteps")
    assert list(steps) == [h["timesteps"] for h in hist] and list(queries.ravel()) == [h["queries"] for h in hist]
    for name in ("cache_hits", "invalid", "mean_f", "mean_f_hat", "mean_V"):
        _, vals = read_scalars(rrd, f"critic/{name}", timeline="timesteps")
        np.testing.assert_allclose(vals.ravel(), [h[name] for h in hist], rtol=1e-6)
    import onnx

    meta = {p.key: p.value for p in onnx.load(a["onnx"]).metadata_props}
    assert meta["vias.critic"] == "simulated:sim-noisy" and meta["vias.critic_simulated"] == "true"


def test_shaping_changes_weights_and_beta_zero_equals_plain_ppo(tmp_path):
    from vias.training.ppo_ned import Args as PA
    from vias.training.ppo_ned import train

    common = dict(task="grab", total_timesteps=512, n_envs=2, n_steps=128, batch_size=128, n_epochs=2, max_ticks=20, eval_every=0, progress=False, export=False)
    plain = train(PA(**common, run_dir=str(tmp_path / "plain")))
    zero = train_vias(Args(**common, run_dir=str(tmp_path / "zero"), beta0=0.0, beta_min=0.0, rerun=False, critic_after_decay=True))
    assert zero["critic_stats"]["queries"] == 512
    shaped = train_vias(Args(**common, run_dir=str(tmp_path / "shaped"), beta0=1.0, rerun=False))
    sd = lambda r: PPO.load(f"{r['run_dir']}/model.zip", device="cpu").policy.state_dict()  # noqa: E731
    p, z, s = sd(plain), sd(zero), sd(shaped)
    assert all(torch.equal(p[k], z[k]) for k in p)  # querying the critic alone changes nothing
    assert any(not torch.equal(p[k], s[k]) for k in p if k.startswith("value_net") or "vf" in k)


def test_the_critic_is_asked_only_while_beta_is_above_zero_unless_told_otherwise(tmp_path):
    """Four rollouts of 256 steps, beta decaying over the first half: the last two rollouts shape
    with beta 0, so by default the critic is not asked there; --critic-after-decay asks it (the
    committed runs' statistics). The trained networks are the same either way."""
    common = dict(task="grab", total_timesteps=4 * 256, n_envs=2, n_steps=128, batch_size=128, n_epochs=1, max_ticks=20, eval_every=0,
                  progress=False, export=False, rerun=False, beta_decay_fraction=0.5)
    lean = train_vias(Args(**common, run_dir=str(tmp_path / "lean")))
    full = train_vias(Args(**common, run_dir=str(tmp_path / "full"), critic_after_decay=True))
    assert lean["critic_stats"]["queries"] == 2 * 256 and full["critic_stats"]["queries"] == 4 * 256
    hist = lambda name: json.loads((tmp_path / name / "critic_history.json").read_text())  # noqa: E731
    assert [h["beta"] > 0 for h in hist("lean")] == [True, True, False, False]
    assert ["mean_f" in h for h in hist("lean")] == [True, True, False, False]
    assert all("mean_f" in h for h in hist("full"))
    assert len((tmp_path / "lean" / "critic_log.jsonl").read_text().splitlines()) == 2 * 256  # one line an answer
    sd = lambda r: PPO.load(f"{r['run_dir']}/model.zip", device="cpu").policy.state_dict()  # noqa: E731
    a, b = sd(lean), sd(full)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_beta_that_starts_at_zero_and_rises_is_still_asked_for_from_the_start(tmp_path):
    """beta0 0 rising to beta_min 1: the first rollout shapes nothing, but its answers feed the
    calibrated f map that later rollouts shape with, so they are asked for (skipping them would
    change the networks)."""
    common = dict(task="grab", total_timesteps=2 * 256, n_envs=2, n_steps=128, batch_size=128, n_epochs=1, max_ticks=20, eval_every=0,
                  progress=False, export=False, rerun=False, beta0=0.0, beta_min=1.0, f_map="calibrated")
    lean = train_vias(Args(**common, run_dir=str(tmp_path / "lean")))
    full = train_vias(Args(**common, run_dir=str(tmp_path / "full"), critic_after_decay=True))
    assert lean["critic_stats"]["queries"] == full["critic_stats"]["queries"] == 2 * 256
    sd = lambda r: PPO.load(f"{r['run_dir']}/model.zip", device="cpu").policy.state_dict()  # noqa: E731
    a, b = sd(lean), sd(full)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_shape_gae_recomputes_advantages_from_the_shaped_value(tmp_path):
    """--shape-gae: V' = (V + beta f_hat) / (1 + beta) on the queried states, GAE of V', targets A' + V'."""
    from stable_baselines3.common.callbacks import BaseCallback

    from vias.training import vias_ppo

    seen = {}

    class Probe(BaseCallback):  # runs right after AdaptiveShaping at the first rollout end
        def _on_step(self):
            return True

        def _on_rollout_end(self):
            if not seen:
                buf = self.model.rollout_buffer
                seen.update(values=buf.values.copy(), adv=buf.advantages.copy(), ret=buf.returns.copy(), rew=buf.rewards.copy(),
                            starts=buf.episode_starts.copy(), last=self.locals["values"].numpy().ravel().copy(),
                            dones=self.locals["dones"].copy(), gamma=self.model.gamma, lam=self.model.gae_lambda)

    from vias.training.ppo_ned import train as ppo_train

    args = Args(task="grab", total_timesteps=256, n_envs=2, n_steps=128, batch_size=128, n_epochs=1, max_ticks=20, eval_every=0,
                progress=False, export=False, run_dir=str(tmp_path / "g"), critic="sim-clean", every_m=1, beta0=1.0, shape_gae=True,
                rerun=False)
    critic = make_critic(args.critic, NedDomain("grab"), CriticMode.V, seed=0, cache_path=tmp_path / "c.sqlite")
    cb = vias_ppo.AdaptiveShaping(args, critic, tmp_path)
    ppo_train(args, algo_name="vias_ppo", callbacks=[cb, Probe()])
    v, T = seen["values"], seen["values"].shape[0]
    hist = cb.history[0]
    assert hist["beta"] == pytest.approx(1.0)
    # the stored values are the shaped ones: (V + f_hat) / 2 with f_hat in the return range seen
    raw = np.stack([p[2] for p in cb.pending])  # V at query time, one row per step
    f = np.stack([p[1].values for p in cb.pending]).astype(np.float64)
    assert raw.shape == v.shape == f.shape
    np.testing.assert_allclose(v, (raw + cb.lo + f * (cb.hi - cb.lo)) / 2.0, atol=1e-6)
    adv, last = np.zeros_like(v), 0.0
    for t in reversed(range(T)):  # GAE exactly as SB3 defines it, over the shaped values
        nonterm = 1.0 - (seen["dones"] if t == T - 1 else seen["starts"][t + 1])
        nv = seen["last"] if t == T - 1 else v[t + 1]
        delta = seen["rew"][t] + seen["gamma"] * nv * nonterm - v[t]
        last = delta + seen["gamma"] * seen["lam"] * nonterm * last
        adv[t] = last
    np.testing.assert_allclose(seen["adv"], adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(seen["ret"], adv + v, rtol=1e-5, atol=1e-5)


def _probed_training(tmp_path, settings: dict):
    """A short VIAS training with ``settings``; for each rollout end, the value targets just before
    and just after AdaptiveShaping, the (buffer pos, critic result) pairs it shaped with, the
    progress value it read beta from, and the return range and calibration it left behind."""
    from stable_baselines3.common.callbacks import BaseCallback

    from vias.training import vias_ppo
    from vias.training.ppo_ned import train as ppo_train

    rolls = []

    class Probe(BaseCallback):
        def __init__(self, key):
            super().__init__()
            self.key = key

        def _on_step(self):
            return True

        def _on_rollout_end(self):
            if self.key == "before":
                rolls.append({"before": self.model.rollout_buffer.returns.copy()})
                return
            rolls[-1].update(after=self.model.rollout_buffer.returns.copy(), pending=[(pos, res) for pos, res, _, _ in cb.pending],
                             progress=self.model._current_progress_remaining, lo=cb.lo, hi=cb.hi,
                             means=None if cb.calibration is None else cb.calibration.means.copy())

    args = Args(**settings)
    critic = make_critic(args.critic, NedDomain("grab"), CriticMode.V, seed=0, cache_path=tmp_path / "c.sqlite")
    cb = vias_ppo.AdaptiveShaping(args, critic, tmp_path)
    ppo_train(args, algo_name="vias_ppo", callbacks=[Probe("before"), cb, Probe("after")])
    assert rolls and all("after" in r for r in rolls)
    return args, cb, rolls


def _first_rollout_targets(tmp_path, **overrides):
    """One short VIAS training of one rollout: its value targets before and after shaping, the
    (buffer pos, critic result) pairs it shaped with, and the progress value it read beta from."""
    args, cb, rolls = _probed_training(tmp_path, dict(
        task="grab", total_timesteps=256, n_envs=2, n_steps=128, batch_size=128, n_epochs=1, max_ticks=20, eval_every=0,
        progress=False, export=False, run_dir=str(tmp_path / "t"), rerun=False) | overrides)
    return args, cb, rolls[0]


def test_shaping_sets_the_value_targets_of_the_queried_steps_and_no_others(tmp_path):
    """The default form: R' = (R + beta f_hat) / (1 + beta) at every queried step, f_hat = lo + f (hi - lo)
    (the affine map onto the rollout's return range); the targets of the other steps are untouched."""
    args, cb, seen = _first_rollout_targets(tmp_path, critic="sim-noisy", every_m=3, beta0=2.0)
    before, after = seen["before"], seen["after"]
    beta = linear_beta(args)(seen["progress"])
    assert beta > 1.0
    lo, hi = np.percentile(before, 5), np.percentile(before, 95)  # the first rollout: no running average yet
    assert cb.history[0]["beta"] == pytest.approx(beta)
    queried = np.zeros(before.shape[0], bool)
    for pos, res in seen["pending"]:
        f = res.values.astype(np.float64)
        np.testing.assert_allclose(after[pos], (before[pos] + beta * (lo + f * (hi - lo))) / (1 + beta), rtol=1e-6, atol=1e-6)
        queried[pos] = True
    assert queried.sum() == 128 // 3  # steps 3, 6, ..., 126 of the first rollout
    np.testing.assert_array_equal(after[~queried], before[~queried])


def test_f_calibration_is_monotone_and_recovers_a_nonlinear_mean_return():
    from vias.training.vias_ppo import FCalibration

    rng = np.random.default_rng(0)
    f = rng.uniform(0, 1, 20_000)
    R = np.where(f < 0.5, -1.5, -1.5 + 20 * (f - 0.5) ** 2) + rng.normal(0, 0.3, f.size)  # flat, then steep
    cal = FCalibration(bins=10, ema=1.0)
    with pytest.raises(RuntimeError):
        cal(np.array([0.5]))
    cal.update(f, R)
    x = np.linspace(0.05, 0.95, 10)  # bin centres: the bin means of the true curve
    truth = np.array([np.mean(np.where(g < 0.5, -1.5, -1.5 + 20 * (g - 0.5) ** 2)) for g in
                      (np.linspace(c - 0.05, c + 0.05, 1001) for c in x)])
    np.testing.assert_allclose(cal(x), truth, atol=0.05)
    grid = np.linspace(0, 1, 101)
    assert np.all(np.diff(cal(grid)) >= 0)
    # an affine map through the 5th/95th percentiles would put f = 0.3 well above the flat part
    lo, hi = np.percentile(R, 5), np.percentile(R, 95)
    assert abs(cal(np.array([0.3]))[0] - (-1.5)) < 0.1 < abs(lo + 0.3 * (hi - lo) - (-1.5))
    # a decreasing stretch in the data (noise) is flattened, never inverted
    cal2 = FCalibration(bins=2, ema=1.0)
    cal2.update(np.array([0.2, 0.8]), np.array([1.0, 0.0]))
    assert cal2(np.array([0.8]))[0] == 1.0


def test_calibrated_f_map_trains_deterministically_and_records_itself(tmp_path):
    a = train_vias(tiny(tmp_path, "ca", f_map="calibrated"))
    b = train_vias(tiny(tmp_path, "cb", f_map="calibrated"))
    c = train_vias(tiny(tmp_path, "aff"))
    sd = lambda r: PPO.load(f"{r['run_dir']}/model.zip", device="cpu").policy.state_dict()  # noqa: E731
    pa, pb, pc = sd(a), sd(b), sd(c)
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    assert any(not torch.equal(pa[k], pc[k]) for k in pa)  # the map matters
    import onnx

    meta = {p.key: p.value for p in onnx.load(a["onnx"]).metadata_props}
    assert "f_map=calibrated" in meta["vias.shaping"]


def test_calibrated_f_map_is_fitted_on_parsed_answers_only(tmp_path, monkeypatch):
    """An answer with no number enters the shaping as the fallback f = 0 (the default mode), but
    not the calibrated map's fit: it says nothing about its state's return. The fit sees exactly
    the parsed answers the critic log records."""
    from vias.training import vias_ppo

    fitted = []
    real = vias_ppo.FCalibration.update

    def spy(self, f, R):
        fitted.append(len(f))
        return real(self, f, R)

    monkeypatch.setattr(vias_ppo.FCalibration, "update", spy)
    a = train_vias(dataclasses.replace(tiny(tmp_path, "cal", f_map="calibrated"), critic="sim-poor"))
    rows = [json.loads(line) for line in (Path(a["run_dir"]) / "critic_log.jsonl").read_text().splitlines() if line.strip()]
    parsed = sum(1 for r in rows if r["parsed"])
    assert 0 < parsed < len(rows)  # sim-poor leaves some answers without a number
    assert sum(fitted) == parsed


def test_value_initialization_fits_the_calibrated_map_on_parsed_answers_only(tmp_path, monkeypatch):
    """VI and the shaping after it fit the calibrated map on parsed answers only, whichever
    --invalid-feedback mode decides what shapes V: a critic answering 0.8 / no number / nothing in
    turn gives the fit only its 0.8s (VI: 20 of 60 states), never a fallback 0."""
    from vias.training import vias_ppo
    from vias.training.critic.base import CriticResult, Provenance
    from vias.training.critic.critic import PromptCritic

    def fake_evaluate(self, items):
        kinds = [("0.8", True), ("n/a", False), (None, False)]
        provs = [Provenance(prompt="p", raw_answer=kinds[i % 3][0], value=0.8 if kinds[i % 3][1] else 0.0, parsed=kinds[i % 3][1],
                            cache_hit=False, backend="b", model="m", template_version="t") for i in range(len(items))]
        return CriticResult(np.array([p.value for p in provs], np.float32), provs)

    fitted = []
    real = vias_ppo.FCalibration.update

    def spy(self, f, R):
        fitted.append(np.asarray(f).copy())
        return real(self, f, R)

    monkeypatch.setattr(PromptCritic, "evaluate", fake_evaluate)
    monkeypatch.setattr(vias_ppo.FCalibration, "update", spy)
    out = train_vias(tiny(tmp_path, "vical", vi_samples=60, vi_epochs=2, f_map="calibrated"))
    assert out["vi_labels"] == 40  # the fallback mode labels the 20 unparsed states too
    assert len(fitted) > 1 and len(fitted[0]) == 20
    assert all(np.all(f == np.float32(0.8)) for f in fitted)


@pytest.mark.parametrize("vi_samples", [0, 60])
def test_calibrated_f_map_with_no_parsed_answer_shapes_nothing(tmp_path, monkeypatch, vi_samples):
    """--f-map calibrated when no answer has parsed yet (a critic answering "n/a" to everything):
    there is no map, so VI labels nothing and the rollouts are left unshaped, while the run goes on
    (the fallback zeros are not a fit). The network equals that of a run with beta 0 and no VI."""
    from vias.training.critic.base import CriticResult, Provenance
    from vias.training.critic.critic import PromptCritic

    def no_number(self, items):
        provs = [Provenance(prompt="p", raw_answer="n/a", value=0.0, parsed=False, cache_hit=False, backend="b", model="m",
                            template_version="t") for _ in items]
        return CriticResult(np.zeros(len(items), np.float32), provs)

    monkeypatch.setattr(PromptCritic, "evaluate", no_number)
    out = train_vias(tiny(tmp_path, "nonum", vi_samples=vi_samples, vi_epochs=2, f_map="calibrated"))
    if vi_samples:
        assert out["vi_samples"] == 60 and out["vi_labels"] == 0
    plain = train_vias(tiny(tmp_path, "nonum_b0", vi_samples=vi_samples, vi_epochs=2, f_map="calibrated", beta0=0.0))
    sd = lambda r: PPO.load(f"{r['run_dir']}/model.zip", device="cpu").policy.state_dict()  # noqa: E731
    pa, pb = sd(out), sd(plain)
    assert all(torch.equal(pa[k], pb[k]) for k in pa)


def test_fixed_f_map_scales_f_by_f_scale_on_raw_sparse_returns(tmp_path):
    """--reward sparse --no-norm-reward --f-map fixed: f_hat is f * f_scale, on the raw return scale
    (the affine map, fitted to returns that are all 0 before the first success, would give 0)."""
    a = train_vias(tiny(tmp_path, "fx", reward="sparse", norm_reward=False, f_map="fixed", f_scale=10.0))
    hist = json.loads((Path(a["run_dir"]) / "critic_history.json").read_text())
    assert hist and all(abs(h["mean_f_hat"] - 10.0 * h["mean_f"]) < 1e-9 for h in hist)
    assert any(h["mean_f"] > 0 for h in hist)
    import onnx

    meta = {p.key: p.value for p in onnx.load(a["onnx"]).metadata_props}
    assert "f_map=fixed (f_scale 10)" in meta["vias.shaping"]
    assert json.loads(meta["vias.args"])["reward"] == "sparse"


def test_fixed_f_map_divides_by_the_return_scale_when_rewards_are_normalised(tmp_path):
    """With VecNormalize's reward scaling on, f_hat is in normalised return units: f * f_scale / sqrt(var + eps).
    After the last rollout no env step happens, so the saved statistics are the ones its shaping used."""
    a = train_vias(tiny(tmp_path, "fn", f_map="fixed", f_scale=10.0))
    last = json.loads((Path(a["run_dir"]) / "critic_history.json").read_text())[-1]
    with open(Path(a["run_dir"]) / "vecnormalize.pkl", "rb") as f:
        stats = pickle.load(f)
    scale = float(np.sqrt(stats.ret_rms.var + stats.epsilon))
    assert scale != 1.0
    assert abs(last["mean_f_hat"] - 10.0 * last["mean_f"] / scale) < 1e-6 * max(1.0, abs(last["mean_f_hat"]))


def test_value_initialization_fits_v_to_the_critic_before_learning(tmp_path):
    """VI (off by default for PPO, as in the paper): V regressed, before the first rollout, onto f
    mapped into return units by the affine map fitted on the random rollouts' returns; the fit is
    recorded, lowers the error to the labels and is deterministic."""
    a = train_vias(tiny(tmp_path, "vi", vi_samples=64, vi_epochs=30))
    assert a["vi_samples"] == 64 and a["vi_labels"] == 64
    assert a["vi_final_mse"] < 0.5 * a["vi_initial_mse"]
    assert a["vi_map_lo"] < a["vi_map_hi"] <= 0.0  # dense Grab rewards of a random policy are costs
    assert a["vi_map_lo"] <= a["vi_label_mean"] <= a["vi_map_hi"]
    assert a["critic_stats"]["queries"] == 64 + 512 // 2  # VI's labels, then AS on every 2nd step of 2 envs
    b = train_vias(tiny(tmp_path, "vi2", vi_samples=64, vi_epochs=30))
    assert {k: v for k, v in a.items() if k.startswith("vi_")} == {k: v for k, v in b.items() if k.startswith("vi_")}


def test_discounted_returns_end_at_episode_ends_and_after_the_last_step():
    from vias.training.vias_ppo import discounted_returns

    r = np.array([[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]])
    d = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    G = discounted_returns(r, d, 0.5)
    assert G[:, 0].tolist() == [1.0 + 0.5 * 2.0, 2.0, 3.0]  # env 0's episode ends at step 1
    assert G[:, 1].tolist() == [1.0 + 0.5 * (1.0 + 0.5), 1.0 + 0.5, 1.0]


def test_value_initialization_labels_follow_the_f_map(tmp_path, monkeypatch):
    """With --f-map fixed the labels are f * f_scale / VecNormalize's return scale, the shaping's map;
    with a constant critic answer every label is that one value."""
    from vias.training.critic.base import CriticResult, Provenance
    from vias.training.critic.critic import PromptCritic

    def half(self, items):
        provs = [Provenance(prompt="p", raw_answer="0.5", value=0.5, parsed=True, cache_hit=False, backend="b", model="m",
                            template_version="t") for _ in items]
        return CriticResult(np.full(len(items), 0.5, np.float32), provs)

    monkeypatch.setattr(PromptCritic, "evaluate", half)
    a = train_vias(tiny(tmp_path, "fixed", vi_samples=64, vi_epochs=30, f_map="fixed", f_scale=10.0, norm_reward=False, beta0=0.0))
    assert a["vi_return_scale"] == 1.0 and a["vi_label_mean"] == pytest.approx(5.0)
    assert "vi_map_lo" not in a
    # with rewards normalised, in normalised return units: divided by VecNormalize's scale after VI's steps
    b = train_vias(tiny(tmp_path, "fixed_norm", vi_samples=64, vi_epochs=30, f_map="fixed", f_scale=10.0, beta0=0.0))
    assert abs(b["vi_return_scale"] - 1.0) > 0.2  # far from 1, so a missing division shows
    assert b["vi_label_mean"] == pytest.approx(5.0 / b["vi_return_scale"], rel=1e-5)


def test_value_initialization_labels_only_the_states_whose_answer_is_feedback(tmp_path, monkeypatch):
    """VI follows the shaping's rule: a request that got no answer (an outage) is never a label, an
    unparsed answer's fallback 0 only with --invalid-feedback fallback; with no label at all V is
    left untouched."""
    from vias.training.critic.base import CriticResult, Provenance
    from vias.training.critic.critic import PromptCritic

    def fake_evaluate(self, items):  # answers 0.8 / unparsed / no answer, in turn
        kinds = [("0.8", True), ("n/a", False), (None, False)]
        provs = [Provenance(prompt="p", raw_answer=kinds[i % 3][0], value=0.8 if kinds[i % 3][1] else 0.0, parsed=kinds[i % 3][1],
                            cache_hit=False, backend="b", model="m", template_version="t") for i in range(len(items))]
        return CriticResult(np.array([p.value for p in provs], np.float32), provs)

    monkeypatch.setattr(PromptCritic, "evaluate", fake_evaluate)
    kw = dict(vi_samples=60, vi_epochs=30, beta0=0.0)
    skip = train_vias(tiny(tmp_path, "skip", invalid_feedback="skip", **kw))
    fallback = train_vias(tiny(tmp_path, "fallback", **kw))
    assert skip["vi_labels"] == 20 and fallback["vi_labels"] == 40  # never the 20 with no answer
    assert skip["vi_final_mse"] < 0.5 * skip["vi_initial_mse"]

    def no_answer(self, items):
        provs = [Provenance(prompt="p", raw_answer=None, value=0.0, parsed=False, cache_hit=False, backend="b", model="m",
                            template_version="t") for _ in items]
        return CriticResult(np.zeros(len(items), np.float32), provs)

    monkeypatch.setattr(PromptCritic, "evaluate", no_answer)
    out = train_vias(tiny(tmp_path, "outage", **kw))
    assert out["vi_samples"] == 60 and out["vi_labels"] == 0 and np.isnan(out["vi_final_mse"])  # no fit to the fallback zeros


def test_value_initialization_leaves_sb3_on_the_envs_current_observation(tmp_path):
    """VI steps the envs before learning; PPO's first stored observation must be the envs' current
    one (what the shaping callback also reads), not the one SB3 took before VI ran."""
    from stable_baselines3.common.callbacks import BaseCallback

    from vias.training import vias_ppo
    from vias.training.ppo_ned import train as ppo_train

    seen = {}

    class Probe(BaseCallback):
        def _on_training_start(self):
            env = self.model.get_env()
            seen["same"] = np.array_equal(self.model._last_obs, env.normalize_obs(env.get_original_obs()))

        def _on_step(self):
            return True

    args = Args(task="grab", total_timesteps=128, n_envs=2, n_steps=64, batch_size=64, n_epochs=1, max_ticks=20, eval_every=0,
                progress=False, export=False, run_dir=str(tmp_path / "t"), critic="sim-noisy", vi_samples=32, vi_epochs=2, rerun=False)
    critic = make_critic(args.critic, NedDomain("grab"), CriticMode.V, seed=0, cache_path=None)
    ppo_train(args, algo_name="vias_ppo", callbacks=[vias_ppo._VIAtStart(critic, args), Probe()])
    assert seen["same"]


def test_critic_gamma_sets_the_simulated_values_discount_and_its_examples():
    """--critic-gamma: the privileged value is gamma_c ** (ticks still needed), in the few-shot
    examples' values too; the default stays 0.9, the value of every committed run."""
    from vias.training.ned_domain import GAMMA_C, remaining_ticks

    env = NedSkillEnv("grab")
    obs, _ = env.reset(seed=0)
    env.close()
    r = remaining_ticks(obs, "grab")
    assert 5 < r < 100
    d09, d98 = NedDomain("grab"), NedDomain("grab", gamma_c=0.98)
    item = CriticItem(obs.astype(np.float64))
    assert GAMMA_C == 0.9 and d09.privileged_value(item, CriticMode.V) == pytest.approx(0.9**r)
    assert d98.privileged_value(item, CriticMode.V) == pytest.approx(0.98**r)
    v09 = [e.value for e in d09.few_shot_examples(CriticMode.V)]
    v98 = [e.value for e in d98.few_shot_examples(CriticMode.V)]
    assert v98[0] > v09[0] and d98.name != d09.name
    with pytest.raises(ValueError, match="gamma_c"):
        NedDomain("grab", gamma_c=1.5)


def test_simulated_value_counts_ticks_at_the_training_profiles_step(tmp_path):
    """The privileged value counts the ticks still needed at the TCP step of the profile the envs
    run (a run's --profile), not at ned_sim's 0.015 m: at twice the step a far state needs about half
    the moves, so it is worth more; the action text gives the step in cm. ned_sim's step leaves the
    domain as every committed run had it (name, examples, values)."""
    from vias.training.ned_domain import EE_STEP, remaining_ticks
    from vias.training.vias_ppo import ned_domain_for

    env = NedSkillEnv("grab")
    obs, _ = env.reset(seed=0)
    env.close()
    item = CriticItem(obs.astype(np.float64))
    r15, r30 = remaining_ticks(obs, "grab"), remaining_ticks(obs, "grab", ee_step=0.03)
    assert r30 < r15 and r15 > 10
    base, default, coarse = NedDomain("grab", ee_step=EE_STEP), NedDomain("grab"), NedDomain("grab", ee_step=0.03)
    assert EE_STEP == 0.015 and base.name == default.name == "ned-grab" and coarse.name == "ned-grab-step0.03"
    assert coarse.privileged_value(item, CriticMode.V) == pytest.approx(0.9**r30)
    assert coarse.privileged_value(item, CriticMode.V) > default.privileged_value(item, CriticMode.V) == pytest.approx(0.9**r15)
    assert [e.value for e in base.few_shot_examples(CriticMode.V)] == [e.value for e in default.few_shot_examples(CriticMode.V)]
    assert [e.value for e in coarse.few_shot_examples(CriticMode.V)] != [e.value for e in default.few_shot_examples(CriticMode.V)]
    assert default.describe_action([1, 0, 0, 1]).startswith("move the gripper by (1.5, 0.0, 0.0) cm")
    assert coarse.describe_action([1, 0, 0, 1]).startswith("move the gripper by (3.0, 0.0, 0.0) cm")
    for bad in (0.0, -0.01, float("nan")):
        with pytest.raises(ValueError, match="ee_step"):
            NedDomain("grab", ee_step=bad)
    # a run's domain takes the step from its training profile
    prof = tmp_path / "coarse.toml"
    prof.write_text('extends = "ned_sim"\n[limits]\nee_step = 0.03\n')
    assert ned_domain_for(Args(task="put", profile=str(prof))).ee_step == 0.03
    assert ned_domain_for(Args(task="put")).name == "ned-put" and ned_domain_for(Args(task="put")).ee_step == EE_STEP


def test_a_training_run_asks_the_critic_at_its_profiles_step(tmp_path, monkeypatch):
    """train_vias builds its critic on the domain of the profile its envs run (--profile): the
    domain the critic is made with has that profile's ee_step, and its answers are logged under it."""
    from vias.training import vias_ppo

    seen = []
    real = vias_ppo.make_critic

    def spy(spec, domain, *a, **kw):
        seen.append(domain)
        return real(spec, domain, *a, **kw)

    monkeypatch.setattr(vias_ppo, "make_critic", spy)
    prof = tmp_path / "coarse.toml"
    prof.write_text('extends = "ned_sim"\n[limits]\nee_step = 0.03\n')
    train_vias(dataclasses.replace(tiny(tmp_path, "coarse", export=False), profile=str(prof), rerun=False))
    assert [d.ee_step for d in seen] == [0.03] and seen[0].name == "ned-grab-step0.03"


def test_feedback_mask_keeps_parsed_answers_and_never_a_failed_request():
    from vias.training.critic.base import CriticResult, Provenance
    from vias.training.vias_ppo import feedback_mask

    def prov(raw, parsed):
        return Provenance(prompt="p", raw_answer=raw, value=0.7 if parsed else 0.0, parsed=parsed, cache_hit=False,
                          backend="b", model="m", template_version="t")

    res = CriticResult(np.array([0.7, 0.0, 0.0], np.float32), [prov("0.7", True), prov("n/a", False), prov(None, False)])
    np.testing.assert_array_equal(feedback_mask(res, "fallback"), [True, True, False])  # an unparsed answer's fallback 0 is used
    np.testing.assert_array_equal(feedback_mask(res, "skip"), [True, False, False])
    with pytest.raises(ValueError, match="provenance"):
        feedback_mask(CriticResult(np.zeros(2, np.float32), [prov("0.1", True)]), "skip")


def test_skipped_answers_leave_their_value_targets_alone(tmp_path):
    """--invalid-feedback skip: the targets of states whose answer did not parse are PPO's own; the
    others are shaped as usual. sim-poor answers 10 % of the states with non-numeric text."""
    _, _, seen = _first_rollout_targets(tmp_path, critic="sim-poor", every_m=1, beta0=2.0, invalid_feedback="skip")
    parsed = np.stack([[p.parsed for p in res.provenance] for _, res in seen["pending"]])
    assert [pos for pos, _ in seen["pending"]] == list(range(128))
    assert 5 <= (~parsed).sum() <= 60  # some answers did not parse (about 10 % of 256)
    before, after = seen["before"], seen["after"]
    np.testing.assert_array_equal(after[~parsed], before[~parsed])
    assert np.all(after[parsed] != before[parsed])


def test_the_feedback_shaping_a_buffer_row_is_about_the_state_stored_in_that_row(tmp_path):
    """f at buffer row pos must be the critic's answer on s_t, the observation SB3 stores at pos, not
    on s_{t+1}. The row holds s_t normalised with VecNormalize's statistics of the step that returned
    it, so each step's statistics are recorded and the queried raw states normalised with them."""
    from stable_baselines3.common.callbacks import BaseCallback

    from vias.training import vias_ppo
    from vias.training.ppo_ned import train as ppo_train

    asked = []

    class Spy:  # the critic, recording the states it is asked about
        def __init__(self, critic):
            self.critic = critic

        def evaluate(self, items):
            asked.append(np.stack([it.observation for it in items]))
            return self.critic.evaluate(items)

        def __getattr__(self, name):
            return getattr(self.critic, name)

    stats, seen = [], {}

    class Probe(BaseCallback):
        def _snapshot(self):
            env = self.model.get_env()
            stats.append((env.obs_rms.mean.copy(), env.obs_rms.var.copy(), env.epsilon, env.clip_obs))

        def _on_training_start(self):
            self._snapshot()  # the statistics that normalised the first observation (after reset)

        def _on_step(self):
            self._snapshot()
            return True

        def _on_rollout_end(self):
            if not seen:
                seen.update(obs=self.model.rollout_buffer.observations.copy(), pending=[p[0] for p in cb.pending])

    args = Args(task="grab", total_timesteps=256, n_envs=2, n_steps=128, batch_size=128, n_epochs=1, max_ticks=20, eval_every=0,
                progress=False, export=False, run_dir=str(tmp_path / "t"), critic="sim-clean", every_m=2, beta0=1.0, rerun=False)
    critic = make_critic(args.critic, NedDomain("grab"), CriticMode.V, seed=0, cache_path=tmp_path / "c.sqlite")
    cb = vias_ppo.AdaptiveShaping(args, Spy(critic), tmp_path)
    ppo_train(args, algo_name="vias_ppo", callbacks=[cb, Probe()])
    assert seen["pending"] == list(range(1, 128, 2))  # every second step: calls 2, 4, ... store at rows 1, 3, ...
    for k, pos in enumerate(seen["pending"]):
        mean, var, eps, clip = stats[pos]  # row pos was returned by step pos - 1, or by the reset for pos 0
        expected = np.clip((asked[k] - mean) / np.sqrt(var + eps), -clip, clip).astype(np.float32)
        np.testing.assert_allclose(seen["obs"][pos], expected, rtol=1e-5, atol=1e-5)


def _every_rollout(tmp_path, **overrides):
    """A short VIAS training of three rollouts, with what :func:`_probed_training` records of each."""
    args, cb, rolls = _probed_training(tmp_path, dict(
        task="grab", total_timesteps=3 * 128, n_envs=2, n_steps=64, batch_size=64, n_epochs=1, max_ticks=20, eval_every=0,
        progress=False, export=False, run_dir=str(tmp_path / "t"), critic="sim-noisy", every_m=2, beta0=2.0,
        beta_decay_fraction=1.0, rerun=False) | overrides)
    assert len(rolls) == 3
    return args, cb, rolls


def test_the_return_range_is_a_running_average_over_rollouts(tmp_path):
    """--f-map affine: lo, hi are EMAs (weight 0.1 on the newest) of each rollout's 5th / 95th
    percentile of the unshaped targets R, and every rollout after the first is shaped with the
    blended range, not its own (the first-rollout test above cannot tell the two apart)."""
    args, cb, rolls = _every_rollout(tmp_path)
    lo = hi = None
    for k, r in enumerate(rolls):
        p5, p95 = np.percentile(r["before"], 5), np.percentile(r["before"], 95)
        lo = p5 if lo is None else 0.9 * lo + 0.1 * p5
        hi = p95 if hi is None else 0.9 * hi + 0.1 * p95
        assert (r["lo"], r["hi"]) == (pytest.approx(lo, rel=1e-9, abs=1e-12), pytest.approx(hi, rel=1e-9, abs=1e-12)), k
        if k:  # the blend is not this rollout's own range (so the check above can fail)
            assert abs(lo - p5) > 1e-3 and abs(hi - p95) > 1e-3, (k, lo, p5, hi, p95)
        beta = linear_beta(args)(r["progress"])
        assert beta > 0.1 and cb.history[k]["beta"] == pytest.approx(beta)
        assert r["pending"]
        for pos, res in r["pending"]:
            f = res.values.astype(np.float64)
            np.testing.assert_allclose(r["after"][pos], (r["before"][pos] + beta * (lo + f * (hi - lo))) / (1 + beta), rtol=1e-6, atol=1e-6)


def test_f_calibration_keeps_a_running_mean_per_bin():
    """FCalibration with ema < 1: a bin's mean is (1 - ema) * old + ema * (this update's mean of R
    there); a bin seen for the first time takes its mean as it is; a bin not in an update keeps its
    value. By hand, bins [0, 1/3), [1/3, 2/3), [2/3, 1]."""
    from vias.training.vias_ppo import FCalibration

    cal = FCalibration(bins=3, ema=0.25)
    cal.update(np.array([0.1, 0.2, 0.9]), np.array([1.0, 3.0, 10.0]))  # bin 0: mean 2, bin 2: 10, bin 1 unseen
    np.testing.assert_allclose(cal.means, [2.0, np.nan, 10.0])
    cal.update(np.array([0.3, 0.5, 0.95, 0.99]), np.array([6.0, 4.0, 2.0, 4.0]))  # bin 0: 6, bin 1: 4 (new), bin 2: 3
    np.testing.assert_allclose(cal.means, [0.75 * 2.0 + 0.25 * 6.0, 4.0, 0.75 * 10.0 + 0.25 * 3.0])  # [3, 4, 8.25]
    cal.update(np.array([0.4]), np.array([0.0]))  # bin 1 only
    np.testing.assert_allclose(cal.means, [3.0, 3.0, 8.25])
    centres = np.array([1 / 6, 0.5, 5 / 6])
    np.testing.assert_allclose(cal(centres), [3.0, 3.0, 8.25])  # already non-decreasing: the means themselves
    np.testing.assert_allclose(cal(np.array([2 / 3])), [3.0 + 0.5 * (8.25 - 3.0)])  # linear between centres
    assert FCalibration().ema == 0.1  # the weight AdaptiveShaping's calibration runs with


def test_calibrated_f_map_averages_the_bin_means_over_rollouts(tmp_path):
    """--f-map calibrated in training: after each rollout the calibration's bin means are the EMA
    (weight 0.1) of the rollouts' bin means of the unshaped R at the queried states whose answers
    parsed, and that rollout's targets are shaped with the map through the blended means."""
    from vias.training.vias_ppo import feedback_mask

    args, cb, rolls = _every_rollout(tmp_path, f_map="calibrated")
    edges = np.linspace(0.0, 1.0, 11)
    centres = 0.5 * (edges[:-1] + edges[1:])
    means = np.full(10, np.nan)
    blended = False
    for k, r in enumerate(rolls):
        masks = [feedback_mask(res, args.invalid_feedback) for _, res in r["pending"]]
        fits = [feedback_mask(res, "skip") for _, res in r["pending"]]  # the fit: parsed answers only
        f = np.concatenate([res.values[m] for (_, res), m in zip(r["pending"], fits)]).astype(np.float64)
        R = np.concatenate([r["before"][pos][m] for (pos, _), m in zip(r["pending"], fits)]).astype(np.float64)
        b = np.clip(np.digitize(f, edges[1:-1]), 0, 9)
        for i in np.unique(b):
            new = R[b == i].mean()
            blended |= bool(not np.isnan(means[i]) and abs(new - means[i]) > 1e-3)  # a bin where old and new differ
            means[i] = new if np.isnan(means[i]) else 0.9 * means[i] + 0.1 * new
        np.testing.assert_allclose(r["means"], means, rtol=1e-9, atol=1e-12)
        seen = ~np.isnan(means)
        beta = linear_beta(args)(r["progress"])
        for (pos, res), m in zip(r["pending"], masks):
            f_hat = np.interp(res.values.astype(np.float64), centres[seen], np.maximum.accumulate(means[seen]))
            want = np.where(m, (r["before"][pos] + beta * f_hat) / (1 + beta), r["before"][pos])
            np.testing.assert_allclose(r["after"][pos], want, rtol=1e-6, atol=1e-6)
    assert blended  # some bin got a second, different rollout mean: the last value alone would differ


def test_critic_history_is_written_after_every_rollout_so_an_interrupted_run_keeps_it(tmp_path):
    """critic_history.json was written once, at the end: a run stopped mid-way had none. Now each
    rollout end rewrites it (atomically); stopped in rollout 3 of 3, it holds rollouts 1 and 2."""
    from stable_baselines3.common.callbacks import BaseCallback

    from vias.training import vias_ppo
    from vias.training.ppo_ned import train as ppo_train

    class StopInThirdRollout(BaseCallback):
        def _on_step(self):
            if self.num_timesteps > 2 * 128:
                raise KeyboardInterrupt
            return True

    args = Args(task="grab", total_timesteps=3 * 128, n_envs=2, n_steps=64, batch_size=64, n_epochs=1, max_ticks=20, eval_every=0,
                progress=False, export=False, run_dir=str(tmp_path / "t"), critic="sim-noisy", rerun=False)
    critic = make_critic(args.critic, NedDomain("grab"), CriticMode.V, seed=0, cache_path=tmp_path / "c.sqlite")
    history = tmp_path / "critic_history.json"
    cb = vias_ppo.AdaptiveShaping(args, critic, tmp_path)
    with pytest.raises(KeyboardInterrupt):
        ppo_train(args, algo_name="vias_ppo", callbacks=[cb, StopInThirdRollout()])
    rows = json.loads(history.read_text())
    assert [r["timesteps"] for r in rows] == [128, 256] and rows == cb.history
    assert not list(tmp_path.glob("*.tmp"))


def _ticks_from_gripper_command(task: str, profile: str, seed: int = 0) -> int:
    """Ticks of the scripted controller from its first close (Grab) / open (Put) command until the
    block is held (Grab) / the Put succeeds, on the twin."""
    from vias.runtime.tasks.scripted import CONTROLLERS

    env = NedSkillEnv(task, profile=profile)
    obs, _ = env.reset(seed=seed)
    t0 = None
    try:
        for t in range(env.max_ticks):
            a = CONTROLLERS[task](obs)
            if t0 is None and (a[3] > 0 if task == "grab" else a[3] < 0):
                t0 = t
            obs, _, term, trunc, _ = env.step(a.astype(np.float32))
            if t0 is not None and (ned.is_held(obs) if task == "grab" else ned.put_success(obs)):
                return t + 1 - t0
            if term or trunc:
                break
    finally:
        env.close()
    raise AssertionError(f"the scripted {task} never got there")


def test_simulated_value_counts_gripper_ticks_at_the_training_profiles_rate(tmp_path):
    """The ticks to close / open the gripper follow the profile's gripper_speed x ctrl_dt (they were
    the constants 3 and 2, right only for ned_sim's 0.2 m/s at 25 Hz), and track the twin: at ned_sim's
    rate and at half of it, the scripted Grab holds the block close_ticks - 1 ticks after its close
    command and the scripted Put succeeds open_ticks + 1 ticks after its open command (the constant
    offsets kept from ned_sim's old values). At half the speed a Grab far from the block needs 1 more
    tick (4 to close, not 3) and a Put 2 more (4 to open, not 2); ned_sim's rate leaves the domain as
    every committed run had it. The first version counted the gripper's whole travel (5 at half
    speed, where the twin needs 3); a review's measurements showed it."""
    from vias.training.ned_domain import CLOSE_TICKS, OPEN_TICKS, close_ticks, open_ticks, remaining_ticks
    from vias.training.vias_ppo import ned_domain_for

    assert (CLOSE_TICKS, OPEN_TICKS) == (3, 2)
    slow = tmp_path / "slow_gripper.toml"
    slow.write_text('extends = "ned_sim"\n[limits]\ngripper_speed = 0.1\n')
    for profile, step in (("ned_sim", 0.2 * 0.04), (str(slow), 0.1 * 0.04)):
        assert _ticks_from_gripper_command("grab", profile) == close_ticks(step) - 1, profile
        assert _ticks_from_gripper_command("put", profile) == open_ticks(step) + 1, profile
    for task, extra in (("grab", 1), ("put", 2)):
        env = NedSkillEnv(task)
        obs, _ = env.reset(seed=0)
        env.close()
        assert remaining_ticks(obs, task, grip_step=0.004) == remaining_ticks(obs, task) + extra < float("inf"), task
        dom, base = ned_domain_for(Args(task=task, profile=str(slow))), ned_domain_for(Args(task=task))
        assert dom.grip_step == pytest.approx(0.004) and dom.name == f"ned-{task}-grip0.004" and base.name == f"ned-{task}"
        item = CriticItem(obs.astype(np.float64))
        assert dom.privileged_value(item, CriticMode.V) == pytest.approx(0.9 ** remaining_ticks(obs, task, grip_step=0.004))
        assert base.privileged_value(item, CriticMode.V) == pytest.approx(0.9 ** remaining_ticks(obs, task))
        assert [e.value for e in base.few_shot_examples(CriticMode.V)] == [e.value for e in NedDomain(task).few_shot_examples(CriticMode.V)]
    for bad in (0.0, -0.01, float("nan")):
        with pytest.raises(ValueError, match="grip_step"):
            NedDomain("grab", grip_step=bad)
