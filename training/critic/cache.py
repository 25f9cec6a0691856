"""SQLite answer cache shared by all critic backends.

Why SQLite in WAL mode: several training processes (seeds, sweeps) often share one cache file;
WAL lets them read concurrently while one writes, each write is an atomic transaction, and a
process killed mid-write leaves the previous state intact (the half-written transaction is rolled
back on the next open). A JSON file or pickle would need a lock and a rewrite per answer.

Rows are keyed by (backend, model, template_version, sha256(prompt)). A row is inserted only
after a complete answer has been received and parsed, with all rows of one batched answer in a
single transaction, so an interrupted run never leaves a partial row that a later run would use.
Transport failures (timeouts, 5xx after the retry bound) are never cached; a complete but
unparseable answer is, because asking again at temperature 0 returns the same text and costs
money again.

Every row also carries ``row_sha256``, a checksum over all its other columns. SQLite's own
``PRAGMA quick_check`` (run on every open) catches a damaged page structure, but not a flipped
byte inside a stored value: such a row would read back as a different, plausible value. The
checksum catches that: a row that fails it raises :class:`CacheError` naming the file instead of
being used. ``vias-critic cache verify`` checks every row (and runs ``PRAGMA integrity_check``).

A prompt's system part (the task text and the three few-shot examples: ~1.9 kB of a ~2.3 kB Ned
V prompt, the same for every item of a run) is stored once, in ``prompt_systems``; a row keeps its
user part and the system part's sha256 (schema 3). Without that, a 450k-step VIAS-PPO run wrote a
2 GB cache of the same few-shot text repeated 450k times. The checksum still covers the whole
prompt as rebuilt on read, so a damaged system part fails every row that uses it. Rows written by
schema 1 or 2 keep their whole prompt (``system_sha256`` empty) and stay valid; exporting a cache
and importing it into a fresh file stores them split.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sqlite3
import threading
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

from vias.training.critic.prompts import join_prompt, split_prompt

SCHEMA_VERSION = 3  # 2: row_sha256 checksum column; 3: shared system parts (older files are migrated on open)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS prompt_systems (system_sha256 TEXT PRIMARY KEY, system TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS answers (
    backend TEXT NOT NULL,
    model TEXT NOT NULL,
    template_version TEXT NOT NULL,
    prompt_sha256 TEXT NOT NULL,
    prompt TEXT NOT NULL,    -- the user part if system_sha256 is set, else the whole prompt
    raw_answer TEXT NOT NULL,
    value REAL,              -- NULL: the answer was invalid, the fallback is used
    parsed INTEGER NOT NULL, -- 1: value parsed, 0: fallback
    reason TEXT NOT NULL,
    tokens_in INTEGER NOT NULL,
    tokens_out INTEGER NOT NULL,
    created_unix REAL NOT NULL,
    row_sha256 TEXT NOT NULL DEFAULT '',  -- checksum over every other column (see row_checksum)
    system_sha256 TEXT NOT NULL DEFAULT '', -- '' or the key of the prompt's system part in prompt_systems
    PRIMARY KEY (backend, model, template_version, prompt_sha256)
);
"""


class CacheError(RuntimeError):
    """The cache file can not be used (corrupt, not a SQLite file, wrong schema, bad import)."""


