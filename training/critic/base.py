"""The critic seam shared by every VIAS learner.

A critic turns observations (V mode) or observation-action pairs (Q mode) into numeric feedback
``f`` in [0, 1], the seed paper's "critic feedback from an LLM". Learners only ever see
:class:`Critic`; which backend answers (a simulated critic from privileged state, or a real LLM
service) is configuration.

A *domain* (household text world, Ned arm, ...) plugs in the parts that differ between tasks:
how an observation and an action read as text, three annotated few-shot examples, and, for the
simulated critic only, a privileged value computed from simulator state.

Nothing here imports a backend SDK.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

FALLBACK_VALUE = 0.0
"""Value substituted for an invalid answer (non-numeric, out of range, wrong count), as in the paper."""


class CriticMode(str, enum.Enum):
    V = "v"  # state value V(s)
    Q = "q"  # state-action value Q(o, a)


@dataclass(frozen=True)
class CriticItem:
    """One thing to evaluate.

    ``observation`` and ``action`` are domain objects: whatever the domain's ``describe_*`` and
    ``privileged_value`` accept (a world-state snapshot, an observation vector, an action tuple).
    ``action`` is ``None`` in V mode.
    """

    observation: Any
    action: Any | None = None


@dataclass(frozen=True)
class FewShotExample:
    """One annotated example shown in every prompt: a described situation and its value."""

    observation_text: str
    value: float
    action_text: str | None = None
    rationale: str = ""


@dataclass(frozen=True)
class Provenance:
    """Where one value came from. Enough to recover the exact prompt behind any value used in training."""

    prompt: str
    raw_answer: str | None
    value: float
    parsed: bool  # False: the fallback was substituted
    cache_hit: bool
    backend: str
    model: str
    template_version: str
    latency_s: float = 0.0
    tokens_in: int = 0
    tokens_out: int = 0
    reason: str = ""  # why parsing failed, if it did


@dataclass
class CriticResult:
    values: np.ndarray  # float32 [n], each in [0, 1]
    provenance: list[Provenance] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.values = np.asarray(self.values, dtype=np.float32).reshape(-1)
        if self.provenance and len(self.provenance) != self.values.shape[0]:
            raise ValueError("one provenance record per value")


@runtime_checkable
class CriticDomain(Protocol):
    """What a task domain supplies to the critic."""

    name: str

    def task_text(self) -> str:
        """The goal, in words, placed at the top of every prompt."""

    def describe_observation(self, observation: Any) -> str:
        """A short natural-language description of an observation."""

    def describe_action(self, action: Any) -> str:
        """A candidate action in words (Q mode)."""

    def few_shot_examples(self, mode: CriticMode) -> Sequence[FewShotExample]:
        """Exactly three annotated examples for the given mode."""

    def privileged_value(self, item: CriticItem, mode: CriticMode) -> float:
        """Ground-truth-ish value in [0, 1] from simulator state. Used only by the simulated critic."""


@runtime_checkable
class Critic(Protocol):
    """Batch evaluation of V or Q feedback. Never raises on a bad answer: it substitutes the fallback."""

    mode: CriticMode
    backend_name: str  # e.g. "simulated:sim-noisy", "openai:gpt-4o"

    def evaluate(self, items: Sequence[CriticItem]) -> CriticResult: ...

    def stats(self) -> dict[str, float]:
        """Accounting so far: queries, cache_hits, invalid, retries, tokens_in, tokens_out, cost_usd."""
        ...


# --- Optional hooks and the LLM-as-policy seam (added with the critic backends) -----------------


@runtime_checkable
class ConfusableDomain(Protocol):
    """Optional extra a :class:`CriticDomain` may implement.

    ``confusable_variants(item)`` returns items that a reader could mistake ``item`` for: the same
    situation with a similarly named object substituted ("plate" for "place mat", "blue drawer"
    for "blue door"). The simulated critic's ``confusion_rate`` uses it: with that probability it
    answers the privileged value of one of these variants instead of the item's own. A domain
    without the method (or returning an empty list) is never confused.
    """

    def confusable_variants(self, item: CriticItem) -> list[CriticItem]: ...


@runtime_checkable
class ActionChooser(Protocol):
    """LLM-as-policy: pick one of several candidate actions (the household baselines use this).

    ``choose`` returns the 0-based index of the chosen candidate and the provenance of the answer.
    An invalid answer never raises: the fallback index 0 is returned with ``parsed=False``.
    ``Provenance.value`` holds the chosen index as a float.
    """

    backend_name: str

    def choose(self, observation: Any, candidate_actions: Sequence[Any]) -> tuple[int, Provenance]: ...

    def stats(self) -> dict[str, float]: ...
