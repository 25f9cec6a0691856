"""OpenAI Chat Completions, and any OpenAI-compatible server (vLLM, llama.cpp, Ollama) via base_url."""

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

LOCAL_SERVER_KEY = "not-needed"  # local OpenAI-compatible servers ignore the key but the SDK wants one


class OpenAIBackend:
    provider = "openai"

    def __init__(self, spec: str, model: str, options: BackendOptions):
        openai = require_package(spec, "openai", "openai")
        self._openai = openai
        self.model = model
        self.base_url = options.base_url or os.environ.get("OPENAI_BASE_URL") or None
        self.endpoint = self.base_url  # None: api.openai.com
        if self.base_url and not (options.api_key or os.environ.get("OPENAI_API_KEY")):
            api_key = LOCAL_SERVER_KEY
        else:
            api_key = resolve_key(spec, options.api_key, ("OPENAI_API_KEY",))
        # max_retries=0: the critic's own bounded, counted retry policy is the only one.
        self._client = openai.OpenAI(api_key=api_key, base_url=self.base_url, timeout=options.timeout_s, max_retries=0)

    def _limit(self, max_tokens: int) -> dict[str, int]:
        # api.openai.com deprecated max_tokens in favour of max_completion_tokens (and some models
        # reject the old name); local OpenAI-compatible servers reliably know only max_tokens.
        return {"max_tokens": max_tokens} if self.base_url else {"max_completion_tokens": max_tokens}

    def complete(self, system: str, user: str, *, max_tokens: int) -> Completion:
        openai = self._openai
        try:
            r = self._client.chat.completions.create(
                model=self.model,
                messages=[{"role": "system", "content": system}, {"role": "user", "content": user}],
                temperature=0,  # the paper: temperature 0; Chat Completions has no top-k to disable
                **self._limit(max_tokens),
            )
        except openai.APIStatusError as exc:
            code = getattr(exc, "code", None)  # the body's error code, e.g. "insufficient_quota"; not in str(exc)
            raise classify_status(exc.status_code, f"{exc} (code {code})" if code else str(exc), exc.response.headers) from exc
        except openai.APIConnectionError as exc:  # includes APITimeoutError
            raise TransientError(f"{type(exc).__name__}: {exc}") from exc
        except (openai.APIError, ValueError) as exc:  # e.g. a body that is not the expected JSON
            raise RequestFailed(f"{type(exc).__name__}: {exc}") from exc
        try:
            tokens = _usage(r)
            if not r.choices:
                raise withheld("the chat completion has no choices", *tokens)
            message = r.choices[0].message
            text = message.content or ""
            finish = getattr(r.choices[0], "finish_reason", None)
            refusal = getattr(message, "refusal", None)
        except (AttributeError, IndexError, KeyError, TypeError, ValueError) as exc:
            raise RequestFailed(f"malformed chat completion: {type(exc).__name__}: {exc}") from exc
        if finish == "length":
            raise cut_off(text, max_tokens, *tokens)
        if finish == "content_filter":
            raise withheld("the answer was withheld by a content filter (finish_reason content_filter)", *tokens)
        if refusal:
            raise withheld(f"the model refused ({str(refusal)[:80]!r})", *tokens)
        return Completion(text, *tokens)


def _usage(r) -> tuple[int, int]:
    u = getattr(r, "usage", None)
    if u is None:
        return 0, 0
    return int(u.prompt_tokens or 0), int(u.completion_tokens or 0)

