"""Small file helpers shared by the training jobs (no heavy imports)."""

from __future__ import annotations

import json
from pathlib import Path


def write_json_atomic(path: Path, obj, indent: int = 2) -> None:
    """Write ``obj`` as JSON so that a reader (or a resumed job) sees the old file or the whole new
    one, never a truncated file: to a temporary file beside it, then renamed over it. A run's
    result.json is written this way, last, so that its presence marks the run complete."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=indent, default=float))
    tmp.replace(path)
