"""Small file helpers shared by the training jobs (no heavy imports)."""

from __future__ import annotations

import json
import os
from pathlib import Path


def write_text_atomic(path: Path, text: str, newline: str | None = None) -> None:
    """Write ``text`` so that a reader sees the old file or the whole new one, never a truncated or
    half-written file: to a temporary file beside it (same folder, so the rename stays on one file
    system), then renamed over it with os.replace. ``newline`` is open()'s (``""`` writes the text's
    line endings as they are, as csv needs)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", newline=newline) as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_json_atomic(path: Path, obj, indent: int = 2) -> None:
    """Write ``obj`` as JSON so that a reader (or a resumed job) sees the old file or the whole new
    one, never a truncated file: to a temporary file beside it, then renamed over it. A run's
    result.json is written this way, last, so that its presence marks the run complete."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=indent, default=float))
    tmp.replace(path)
