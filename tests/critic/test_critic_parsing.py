"""The answer parser: examples of each rule, and properties over arbitrary text."""

from __future__ import annotations

import math
import random
import re
import unicodedata

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from vias.training.critic import CriticMode
from vias.training.critic.parsing import parse_batch, parse_choice, parse_value

SETTINGS = settings(max_examples=200, deadline=None, derandomize=True)


@pytest.mark.parametrize("text, value", [
    ("0.7", 0.7), (" 0.70\n", 0.7), ("Value: 0.25", 0.25), ("1", 1.0), ("0", 0.0), ("1.0", 1.0),
    (".5", 0.5), ("0.7.", 0.7), ("The value is 0.42.", 0.42), ("5e-1", 0.5), ("**0.9**", 0.9),
    # a dash that separates, trailing dots, names and ordinals with digits in them
    ("0.7...", 0.7), ("0.7\u2014the robot is next to the block", 0.7), ("0.7-ish", 0.7), ("0.7 (the 2nd best)", 0.7),
    ("s1: 0.5", 0.5), ("v_1 = 0.7", 0.7), ("GPT-4 says 0.7", 0.7), ("V=0.5", 0.5),
    # the few-shot examples' own form: a value, then a remark in parentheses (it used to be "ambiguous")
    ("0.73  (3 steps from the goal)", 0.73), ("Value: 0.66 (4 steps from the goal).", 0.66), ("0.5 (about 7 steps) ", 0.5),
    # a whole count of steps, moves, ticks or cm in the remark is no rival value (the household
    # examples' "(1 steps from the goal)" and the corridor's "(4 step(s) from the door)" were refused)
    ("0.90  (1 steps from the goal)", 0.9), ("0.66  (4 step(s) from the door)", 0.66), ("0.5 (about 1 step)", 0.5),
    ("0.81  (the block is held 2 cm up: one more short lift)", 0.81), ("0.9 (leaves 1 steps to the goal)", 0.9),
    # a slash or "out of" that names no scale is no scale note
    ("0.66 (4 steps from the goal/door)", 0.66), ("0.1 (12 cm out of reach)", 0.1),
    ("(0.5)", 0.5),  # a remark with nothing before it is the answer itself, read whole as before
    ("0.5" + " (x)" * 1000, 0.5),  # many remarks: linear, no recursion (it raised RecursionError)
])
def test_valid_values(text, value):
    p = parse_value(text)
    assert p.ok and p.value == pytest.approx(value)


@pytest.mark.parametrize("text, reason", [
    ("", "non-numeric"), ("high", "non-numeric"), ("N/A", "non-numeric"), ("nan", "non-numeric"),
    ("inf", "non-numeric"), ("1.5", "out of range"), ("-0.1", "out of range"), ("70%", "out of range"),
    ("1e999", "out of range"), ("0.3 or maybe 0.6", "ambiguous"), ("between 0 and 1: 0.4", "ambiguous"),
    ("gpt4 says yes", "non-numeric"), ("A-1.0", "non-numeric"),
    # a number glued to other characters is refused, never read in part ("1.5x" is not 1, "0.85x" not 0)
    ("1.5x", "not a plain number"), ("0.85x", "not a plain number"), ("0.9ish", "not a plain number"),
    ("0.7pts", "not a plain number"), ("0.5e", "not a plain number"), ("0.5\u00e9", "not a plain number"),
    ("0.3-0.5", "not a plain number"), ("0.3\u20130.5", "not a plain number"),
    # a number after a Unicode minus or dash is not read without its sign
    ("\u22120.3", "not a plain number"), ("\u20140.5", "not a plain number"), ("\u20100.3", "not a plain number"),
    ("\uff0d0.3", "not a plain number"),
    # percentages however they are written
    ("0.5\u00a0%", "percentage"), ("0.5\uff05", "percentage"), ("0.5 percent", "percentage"), ("0.5 per cent", "percentage"),
    ("0.5 pct", "percentage"), ("0.5 per-cent", "percentage"), ("50 (pct)", "out of range"),
    # a remark is only set aside after a number: alone, or with more text after it, the answer is read whole
    ("0.3 (maybe 0.6) or 0.4", "ambiguous"), ("0.5x (3 steps)", "not a plain number"),
    ("1.5 (3 steps)", "out of range"),
    # a remark holding a rival value is not set aside: a label or count before it is never read as the value
    ("Item 1 (0.42)", "ambiguous"), ("1 step away (0.9)", "ambiguous"), ("0 obstacles left (value 0.85)", "ambiguous"),
    ("(0.5) (0.6)", "ambiguous"), ("0.5 (or 1 if held)", "ambiguous"),
    ("0.5 (1.0 steps)", "ambiguous"), ("0.5 (1 (or 0.9))", "ambiguous"),
    # a remark that gives the scale is no remark to set aside; per mille is no value either
    ("1 (out of 10)", "ambiguous"), ("0.5 (%)", "percentage"), ("0.5 (percent)", "percentage"), ("0.8 (/10)", "ambiguous"),
    ("0.8 (8/10)", "ambiguous"),
    ("0.5\u2030", "percentage"), ("0.5 per mille", "percentage"), ("0.5, i.e. 0.5%", "percentage"), ("0.5 (0.3-0.4)", "not a plain number"),
])
def test_invalid_values(text, reason):
    p = parse_value(text)
    assert not p.ok and p.value is None and reason in p.reason


