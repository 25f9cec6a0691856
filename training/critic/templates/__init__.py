"""Prompt templates for the critic: plain ``string.Template`` text files in this folder.

Each ``<name>.txt`` uses ``$field`` placeholders (``$$`` for a literal dollar sign). Rendering
checks the field set both ways: a placeholder with no value and a value with no placeholder are
both errors that name the template and the field, so a typo in an edited template fails at the
first prompt instead of silently sending ``$obsrvation`` to a paid API.

``TEMPLATE_VERSION`` is part of every cache key and every provenance record. Bump it whenever the
wording changes. (The cache key also contains the hash of the full rendered prompt, so a
forgotten bump can not serve an answer to a different prompt; the version makes the change
visible in logs and lets old cache rows be told apart.)
"""

from __future__ import annotations

import functools
import string
from collections.abc import Mapping
from pathlib import Path

TEMPLATE_VERSION = "vias-critic-prompts-1"

TEMPLATE_DIR = Path(__file__).resolve().parent


class TemplateError(ValueError):
    """A template could not be rendered: unknown template, missing field, or unexpected field."""


@functools.cache
def load_template(name: str) -> string.Template:
    path = TEMPLATE_DIR / f"{name}.txt"
    if not path.is_file():
        known = sorted(p.stem for p in TEMPLATE_DIR.glob("*.txt"))
        raise TemplateError(f"unknown prompt template {name!r} (looked for {path}; known: {known})")
    text = path.read_text(encoding="utf-8")
    # Files end with a newline for the editor's sake; the prompt should not.
    template = string.Template(text.rstrip("\n"))
    if not template.is_valid():
        bad = next(m for m in template.pattern.finditer(template.template) if m.group("invalid") is not None)
        at = bad.start()  # the "$" itself
        line = template.template.count("\n", 0, at) + 1
        col = at - (template.template.rfind("\n", 0, at) + 1) + 1
        snippet = template.template[at : at + 12].split("\n")[0]
        raise TemplateError(
            f"prompt template {name!r} ({path}) line {line}, column {col}: invalid $-placeholder near {snippet!r} "
            "(write $field or ${field}, and $$ for a literal dollar sign)"
        )
    return template


# The fields the critic fills in, per template. Checked when a critic is built, so an edited
# template with a misspelt or dropped field fails at start-up, not at the first item.
EXPECTED_FIELDS: dict[str, frozenset[str]] = {
    "critic_v": frozenset({"task", "examples"}),
    "critic_q": frozenset({"task", "examples"}),
    "example_v": frozenset({"observation", "value", "rationale"}),
    "example_q": frozenset({"observation", "action", "value", "rationale"}),
    "item_v": frozenset({"index", "observation"}),
    "item_q": frozenset({"index", "observation", "action"}),
    "request": frozenset({"items", "count"}),
    "choose_system": frozenset({"task", "examples"}),
    "choose_request": frozenset({"observation", "candidates"}),
}


def check_template(name: str) -> None:
    """Raise :class:`TemplateError` naming the template and the field if the fields are not as expected."""
    wanted = EXPECTED_FIELDS[name]
    have = template_fields(name)
    unknown = sorted(have - wanted)
    if unknown:
        raise TemplateError(f"prompt template {name!r}: unknown field {unknown[0]!r} (this template can use "
                            f"{sorted(wanted)})")
    missing = sorted(wanted - have)
    if missing:
        raise TemplateError(f"prompt template {name!r}: field {missing[0]!r} is missing (expected {sorted(wanted)})")


def template_fields(name: str) -> set[str]:
    return set(load_template(name).get_identifiers())


def render(name: str, fields: Mapping[str, object]) -> str:
    """Render template ``name`` with exactly the fields it names."""
    template = load_template(name)
    wanted = set(template.get_identifiers())
    given = set(fields)
    missing = sorted(wanted - given)
    if missing:
        raise TemplateError(f"prompt template {name!r}: no value for field {missing[0]!r} (missing: {missing})")
    unexpected = sorted(given - wanted)
    if unexpected:
        raise TemplateError(
            f"prompt template {name!r}: unknown field {unexpected[0]!r} (the template uses {sorted(wanted)})"
        )
    return template.substitute({k: str(v) for k, v in fields.items()})
