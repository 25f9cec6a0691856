"""The SQLite answer cache: keys, atomic writes, corruption, export/import, warm reruns."""

from __future__ import annotations

import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from vias.training.critic import CacheError, CriticCache, CriticMode, make_critic
from vias.training.critic.cache import CacheRow
from vias.training.critic.cli import main as cli_main
from vias.training.critic.critic import BatchAnswer
from vias.training.critic.prompts import join_prompt


def rows(n, backend="openai", model="gpt-4o"):
    return [CacheRow.make(backend, model, "v1", f"prompt {i}", f"{i}: 0.5", 0.5, "", 10, 1) for i in range(n)]


def test_roundtrip_and_key_parts(tmp_path):
    with CriticCache(tmp_path / "c.sqlite") as cache:
        cache.put_many(rows(3))
        got = cache.get_many("openai", "gpt-4o", "v1", ["prompt 0", "prompt 2", "prompt 9"])
        assert sorted(got) == ["prompt 0", "prompt 2"]
        assert got["prompt 0"].value == 0.5 and got["prompt 0"].tokens_in == 10
        # every part of the key matters
        assert not cache.get_many("anthropic", "gpt-4o", "v1", ["prompt 0"])
        assert not cache.get_many("openai", "gpt-4o-mini", "v1", ["prompt 0"])
        assert not cache.get_many("openai", "gpt-4o", "v2", ["prompt 0"])


def test_file_is_in_wal_mode(tmp_path):
    path = tmp_path / "c.sqlite"
    CriticCache(path).close()
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_failed_write_leaves_no_partial_rows(tmp_path):
    cache = CriticCache(tmp_path / "c.sqlite")

    def half_then_crash():
        yield from rows(2)
        raise RuntimeError("interrupted mid-batch")

    with pytest.raises(RuntimeError):
        cache.put_many(half_then_crash())
    assert cache.count() == 0
    cache.put_many(rows(2))  # the connection is still usable afterwards
    assert cache.count() == 2


def test_killed_writer_leaves_no_partial_rows(tmp_path):
    """A process SIGKILLed inside a write transaction: the next open sees nothing of it."""
    path = tmp_path / "c.sqlite"
    child = textwrap.dedent(f"""
        import sys, time
        from vias.training.critic.cache import CriticCache, CacheRow
        cache = CriticCache({str(path)!r})
        def rows():
            for i in range(3):
                yield CacheRow.make("openai", "gpt-4o", "v1", f"p{{i}}", "0.5", 0.5)
            print("inside", flush=True)
            time.sleep(60)
        cache.put_many(rows())
    """)
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "inside"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    with CriticCache(path) as cache:
        assert cache.count() == 0


def test_interrupted_evaluate_keeps_only_complete_batches(domain, tmp_path):
    critic = make_critic("sim-clean", domain, CriticMode.V, cache_path=tmp_path / "c.sqlite", batch_size=4)
    real = critic.answerer.answer
    calls = []

    def flaky(items, system, user, prompts, stop=None) -> BatchAnswer:
        calls.append(len(items))
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(items, system, user, prompts)

    critic.answerer.answer = flaky
    with pytest.raises(KeyboardInterrupt):
        critic.evaluate(domain.items(CriticMode.V))
    assert critic.cache.count() == 4  # the first batch only


