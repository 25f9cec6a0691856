"""Parsing critic answers. Total functions: any text in, a value in [0, 1] or a reason out.

The paper's rule (III.A): keep numeric answers in [0, 1], discard anything non-numeric or out of
range and substitute a fallback. The parser is deliberately strict: an answer with several
numbers in it ("0.3, maybe 0.6") is ambiguous and discarded rather than guessed at, and so is
one with a number glued to other characters ("1.5x", "0.3-0.5"), because a wrong value shapes
training silently while a fallback is at least counted.
"""

from __future__ import annotations

import math
import re
import unicodedata
from dataclasses import dataclass

# Numbers are read word by word. A word is a run of letters, digits and underscores of any script
# and ".", with a sign or dash inside it only where a digit or "." follows ("0.3-0.5", "1e-1",
# "\u22120.3"; in "0.7-ish" or "0.7\u2014the robot" the dash separates). A word that starts with a
# letter or "_" is a name ("s1", "GPT-4", "v_1") and an ordinal ("2nd") is not a value: both are
# skipped. Any other word with a digit in it must be a plain number, optionally followed by full
# stops ("0.7.", "0.7..."), or the answer is refused. So "1.5x" is never read as 1 (nor "0.85x" as
# 0), "0.3-0.5" is no value and a number after a Unicode minus or dash keeps its sign: a regex that
# skipped the glued characters would read a part of the word, i.e. a number that was never written.
_SIGNS = "+\\-\u2010\u2011\u2012\u2013\u2014\u2015\u2212\ufe63\uff0d"
_WORD = re.compile(rf"(?:[\w.]|[{_SIGNS}](?=[0-9.]))+")
_PLAIN_NUMBER = re.compile(r"[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?", re.ASCII)
_ORDINAL = re.compile(r"[0-9]+(?:st|nd|rd|th)", re.ASCII | re.IGNORECASE)
_DIGIT = re.compile(r"[0-9]")
_PERCENT = ("%", "percent", "per cent", "per-cent", "pct", "\u2030", "per mille", "per-mille", "permille")
# a remark that says what scale the number is on ("1 (out of 10)", "0.5 (%)") is never set aside
_SCALE_NOTE = re.compile(r"out\s+of\s+[0-9]|%|\uff05|\u2030|percent|per[\s-]?cent|pct|per[\s-]?mille|/\s*[0-9]", re.IGNORECASE)
# parse_choice: a leading number that starts a range or a list of alternatives ("2-3", "2 or 3")
_NUMBER_WORDS = r"(?:[0-9]|(?:one|two|three|four|five|six|seven|eight|nine|ten)\b)"
_ALTERNATIVES = re.compile(
    rf"\s*(?:(?:[-\u2013\u2014/,;&+]\s*)?(?:or|and|to)\b\s*(?:maybe|perhaps|possibly)?\s*{_NUMBER_WORDS}"
    rf"|[-\u2013\u2014/,;&+]\s*{_NUMBER_WORDS}|\s*\n\s*[0-9])",
    re.IGNORECASE)
# parse_choice's "leading number wins": an integer at the start, not the front of "2.5" or "2x"
_LEADING_INT = re.compile(r"([0-9]+)(?!\w|\.[0-9])")


@dataclass(frozen=True)
class _Number:
    token: str  # the number as written, without the full stops after it
    end: int  # where it ends in the text


def _numbers(text: str) -> tuple[list[_Number], str | None]:
    """The plain numbers written in ``text``, and the first word that has a digit in it but is
    neither a plain number, a name nor an ordinal (None when there is none)."""
    found = []
    for m in _WORD.finditer(text):
        word = m.group(0)
        if not _DIGIT.search(word) or word[0].isalpha() or word[0] == "_" or _ORDINAL.fullmatch(word):
            continue
        body = word.rstrip(".")  # full stops after the number end a sentence ("0.7.", "0.7...")
        if not _PLAIN_NUMBER.fullmatch(body):
            return found, word
        found.append(_Number(body, m.start() + len(body)))
    return found, None


def _is_percent(after: str) -> bool:
    """Whether the text right after a number makes it a percentage: "%", a full-width "\uff05" or the
    word, after any whitespace (a no-break space too). NFKC folds those variants; it is applied to
    this tail only, never to the number itself (it would turn "0.5\u00b2" into "0.52")."""
    tail = unicodedata.normalize("NFKC", after[:16]).lstrip().lstrip("([").lstrip().lower()  # "0.5 (%)" too
    return tail.startswith(_PERCENT)


