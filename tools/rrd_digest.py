#!/usr/bin/env python
"""Digest or compare the scalar streams of ``vias-runtime`` Rerun logs.

    .venv/bin/python tools/rrd_digest.py RUN.rrd                 # one line per entity: rows, sha256
    .venv/bin/python tools/rrd_digest.py A.rrd B.rrd             # compare; exit 1 on any difference
    .venv/bin/python tools/rrd_digest.py A.rrd B.rrd --ignore backend/   # without the link's wall-clock figures

Every scalar entity on the ``tick`` timeline is read back (``vias.runtime.recorder.read_scalars``)
and hashed over its tick indices and float64 values, so two logs compare equal only if every
logged stream (joints, commands, TCP, observation, action, reward, IK, trajectory, ...) is bit for
bit the same. Used to check that a change meant to be behaviour-neutral (e.g. a hot-path
optimisation) leaves a run's trajectories untouched, and to compare runs across profiles. Text
entities (events, profile) and images are not compared.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import numpy as np


def scalar_entities(path: Path) -> list[str]:
    from rerun.chunk import RrdReader

    names = set()
    for chunk in RrdReader(str(path)).stream():
        rb = chunk.to_record_batch()
        if "tick" in rb.schema.names and any(k.startswith("Scalars") for k in rb.schema.names):
            names.add(chunk.entity_path.lstrip("/"))
    return sorted(names)


def streams(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    from vias.runtime.recorder import read_scalars

    if not path.exists():
        raise SystemExit(f"rrd_digest: {path}: no such file")
    try:
        return {name: read_scalars(path, name) for name in scalar_entities(path)}
    except (RuntimeError, OSError, ValueError) as e:  # rerun's reader raises RuntimeError for a file that is not an .rrd
        raise SystemExit(f"rrd_digest: {path}: not a readable Rerun recording ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None


def digest(ticks: np.ndarray, vals: np.ndarray) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(ticks, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(vals, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rrd", nargs="+", type=Path, help="one log to digest, or two to compare")
    ap.add_argument("--ignore", action="append", default=[], metavar="PREFIX",
                    help="leave out entities starting with PREFIX, e.g. backend/ (a hardware link's wall-clock round trips)")
    args = ap.parse_args(argv)
    if len(args.rrd) > 2:
        ap.error("give one .rrd to digest or two to compare")
    if any(not p.strip("/") for p in args.ignore):
        ap.error("--ignore needs an entity prefix such as backend/ (an empty one would leave out every stream)")
    if len(args.rrd) == 1:
        for name, (t, v) in streams(args.rrd[0]).items():
            if name.startswith(tuple(args.ignore)):
                continue
            print(f"{name:<34} {len(t):>7} rows  {digest(t, v)}")
        return 0
    a, b = ({k: v for k, v in streams(p).items() if not k.startswith(tuple(args.ignore))} for p in args.rrd)
    differ = 0
    for name in sorted(set(a) | set(b)):
        if name not in a or name not in b:
            print(f"{name:<34} only in {args.rrd[0] if name in a else args.rrd[1]}")
            differ += 1
            continue
        (ta, va), (tb, vb) = a[name], b[name]
        if digest(ta, va) == digest(tb, vb) and va.shape == vb.shape:  # the bytes: -0.0 is not 0.0 here
            continue
        differ += 1
        if ta.shape != tb.shape or not np.array_equal(ta, tb):
            print(f"{name:<34} ticks differ ({len(ta)} vs {len(tb)} rows)")
            continue
        if va.shape != vb.shape:
            print(f"{name:<34} widths differ ({va.shape[1:]} vs {vb.shape[1:]})")
            continue
        ba, bb = va.view(np.uint64).reshape(len(va), -1), vb.view(np.uint64).reshape(len(vb), -1)
        rows = np.flatnonzero(np.any(ba != bb, axis=1))
        i = rows[0]
        d = np.abs(va - vb)
        both_finite = np.isfinite(va) & np.isfinite(vb)
        numeric = d[both_finite]
        parts = [f"max |diff| {numeric.max():.3g}"] if numeric.size and numeric.max() > 0 else []
        # a NaN or an infinity against another value has no finite |diff|: it used to read "max |diff| 0"
        nan_vs = int(np.count_nonzero(np.isnan(va) != np.isnan(vb)))
        inf_vs = int(np.count_nonzero(~both_finite & ~np.isnan(va) & ~np.isnan(vb) & (va != vb)))
        if nan_vs:
            parts.append(f"{nan_vs} NaN against a number")
        if inf_vs:
            parts.append(f"{inf_vs} infinity against another value")
        gap = ", ".join(parts) or "sign-of-zero or NaN-payload differences only"
        print(f"{name:<34} {len(rows)} of {len(ta)} rows differ; first at tick {ta[i]}, {gap}")
    n = len(set(a) | set(b))
    if n == 0:  # nothing compared is no evidence that two runs agree
        print("no scalar stream on a 'tick' timeline in either file (a vias-runtime recording of the twin has 17): nothing compared")
        return 1
    print(f"{n - differ} of {n} scalar streams bit-identical" + ("" if differ == 0 else f"; {differ} differ"))
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