def test_a_failing_concurrent_batch_cancels_the_queue_and_keeps_finished_answers(domain, tmp_path):
    """One batch raising (here a rejected key) must not let the queued batches be sent for nothing:
    they are cancelled, and the batches that finished, in flight when it raised included, are cached."""
    import threading
    import time

    from vias.training.critic.backends import BackendConfigError

    critic = make_critic("sim-clean", domain, CriticMode.V, cache_path=tmp_path / "c.sqlite", batch_size=1,
                         max_concurrency=2)
    real = critic.answerer.answer
    critic.answerer.concurrent = True  # as an LLM answerer is: batches run on the thread pool
    lock, calls = threading.Lock(), []

    def answer(items, system, user, prompts, stop=None) -> BatchAnswer:
        with lock:
            calls.append(len(items))
            n = len(calls)
        if n == 1:
            raise BackendConfigError("the backend rejected the credentials (HTTP 401)")
        time.sleep(3.0)  # call 1 fails at once beside call 2, which is in flight (3 s: room for a busy machine)
        return real(items, system, user, prompts)

    critic.answerer.answer = answer
    with pytest.raises(BackendConfigError):
        critic.evaluate(domain.items(CriticMode.V))  # 10 items, so 10 batches
    # The worker freed by call 1 may start batch 3 before the pool is told to stop; the rest never
    # run unless the main thread stalls for 3 s (before the fix: all 10 were sent)
    assert len(calls) <= 4
    assert critic.cache.count() == len(calls) - 1  # every batch that finished is cached


@pytest.mark.parametrize("content", [b"this is not a database" * 100, b"SQLite format 3\x00" + b"\xff" * 4000])
def test_corrupt_file_is_a_clear_error_with_the_path(tmp_path, content):
    path = tmp_path / "broken.sqlite"
    path.write_bytes(content)
    with pytest.raises(CacheError, match="broken.sqlite") as err:
        CriticCache(path)
    assert "delete it" in str(err.value)


def test_warm_simulated_rerun_makes_no_calls_and_same_values(domain, tmp_path):
    path = tmp_path / "c.sqlite"
    items = domain.items(CriticMode.Q)
    cold = make_critic("sim-noisy", domain, CriticMode.Q, seed=4, cache_path=path, batch_size=3)
    a = cold.evaluate(items)
    cold.close()
    warm = make_critic("sim-noisy", domain, CriticMode.Q, seed=4, cache_path=path, batch_size=16)
    b = warm.evaluate(items)
    np.testing.assert_array_equal(a.values, b.values)
    assert warm.stats()["backend_calls"] == 0 and warm.stats()["cache_hits"] == 20
    assert [p.raw_answer for p in a.provenance] == [p.raw_answer for p in b.provenance]
    # another seed is another critic: it shares the file but none of the rows
    other = make_critic("sim-noisy", domain, CriticMode.Q, seed=5, cache_path=path)
    other.evaluate(items)
    assert other.stats()["cache_hits"] == 0


def test_export_import_via_cli(domain, tmp_path, capsys):
    src, dst, dump = tmp_path / "a.sqlite", tmp_path / "b.sqlite", tmp_path / "dump.jsonl"
    items = domain.items(CriticMode.V)
    ref = make_critic("sim-poor", domain, CriticMode.V, cache_path=src).evaluate(items)
    assert cli_main(["cache", "export", "--cache", str(src), str(dump)]) == 0
    lines = dump.read_text().splitlines()
    assert len(lines) == 10 and {"prompt", "raw_answer", "value", "tokens_in"} <= set(json.loads(lines[0]))
    assert cli_main(["cache", "import", "--cache", str(dst), str(dump)]) == 0
    assert "imported 10 new rows" in capsys.readouterr().out
    assert cli_main(["cache", "import", "--cache", str(dst), str(dump)]) == 0
    assert "imported 0 new rows" in capsys.readouterr().out
    critic = make_critic("sim-poor", domain, CriticMode.V, cache_path=dst)
    np.testing.assert_array_equal(critic.evaluate(items).values, ref.values)
    assert critic.stats()["backend_calls"] == 0
    assert cli_main(["cache", "info", "--cache", str(dst)]) == 0
    assert "10 rows" in capsys.readouterr().out


def test_import_rejects_a_tampered_row(tmp_path, capsys):
    dump = tmp_path / "dump.jsonl"
    with CriticCache(tmp_path / "a.sqlite") as cache:
        cache.put_many(rows(2))
        cache.export_jsonl(dump)
    row = json.loads(dump.read_text().splitlines()[0])
    row["prompt"] = "a different prompt"
    dump.write_text(json.dumps(row) + "\n")
    assert cli_main(["cache", "import", "--cache", str(tmp_path / "b.sqlite"), str(dump)]) == 2
    assert "prompt_sha256 does not match" in capsys.readouterr().err
    with CriticCache(tmp_path / "b.sqlite") as cache:
        assert cache.count() == 0


