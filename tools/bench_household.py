#!/usr/bin/env python
"""Print the household text world's throughput (steps/s). Same as `vias-household bench`.

    .venv/bin/python tools/bench_household.py --steps 100000
"""

import argparse

from vias.training.household.bench import main

if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--steps", type=int, default=100_000)
    steps = p.parse_args().steps
    if steps < 1:
        p.error("--steps must be >= 1")
    main(steps)
