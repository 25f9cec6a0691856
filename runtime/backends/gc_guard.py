"""No full garbage collections while drives run on deadlines.

CPython's cyclic collector runs a full (generation-2) collection now and then, and it traverses
every container object in the process: in a process with a large heap (torch imported, a few
hundred thousand objects) one took 166-221 ms in ``tools/bench_can_gc.py``, several times the CAN backend's 50 ms SYNC
timeout. All threads wait for it, so one falling between a SYNC and its replies ends the run on a
SYNC timeout that no drive caused.

While at least one session is held, this module raises the generation-2 threshold out of reach,
after one full collection made at the start, before the drives go OPERATIONAL, where a pause costs
nothing. The young generations are still collected (their cost grows with what was allocated
lately, not with the heap), so most cyclic garbage is still freed; what survives two young
collections and then becomes garbage waits for the first full collection after the session. The
previous thresholds come back when the last session ends. Sessions are counted by owner (a
backend holds from activate to deactivate and releases again on disconnect, a no-op by then); an
owner dropped without either keeps its hold.

Why not ``gc.freeze()``: frozen objects are skipped, but everything allocated after the freeze is
not, and CPython 3.11 starts a full collection only once the objects promoted since the last one
exceed a quarter of those that one left in generation 2, a count from which the frozen heap is
then missing: full collections come more often. ``tools/bench_can_gc.py`` (300 CAN ticks in a
big-heap process, 3,000 allocations a tick, 300 kept) measured 17 full collections of 13-33 ms after
a freeze, 7 of 166-221 ms with neither, none under this guard (25 Dec). ``gc.disable()`` would
also stop the young collections, so a long session would keep all its cyclic garbage.
"""

from __future__ import annotations

import gc
import threading

_NEVER = 1 << 30  # generation-1 collections before a full one: never, in practice
_lock = threading.RLock()  # re-entrant: a finalizer run by a young collection inside may call in
_owners: set[int] = set()
_saved: tuple[int, int, int] | None = None  # the thresholds to put back; kept until they are


def hold(owner: object) -> None:
    """``owner`` (a backend) starts a session with no full collections. Holding twice is one hold.

    Each step leaves a state ``release`` can undo, so a Ctrl-C between two steps loses nothing:
    the thresholds to restore are saved before they change, and saved only once."""
    global _saved
    key = id(owner)
    if key in _owners:
        return
    if not _owners:
        gc.collect()  # outside the lock: a finalizer it runs may hold or release
    with _lock:
        if key in _owners:
            return
        if _saved is None:
            _saved = gc.get_threshold()
        _owners.add(key)
        t0, t1, _ = _saved
        gc.set_threshold(t0, t1, _NEVER)


def release(owner: object) -> None:
    """``owner``'s session ends; the last one to end puts the thresholds back (before it leaves the
    count, so an interrupt in between leaves a hold that a second release still ends). Releasing
    what is not held does nothing, so a backend may release on every way out."""
    global _saved
    key = id(owner)
    with _lock:
        if key not in _owners:
            return
        if _owners == {key} and _saved is not None:  # the last: thresholds back before it stops counting
            gc.set_threshold(*_saved)
        _owners.discard(key)
        if not _owners:
            _saved = None


def held() -> bool:
    return bool(_owners)
