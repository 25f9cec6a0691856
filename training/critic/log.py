"""The on-disk critic log that learners write and ``vias-critic audit`` reads.

Format: JSON Lines, one object per critic value used in training, file name ``critic_log.jsonl``
(anywhere under the run directory). Fields:

    step             int    learner step at which the value was used
    f                float  critic feedback in [0, 1] (the fallback if the answer was invalid)
    learned_value    float|null  the learner's own V(s) or Q(s, a) for the same item at that step
    observed_return  float|null  the discounted return actually observed from that state (fill in
                                 at episode end; null if unknown, e.g. a truncated episode)
    cache_hit        bool   answered from the cache
    parsed           bool   False: the fallback was substituted
    backend          str    e.g. "simulated:sim-noisy", "openai:gpt-4o"
    tokens_in        int    this item's share of the request's prompt tokens
    tokens_out       int    this item's share of the answer tokens

Unknown extra fields are kept by the reader and ignored by the audit.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from vias.training.critic.base import CriticResult, Provenance

LOG_FILENAME = "critic_log.jsonl"
FIELDS = ("step", "f", "learned_value", "observed_return", "cache_hit", "parsed", "backend", "tokens_in", "tokens_out")


def _num(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


class CriticLogWriter:
    """Append critic records to ``<run_dir>/critic_log.jsonl`` (or to an explicit ``.jsonl`` path).

    Each record is one line, flushed as written, so a crashed run leaves a readable log.
    """

    def __init__(self, path: str | os.PathLike, *, append: bool = True):
        path = Path(path)
        if path.suffix != ".jsonl":
            path = path / LOG_FILENAME
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._fh = path.open("a" if append else "w", encoding="utf-8", buffering=1)

    def write(self, step: int, f: float, *, learned_value: float | None = None, observed_return: float | None = None,
              provenance: Provenance | None = None, cache_hit: bool | None = None, parsed: bool | None = None,
              backend: str | None = None, tokens_in: int | None = None, tokens_out: int | None = None) -> None:
        p = provenance
        record = {
            "step": int(step),
            "f": float(f),
            "learned_value": _num(learned_value),
            "observed_return": _num(observed_return),
            "cache_hit": bool(cache_hit if cache_hit is not None else (p.cache_hit if p else False)),
            "parsed": bool(parsed if parsed is not None else (p.parsed if p else True)),
            "backend": str(backend if backend is not None else (p.backend if p else "")),
            "tokens_in": int(tokens_in if tokens_in is not None else (p.tokens_in if p else 0)),
            "tokens_out": int(tokens_out if tokens_out is not None else (p.tokens_out if p else 0)),
        }
        self._fh.write(json.dumps(record) + "\n")

    def write_result(self, step: int, result: CriticResult, *, learned_values: Sequence[float] | None = None,
                     observed_returns: Sequence[float | None] | None = None) -> None:
        """One record per value of a :class:`CriticResult`."""
        n = len(result.values)
        for name, seq in (("learned_values", learned_values), ("observed_returns", observed_returns)):
            if seq is not None and len(seq) != n:
                raise ValueError(f"{name} has {len(seq)} entries for {n} critic values")
        for i in range(n):
            prov = result.provenance[i] if result.provenance else None
            # Provenance holds the exact float64 value; result.values went through float32.
            self.write(step, prov.value if prov is not None else float(result.values[i]),
                       learned_value=None if learned_values is None else learned_values[i],
                       observed_return=None if observed_returns is None else observed_returns[i],
                       provenance=prov)

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> CriticLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def find_logs(path: str | os.PathLike) -> list[Path]:
    path = Path(path)
    if path.is_file():
        return [path]
    if path.is_dir():
        return sorted(path.rglob("critic_log*.jsonl"))
    raise FileNotFoundError(f"no critic log at {path} (expected a {LOG_FILENAME} file or a run directory)")


def read_critic_log(path: str | os.PathLike) -> list[dict[str, Any]]:
    """All records from a log file, or from every ``critic_log*.jsonl`` under a run directory."""
    files = find_logs(path)
    if not files:
        raise FileNotFoundError(f"no {LOG_FILENAME} under {path}")
    out = []
    for file in files:
        out.extend(_iter_file(file))
    return out


def _iter_file(file: Path) -> Iterator[dict[str, Any]]:
    with file.open(encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                rec["f"] = float(rec["f"])
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                # A run killed mid-line leaves a truncated last line; anything else is a real error.
                if lineno == _count_lines(file) and not line.endswith("\n"):
                    return
                raise ValueError(f"{file}:{lineno}: not a critic log record ({exc})") from exc
            yield rec


def _count_lines(file: Path) -> int:
    with file.open(encoding="utf-8") as fh:
        return sum(1 for _ in fh)
