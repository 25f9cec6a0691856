#!/usr/bin/env python
"""Digest the weights of exported ONNX policies, leaving their metadata out.

    .venv/bin/python tools/onnx_weights_digest.py A.onnx [B.onnx ...]   # one line per file
    .venv/bin/python tools/onnx_weights_digest.py A.onnx B.onnx --compare   # exit 1 unless all equal

Two trainings of one recipe write different bytes even when they learned the same network: the
metadata records the command, the commit and the machine. This hashes only the graph's
initializers (each one's name, dtype, shape and raw values, in graph order), so equal digests mean
bit-identical weights, normalisation statistics and clips.
"""

from __future__ import annotations

import argparse
import hashlib
import sys


def weights_digest(path: str) -> str:
    import onnx
    from onnx import numpy_helper

    h = hashlib.sha256()
    for t in onnx.load(path).graph.initializer:
        a = numpy_helper.to_array(t)
        h.update(f"{t.name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="onnx_weights_digest.py", description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("--compare", action="store_true", help="exit 1 unless every file has the same digest")
    a = ap.parse_args(argv)
    try:
        digests = [weights_digest(f) for f in a.files]
    except Exception as e:  # a missing or unreadable file: one line, exit 2
        print(f"onnx_weights_digest.py: error: {e}", file=sys.stderr)
        return 2
    for f, d in zip(a.files, digests):
        print(f"{d[:16]}  {f}")
    if a.compare:
        same = len(set(digests)) == 1
        print("same weights" if same else "weights differ")
        return 0 if same else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
