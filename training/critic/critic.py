"""The critic pipeline shared by every backend: render, look up, batch, ask, parse, cache, count.

Only the "ask" step differs between backends. :class:`SimulatedAnswerer` answers from the
domain's privileged value through the noise model; :class:`LLMAnswerer` sends the request to a
real service with bounded retries. Both hand back raw text, which goes through the same parser
and the same fallback, so a simulated run exercises exactly the code path a paid run uses.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import random
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from vias.training.critic.accounting import CriticStats
from vias.training.critic.backends import BackendConfigError, ChatBackend, Completion, RequestFailed
from vias.training.critic.base import (
    FALLBACK_VALUE,
    ConfusableDomain,
    CriticDomain,
    CriticItem,
    CriticMode,
    CriticResult,
    Provenance,
)
from vias.training.critic.cache import CHOICE_SUFFIX, CacheRow, CriticCache
from vias.training.critic.noise import NoiseModel, draw, format_answer, item_rng, noisy_value
from vias.training.critic.parsing import ParsedValue, complete_batch, complete_choice, parse_batch, parse_choice
from vias.training.critic.prompts import ChoicePromptBuilder, PromptBuilder
from vias.training.critic.retry import RetriesExhausted, RetriesStopped, RetryPolicy, call_with_retries
from vias.training.critic.templates import TEMPLATE_VERSION

log = logging.getLogger(__name__)

CHOICE_TEMPLATE_VERSION = f"{TEMPLATE_VERSION}{CHOICE_SUFFIX}"
FALLBACK_INDEX = 0


@dataclass(frozen=True)
class BatchAnswer:
    text: str | None  # None: no complete answer arrived (request failed after retries)
    tokens_in: int = 0
    tokens_out: int = 0
    latency_s: float = 0.0
    failure: str = ""
    default_sampling: bool = False  # answered without temperature 0: cached under its own model key


# The cache's model column for answers a backend gave without temperature 0 (an Anthropic model that
# refuses the parameter): they are kept apart from temperature-0 answers of the same model, and read
# back only by a backend that itself no longer sends temperature 0.
DEFAULT_SAMPLING_SUFFIX = " [default sampling]"


class Answerer(Protocol):
    cache_backend: str  # the cache key's "backend" column
    cache_model: str  # the cache key's "model" column
    concurrent: bool  # worth running batches in parallel threads

    def cache_key(self, item: CriticItem, prompt: str) -> str:
        """The text the cache and the in-call de-duplication are keyed by (hashed in the cache)."""
        ...

    def row_model(self, ans: BatchAnswer) -> str:
        """The cache's model column for this answer (``cache_model``, or how the answer was sampled)."""
        ...

    def adopt_cached_sampling(self, cache: CriticCache) -> None:
        """Adjust to what ``cache`` says about the backend (before any lookup); a no-op if nothing to learn."""
        ...

    def answer(self, items: Sequence[CriticItem], system: str, user: str, prompts: Sequence[str],
               stop: threading.Event | None = None) -> BatchAnswer:
        """One batch's answer. ``stop``: once set (the caller was interrupted), send nothing more."""
        ...


