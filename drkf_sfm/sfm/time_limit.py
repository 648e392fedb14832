"""The map stage's time limit: one deadline shared by every mapping pass of a run.

A mapper that cannot succeed (a survey in groups that share nothing, snow) retries its initial
pair for as long as it is let; the stage is bounded instead, and the model built by then kept.
"""

from __future__ import annotations

import math
import time
from typing import Any

# The map stage's default time limit (all passes, re-maps included), set against pycolmap's own
# SIFT pipeline on these machines: for 1600 x 1200 photos it took 22 s for 11 and about 250 s
# for 75; 20 s + 4 s a photo stays within 3x that (66 s, 750 s) and about twice our usual
# mapping time. Smaller photos give SIFT fewer features and pycolmap's whole pipeline runs
# faster (20-51 s for 30 photos of 640 x 480, 0.7-1.7 s a photo), while the learned features
# keep their budget and a mapper that cannot succeed still runs to the limit: so the limit
# shrinks with the square root of the photos' size below MAP_TIME_REFERENCE_PIXELS
# (640 x 480: 0.4x, 8 s + 1.6 s a photo; docs/robustness.md). Larger photos keep the
# reference's limit: extraction works at 1600 px at most.
MAP_TIME_BASE_S = 20.0
MAP_TIME_PER_IMAGE_S = 4.0
MAP_TIME_REFERENCE_PIXELS = 1600 * 1200
# The first attempt may use this share of the stage's limit, so that it cannot starve the
# recovery rungs (a fragmenting park survey once spent the whole 132 s limit on its first
# attempt and no rung ran). The default limit is the base formula above times
# 1 / FIRST_ATTEMPT_SHARE: the first attempt keeps the limit it always had and the rungs get
# as much again (at two thirds, a simulated survey in groups left its gps-seeded rung 7 s of
# the 20 s it needed); a user's --map-time-limit is split the same way.
FIRST_ATTEMPT_SHARE = 1 / 2
# A mapping pass whose largest model has not grown for this long is stopped (its models kept):
# STALL_SHARE of the stage's limit, at least STALL_MIN_S. A mapper that cannot succeed keeps
# starting small models that never reach the size of the largest; a mapper that progresses
# grows it every few seconds (caliterra: a photo every 1.7 s on average).
STALL_SHARE = 0.15
STALL_MIN_S = 30.0


class Deadline:
    """The map stage's time limit, shared by every mapping pass of a run (a re-map and the
    second pass included): each incremental pass gets the time left as COLMAP's
    ``max_runtime_seconds``, which stops the mapper and keeps the models built so far."""

    def __init__(self, limit_s: float | None, parent: "Deadline | None" = None):
        self.limit_s = limit_s if limit_s and limit_s > 0 else None
        self.end = time.monotonic() + self.limit_s if self.limit_s else None
        if parent is not None and parent.end is not None:
            self.end = parent.end if self.end is None else min(self.end, parent.end)
            self.limit_s = self.end - time.monotonic()
        self.parent = parent
        self.reached = False
        self.stalled: float | None = None  # set when a pass was stopped for not progressing

    def share(self, fraction: float) -> "Deadline":
        """A deadline for one attempt: ``fraction`` of the time left, never past this one's
        end (without a limit, none)."""
        left = self.left()
        return Deadline(None if left is None else fraction * left, parent=self)

    def root(self) -> "Deadline":
        """The stage's deadline this one is a share of (itself if none)."""
        root = self
        while root.parent is not None:
            root = root.parent
        return root

    def stall_s(self) -> float | None:
        """How long a pass may go without its largest model growing (None without a limit)."""
        root = self.root()
        if root.limit_s is None:
            return None
        return max(STALL_MIN_S, STALL_SHARE * root.limit_s)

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
            if self.parent is not None:
                self.parent.passed()
        return self.reached

    def note(self) -> dict[str, Any]:
        """report.json's ``map_time_limit``: the stage's limit and, for an attempt's share,
        its own; whether it was reached, and how long a stalled pass went without progress."""
        root = self.root()
        out: dict[str, Any] = {"limit_s": root.limit_s}
        if root is not self:
            out["attempt_limit_s"] = None if self.limit_s is None else round(self.limit_s, 1)
        out["reached"] = self.reached
        if self.stalled is not None:
            out["stalled_after_s"] = round(self.stalled, 1)
        return out


def size_scale(pixels: float | None) -> float:
    """The limit's factor for photos of ``pixels`` (width x height; None: 1): the square root
    of their share of MAP_TIME_REFERENCE_PIXELS, at most 1."""
    if not pixels or pixels <= 0:
        return 1.0
    return min(1.0, math.sqrt(pixels / MAP_TIME_REFERENCE_PIXELS))


def default_time_limit(num_images: int, pixels: float | None = None) -> float:
    """The map stage's default limit for ``num_images`` photos of ``pixels`` each (their
    median): ``MAP_TIME_BASE_S`` + ``MAP_TIME_PER_IMAGE_S`` a photo, times ``size_scale``,
    over ``FIRST_ATTEMPT_SHARE`` (the rungs' time on top of the first attempt's)."""
    first = size_scale(pixels) * (MAP_TIME_BASE_S + MAP_TIME_PER_IMAGE_S * num_images)
    return round(first / FIRST_ATTEMPT_SHARE, 1)


def database_pixels(db: Any) -> float | None:
    """The median photo size (width x height) of an open pycolmap ``Database``; None without
    images."""
    cameras = {c.camera_id: c.width * c.height for c in db.read_all_cameras()}
    sizes = sorted(cameras[im.camera_id] for im in db.read_all_images() if im.camera_id in cameras)
    return float(sizes[len(sizes) // 2]) if sizes else None
