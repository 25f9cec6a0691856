"""Anthropic Messages API.

anthropic >= 1.0 removed ``temperature``, ``top_p`` and ``top_k`` from ``messages.create``; its
migration guide says to pass them through ``extra_body``, and the API still accepts them on models
that support sampling options. The paper asks for temperature 0 and no top-k, so for the Claude 3
family (3, 3.5, 3.7: the family the paper's era used) ``temperature: 0`` is sent in the body and
``top_k`` never is. Newer models may reject sampling parameters, so for them none is sent; repeat
queries are then made deterministic by the cache.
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


# Model-name prefixes that take a sampling temperature; they get temperature 0 (and no top_k).
TEMPERATURE_ZERO_PREFIXES = ("claude-3",)


def sampling_body(model: str) -> dict[str, float]:
    return {"temperature": 0} if model.startswith(TEMPERATURE_ZERO_PREFIXES) else {}


class AnthropicBackend:
    provider = "anthropic"

    def __init__(self, spec: str, model: str, options: BackendOptions):
        anthropic = require_package(spec, "anthropic", "anthropic")
        self._anthropic = anthropic
        self.model = model
        self.endpoint = options.base_url or None  # None: the vendor's own API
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
                **({"extra_body": body} if (body := sampling_body(self.model)) else {}),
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