class SimulatedAnswerer:
    """Answers like an LLM would, from privileged simulator state plus seeded noise. Not an LLM."""

    cache_backend = "simulated"
    concurrent = False

    def __init__(self, domain: CriticDomain, mode: CriticMode, noise: NoiseModel, seed: int, label: str,
                 stats: CriticStats | None = None):
        self.domain, self.mode, self.noise, self.seed, self.label = domain, CriticMode(mode), noise, int(seed), label
        self.stats = stats
        # The seed is part of the key: two seeds give two different noisy critics.
        self.cache_model = f"{label}|{noise.describe()}|seed={self.seed}"

    def cache_key(self, item: CriticItem, prompt: str) -> str:
        # An LLM sees only the prompt, so equal prompts are one question. The simulator sees the
        # state: two states that read the same (a coarse description) have different privileged
        # values, and must not share an answer, or a value would depend on which came first.
        values = [self.domain.privileged_value(item, self.mode)]
        if self.noise.confusion_rate > 0 and isinstance(self.domain, ConfusableDomain):
            values += [self.domain.privileged_value(v, self.mode) for v in self.domain.confusable_variants(item)]
        return prompt + "\n[simulator: privileged " + ",".join(f"{float(v)!r}" for v in values) + "]"

    def item_answer(self, item: CriticItem, prompt: str) -> str:
        """The text answer for one item; a pure function of (seed, label, prompt, item)."""
        d = draw(self.noise, item_rng(self.seed, self.label, prompt))
        target = item
        if d.confused and isinstance(self.domain, ConfusableDomain):
            variants = list(self.domain.confusable_variants(item))
            if variants:
                target = variants[min(len(variants) - 1, int(d.variant_u * len(variants)))]
        base = float(self.domain.privileged_value(target, self.mode))
        return format_answer(self.noise, noisy_value(self.noise, base, d), d)

    def row_model(self, ans: BatchAnswer) -> str:
        return self.cache_model

    def adopt_cached_sampling(self, cache: CriticCache) -> None:
        pass  # a simulated answer has no sampling to adjust

    def answer(self, items, system, user, prompts, stop=None) -> BatchAnswer:
        lines = [f"{i + 1}: {self.item_answer(item, p)}" for i, (item, p) in enumerate(zip(items, prompts))]
        if self.stats is not None:
            self.stats.add(backend_calls=1)  # one simulated "request" per batch, as a real backend would see
        return BatchAnswer("\n".join(lines))


class LLMAnswerer:
    """Sends one batched request to a real backend, with the bounded retry policy."""

    concurrent = True

    # If this many requests in a row fail before any has succeeded, the backend is taken to be
    # misconfigured (a model that refuses temperature 0, an error not recognised as a rejected key)
    # and the run stops, instead of training on nothing but fallback values.
    FAIL_FAST_AFTER = 8

    def __init__(self, backend: ChatBackend, policy: RetryPolicy, stats: CriticStats, seed: int,
                 max_tokens_base: int = 24, max_tokens_per_item: int = 12):
        self.backend, self.policy, self.stats, self.seed = backend, policy, stats, int(seed)
        self._lock = threading.Lock()
        self._any_success = False
        self._failures_before_success = 0
        # A custom endpoint (a local vLLM / Ollama server, a proxy) is another backend for the
        # cache: a local model served under the name "gpt-4o" must not answer for the real one.
        endpoint = getattr(backend, "endpoint", None)
        self.cache_backend = backend.provider if not endpoint else f"{backend.provider}@{endpoint.rstrip('/')}"
        self.max_tokens_base, self.max_tokens_per_item = max_tokens_base, max_tokens_per_item

    def cache_key(self, item: CriticItem, prompt: str) -> str:
        return prompt

    @property
    def cache_model(self) -> str:
        """The model column to look answers up under: that of temperature-0 answers, or, once the
        backend has stopped sending temperature 0, that of its default-sampling answers."""
        return self.backend.model + ("" if getattr(self.backend, "sends_temperature", True) else DEFAULT_SAMPLING_SUFFIX)

    def row_model(self, ans: BatchAnswer) -> str:
        """The model column an answer is stored under: how *it* was sampled."""
        return self.backend.model + (DEFAULT_SAMPLING_SUFFIX if ans.default_sampling else "")

    def adopt_cached_sampling(self, cache) -> None:
        """A cache that already holds this model's default-sampling answers says the model refuses
        temperature 0: stop sending it from the start, so a warm rerun reads those answers back
        instead of paying for its first call again (each lookup would miss the temperature-0 key)."""
        if getattr(self.backend, "sends_temperature", False) and cache.has_model(
                self.cache_backend, self.backend.model + DEFAULT_SAMPLING_SUFFIX):
            self.backend.sends_temperature = False
            log.warning("critic %s:%s: the cache holds answers this model gave without temperature 0 (it refused "
                        "the parameter before); sending no sampling parameter from the start",
                        self.backend.provider, self.backend.model)

    def ask(self, system: str, user: str, *, max_tokens: int, jitter_key: str,
            salvage: Callable[[str], str | None] | None = None, stop: threading.Event | None = None) -> BatchAnswer:
        """One request. ``salvage``: given the text of an answer cut off at the token limit, the part
        of it that is whole (used as the answer), or None (the request failed). ``stop``: once set,
        no attempt or retry is sent (the request fails, quietly: the caller is stopping)."""
        # Jitter is seeded per request so that test timings and retry counts are reproducible.
        rng = random.Random(hashlib.sha256(f"{self.seed}:{jitter_key}".encode()).digest())

        def on_attempt(k: int) -> None:
            self.stats.add(backend_calls=1, retries=1 if k else 0)

        def attempt() -> Completion:
            try:
                c = self.backend.complete(system, user, max_tokens=max_tokens)
            except Exception as exc:
                self.stats.add(backend_calls=getattr(exc, "extra_calls", 0))  # e.g. a refused request resent
                raise
            self.stats.add(backend_calls=c.extra_calls)
            return c

        t0 = time.perf_counter()
        try:
            c = call_with_retries(attempt, self.policy, rng, on_attempt=on_attempt, stop=stop)
        except RetriesStopped as exc:  # Ctrl-C: nobody waits for this answer any more
            return BatchAnswer(None, latency_s=time.perf_counter() - t0, failure=f"request not sent: {exc}")
        except (RetriesExhausted, RequestFailed) as exc:
            dt = time.perf_counter() - t0
            partial = getattr(exc, "partial_text", None)
            if partial is not None and salvage is not None and (whole := salvage(partial)) is not None:
                with self._lock:
                    self._any_success = True
                self.stats.add(tokens_in=exc.tokens_in, tokens_out=exc.tokens_out, latency_s=dt)
                return BatchAnswer(whole, exc.tokens_in, exc.tokens_out, dt, default_sampling=getattr(exc, "default_sampling", False))
            self.stats.add(failed_requests=1, latency_s=dt, tokens_in=getattr(exc, "tokens_in", 0),
                           tokens_out=getattr(exc, "tokens_out", 0))
            with self._lock:
                if not self._any_success:
                    self._failures_before_success += 1
                first_n = 0 if self._any_success else self._failures_before_success
            if first_n >= self.FAIL_FAST_AFTER:
                raise BackendConfigError(
                    f"critic {self.backend.provider}:{self.backend.model}: the first {first_n} requests all failed "
                    f"and none succeeded, so the configuration looks wrong (last: {exc})") from exc
            # Visible, not fatal: the items fall back and training goes on; the count is in stats().
            log.warning("critic %s:%s request failed, its items get the fallback: %s",
                        self.backend.provider, self.backend.model, exc)
            return BatchAnswer(None, latency_s=dt, failure=f"request failed: {exc}")
        dt = time.perf_counter() - t0
        with self._lock:
            self._any_success = True
        self.stats.add(tokens_in=c.tokens_in, tokens_out=c.tokens_out, latency_s=dt)
        return BatchAnswer(c.text, c.tokens_in, c.tokens_out, dt, default_sampling=c.default_sampling)

    def answer(self, items, system, user, prompts, stop=None) -> BatchAnswer:
        max_tokens = self.max_tokens_base + self.max_tokens_per_item * len(items)
        return self.ask(system, user, max_tokens=max_tokens, jitter_key=prompts[0],
                        salvage=lambda text: complete_batch(text, len(items)), stop=stop)


