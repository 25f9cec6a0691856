"""A VirtualHome-style symbolic household world: a graph of rooms, furniture and small objects.

Nothing here depends on VirtualHome or Unity. The house (rooms, furniture and their properties) is
data in ``scenes/house.json``; the three tasks (goal variants, candidate placements, distractors
with similar names) are data in ``scenes/tasks.json``.

State is one small immutable tuple, so transitions are cheap and states can key caches::

    (room,      # int, index into rooms
     near,      # int, entity the agent is close to, or NO_ENTITY
     held,      # tuple[int, ...] sorted, at most HANDS small objects
     locs,      # tuple[int, ...] one per small object: parent * 4 + relation (REL_*)
     open_mask, # int, bit e set when openable entity e is open
     on_mask)   # int, bit e set when switchable entity e is switched on

Entities are numbered rooms first, then furniture, then small objects. Actions are templates
``<verb, arg0, arg1>`` grounded over entities; ``World.actions`` enumerates every grounded action
of a task once, so an action is just an index. A failed action changes nothing and returns a
reason code whose text (``REASONS``) appears in the next observation.
"""

from __future__ import annotations

import heapq
import json
from dataclasses import dataclass
from functools import cache
from importlib import resources

import numpy as np

HANDS = 2
NO_ENTITY = -1

REL_NOWHERE, REL_ON, REL_IN, REL_HELD = 0, 1, 2, 3

VERBS = ("walk", "grab", "puton", "putin", "open", "close", "switchon", "switchoff")
TEMPLATES = {
    "walk": "walk to {0}",
    "grab": "grab {0}",
    "puton": "put {0} on {1}",
    "putin": "put {0} in {1}",
    "open": "open {0}",
    "close": "close {0}",
    "switchon": "switch on {0}",
    "switchoff": "switch off {0}",
}
V_WALK, V_GRAB, V_PUTON, V_PUTIN, V_OPEN, V_CLOSE, V_SWON, V_SWOFF = range(len(VERBS))

# Reason codes; text is what the next observation says after a failed action ({0}, {1}: arguments).
OK = 0
REASONS = (
    "ok",
    "{0} is not here",  # 1 not in this room / absent
    "{0} is inside a closed container",  # 2 walk to something inside a closed container
    "you are already close to {0}",  # 3
    "you are already in the {0}",  # 4
    "{0} cannot be grabbed",  # 5
    "you are already holding {0}",  # 6
    "you are not close to {0}",  # 7
    "your hands are full",  # 8
    "you are not holding {0}",  # 9
    "you cannot put things on {1}",  # 10
    "you cannot put things in {1}",  # 11
    "you are not close to {1}",  # 12
    "{1} is closed",  # 13
    "{0} cannot be opened",  # 14
    "{0} is already open",  # 15
    "{0} is already closed",  # 16
    "{0} has no switch",  # 17
    "{0} is already on",  # 18
    "{0} is already off",  # 19
    "{0} is inside a closed container",  # 20 grab from inside a closed container
)


@dataclass(frozen=True)
class Predicate:
    kind: str  # "on" | "in" | "switchedon"
    obj: int
    target: int = NO_ENTITY


@dataclass(frozen=True)
class Episode:
    """One randomized episode: the goal and the initial state."""

    task: str
    goal_index: int
    goal: tuple[Predicate, ...]
    initial_state: tuple
    seed: int


def _load_json(name: str) -> dict:
    return json.loads(resources.files("vias.training.household").joinpath("scenes", name).read_text())


