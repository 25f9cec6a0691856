"""The simulated critic: privileged values through a seeded noise model, via the real parser."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vias.training.critic import PRESETS, PRICE_PER_MTOK_USD, Critic, CriticItem, CriticMode, make_critic
from vias.training.critic.toy_domain import CorridorDomain, CorridorState

BIG = CorridorDomain(n_cells=400, gamma=0.995)  # many distinct items for noise statistics


def truth(domain, items, mode):
    return np.array([domain.privileged_value(it, mode) for it in items])


def test_presets_satisfy_the_protocol_and_never_name_a_model(domain):
    for spec in [*PRESETS, "simulated"]:
        critic = make_critic(spec, domain, CriticMode.V)
        assert isinstance(critic, Critic)
        assert critic.backend_name.startswith("simulated:")
        lowered = critic.backend_name.lower() + critic.model.lower()
        assert not any(word in lowered for word in ("gpt", "claude", "gemini", "llama", "openai"))
        assert not any(model in lowered for model in PRICE_PER_MTOK_USD)


@pytest.mark.parametrize("mode", list(CriticMode))
def test_sim_clean_reports_the_privileged_value(domain, mode):
    items = domain.items(mode)
    res = make_critic("sim-clean", domain, mode).evaluate(items)
    np.testing.assert_allclose(res.values, truth(domain, items, mode), atol=0.005 + 1e-6)  # 0.01 quantisation
    assert all(p.parsed and p.raw_answer for p in res.provenance)


def test_bias_and_quantisation_are_exact_without_noise(domain):
    items = domain.items(CriticMode.V)
    res = make_critic("simulated", domain, CriticMode.V, bias=0.1, quant_step=0.25).evaluate(items)
    expected = np.round(np.clip(truth(domain, items, CriticMode.V) + 0.1, 0, 1) / 0.25) * 0.25
    np.testing.assert_allclose(res.values, expected, atol=1e-6)


@pytest.mark.parametrize("step", [0.025, 0.0004, 0.05])
def test_answers_are_written_with_the_decimals_their_quantisation_needs(step):
    """Writing 0.125 as "0.12" undid a step of 0.025 (195 of these 400 answers were off the grid)."""
    domain = CorridorDomain(n_cells=400)
    res = make_critic("simulated", domain, CriticMode.V, sigma=0.05, quant_step=step, seed=3).evaluate(
        domain.items(CriticMode.V))
    k = np.asarray(res.values, dtype=float) / step
    np.testing.assert_allclose(k, np.round(k), atol=1e-3)
    assert len(np.unique(res.values)) > 10


def test_gaussian_noise_has_the_configured_spread():
    items = BIG.items(CriticMode.V)[50:350]  # values well inside (0, 1): clipping does not bias
    true = truth(BIG, items, CriticMode.V)
    res = make_critic("simulated", BIG, CriticMode.V, sigma=0.05, seed=3).evaluate(items)
    err = res.values - true
    assert abs(err.mean()) < 0.01
    assert 0.04 < err.std() < 0.06


def test_same_seed_same_values_other_seed_other_values():
    items = BIG.items(CriticMode.V)[:200]
    a = make_critic("sim-noisy", BIG, CriticMode.V, seed=7).evaluate(items).values
    b = make_critic("sim-noisy", BIG, CriticMode.V, seed=7).evaluate(items).values
    c = make_critic("sim-noisy", BIG, CriticMode.V, seed=8).evaluate(items).values
    np.testing.assert_array_equal(a, b)
    assert np.mean(a != c) > 0.5


@settings(max_examples=25, deadline=None, derandomize=True)
@given(st.permutations(list(range(20))), st.integers(min_value=1, max_value=20))
def test_values_do_not_depend_on_batch_composition_or_order(perm, batch_size):
    domain = CorridorDomain()
    items = domain.items(CriticMode.Q)
    reference = make_critic("sim-poor", domain, CriticMode.Q, seed=1, batch_size=20).evaluate(items)
    shuffled = [items[i] for i in perm]
    res = make_critic("sim-poor", domain, CriticMode.Q, seed=1, batch_size=batch_size).evaluate(shuffled)
    np.testing.assert_array_equal(res.values, reference.values[list(perm)])
    assert [p.raw_answer for p in res.provenance] == [reference.provenance[i].raw_answer for i in perm]


def test_invalid_answers_go_through_the_parser_and_fallback(domain):
    critic = make_critic("simulated", domain, CriticMode.V, invalid_rate=1.0)
    res = critic.evaluate(domain.items(CriticMode.V))
    assert np.all(res.values == 0.0)
    for p in res.provenance:
        assert not p.parsed and p.raw_answer and "non-numeric" in p.reason
    assert critic.stats()["invalid"] == 10


def test_invalid_rate_of_the_noisy_preset():
    critic = make_critic("sim-poor", BIG, CriticMode.V, seed=0)
    res = critic.evaluate(BIG.items(CriticMode.V))
    rate = np.mean([not p.parsed for p in res.provenance])
    assert 0.06 < rate < 0.14  # preset invalid_rate 0.10, 400 items
    assert critic.stats()["invalid_rate"] == pytest.approx(rate)


def test_confusion_answers_the_variant(domain):
    items = domain.items(CriticMode.V)
    res = make_critic("simulated", domain, CriticMode.V, confusion_rate=1.0, quant_step=0.001).evaluate(items)
    confused = np.array([domain.value(CorridorState(it.observation.position, target="blue drawer")) for it in items])
    np.testing.assert_allclose(res.values, confused, atol=6e-4)
    assert not np.allclose(res.values, truth(domain, items, CriticMode.V), atol=0.05)


def test_confusion_rate_is_applied_at_the_configured_rate():
    items = BIG.items(CriticMode.V)[:300]
    true = truth(BIG, items, CriticMode.V)
    res = make_critic("simulated", BIG, CriticMode.V, confusion_rate=0.3, quant_step=0.001, seed=2).evaluate(items)
    frac = np.mean(np.abs(res.values - true) > 0.002)
    assert 0.22 < frac < 0.38


class PlainDomain:
    """A CriticDomain without the optional confusable_variants hook."""

    name = "plain-corridor"

    def __init__(self):
        self._inner = CorridorDomain()
        for attr in ("task_text", "describe_observation", "describe_action", "few_shot_examples",
                     "privileged_value", "items"):
            setattr(self, attr, getattr(self._inner, attr))


def test_domain_without_the_hook_is_never_confused():
    d = PlainDomain()
    assert not hasattr(d, "confusable_variants")
    items = d.items(CriticMode.V)
    res = make_critic("simulated", d, CriticMode.V, confusion_rate=1.0, quant_step=0.001).evaluate(items)
    np.testing.assert_allclose(res.values, truth(d, items, CriticMode.V), atol=6e-4)


def test_overrides_are_validated(domain):
    with pytest.raises(TypeError, match="unknown override 'api_key'"):
        make_critic("sim-noisy", domain, CriticMode.V, api_key="x")
    with pytest.raises(ValueError, match="invalid_rate"):
        make_critic("simulated", domain, CriticMode.V, invalid_rate=2.0)
    c = make_critic("sim-noisy", domain, CriticMode.V, sigma=0.3)
    assert c.backend_name == "simulated:sim-noisy(sigma=0.3)"


def test_duplicates_in_one_call_are_answered_once(domain):
    item = CriticItem(CorridorState(4))
    critic = make_critic("sim-noisy", domain, CriticMode.V)
    res = critic.evaluate([item, item, item])
    assert len(set(res.values.tolist())) == 1
    assert [p.cache_hit for p in res.provenance] == [False, True, True]
    assert critic.stats()["backend_calls"] == 1 and critic.stats()["cache_hits"] == 2


def test_stats_keys_table_and_rerun_scalars(domain):
    critic = make_critic("sim-noisy", domain, CriticMode.Q, batch_size=8)
    critic.evaluate(domain.items(CriticMode.Q))
    s = critic.stats()
    for key in ("queries", "backend_calls", "cache_hits", "invalid", "retries", "tokens_in", "tokens_out", "cost_usd"):
        assert key in s and isinstance(s[key], float)
    assert (s["queries"], s["backend_calls"], s["cost_usd"]) == (20.0, 3.0, 0.0)
    table = critic.summary_table()
    assert "simulated:sim-noisy" in table and "queries" in table and " 20" in table
    scalars = critic.counters.rerun_scalars()
    assert scalars["critic/queries"] == 20.0 and all(k.startswith("critic/") for k in scalars)


class CoarseDomain(CorridorDomain):
    """Describes only which half of the corridor the robot is in: many states read the same."""

    def describe_observation(self, observation):
        return "The robot is in the " + ("east" if observation.position >= self.n_cells // 2 else "west") + " half."


def test_states_that_read_alike_keep_their_own_simulated_values(tmp_path):
    d = CoarseDomain()
    items = d.items(CriticMode.V)
    ref = make_critic("sim-noisy", d, CriticMode.V, seed=0, cache_path=tmp_path / "a.sqlite").evaluate(items)
    rev = make_critic("sim-noisy", d, CriticMode.V, seed=0, cache_path=tmp_path / "b.sqlite").evaluate(items[::-1])
    np.testing.assert_array_equal(rev.values, ref.values[::-1])  # no first-come answer is shared
    clean = make_critic("sim-clean", d, CriticMode.V).evaluate(items)
    np.testing.assert_allclose(clean.values, truth(d, items, CriticMode.V), atol=0.005 + 1e-6)
    assert len({p.prompt for p in clean.provenance}) == 2  # ...although there are only two prompts


def test_simulated_critic_says_so_in_logs_summary_and_stats(domain, caplog):
    import logging

    with caplog.at_level(logging.INFO, logger="vias.training.critic"):
        critic = make_critic("sim-poor", domain, CriticMode.V, seed=2)
    assert any("sim-poor" in r.getMessage() and "SIMULATED" in r.getMessage() and "not an LLM" in r.getMessage()
               for r in caplog.records)
    critic.evaluate(domain.items(CriticMode.V))
    assert "SIMULATED critic" in critic.summary_table() and "not an LLM" in critic.summary_table()
    assert critic.stats()["simulated"] == 1.0 and critic.counters.rerun_scalars()["critic/simulated"] == 1.0
    for p in critic.evaluate(domain.items(CriticMode.V)).provenance:
        assert p.backend == "simulated:sim-poor" and p.model.startswith("simulated(")