def _split(total: int, n: int) -> list[int]:
    """Share a batch's token count between its items (for per-item provenance and cache rows)."""
    q, r = divmod(int(total), n)
    return [q + (1 if i < r else 0) for i in range(n)]


class _Accounted:
    """Accounting and cache lifetime shared by critics and action choosers (``_stats``, ``cache``)."""

    _stats: CriticStats
    cache: CriticCache

    def stats(self) -> dict[str, float]:
        return self._stats.as_dict()

    @property
    def counters(self) -> CriticStats:
        return self._stats

    def summary_table(self) -> str:
        return self._stats.summary_table()

    def close(self) -> None:
        self.cache.close()


class PromptCritic(_Accounted):
    """A :class:`~vias.training.critic.base.Critic` built from a prompt builder, a cache and an answerer."""

    def __init__(self, domain: CriticDomain, mode: CriticMode, answerer: Answerer, *, backend_name: str,
                 model: str, cache: CriticCache, stats: CriticStats, batch_size: int = 16, max_concurrency: int = 4):
        if batch_size < 1 or max_concurrency < 1:
            raise ValueError("batch_size and max_concurrency must be >= 1")
        self.mode = CriticMode(mode)
        self.backend_name = backend_name
        self.model = model
        self.domain = domain
        self.prompts = PromptBuilder(domain, self.mode)
        self.prompts.system  # noqa: B018 - render once now: a bad domain or template fails at start-up
        self.answerer = answerer
        self.cache = cache
        answerer.adopt_cached_sampling(cache)
        self._stats = stats
        self.batch_size = int(batch_size)
        self.max_concurrency = int(max_concurrency)

    def _provenance(self, prompt: str, raw: str | None, parsed: ParsedValue | None, *, cache_hit: bool,
                    latency_s: float = 0.0, tokens_in: int = 0, tokens_out: int = 0, reason: str = "") -> Provenance:
        ok = parsed is not None and parsed.ok
        return Provenance(
            prompt=prompt, raw_answer=raw, value=float(parsed.value) if ok else FALLBACK_VALUE, parsed=ok,
            cache_hit=cache_hit, backend=self.backend_name, model=self.model, template_version=TEMPLATE_VERSION,
            latency_s=latency_s, tokens_in=tokens_in, tokens_out=tokens_out,
            reason="" if ok else (reason or (parsed.reason if parsed else "no answer")),
        )

    def _from_row(self, row: CacheRow, prompt: str) -> Provenance:
        parsed = ParsedValue(row.value, row.reason, row.raw_answer)
        return self._provenance(prompt, row.raw_answer, parsed, cache_hit=True, tokens_in=row.tokens_in,
                                tokens_out=row.tokens_out, reason=row.reason)

    def _run_batch(self, batch: list[tuple[str, str, CriticItem]],
                   stop: threading.Event | None = None) -> tuple[dict[str, Provenance], list[CacheRow]]:
        keys = [k for k, _, _ in batch]
        prompts = [p for _, p, _ in batch]
        items = [it for _, _, it in batch]
        ans = self.answerer.answer(items, self.prompts.system, self.prompts.user(items), prompts, stop=stop)
        n = len(batch)
        if ans.text is None:  # transport failure: every item falls back, nothing is cached
            return {k: self._provenance(p, None, None, cache_hit=False, latency_s=ans.latency_s / n,
                                        reason=ans.failure) for k, p in zip(keys, prompts)}, []
        parsed = parse_batch(ans.text, n)
        t_in, t_out = _split(ans.tokens_in, n), _split(ans.tokens_out, n)
        provs = {k: self._provenance(p, pv.raw, pv, cache_hit=False, latency_s=ans.latency_s / n, tokens_in=ti,
                                     tokens_out=to) for k, p, pv, ti, to in zip(keys, prompts, parsed, t_in, t_out)}
        wrong_count = n > 0 and all(not pv.ok and pv.reason.startswith("wrong item count") for pv in parsed)
        rows = [] if wrong_count else [
            CacheRow.make(self.answerer.cache_backend, self.answerer.row_model(ans), TEMPLATE_VERSION, k, pv.raw,
                          pv.value, pv.reason, ti, to)
            for k, pv, ti, to in zip(keys, parsed, t_in, t_out)
        ]
        return provs, rows

    def evaluate(self, items: Sequence[CriticItem]) -> CriticResult:
        items = list(items)
        prompts = [self.prompts.item_prompt(it) for it in items]
        keys = [self.answerer.cache_key(it, p) for it, p in zip(items, prompts)]
        first: dict[str, tuple[str, CriticItem]] = {}
        for k, p, it in zip(keys, prompts, items):
            first.setdefault(k, (p, it))
        rows = self.cache.get_many(self.answerer.cache_backend, self.answerer.cache_model, TEMPLATE_VERSION, first)
        known = {k: self._from_row(row, first[k][0]) for k, row in rows.items()}
        pending = [(k, p, it) for k, (p, it) in first.items() if k not in known]
        batches = [pending[i : i + self.batch_size] for i in range(0, len(pending), self.batch_size)]
        fresh: dict[str, Provenance] = {}
        if len(batches) > 1 and self.answerer.concurrent and self.max_concurrency > 1:
            self._run_concurrently(batches, fresh)
        else:
            for b in batches:
                self._collect(self._run_batch(b), fresh)
        # Items answered without a new request (cache, or a duplicate within this call) are hits; a
        # duplicate of an item whose request failed shares that failure, and no answer is no hit.
        provs, seen = [], set()
        for k in keys:
            if k in fresh and (k not in seen or fresh[k].raw_answer is None):
                provs.append(fresh[k])
            else:
                src = fresh.get(k) or known[k]
                provs.append(src if src.cache_hit else _as_hit(src))
            seen.add(k)
        self._stats.add(queries=len(items), cache_hits=sum(pr.cache_hit for pr in provs),
                        invalid=sum(not pr.parsed for pr in provs))
        return CriticResult(np.array([pr.value for pr in provs], dtype=np.float32), provs)

    def _run_concurrently(self, batches: list[list[tuple[str, str, CriticItem]]], fresh: dict[str, Provenance]) -> None:
        """Run the batches on a thread pool. If one of them raises (a rejected key, a cache error) or
        the caller is interrupted, the batches not yet started are cancelled, never sent, and the
        answers of those already finished are still cached before the error goes on: nothing that
        was paid for is thrown away. On an interrupt the batches in flight also send no retry, and
        one waiting out a retry's backoff stops waiting: the interpreter joins the pool's threads at
        exit, so without that a Ctrl-C kept the process alive through every retry and backoff."""
        pool = ThreadPoolExecutor(max_workers=min(self.max_concurrency, len(batches)))
        stop = threading.Event()
        futures = [pool.submit(self._run_batch, b, stop) for b in batches]
        collected: set[int] = set()
        try:
            for fut in as_completed(futures):
                collected.add(id(fut))
                self._collect(fut.result(), fresh)
        except BaseException as exc:
            if isinstance(exc, KeyboardInterrupt):
                stop.set()
            # The batches not started are cancelled. On an error the ones in flight are waited for and
            # cached; on Ctrl-C they are not waited for (a request can take its timeout and retries,
            # minutes), so only those already finished are cached.
            pool.shutdown(wait=not isinstance(exc, KeyboardInterrupt), cancel_futures=True)
            for fut in futures:
                if id(fut) not in collected and fut.done() and not fut.cancelled() and fut.exception() is None:
                    try:
                        self._collect(fut.result(), fresh)
                    except Exception as exc:  # noqa: BLE001 - the first error is the one to raise
                        log.warning("critic: could not cache a finished batch while stopping: %s", exc)
            raise
        pool.shutdown(wait=True)

    def _collect(self, result: tuple[dict[str, Provenance], list[CacheRow]], fresh: dict[str, Provenance]) -> None:
        provs, rows = result
        if rows and (kept := self.cache.put_many(rows)):
            # another process sharing the cache file stored an answer to these prompts first (both
            # asked at once): use the stored answer, as every later run from this cache will
            stored = self.cache.get_many(self.answerer.cache_backend, rows[0].model, TEMPLATE_VERSION, kept)
            for key, row in stored.items():  # this request was paid for: not a cache hit
                provs[key] = dataclasses.replace(self._from_row(row, provs[key].prompt), cache_hit=False,
                                                 latency_s=provs[key].latency_s)
        fresh.update(provs)


