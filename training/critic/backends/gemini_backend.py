"""Google Gemini via google-genai (the Gemini Developer API, generateContent)."""

from __future__ import annotations

import os

from vias.training.critic.backends import (
    BackendOptions,
    Completion,
    RequestFailed,
    TransientError,
    classify_status,
    cut_off,
    withheld,
    require_package,
    resolve_key,
)


class GeminiBackend:
    provider = "gemini"

    def __init__(self, spec: str, model: str, options: BackendOptions):
        genai = require_package(spec, "google.genai", "google-genai")
        from google.genai import errors, types

        self._errors = errors
        self._types = types
        self.model = model
        # the SDK itself also reads GOOGLE_GEMINI_BASE_URL: an endpoint set that way is another backend too
        self.endpoint = options.base_url or os.environ.get("GOOGLE_GEMINI_BASE_URL") or None  # None: the vendor's own API
        api_key = resolve_key(spec, options.api_key, ("GEMINI_API_KEY", "GOOGLE_API_KEY"))
        http_options = types.HttpOptions(
            base_url=options.base_url,
            timeout=max(1, int(round(options.timeout_s * 1000))),  # this SDK takes milliseconds
            retry_options=types.HttpRetryOptions(attempts=1),  # no SDK retries: ours apply
        )
        self._client = genai.Client(api_key=api_key, vertexai=False, http_options=http_options)

    def complete(self, system: str, user: str, *, max_tokens: int) -> Completion:
        errors, types = self._errors, self._types
        # temperature 0; top_k is left unset, i.e. not used for sampling.
        budget, extra = thinking_budget(self.model)
        config = types.GenerateContentConfig(
            system_instruction=system, temperature=0.0, max_output_tokens=max_tokens + extra,
            thinking_config=None if budget is None else types.ThinkingConfig(thinking_budget=budget))
        try:
            r = self._client.models.generate_content(model=self.model, contents=user, config=config)
        except errors.APIError as exc:
            headers = getattr(getattr(exc, "response", None), "headers", None)
            raise classify_status(getattr(exc, "code", None), str(exc), headers,
                                  retry_delay_s(getattr(exc, "details", None))) from exc
        except Exception as exc:
            # google-genai surfaces transport problems as its HTTP library's exceptions.
            if _is_transport_error(exc):
                raise TransientError(f"{type(exc).__name__}: {exc}") from exc
            raise RequestFailed(f"{type(exc).__name__}: {exc}") from exc
        try:
            text = r.text or ""
        except ValueError:  # no candidates / blocked answer
            text = ""
        try:
            u = r.usage_metadata
            tokens_in = int(getattr(u, "prompt_token_count", 0) or 0) if u else 0
            # thinking tokens are billed as output
            tokens_out = (int(getattr(u, "candidates_token_count", 0) or 0) + int(getattr(u, "thoughts_token_count", 0) or 0)) if u else 0
        except (AttributeError, TypeError, ValueError) as exc:
            raise RequestFailed(f"malformed generateContent response: {type(exc).__name__}: {exc}") from exc
        finish = _finish_reason(r)
        if finish == "MAX_TOKENS":
            # cut off, before any text (e.g. spent on thinking) or within the answer: billed all the
            # same, but no answer to cache as "non-numeric" or parse in part
            raise cut_off(text, max_tokens + extra, tokens_in, tokens_out)
        blocked = _block_reason(r)
        if blocked:
            raise withheld(f"the prompt was blocked (blockReason {blocked})", tokens_in, tokens_out)
        if not getattr(r, "candidates", None):
            raise withheld("the response has no candidates", tokens_in, tokens_out)
        if finish in WITHHELD_FINISH_REASONS or (not text.strip() and finish not in ("STOP", "", "FINISH_REASON_UNSPECIFIED")):
            # a filter stopped it, or it ended for another reason (OTHER, MODEL_ARMOR, ...) with no text
            raise withheld(f"the answer was withheld (finishReason {finish})", tokens_in, tokens_out)
        return Completion(text, tokens_in, tokens_out)


# Gemini 2.5 models think before they answer, and thinking tokens count against max_output_tokens:
# with the critic's small limit (24 + 12 per item) a thinking model can spend it all and answer
# nothing. Flash models can turn thinking off (budget 0); 2.5 Pro cannot, so it gets the smallest
# budget it takes (128) on top of the answer's limit.
THINKING_BUDGETS = (("2.5-flash", 0, 0), ("2.5-pro", 128, 128))


def thinking_budget(model: str) -> tuple[int | None, int]:
    """(thinking budget to send or None for models without thinking, extra output tokens to allow)."""
    for part, budget, extra in THINKING_BUDGETS:
        if part in model:
            return budget, extra
    return None, 0


def retry_delay_s(details) -> float | None:
    """The wait a Gemini 429 asks for: ``error.details[]`` RetryInfo ``retryDelay`` ("37s"), if any."""
    try:
        items = (details or {}).get("error", {}).get("details", []) if isinstance(details, dict) else []
        for d in items:
            if str(d.get("@type", "")).endswith("RetryInfo"):
                delay = str(d.get("retryDelay", "")).strip()
                if delay.endswith("s"):
                    return max(0.0, float(delay[:-1]))
    except (AttributeError, TypeError, ValueError):
        return None
    return None


# finish reasons under which Gemini returns no answer of the model's own (a filter or policy stopped it)
WITHHELD_FINISH_REASONS = frozenset({"SAFETY", "RECITATION", "BLOCKLIST", "PROHIBITED_CONTENT", "SPII",
                                     "IMAGE_SAFETY", "LANGUAGE", "MALFORMED_FUNCTION_CALL"})


def _block_reason(r) -> str:
    try:
        reason = r.prompt_feedback.block_reason
    except AttributeError:
        return ""
    return str(getattr(reason, "name", reason) or "") if reason else ""


def _finish_reason(r) -> str:
    try:
        reason = r.candidates[0].finish_reason
    except (AttributeError, IndexError, TypeError):
        return ""
    return str(getattr(reason, "name", reason) or "")


def _is_transport_error(exc: Exception) -> bool:
    if isinstance(exc, (TimeoutError, ConnectionError)):
        return True
    names = {c.__name__ for c in type(exc).__mro__}
    return bool(names & {"TransportError", "TimeoutException", "NetworkError", "ClientConnectorError"})
