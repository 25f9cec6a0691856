"""Anthropic Messages API.

anthropic 2.x no longer accepts ``temperature`` or ``top_k`` on ``messages.create`` (the SDK
removed them), so none is sent; repeat queries are made deterministic by the cache instead.
"""

from __future__ import annotations

from vias.training.critic.backends import (
    BackendOptions,
    Completion,
    RequestFailed,
    TransientError,
    classify_status,
    require_package,
    resolve_key,
)


class AnthropicBackend:
    provider = "anthropic"

    def __init__(self, spec: str, model: str, options: BackendOptions):
        anthropic = require_package(spec, "anthropic", "anthropic")
        self._anthropic = anthropic
        self.model = model
        api_key = resolve_key(spec, options.api_key, ("ANTHROPIC_API_KEY",))
        kwargs = {"base_url": options.base_url} if options.base_url else {}
        self._client = anthropic.Anthropic(api_key=api_key, timeout=options.timeout_s, max_retries=0, **kwargs)

    def complete(self, system: str, user: str, *, max_tokens: int) -> Completion:
        anthropic = self._anthropic
        try:
            r = self._client.messages.create(
                model=self.model,
                max_tokens=max_tokens,
                system=system,
                messages=[{"role": "user", "content": user}],
            )
        except anthropic.APIStatusError as exc:
            raise classify_status(exc.status_code, str(exc), exc.response.headers) from exc
        except anthropic.APIConnectionError as exc:  # includes APITimeoutError
            raise TransientError(f"{type(exc).__name__}: {exc}") from exc
        except (anthropic.APIError, ValueError) as exc:  # e.g. a body that is not the expected JSON
            raise RequestFailed(f"{type(exc).__name__}: {exc}") from exc
        try:
            text = "".join(getattr(block, "text", "") or "" for block in (r.content or []))
            u = r.usage
            return Completion(text, int(u.input_tokens or 0), int(u.output_tokens or 0))
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            raise RequestFailed(f"malformed message: {type(exc).__name__}: {exc}") from exc
