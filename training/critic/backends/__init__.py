"""Real LLM backends behind one small interface, :class:`ChatBackend`.

Each adapter imports its SDK only when constructed, turns the SDK's exceptions into three kinds
(:class:`TransientError`: retry; :class:`RequestFailed`: give up on this request, items fall back;
:class:`BackendConfigError`: stop, the configuration is wrong) and returns the answer text with
token counts. Retrying, batching, caching and parsing live in the critic, not here, and the SDKs'
own retries are switched off so that exactly one policy (ours, bounded and counted) applies.
"""

from __future__ import annotations

import email.utils
import os
import time
from dataclasses import dataclass
from typing import Protocol


class BackendConfigError(RuntimeError):
    """Start-up or configuration problem: missing key or package, rejected key, unknown model."""


class TransientError(Exception):
    """Worth retrying: rate limit, timeout, connection reset, 5xx."""

    def __init__(self, message: str, retry_after_s: float | None = None):
        super().__init__(message)
        self.retry_after_s = retry_after_s


class RequestFailed(Exception):
    """Not worth retrying (e.g. 400 Bad Request); the request's items get the fallback. Tokens the
    request was billed for anyway (an answer cut off before any text) are counted from
    ``tokens_in`` / ``tokens_out``."""

    def __init__(self, message: str, tokens_in: int = 0, tokens_out: int = 0, partial_text: str | None = None):
        super().__init__(message)
        self.tokens_in, self.tokens_out = int(tokens_in), int(tokens_out)
        self.partial_text = partial_text  # an answer cut off at the token limit: the text that came


@dataclass(frozen=True)
class Completion:
    text: str
    tokens_in: int = 0
    tokens_out: int = 0
    extra_calls: int = 0  # HTTP requests beyond the one this attempt stands for (a resend), for the stats
    default_sampling: bool = False  # sent without temperature 0 (a model that refuses it): cached apart


def withheld(why: str, tokens_in: int = 0, tokens_out: int = 0) -> RequestFailed:
    """The failure for a response that came back without the model's answer: no choices or
    candidates, a content filter, a blocked prompt, a refusal. It says nothing about the state, so
    it is a failed request (never cached, never feedback), not a non-numeric answer."""
    return RequestFailed(f"the backend returned no answer: {why}", tokens_in, tokens_out)


def cut_off(text: str, limit: int, tokens_in: int, tokens_out: int) -> RequestFailed:
    """The failure for an answer the backend stopped at the token limit: a cut-off "1: 0" of "1: 0.65"
    would parse as 0, and a cut-off answer is no answer, never cached or used as feedback."""
    shown = text if len(text) <= 40 else text[:40] + "..."
    return RequestFailed(f"the answer was cut off at the token limit ({limit}) after {shown!r}", tokens_in, tokens_out,
                         partial_text=text)


class ChatBackend(Protocol):
    provider: str  # "openai", "anthropic", "gemini"
    model: str

    def complete(self, system: str, user: str, *, max_tokens: int) -> Completion: ...


@dataclass(frozen=True)
class BackendOptions:
    api_key: str | None = None
    base_url: str | None = None
    timeout_s: float = 60.0


def require_package(spec: str, module: str, pip_name: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise BackendConfigError(
            f"critic backend {spec!r} needs the Python package {pip_name!r}, which is not importable "
            f"({exc}). Install it with: pip install 'vias[llm]'  (or: pip install {pip_name})"
        ) from exc


def resolve_key(spec: str, explicit: str | None, env_names: tuple[str, ...]) -> str:
    if explicit:
        return explicit
    for name in env_names:
        value = os.environ.get(name, "").strip()
        if value:
            return value
    names = " or ".join(env_names)
    raise BackendConfigError(
        f"critic backend {spec!r} needs an API key: set {names} (or pass api_key=... to make_critic). "
        "Without a key use a simulated critic, e.g. spec 'sim-noisy'."
    )


def parse_retry_after(headers) -> float | None:
    """Seconds from a Retry-After (or retry-after-ms) header, if any."""
    if headers is None:
        return None
    try:
        ms = headers.get("retry-after-ms")
        if ms is not None:
            return max(0.0, float(ms) / 1000.0)
        value = headers.get("retry-after")
    except Exception:  # noqa: BLE001 - headers objects differ between SDKs; a bad one means "no hint"
        return None
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
        return max(0.0, when.timestamp() - time.time())
    except (TypeError, ValueError):
        return None


# Errors that no retry or later request can fix, whatever status they come with: Gemini rejects a
# bad key with HTTP 400 (INVALID_ARGUMENT, reason API_KEY_INVALID), not 401; OpenAI reports an
# exhausted quota as HTTP 429 with code "insufficient_quota", not as a rate limit to wait out.
CONFIG_ERROR_MARKERS = {
    "API_KEY_INVALID": "the backend rejected the API key",
    "API key not valid": "the backend rejected the API key",
    "insufficient_quota": "the account has no quota left",
}


def classify_status(status: int | None, message: str, headers=None, retry_after_s: float | None = None) -> Exception:
    """The exception kind for an HTTP error status (``retry_after_s``: a wait the error body asked for)."""
    for marker, what in CONFIG_ERROR_MARKERS.items():
        if marker in message:
            return BackendConfigError(f"{what} (HTTP {status}): {message}")
    if status in (401, 403):
        return BackendConfigError(f"the backend rejected the credentials (HTTP {status}): {message}")
    if status == 404:
        return BackendConfigError(f"the backend does not know this model or endpoint (HTTP 404): {message}")
    if status in (408, 409, 429) or (status is not None and status >= 500):
        hint = parse_retry_after(headers)
        return TransientError(f"HTTP {status}: {message}", hint if hint is not None else retry_after_s)
    return RequestFailed(f"HTTP {status}: {message}")


def make_backend(provider: str, model: str, options: BackendOptions) -> ChatBackend:
    spec = f"{provider}:{model}"
    if provider == "openai":
        from vias.training.critic.backends.openai_backend import OpenAIBackend

        return OpenAIBackend(spec, model, options)
    if provider == "anthropic":
        from vias.training.critic.backends.anthropic_backend import AnthropicBackend

        return AnthropicBackend(spec, model, options)
    if provider == "gemini":
        from vias.training.critic.backends.gemini_backend import GeminiBackend

        return GeminiBackend(spec, model, options)
    raise ValueError(f"unknown critic provider {provider!r}")
