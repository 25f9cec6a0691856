"""The household critic domain: few-shot examples, privileged values, confusable variants, make_critic."""

import numpy as np
import pytest

from vias.training.critic import CriticDomain, CriticItem, CriticMode, make_critic
from vias.training.household.domain import HouseholdDomain
from vias.training.household.env import Snapshot
from vias.training.household.world import TASKS


@pytest.mark.parametrize("task", TASKS)
def test_domain_protocol_and_three_examples(task):
    d = HouseholdDomain(task)
    assert isinstance(d, CriticDomain)
    for mode in CriticMode:
        ex = d.few_shot_examples(mode)
        assert len(ex) == 3
        assert all(0.0 <= e.value <= 1.0 for e in ex)
        assert all((e.action_text is not None) == (mode is CriticMode.Q) for e in ex)
    q = d.few_shot_examples(CriticMode.Q)
    assert q[2].value == 1.0 and q[1].value < q[2].value  # finishing action scores 1, the wasteful one lower


@pytest.mark.parametrize("task", TASKS)
def test_privileged_values_follow_the_optimal_plan(task):
    d = HouseholdDomain(task)
    w = d.world
    ep = w.sample_episode(3)
    plan = d.optimal_plan(ep.goal_index, ep.initial_state)
    s = ep.initial_state
    for k, a in enumerate(plan):
        snap = Snapshot(task, ep.goal_index, s)
        remaining = len(plan) - k
        assert d.privileged_value(CriticItem(snap), CriticMode.V) == pytest.approx(d.gamma**remaining)
        q_opt = d.privileged_value(CriticItem(snap, a), CriticMode.Q)
        assert q_opt == pytest.approx(d.gamma ** (remaining - 1))
        for b in w.valid_actions(s):  # nothing beats the plan's action
            assert d.privileged_value(CriticItem(snap, b), CriticMode.Q) <= q_opt + 1e-12
        s = w.apply(s, a)[0]


def test_confusable_variants_swap_similar_names():
    d = HouseholdDomain("setup_table")
    w = d.world
    ep = w.sample_episode(0)
    a = w.action_index[(2, w.index["plate"], w.index["kitchentable"])]  # put plate on kitchentable
    variants = d.confusable_variants(CriticItem(Snapshot("setup_table", ep.goal_index, ep.initial_state), a))
    texts = {d.describe_action(v.action) for v in variants}
    assert "put plate on kitchencounter" in texts and "put platter on kitchentable" in texts
    v_items = d.confusable_variants(CriticItem(Snapshot("setup_table", ep.goal_index, ep.initial_state)))
    assert v_items and all(v.action is None for v in v_items)


def test_simulated_critic_over_the_domain_is_close_to_privileged():
    d = HouseholdDomain("prepare_food")
    critic = make_critic("sim-clean", d, CriticMode.Q, seed=0)
    w = d.world
    rng = np.random.default_rng(0)
    items = []
    for _ in range(40):
        gi, s = w.random_state(rng)
        items.append(CriticItem(Snapshot("prepare_food", gi, s), w.valid_actions(s)[0]))
    res = critic.evaluate(items)
    truth = np.array([d.privileged_value(it, CriticMode.Q) for it in items])
    assert np.abs(res.values - truth).max() <= 0.006  # sim-clean answers in two decimals
    assert critic.backend_name.startswith("simulated")