def test_a_bare_item_label_is_no_value():
    for text in ("Item 1", "**Item 1:**", "item #1", "Item 1 (unclear)", "Item 1?", "Item 1 \u2014 no idea", "Item 1 ...",
                 "Item 1\nI cannot tell.", "**Item 1**\nunclear", "For item 1, I cannot say.", "Item 1 (4 steps from the goal)"):
        assert not parse_batch(text, 1)[0].ok, text
    assert parse_batch("Item 1\n0.4", 1)[0].value == 0.4 and parse_batch("**Item 1** 0.3", 1)[0].value == 0.3
    assert parse_batch("Item 1: 0.4", 1)[0].value == 0.4 and parse_batch("0 - far from the goal", 1)[0].value == 0.0


def test_a_choice_that_names_a_range_or_alternatives_is_refused():
    for text in ("2-3", "2 - 3", "2/3", "2 or 3", "2 and 3", "2,3", "2, 3", "2 to 3", "2\u20133", "2%",
                 "2, or 3", "2 or maybe 3", "2\n3", "2 or three", "2; 3"):
        assert parse_choice(text, 4).index is None, text
    assert parse_choice("2" * 5000, 4).index is None  # no ValueError from int() on a huge number
    for text, index in (("2", 1), ("2. grab plate", 1), ("2, because 3 is worse", 1), ("2 - grab the plate", 1)):
        assert parse_choice(text, 4).index == index, text


def test_parse_value_none():
    assert parse_value(None).reason == "no answer"


def test_batch_examples():
    assert [p.value for p in parse_batch("1: 0.1\n2: 0.2\n3: 0.3", 3)] == [0.1, 0.2, 0.3]
    # numbering styles, surrounding prose, markdown, out-of-order lines
    text = "Here are my estimates:\n**Item 2:** 0.5\n1) 0.25\n- 3. 0.75\nDone."
    assert [p.value for p in parse_batch(text, 3)] == [0.25, 0.5, 0.75]
    assert parse_batch("0.6", 1)[0].value == 0.6  # a bare number answers a single item
    # ... also when it starts with a dash or bracket: without a line numbered 1 it is no item line
    # (it used to be "wrong item count", which is not cached, so re-asked and re-paid on every call)
    assert parse_batch("0 - the robot is far from the goal", 1)[0].value == 0.0
    assert parse_batch("1: 0.73  (3 steps from the goal)\n2: 0.5 (4 steps)", 2)[0].value == 0.73
    assert not parse_batch("1: far from the goal", 1)[0].ok  # numbered 1 with no value: no guess
    # markdown marks around the index are allowed; inside the value they are not dropped (they were:
    # "1: 0.5*1" read 0.51 and "1: 0.`7`5" read 0.75, numbers never written)
    assert [p.value for p in parse_batch("**1**: 0.4\n`2`: **0.5**\n* 3: 0.6", 3)] == [0.4, 0.5, 0.6]
    for text in ("**1.** 0.5\n**2.** 0.7", "*1.* 0.5\n*2.* 0.7", "`1.` 0.5\n`2.` 0.7", "**Item 1.** 0.5\n**Item 2.** 0.7",
                 "Item **1**: 0.5\nItem **2**: 0.7", "**1 -** 0.5\n**2 -** 0.7", "1 **-** 0.5\n2 **-** 0.7"):
        assert [p.value for p in parse_batch(text, 2)] == [0.5, 0.7], text
    for text in ("1: 0.5*1", "1: 0*0.5", "1: 0.`7`5"):
        assert not parse_batch(text, 1)[0].ok, text
    one_bad = parse_batch("1: 0.2\n2: lots", 2)
    assert one_bad[0].value == 0.2 and not one_bad[1].ok and "non-numeric" in one_bad[1].reason


