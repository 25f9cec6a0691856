"""Building critics and action choosers from a spec string such as "sim-noisy" or "openai:gpt-4o"."""

from __future__ import annotations

import logging
import os
from typing import Any

from vias.training.critic.accounting import CriticStats, price_for
from vias.training.critic.backends import BackendOptions, make_backend
from vias.training.critic.base import CriticDomain, CriticMode
from vias.training.critic.cache import CriticCache
from vias.training.critic.critic import (
    LLMActionChooser,
    LLMAnswerer,
    PromptCritic,
    SimulatedActionChooser,
    SimulatedAnswerer,
)
from vias.training.critic.noise import NOISE_FIELDS, PRESETS, NoiseModel
from vias.training.critic.retry import RetryPolicy

log = logging.getLogger("vias.training.critic")

PROVIDERS = ("openai", "anthropic", "gemini")
LLM_OVERRIDES = ("api_key", "base_url", "timeout_s", "max_retries", "backoff_base_s", "backoff_max_s",
                 "price_per_mtok_usd")
SPEC_HELP = (
    "critic spec must be one of: " + ", ".join(PRESETS) + ", 'simulated' (with noise overrides "
    + ", ".join(NOISE_FIELDS) + "), 'openai:<model>', 'anthropic:<model>', 'gemini:<model>'"
)


def is_simulated_spec(spec: str) -> bool:
    """Whether ``spec`` names a SIMULATED critic (a preset, or ``simulated`` with noise overrides)."""
    return spec in PRESETS or spec == "simulated"


def _simulated_setup(spec: str, overrides: dict[str, Any]) -> tuple[NoiseModel, str]:
    unknown = sorted(set(overrides) - set(NOISE_FIELDS))
    if unknown:
        raise TypeError(f"simulated critic {spec!r}: unknown override {unknown[0]!r}; noise fields are {NOISE_FIELDS}")
    if spec == "simulated":
        noise = NoiseModel(**overrides)
        return noise, f"simulated:custom({noise.describe()})"
    base = PRESETS[spec]
    if not overrides:
        return base, f"simulated:{spec}"
    noise = NoiseModel(**{**{f: getattr(base, f) for f in NOISE_FIELDS}, **overrides})
    changed = ",".join(f"{k}={overrides[k]:g}" for k in sorted(overrides))
    return noise, f"simulated:{spec}({changed})"


def _announce_simulated(name: str, what: str, domain: CriticDomain, mode: CriticMode | None, seed: int) -> None:
    log.info("%s %s%s, domain %s, seed %d: SIMULATED, answers from privileged simulator state through a noise "
             "model; it is not an LLM", what, name, "" if mode is None else f" ({mode.value} mode)", domain.name, seed)


def _llm_setup(spec: str, overrides: dict[str, Any]):
    provider, _, model = spec.partition(":")
    if provider not in PROVIDERS or not model:
        raise ValueError(f"unknown critic spec {spec!r}; {SPEC_HELP}")
    unknown = sorted(set(overrides) - set(LLM_OVERRIDES))
    if unknown:
        raise TypeError(f"critic {spec!r}: unknown override {unknown[0]!r}; accepted: {LLM_OVERRIDES}")
    options = BackendOptions(
        api_key=overrides.get("api_key"),
        base_url=overrides.get("base_url"),
        timeout_s=float(overrides.get("timeout_s", 60.0)),
    )
    policy = RetryPolicy(
        max_retries=int(overrides.get("max_retries", RetryPolicy.max_retries)),
        backoff_base_s=float(overrides.get("backoff_base_s", RetryPolicy.backoff_base_s)),
        backoff_max_s=float(overrides.get("backoff_max_s", RetryPolicy.backoff_max_s)),
    )
    backend = make_backend(provider, model, options)
    price = overrides.get("price_per_mtok_usd")
    if price is None:
        # A custom endpoint (local vLLM, Ollama...) costs nothing per token as far as we can tell.
        custom = getattr(backend, "endpoint", None)  # base_url, or the SDK's own environment variable
        price = None if custom else price_for(model)
    stats = CriticStats(backend=spec, price_per_mtok_usd=None if price is None else tuple(price))
    return backend, policy, stats


def make_critic(
    spec: str,
    domain: CriticDomain,
    mode: CriticMode,
    *,
    seed: int = 0,
    cache_path: str | os.PathLike | None = None,
    batch_size: int = 16,
    max_concurrency: int = 4,
    **overrides: Any,
) -> PromptCritic:
    """A :class:`~vias.training.critic.base.Critic` for ``spec``.

    ``cache_path=None`` keeps an in-memory cache for this critic object only; pass a file path
    to share answers across runs and processes. Overrides: noise fields for simulated specs
    (``sigma``, ``bias``, ``quant_step``, ``invalid_rate``, ``confusion_rate``); for real backends
    ``api_key``, ``base_url``, ``timeout_s``, ``max_retries``, ``backoff_base_s``,
    ``backoff_max_s``, ``price_per_mtok_usd=(in, out)``.
    """
    mode = CriticMode(mode)
    if is_simulated_spec(spec):
        noise, name = _simulated_setup(spec, overrides)
        stats = CriticStats(backend=name, price_per_mtok_usd=(0.0, 0.0))
        answerer = SimulatedAnswerer(domain, mode, noise, seed, name, stats)
        model = f"simulated({noise.describe()})"
        _announce_simulated(name, "critic", domain, mode, seed)
    else:
        backend, policy, stats = _llm_setup(spec, overrides)
        name, model = spec, backend.model
        answerer = LLMAnswerer(backend, policy, stats, seed)
        log.info("critic %s (%s mode, domain %s): a real LLM backend; paid queries are cached at %s",
                 name, mode.value, domain.name, cache_path or "memory only")
    return PromptCritic(domain, mode, answerer, backend_name=name, model=model, cache=CriticCache(cache_path),
                        stats=stats, batch_size=batch_size, max_concurrency=max_concurrency)


def make_action_chooser(
    spec: str,
    domain: CriticDomain,
    *,
    seed: int = 0,
    cache_path: str | os.PathLike | None = None,
    **overrides: Any,
) -> SimulatedActionChooser | LLMActionChooser:
    """An :class:`~vias.training.critic.base.ActionChooser` (LLM as policy) for ``spec``."""
    if is_simulated_spec(spec):
        noise, name = _simulated_setup(spec, overrides)
        stats = CriticStats(backend=name, price_per_mtok_usd=(0.0, 0.0))
        _announce_simulated(name, "action chooser", domain, None, seed)
        return SimulatedActionChooser(domain, noise, seed, name, backend_name=name,
                                      model=f"simulated({noise.describe()})", cache=CriticCache(cache_path),
                                      stats=stats)
    backend, policy, stats = _llm_setup(spec, overrides)
    answerer = LLMAnswerer(backend, policy, stats, seed)
    return LLMActionChooser(domain, answerer, backend_name=spec, model=backend.model,
                            cache=CriticCache(cache_path), stats=stats)
