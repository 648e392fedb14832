"""The map stage's time limit: one deadline shared by every mapping pass of a run.

A mapper that cannot succeed (a survey in groups that share nothing, snow) retries its initial
pair for as long as it is let; the stage is bounded instead, and the model built by then kept.
"""

from __future__ import annotations

import math
import time
from typing import Any

# The map stage's default time limit (all passes, re-maps included): pycolmap's own SIFT
# pipeline took 22 s for 11 photos and about 250 s for 75 on these machines; 20 s + 4 s a photo
# stays within 3x that (66 s, 750 s) and about twice our usual mapping time (docs/robustness.md).
MAP_TIME_BASE_S = 20.0
MAP_TIME_PER_IMAGE_S = 4.0


class Deadline:
    """The map stage's time limit, shared by every mapping pass of a run (a re-map and the
    second pass included): each incremental pass gets the time left as COLMAP's
    ``max_runtime_seconds``, which stops the mapper and keeps the models built so far."""

    def __init__(self, limit_s: float | None):
        self.limit_s = limit_s if limit_s and limit_s > 0 else None
        self.end = time.monotonic() + self.limit_s if self.limit_s else None
        self.reached = False

    def left(self) -> int | None:
        """Whole seconds left (at least 1), or None without a limit."""
        if self.end is None:
            return None
        return max(1, math.ceil(self.end - time.monotonic()))

    def passed(self) -> bool:
        # COLMAP checks its limit in whole seconds between images: within a second (or a tenth
        # of a short limit) of the end counts as reached
        if self.end is not None and time.monotonic() >= self.end - min(1.0, 0.1 * self.limit_s):
            self.reached = True
        return self.reached

    def note(self) -> dict[str, Any]:
        return {"limit_s": self.limit_s, "reached": self.reached}


def default_time_limit(num_images: int) -> float:
    """The map stage's default limit: ``MAP_TIME_BASE_S`` + ``MAP_TIME_PER_IMAGE_S`` a photo."""
    return MAP_TIME_BASE_S + MAP_TIME_PER_IMAGE_S * num_images