def test_cli_reports_a_corrupt_cache(tmp_path, capsys):
    bad = tmp_path / "bad.sqlite"
    bad.write_bytes(b"garbage" * 1000)
    assert cli_main(["cache", "info", "--cache", str(bad)]) == 2
    assert str(bad) in capsys.readouterr().err


def test_two_processes_share_one_cache_file(tmp_path):
    """WAL: concurrent writers (two seeds of a sweep) both succeed and all rows land."""
    path = tmp_path / "shared.sqlite"
    child = textwrap.dedent(f"""
        import sys
        from vias.training.critic import make_critic, CriticMode
        from vias.training.critic.toy_domain import CorridorDomain
        d = CorridorDomain(n_cells=100)
        c = make_critic("sim-noisy", d, CriticMode.V, seed=int(sys.argv[1]), cache_path={str(path)!r}, batch_size=2)
        c.evaluate(d.items(CriticMode.V))
        print(int(c.stats()["backend_calls"]))
    """)
    procs = [subprocess.Popen([sys.executable, "-c", child, str(seed)], stdout=subprocess.PIPE, text=True)
             for seed in (0, 1)]
    outs = [p.communicate(timeout=60)[0].strip() for p in procs]
    assert [p.returncode for p in procs] == [0, 0] and outs == ["50", "50"]
    with CriticCache(path) as cache:
        assert cache.count() == 200


def test_empty_evaluate(domain):
    critic = make_critic("sim-noisy", domain, CriticMode.V)
    res = critic.evaluate([])
    assert res.values.shape == (0,) and res.provenance == [] and critic.stats()["backend_calls"] == 0


def _flip_stored_value(path, old: float, new: float) -> None:
    """Overwrite one stored REAL in the file: page structure intact, content wrong."""
    import struct

    with sqlite3.connect(path) as conn:
        conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    data = bytearray(path.read_bytes())
    at = data.find(struct.pack(">d", old))
    assert at > 0
    data[at : at + 8] = struct.pack(">d", new)
    path.write_bytes(bytes(data))