# "1: 0.4", "Item 2 = 0.9", "3) 0.1", "4. 0.5", "- 5: 0.2", "**Item 2:** 0.5", "`3`: 0.1"; a bare "0.7"
# is not an index line because a period only separates when whitespace follows it. Markdown marks
# (* and `) are allowed around the index only: the rest of the line, the value, is parsed as
# written, so "1: 0.5*1" is two numbers, never 0.51.
_MARKS = r"[*`]*"
_INDEX_LINE = re.compile(
    rf"^\s*(?:[-*]\s*)?{_MARKS}(?:item\s*{_MARKS})?#?([0-9]{{1,6}}){_MARKS}\s*{_MARKS}"
    rf"(?::|\)|=|\.(?={_MARKS}\s)|-(?={_MARKS}\s)){_MARKS}\s*(.*)$",
    re.ASCII | re.IGNORECASE,
)


# a single item's own label ("Item 1"): never its value; set aside before a bare answer is read
_ITEM_LABEL = re.compile(r"\bitem\s*[*`]*\s*#?\s*1(?![0-9])", re.IGNORECASE)


@dataclass(frozen=True)
class ParsedValue:
    value: float | None  # None: invalid, use the fallback
    reason: str = ""  # why it is invalid
    raw: str = ""  # the part of the answer this value was read from

    @property
    def ok(self) -> bool:
        return self.value is not None


# "0.66  (4 steps from the goal)": the few-shot examples write each value followed by a remark in
# parentheses, so an answer may copy that form. One remark at the end, after a number, is set aside
# when it holds no rival value: every number in it is either outside [0, 1] or a whole count of
# steps, moves, actions, ticks or centimetres ("1 steps", "1 step(s)", "2 cm"), which the
# examples write next to their values. The remark may hold one level of parentheses of its own
# ("(4 step(s) from the door)"). "0.73  (3 steps from the goal)" and "0.90  (1 steps from the
# goal)" read 0.73 and 0.90; "Item 1 (0.42)", "1 step away (0.9)" or "0.5 (or 1 if held)" are read
# whole, and so refused as ambiguous; a remark alone, "(0.5)", is the answer itself.
_REMARK = re.compile(r"^(?P<head>.*?\S)\s*\((?P<remark>(?:[^()]|\([^()]*\))*)\)[\s.]*$", re.DOTALL)
_COUNT_UNIT = re.compile(r"\s*(?:steps?|step\(s\)|moves?|move\(s\)|actions?|action\(s\)|ticks?|tick\(s\)|cm|mm)\b",
                         re.IGNORECASE)
_WHOLE = re.compile(r"[0-9]+", re.ASCII)


def _rival_value(remark: str) -> bool:
    """Whether a remark holds something that could be the value instead (or an unreadable number)."""
    numbers, bad = _numbers(remark)
    if bad is not None or _SCALE_NOTE.search(remark):
        return True
    for n in numbers:
        if not 0.0 <= _to_float(n.token) <= 1.0:
            continue
        if _WHOLE.fullmatch(n.token) and _COUNT_UNIT.match(remark, n.end):
            continue  # "1 steps": a count, not a value
        return True
    return False


def parse_value(text: str | None) -> ParsedValue:
    """One value in [0, 1] from free text, or invalid."""
    if text is None:
        return ParsedValue(None, "no answer", "")
    if (m := _REMARK.match(text)) and _numbers(m["head"])[0] and not _rival_value(m["remark"]):
        head = _parse_plain(m["head"])  # once, not recursively: a long run of remarks stays linear
        return ParsedValue(head.value, head.reason, text)
    return _parse_plain(text)


def _parse_plain(text: str) -> ParsedValue:
    """parse_value without the remark rule."""
    numbers, bad = _numbers(text)
    if bad is not None:
        return ParsedValue(None, f"not a plain number: {bad!r}", text)
    tokens = [n.token for n in numbers]
    if not tokens:
        return ParsedValue(None, "non-numeric answer", text)
    values = {_to_float(t) for t in tokens}
    if len(values) > 1:
        return ParsedValue(None, f"ambiguous answer ({len(tokens)} numbers)", text)
    (value,) = values
    percent = next((n.token for n in numbers if _is_percent(text[n.end:])), None)
    if percent is not None:
        # "70%" is out of range, and "0.5%" is not 0.5: a percentage is never read as a value.
        return ParsedValue(None, f"out of range [0, 1]: a percentage ({percent}% or per mille), not a value", text)
    if not math.isfinite(value) or not 0.0 <= value <= 1.0:
        return ParsedValue(None, f"out of range [0, 1]: {tokens[0]}", text)
    return ParsedValue(float(value) + 0.0, "", text)  # + 0.0: "-0" reads as 0.0


