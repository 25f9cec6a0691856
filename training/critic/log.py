"""The on-disk critic log that learners write and ``vias-critic audit`` reads.

Format: JSON Lines, one object per critic value used in training, file name ``critic_log.jsonl``
(anywhere under the run directory). Fields:

    step             int    learner step at which the value was used
    f                float  critic feedback in [0, 1] (the fallback if the answer was invalid)
    learned_value    float|null  the learner's own V(s) or Q(s, a) for the same item at that step
    observed_return  float|null  a return from that state to compare f with, null if unknown. The
                                 household learners write none; `vias-critic demo` writes the toy
                                 corridor's true value; VIAS-PPO writes the rollout's unshaped
                                 lambda-return target R, which bootstraps from V and is in
                                 VecNormalize-scaled units when rewards are normalised (so a pooled
                                 correlation over a long run mixes scales as the scale adapts)
    cache_hit        bool   answered from the cache
    parsed           bool   False: the fallback was substituted
    backend          str    e.g. "simulated:sim-noisy", "openai:gpt-4o"
    tokens_in        int    this item's share of the request's prompt tokens
    tokens_out       int    this item's share of the answer tokens
    prompt_sha256    str    (when the provenance or the prompt is given) sha256 of the exact prompt
    template_version str    (likewise) the prompt templates' version

The prompt texts themselves go, once each, to a sidecar ``critic_prompts.jsonl`` next to the log
(``critic_log_x.jsonl`` gets ``critic_prompts_x.jsonl``). The shared system part of a prompt is
stored once (``{"system_sha256", "system"}``), each prompt as ``{"prompt_sha256", "system_sha256",
"user"}``, so every logged value's exact prompt can be recovered after the run, even without a
cache file, at a few hundred bytes per distinct item. :func:`read_prompts` rebuilds the texts.

Unknown extra fields are kept by the reader and ignored by the audit.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from vias.training.critic.base import CriticResult, Provenance
from vias.training.critic.prompts import join_prompt, split_prompt

LOG_FILENAME = "critic_log.jsonl"
PROMPTS_FILENAME = "critic_prompts.jsonl"
FIELDS = ("step", "f", "learned_value", "observed_return", "cache_hit", "parsed", "backend", "tokens_in", "tokens_out")


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def prompts_path_for(log_path: str | os.PathLike) -> Path:
    """The prompt sidecar of a log file: critic_log.jsonl -> critic_prompts.jsonl."""
    log_path = Path(log_path)
    name = log_path.name
    if name.startswith("critic_log"):
        return log_path.with_name("critic_prompts" + name[len("critic_log"):])
    return log_path.with_name(log_path.stem + ".prompts.jsonl")


def _num(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _drop_torn_tail(path: Path) -> None:
    """Cut a file back to its last whole line. A run killed mid-write leaves a truncated last line;
    appending after it would glue the next record onto it, and the reader (which forgives only a
    torn *last* line) would then refuse the whole log. The torn part was never a whole record."""
    if not path.is_file():
        return
    with path.open("rb+") as fh:
        end = fh.seek(0, os.SEEK_END)
        pos = end
        while pos > 0:
            step = min(65536, pos)
            fh.seek(pos - step)
            chunk = fh.read(step)
            if pos == end and chunk.endswith(b"\n"):
                return  # whole lines only
            nl = chunk.rfind(b"\n")
            if nl >= 0:
                fh.truncate(pos - step + nl + 1)
                return
            pos -= step
        fh.truncate(0)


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
        self.prompts_path = prompts_path_for(path)
        if append:
            _drop_torn_tail(path)
            _drop_torn_tail(self.prompts_path)
        self._fh = path.open("a" if append else "w", encoding="utf-8", buffering=1)
        self._seen: set[str] = set()  # hashes already in the sidecar
        self._pfh = None
        if append and self.prompts_path.is_file():
            for rec in _iter_jsonl(self.prompts_path):
                self._seen.add(rec.get("prompt_sha256") or rec.get("system_sha256") or "")
        elif not append:
            self.prompts_path.unlink(missing_ok=True)

    def _record_prompt(self, prompt: str) -> str:
        """Put ``prompt`` in the sidecar (once) and return its sha256."""
        sha = _sha(prompt)
        if sha in self._seen:
            return sha
        if self._pfh is None:
            self._pfh = self.prompts_path.open("a", encoding="utf-8", buffering=1)
        parts = split_prompt(prompt)
        if parts is not None:  # join_prompt's shape: store the shared system part once
            system, user = parts
            sys_sha = _sha(system)
            if sys_sha not in self._seen:
                self._pfh.write(json.dumps({"system_sha256": sys_sha, "system": system}) + "\n")
                self._seen.add(sys_sha)
            self._pfh.write(json.dumps({"prompt_sha256": sha, "system_sha256": sys_sha, "user": user}) + "\n")
        else:
            self._pfh.write(json.dumps({"prompt_sha256": sha, "prompt": prompt}) + "\n")
        self._seen.add(sha)
        return sha

    def write(self, step: int, f: float, *, learned_value: float | None = None, observed_return: float | None = None,
              provenance: Provenance | None = None, cache_hit: bool | None = None, parsed: bool | None = None,
              backend: str | None = None, tokens_in: int | None = None, tokens_out: int | None = None,
              prompt: str | None = None) -> None:
        """One record. Pass ``provenance`` (or at least ``prompt``) to make the value's prompt recoverable."""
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
        prompt = prompt if prompt is not None else (p.prompt if p else None)
        if prompt is not None:
            # The prompt goes to the sidecar before the record that points at it.
            record["prompt_sha256"] = self._record_prompt(prompt)
            if p is not None:
                record["template_version"] = p.template_version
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
        if self._pfh is not None:
            self._pfh.close()

    def __enter__(self) -> CriticLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _iter_jsonl(file: Path) -> Iterator[dict[str, Any]]:
    with file.open(encoding="utf-8") as fh:
        for line in fh:
            if line.strip():
                try:
                    yield json.loads(line)
                except json.JSONDecodeError:  # a run killed mid-line; the record pointing here was not written
                    continue


def read_prompts(path: str | os.PathLike) -> dict[str, str]:
    """``{prompt_sha256: exact prompt}`` from the prompt sidecars of a log file or a run directory."""
    path = Path(path)
    files = [prompts_path_for(path)] if path.is_file() else sorted(path.rglob("critic_prompts*.jsonl"))
    files += sorted(path.rglob("*.prompts.jsonl")) if path.is_dir() else []
    systems: dict[str, str] = {}
    entries = []
    for file in files:
        if not file.is_file():
            continue
        for rec in _iter_jsonl(file):
            if "system" in rec:
                systems[rec["system_sha256"]] = rec["system"]
            elif "prompt_sha256" in rec:
                entries.append(rec)
    out = {}
    for rec in entries:
        text = rec["prompt"] if "prompt" in rec else (
            join_prompt(systems[rec["system_sha256"]], rec["user"]) if rec["system_sha256"] in systems else None)
        if text is not None and _sha(text) == rec["prompt_sha256"]:  # a damaged entry is left out, not trusted
            out[rec["prompt_sha256"]] = text
    return out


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
        raise FileNotFoundError(f"no {LOG_FILENAME} under {path} (a run that asked a critic writes one: VIAS and the "
                                f"household's shaped agents do, plain PPO and TDQN do not)")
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
