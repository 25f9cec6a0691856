"""Observation text -> clause tensor, the TDQN encoder's input.

The observation text is one line per section ("Goal:", "Location:", "Holding:", "You see:",
"Last action:") with clauses separated by ". ". Each clause becomes one row of ``WORDS`` word ids:
a section tag first, then the clause's words, zero-padded. A clause keeps its words together,
so "plate on kitchencounter" and "wineglass on kitchentable" stay bound (a bag of words would
not tell them from the swapped placement).

The vocabulary is the closed set of words the house and the tasks can emit, built from the scene
files; ``Tokenizer.to_json`` writes it beside an exported policy so a runtime can rebuild the
exact same tensor from text (unknown words map to ``<unk>``).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

import numpy as np

from vias.training.household.world import REASONS, TEMPLATES, _load_json

CLAUSES = 40  # rows per observation; the busiest room renders about 25
WORDS = 8  # ids per clause: section tag + up to 7 words
PAD, UNK = 0, 1
SECTIONS = {"goal:": "<goal>", "location:": "<at>", "holding:": "<hold>", "you see:": "<see>", "last action:": "<last>"}
_FIXED = ["close", "to", "nothing", "none", "ok", "failed", "open", "closed", "switchedon", "switchedoff", "on", "inside"]
_TAGS = tuple(SECTIONS.values())
_SPLIT = re.compile(r"[\s,:]+")


def _vocabulary() -> list[str]:
    house, tasks = _load_json("house.json"), _load_json("tasks.json")
    words = set(_FIXED) | set(house["rooms"]) | {f["name"] for f in house["furniture"]}
    for spec in tasks["tasks"].values():
        words |= set(spec["objects"]) | set(spec["distractors"])
    for text in list(REASONS) + list(TEMPLATES.values()):
        words |= {w for w in _SPLIT.split(text.replace("{0}", "").replace("{1}", "")) if w}
    return ["<pad>", "<unk>"] + sorted(SECTIONS.values()) + sorted(words)


@dataclass
class Tokenizer:
    vocab: list[str]
    clauses: int = CLAUSES
    words: int = WORDS

    def __post_init__(self) -> None:
        self.ids = {w: i for i, w in enumerate(self.vocab)}
        self._rows: dict[tuple[str, str], tuple[int, ...]] = {}  # (tag, clause) -> padded row

    @classmethod
    def default(cls) -> Tokenizer:
        return cls(_vocabulary())

    def encode(self, text: str) -> np.ndarray:
        """int64 [clauses, words]; raises if the text has more clauses than rows (never silently truncates)."""
        rows: list[tuple[int, ...]] = []
        for line in text.lower().splitlines():
            line = line.strip()
            for header, tag in SECTIONS.items():
                if line.startswith(header):
                    break
            else:
                continue
            for clause in line[len(header) :].strip().rstrip(".").split(". "):
                row = self._rows.get((tag, clause))
                if row is None:
                    row = self._rows[(tag, clause)] = self._clause_row(tag, clause)
                if row:
                    rows.append(row)
        if len(rows) > self.clauses:
            raise ValueError(f"observation has {len(rows)} clauses, more than {self.clauses}")
        out = np.zeros((self.clauses, self.words), np.int64)
        if rows:
            out[: len(rows)] = rows
        return out

    def encode_sections(self, sections) -> np.ndarray:
        """Fast path for text the world renders: the clauses of each section, in SECTIONS order.
        Equal to ``encode(text)`` of the same observation (tested)."""
        rows = []
        rows_cache = self._rows
        for tag, clauses in zip(_TAGS, sections):
            for clause in clauses:
                row = rows_cache.get((tag, clause))
                if row is None:
                    row = rows_cache[(tag, clause)] = self._clause_row(tag, clause)
                if row:
                    rows.append(row)
        if len(rows) > self.clauses:
            raise ValueError(f"observation has {len(rows)} clauses, more than {self.clauses}")
        out = np.zeros((self.clauses, self.words), np.int64)
        if rows:
            out[: len(rows)] = rows
        return out

    def _clause_row(self, tag: str, clause: str) -> tuple[int, ...]:
        ws = [w for w in _SPLIT.split(clause) if w]
        if not ws:
            return ()
        ids = ([self.ids[tag]] + [self.ids.get(w, UNK) for w in ws])[: self.words]
        return tuple(ids + [PAD] * (self.words - len(ids)))

    def to_json(self) -> str:
        return json.dumps(
            {
                "format": "vias-household-clauses-v1",
                "clauses": self.clauses,
                "words": self.words,
                "pad_id": PAD,
                "unk_id": UNK,
                "sections": SECTIONS,
                "rule": "lowercase; one line per section; strip the section header and the final '.'; "
                "split clauses on '. '; split words on whitespace, ',' and ':'; "
                "row = [section tag id] + word ids, truncated to `words`, zero-padded; rows zero-padded to `clauses`",
                "vocab": self.vocab,
            },
            indent=1,
        )

    @classmethod
    def from_json(cls, text: str) -> Tokenizer:
        d = json.loads(text)
        return cls(d["vocab"], d["clauses"], d["words"])