def test_a_damaged_value_is_detected_not_used(domain, tmp_path, capsys):
    """quick_check passes a flipped byte inside a row; the row checksum must not."""
    path = tmp_path / "c.sqlite"
    items = domain.items(CriticMode.V)
    critic = make_critic("sim-clean", domain, CriticMode.V, cache_path=path)
    ref = critic.evaluate(items)
    critic.close()
    _flip_stored_value(path, float(ref.provenance[3].value), 0.123456)
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA quick_check").fetchone()[0] == "ok"  # SQLite itself sees nothing wrong
    warm = make_critic("sim-clean", domain, CriticMode.V, cache_path=path)
    with pytest.raises(CacheError, match="c.sqlite.*checksum"):
        warm.evaluate(items)
    assert cli_main(["cache", "verify", "--cache", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "checksum" in err
    dump = tmp_path / "d.jsonl"  # a damaged row is not passed on to a team-mate either
    assert cli_main(["cache", "export", "--cache", str(path), str(dump)]) == 2
    assert "checksum" in capsys.readouterr().err
    assert not dump.exists() and not (tmp_path / "d.jsonl.partial").exists()


def test_verify_passes_a_healthy_cache(domain, tmp_path, capsys):
    path = tmp_path / "c.sqlite"
    make_critic("sim-noisy", domain, CriticMode.Q, cache_path=path).evaluate(domain.items(CriticMode.Q))
    assert cli_main(["cache", "verify", "--cache", str(path)]) == 0
    assert "ok, 20 rows" in capsys.readouterr().out


def test_cli_on_a_missing_cache_is_an_error_and_creates_nothing(tmp_path, capsys):
    path = tmp_path / "typo.sqlite"
    assert cli_main(["cache", "info", "--cache", str(path)]) == 2
    assert "no critic cache" in capsys.readouterr().err and not path.exists()


def _old_schema(conn, version: int) -> None:
    """The tables as schema 1 (no checksum column) or 2 (checksum, whole prompts) created them."""
    checksum = ", row_sha256 TEXT NOT NULL DEFAULT ''" if version >= 2 else ""
    conn.executescript(f"""
        CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
        INSERT INTO meta VALUES ('schema_version', '{version}');
        CREATE TABLE answers (backend TEXT NOT NULL, model TEXT NOT NULL, template_version TEXT NOT NULL,
            prompt_sha256 TEXT NOT NULL, prompt TEXT NOT NULL, raw_answer TEXT NOT NULL, value REAL,
            parsed INTEGER NOT NULL, reason TEXT NOT NULL, tokens_in INTEGER NOT NULL,
            tokens_out INTEGER NOT NULL, created_unix REAL NOT NULL{checksum},
            PRIMARY KEY (backend, model, template_version, prompt_sha256));
    """)


def test_schema_v1_file_is_migrated_and_checked(tmp_path):
    path = tmp_path / "old.sqlite"
    with sqlite3.connect(path) as conn:
        _old_schema(conn, 1)
        for r in rows(3):
            conn.execute("INSERT INTO answers VALUES (?,?,?,?,?,?,?,?,?,?,?,?)",
                         (r.backend, r.model, r.template_version, r.prompt_sha256, r.prompt, r.raw_answer, r.value,
                          1, r.reason, r.tokens_in, r.tokens_out, r.created_unix))
    with CriticCache(path) as cache:
        assert cache.verify() == 3
        assert cache.get_many("openai", "gpt-4o", "v1", ["prompt 1"])["prompt 1"].value == 0.5
    with sqlite3.connect(path) as conn:
        assert conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0] == "3"


@pytest.mark.parametrize("field, value, match", [("value", 1.5, r"\[0, 1\]"), ("value", None, "parsed"),
                                                 ("tokens_in", -1, "negative"),
                                                 # wrong types: a raw TypeError / ValueError without file and line before
                                                 ("tokens_in", "5", "whole number"), ("created_unix", "x", "finite number"),
                                                 ("prompt", 5, "must be text"), ("parsed", "yes", "true or false")])
def test_import_rejects_rows_that_are_not_valid_answers(tmp_path, capsys, field, value, match):
    dump = tmp_path / "dump.jsonl"
    with CriticCache(tmp_path / "a.sqlite") as cache:
        cache.put_many(rows(2))
        cache.export_jsonl(dump)
    lines = dump.read_text().splitlines()
    bad = json.loads(lines[1])
    bad[field] = value
    dump.write_text(lines[0] + "\n" + json.dumps(bad) + "\n")
    assert cli_main(["cache", "import", "--cache", str(tmp_path / "b.sqlite"), str(dump)]) == 2
    err = capsys.readouterr().err
    assert re.search(match, err) and f"{dump}:2:" in err
    with CriticCache(tmp_path / "b.sqlite") as cache:
        assert cache.count() == 0  # all or nothing


def test_opening_while_another_writer_holds_a_fresh_file_waits_for_it(tmp_path):
    """The race behind a rare failure of the test above: one process writes to a file still in
    rollback mode while another opens it. SQLite refuses the second one's switch to WAL at once
    ("database is locked", no busy wait: it would deadlock); the cache must wait, not fail, and
    must not call a locked file corrupt."""
    import sqlite3
    import threading
    import time

    path = tmp_path / "race.sqlite"
    writer = sqlite3.connect(path, isolation_level=None)
    writer.execute("CREATE TABLE t(x)")
    writer.execute("BEGIN IMMEDIATE")  # a RESERVED lock, in rollback-journal mode
    writer.execute("INSERT INTO t VALUES (1)")
    result = {}

    def open_cache():
        t0 = time.monotonic()
        try:
            with CriticCache(path) as cache:
                result["count"] = cache.count()
        except Exception as exc:  # noqa: BLE001 - reported below
            result["error"] = exc
        result["waited"] = time.monotonic() - t0

    th = threading.Thread(target=open_cache)
    th.start()
    time.sleep(0.5)
    writer.execute("COMMIT")
    th.join(timeout=40)
    writer.close()
    assert "error" not in result, result.get("error")
    assert result["count"] == 0 and result["waited"] >= 0.4  # it waited for the writer, then opened
    assert sqlite3.connect(path).execute("PRAGMA journal_mode").fetchone()[0] == "wal"


SYSTEM = "You are the critic.\nThree annotated examples:\n" + "Observation: ... Value: 0.5\n" * 40


def prompt_rows(n, system=SYSTEM, value=0.5):
    return [CacheRow.make("openai", "gpt-4o", "v1", join_prompt(system, f"Item 1\nObservation {i}"), "1: 0.5", value)
            for i in range(n)]


def test_the_shared_system_part_is_stored_once(tmp_path):
    """Prompts of join_prompt's shape keep only their user part per row; the system part (task text
    and few-shot examples) is stored once, and every read gives back the whole prompt."""
    path = tmp_path / "c.sqlite"
    ours, other = prompt_rows(50), prompt_rows(5, system="Another task.")
    with CriticCache(path) as cache:
        cache.put_many(ours)
        cache.put_many(other)
        got = cache.get_many("openai", "gpt-4o", "v1", [r.prompt for r in ours[:3] + other[:1]])
        assert sorted(got) == sorted(r.prompt for r in ours[:3] + other[:1])
        assert [r.prompt for r in cache.iter_rows()] == [r.prompt for r in sorted(ours + other, key=lambda r: r.prompt_sha256)]
        assert cache.verify() == 55
    with sqlite3.connect(path) as conn:
        assert conn.execute("SELECT COUNT(*) FROM prompt_systems").fetchone()[0] == 2
        stored = dict(conn.execute("SELECT prompt_sha256, prompt FROM answers").fetchall())
    assert stored[ours[7].prompt_sha256] == "Item 1\nObservation 7"
    # a prompt of another shape is stored whole
    with CriticCache(path) as cache:
        cache.put_many(rows(1))
        assert cache.get_many("openai", "gpt-4o", "v1", ["prompt 0"])["prompt 0"].value == 0.5


def test_a_damaged_or_missing_system_part_is_detected(tmp_path, capsys):
    path = tmp_path / "c.sqlite"
    with CriticCache(path) as cache:
        cache.put_many(prompt_rows(3))
    with sqlite3.connect(path) as conn:
        conn.execute("UPDATE prompt_systems SET system = replace(system, 'Value: 0.5', 'Value: 0.9')")
    with CriticCache(path) as cache, pytest.raises(CacheError, match="c.sqlite.*checksum"):
        cache.get_many("openai", "gpt-4o", "v1", [prompt_rows(1)[0].prompt])
    assert cli_main(["cache", "verify", "--cache", str(path)]) == 2
    assert "checksum" in capsys.readouterr().err
    with sqlite3.connect(path) as conn:
        conn.execute("DELETE FROM prompt_systems")
    with CriticCache(path) as cache, pytest.raises(CacheError, match="c.sqlite.*missing prompt system part"):
        cache.get_many("openai", "gpt-4o", "v1", [prompt_rows(1)[0].prompt])


def test_a_rolled_back_batch_does_not_leave_its_system_part_assumed_stored(tmp_path):
    """The system part first written by a batch that fails is rolled back with it; the next batch
    using it must store it again, not point at a part that is not there."""
    first, second = prompt_rows(2)
    with CriticCache(tmp_path / "c.sqlite") as cache:

        def one_then_crash():
            yield first
            raise RuntimeError("interrupted mid-batch")

        with pytest.raises(RuntimeError):
            cache.put_many(one_then_crash())
        cache.put_many([second])
    with CriticCache(tmp_path / "c.sqlite") as cache:  # a fresh reader: nothing held in memory
        assert cache.get_many("openai", "gpt-4o", "v1", [second.prompt])[second.prompt].value == 0.5
        assert cache.verify() == 1


def test_schema_v2_file_is_migrated_keeping_whole_prompts(tmp_path):
    """A schema 2 file (whole prompts per row) opens as 3: its rows stay valid as they are, new rows
    are stored split, and an export/import into a fresh file stores the old ones split too."""
    path = tmp_path / "v2.sqlite"
    old, new = prompt_rows(4)[:2], prompt_rows(4)[2:]
    with sqlite3.connect(path) as conn:
        _old_schema(conn, 2)
        from vias.training.critic.cache import _values, row_checksum

        for r in old:
            conn.execute("INSERT INTO answers VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)", (*_values(r), row_checksum(_values(r))))
    with CriticCache(path) as cache:
        assert cache.verify() == 2
        cache.put_many(new)
        got = cache.get_many("openai", "gpt-4o", "v1", [r.prompt for r in old + new])
        assert len(got) == 4
        cache.export_jsonl(tmp_path / "dump.jsonl")
    with sqlite3.connect(path) as conn:
        assert conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0] == "3"
        whole = dict(conn.execute("SELECT prompt_sha256, system_sha256 = '' FROM answers").fetchall())
    assert [whole[r.prompt_sha256] for r in old + new] == [1, 1, 0, 0]
    with CriticCache(tmp_path / "fresh.sqlite") as fresh:
        assert fresh.import_jsonl(tmp_path / "dump.jsonl") == (4, 0)
        assert fresh.verify() == 4
    with sqlite3.connect(tmp_path / "fresh.sqlite") as conn:
        assert conn.execute("SELECT COUNT(*) FROM answers WHERE system_sha256 = ''").fetchone()[0] == 0


