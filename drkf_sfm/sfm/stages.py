"""One resume mechanism for every multi-stage job (reconstruct, bev-build, the SfM benchmark).

A job folder holds ``state.json``: for each finished stage, a digest of what it was made from
(settings, input file digests, the previous stage's digest) and how long it took. A stage
whose digest matches and whose outputs exist is skipped; otherwise it runs, and only when it
returns is it marked done (written atomically), so an interrupted stage runs again. Forgetting
a stage forgets the ones after it that depend on it, because their digest includes its digest.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, TypeVar

from ..atomic import write_json

logger = logging.getLogger(__name__)

STATE_FILE = "state.json"
T = TypeVar("T")


def digest(*parts: Any) -> str:
    """Stable digest of JSON-able parts (paths and other objects by their ``str``)."""
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def file_digest(path: str | Path) -> str:
    """Digest of a file's bytes ("" when it does not exist)."""
    path = Path(path)
    if not path.is_file():
        return ""
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class Stages:
    """The stages of one job folder, with their state in ``folder/state.json``.

    ``settings`` are recorded too, so a report can say what a finished run was made with.
    """

    def __init__(self, folder: str | Path, settings: dict[str, Any] | None = None):
        self.path = Path(folder) / STATE_FILE
        try:
            self.data: dict[str, Any] = json.loads(self.path.read_text())
        except (OSError, ValueError):
            self.data = {}
        self.data.setdefault("stages", {})
        self.data.setdefault("timings_s", {})
        if settings is not None:
            self.previous_settings = dict(self.data.get("settings", {}))
            self.data["settings"] = settings
        self.timings: dict[str, float | None] = {}
        self.resumed: list[str] = []

    # ------------------------------------------------------------ queries

    def key(self, stage: str) -> str | None:
        """The digest a finished stage was marked with (None if not finished)."""
        return self.data["stages"].get(stage)

    def done(self, stage: str, key: str, outputs: Iterable[str | Path] = ()) -> bool:
        return self.key(stage) == key and all(Path(p).exists() for p in outputs)

    # ------------------------------------------------------------ changes

    def save(self) -> None:
        write_json(self.path, self.data, indent=2)

    def mark(self, stage: str, key: str) -> None:
        self.data["stages"][stage] = key
        self.save()

    def forget(self, *stages: str) -> None:
        for s in stages:
            self.data["stages"].pop(s, None)
        self.save()

    def reset(self) -> None:
        """Forget every stage (``--overwrite``)."""
        self.data["stages"], self.data["timings_s"] = {}, {}
        self.save()

    @contextlib.contextmanager
    def timed(self, stage: str) -> Iterator[None]:
        """Time a piece of work under ``stage`` (also work that is not a resumable stage)."""
        t0 = time.perf_counter()
        yield
        self.timings[stage] = round(time.perf_counter() - t0, 2)
        self.data["timings_s"][stage] = self.timings[stage]

    def add(self, stage: str, seconds: float) -> None:
        """Count ``seconds`` of earlier work (a first try) in ``stage``'s time."""
        self.timings[stage] = round((self.timings.get(stage) or 0.0) + seconds, 2)
        self.data["timings_s"][stage] = self.timings[stage]

    def skip(self, stage: str) -> None:
        """Record a stage as resumed: its time is the one recorded when it ran."""
        self.timings[stage] = self.data["timings_s"].get(stage)
        self.resumed.append(stage)
        logger.info("[%s] already done, skipped", stage)

    def run(self, stage: str, key: str, work: Callable[[], T], outputs: Iterable[str | Path] = (),
            message: str | None = None) -> T | None:
        """Run ``work`` unless ``stage`` is done with ``key`` (and ``outputs`` exist); returns
        what ``work`` returned, or None when skipped."""
        outputs = list(outputs)
        if self.done(stage, key, outputs):
            self.skip(stage)
            return None
        self.data["stages"].pop(stage, None)
        if message:
            logger.info("[%s] %s", stage, message)
        with self.timed(stage):
            result = work()
        self.mark(stage, key)
        return result