def prompt_sha256(prompt: str) -> str:
    return hashlib.sha256(prompt.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class CacheRow:
    backend: str
    model: str
    template_version: str
    prompt_sha256: str
    prompt: str
    raw_answer: str
    value: float | None
    parsed: bool
    reason: str
    tokens_in: int
    tokens_out: int
    created_unix: float = 0.0

    @staticmethod
    def make(backend: str, model: str, template_version: str, prompt: str, raw_answer: str,
             value: float | None, reason: str = "", tokens_in: int = 0, tokens_out: int = 0) -> CacheRow:
        return CacheRow(backend, model, template_version, prompt_sha256(prompt), prompt, raw_answer,
                        value, value is not None, reason, int(tokens_in), int(tokens_out), time.time())


_COLUMNS = tuple(CacheRow.__dataclass_fields__)
_STORED = (*_COLUMNS, "row_sha256", "system_sha256")
_INSERT = f"INTO answers ({','.join(_STORED)}) VALUES ({','.join('?' * len(_STORED))})"
_SELECT = f"SELECT {','.join(_STORED)} FROM answers"


def row_checksum(values: tuple) -> str:
    """sha256 over a row's column values (in ``_COLUMNS`` order); floats are written exactly (repr)."""
    return hashlib.sha256(json.dumps(list(values), ensure_ascii=False).encode("utf-8")).hexdigest()


# An action chooser's rows (LLM as policy) carry this suffix on their template version; their value
# is the chosen action's 0-based index, not a critic value in [0, 1].
CHOICE_SUFFIX = "+choose"


def check_row(row: CacheRow, where: str) -> None:
    """A row that can be trusted as an answer: value in [0, 1] exactly when parsed (a chooser's row: a
    non-negative whole action index), sane counts, and each field of its type (an imported row can
    say anything: ``"tokens_in": "5"`` was a TypeError deep in the check, not a line of the file)."""
    for name in ("backend", "model", "template_version", "prompt_sha256", "prompt", "raw_answer", "reason"):
        if not isinstance(getattr(row, name), str):
            raise CacheError(f"{where}: {name} must be text, got {getattr(row, name)!r}")
    for name in ("tokens_in", "tokens_out"):
        if not isinstance(getattr(row, name), int) or isinstance(getattr(row, name), bool):
            raise CacheError(f"{where}: {name} must be a whole number, got {getattr(row, name)!r}")
    if (not isinstance(row.created_unix, (int, float)) or isinstance(row.created_unix, bool)
            or not math.isfinite(row.created_unix)):
        raise CacheError(f"{where}: created_unix must be a finite number, got {row.created_unix!r}")
    if not isinstance(row.parsed, bool):
        raise CacheError(f"{where}: parsed must be true or false, got {row.parsed!r}")
    if row.parsed != (row.value is not None):
        raise CacheError(f"{where}: row is marked parsed={row.parsed} but has value {row.value!r}")
    if row.value is not None:
        number = isinstance(row.value, (int, float)) and not isinstance(row.value, bool) and math.isfinite(row.value)
        if row.template_version.endswith(CHOICE_SUFFIX):
            if not (number and row.value >= 0 and float(row.value).is_integer()):
                raise CacheError(f"{where}: value {row.value!r} is not an action index (a whole number >= 0)")
        elif not (number and 0.0 <= float(row.value) <= 1.0):
            raise CacheError(f"{where}: value {row.value!r} is not a number in [0, 1]")
    if row.tokens_in < 0 or row.tokens_out < 0:
        raise CacheError(f"{where}: negative token count")


LOCK_TIMEOUT_S = 30.0  # how long a cache waits for another process's lock


def _is_lock_error(exc: sqlite3.OperationalError) -> bool:
    return "locked" in str(exc) or "busy" in str(exc)


# SQLite errors that say the file could not be reached, not that it is damaged
_ACCESS_ERRORS = ("SQLITE_READONLY", "SQLITE_IOERR", "SQLITE_CANTOPEN", "SQLITE_PERM")


class CriticCache:
    """One SQLite file (or ``None``: an in-memory cache for this process only)."""

    def __init__(self, path: str | os.PathLike | None):
        self.path = None if path is None else Path(path)
        self._lock = threading.Lock()
        self._systems: dict[str, str] = {}  # system parts read or committed by this process, by sha256
        self._pending: dict[str, str] = {}  # system parts written by the open transaction
        where = ":memory:" if self.path is None else str(self.path)
        self.where = where
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._conn = sqlite3.connect(where, timeout=LOCK_TIMEOUT_S, check_same_thread=False, isolation_level=None)
            if self.path is not None:
                self._set_wal(where)
                self._conn.execute("PRAGMA synchronous=NORMAL")
            check = self._conn.execute("PRAGMA quick_check").fetchone()
            if check is None or check[0] != "ok":
                raise CacheError(f"critic cache {where} failed PRAGMA quick_check: {check}")
            self._conn.executescript(_SCHEMA)
            self._check_schema(where)
        except BaseException as exc:
            if hasattr(self, "_conn"):
                self._conn.close()  # a refused file leaves no open handle behind
            if not isinstance(exc, sqlite3.DatabaseError):
                raise
            if isinstance(exc, sqlite3.OperationalError) and _is_lock_error(exc):
                raise CacheError(f"critic cache {where} stayed locked by another process for {LOCK_TIMEOUT_S:.0f} s ({exc})") from exc
            if (getattr(exc, "sqlite_errorname", "") or "").startswith((*_ACCESS_ERRORS, "SQLITE_FULL")):
                raise CacheError(f"critic cache {where} could not be opened ({exc.sqlite_errorname}: {exc}); "
                                 "check the path, its permissions and the disk") from exc
            raise CacheError(
                f"critic cache {where} is corrupt or not a SQLite database ({exc}); "
                "move it aside or delete it to start a fresh cache"
            ) from exc

    def _set_wal(self, where: str) -> None:
        """Switch a file cache to WAL. Another process writing to a file still in rollback mode (two
        seeds of a sweep creating one cache) makes SQLite refuse the switch at once with "database is
        locked", without waiting in its busy handler (it would deadlock), so retry until the lock
        timeout; once one process has switched, the mode is the file's and the others just read it."""
        deadline = time.monotonic() + LOCK_TIMEOUT_S
        delay = 0.005
        while True:
            try:
                self._conn.execute("PRAGMA journal_mode=WAL")
                return
            except sqlite3.OperationalError as exc:
                if not _is_lock_error(exc):
                    raise
                if time.monotonic() > deadline:
                    raise CacheError(f"critic cache {where} stayed locked by another process for {LOCK_TIMEOUT_S:.0f} s") from exc
                time.sleep(delay)
                delay = min(2 * delay, 0.25)

    def _check_schema(self, where: str) -> None:
        row = self._conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        if row is None:
            self._conn.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        elif row[0] in ("1", "2"):
            self._migrate(int(row[0]))
        elif row[0] != str(SCHEMA_VERSION):
            raise CacheError(f"critic cache {where} has schema version {row[0]}, this code reads {SCHEMA_VERSION}")

    def _migrate(self, version: int) -> None:
        """Bring a schema 1 or 2 file to 3 in one transaction: 1 gains the checksum column, filled in
        (v1 rows are trusted as they are); both gain ``system_sha256``, empty (rows keep their whole
        prompt). Another process may have migrated the file meanwhile: each step checks first."""
        self._conn.execute("BEGIN IMMEDIATE")
        try:
            now = self._conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            if now is not None and now[0] == str(SCHEMA_VERSION):  # another process migrated it first
                self._conn.execute("COMMIT")
                return
            cols = {r[1] for r in self._conn.execute("PRAGMA table_info(answers)")}
            if "row_sha256" not in cols:
                self._conn.execute("ALTER TABLE answers ADD COLUMN row_sha256 TEXT NOT NULL DEFAULT ''")
            if version == 1:
                for r in self._conn.execute(f"SELECT {','.join(_COLUMNS)} FROM answers WHERE row_sha256 = ''").fetchall():
                    self._conn.execute(
                        "UPDATE answers SET row_sha256=? WHERE backend=? AND model=? AND template_version=? "
                        "AND prompt_sha256=?", (row_checksum(tuple(r)), *r[:4]))
            if "system_sha256" not in cols:
                self._conn.execute("ALTER TABLE answers ADD COLUMN system_sha256 TEXT NOT NULL DEFAULT ''")
            self._conn.execute("UPDATE meta SET value=? WHERE key='schema_version'", (str(SCHEMA_VERSION),))
            self._conn.execute("COMMIT")
        except BaseException:
            self._rollback()
            raise

    def _rollback(self) -> None:
        """Roll back the open transaction, if SQLite has not already: on some errors (a full disk,
        an I/O error) it rolls back by itself, and a second ROLLBACK would raise "no transaction is
        active" and hide the real error."""
        if self._conn.in_transaction:
            self._conn.execute("ROLLBACK")

    def _write_error(self, exc: sqlite3.DatabaseError) -> CacheError:
        """The error to raise when a write transaction fails: another writer's lock, or as :meth:`_db_error`."""
        if isinstance(exc, sqlite3.OperationalError) and "locked" in str(exc):
            return CacheError(f"critic cache {self.where} stayed locked by another process: {exc}")
        return self._db_error(exc)

    def _db_error(self, exc: Exception | str) -> CacheError:
        """The error to raise for a database error: only a damaged file gets the advice to delete it."""
        name = getattr(exc, "sqlite_errorname", "") or ""
        if isinstance(exc, sqlite3.ProgrammingError) and "closed" in str(exc).lower():
            return CacheError(f"critic cache {self.where} was used after it was closed ({exc})")
        if name.startswith("SQLITE_FULL") or "disk is full" in str(exc):
            return CacheError(f"critic cache {self.where}: the disk is full ({exc}); nothing of this write was "
                              "stored, the cache itself is intact: free some space and run again")
        if name.startswith(_ACCESS_ERRORS):
            return CacheError(f"critic cache {self.where} could not be read or written ({name}: {exc}); "
                              "check the file's permissions and the disk")
        return CacheError(
            f"critic cache {self.where} is corrupt ({exc}); move it aside or delete it to start a fresh cache"
        )

    def _system(self, sha: str) -> str:
        """The stored system part with this sha256 (caller holds the lock)."""
        text = self._systems.get(sha)
        if text is None:
            try:
                got = self._conn.execute("SELECT system FROM prompt_systems WHERE system_sha256=?", (sha,)).fetchone()
            except sqlite3.DatabaseError as exc:
                raise self._db_error(exc) from exc
            if got is None:
                raise self._db_error(f"a row refers to the missing prompt system part {sha}")
            text = self._systems[sha] = got[0]
        return text

    def _read(self, r: tuple) -> CacheRow:
        """A stored row with its whole prompt rebuilt, verified against its checksum: a damaged row
        (or system part) is reported, never used. Caller holds the lock."""
        *values, stored, system_sha = r
        if system_sha:
            values[4] = join_prompt(self._system(system_sha), values[4])
        if row_checksum(tuple(values)) != stored:
            raise CacheError(
                f"critic cache {self.where} is corrupt: the row for backend={values[0]!r} model={values[1]!r} "
                f"prompt_sha256={values[3]} fails its checksum; move the file aside or delete it"
            )
        return _row(tuple(values))

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def __enter__(self) -> CriticCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def get_many(self, backend: str, model: str, template_version: str, prompts: Iterable[str]) -> dict[str, CacheRow]:
        """Cached rows for the given prompts, keyed by prompt."""
        by_hash = {prompt_sha256(p): p for p in prompts}
        out: dict[str, CacheRow] = {}
        if not by_hash:
            return out
        hashes = list(by_hash)
        with self._lock:
            for start in range(0, len(hashes), 500):
                chunk = hashes[start : start + 500]
                marks = ",".join("?" * len(chunk))
                try:
                    rows = self._conn.execute(
                        f"{_SELECT} WHERE backend=? AND model=? AND template_version=? AND prompt_sha256 IN ({marks})",
                        (backend, model, template_version, *chunk),
                    ).fetchall()
                except sqlite3.DatabaseError as exc:
                    raise self._db_error(exc) from exc
                for r in rows:
                    row = self._read(r)
                    # The hash is the key; the stored prompt guards against a (theoretical) collision.
                    if row.prompt == by_hash[row.prompt_sha256]:
                        out[row.prompt] = row
        return out

    def _insert(self, verb: str, row: CacheRow) -> bool:
        """Write one row inside the caller's transaction, its system part stored once (caller holds
        the lock). A system part is remembered only once its transaction commits (see _writing)."""
        stored, system = _stored(row)
        if system is not None:
            sha = stored[-1]
            if sha not in self._systems and sha not in self._pending:
                self._conn.execute("INSERT OR IGNORE INTO prompt_systems VALUES (?, ?)", (sha, system))
                self._pending[sha] = system
        return self._conn.execute(f"{verb} {_INSERT}", stored).rowcount > 0  # False: OR IGNORE kept a stored row

    @contextmanager
    def _writing(self) -> Iterator[None]:
        """One write transaction (caller holds the lock): committed if the block ends normally, rolled
        back on any exception; the system parts it wrote are remembered only once committed."""
        self._pending = {}
        self._conn.execute("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            self._pending = {}
            self._rollback()
            raise
        self._conn.execute("COMMIT")
        self._systems.update(self._pending)
        self._pending = {}

    def put_many(self, rows: Iterable[CacheRow]) -> list[str]:
        """Insert all rows in one transaction; on any error nothing is written. A prompt that is
        already stored keeps its row: the first answer stored wins, so two processes that asked the
        same prompt at once end up using one answer (see :meth:`PromptCritic._collect`), and a rerun
        from the cache gets that one. Returns the prompts whose row was already there."""
        kept: list[str] = []
        with self._lock:
            try:
                with self._writing():
                    for row in rows:
                        if not self._insert("INSERT OR IGNORE", row):
                            kept.append(row.prompt)
            except sqlite3.DatabaseError as exc:
                raise self._write_error(exc) from exc
        return kept

    def has_model(self, backend: str, model: str) -> bool:
        """Whether any row is stored under this backend and model (any template version)."""
        with self._lock:
            try:
                return self._conn.execute("SELECT 1 FROM answers WHERE backend=? AND model=? LIMIT 1",
                                          (backend, model)).fetchone() is not None
            except sqlite3.DatabaseError as exc:
                raise self._db_error(exc) from exc

    def count(self) -> int:
        with self._lock:
            try:
                return int(self._conn.execute("SELECT COUNT(*) FROM answers").fetchone()[0])
            except sqlite3.DatabaseError as exc:
                raise self._db_error(exc) from exc

    def iter_rows(self) -> Iterator[CacheRow]:
        """Every row, each verified against its checksum."""
        with self._lock:
            try:
                rows = self._conn.execute(f"{_SELECT} ORDER BY backend, model, template_version, prompt_sha256").fetchall()
            except sqlite3.DatabaseError as exc:
                raise self._db_error(exc) from exc
        for r in rows:
            with self._lock:
                row = self._read(r)
            yield row

    def verify(self) -> int:
        """Full check: ``PRAGMA integrity_check`` plus every row's checksum. Returns the row count."""
        with self._lock:
            try:
                problems = [r[0] for r in self._conn.execute("PRAGMA integrity_check").fetchall()]
            except sqlite3.DatabaseError as exc:
                raise self._db_error(exc) from exc
        if problems != ["ok"]:
            raise self._db_error(f"PRAGMA integrity_check: {'; '.join(problems[:5])}")
        with self._lock:
            try:
                systems = self._conn.execute("SELECT system_sha256, system FROM prompt_systems").fetchall()
            except sqlite3.DatabaseError as exc:
                raise self._db_error(exc) from exc
        for sha, text in systems:  # an unused damaged part would fail no row: check each against its key
            if prompt_sha256(text) != sha:
                raise self._db_error(f"the prompt system part stored as {sha} fails its checksum")
        n = 0
        for row in self.iter_rows():
            check_row(row, f"critic cache {self.where}")
            n += 1
        return n

    def export_jsonl(self, out_path: str | os.PathLike) -> int:
        n = 0
        tmp = Path(f"{out_path}.partial")
        try:
            with tmp.open("w", encoding="utf-8") as fh:
                for row in self.iter_rows():
                    fh.write(json.dumps(asdict(row), ensure_ascii=False, sort_keys=True) + "\n")
                    n += 1
            tmp.replace(out_path)  # a crashed export never looks like a complete one
        except BaseException:
            tmp.unlink(missing_ok=True)  # also when the final rename fails (the target is a folder)
            raise
        return n

    def import_jsonl(self, in_path: str | os.PathLike) -> tuple[int, int]:
        """Add rows from an export. Existing keys are kept. Returns (added, already_present)."""
        rows = []
        with open(in_path, encoding="utf-8") as fh:
            for lineno, line in enumerate(fh, 1):
                if not line.strip():
                    continue
                try:
                    d = json.loads(line)
                    row = CacheRow(**{k: d[k] for k in _COLUMNS})
                except (json.JSONDecodeError, KeyError, TypeError) as exc:
                    raise CacheError(f"{in_path}:{lineno}: not a critic cache row ({exc})") from exc
                check_row(row, f"{in_path}:{lineno}")  # types first: the hash below needs a text prompt
                if row.prompt_sha256 != prompt_sha256(row.prompt):
                    raise CacheError(f"{in_path}:{lineno}: prompt_sha256 does not match the prompt")
                rows.append(row)
        before = self.count()
        with self._lock:
            try:
                with self._writing():
                    for row in rows:
                        self._insert("INSERT OR IGNORE", row)
            except sqlite3.DatabaseError as exc:  # a full disk, a lock, a read-only file: one line, not a traceback
                raise self._write_error(exc) from exc
        added = self.count() - before
        return added, len(rows) - added


def _values(row: CacheRow) -> tuple:
    # Normalised to the types SQLite hands back (REAL, INTEGER), so the checksum of a row read back
    # equals the checksum written.
    return (str(row.backend), str(row.model), str(row.template_version), str(row.prompt_sha256), str(row.prompt),
            str(row.raw_answer), None if row.value is None else float(row.value), int(bool(row.parsed)),
            str(row.reason), int(row.tokens_in), int(row.tokens_out), float(row.created_unix))


def _stored(row: CacheRow) -> tuple[tuple, str | None]:
    """(the row's stored columns in ``_STORED`` order, its system part or None). The checksum is
    over the logical row, whole prompt included; a prompt of ``join_prompt``'s shape is stored as its
    user part plus the sha256 of its system part."""
    values = _values(row)
    checksum = row_checksum(values)
    parts = split_prompt(values[4])
    if parts is None:
        return (*values, checksum, ""), None
    system, user = parts
    return (*values[:4], user, *values[5:], checksum, prompt_sha256(system)), system


def _row(r: tuple) -> CacheRow:
    d = dict(zip(_COLUMNS, r))
    d["parsed"] = bool(d["parsed"])
    return CacheRow(**d)
