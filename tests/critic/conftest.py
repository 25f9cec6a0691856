"""Fixtures for the critic tests: the toy domain and a local fake LLM server (see critic_fakes.py)."""

from __future__ import annotations

import pytest
from critic_fakes import KEY_ENV, FakeLLMServer

from vias.training.critic.toy_domain import CorridorDomain


@pytest.fixture
def domain() -> CorridorDomain:
    return CorridorDomain()


@pytest.fixture
def server(domain):
    s = FakeLLMServer(domain)
    yield s
    s.close()


@pytest.fixture(autouse=True)
def _no_real_keys(monkeypatch):
    """No test may pick up a developer's real key or endpoint from the environment."""
    for names in KEY_ENV.values():
        for name in names:
            monkeypatch.delenv(name, raising=False)
