"""LLM-as-policy: make_action_chooser with the simulated backend and with the real SDKs."""

from __future__ import annotations

import numpy as np
import pytest
from critic_fakes import MODELS, PROVIDERS, Reply

from vias.training.critic import ActionChooser, CriticItem, CriticMode, make_action_chooser, make_critic
from vias.training.critic.toy_domain import EAST, WEST, CorridorDomain, CorridorState

FAST = dict(api_key="test-key", timeout_s=3.0, max_retries=1, backoff_base_s=0.01)  # generous: these tests are not about timeouts


def test_clean_simulated_chooser_walks_to_the_door(domain):
    chooser = make_action_chooser("sim-clean", domain)
    assert isinstance(chooser, ActionChooser) and chooser.backend_name == "simulated:sim-clean"
    for cell in range(domain.n_cells - 1):
        for cands, want in (([WEST, EAST], 1), ([EAST, WEST], 0)):
            index, prov = chooser.choose(CorridorState(cell), cands)
            assert index == want and prov.parsed and prov.value == float(want)
            assert "Candidate actions:\n1. " in prov.prompt


def test_simulated_choice_is_the_argmax_of_the_simulated_q_critic():
    domain = CorridorDomain(n_cells=60, gamma=0.97)
    chooser = make_action_chooser("sim-poor", domain, seed=11)
    q = make_critic("sim-poor", domain, CriticMode.Q, seed=11)
    disagreements = 0
    for cell in range(60):
        obs = CorridorState(cell)
        cands = [WEST, EAST]
        index, prov = chooser.choose(obs, cands)
        noisy_q = q.evaluate([CriticItem(obs, a) for a in cands]).values
        if prov.parsed:
            assert index == int(np.argmax(noisy_q))
        else:
            assert index == 0
        disagreements += index != 1
    # sim-poor does err. (It does not beat chance here: 60 cells at gamma 0.97 make the two Q-values
    # of a far cell differ by less than the noise; seed 11 picks WEST 36 times in 60.)
    assert disagreements > 0


def test_simulated_chooser_is_deterministic_per_seed():
    domain = CorridorDomain(n_cells=60, gamma=0.97)

    def picks(seed):
        chooser = make_action_chooser("sim-poor", domain, seed=seed)
        return [chooser.choose(CorridorState(c), [WEST, EAST])[0] for c in range(60)]

    assert picks(1) == picks(1) and picks(1) != picks(2)


def test_invalid_simulated_choice_falls_back_to_index_zero(domain):
    chooser = make_action_chooser("simulated", domain, invalid_rate=1.0)
    index, prov = chooser.choose(CorridorState(3), [WEST, EAST])
    assert index == 0 and not prov.parsed and "non-numeric" in prov.reason
    assert chooser.stats()["invalid"] == 1


@pytest.mark.parametrize("provider", PROVIDERS)
@pytest.mark.parametrize("answer, index, parsed", [("2", 1, True), ("Action 2.", 1, True), ("grab plate", 0, False),
                                                    ("7", 0, False)])
def test_llm_chooser_parses_the_action_number(provider, answer, index, parsed, server, domain, tmp_path):
    server.default = Reply(text=answer)
    chooser = make_action_chooser(f"{provider}:{MODELS[provider]}", domain, base_url=server.base_url(provider),
                                  cache_path=tmp_path / "c.sqlite", **FAST)
    got, prov = chooser.choose(CorridorState(2), [WEST, EAST])
    assert (got, prov.parsed) == (index, parsed)
    assert "1. move one cell west\n2. move one cell east" in server.requests[0].user
    again, prov2 = chooser.choose(CorridorState(2), [WEST, EAST])
    assert again == got and prov2.cache_hit and server.hits == 1
    s = chooser.stats()
    assert (s["queries"], s["backend_calls"], s["cache_hits"], s["invalid"]) == (2, 1, 1, 2 * (not parsed))


def test_llm_chooser_request_failure_falls_back(server, domain):
    server.default = Reply(status=503)
    chooser = make_action_chooser("openai:gpt-4o", domain, base_url=server.base_url("openai"), **FAST)
    index, prov = chooser.choose(CorridorState(2), [WEST, EAST])
    assert index == 0 and not prov.parsed and server.hits == 2
    assert chooser.stats()["retries"] == 1 and chooser.stats()["failed_requests"] == 1


def test_a_chooser_cache_with_indices_above_1_verifies_exports_and_imports(domain, tmp_path):
    """A chooser's row stores the chosen index (2 here), not a value in [0, 1]; verify and import
    used to refuse the whole file for it."""
    from vias.training.critic import CriticCache

    src, dst, dump = tmp_path / "a.sqlite", tmp_path / "b.sqlite", tmp_path / "dump.jsonl"
    index, prov = make_action_chooser("sim-clean", domain, cache_path=src).choose(CorridorState(3), [WEST, WEST, EAST])
    assert index == 2 and prov.parsed
    with CriticCache(src) as cache:
        cache.verify()
        cache.export_jsonl(dump)
    with CriticCache(dst) as cache:
        cache.import_jsonl(dump)
    again, prov2 = make_action_chooser("sim-clean", domain, cache_path=dst).choose(CorridorState(3), [WEST, WEST, EAST])
    assert (again, prov2.cache_hit) == (2, True)


def test_two_choosers_asking_at_once_both_take_the_choice_stored_first(server, domain, tmp_path):
    """As for the critic: the choice stored first in a shared cache is the one both use."""
    server.script = [Reply(text="2"), Reply(text="1")]
    kw = dict(base_url=server.base_url("openai"), cache_path=tmp_path / "shared.sqlite", **FAST)
    first, second = (make_action_chooser("openai:gpt-4o", domain, **kw) for _ in range(2))
    real_get, calls = second.cache.get_many, []
    second.cache.get_many = lambda *a, **k: {} if not calls.append(1) and len(calls) == 1 else real_get(*a, **k)
    assert first.choose(CorridorState(2), [WEST, EAST])[0] == 1
    index, prov = second.choose(CorridorState(2), [WEST, EAST])
    assert server.hits == 2 and index == 1 and prov.parsed and prov.raw_answer == "2"


def test_a_chooser_answer_cut_off_after_its_number_is_kept(server, domain):
    """The chooser asks for 16 tokens and parse_choice ignores the comment after the leading number;
    an answer cut off in that comment is a whole choice (it fell back to index 0 under 749d4e1)."""
    server.script = [Reply(text="2. East, because the door is to the east and", cut_off=True), Reply(text="1", cut_off=True)]
    chooser = make_action_chooser("openai:gpt-4o", domain, base_url=server.base_url("openai"), **FAST)
    index, prov = chooser.choose(CorridorState(2), [WEST, EAST])
    assert index == 1 and prov.parsed and chooser.stats()["failed_requests"] == 0
    index, prov = chooser.choose(CorridorState(3), [WEST, EAST])  # a bare "1" may be "12" cut short
    assert index == 0 and not prov.parsed and "cut off" in prov.reason
