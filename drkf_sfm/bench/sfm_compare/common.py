"""What the SfM benchmark's pipelines share: the ``bench.json`` record and progress lines."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Mapping

BENCH_FILE = "bench.json"


def log(msg: str) -> None:
    """One progress line, timestamped (UTC), flushed at once for a log file."""
    print(f"[bench {time.strftime('%H:%M:%S', time.gmtime())}] {msg}", flush=True)


def read_json(path: Path) -> dict[str, Any]:
    """A JSON file's content; {} when it is missing or unreadable."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def finished(folder: Path, settings: Mapping[str, Any]) -> dict[str, Any] | None:
    """The bench record of a finished run with the same settings, else None."""
    rec = read_json(folder / BENCH_FILE)
    if rec.get("complete") and rec.get("settings") == json.loads(json.dumps(settings)):
        return rec
    return None
