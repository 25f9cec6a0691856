"""A tiny domain with exactly known values, for tests, docs and the ``vias-critic demo`` command.

A robot stands in one of ``n_cells`` cells of a corridor. The target, a blue door, is at the east
end; a similarly named blue drawer is at the west end (the confusable object). Reaching the door
pays reward 1, so with discount ``gamma`` the values are

    V(s)    = gamma ** d(s)        d = cells between the robot and the door
    Q(s, a) = gamma ** d(s')       s' = the cell after moving one step in direction a

A *confused* reading of an item measures the distance to the drawer instead.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from vias.training.critic.base import CriticItem, CriticMode, FewShotExample

EAST, WEST = +1, -1
TARGET = "blue door"
LOOKALIKE = "blue drawer"


@dataclass(frozen=True)
class CorridorState:
    position: int  # cell index, 0 = west end
    target: str = TARGET  # which object the value is measured towards (a confused read says LOOKALIKE)


class CorridorDomain:
    """Implements :class:`~vias.training.critic.base.CriticDomain` and the optional ``confusable_variants``."""

    name = "toy-corridor"

    def __init__(self, n_cells: int = 10, gamma: float = 0.9):
        if n_cells < 2 or not 0 < gamma <= 1:
            raise ValueError("need n_cells >= 2 and 0 < gamma <= 1")
        self.n_cells, self.gamma = int(n_cells), float(gamma)

    def _cell_of(self, target: str) -> int:
        return self.n_cells - 1 if target == TARGET else 0

    def next_position(self, position: int, action: int) -> int:
        return int(np.clip(position + int(action), 0, self.n_cells - 1))

    def value(self, state: CorridorState) -> float:
        return float(self.gamma ** abs(self._cell_of(state.target) - state.position))

    # --- CriticDomain ---------------------------------------------------------------------------
    def task_text(self) -> str:
        return (f"A robot walks along a corridor of {self.n_cells} cells. Reach the {TARGET} at the east end. "
                f"There is also a {LOOKALIKE} at the west end; it is not the goal.")

    def describe_observation(self, observation: CorridorState) -> str:
        p = observation.position
        to_door = self.n_cells - 1 - p
        where = "at the blue door" if to_door == 0 else f"{to_door} cell(s) west of the {TARGET}"
        return f"The robot is in cell {p} of {self.n_cells - 1}, {where}; the {LOOKALIKE} is {p} cell(s) to the west."

    def describe_action(self, action: int) -> str:
        return {EAST: "move one cell east", WEST: "move one cell west"}[int(action)]

    def few_shot_examples(self, mode: CriticMode) -> Sequence[FewShotExample]:
        cells = (self.n_cells - 1, self.n_cells // 2, 0)
        if CriticMode(mode) is CriticMode.V:
            return [FewShotExample(self.describe_observation(CorridorState(p)), round(self.value(CorridorState(p)), 2),
                                   rationale=f"{self.n_cells - 1 - p} step(s) from the door")
                    for p in cells]
        acts = (WEST, EAST, WEST)
        return [FewShotExample(self.describe_observation(CorridorState(p)),
                               round(self.privileged_value(CriticItem(CorridorState(p), a), CriticMode.Q), 2),
                               action_text=self.describe_action(a))
                for p, a in zip(cells, acts)]

    def privileged_value(self, item: CriticItem, mode: CriticMode) -> float:
        state: CorridorState = item.observation
        if CriticMode(mode) is CriticMode.Q:
            state = replace(state, position=self.next_position(state.position, item.action))
        return self.value(state)

    # --- optional hook ------------------------------------------------------------------------
    def confusable_variants(self, item: CriticItem) -> list[CriticItem]:
        state: CorridorState = item.observation
        other = LOOKALIKE if state.target == TARGET else TARGET
        return [CriticItem(replace(state, target=other), item.action)]

    # --- helpers for tests and demos ----------------------------------------------------------
    def items(self, mode: CriticMode) -> list[CriticItem]:
        """Every state (V) or state-action pair (Q) once."""
        if CriticMode(mode) is CriticMode.V:
            return [CriticItem(CorridorState(p)) for p in range(self.n_cells)]
        return [CriticItem(CorridorState(p), a) for p in range(self.n_cells) for a in (WEST, EAST)]
