"""Test helpers for the critic tests: local fake LLM servers (imported by conftest and tests).

``FakeLLMServer`` speaks the three wire protocols the official SDKs use (OpenAI
``/v1/chat/completions``, Anthropic ``/v1/messages``, Gemini ``...:generateContent``) on an
ephemeral 127.0.0.1 port. By default it behaves like a perfect critic for the toy corridor: it
reads each numbered item of the request, works out the true value from the text and answers
``<i>: <value>``. Tests queue other behaviours (status codes, sleeps, garbage) with ``script``.
Nothing here touches the network beyond the loopback interface.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from vias.training.critic.toy_domain import CorridorDomain, CorridorState

PROVIDERS = ("openai", "anthropic", "gemini")
MODELS = {"openai": "gpt-4o", "anthropic": "claude-sonnet-4-5", "gemini": "gemini-2.0-flash"}
KEY_ENV = {"openai": ("OPENAI_API_KEY", "OPENAI_BASE_URL"), "anthropic": ("ANTHROPIC_API_KEY",),
           "gemini": ("GEMINI_API_KEY", "GOOGLE_API_KEY")}


def corridor_truth(domain: CorridorDomain, block: str) -> float:
    """The true value of one rendered item block (what a perfect LLM would answer)."""
    cell = int(re.search(r"in cell (\d+) of", block).group(1))
    act = re.search(r"Action: move one cell (east|west)", block)
    if act:
        cell = domain.next_position(cell, +1 if act.group(1) == "east" else -1)
    return domain.value(CorridorState(cell))


@dataclass
class Reply:
    status: int = 200
    text: str | None = None  # None: the perfect-critic answer
    sleep_s: float = 0.0
    headers: dict[str, str] = field(default_factory=dict)
    tokens_in: int = 100
    tokens_out: int = 10
    raw_body: bytes | None = None  # sent verbatim instead of a protocol response (malformed replies)
    cut_off: bool = False  # the answer stopped at the token limit (finish/stop reason of each protocol)


@dataclass
class Request:
    path: str
    body: dict
    system: str
    user: str
    headers: dict[str, str] = field(default_factory=dict)  # lower-case names


class FakeLLMServer:
    def __init__(self, domain: CorridorDomain):
        self.domain = domain
        self.requests: list[Request] = []
        self.script: list[Reply | Callable[[Request], Reply]] = []  # consumed first, then `default`
        self.default: Reply | Callable[[Request], Reply] = Reply()
        self._lock = threading.Lock()
        self.in_flight = 0
        self.max_in_flight = 0  # the most requests the server was handling at the same time
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # keep pytest output clean
                pass

            def do_POST(self):
                try:
                    n = int(self.headers.get("content-length", 0))
                    body = json.loads(self.rfile.read(n) or b"{}")
                    status, headers, payload = server._handle(
                        self.path, body, {k.lower(): v for k, v in self.headers.items()})
                    data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
                    self.send_response(status)
                    self.send_header("content-type", "application/json")
                    self.send_header("content-length", str(len(data)))
                    for k, v in headers.items():
                        self.send_header(k, v)
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):  # the client timed out first
                    pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"

    @property
    def hits(self) -> int:
        with self._lock:
            return len(self.requests)

    def base_url(self, provider: str) -> str:
        return self.url + "/v1" if provider == "openai" else self.url

    def perfect_answer(self, user: str) -> str:
        blocks = re.split(r"(?m)^Item (\d+)$", user)[1:]
        lines = []
        for i in range(0, len(blocks), 2):
            lines.append(f"{blocks[i]}: {corridor_truth(self.domain, blocks[i + 1]):.3f}")
        return "\n".join(lines)

    def _handle(self, path: str, body: dict, headers: dict[str, str]):
        with self._lock:
            self.in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self.in_flight)
        try:
            return self._respond(path, body, headers)
        finally:
            with self._lock:
                self.in_flight -= 1

    def _respond(self, path: str, body: dict, headers: dict[str, str]):
        if path.endswith("/chat/completions"):
            proto = "openai"
            system = next((m["content"] for m in body["messages"] if m["role"] == "system"), "")
            user = body["messages"][-1]["content"]
        elif path.endswith("/messages"):
            proto = "anthropic"
            system, user = body.get("system", ""), body["messages"][-1]["content"]
        elif path.endswith(":generateContent"):
            proto = "gemini"
            system = body.get("systemInstruction", {}).get("parts", [{}])[0].get("text", "")
            user = body["contents"][-1]["parts"][0]["text"]
        else:
            return 404, {}, {"error": {"message": f"no route {path}"}}
        req = Request(path, body, system, user, headers)
        with self._lock:
            self.requests.append(req)
            reply = self.script.pop(0) if self.script else self.default
        if callable(reply):
            reply = reply(req)
        if reply.sleep_s:
            time.sleep(reply.sleep_s)
        if reply.raw_body is not None:
            return reply.status, reply.headers, reply.raw_body
        if reply.status != 200:
            return reply.status, reply.headers, _error(proto, reply.status)
        text = self.perfect_answer(user) if reply.text is None else reply.text
        return 200, reply.headers, _success(proto, body, text, reply.tokens_in, reply.tokens_out, reply.cut_off)

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def _success(proto: str, body: dict, text: str, t_in: int, t_out: int, cut_off: bool = False) -> dict:
    if proto == "openai":
        return {"id": "chatcmpl-test", "object": "chat.completion", "created": 0, "model": body["model"],
                "choices": [{"index": 0, "message": {"role": "assistant", "content": text},
                             "finish_reason": "length" if cut_off else "stop"}],
                "usage": {"prompt_tokens": t_in, "completion_tokens": t_out, "total_tokens": t_in + t_out}}
    if proto == "anthropic":
        return {"id": "msg_test", "type": "message", "role": "assistant", "model": body["model"],
                "content": [{"type": "text", "text": text}], "stop_reason": "max_tokens" if cut_off else "end_turn", "stop_sequence": None,
                "usage": {"input_tokens": t_in, "output_tokens": t_out}}
    return {"candidates": [{"content": {"role": "model", "parts": [{"text": text}]}, "finishReason": "MAX_TOKENS" if cut_off else "STOP"}],
            "usageMetadata": {"promptTokenCount": t_in, "candidatesTokenCount": t_out,
                              "totalTokenCount": t_in + t_out}}


def _error(proto: str, status: int) -> dict:
    message = f"fake server error {status}"
    if proto == "anthropic":
        kind = {429: "rate_limit_error", 401: "authentication_error"}.get(status, "api_error")
        return {"type": "error", "error": {"type": kind, "message": message}}
    if proto == "gemini":
        return {"error": {"code": status, "message": message, "status": "UNAVAILABLE"}}
    return {"error": {"message": message, "type": "server_error", "code": None}}


