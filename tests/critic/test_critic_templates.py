"""Prompt templates: clear errors for bad fields, exactly three few-shot examples, stable text."""

from __future__ import annotations

import pytest

from vias.training.critic import CriticItem, CriticMode, DomainError, FewShotExample, TemplateError, make_critic
from vias.training.critic.prompts import PromptBuilder
from vias.training.critic.templates import TEMPLATE_DIR, TEMPLATE_VERSION, load_template, render, template_fields
from vias.training.critic.toy_domain import CorridorDomain, CorridorState


def test_every_template_file_loads_and_names_its_fields():
    names = sorted(p.stem for p in TEMPLATE_DIR.glob("*.txt"))
    assert {"critic_v", "critic_q", "example_v", "example_q", "item_v", "item_q", "request"} <= set(names)
    for name in names:
        load_template(name)
        assert template_fields(name), name


def test_missing_field_names_template_and_field():
    with pytest.raises(TemplateError, match=r"'item_q'.*'action'"):
        render("item_q", {"index": 1, "observation": "x"})


def test_unexpected_field_names_template_and_field():
    with pytest.raises(TemplateError, match=r"'item_v'.*unknown field 'actoin'"):
        render("item_v", {"index": 1, "observation": "x", "actoin": "y"})


def test_unknown_template_is_named():
    with pytest.raises(TemplateError, match="'critic_x'"):
        render("critic_x", {})


def test_prompt_has_task_three_examples_and_the_item():
    d = CorridorDomain()
    for mode in CriticMode:
        b = PromptBuilder(d, mode)
        item = d.items(mode)[3]
        prompt = b.item_prompt(item)
        assert d.task_text() in prompt
        assert prompt.count("\nValue: ") == 3  # three annotated few-shot examples, nothing more
        assert d.describe_observation(item.observation) in prompt
        assert "$" not in prompt  # no unrendered placeholder
        assert ("Action: " in prompt) == (mode is CriticMode.Q)
        assert 'Reply with exactly 1 line(s)' in prompt


def test_batched_request_numbers_items_and_asks_for_that_count():
    d = CorridorDomain()
    b = PromptBuilder(d, CriticMode.V)
    user = b.user(d.items(CriticMode.V)[:4])
    assert [f"Item {i}" in user for i in range(1, 6)] == [True] * 4 + [False]
    assert "exactly 4 line(s)" in user


class TwoExampleDomain(CorridorDomain):
    def few_shot_examples(self, mode):
        return list(super().few_shot_examples(mode))[:2]


class BadValueDomain(CorridorDomain):
    def few_shot_examples(self, mode):
        ex = list(super().few_shot_examples(mode))
        return ex[:2] + [FewShotExample("o", 1.5, action_text="a")]


@pytest.mark.parametrize("domain_cls, match", [(TwoExampleDomain, "exactly 3"), (BadValueDomain, "outside")])
def test_bad_few_shot_examples_fail_at_startup(domain_cls, match):
    with pytest.raises(DomainError, match=match):
        make_critic("sim-clean", domain_cls(), CriticMode.V)


def test_q_item_without_action_is_an_error():
    critic = make_critic("sim-clean", CorridorDomain(), CriticMode.Q)
    with pytest.raises(DomainError, match="needs an action"):
        critic.evaluate([CriticItem(CorridorState(2))])


def test_template_version_is_recorded():
    critic = make_critic("sim-clean", CorridorDomain(), CriticMode.V)
    p = critic.evaluate(CorridorDomain().items(CriticMode.V)[:1]).provenance[0]
    assert p.template_version == TEMPLATE_VERSION and TEMPLATE_VERSION


@pytest.fixture
def edited_templates(tmp_path, monkeypatch):
    """A copy of the template folder that a test may edit, used in place of the shipped one."""
    import shutil

    import vias.training.critic.templates as templates

    folder = tmp_path / "templates"
    folder.mkdir()
    for f in TEMPLATE_DIR.glob("*.txt"):
        shutil.copy(f, folder / f.name)
    monkeypatch.setattr(templates, "TEMPLATE_DIR", folder)
    load_template.cache_clear()
    yield folder
    load_template.cache_clear()


@pytest.mark.parametrize("name, old, new, match", [
    ("item_v", "$observation", "$obsrvation", r"'item_v'.*unknown field 'obsrvation'"),
    ("item_q", "$action", "", r"'item_q'.*field 'action' is missing"),
    ("request", "$count", "$$count", r"'request'.*field 'count' is missing"),
    ("critic_v", "Task: $task", "Task: $ task", r"'critic_v'.*line 2, column 7: invalid \$-placeholder"),
])
def test_an_edited_template_fails_at_startup_naming_template_and_field(edited_templates, name, old, new, match):
    path = edited_templates / f"{name}.txt"
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(TemplateError, match=match):
        make_critic("sim-clean", CorridorDomain(), CriticMode.Q if name == "item_q" else CriticMode.V)


def test_an_edited_template_is_used_and_changes_the_prompt(edited_templates):
    path = edited_templates / "item_v.txt"
    path.write_text(path.read_text().replace("Observation:", "Situation:"))
    d = CorridorDomain()
    prov = make_critic("sim-clean", d, CriticMode.V).evaluate(d.items(CriticMode.V)[:1]).provenance[0]
    assert "Situation: " in prov.prompt and prov.parsed
