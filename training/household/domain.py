"""The household world as a critic domain (``vias.training.critic.base.CriticDomain``).

Observations are :class:`~vias.training.household.env.Snapshot` objects, actions are indices into
``World.actions``. Text comes from the same renderer the agent's tokenizer reads.

``privileged_value`` is used only by the SIMULATED critic. It is the optimal action value under
the environment's sparse reward (1 at the goal, discount ``gamma``), computed by the world's
planner from the true state:

    V(s)    = gamma ** d(s)        d = optimal number of remaining steps (planner BFS)
    Q(s, a) = gamma ** d(s')       s' = the state after a (a failed action leaves s' = s)

and 0 where the goal is unreachable.
"""

from __future__ import annotations

from collections.abc import Sequence

from vias.training.critic.base import CriticItem, CriticMode, FewShotExample
from vias.training.household.env import Snapshot
from vias.training.household.world import OK, REL_HELD, REL_IN, REL_ON, World, load_world

GAMMA = 0.9
_VERB_LIST = "walk to <room or object>, grab <object>, put <object> on <surface>, put <object> in <container>, " \
    "open <object>, close <object>, switch on <object>, switch off <object>"


class HouseholdDomain:
    """One task of the household world, seen by a critic."""

    def __init__(self, task: str, gamma: float = GAMMA):
        self.world: World = load_world(task)
        self.task = task
        self.name = f"household-{task}"
        self.gamma = float(gamma)
        self._text: dict[Snapshot, str] = {}

    # --- CriticDomain ----------------------------------------------------------------------------
    def task_text(self) -> str:
        w = self.world
        return (
            f"{w.title}. {w.description} A household robot acts in a text world of four rooms "
            f"(kitchen, livingroom, bedroom, bathroom). The exact goal of the episode is stated at the top "
            f"of every observation. Actions: {_VERB_LIST}. The robot must be close to an object to grab, open or "
            f"switch it, and close to a surface or container to put something there; it can hold two objects. "
            f"Beware of similarly named objects (kitchentable is not kitchencounter)."
        )

    def describe_observation(self, observation: Snapshot) -> str:
        text = self._text.get(observation)
        if text is None:
            if len(self._text) > 200_000:
                self._text.clear()
            w = self.world
            text = self._text[observation] = w.render(
                w.goals[observation.goal_index], observation.state, observation.last_action, observation.reason
            )
        return text

    def describe_action(self, action: int) -> str:
        return self.world.action_texts[int(action)]

    def few_shot_examples(self, mode: CriticMode) -> Sequence[FewShotExample]:
        """Three annotated situations from a fixed episode: far from, midway to, and next to the goal."""
        w = self.world
        ep = w.sample_episode(12345)
        plan = self.optimal_plan(ep.goal_index, ep.initial_state)
        states = [ep.initial_state]
        for a in plan:
            states.append(w.apply(states[-1], a)[0])
        picks = (0, len(plan) // 2, len(plan) - 1)
        out = []
        for k, i in enumerate(picks):
            snap = Snapshot(self.task, ep.goal_index, states[i])
            if CriticMode(mode) is CriticMode.V:
                v = self.privileged_value(CriticItem(snap), CriticMode.V)
                d = len(plan) - i
                out.append(FewShotExample(self.describe_observation(snap), round(v, 2),
                                          rationale=f"{d} steps from the goal"))
            else:
                # middle example: a wasteful action, so the examples show that bad actions score lower
                a = plan[i] if k != 1 else self._wasteful_action(ep.goal_index, states[i])
                v = self.privileged_value(CriticItem(snap, a), CriticMode.Q)
                d = w.distance(ep.goal, w.apply(states[i], a)[0])
                why = "completes the goal" if d == 0 else f"leaves {d:g} steps to the goal"
                out.append(FewShotExample(self.describe_observation(snap), round(v, 2),
                                          action_text=self.describe_action(a), rationale=why))
        return out

    def privileged_value(self, item: CriticItem, mode: CriticMode) -> float:
        snap: Snapshot = item.observation
        w = self.world
        goal = w.goals[snap.goal_index]
        state = snap.state
        if CriticMode(mode) is CriticMode.Q:
            state = w.apply(state, int(item.action))[0]
        d = w.distance(goal, state)
        return 0.0 if d == float("inf") else float(self.gamma**d)

    def confusable_variants(self, item: CriticItem) -> list[CriticItem]:
        """Q: the same observation with a similarly named object in the action (put plate on
        kitchencounter for put plate on kitchentable). V: the observation with one object read as
        lying on/in a similarly named piece of furniture."""
        w = self.world
        snap: Snapshot = item.observation
        out = []
        if item.action is not None:
            v, x, y = w.actions[int(item.action)]
            for slot, e in ((1, x), (2, y)):
                for alt in w.confusable.get(e, []):
                    key = (v, alt, y) if slot == 1 else (v, x, alt)
                    if key in w.action_index:
                        out.append(CriticItem(snap, w.action_index[key]))
            return out
        room, near, held, locs, open_mask, on_mask = snap.state
        for o in w.smalls:
            val = locs[w.small_slot[o]]
            rel, parent = val & 3, val >> 2
            if rel not in (REL_ON, REL_IN):
                continue
            for alt in w.confusable.get(parent, []):
                if (rel == REL_ON and w.surface[alt]) or (rel == REL_IN and w.container[alt]):
                    new = list(locs)
                    new[w.small_slot[o]] = alt * 4 + rel
                    state = (room, near, held, tuple(new), open_mask, on_mask)
                    out.append(CriticItem(Snapshot(snap.task, snap.goal_index, state, snap.last_action, snap.reason)))
        return out

    # --- helpers ---------------------------------------------------------------------------------
    def optimal_plan(self, goal_index: int, state: tuple) -> list[int]:
        """A shortest action sequence from ``state`` (greedy descent on the planner distance)."""
        w = self.world
        goal = w.goals[goal_index]
        plan = []
        d = w.distance(goal, state)
        if d == float("inf"):
            raise ValueError("goal unreachable")
        while d > 0:
            a = next(a for a in w.valid_actions(state) if w.distance(goal, w.apply(state, a)[0]) == d - 1)
            plan.append(a)
            state = w.apply(state, a)[0]
            d -= 1
        return plan

    def _wasteful_action(self, goal_index: int, state: tuple) -> int:
        w = self.world
        goal = w.goals[goal_index]
        d = w.distance(goal, state)
        acts = w.valid_actions(state)
        worst = max(acts, key=lambda a: (w.distance(goal, w.apply(state, a)[0]), -a))
        return worst if w.distance(goal, w.apply(state, worst)[0]) > d - 1 else acts[0]


__all__ = ["GAMMA", "HouseholdDomain", "OK", "REL_HELD"]
