"""Small file helpers shared by the training jobs (no heavy imports)."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import NoReturn


@contextmanager
def replacing(path: Path, tmp_name: str | None = None) -> Iterator[Path]:
    """A temporary path beside ``path`` (same folder, so the rename stays on one file system) for the
    caller to write; on a clean exit it is renamed over ``path`` with os.replace, so a reader sees
    the old file or the whole new one, never a truncated one; on any exception it is removed.
    ``tmp_name`` names it where a writer insists on a suffix (SB3's save appends ".zip")."""
    path = Path(path)
    tmp = path.with_name(tmp_name or path.name + ".tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text_atomic(path: Path, text: str, newline: str | None = None) -> None:
    """Write ``text`` through :func:`replacing`. ``newline`` is open()'s (``""`` writes the text's
    line endings as they are, as csv needs)."""
    with replacing(path) as tmp, open(tmp, "w", newline=newline) as fh:
        fh.write(text)


def write_json_atomic(path: Path, obj, indent: int = 2) -> None:
    """Write ``obj`` as JSON through :func:`replacing`, so that a reader (or a resumed job) never sees
    a truncated file. A run's result.json is written this way, last, so that its presence marks the
    run complete."""
    write_text_atomic(path, json.dumps(obj, indent=indent, default=float))


def usage_error(prog: str, problem: str) -> NoReturn:
    """A setting no run can use: one line, exit status 2, as argparse (and vias-runtime,
    vias-household, vias-critic) report a usage error."""
    import sys  # noqa: PLC0415

    print(f"{prog}: error: {problem}", file=sys.stderr)
    raise SystemExit(2)