@pytest.mark.parametrize("text", ["1: 0.1\n2: 0.2", "1: 0.1\n2: 0.2\n3: 0.3\n4: 0.4", "1: 0.1\n1: 0.2\n3: 0.3",
                                  "2: 0.1\n3: 0.2\n4: 0.3", "0.1\n0.2\n0.3", "0.1, 0.2, 0.3"])
def test_batch_wrong_count_rejects_every_item(text):
    out = parse_batch(text, 3)
    assert len(out) == 3 and all(not p.ok and "wrong item count" in p.reason for p in out)


def test_choice_examples():
    assert parse_choice("2", 3).index == 1
    assert parse_choice("2. grab plate (then put it on table 1)", 3).index == 1  # leading number wins
    assert parse_choice("I would pick action 3", 3).index == 2
    assert parse_choice("2. grab plate (the 1st one)", 3).index == 1  # what follows the leading number is not scanned
    for text, reason in [("grab plate", "non-numeric"), ("4", "outside"), ("0", "outside"), ("1.5", "not an action"), ("2x", "not a plain number"),
                         ("either 1 or 2", "ambiguous")]:
        c = parse_choice(text, 3)
        assert c.index is None and reason in c.reason


@SETTINGS
@given(st.text())
def test_parse_value_is_total_and_in_range(text):
    p = parse_value(text)
    if p.ok:
        assert isinstance(p.value, float) and math.isfinite(p.value) and 0.0 <= p.value <= 1.0
    else:
        assert p.value is None and p.reason


@SETTINGS
@given(st.text(), st.integers(min_value=1, max_value=20))
def test_parse_batch_is_total_and_in_range(text, n):
    out = parse_batch(text, n)
    assert len(out) == n
    for p in out:
        assert (p.value is None and p.reason) or (p.value is not None and 0.0 <= p.value <= 1.0)


@SETTINGS
@given(st.text(), st.integers(min_value=1, max_value=10))
def test_parse_choice_is_total_and_in_range(text, n):
    c = parse_choice(text, n)
    assert (c.index is None and c.reason) or (isinstance(c.index, int) and 0 <= c.index < n)


@SETTINGS
@given(st.lists(st.integers(min_value=0, max_value=1000), min_size=1, max_size=16), st.randoms(use_true_random=False),
       st.sampled_from(["{i}: {v}", "Item {i}: {v}", "{i}) {v}", "{i}. {v}", "  {i} = {v}"]))
def test_well_formed_batches_round_trip_in_any_line_order(millis, rnd, style):
    values = [m / 1000 for m in millis]
    lines = [style.format(i=i + 1, v=f"{v:.3f}") for i, v in enumerate(values)]
    rnd.shuffle(lines)
    out = parse_batch("\n".join(lines), len(values))
    assert [p.value for p in out] == pytest.approx(values)


@SETTINGS
@given(st.lists(st.integers(min_value=0, max_value=1000), min_size=2, max_size=16), st.data())
def test_dropping_or_duplicating_a_line_rejects_the_batch(millis, data):
    lines = [f"{i + 1}: {m / 1000:.3f}" for i, m in enumerate(millis)]
    k = data.draw(st.integers(min_value=0, max_value=len(lines) - 1))
    broken = lines[:k] + lines[k + 1:] if data.draw(st.booleans()) else lines + [lines[k]]
    random.Random(0).shuffle(broken)
    assert all(not p.ok for p in parse_batch("\n".join(broken), len(millis)))


def test_percentages_are_never_read_as_values():
    for text in ("0.5%", "50%", "0.5 %", "about 0.3%"):
        p = parse_value(text)
        assert p.value is None and "percentage" in p.reason, text
    (line,) = parse_batch("1: 70 %", 1)
    assert line.value is None and "percentage" in line.reason
    assert str(parse_value("-0").value) == "0.0"


