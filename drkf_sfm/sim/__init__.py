"""Simulated drone surveys with exact ground truth (``drkf-sfm simulate-survey``).

``simulate(SimConf(photos=N), OUT)`` renders N photos of a textured height field from a
lawn-mower flight plan into ``OUT/images`` (JPEG with EXIF GPS and focal) and writes
``OUT/truth.json``; ``pose_errors(model, truth)`` scores a reconstruction against it.
"""

from .simulate import Scene, SimConf, simulate
from .truth import TRUTH_FILE, Truth, pose_errors, umeyama

__all__ = ["Scene", "SimConf", "simulate", "Truth", "TRUTH_FILE", "pose_errors", "umeyama"]
