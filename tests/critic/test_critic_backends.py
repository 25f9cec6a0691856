"""The real SDK clients (openai, anthropic, google-genai) against local fake servers.

Every test runs for all three wire protocols. SDK-internal retries are off (max_retries=0 /
HttpRetryOptions(attempts=1)), so the request counts seen by the server are the critic's own
retry policy at work.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import pytest
from critic_fakes import MODELS, PROVIDERS, Reply, corridor_truth

from vias.training.critic import BackendConfigError, CriticCache, CriticMode, make_critic
from vias.training.critic.prompts import join_prompt

# A generous client timeout for tests that are not about timeouts: under CPU load an SDK's first
# request can take longer than a tight one and be retried, which those tests would miscount.
FAST = dict(api_key="test-key", timeout_s=3.0, max_retries=2, backoff_base_s=0.01, backoff_max_s=0.2)
TIMEOUT = 0.5  # client timeout in the timeout tests; the server sleeps SLOW > TIMEOUT
SLOW = 1.5


def critic_for(provider, server, domain, mode=CriticMode.V, **kw):
    opts = {**FAST, **kw}
    return make_critic(f"{provider}:{MODELS[provider]}", domain, mode, base_url=server.base_url(provider), **opts)


def truths(domain, items, mode):
    return np.array([domain.privileged_value(it, mode) for it in items])


@pytest.mark.parametrize("provider", PROVIDERS)
def test_batched_success_parses_each_item(provider, server, domain):
    items = domain.items(CriticMode.Q)  # 20 items
    critic = critic_for(provider, server, domain, CriticMode.Q, batch_size=8, max_concurrency=3,
                        price_per_mtok_usd=(2.0, 8.0))
    res = critic.evaluate(items)
    assert server.hits == 3  # ceil(20 / 8) batched requests
    assert sorted(r.user.count("Item ") for r in server.requests) == [4, 8, 8]
    np.testing.assert_allclose(res.values, truths(domain, items, CriticMode.Q), atol=6e-4)
    assert all(p.parsed and not p.cache_hit for p in res.provenance)
    assert all(p.backend == f"{provider}:{MODELS[provider]}" for p in res.provenance)
    s = critic.stats()
    assert (s["queries"], s["backend_calls"], s["retries"], s["invalid"], s["simulated"]) == (20, 3, 0, 0, 0.0)
    assert (s["tokens_in"], s["tokens_out"]) == (300, 30)  # the fake server reports 100 / 10 per request
    assert sum(p.tokens_in for p in res.provenance) == 300
    assert s["cost_usd"] == pytest.approx((300 * 2.0 + 30 * 8.0) / 1e6)


@pytest.mark.parametrize("provider", PROVIDERS)
def test_request_is_the_logged_prompt_at_temperature_zero(provider, server, domain):
    item = domain.items(CriticMode.V)[3]
    critic = critic_for(provider, server, domain)
    prov = critic.evaluate([item]).provenance[0]
    (req,) = server.requests
    assert join_prompt(req.system, req.user) == prov.prompt
    assert "Three annotated examples" in req.system and req.system.count("Value: ") == 3
    if provider == "openai":
        assert req.body["temperature"] == 0 and "top_k" not in req.body
        assert req.body["max_tokens"] == 24 + 12  # a custom base_url: the widely supported name
    elif provider == "gemini":
        assert req.body["generationConfig"]["temperature"] == 0 and "topK" not in req.body["generationConfig"]
    else:
        assert req.body["temperature"] == 0 and "top_k" not in req.body


@pytest.mark.parametrize("model", ["claude-3-5-sonnet-latest", "claude-3-5-haiku-20241022", "claude-sonnet-4-5"])
def test_anthropic_models_get_temperature_zero_and_no_top_k(model, server, domain):
    critic = make_critic(f"anthropic:{model}", domain, CriticMode.V, base_url=server.base_url("anthropic"), **FAST)
    assert critic.evaluate(domain.items(CriticMode.V)[:2]).provenance[0].parsed
    (req,) = server.requests
    assert req.body["model"] == model and req.body["temperature"] == 0
    assert "top_k" not in req.body and "top_p" not in req.body


def test_an_anthropic_model_that_refuses_temperature_is_asked_again_without_it(server, domain, caplog):
    refusal = json.dumps({"type": "error", "error": {"type": "invalid_request_error",
                                                      "message": "temperature: not supported for this model"}})
    server.script = [Reply(status=400, raw_body=refusal.encode())]
    critic = make_critic("anthropic:claude-next", domain, CriticMode.V, base_url=server.base_url("anthropic"), **FAST)
    items = domain.items(CriticMode.V)
    assert critic.evaluate(items[:1]).provenance[0].parsed
    assert critic.evaluate(items[1:2]).provenance[0].parsed
    assert [r.body.get("temperature") for r in server.requests] == [0, None, None]  # refused once, then never sent
    assert critic.stats()["backend_calls"] == 3  # the refused request counts (it was 2)
    assert any("refuses a temperature" in r.getMessage() for r in caplog.records)


def test_answers_without_temperature_zero_are_cached_apart_from_temperature_zero_ones(server, domain, tmp_path):
    """Answers a model gave after it refused temperature 0 were stored under the same key as
    temperature-0 answers, and later runs (whose backend does send temperature 0) reused them as such.
    They are stored under the model's default-sampling key and read back only by a backend that has
    itself stopped sending temperature 0."""
    from vias.training.critic.critic import DEFAULT_SAMPLING_SUFFIX

    refusal = json.dumps({"type": "error", "error": {"type": "invalid_request_error",
                                                      "message": "temperature: not supported for this model"}})
    path = tmp_path / "c.sqlite"
    items = domain.items(CriticMode.V)
    server.script = [Reply(status=400, raw_body=refusal.encode())]
    first = make_critic("anthropic:claude-next", domain, CriticMode.V, base_url=server.base_url("anthropic"), cache_path=path, **FAST)
    assert first.evaluate(items[:1]).provenance[0].parsed
    first.close()
    with CriticCache(path) as cache:
        assert [r.model for r in cache.iter_rows()] == [f"claude-next{DEFAULT_SAMPLING_SUFFIX}"]
    # a warm rerun: the cache says the model refuses temperature 0, so the backend sends none from the
    # start and reads the default-sampling answers back, paying for nothing (a review found that the
    # first version of this fix looked them up under the temperature-0 key and paid for the call again)
    warm = make_critic("anthropic:claude-next", domain, CriticMode.V, base_url=server.base_url("anthropic"), cache_path=path, **FAST)
    assert warm.evaluate(items[:1]).provenance[0].cache_hit and server.hits == 2
    assert warm.answerer.backend.sends_temperature is False
    warm.close()
    # the same model through a cache without such rows sends temperature 0 and stores its answer apart
    other = tmp_path / "other.sqlite"
    fresh = make_critic("anthropic:claude-next", domain, CriticMode.V, base_url=server.base_url("anthropic"), cache_path=other, **FAST)
    assert not fresh.evaluate(items[:1]).provenance[0].cache_hit and server.requests[-1].body.get("temperature") == 0
    fresh.close()
    with CriticCache(other) as cache:
        assert [r.model for r in cache.iter_rows()] == ["claude-next"]


@pytest.mark.parametrize("provider", PROVIDERS)
def test_429_with_retry_after_is_retried_then_succeeds(provider, server, domain):
    server.script = [Reply(status=429, headers={"retry-after": "0.1"})] * 2
    critic = critic_for(provider, server, domain)
    items = domain.items(CriticMode.V)[:3]
    t0 = time.perf_counter()
    res = critic.evaluate(items)
    elapsed = time.perf_counter() - t0
    assert server.hits == 3
    assert critic.stats()["retries"] == 2 and critic.stats()["backend_calls"] == 3
    assert elapsed >= 0.2  # Retry-After (0.1 s) honoured twice, though the backoff base is 0.01 s
    np.testing.assert_allclose(res.values, truths(domain, items, CriticMode.V), atol=6e-4)
    assert critic.stats()["invalid"] == 0


@pytest.mark.parametrize("provider", PROVIDERS)
def test_500_retries_to_the_bound_then_falls_back(provider, server, domain, tmp_path, caplog):
    server.default = Reply(status=500)
    critic = critic_for(provider, server, domain, cache_path=tmp_path / "c.sqlite")
    res = critic.evaluate(domain.items(CriticMode.V)[:4])
    assert server.hits == 3  # first try + max_retries=2
    assert np.all(res.values == 0.0)
    assert all(not p.parsed and p.raw_answer is None and "request failed" in p.reason for p in res.provenance)
    s = critic.stats()
    assert (s["retries"], s["failed_requests"], s["invalid"]) == (2, 1, 4)
    assert critic.cache.count() == 0  # a failure is not an answer: never cached
    assert any("request failed" in r.getMessage() for r in caplog.records)


def test_a_repeat_of_an_item_whose_request_failed_is_not_a_cache_hit(server, domain):
    """Within one call a repeated item is asked once; when that request fails, its repeats share the
    failure. They were counted as cache hits (a 50 % hit rate during an outage, in stats and log)."""
    server.default = Reply(status=500)
    critic = critic_for("openai", server, domain, max_retries=0)
    items = domain.items(CriticMode.V)[:2] * 2
    res = critic.evaluate(items)
    assert server.hits == 1 and not any(p.cache_hit for p in res.provenance)
    assert all(p.raw_answer is None for p in res.provenance) and critic.stats()["cache_hits"] == 0
    server.default = Reply()
    again = critic.evaluate(items)  # answered now: the repeats are hits of this call's one answer
    assert [p.cache_hit for p in again.provenance] == [False, False, True, True]


@pytest.mark.parametrize("provider", PROVIDERS)
def test_timeout_is_retried_then_falls_back(provider, server, domain):
    server.default = Reply(sleep_s=SLOW)
    critic = critic_for(provider, server, domain, max_retries=1, timeout_s=TIMEOUT)
    t0 = time.perf_counter()
    res = critic.evaluate(domain.items(CriticMode.V)[:2])
    elapsed = time.perf_counter() - t0
    assert server.hits == 2 and critic.stats()["retries"] == 1
    assert all(not p.parsed for p in res.provenance) and np.all(res.values == 0.0)
    assert elapsed < 2 * SLOW  # two 0.5 s client timeouts, not two 1.5 s server sleeps and SDK retries


@pytest.mark.parametrize("provider", PROVIDERS)
def test_timeout_then_success(provider, server, domain):
    server.script = [Reply(sleep_s=SLOW)]
    critic = critic_for(provider, server, domain, timeout_s=TIMEOUT)
    items = domain.items(CriticMode.V)[:2]
    res = critic.evaluate(items)
    assert critic.stats()["retries"] == 1 and critic.stats()["invalid"] == 0
    np.testing.assert_allclose(res.values, truths(domain, items, CriticMode.V), atol=6e-4)


@pytest.mark.parametrize("provider", PROVIDERS)
@pytest.mark.parametrize(
    "text, n_items, reason",
    [
        ("I think the robot is doing great!", 1, "non-numeric"),
        ("I think the robot is doing great!", 2, "wrong item count"),
        ("1: high\n2: very low", 2, "non-numeric"),
        ("1: 1.7\n2: -0.2", 2, "out of range"),
        ("1: 70%\n2: 0.4", 2, "out of range"),
    ],
)
def test_bad_answers_fall_back_per_item(provider, text, n_items, reason, server, domain):
    server.default = Reply(text=text)
    critic = critic_for(provider, server, domain)
    res = critic.evaluate(domain.items(CriticMode.V)[:n_items])
    bad = [p for p in res.provenance if not p.parsed]
    assert bad and all(reason in p.reason for p in bad)
    assert all(res.values[i] == 0.0 for i, p in enumerate(res.provenance) if not p.parsed)
    assert critic.stats()["invalid"] == len(bad) and critic.stats()["retries"] == 0
    if text.startswith("1: 70%"):  # the valid line of a partly bad answer is still used
        assert res.provenance[1].parsed and res.values[1] == pytest.approx(0.4)


@pytest.mark.parametrize("provider", PROVIDERS)
def test_wrong_item_count_rejects_that_batch_only(provider, server, domain, tmp_path):
    # The second request answers 3 lines for 4 items; the others are answered correctly.
    server.script = [Reply(), Reply(text="1: 0.5\n2: 0.5\n3: 0.5"), Reply()]
    items = domain.items(CriticMode.V)[:10]
    critic = critic_for(provider, server, domain, batch_size=4, max_concurrency=1, cache_path=tmp_path / "c.sqlite")
    res = critic.evaluate(items)
    parsed = [p.parsed for p in res.provenance]
    assert parsed == [True] * 4 + [False] * 4 + [True] * 2
    assert all("wrong item count" in p.reason for p in res.provenance[4:8])
    assert critic.stats()["invalid"] == 4
    assert critic.cache.count() == 6  # the rejected batch is not cached, so a rerun asks again
    res2 = critic.evaluate(items)
    assert server.hits == 4 and all(p.parsed for p in res2.provenance)


@pytest.mark.parametrize("provider", PROVIDERS)
def test_warm_cache_rerun_makes_zero_backend_calls(provider, server, domain, tmp_path):
    items = domain.items(CriticMode.Q)
    path = tmp_path / "critic.sqlite"
    first = critic_for(provider, server, domain, CriticMode.Q, cache_path=path, batch_size=5).evaluate(items)
    hits_after_first = server.hits
    assert hits_after_first == 4
    again = critic_for(provider, server, domain, CriticMode.Q, cache_path=path, batch_size=7)
    second = again.evaluate(list(reversed(items)))
    assert server.hits == hits_after_first  # zero new requests
    np.testing.assert_array_equal(second.values, first.values[::-1])
    s = again.stats()
    assert (s["backend_calls"], s["cache_hits"], s["tokens_in"], s["cost_usd"]) == (0, 20, 0, 0.0)
    assert all(p.cache_hit for p in second.provenance)


@pytest.mark.parametrize("provider", PROVIDERS)
def test_rejected_key_is_a_clear_error_not_a_fallback(provider, server, domain):
    server.default = Reply(status=401)
    critic = critic_for(provider, server, domain)
    with pytest.raises(BackendConfigError, match="credentials"):
        critic.evaluate(domain.items(CriticMode.V)[:1])
    assert server.hits == 1


@pytest.mark.parametrize("provider, status, body", [
    # what the real APIs send: Gemini rejects a bad key with 400, OpenAI reports no quota as a 429
    ("gemini", 400, {"error": {"code": 400, "message": "API key not valid. Please pass a valid API key.",
                               "status": "INVALID_ARGUMENT", "details": [
                                   {"@type": "type.googleapis.com/google.rpc.ErrorInfo", "reason": "API_KEY_INVALID"}]}}),
    ("openai", 429, {"error": {"message": "You exceeded your current quota.", "type": "insufficient_quota",
                               "code": "insufficient_quota"}}),
])
def test_errors_no_retry_can_fix_are_clear_errors_not_fallbacks(provider, status, body, server, domain):
    server.default = Reply(status=status, raw_body=json.dumps(body).encode())
    critic = critic_for(provider, server, domain)
    with pytest.raises(BackendConfigError, match="API key|quota"):
        critic.evaluate(domain.items(CriticMode.V)[:1])
    assert server.hits == 1  # not retried


def test_gemini_retry_delay_in_the_error_body_is_honoured(server, domain):
    body = {"error": {"code": 429, "message": "Resource has been exhausted", "status": "RESOURCE_EXHAUSTED",
                      "details": [{"@type": "type.googleapis.com/google.rpc.RetryInfo", "retryDelay": "0.15s"}]}}
    server.script = [Reply(status=429, raw_body=json.dumps(body).encode())]
    critic = critic_for("gemini", server, domain)
    t0 = time.perf_counter()
    assert critic.evaluate(domain.items(CriticMode.V)[:1]).provenance[0].parsed
    assert time.perf_counter() - t0 >= 0.15 and server.hits == 2  # the backoff alone waits ~0.01 s (cap 0.2 s)


@pytest.mark.parametrize("model, budget, extra", [("gemini-2.5-flash", 0, 0), ("gemini-2.5-pro", 128, 128),
                                                  ("gemini-2.0-flash", None, 0)])
def test_gemini_thinking_is_off_or_budgeted_and_its_tokens_are_counted(model, budget, extra, server, domain):
    def reply(req):
        text = server.perfect_answer(req.user)
        return Reply(raw_body=json.dumps({
            "candidates": [{"content": {"role": "model", "parts": [{"text": text}]}, "finishReason": "STOP"}],
            "usageMetadata": {"promptTokenCount": 100, "candidatesTokenCount": 10, "thoughtsTokenCount": 40,
                              "totalTokenCount": 150}}).encode())

    server.default = reply
    critic = make_critic(f"gemini:{model}", domain, CriticMode.V, base_url=server.base_url("gemini"), **FAST)
    assert critic.evaluate(domain.items(CriticMode.V)[:1]).provenance[0].parsed
    (req,) = server.requests
    gen = req.body["generationConfig"]
    assert gen["maxOutputTokens"] == 24 + 12 + extra
    thinking = gen.get("thinkingConfig", {})  # this SDK writes the field as thinking_budget; proto JSON takes both
    assert thinking.get("thinkingBudget", thinking.get("thinking_budget")) == budget
    assert critic.stats()["tokens_out"] == 50  # thinking tokens are billed as output


def test_a_gemini_answer_cut_off_before_any_text_is_a_failed_request_not_cached(server, domain, tmp_path):
    cut = {"candidates": [{"content": {"role": "model", "parts": []}, "finishReason": "MAX_TOKENS"}],
           "usageMetadata": {"promptTokenCount": 100, "thoughtsTokenCount": 36, "totalTokenCount": 136}}
    server.default = Reply(raw_body=json.dumps(cut).encode())
    critic = critic_for("gemini", server, domain, cache_path=tmp_path / "c.sqlite")
    prov = critic.evaluate(domain.items(CriticMode.V)[:1]).provenance[0]
    assert not prov.parsed and "cut off" in prov.reason
    assert critic.cache.count() == 0  # asked again next time, not stored as a non-numeric answer
    assert (critic.stats()["tokens_in"], critic.stats()["tokens_out"]) == (100, 36)  # billed all the same


@pytest.mark.parametrize("provider", PROVIDERS)
def test_an_answer_cut_off_within_its_text_is_a_failed_request_not_a_value(provider, server, domain, tmp_path):
    """A cut-off "1: 0" (of "1: 0.65") parsed as 0 and was cached; it is no answer: the request fails,
    its tokens are counted, nothing is cached, and the next call asks again."""
    server.script = [Reply(text="1: 0", cut_off=True, tokens_in=100, tokens_out=24 + 12)]
    critic = critic_for(provider, server, domain, cache_path=tmp_path / "c.sqlite")
    item = domain.items(CriticMode.V)[4]
    prov = critic.evaluate([item]).provenance[0]
    assert not prov.parsed and prov.raw_answer is None and "cut off at the token limit" in prov.reason
    s = critic.stats()
    assert (s["failed_requests"], s["tokens_in"], s["tokens_out"]) == (1, 100, 36) and critic.cache.count() == 0
    again = critic.evaluate([item]).provenance[0]  # the default reply: a whole answer
    assert again.parsed and server.hits == 2


@pytest.mark.parametrize("provider, variable", [("anthropic", "ANTHROPIC_BASE_URL"), ("gemini", "GOOGLE_GEMINI_BASE_URL"),
                                                ("openai", "OPENAI_BASE_URL")])
def test_an_endpoint_set_in_the_sdks_environment_variable_is_its_own_backend(provider, variable, server, domain, monkeypatch):
    """The SDKs read these variables themselves; an endpoint set that way is cached apart from the
    vendor's API and priced as unknown, as with base_url (only OpenAI's was seen before)."""
    monkeypatch.setenv(variable, server.base_url(provider))
    critic = make_critic(f"{provider}:{MODELS[provider]}", domain, CriticMode.V, **FAST)
    assert critic.evaluate(domain.items(CriticMode.V)[:1]).provenance[0].parsed and server.hits == 1
    assert critic.answerer.cache_backend == f"{provider}@{server.base_url(provider).rstrip('/')}"
    assert critic.stats()["cost_known"] == 0.0


@pytest.mark.parametrize("provider", PROVIDERS)
def test_a_backend_whose_first_requests_all_fail_stops_the_run(provider, server, domain):
    """E.g. a model that refuses temperature 0 with a 400 on every request: training on nothing but
    fallback values would be silent garbage, so after the first FAIL_FAST_AFTER failures it stops."""
    from vias.training.critic.critic import LLMAnswerer

    server.default = Reply(status=400)
    critic = critic_for(provider, server, domain, batch_size=1, max_concurrency=1)
    items = domain.items(CriticMode.V)
    assert len(items) > LLMAnswerer.FAIL_FAST_AFTER
    with pytest.raises(BackendConfigError, match="none succeeded"):
        critic.evaluate(items)
    assert server.hits == LLMAnswerer.FAIL_FAST_AFTER


@pytest.mark.parametrize("provider", PROVIDERS)
def test_failures_after_a_success_still_fall_back(provider, server, domain):
    from vias.training.critic.critic import LLMAnswerer

    server.script = [Reply()]  # one good answer, then only failures
    server.default = Reply(status=400)
    critic = critic_for(provider, server, domain, batch_size=1, max_concurrency=1)
    items = domain.items(CriticMode.V)[: LLMAnswerer.FAIL_FAST_AFTER + 2]
    res = critic.evaluate(items)
    assert res.provenance[0].parsed and not any(p.parsed for p in res.provenance[1:])


@pytest.mark.parametrize("provider", PROVIDERS)
def test_missing_key_is_a_startup_error(provider, domain):
    with pytest.raises(BackendConfigError, match="API key") as err:
        make_critic(f"{provider}:{MODELS[provider]}", domain, CriticMode.V)
    assert {"openai": "OPENAI_API_KEY", "anthropic": "ANTHROPIC_API_KEY", "gemini": "GEMINI_API_KEY"}[provider] in str(
        err.value)


@pytest.mark.parametrize("provider, module", [("openai", "openai"), ("anthropic", "anthropic"),
                                              ("gemini", "google.genai")])
def test_missing_package_is_a_startup_error(provider, module, domain, monkeypatch):
    monkeypatch.setitem(sys.modules, module, None)  # makes `import module` raise ImportError
    with pytest.raises(BackendConfigError, match="pip install") as err:
        make_critic(f"{provider}:{MODELS[provider]}", domain, CriticMode.V, api_key="k")
    assert "vias[llm]" in str(err.value)


def test_openai_compatible_local_server_needs_no_key(server, domain, monkeypatch):
    monkeypatch.setenv("OPENAI_BASE_URL", server.base_url("openai"))
    critic = make_critic("openai:llama-3.1-8b-instruct", domain, CriticMode.V, timeout_s=3.0)
    item = domain.items(CriticMode.V)[5]
    res = critic.evaluate([item])
    assert res.provenance[0].parsed
    assert res.values[0] == pytest.approx(corridor_truth(domain, server.requests[0].user), abs=6e-4)
    assert critic.stats()["cost_known"] == 0.0  # a local server: no price is assumed


def test_unknown_spec_and_override_are_rejected(domain):
    with pytest.raises(ValueError, match="critic spec"):
        make_critic("gpt-4o", domain, CriticMode.V)
    with pytest.raises(TypeError, match="unknown override 'temperature'"):
        make_critic("openai:gpt-4o", domain, CriticMode.V, api_key="k", temperature=0.7)


@pytest.mark.parametrize("provider", PROVIDERS)
@pytest.mark.parametrize("body", [b"<html>gateway says hi</html>", b"{}", b'{"choices": [], "content": []}'])
def test_malformed_response_body_falls_back_without_raising(provider, body, server, domain):
    server.default = Reply(raw_body=body)
    critic = critic_for(provider, server, domain, max_retries=0)
    res = critic.evaluate(domain.items(CriticMode.V)[:2])
    assert np.all(res.values == 0.0) and not any(p.parsed for p in res.provenance)
    assert critic.stats()["invalid"] == 2


def test_llm_items_with_the_same_prompt_are_one_question(server, domain):
    from vias.training.critic import CriticItem
    from vias.training.critic.toy_domain import CorridorState

    critic = critic_for("openai", server, domain)
    res = critic.evaluate([CriticItem(CorridorState(3)), CriticItem(CorridorState(3)), CriticItem(CorridorState(4))])
    assert server.requests[0].user.count("Item ") == 2  # the duplicate was not sent
    assert res.values[0] == res.values[1] and [p.cache_hit for p in res.provenance] == [False, True, False]


@pytest.mark.parametrize("provider", PROVIDERS)
@pytest.mark.parametrize("max_concurrency", [1, 3])
def test_concurrency_is_bounded_by_config(provider, max_concurrency, server, domain):
    server.default = Reply(sleep_s=0.5)  # long enough for requests to overlap if they are allowed to, on a busy machine too
    critic = critic_for(provider, server, domain, CriticMode.Q, batch_size=2, max_concurrency=max_concurrency,
                        timeout_s=5.0)
    items = domain.items(CriticMode.Q)[:12]
    res = critic.evaluate(items)
    assert server.hits == 6 and all(p.parsed for p in res.provenance)
    assert server.max_in_flight == max_concurrency  # reached, never exceeded
    np.testing.assert_allclose(res.values, truths(domain, items, CriticMode.Q), atol=6e-4)


@pytest.mark.parametrize("provider, env", [("openai", "OPENAI_API_KEY"), ("anthropic", "ANTHROPIC_API_KEY"),
                                           ("gemini", "GEMINI_API_KEY"), ("gemini", "GOOGLE_API_KEY")])
def test_key_is_read_from_the_environment(provider, env, server, domain, monkeypatch):
    monkeypatch.setenv(env, "sk-from-env")
    opts = {k: v for k, v in FAST.items() if k != "api_key"}
    critic = make_critic(f"{provider}:{MODELS[provider]}", domain, CriticMode.V, base_url=server.base_url(provider),
                         **opts)
    assert critic.evaluate(domain.items(CriticMode.V)[:1]).provenance[0].parsed
    h = server.requests[0].headers
    # openai: Authorization: Bearer; anthropic 2.x: Authorization: Bearer (older: x-api-key); gemini: x-goog-api-key
    sent = {h.get("authorization"), h.get("x-api-key"), h.get("x-goog-api-key")}
    assert sent & {"Bearer sk-from-env", "sk-from-env"}


def test_a_custom_endpoint_does_not_share_cache_rows_with_the_vendor_api(domain, tmp_path, monkeypatch):
    """A local server that serves a model under the name "gpt-4o" must not answer for api.openai.com."""
    from critic_fakes import FakeLLMServer

    path = tmp_path / "c.sqlite"
    items = domain.items(CriticMode.V)[:4]
    local, other = FakeLLMServer(domain), FakeLLMServer(domain)
    try:
        critic_for("openai", local, domain, cache_path=path).evaluate(items)
        assert local.hits == 1
        again = critic_for("openai", local, domain, cache_path=path)
        again.evaluate(items)
        assert local.hits == 1 and again.stats()["cache_hits"] == 4  # same endpoint: shared
        elsewhere = critic_for("openai", other, domain, cache_path=path)
        elsewhere.evaluate(items)
        assert other.hits == 1 and elsewhere.stats()["cache_hits"] == 0  # another endpoint: asked again
    finally:
        local.close()
        other.close()
    from vias.training.critic import CriticCache

    with CriticCache(path) as cache:
        backends = {r.backend for r in cache.iter_rows()}
    assert backends == {f"openai@{local.base_url('openai')}", f"openai@{other.base_url('openai')}"}


def test_two_processes_asking_one_prompt_at_once_both_use_the_answer_stored_first(server, domain, tmp_path):
    """Two critics on one cache file (two training processes) that both missed the cache for a prompt
    both ask; the row stored first is kept, and the second critic uses that answer too, so the
    runs agree with each other and with any later run from the cache (the last writer used to
    overwrite the row while the first run had used its own answer)."""
    path = tmp_path / "shared.sqlite"
    item = domain.items(CriticMode.V)[2]
    server.script = [Reply(text="1: 0.2"), Reply(text="1: 0.8")]
    first = critic_for("openai", server, domain, cache_path=path)
    second = critic_for("openai", server, domain, cache_path=path)
    real_get = second.cache.get_many
    calls = []

    def missed_once(*a, **kw):  # the second process looked before the first had stored its answer
        calls.append(1)
        return {} if len(calls) == 1 else real_get(*a, **kw)

    second.cache.get_many = missed_once
    assert first.evaluate([item]).values[0] == pytest.approx(0.2)
    res = second.evaluate([item])
    assert server.hits == 2 and res.values[0] == pytest.approx(0.2)  # both paid; one answer is used
    assert res.provenance[0].raw_answer.strip().endswith("0.2")
    assert not res.provenance[0].cache_hit and second.stats()["cache_hits"] == 0  # it was paid for, as in the chooser
    third = critic_for("openai", server, domain, cache_path=path)
    assert third.evaluate([item]).values[0] == pytest.approx(0.2) and server.hits == 2


@pytest.mark.parametrize("provider", PROVIDERS)
def test_an_answer_cut_off_after_every_item_is_kept(provider, server, domain, tmp_path):
    """A cut that falls in a trailer after all n item lines leaves every value whole: the answer is
    used and cached, not thrown away and paid for again on every call."""
    items = domain.items(CriticMode.V)[:2]
    server.script = [Reply(text="1: 0.25\n2: 0.75\nReason: the robot is", cut_off=True)]
    critic = critic_for(provider, server, domain, cache_path=tmp_path / "c.sqlite")
    res = critic.evaluate(items)
    assert [p.parsed for p in res.provenance] == [True, True] and list(res.values) == [0.25, 0.75]
    assert critic.stats()["failed_requests"] == 0 and critic.cache.count() == 2
    # a cut inside the last item's line is not kept: "2: 0" may be "2: 0.75" cut short
    server.script = [Reply(text="1: 0.25\n2: 0", cut_off=True)]
    other = critic.evaluate(domain.items(CriticMode.V)[2:4])
    assert not any(p.parsed for p in other.provenance) and critic.stats()["failed_requests"] == 1


def test_parts_of_cut_off_answers_that_cannot_have_been_cut():
    from vias.training.critic.parsing import complete_batch, complete_choice

    assert complete_batch("1: 0.2\n2: 0.3\nbecause", 2) == "1: 0.2\n2: 0.3"
    assert complete_batch("1: 0.2\n2: 0.3", 2) is None  # the cut may be inside "2: 0.3"
    assert complete_batch("1: 0.2\nnote", 2) is None and complete_batch("0.7 because the", 1) is None
    assert complete_choice("2. East, because the door") == "2. East, because the door"
    assert complete_choice("2 because") and complete_choice("**2** because") == "**2** because"
    for cut in ("1", "12", "2.", "2.5", "action"):
        assert complete_choice(cut) is None, cut


_USAGE = {"openai": {"usage": {"prompt_tokens": 100, "completion_tokens": 0, "total_tokens": 100}},
          "anthropic": {"usage": {"input_tokens": 100, "output_tokens": 0}},
          "gemini": {"usageMetadata": {"promptTokenCount": 100, "totalTokenCount": 100}}}
_OPENAI_HEAD = {"id": "chatcmpl-test", "object": "chat.completion", "created": 0, "model": MODELS["openai"]}
_WITHHELD = [
    ("openai", {**_OPENAI_HEAD, "choices": []}, "no choices"),
    ("openai", {**_OPENAI_HEAD, "choices": [{"index": 0, "message": {"role": "assistant", "content": None},
                                             "finish_reason": "content_filter"}]}, "content filter"),
    ("openai", {**_OPENAI_HEAD, "choices": [{"index": 0, "message": {"role": "assistant", "content": None,
                                                                     "refusal": "I can't help with that."},
                                             "finish_reason": "stop"}]}, "refused"),
    ("anthropic", {"id": "msg_test", "type": "message", "role": "assistant", "model": MODELS["anthropic"],
                   "content": [], "stop_reason": "refusal", "stop_sequence": None}, "refused"),
    ("gemini", {"promptFeedback": {"blockReason": "SAFETY"}}, "blocked"),
    ("gemini", {"candidates": [{"content": {"role": "model", "parts": []}, "finishReason": "SAFETY"}]}, "withheld"),
    ("gemini", {"candidates": []}, "no candidates"),
]


@pytest.mark.parametrize("provider, body, reason", _WITHHELD)
def test_a_response_without_the_models_answer_is_a_failed_request_not_feedback(provider, body, reason, server, domain,
                                                                                 tmp_path):
    """A filtered, refused or blocked response (HTTP 200, no answer of the model's) came back as the
    answer "" and was cached, counted as invalid and shaped on as f = 0. It says nothing about the
    state: it is a failed request, never cached, never feedback, asked again next time."""
    from vias.training.vias_ppo import feedback_mask

    server.script = [Reply(raw_body=json.dumps({**body, **_USAGE[provider]}).encode())]
    critic = critic_for(provider, server, domain, max_retries=0, cache_path=tmp_path / "c.sqlite")
    item = domain.items(CriticMode.V)[4]
    res = critic.evaluate([item])
    prov = res.provenance[0]
    assert not prov.parsed and prov.raw_answer is None and "no answer" in prov.reason and reason in prov.reason
    assert critic.stats()["failed_requests"] == 1 and critic.stats()["tokens_in"] == 100
    assert critic.cache.count() == 0
    for mode in ("fallback", "skip"):
        assert not feedback_mask(res, mode).any()
    again = critic.evaluate([item]).provenance[0]  # the default reply: a whole answer, asked for anew
    assert again.parsed and not again.cache_hit and server.hits == 2


@pytest.mark.parametrize("finish", ["OTHER", "MODEL_ARMOR", "MALFORMED_RESPONSE"])
def test_a_gemini_answer_that_ended_without_text_for_another_reason_is_a_failed_request(finish, server, domain, tmp_path):
    body = {"candidates": [{"content": {"role": "model", "parts": []}, "finishReason": finish}],
            "usageMetadata": {"promptTokenCount": 100, "totalTokenCount": 100}}
    server.script = [Reply(raw_body=json.dumps(body).encode())]
    critic = critic_for("gemini", server, domain, max_retries=0, cache_path=tmp_path / "c.sqlite")
    prov = critic.evaluate(domain.items(CriticMode.V)[:1]).provenance[0]
    assert not prov.parsed and prov.raw_answer is None and finish in prov.reason
    assert critic.cache.count() == 0 and critic.stats()["failed_requests"] == 1


@pytest.mark.parametrize("provider", PROVIDERS)
def test_ctrl_c_sends_no_retry_and_ends_a_backoff_wait(provider, server, domain, monkeypatch):
    """The interpreter joins the critic's pool threads at exit. A Ctrl-C used to end ``evaluate`` at
    once, but a batch that had met a 503 kept its 30 s backoff and sent its retry, and only then
    could the process exit. Now the interrupt reaches the threads too: no retry is sent, and the
    thread waiting out its backoff ends."""
    import threading

    server.script = [Reply(), Reply(status=503)]  # two batches at once: one answered, one busy
    critic = critic_for(provider, server, domain, batch_size=1, max_concurrency=2, max_retries=4,
                        backoff_base_s=30.0, backoff_max_s=30.0)
    before = set(threading.enumerate())
    real_collect, calls = critic._collect, []

    def collect_then_ctrl_c(result, fresh):
        calls.append(1)
        real_collect(result, fresh)
        if len(calls) == 1:
            while server.hits < 2:  # the other batch has been sent: it is in flight or backing off
                time.sleep(0.01)
            raise KeyboardInterrupt

    monkeypatch.setattr(critic, "_collect", collect_then_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        critic.evaluate(domain.items(CriticMode.V)[:2])
    workers = [t for t in set(threading.enumerate()) - before if t.name.startswith("ThreadPoolExecutor")]
    assert workers, "the batches ran on the pool"
    for t in workers:
        t.join(timeout=10.0)  # a 503 answers at once; the backoff before the retry is 15-30 s
    assert not any(t.is_alive() for t in workers)
    assert server.hits == 2  # the 503 was not retried
    assert critic.cache.count() == 1  # the answered batch is kept
