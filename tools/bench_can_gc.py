#!/usr/bin/env python
"""The garbage collector against the CAN backend's SYNC deadline, in a process with a large heap.

    .venv/bin/python tools/bench_can_gc.py [--ticks 300] [--heap 300000] [--alloc 3000] [--modes none guard freeze]

For each mode, in a fresh subprocess (the collector's state is per process): torch imported and
``--heap`` long-lived entries built, each a dict holding a list (a training process, or the test
suite, looks like this), then a session of the CAN backend with the simulated drive chain on a virtual bus, ``--ticks``
read/write exchanges, each tick allocating ``--alloc`` such entries and keeping a tenth of
them (so the heap grows, as a long run's does). Prints per mode: full (generation-2) collections
during the session and their durations, the young collections, SYNC round-trip median / p99 / max,
and the error that ended the session, if any.

Modes:
- ``guard``: the backend as shipped (``runtime/backends/gc_guard.py``: no full collection while
  the drives are active);
- ``none``: the guard disabled, Python's default thresholds;
- ``freeze``: the guard disabled, ``gc.freeze()`` after the heap is built (tried on 18 Dec and
  dropped).

A full collection between a SYNC and its replies ends the run on a SYNC timeout (50 ms by
default); whether one lands there is chance, so a mode's risk is read from its full collections'
count and length, not from whether this run happened to fail.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys


def session(mode: str, ticks: int, heap_n: int, alloc: int) -> dict:
    import dataclasses
    import gc
    import time

    import numpy as np
    import torch  # noqa: F401  (a big-heap process)

    from vias.runtime.backends import BackendError, JointCommand, gc_guard, make_backend
    from vias.runtime.config import load_profile

    heap = [{"i": i, "l": [i]} for i in range(heap_n)]
    if mode != "guard":
        gc_guard.hold = gc_guard.release = lambda owner: None
    if mode == "freeze":
        gc.collect()
        gc.freeze()
    full_ms: list[float] = []
    young = [0]
    t_start = [0.0]

    def count(phase, info):
        if phase == "start":
            t_start[0] = time.perf_counter()
        elif info["generation"] == 2:
            full_ms.append((time.perf_counter() - t_start[0]) * 1e3)
        else:
            young[0] += 1

    prof = load_profile("ned_can_sim")
    prof = dataclasses.replace(prof, backend=dataclasses.replace(prof.backend, options={**prof.backend.options, "channel": f"bench-gc-{mode}"}))
    b = make_backend(prof)
    b.connect()
    b.activate(0)
    gc.callbacks.append(count)
    err, done = None, 0
    try:
        for k in range(ticks):
            s = b.read(k * 0.04, 0.04)
            junk = [{"k": k, "x": [j]} for j in range(alloc)]
            heap.extend(junk[: alloc // 10])
            b.write(k * 0.04, 0.04, JointCommand(s.joint_pos, 0.01))
            done = k + 1
    except BackendError as e:
        err = str(e)
    finally:
        gc.callbacks.remove(count)
        rtts = [x * 1e3 for x in b._rtts]
        b.disconnect()
    return dict(mode=mode, ticks=done, full_ms=full_ms, young=young[0], error=err, heap=len(heap),
                rtt=[float(np.median(rtts)), float(np.percentile(rtts, 99)), float(np.max(rtts))] if rtts else None)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--heap", type=int, default=300_000, help="long-lived entries (a dict holding a list) built before the session")
    ap.add_argument("--alloc", type=int, default=3000, help="entries allocated per tick (a tenth kept)")
    ap.add_argument("--modes", nargs="+", default=["none", "guard", "freeze"], choices=["none", "guard", "freeze"])
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(session(a.child, a.ticks, a.heap, a.alloc)))
        return 0
    print(f"CAN session of {a.ticks} ticks, simulated drives, torch imported, {a.heap:,} long-lived entries, "
          f"{a.alloc:,} allocated per tick ({a.alloc // 10:,} kept); a fresh process per mode")
    print(f"{'mode':<7} {'full GCs':>8} {'full GC ms (min-max)':>21} {'young GCs':>9} {'SYNC rtt ms med/p99/max':>24}  ended")
    for mode in a.modes:
        out = subprocess.run([sys.executable, __file__, "--child", mode, "--ticks", str(a.ticks), "--heap", str(a.heap),
                              "--alloc", str(a.alloc)], capture_output=True, text=True)
        if out.returncode != 0:
            print(f"{mode:<7} failed: {out.stderr.strip().splitlines()[-1] if out.stderr.strip() else out.returncode}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        f = r["full_ms"]
        span = f"{min(f):.0f}-{max(f):.0f}" if f else "-"
        rtt = "/".join(f"{x:.2f}" for x in r["rtt"]) if r["rtt"] else "-"
        end = f"error after {r['ticks']} ticks: {r['error'][:90]}" if r["error"] else f"all {r['ticks']} ticks"
        print(f"{mode:<7} {len(f):>8} {span:>21} {r['young']:>9} {rtt:>24}  {end}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
