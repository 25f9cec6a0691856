"""Critic feedback for VIAS learners: V/Q values in [0, 1] from a simulated critic or a real LLM.

Start here::

    from vias.training.critic import make_critic, CriticMode, CriticItem
    critic = make_critic("sim-noisy", domain, CriticMode.V, seed=0, cache_path="runs/critic.sqlite")
    result = critic.evaluate([CriticItem(obs) for obs in observations])   # result.values, result.provenance
    print(critic.summary_table())

The default, and every preset whose name starts with "sim-", is SIMULATED: values computed from
privileged simulator state plus configurable noise. It is not an LLM. See README.md here.
"""

from vias.training.critic.accounting import PRICE_PER_MTOK_USD, CriticStats, estimate_cost_usd, price_for
from vias.training.critic.backends import BackendConfigError
from vias.training.critic.base import (
    FALLBACK_VALUE,
    ActionChooser,
    ConfusableDomain,
    Critic,
    CriticDomain,
    CriticItem,
    CriticMode,
    CriticResult,
    FewShotExample,
    Provenance,
)
from vias.training.critic.cache import CacheError, CriticCache
from vias.training.critic.critic import FALLBACK_INDEX, PromptCritic
from vias.training.critic.factory import make_action_chooser, make_critic
from vias.training.critic.log import CriticLogWriter, read_critic_log, read_prompts
from vias.training.critic.noise import PRESETS, NoiseModel
from vias.training.critic.parsing import parse_batch, parse_choice, parse_value
from vias.training.critic.prompts import DomainError
from vias.training.critic.templates import TEMPLATE_VERSION, TemplateError

DEFAULT_SPEC = "sim-noisy"

__all__ = [
    "DEFAULT_SPEC", "FALLBACK_INDEX", "FALLBACK_VALUE", "PRESETS", "PRICE_PER_MTOK_USD", "TEMPLATE_VERSION",
    "ActionChooser", "BackendConfigError", "CacheError", "ConfusableDomain", "Critic", "CriticCache",
    "CriticDomain", "CriticItem", "CriticLogWriter", "CriticMode", "CriticResult", "CriticStats", "DomainError",
    "FewShotExample", "NoiseModel", "PromptCritic", "Provenance", "TemplateError", "estimate_cost_usd",
    "make_action_chooser", "make_critic", "parse_batch", "parse_choice", "parse_value", "price_for",
    "read_critic_log", "read_prompts",
]
