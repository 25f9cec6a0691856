import pytest

from vias.training.critic.base import CriticMode, CriticResult, Provenance


class ExactCritic:
    """Test double for the Critic protocol: answers the domain's privileged value, no noise, no cache."""

    backend_name = "test:exact"

    def __init__(self, domain, mode):
        self.domain, self.mode, self.queries = domain, CriticMode(mode), 0

    def evaluate(self, items):
        self.queries += len(items)
        vals = [self.domain.privileged_value(it, self.mode) for it in items]
        prov = [Provenance(prompt="", raw_answer=f"{v}", value=v, parsed=True, cache_hit=False, backend="test",
                           model="exact", template_version="test") for v in vals]
        return CriticResult(vals, prov)

    def stats(self):
        return {"queries": float(self.queries)}


@pytest.fixture
def exact_critic():
    return ExactCritic
