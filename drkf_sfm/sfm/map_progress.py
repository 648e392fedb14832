"""Progress and liveness of a mapping pass: the bar of photos registered, the stall watch that
stops an incremental pass which no longer progresses, and the heartbeat of a mapper without
per-image callbacks."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pycolmap
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm


class Progress:
    """A tqdm bar of the images registered in the model being built, fed by pycolmap's mapper
    callbacks (called after the initial pair and after each further image is registered), so
    a long mapping shows a sign of life and an estimate at no cost to the mapper."""

    def __init__(self, num_images: int, start: int = 0, stall: "Stall | None" = None) -> None:
        self.bar = tqdm(total=num_images, desc="[map] images registered", unit="img")
        self.bar.n, self.model, self.stall = start, 0, stall

    def initial_pair(self) -> None:
        # Each new model (a restart after a failed start, or a second block) counts from 2.
        self.model += 1
        if self.model > 1:
            self.bar.set_postfix_str(f"model {self.model}", refresh=False)
        self.bar.n = 2
        self.bar.refresh()
        if self.stall is not None:
            self.stall.registered(2)

    def next_image(self) -> None:
        self.bar.update(1)
        if self.stall is not None:
            self.stall.registered(self.bar.n)

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.close()


class Stall:
    """Stops an incremental pass (through pycolmap's cancellation token) once its largest
    model has not grown for ``seconds``: a mapper that cannot succeed keeps starting small
    models, or retrying the last photos, until its time limit; the models built so far are
    kept, as at the limit. A pass whose model holds every photo is never stopped."""

    def __init__(self, seconds: float, num_images: int, start: int = 0) -> None:
        self.token = pycolmap.CancellationToken()
        self.seconds, self.num_images = seconds, num_images
        self.best, self.last, self.stalled = start, time.monotonic(), False
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="map-stall", daemon=True)

    def registered(self, size: int) -> None:
        """The model being built now holds ``size`` photos."""
        if size > self.best:
            self.best, self.last = size, time.monotonic()

    def _watch(self) -> None:
        while not self._done.wait(min(1.0, self.seconds / 4)):
            if self.best < self.num_images and time.monotonic() - self.last > self.seconds:
                self.stalled = True
                self.token.cancel()
                return

    def __enter__(self) -> "Stall":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._thread.join()


HEARTBEAT_S = 5.0  # how often the bar of a mapper without callbacks redraws its elapsed time


def one_run(name: str, mapping_fn: Any, database_path: Path, image_dir: Path, work: Path,
             pipeline: Any) -> dict:
    """A mapper without per-image callbacks: one step of progress for the whole run, redrawn
    every ``HEARTBEAT_S`` so its elapsed time shows the run is alive (it can take an hour)."""
    with logging_redirect_tqdm(), tqdm(total=1, desc=f"[map] {name} SfM", unit="run") as bar:
        done = threading.Event()

        def heartbeat() -> None:  # pycolmap releases the GIL while it maps (seen: 5 s ticks)
            while not done.wait(HEARTBEAT_S):
                bar.refresh()

        beat = threading.Thread(target=heartbeat, name="map-heartbeat", daemon=True)
        beat.start()
        try:
            models = mapping_fn(str(database_path), str(image_dir), str(work), options=pipeline)
        finally:
            done.set()
            beat.join()
        bar.update(1)
    return models