class World:
    """One task in the house: static indices, transitions, observation text, goal test, planner."""

    def __init__(self, task: str, house: dict | None = None, tasks: dict | None = None):
        house = house or _load_json("house.json")
        spec = (tasks or _load_json("tasks.json"))["tasks"][task]
        self.task = task
        self.title = spec["title"]
        self.description = spec["description"]
        self.step_limit = int(spec["step_limit"])
        self.distractor_p = float(spec["distractor_p"])

        self.rooms = list(house["rooms"])
        furn = house["furniture"]
        smalls = list(spec["objects"]) + [d for d in spec["distractors"] if d not in spec["objects"]]
        self.names = self.rooms + [f["name"] for f in furn] + smalls
        self.index = {n: i for i, n in enumerate(self.names)}
        n_rooms, n_ent = len(self.rooms), len(self.names)
        self.n_rooms = n_rooms
        self.furniture = list(range(n_rooms, n_rooms + len(furn)))
        self.smalls = list(range(n_rooms + len(furn), n_ent))
        self.small_slot = {e: k for k, e in enumerate(self.smalls)}  # entity -> position in locs
        self.is_room = np.zeros(n_ent, bool)
        self.is_room[:n_rooms] = True
        props = {f["name"]: set(f["props"]) for f in furn}
        self.surface = np.array([props.get(n, set()) >= {"surface"} for n in self.names])
        self.container = np.array(["container" in props.get(n, ()) for n in self.names])
        self.openable = np.array(["openable" in props.get(n, ()) for n in self.names])
        self.switch = np.array(["switch" in props.get(n, ()) for n in self.names])
        self.grabbable = np.zeros(n_ent, bool)
        self.grabbable[self.smalls] = True
        self.furniture_room = {self.index[f["name"]]: self.rooms.index(f["room"]) for f in furn}
        self.room_furniture = [[e for e in self.furniture if self.furniture_room[e] == r] for r in range(n_rooms)]

        self.goals = [
            tuple(
                Predicate("switchedon", self.index[p[1]])
                if p[0] == "switchedon"
                else Predicate(p[0], self.index[p[1]], self.index[p[2]])
                for p in g
            )
            for g in spec["goals"]
        ]
        self.placements = {
            self.index[o]: [(REL_ON if r == "on" else REL_IN, self.index[f]) for r, f in cands]
            for o, cands in list(spec["objects"].items()) + list(spec["distractors"].items())
        }
        self.targets = [self.index[o] for o in spec["objects"]]
        self.distractors = [self.index[o] for o in spec["distractors"] if o not in spec["objects"]]
        pairs = [(a, b) for a, b in house["confusable"] if a in self.index and b in self.index]
        self.confusable: dict[int, list[int]] = {}
        for a, b in pairs:
            self.confusable.setdefault(self.index[a], []).append(self.index[b])
            self.confusable.setdefault(self.index[b], []).append(self.index[a])

        self._build_actions()
        self._dist_tables: dict[tuple, dict] = {}

    # --- actions ---------------------------------------------------------------------------------
    def _build_actions(self) -> None:
        acts: list[tuple[int, int, int]] = []
        ent = range(len(self.names))
        for e in ent:
            acts.append((V_WALK, e, NO_ENTITY))
        for o in self.smalls:
            acts.append((V_GRAB, o, NO_ENTITY))
        for o in self.smalls:
            for y in self.furniture:
                if self.surface[y]:
                    acts.append((V_PUTON, o, y))
                if self.container[y]:
                    acts.append((V_PUTIN, o, y))
        for e in self.furniture:
            if self.openable[e]:
                acts += [(V_OPEN, e, NO_ENTITY), (V_CLOSE, e, NO_ENTITY)]
            if self.switch[e]:
                acts += [(V_SWON, e, NO_ENTITY), (V_SWOFF, e, NO_ENTITY)]
        self.actions = acts
        self.action_index = {a: i for i, a in enumerate(acts)}
        self.n_actions = len(acts)
        self.action_verb = np.array([a[0] for a in acts], np.int64)
        # Argument slots for the Q heads: 0 is "none", entity e is e + 1.
        self.action_arg0 = np.array([a[1] + 1 for a in acts], np.int64)
        self.action_arg1 = np.array([a[2] + 1 for a in acts], np.int64)
        self.action_texts = [self.action_text(i) for i in range(self.n_actions)]

    def action_text(self, a: int) -> str:
        v, x, y = self.actions[a]
        return TEMPLATES[VERBS[v]].format(self.names[x], self.names[y] if y >= 0 else "")

    # --- episodes --------------------------------------------------------------------------------
    def sample_episode(self, seed: int) -> Episode:
        """Goal variant, placements, distractor presence and start room, all from ``seed``."""
        rng = np.random.default_rng([seed, 0x40E])
        gi = int(rng.integers(len(self.goals)))
        goal = self.goals[gi]
        goal_objs = {p.obj for p in goal}
        locs = [REL_NOWHERE] * len(self.smalls)
        for o in self.smalls:
            present = o in goal_objs or (rng.random() < (self.distractor_p if o in self.distractors else 0.8))
            cands = self.placements[o]
            rel, parent = cands[int(rng.integers(len(cands)))]
            if present:
                locs[self.small_slot[o]] = parent * 4 + rel
        room = int(rng.integers(self.n_rooms))
        state = (room, NO_ENTITY, (), tuple(locs), 0, 0)
        if self.is_goal(goal, state):  # drawn already solved: redraw from another seed (Episode.seed is then the redraw's)
            return self.sample_episode(seed + 7919)
        return Episode(self.task, gi, goal, state, seed)

    def random_state(self, rng: np.random.Generator) -> tuple[int, tuple]:
        """(goal_index, state) drawn broadly, not by acting: any goal variant, objects on or in any
        furniture or held, containers open or closed, switches on or off, the agent anywhere.
        These are the "randomly generated observations" of value initialization; the goal may hold."""
        gi = int(rng.integers(len(self.goals)))
        goal_objs = {p.obj for p in self.goals[gi]}
        supports = [(REL_ON, f) for f in self.furniture if self.surface[f]] + [
            (REL_IN, f) for f in self.furniture if self.container[f]
        ]
        locs, held = [REL_NOWHERE] * len(self.smalls), []
        for o in self.smalls:
            if o not in goal_objs and rng.random() > self.distractor_p:
                continue
            u = rng.random()
            if u < 0.25 and len(held) < HANDS:
                held.append(o)
                locs[self.small_slot[o]] = REL_HELD
                continue
            cands = self.placements[o] if u < 0.7 else supports
            rel, parent = cands[int(rng.integers(len(cands)))]
            locs[self.small_slot[o]] = parent * 4 + rel
        open_mask = sum(1 << f for f in self.furniture if self.openable[f] and rng.random() < 0.25)
        on_mask = sum(1 << f for f in self.furniture if self.switch[f] and rng.random() < 0.25)
        room = int(rng.integers(self.n_rooms))
        state = (room, NO_ENTITY, tuple(sorted(held)), tuple(locs), open_mask, on_mask)
        near_choices = [x for x in self.room_furniture[room]] + [
            o for o in self.smalls if o not in held and self.visible(state, o)
        ]
        if near_choices and rng.random() < 0.75:
            state = (room, near_choices[int(rng.integers(len(near_choices)))], *state[2:])
        return gi, state

    # --- queries on a state ----------------------------------------------------------------------
    def loc(self, state: tuple, o: int) -> tuple[int, int]:
        v = state[3][self.small_slot[o]]
        return v & 3, v >> 2

    def entity_room(self, state: tuple, e: int) -> int:
        """Room of an entity, -1 when absent; held objects are in the agent's room."""
        if e < self.n_rooms:
            return e
        if e in self.furniture_room:
            return self.furniture_room[e]
        rel, parent = self.loc(state, e)
        if rel == REL_NOWHERE:
            return -1
        if rel == REL_HELD:
            return state[0]
        return self.furniture_room[parent]

    def visible(self, state: tuple, e: int) -> bool:
        """In the agent's room and not inside a closed container (held objects count as visible)."""
        if e < self.n_rooms:
            return True
        if e in self.furniture_room:
            return self.furniture_room[e] == state[0]
        rel, parent = self.loc(state, e)
        if rel == REL_NOWHERE:
            return False
        if rel == REL_HELD:
            return True
        if self.furniture_room[parent] != state[0]:
            return False
        return rel == REL_ON or not self.openable[parent] or bool(state[4] >> parent & 1)

    def is_goal(self, goal: tuple[Predicate, ...], state: tuple) -> bool:
        return all(self.holds(p, state) for p in goal)

    def holds(self, p: Predicate, state: tuple) -> bool:
        if p.kind == "switchedon":
            return bool(state[5] >> p.obj & 1)
        rel, parent = self.loc(state, p.obj)
        return parent == p.target and rel == (REL_ON if p.kind == "on" else REL_IN)

    def n_satisfied(self, goal: tuple[Predicate, ...], state: tuple) -> int:
        return sum(self.holds(p, state) for p in goal)

    # --- transitions -----------------------------------------------------------------------------
    def check(self, state: tuple, a: int) -> int:
        """Reason code: OK when the action's preconditions hold in ``state``."""
        v, x, y = self.actions[a]
        room, near, held = state[0], state[1], state[2]
        if v == V_WALK:
            if x < self.n_rooms:
                return 4 if (room == x and near == NO_ENTITY) else OK
            if x in held:
                return 6
            if self.entity_room(state, x) != room:
                return 1
            if not self.visible(state, x):
                return 2
            return 3 if near == x else OK
        if v == V_GRAB:
            if not self.grabbable[x]:
                return 5
            if x in held:
                return 6
            rel, parent = self.loc(state, x)
            if rel == REL_NOWHERE or self.furniture_room[parent] != room:
                return 1
            if near != x and near != parent:
                return 7
            if rel == REL_IN and self.openable[parent] and not state[4] >> parent & 1:
                return 20
            return 8 if len(held) >= HANDS else OK
        if v in (V_PUTON, V_PUTIN):
            if x not in held:
                return 9
            if v == V_PUTON and not self.surface[y]:
                return 10
            if v == V_PUTIN and not self.container[y]:
                return 11
            if near != y:
                return 12
            if v == V_PUTIN and self.openable[y] and not state[4] >> y & 1:
                return 13
            return OK
        # open / close / switch: furniture, agent close to it
        if v in (V_OPEN, V_CLOSE) and not self.openable[x]:
            return 14
        if v in (V_SWON, V_SWOFF) and not self.switch[x]:
            return 17
        if near != x:
            return 7
        if v == V_OPEN:
            return 15 if state[4] >> x & 1 else OK
        if v == V_CLOSE:
            return OK if state[4] >> x & 1 else 16
        if v == V_SWON:
            return 18 if state[5] >> x & 1 else OK
        return OK if state[5] >> x & 1 else 19

    def apply(self, state: tuple, a: int) -> tuple[tuple, int]:
        """(next_state, reason). A failed action returns the same state object."""
        reason = self.check(state, a)
        if reason != OK:
            return state, reason
        v, x, y = self.actions[a]
        room, near, held, locs, open_mask, on_mask = state
        if v == V_WALK:
            if x < self.n_rooms:
                return (x, NO_ENTITY, held, locs, open_mask, on_mask), OK
            return (room, x, held, locs, open_mask, on_mask), OK
        if v == V_GRAB:
            locs = list(locs)
            parent = locs[self.small_slot[x]] >> 2
            locs[self.small_slot[x]] = REL_HELD  # parent 0, relation held
            if near == x:  # the agent stays close to where the object was
                near = parent
            return (room, near, tuple(sorted(held + (x,))), tuple(locs), open_mask, on_mask), OK
        if v in (V_PUTON, V_PUTIN):
            locs = list(locs)
            locs[self.small_slot[x]] = y * 4 + (REL_ON if v == V_PUTON else REL_IN)
            return (room, near, tuple(e for e in held if e != x), tuple(locs), open_mask, on_mask), OK
        if v == V_OPEN:
            return (room, near, held, locs, open_mask | 1 << x, on_mask), OK
        if v == V_CLOSE:
            return (room, near, held, locs, open_mask & ~(1 << x), on_mask), OK
        if v == V_SWON:
            return (room, near, held, locs, open_mask, on_mask | 1 << x), OK
        return (room, near, held, locs, open_mask, on_mask & ~(1 << x)), OK

    def valid_actions(self, state: tuple) -> list[int]:
        """Indices of every action whose preconditions hold, built from the agent's surroundings
        (not by testing all actions: tests check it against :meth:`check` on every action)."""
        room, near, held, locs, open_mask, on_mask = state
        ai = self.action_index
        out = [ai[(V_WALK, r, NO_ENTITY)] for r in range(self.n_rooms) if not (r == room and near == NO_ENTITY)]
        for f in self.room_furniture[room]:
            if f != near:
                out.append(ai[(V_WALK, f, NO_ENTITY)])
        hands_free = len(held) < HANDS
        for o in self.smalls:
            v = locs[self.small_slot[o]]
            rel, parent = v & 3, v >> 2
            if rel == REL_NOWHERE or rel == REL_HELD or self.furniture_room[parent] != room:
                continue
            if rel == REL_IN and self.openable[parent] and not open_mask >> parent & 1:
                continue
            if o != near:
                out.append(ai[(V_WALK, o, NO_ENTITY)])
            if hands_free and (near == o or near == parent):
                out.append(ai[(V_GRAB, o, NO_ENTITY)])
        if near >= 0 and not self.grabbable[near]:
            for o in held:
                if self.surface[near]:
                    out.append(ai[(V_PUTON, o, near)])
                if self.container[near] and (not self.openable[near] or open_mask >> near & 1):
                    out.append(ai[(V_PUTIN, o, near)])
            if self.openable[near]:
                out.append(ai[(V_CLOSE if open_mask >> near & 1 else V_OPEN, near, NO_ENTITY)])
            if self.switch[near]:
                out.append(ai[(V_SWOFF if on_mask >> near & 1 else V_SWON, near, NO_ENTITY)])
        out.sort()
        return out

    # --- text ------------------------------------------------------------------------------------
    def goal_text(self, goal: tuple[Predicate, ...]) -> str:
        return ". ".join(self.predicate_text(p) for p in goal)

    def predicate_text(self, p: Predicate) -> str:
        if p.kind == "switchedon":
            return f"{self.names[p.obj]} switchedon"
        return f"{self.names[p.obj]} {'on' if p.kind == 'on' else 'inside'} {self.names[p.target]}"

    def reason_text(self, a: int, reason: int) -> str:
        _, x, y = self.actions[a]
        return REASONS[reason].format(self.names[x], self.names[y] if y >= 0 else "")

    def render(self, goal: tuple[Predicate, ...], state: tuple, last_action: int = -1, reason: int = OK) -> str:
        """The observation text: goal, location, what is held, what is visible, last action result.

        One line per section, clauses separated by '. '; the tokenizer relies on this layout.
        """
        return join_sections(self.render_sections(goal, state, last_action, reason))

    def render_sections(self, goal: tuple[Predicate, ...], state: tuple, last_action: int = -1,
                        reason: int = OK) -> tuple[list[str], ...]:
        """The clauses of each section of :meth:`render`, in order (the tokenizer's fast path)."""
        room, near, held, locs, open_mask, on_mask = state
        n = self.names
        seen: list[str] = []
        for f in self.room_furniture[room]:
            words = n[f]
            if self.openable[f]:
                words += " open" if open_mask >> f & 1 else " closed"
            if self.switch[f]:
                words += " switchedon" if on_mask >> f & 1 else " switchedoff"
            seen.append(words)
        for o in self.smalls:
            v = locs[self.small_slot[o]]
            rel, parent = v & 3, v >> 2
            if rel in (REL_NOWHERE, REL_HELD) or self.furniture_room[parent] != room:
                continue
            # Like VirtualHome's scene graph, contents of closed containers are listed (the room is
            # what the agent observes); reaching them still needs the container opened.
            seen.append(f"{n[o]} {'on' if rel == REL_ON else 'inside'} {n[parent]}")
        location = [n[room], f"close to {n[near]}"] if near >= 0 else [n[room]]
        holding = [n[o] for o in held] if held else ["nothing"]
        if last_action < 0:
            last = ["none"]
        elif reason == OK:
            last = [self.action_texts[last_action], "ok"]
        else:
            last = [self.action_texts[last_action], f"failed: {self.reason_text(last_action, reason)}"]
        return [self.predicate_text(p) for p in goal], location, holding, seen, last

    # --- planner: optimal number of remaining steps ----------------------------------------------
    def _relevant(self, goal: tuple[Predicate, ...], state: tuple) -> frozenset[int]:
        keep = set()
        for p in goal:
            keep.add(p.obj)
            if p.target >= 0:
                keep.add(p.target)
            if p.kind != "switchedon":
                rel, parent = self.loc(state, p.obj)
                if rel in (REL_ON, REL_IN):
                    keep.add(parent)
        return frozenset(keep)

    def project(self, goal: tuple[Predicate, ...], state: tuple) -> tuple:
        """Forget what cannot change the optimal plan length: absent/unheld distractors, the
        open/switch state of irrelevant furniture, closeness to an irrelevant entity."""
        keep = self._relevant(goal, state)
        room, near, held, locs, open_mask, on_mask = state
        goal_objs = {p.obj for p in goal}
        locs = tuple(
            v if (o in goal_objs or v & 3 == REL_HELD) else REL_NOWHERE for o, v in zip(self.smalls, locs, strict=True)
        )
        keep_mask = sum(1 << e for e in keep)
        return (room, near if near in keep else NO_ENTITY, held, locs, open_mask & keep_mask, on_mask & keep_mask)

    def _planner_actions(self, goal: tuple[Predicate, ...], state: tuple) -> list[int]:
        keep = self._relevant(goal, state)
        out = []
        for a in self.valid_actions(state):
            v, x, y = self.actions[a]
            if v == V_WALK and (x < self.n_rooms or x in keep):
                out.append(a)
            elif v == V_GRAB and x in keep:
                out.append(a)
            elif v in (V_PUTON, V_PUTIN) and y in keep:
                out.append(a)
            elif v in (V_OPEN, V_CLOSE, V_SWON, V_SWOFF) and x in keep:
                out.append(a)
        return out

    def distance(self, goal: tuple[Predicate, ...], state: tuple) -> float:
        """Optimal number of remaining steps to the goal (inf if unreachable).

        Breadth-first search over task-relevant actions on projected states; every region explored
        is solved completely (backward Dijkstra from goal states and already-solved states) and
        memoized per goal, so repeated queries are dictionary lookups.
        """
        table = self._dist_tables.setdefault(goal, {})
        start = self.project(goal, state)
        d = table.get(start)
        if d is not None:
            return d
        # Forward closure over unsolved projected states.
        succ: dict[tuple, list[tuple]] = {}
        frontier = [start]
        succ[start] = []
        while frontier:
            nxt = []
            for s in frontier:
                out = []
                for a in self._planner_actions(goal, s):
                    t = self.project(goal, self.apply(s, a)[0])
                    out.append(t)
                    if t not in succ and t not in table:
                        succ[t] = []
                        nxt.append(t)
                succ[s] = out
            frontier = nxt
        # Backward Dijkstra (unit steps) seeded by goal states and solved boundary states.
        pred: dict[tuple, list[tuple]] = {s: [] for s in succ}
        dist: dict[tuple, float] = {}
        heap: list[tuple[float, int, tuple]] = []
        tie = 0
        for s, outs in succ.items():
            if self.is_goal(goal, s):
                heap.append((0.0, tie, s))
                tie += 1
                continue
            best = float("inf")
            for t in outs:
                if t in succ:
                    pred[t].append(s)
                else:
                    best = min(best, 1.0 + table[t])
            if best < float("inf"):
                heap.append((best, tie, s))
                tie += 1
        heapq.heapify(heap)
        while heap:
            d, _, s = heapq.heappop(heap)
            if s in dist:
                continue
            dist[s] = d
            for p in pred[s]:
                if p not in dist and not self.is_goal(goal, p):
                    tie += 1
                    heapq.heappush(heap, (d + 1.0, tie, p))
        for s in succ:
            table[s] = dist.get(s, float("inf"))
        return table[start]


def join_sections(sections) -> str:
    """Observation text from :meth:`World.render_sections`."""
    g, at, hold, seen, last = sections
    return (
        f"Goal: {'. '.join(g)}.\n"
        f"Location: {'. '.join(at)}.\n"
        f"Holding: {'. '.join(hold)}.\n"
        f"You see: {'. '.join(seen)}.\n"
        f"Last action: {'. '.join(last)}."
    )


@cache
def load_world(task: str) -> World:
    return World(task)


TASKS = ("setup_table", "prepare_food", "turn_on_tv")