def test_a_stale_migration_decision_does_not_rewrite_checksums(tmp_path):
    """Two processes open a schema 1 file; one migrates it and writes split rows before the other gets
    the write lock. The late one must see the migration done, not recompute checksums over user parts
    (which would make the new rows read as corrupt)."""
    path = tmp_path / "v1.sqlite"
    with sqlite3.connect(path) as conn:
        _old_schema(conn, 1)
    first = prompt_rows(1)[0]
    with CriticCache(path) as a:  # migrates to 3
        a.put_many([first])
    with CriticCache(path) as late:
        late._migrate(1)  # what the second process decided when it read "1" before the first migrated
    with CriticCache(path) as c:
        assert c.get_many("openai", "gpt-4o", "v1", [first.prompt])[first.prompt].value == 0.5
        assert c.verify() == 1


@pytest.mark.parametrize("version, value, ok", [
    ("v1+choose", 2.0, True), ("v1+choose", 0.0, True), ("v1+choose", 1.5, False), ("v1+choose", -1.0, False),
    ("v1+choose", float("nan"), False), ("v1", 2.0, False), ("v1", 0.5, True),
])
def test_row_checks_know_chooser_rows_hold_an_index(version, value, ok):
    from vias.training.critic.cache import check_row

    row = CacheRow.make("simulated:sim-clean", "m", version, "prompt", "3", value)
    if ok:
        check_row(row, "here")
    else:
        with pytest.raises(CacheError, match="here: value"):
            check_row(row, "here")


