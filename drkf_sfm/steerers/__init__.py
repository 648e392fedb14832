"""Steerers: linear maps on descriptors for quarter turns of the image (``steerer``), fitted
to a fixed extractor from exact quarter turns of training photos (``fit``); the steered
matcher that uses them is ``drkf_sfm.matching.matchers.steered``."""

from .steerer import STEERERS_DIR, Steerer, load, resolve, shipped

__all__ = ["STEERERS_DIR", "Steerer", "load", "resolve", "shipped"]