def _as_hit(p: Provenance) -> Provenance:
    from dataclasses import replace

    return replace(p, cache_hit=True, latency_s=0.0)


# --- LLM as policy ---------------------------------------------------------------------------


class _ChooserBase(_Accounted):
    def __init__(self, domain: CriticDomain, keys: Answerer, *, backend_name: str, model: str, cache: CriticCache,
                 stats: CriticStats):
        self.domain = domain
        self.backend_name = backend_name
        self.model = model
        self.prompts = ChoicePromptBuilder(domain)
        self.prompts.system  # noqa: B018 - fail at start-up on a bad domain or template
        self.cache = cache
        self._stats = stats
        self._keys = keys  # the answerer whose cache key columns (backend, model) the choices are stored under
        keys.adopt_cached_sampling(cache)

    def _cache_key(self) -> tuple[str, str, str]:
        """(backend, model, template version) to look an answer up under."""
        return self._keys.cache_backend, self._keys.cache_model, CHOICE_TEMPLATE_VERSION

    def _ask(self, observation: Any, candidates: Sequence[Any], prompt: str) -> BatchAnswer:
        raise NotImplementedError

    def _key(self, observation: Any, candidates: Sequence[Any], prompt: str) -> str:
        return prompt

    def choose(self, observation: Any, candidate_actions: Sequence[Any]) -> tuple[int, Provenance]:
        candidates = list(candidate_actions)
        if not candidates:
            raise ValueError("choose() needs at least one candidate action")
        prompt = self.prompts.prompt(observation, candidates)
        key = self._key(observation, candidates, prompt)
        backend, model, version = self._cache_key()
        row = self.cache.get_many(backend, model, version, [key]).get(key)
        if row is not None:
            index = int(row.value) if row.parsed and row.value is not None else FALLBACK_INDEX
            prov = Provenance(prompt, row.raw_answer, float(index), row.parsed, True, self.backend_name, self.model,
                              version, 0.0, row.tokens_in, row.tokens_out, row.reason)
        else:
            ans = self._ask(observation, candidates, prompt)
            if ans.text is None:
                index, ok, reason = FALLBACK_INDEX, False, ans.failure
            else:
                pc = parse_choice(ans.text, len(candidates))
                index, ok, reason = (pc.index, True, "") if pc.index is not None else (FALLBACK_INDEX, False, pc.reason)
                model = self._keys.row_model(ans)
                if self.cache.put_many([CacheRow.make(backend, model, version, key, ans.text,
                                                      float(index) if ok else None, reason, ans.tokens_in, ans.tokens_out)]):
                    # stored first by another process asking at the same time: its answer is the one kept
                    row = self.cache.get_many(backend, model, version, [key])[key]
                    index = int(row.value) if row.parsed and row.value is not None else FALLBACK_INDEX
                    ans, ok, reason = BatchAnswer(row.raw_answer, row.tokens_in, row.tokens_out, ans.latency_s), row.parsed, row.reason
            prov = Provenance(prompt, ans.text, float(index), ok, False, self.backend_name, self.model, version,
                              ans.latency_s, ans.tokens_in, ans.tokens_out, reason)
        self._stats.add(queries=1, cache_hits=int(prov.cache_hit), invalid=int(not prov.parsed))
        return index, prov


