"""No full garbage collections while drives run on deadlines.

CPython's cyclic collector runs a full (generation-2) collection now and then, and it traverses
every container object in the process: in a process with a large heap (torch imported, a few
hundred thousand objects) one took 180-330 ms here, several times the CAN backend's 50 ms SYNC
timeout. All threads wait for it, so one falling between a SYNC and its replies ends the run on a
SYNC timeout that no drive caused.

While at least one session is held, this module raises the generation-2 threshold out of reach,
after one full collection made at the start, before the drives go OPERATIONAL, where a pause costs
nothing. The young generations are still collected (their cost grows with what was allocated
lately, not with the heap), so most cyclic garbage is still freed; what survives two young
collections and then becomes garbage waits for the first full collection after the session. The
previous thresholds come back when the last session ends.

Why not ``gc.freeze()``: frozen objects are skipped, but everything allocated after the freeze is
not, and CPython 3.11 starts a full collection only once the objects promoted since the last one
exceed a quarter of those that one left in generation 2, a count from which the frozen heap is
then missing: full collections come more often. A scratch run (300 CAN ticks in a big-heap
process, 3,000 allocations a tick, 300 kept) had 17 full collections of 21-55 ms after a freeze,
7 of 179-196 ms with neither, none under this guard; a trial of freezing on 18 Dec missed SYNC
deadlines in every big-heap run. ``gc.disable()`` would also stop the young collections, so a
long session would keep all its cyclic garbage.
"""

from __future__ import annotations

import gc
import threading

_NEVER = 1 << 30  # generation-1 collections before a full one: never, in practice
_lock = threading.Lock()
_holders = 0
_saved: tuple[int, int, int] | None = None


def hold() -> None:
    """Start a session with no full collections (nested sessions count; each needs a release)."""
    global _holders, _saved
    with _lock:
        if _holders == 0:
            gc.collect()
            _saved = gc.get_threshold()
            t0, t1, _ = _saved
            gc.set_threshold(t0, t1, _NEVER)
        _holders += 1


def release() -> None:
    """End a session; the last one puts the thresholds back. Extra releases do nothing."""
    global _holders, _saved
    with _lock:
        if _holders == 0:
            return
        _holders -= 1
        if _holders == 0 and _saved is not None:
            gc.set_threshold(*_saved)
            _saved = None


def held() -> bool:
    return _holders > 0