_NON_NUMERIC = st.text(alphabet=st.characters(blacklist_categories=("Nd",), blacklist_characters=".+-%eE\uff05\ufe6a"), max_size=30)


@SETTINGS
@given(st.text())
def test_a_parsed_value_is_a_number_written_in_the_answer(text):
    """The parser never invents a value: an accepted value is one of the numbers in the text."""
    p = parse_value(text)
    if p.ok:
        written = {float(t) for t in re.findall(r"[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?", text)}
        assert p.value in written


@SETTINGS
@given(st.text(alphabet=st.sampled_from("0123456789.*`: -\n"), max_size=24) | st.text(max_size=24))
@example("0.5*1")
@example("0.`7`5")
@example("0*0.5")
def test_a_parsed_batch_value_is_a_number_written_in_its_line(rest):
    """The same for a batch line: an accepted value is a number written in the line, as written
    (the markdown marks were once dropped from the whole line, gluing "0.5*1" into 0.51)."""
    (p,) = parse_batch(f"1: {rest}", 1)
    if p.ok:
        written = {float(t) for t in re.findall(r"[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?", rest)}
        assert p.value in written


@SETTINGS
@given(_NON_NUMERIC, st.floats(allow_nan=False, allow_infinity=False).filter(lambda x: not 0.0 <= x <= 1.0),
       _NON_NUMERIC)
def test_an_out_of_range_number_is_never_accepted(before, x, after):
    assert not parse_value(f"{before} {x!r} {after}").ok


@SETTINGS
@given(_NON_NUMERIC, st.floats(allow_nan=False, allow_infinity=False).filter(lambda x: not 0.0 <= x <= 1.0),
       _NON_NUMERIC)
def test_an_out_of_range_number_glued_to_text_is_never_accepted(before, x, after):
    """No spaces around the number: the parser must not read a part of it ("1.5x" as 1)."""
    assert not parse_value(f"{before}{x!r}{after}").ok


def test_glued_numbers_in_a_batch_are_invalid_items():
    out = parse_batch("1: 1.5x\n2: 0.9ish\n3: 0.4", 3)
    assert [p.value for p in out] == [None, None, 0.4] and all("not a plain number" in p.reason for p in out[:2])


def _not_a_percent_word(text: str) -> bool:
    # "0.5 pct" is a percentage (refused); the alphabet already leaves out the "e" of "percent"
    return not unicodedata.normalize("NFKC", text).lstrip().lower().startswith("pct")


@SETTINGS
@given(_NON_NUMERIC, st.integers(min_value=0, max_value=1000), _NON_NUMERIC.filter(_not_a_percent_word))
def test_a_lone_in_range_number_in_prose_is_accepted(before, millis, after):
    assert parse_value(f"{before} {millis / 1000:.3f} {after}").value == pytest.approx(millis / 1000)


def _domains():
    from vias.training.critic.toy_domain import CorridorDomain
    from vias.training.household.domain import HouseholdDomain
    from vias.training.household.world import TASKS
    from vias.training.ned_domain import NedDomain

    yield from ((d, m) for d in [CorridorDomain()] for m in CriticMode)
    yield from ((HouseholdDomain(t), m) for t in TASKS for m in CriticMode)
    yield from ((NedDomain(t), CriticMode.V) for t in ("grab", "put"))


@pytest.mark.parametrize("domain, mode", list(_domains()), ids=lambda x: getattr(x, "name", str(x)))
def test_every_few_shot_answer_parses_to_its_value(domain, mode):
    """An LLM that copies the examples' answer form must be read: the value line of each few-shot
    example, as the prompt shows it, parses to that example's value, alone and as a batch line."""
    from vias.training.critic.prompts import _render_example

    for ex in domain.few_shot_examples(mode):
        (line,) = [ln for ln in _render_example(ex, mode).splitlines() if ln.startswith("Value: ")]
        answer = line.removeprefix("Value: ")
        assert parse_value(answer).value == pytest.approx(round(float(ex.value), 2)), answer
        assert parse_batch(f"1: {answer}", 1)[0].value == pytest.approx(round(float(ex.value), 2)), answer