def test_a_full_disk_is_reported_as_such_and_leaves_the_cache_intact(tmp_path):
    """SQLite rolls back by itself on SQLITE_FULL; the cache's own ROLLBACK then raised "no
    transaction is active", reported as "corrupt ... delete it", advice that would throw away a
    healthy cache. PRAGMA max_page_count stands in for the full disk."""
    path = tmp_path / "c.sqlite"
    cache = CriticCache(path)
    cache.put_many(rows(3))
    pages = cache._conn.execute("PRAGMA page_count").fetchone()[0]
    cache._conn.execute(f"PRAGMA max_page_count={pages}")
    big = [CacheRow.make("openai", "gpt-4o", "v1", f"long prompt {i} " + "x" * 4000, "0.5", 0.5) for i in range(50)]
    with pytest.raises(CacheError, match="disk is full") as err:
        cache.put_many(big)
    assert "corrupt" not in str(err.value) and "delete" not in str(err.value)
    assert cache.count() == 3  # nothing of the failed write, everything from before
    cache.close()
    with CriticCache(path) as again:
        assert again.verify() == 3


def test_an_import_onto_a_full_disk_is_one_cache_error(tmp_path):
    """import_jsonl wrote outside the error translation: a full disk was a raw sqlite3 traceback."""
    dump = tmp_path / "dump.jsonl"
    with CriticCache(tmp_path / "a.sqlite") as src:
        src.put_many([CacheRow.make("openai", "gpt-4o", "v1", f"long prompt {i} " + "x" * 4000, "0.5", 0.5) for i in range(50)])
        src.export_jsonl(dump)
    cache = CriticCache(tmp_path / "b.sqlite")
    cache.put_many(rows(1))
    cache._conn.execute(f"PRAGMA max_page_count={cache._conn.execute('PRAGMA page_count').fetchone()[0]}")
    with pytest.raises(CacheError, match="disk is full"):
        cache.import_jsonl(dump)
    assert cache.count() == 1
    cache.close()


