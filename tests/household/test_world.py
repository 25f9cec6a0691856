"""The household world: preconditions, failed actions, masks, goals reachable, planner exactness."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from vias.training.household.domain import HouseholdDomain
from vias.training.household.env import HouseholdEnv
from vias.training.household.tokenizer import CLAUSES, Tokenizer
from vias.training.household.world import (
    NO_ENTITY,
    OK,
    REL_HELD,
    REL_IN,
    REL_ON,
    TASKS,
    V_GRAB,
    V_OPEN,
    V_PUTIN,
    V_PUTON,
    V_SWON,
    V_WALK,
    load_world,
)


def act(w, verb, x, y=None):
    return w.action_index[(verb, w.index[x], w.index[y] if y else NO_ENTITY)]


def walk_to(env, name):
    w = env.world
    room = w.rooms[w.entity_room(env.state, w.index[name])]
    env.step(act(w, V_WALK, room))
    return env.step(act(w, V_WALK, name))


def test_failed_action_changes_nothing_and_says_why():
    env = HouseholdEnv("prepare_food")
    env.reset(options={"episode_seed": 3})
    w = env.world
    before = env.state
    # grab something while far away
    obs, r, term, trunc, info = env.step(act(w, V_GRAB, "cutleryfork"))
    assert env.state == before and r == 0 and not term
    assert info["failed_reason"] in info["text"]
    assert "failed" in info["text"]
    # inside a closed fridge: the apple or cupcake cannot be grabbed before opening, put-in fails on closed
    food = next(p.obj for p in env.episode.goal if w.names[p.obj] in ("apple", "cupcake", "cereal"))
    rel, parent = w.loc(env.state, food)
    assert rel == REL_IN
    walk_to(env, w.names[parent])
    before = env.state
    _, _, _, _, info = env.step(act(w, V_GRAB, w.names[food]))
    assert env.state == before and info["failed_reason"] == f"{w.names[food]} is inside a closed container"
    _, _, _, _, info = env.step(act(w, V_OPEN, w.names[parent]))
    assert info["failed_reason"] == ""
    _, _, _, _, info = env.step(act(w, V_GRAB, w.names[food]))
    assert info["failed_reason"] == "" and food in env.state[2]
    # putting on something you are not close to
    before = env.state
    _, _, _, _, info = env.step(act(w, V_PUTON, w.names[food], "kitchentable"))
    assert env.state == before and info["failed_reason"] == "you are not close to kitchentable"


def test_hands_full_and_wrong_templates():
    w = load_world("setup_table")
    goal_index, state = 0, None
    rng = np.random.default_rng(0)
    while state is None or len(state[2]) < 2:
        goal_index, state = w.random_state(rng)
    # two hands full: grabbing a third object fails with a reason, state unchanged
    for o in w.smalls:
        if o not in state[2]:
            a = w.action_index[(V_GRAB, o, NO_ENTITY)]
            s2, reason = w.apply(state, a)
            assert s2 is state and reason != OK
    # templates are grounded only over objects with the property; the rest are never actions
    assert (V_SWON, w.index["kitchentable"], NO_ENTITY) not in w.action_index
    assert (V_OPEN, w.index["sink"], NO_ENTITY) not in w.action_index
    far = (w.index["bathroom"], NO_ENTITY) + state[2:]
    a = act(w, V_SWON, "tv")
    assert w.reason_text(a, w.check(far, a)) == "you are not close to tv"


@pytest.mark.parametrize("task", TASKS)
def test_mask_equals_precondition_check_on_random_states(task):
    w = load_world(task)
    rng = np.random.default_rng(1)
    for _ in range(300):
        _, state = w.random_state(rng)
        brute = [a for a in range(w.n_actions) if w.check(state, a) == OK]
        assert w.valid_actions(state) == brute
        for a in brute[:5]:
            assert w.apply(state, a)[1] == OK


def scripted_plan(w, goal, state):
    """A hand-written (not necessarily optimal) plan: one predicate at a time."""
    plan = []

    def do(verb, x, y=NO_ENTITY):
        nonlocal state
        a = w.action_index[(verb, x, y)]
        state, reason = w.apply(state, a)
        assert reason == OK, (w.action_texts[a], w.reason_text(a, reason))
        plan.append(a)

    def go(e):
        room = w.entity_room(state, e)
        if state[0] != room:
            do(V_WALK, room)
        if state[1] != e:
            do(V_WALK, e)

    for p in goal:
        if p.kind == "switchedon":
            go(p.obj)
            do(V_SWON, p.obj)
            continue
        rel, parent = w.loc(state, p.obj)
        if rel != REL_HELD:
            go(parent)
            if rel == REL_IN and w.openable[parent] and not state[4] >> parent & 1:
                do(V_OPEN, parent)
            do(V_GRAB, p.obj)
        go(p.target)
        if p.kind == "in" and w.openable[p.target] and not state[4] >> p.target & 1:
            do(V_OPEN, p.target)
        do(V_PUTON if p.kind == "on" else V_PUTIN, p.obj, p.target)
    return plan, state


@pytest.mark.parametrize("task", TASKS)
def test_goal_reachable_by_scripted_and_planner_plans(task):
    w = load_world(task)
    dom = HouseholdDomain(task)
    lengths = []
    for seed in range(60):
        ep = w.sample_episode(seed)
        plan, final = scripted_plan(w, ep.goal, ep.initial_state)
        assert w.is_goal(ep.goal, final)
        d = w.distance(ep.goal, ep.initial_state)
        assert d <= len(plan)
        opt = dom.optimal_plan(ep.goal_index, ep.initial_state)
        s = ep.initial_state
        for a in opt:
            s, reason = w.apply(s, a)
            assert reason == OK
        assert w.is_goal(ep.goal, s) and len(opt) == d
        lengths.append(d)
    assert max(lengths) < w.step_limit


def test_planner_distance_matches_unrestricted_bfs():
    """The planner prunes actions and projects states; an exhaustive BFS over full states agrees."""
    w = load_world("setup_table")
    for seed in (0, 5):
        ep = w.sample_episode(seed)
        d = w.distance(ep.goal, ep.initial_state)
        frontier, seen, depth = [ep.initial_state], {ep.initial_state}, 0
        found = None
        while found is None and depth < d:
            depth += 1
            nxt = []
            for s in frontier:
                for a in w.valid_actions(s):
                    t = w.apply(s, a)[0]
                    if t not in seen:
                        if w.is_goal(ep.goal, t):
                            found = depth
                        seen.add(t)
                        nxt.append(t)
            frontier = nxt
        assert found == d


def _bfs_distance(w, goal, s0, limit):
    """Fewest actions from s0 to the goal by an exhaustive BFS over full states (None: more than limit)."""
    if w.is_goal(goal, s0):
        return 0
    frontier, seen = [s0], {s0}
    for depth in range(1, limit + 1):
        nxt = []
        for s in frontier:
            for a in w.valid_actions(s):
                t = w.apply(s, a)[0]
                if t in seen:
                    continue
                if w.is_goal(goal, t):
                    return depth
                seen.add(t)
                nxt.append(t)
        frontier = nxt
    return None


@pytest.mark.parametrize("task", TASKS)
def test_planner_distance_matches_bfs_on_the_random_states_value_initialization_labels(task):
    """D0's states come from World.random_state (objects held or in any furniture, containers open,
    any goal variant), which the episode starts above never reach; the critic's value there is
    gamma ** distance, so the planner must be exact there too. 25 states within 5 actions per task
    (BFS cost bounds the distance)."""
    w = load_world(task)
    rng = np.random.default_rng(123)
    checked = 0
    for _ in range(2000):
        gi, s = w.random_state(rng)
        d = w.distance(w.goals[gi], s)
        if not np.isfinite(d) or d > 5:
            continue
        assert _bfs_distance(w, w.goals[gi], s, int(d)) == d, (gi, s)
        checked += 1
        if checked == 25:
            break
    assert checked == 25


def test_same_seed_same_episode_and_reset_determinism():
    w = load_world("turn_on_tv")
    assert w.sample_episode(42) == w.sample_episode(42)
    assert len({w.sample_episode(s).initial_state for s in range(30)}) > 10
    a, b = HouseholdEnv("turn_on_tv"), HouseholdEnv("turn_on_tv")
    for seed in (0, 1):
        oa, ia = a.reset(seed=seed)
        ob, ib = b.reset(seed=seed)
        assert ia["text"] == ib["text"] and np.array_equal(oa["tokens"], ob["tokens"])


def test_distractors_with_similar_names_appear():
    w = load_world("setup_table")
    texts = " ".join(w.render(ep.goal, ep.initial_state) for ep in (w.sample_episode(s) for s in range(20)))
    assert "kitchencounter" in texts and "kitchentable" in texts
    names = {w.names[o] for o in w.distractors}
    assert names & {"platter", "waterglass", "cutleryknife"}
    assert w.confusable[w.index["kitchentable"]] == [w.index["kitchencounter"]]


@pytest.mark.parametrize("task", TASKS)
def test_gymnasium_check_env(task):
    check_env(HouseholdEnv(task), skip_render_check=True)


@pytest.mark.parametrize("task", TASKS)
def test_env_mask_matches_world_and_obs_in_space(task):
    env = HouseholdEnv(task)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    for _ in range(300):
        assert env.observation_space.contains(obs)
        assert list(np.flatnonzero(obs["action_mask"])) == env.world.valid_actions(env.state)
        assert np.array_equal(obs["tokens"], env.tokenizer.encode(env.render()))  # fast path == text path
        valid = np.flatnonzero(obs["action_mask"])
        obs, r, term, trunc, _ = env.step(int(valid[rng.integers(len(valid))]))
        assert env.subgoal_reward == 0 and r == (1.0 if term else 0.0)  # the sparse default: 1 on success only
        if term or trunc:
            obs, _ = env.reset()


def test_reward_success_and_truncation():
    env = HouseholdEnv("setup_table")
    dom = HouseholdDomain("setup_table")
    env.reset(options={"episode_seed": 7})
    plan = dom.optimal_plan(env.episode.goal_index, env.state)
    for k, a in enumerate(plan):
        _, r, term, trunc, info = env.step(a)
        assert term == (k == len(plan) - 1) and not trunc
    assert r == 1.0 and info["success"]
    env.reset(options={"episode_seed": 7})
    for t in range(env.world.step_limit):
        _, r, term, trunc, _ = env.step(0 if env.state[0] != 0 else 1)  # walk between rooms forever
    assert trunc and not term


def test_subgoal_reward_sums_to_one():
    env = HouseholdEnv("turn_on_tv", subgoal_reward=0.5)
    dom = HouseholdDomain("turn_on_tv")
    env.reset(options={"episode_seed": 11})
    total = sum(env.step(a)[1] for a in dom.optimal_plan(env.episode.goal_index, env.state))
    assert total == pytest.approx(1.0)


def test_tokenizer_roundtrip_and_capacity():
    tok = Tokenizer.default()
    again = Tokenizer.from_json(tok.to_json())
    for task in TASKS:
        w = load_world(task)
        rng = np.random.default_rng(2)
        for _ in range(200):
            gi, state = w.random_state(rng)
            text = w.render(w.goals[gi], state, 0, 7)
            t = tok.encode(text)
            assert np.array_equal(t, tok.encode_sections(w.render_sections(w.goals[gi], state, 0, 7)))
            assert t.shape == (CLAUSES, tok.words)
            assert np.array_equal(t, again.encode(text))
            assert (t == 1).sum() == 0  # no unknown words
    # binding: swapped placements give different tensors
    a = tok.encode("You see: plate on kitchentable. wineglass on kitchencounter.")
    b = tok.encode("You see: plate on kitchencounter. wineglass on kitchentable.")
    assert {tuple(r) for r in a} != {tuple(r) for r in b}