def parse_batch(text: str | None, n_items: int) -> list[ParsedValue]:
    """Per-item values from one batched answer of numbered lines ``<i>: <value>``.

    The indices must be exactly 1..n_items, each once; otherwise the whole answer is rejected
    (every item invalid, reason "wrong item count"), since a missing or duplicated line means the
    remaining lines can not be trusted to be aligned with the items. A single-item request may
    also be answered with a bare number: with no line numbered 1, the whole answer is read as one
    value ("0 - the robot is far from the goal" is 0, not a line numbered 0).
    """
    if n_items < 1:
        raise ValueError("n_items must be >= 1")
    text = "" if text is None else text
    indexed: dict[int, list[str]] = {}
    for line in text.splitlines():
        m = _INDEX_LINE.match(line)
        if m:
            indexed.setdefault(int(m.group(1)), []).append(m.group(2))
    if n_items == 1 and 1 not in indexed:
        # "Item 1 (unclear)", "For item 1, I cannot say": the label is no value (it read 1.0)
        parsed = parse_value(_ITEM_LABEL.sub(" ", text))
        return [ParsedValue(parsed.value, parsed.reason, text)]
    found = sorted(i for i, rest in indexed.items() for _ in rest)
    if found != list(range(1, n_items + 1)):
        reason = f"wrong item count: expected answers for items 1..{n_items}, got {found[:20]}"
        return [ParsedValue(None, reason, text) for _ in range(n_items)]
    out = []
    for i in range(1, n_items + 1):
        (rest,) = indexed[i]
        parsed = parse_value(rest)
        out.append(ParsedValue(parsed.value, parsed.reason, rest))
    return out


@dataclass(frozen=True)
class ParsedChoice:
    index: int | None  # 0-based; None: invalid, use the fallback index
    reason: str = ""


def parse_choice(text: str | None, n_candidates: int) -> ParsedChoice:
    """A 1-based action number from free text, returned 0-based, or invalid.

    Accepted: an answer that starts with the number ("2", "2. grab plate"), or one that contains
    exactly one number ("I pick action 2").
    """
    if text is None:
        return ParsedChoice(None, "no answer")
    start = text.lstrip(" \t\r\n*#`([")
    lead = _LEADING_INT.match(start)
    if lead:  # the answer starts with the number: what follows is the model's comment on it
        if len(lead.group(1)) > 9:  # no action list is that long (and int() refuses > 4,300 digits)
            return ParsedChoice(None, f"action number {lead.group(1)[:12]}... outside 1..{n_candidates}")
        rest = start[lead.end():]
        if _ALTERNATIVES.match(rest):  # "2-3", "2 or 3", "2, 3": not one action
            return ParsedChoice(None, "ambiguous answer (a range or alternatives)")
        if _is_percent(rest):
            return ParsedChoice(None, f"not an action number: {lead.group(1)}%")
        return _choice(int(lead.group(1)), n_candidates)
    numbers, bad = _numbers(text)
    if bad is not None:
        return ParsedChoice(None, f"not a plain number: {bad!r}")
    if not numbers:
        return ParsedChoice(None, "non-numeric answer")
    if len(numbers) > 1:
        return ParsedChoice(None, f"ambiguous answer ({len(numbers)} numbers)")
    first = numbers[0].token
    value = _to_float(first)
    if not math.isfinite(value) or value != int(value):
        return ParsedChoice(None, f"not an action number: {first}")
    return _choice(int(value), n_candidates)


def _choice(number: int, n_candidates: int) -> ParsedChoice:
    if not 1 <= number <= n_candidates:
        return ParsedChoice(None, f"action number {number} outside 1..{n_candidates}")
    return ParsedChoice(number - 1)


def _to_float(token: str) -> float:
    try:
        return float(token)
    except (ValueError, OverflowError):  # pragma: no cover - the regex only admits float syntax
        return math.nan


def complete_batch(text: str, n_items: int) -> str | None:
    """Of an answer cut off at the token limit, the part that cannot have been cut: every line but
    the last, if those lines answer all ``n_items`` items (the cut fell in a trailer after them);
    None otherwise: a cut inside an item's line ("1: 0" of "1: 0.65") would read as another value."""
    lines = text.splitlines()
    head = "\n".join(lines[:-1])
    if head.strip() and all(p.ok for p in parse_batch(head, n_items)):
        return head
    return None


def complete_choice(text: str) -> str | None:
    """A choice answer cut off at the token limit, if its leading action number is whole: followed
    by a space, a closing bracket or markdown mark, or a full stop / colon / comma and a space ("2. East, because the" is
    action 2; a bare "1" could have been "12"). None otherwise."""
    t = text.lstrip(" \t\r\n*#`([")
    m = _LEADING_INT.match(t)
    if not m or m.end() >= len(t):
        return None
    rest = t[m.end():]
    if rest[0] in " \t\r\n)]*`" or (rest[0] in ".:,;" and len(rest) > 1 and rest[1].isspace()):
        return text
    return None