class LLMActionChooser(_ChooserBase):
    def __init__(self, domain: CriticDomain, answerer: LLMAnswerer, **kw: Any):
        super().__init__(domain, answerer, **kw)
        self.answerer = answerer

    def _ask(self, observation, candidates, prompt) -> BatchAnswer:
        return self.answerer.ask(self.prompts.system, self.prompts.user(observation, candidates),
                                 max_tokens=16, jitter_key=prompt, salvage=complete_choice)


class SimulatedActionChooser(_ChooserBase):
    """Picks the argmax of the simulated Q critic's noisy answers (same seed, same noise, same values)."""

    def __init__(self, domain: CriticDomain, noise: NoiseModel, seed: int, label: str, **kw: Any):
        self.q_answerer = SimulatedAnswerer(domain, CriticMode.Q, noise, seed, label)
        super().__init__(domain, self.q_answerer, **kw)
        self.q_prompts = PromptBuilder(domain, CriticMode.Q)
        self.noise, self.seed, self.label = noise, int(seed), label

    def candidate_values(self, observation: Any, candidates: Sequence[Any]) -> list[float]:
        """The noisy Q value the simulated critic reports for each candidate (fallback if invalid)."""
        out = []
        for a in candidates:
            item = CriticItem(observation, a)
            parsed = parse_batch(self.q_answerer.item_answer(item, self.q_prompts.item_prompt(item)), 1)[0]
            out.append(parsed.value if parsed.ok else FALLBACK_VALUE)
        return out

    def _key(self, observation, candidates, prompt) -> str:
        # As for the simulated critic: states that read alike but differ must not share a choice.
        keys = [self.q_answerer.cache_key(CriticItem(observation, a), "") for a in candidates]
        return prompt + "".join(keys)

    def _ask(self, observation, candidates, prompt) -> BatchAnswer:
        values = self.candidate_values(observation, candidates)
        best = int(np.argmax(values))  # first maximum on ties
        self._stats.add(backend_calls=1)
        u = item_rng(self.seed, f"{self.label}+choose", prompt).random(2)
        if u[0] < self.noise.invalid_rate:
            from vias.training.critic.noise import INVALID_ANSWERS

            return BatchAnswer(INVALID_ANSWERS[int(u[1] * len(INVALID_ANSWERS))])
        return BatchAnswer(str(best + 1))


__all__ = [
    "LLMActionChooser", "LLMAnswerer", "PromptCritic", "SimulatedActionChooser",
    "SimulatedAnswerer",
]
