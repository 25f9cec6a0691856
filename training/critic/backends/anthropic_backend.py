"""Anthropic Messages API.

anthropic >= 1.0 removed ``temperature``, ``top_p`` and ``top_k`` from ``messages.create``; its
migration guide says to pass them through ``extra_body``, and the API still accepts them on models
that support sampling options. The paper asks for temperature 0 and no top-k, so every request
sends ``temperature: 0`` in the body and never ``top_k``. A model that refuses the parameter
(HTTP 400 naming it) is asked again without it, once, and from then on this backend sends no
sampling parameter and logs a warning: its answers then use the model's default sampling, and
only the cache makes repeats identical.
"""

from __future__ import annotations

import dataclasses
import logging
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


log = logging.getLogger(__name__)


class AnthropicBackend:
    provider = "anthropic"

    def __init__(self, spec: str, model: str, options: BackendOptions):
        anthropic = require_package(spec, "anthropic", "anthropic")
        self._anthropic = anthropic
        self.model = model
        # the SDK itself also reads ANTHROPIC_BASE_URL: an endpoint set that way is another backend too
        self.endpoint = options.base_url or os.environ.get("ANTHROPIC_BASE_URL") or None  # None: the vendor's own API
        api_key = resolve_key(spec, options.api_key, ("ANTHROPIC_API_KEY",))
        kwargs = {"base_url": options.base_url} if options.base_url else {}
        self._client = anthropic.Anthropic(api_key=api_key, timeout=options.timeout_s, max_retries=0, **kwargs)
        self.sends_temperature = True  # until the API refuses the parameter for this model

    def complete(self, system: str, user: str, *, max_tokens: int) -> Completion:
        sent = self.sends_temperature
        try:
            return self._complete(system, user, max_tokens, sent)
        except RequestFailed as exc:
            if not (sent and str(exc).startswith("HTTP 400") and "temperature" in str(exc).lower()):
                raise
            self.sends_temperature = False
            log.warning("critic anthropic:%s refuses a temperature (%s); sending no sampling parameter from now on, "
                        "so answers use the model's default sampling", self.model, exc)
            try:
                c = self._complete(system, user, max_tokens, False)
            except (RequestFailed, TransientError) as again:
                again.extra_calls = 1  # the refused request was sent too
                raise
            return dataclasses.replace(c, extra_calls=1)

    def _complete(self, system: str, user: str, max_tokens: int, temperature_zero: bool) -> Completion:
        try:
            c = self._request(system, user, max_tokens, temperature_zero)
        except RequestFailed as exc:  # a cut-off answer may still be salvaged: say how it was sampled
            exc.default_sampling = not temperature_zero
            raise
        return dataclasses.replace(c, default_sampling=not temperature_zero)

    def _request(self, system: str, user: str, max_tokens: int, temperature_zero: bool) -> Completion:
        anthropic = self._anthropic
        try:
            r = self._client.messages.create(
                model=self.model,
                max_tokens=max_tokens,
                system=system,
                messages=[{"role": "user", "content": user}],
                **({"extra_body": {"temperature": 0}} if temperature_zero else {}),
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
            tokens = int(u.input_tokens or 0), int(u.output_tokens or 0)
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            raise RequestFailed(f"malformed message: {type(exc).__name__}: {exc}") from exc
        stop = getattr(r, "stop_reason", None)
        if stop == "max_tokens":
            raise cut_off(text, max_tokens, *tokens)
        if stop == "refusal":
            raise withheld("the model refused to answer (stop_reason refusal)", *tokens)
        return Completion(text, *tokens)
