"""Turning domain items into the exact text sent to a critic backend.

One request carries a shared *system* part (role, instructions, the domain's three few-shot
examples) and a *user* part listing one or more numbered items. The canonical prompt of an item is
the full text of the request that asks about that item alone; it is what the cache key hashes,
what the simulated critic seeds its noise from, and what provenance records. A batched request
is the same system part plus the items' blocks renumbered 1..n, so batching changes neither the
cache key nor a simulated value.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

from vias.training.critic.base import CriticDomain, CriticItem, CriticMode, FewShotExample
from vias.training.critic.templates import TEMPLATE_VERSION, check_template, render

N_FEW_SHOT = 3


class DomainError(ValueError):
    """The domain handed the critic something it cannot use (wrong example count, bad value)."""


_SYSTEM_HEAD, _USER_HEAD = "[system]\n", "\n\n[user]\n"


def join_prompt(system: str, user: str) -> str:
    """The one-string form of a request, as logged and hashed."""
    return f"{_SYSTEM_HEAD}{system}{_USER_HEAD}{user}"


def split_prompt(prompt: str) -> tuple[str, str] | None:
    """(system, user) with ``join_prompt(system, user) == prompt``, or None for a prompt not of that
    shape. The log sidecar and the answer cache store the system part (the task text and the three
    few-shot examples, the same for every item of a run) once, and the user part per item."""
    if not prompt.startswith(_SYSTEM_HEAD):
        return None
    system, sep, user = prompt[len(_SYSTEM_HEAD):].partition(_USER_HEAD)
    return (system, user) if sep else None


def _check_examples(domain: CriticDomain, mode: CriticMode) -> list[FewShotExample]:
    examples = list(domain.few_shot_examples(mode))
    if len(examples) != N_FEW_SHOT:
        raise DomainError(
            f"domain {domain.name!r} gave {len(examples)} few-shot examples for mode {mode.value!r}; "
            f"the critic prompt uses exactly {N_FEW_SHOT}"
        )
    for i, ex in enumerate(examples):
        if not 0.0 <= float(ex.value) <= 1.0:
            raise DomainError(f"domain {domain.name!r}: few-shot example {i} has value {ex.value} outside [0, 1]")
        if mode is CriticMode.Q and not ex.action_text:
            raise DomainError(f"domain {domain.name!r}: Q-mode few-shot example {i} has no action_text")
    return examples


def _render_example(ex: FewShotExample, mode: CriticMode) -> str:
    fields: dict[str, Any] = {
        "observation": ex.observation_text,
        "value": f"{float(ex.value):.2f}",
        "rationale": f"  ({ex.rationale})" if ex.rationale else "",
    }
    if mode is CriticMode.Q:
        fields["action"] = ex.action_text
    return render(f"example_{mode.value}", fields)


class PromptBuilder:
    """Renders critic (V/Q) and action-choice prompts for one domain."""

    template_version = TEMPLATE_VERSION

    def __init__(self, domain: CriticDomain, mode: CriticMode):
        self.domain = domain
        self.mode = CriticMode(mode)
        for name in (f"critic_{self.mode.value}", f"example_{self.mode.value}", f"item_{self.mode.value}", "request"):
            check_template(name)  # an edited template fails here, naming itself and the field

    @functools.cached_property
    def system(self) -> str:
        examples = _check_examples(self.domain, self.mode)
        return render(
            f"critic_{self.mode.value}",
            {
                "task": self.domain.task_text(),
                "examples": "\n\n".join(_render_example(ex, self.mode) for ex in examples),
            },
        )

    def item_block(self, item: CriticItem, index: int) -> str:
        fields: dict[str, Any] = {"index": index, "observation": self.domain.describe_observation(item.observation)}
        if self.mode is CriticMode.Q:
            if item.action is None:
                raise DomainError("a Q-mode critic item needs an action")
            fields["action"] = self.domain.describe_action(item.action)
        return render(f"item_{self.mode.value}", fields)

    def user(self, items: Sequence[CriticItem]) -> str:
        blocks = [self.item_block(item, i + 1) for i, item in enumerate(items)]
        return render("request", {"items": "\n\n".join(blocks), "count": len(blocks)})

    def item_prompt(self, item: CriticItem) -> str:
        return join_prompt(self.system, self.user([item]))


class ChoicePromptBuilder:
    """Renders the LLM-as-policy prompt: one observation, numbered candidate actions."""

    template_version = TEMPLATE_VERSION

    def __init__(self, domain: CriticDomain):
        self.domain = domain
        for name in ("choose_system", "example_q", "choose_request"):
            check_template(name)

    @functools.cached_property
    def system(self) -> str:
        examples = _check_examples(self.domain, CriticMode.Q)
        return render(
            "choose_system",
            {
                "task": self.domain.task_text(),
                "examples": "\n\n".join(_render_example(ex, CriticMode.Q) for ex in examples),
            },
        )

    def user(self, observation: Any, candidate_actions: Sequence[Any]) -> str:
        lines = [f"{i + 1}. {self.domain.describe_action(a)}" for i, a in enumerate(candidate_actions)]
        return render(
            "choose_request",
            {"observation": self.domain.describe_observation(observation), "candidates": "\n".join(lines)},
        )

    def prompt(self, observation: Any, candidate_actions: Sequence[Any]) -> str:
        return join_prompt(self.system, self.user(observation, candidate_actions))
