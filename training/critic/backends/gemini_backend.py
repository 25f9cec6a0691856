"""Google Gemini via google-genai (the Gemini Developer API, generateContent)."""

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


class GeminiBackend:
    provider = "gemini"

    def __init__(self, spec: str, model: str, options: BackendOptions):
        genai = require_package(spec, "google.genai", "google-genai")
        from google.genai import errors, types

        self._errors = errors
        self._types = types
        self.model = model
        self.endpoint = options.base_url or None  # None: the vendor's own API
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
        config = types.GenerateContentConfig(system_instruction=system, temperature=0.0, max_output_tokens=max_tokens)
        try:
            r = self._client.models.generate_content(model=self.model, contents=user, config=config)
        except errors.APIError as exc:
            headers = getattr(getattr(exc, "response", None), "headers", None)
            raise classify_status(getattr(exc, "code", None), str(exc), headers) from exc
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
            tokens_out = int(getattr(u, "candidates_token_count", 0) or 0) if u else 0
        except (AttributeError, TypeError, ValueError) as exc:
            raise RequestFailed(f"malformed generateContent response: {type(exc).__name__}: {exc}") from exc
        return Completion(text, tokens_in, tokens_out)


def _is_transport_error(exc: Exception) -> bool:
    if isinstance(exc, (TimeoutError, ConnectionError)):
        return True
    names = {c.__name__ for c in type(exc).__mro__}
    return bool(names & {"TransportError", "TimeoutException", "NetworkError", "ClientConnectorError"})