def test_a_closed_cache_or_a_folder_is_not_called_corrupt(tmp_path):
    cache = CriticCache(tmp_path / "c.sqlite")
    cache.close()
    with pytest.raises(CacheError, match="after it was closed") as err:
        cache.count()
    assert "corrupt" not in str(err.value)
    folder = tmp_path / "a_folder"
    folder.mkdir()
    with pytest.raises(CacheError, match="could not be opened") as err:
        CriticCache(folder)
    assert "corrupt" not in str(err.value)


def test_a_refused_cache_file_leaves_no_open_handle(tmp_path):
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"garbage" * 1000)
    before = len(os.listdir("/proc/self/fd"))
    for _ in range(5):
        with pytest.raises(CacheError, match="corrupt"):
            CriticCache(junk)
    assert len(os.listdir("/proc/self/fd")) == before


def test_cli_paths_that_are_folders_are_one_line_errors_and_leave_no_partial_file(domain, tmp_path, capsys):
    src = tmp_path / "a.sqlite"
    make_critic("sim-noisy", domain, CriticMode.V, cache_path=src).evaluate(domain.items(CriticMode.V)[:3])
    folder = tmp_path / "out"
    folder.mkdir()
    for argv in (["cache", "export", "--cache", str(src), str(folder)], ["cache", "import", "--cache", str(src), str(folder)],
                 ["cache", "info", "--cache", str(folder)]):
        assert cli_main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("vias-critic: error: ") and err.count("\n") == 1 and "corrupt" not in err, err
    assert not list(tmp_path.glob("*.partial"))  # the failed export left its .partial file behind


def test_a_warm_rerun_at_value_initialisation_size_makes_no_calls(tmp_path):
    """The cache reads its rows in chunks of 500 keys; household VI asks about 6,000 items in one
    call, and no test asked about more than 400 at once, so a lookup that stopped after the first
    chunk went unnoticed (a review's mutant). 1,300 items span three chunks."""
    from vias.training.critic.toy_domain import CorridorDomain

    d = CorridorDomain(n_cells=1300)
    items = d.items(CriticMode.V)
    assert len(items) > 1000
    path = tmp_path / "c.sqlite"
    cold = make_critic("sim-noisy", d, CriticMode.V, cache_path=path, batch_size=64)
    a = cold.evaluate(items)
    cold.close()
    warm = make_critic("sim-noisy", d, CriticMode.V, cache_path=path, batch_size=64)
    b = warm.evaluate(items)
    assert warm.stats()["backend_calls"] == 0 and warm.stats()["cache_hits"] == len(items)
    np.testing.assert_array_equal(a.values, b.values)
