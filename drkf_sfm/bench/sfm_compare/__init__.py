"""The SfM benchmark: our pipeline and pycolmap's own SIFT pipeline side by side on the same
photos (``compare.run``, ``pipelines/bench_sfm.py``), each geo-registered to the same EXIF GPS in
the same local ENU frame by our ``georef``: ``ours.py`` runs ``drkf_sfm.sfm.reconstruct``,
``subsets.py`` both on small neighbouring subsets, ``peer.py`` pycolmap's extraction, matching and mapping with a per-stage resume, ``residuals.py``
the GPS-residual analysis by strip direction, and ``bench.tables.sfm_summary_markdown`` the
table; the camera-model study behind ``reconstruct``'s default lens model is
``camera_models.py`` (``pipelines/camera_model_ba.py``).
"""

from __future__ import annotations

from .common import BENCH_FILE
from .compare import BenchOptions, agreement_with_first, run, summarise
from .ours import SHARED_STAGES, run_ours
from .peer import MIN_PAIR_INLIERS, PEER_MATCHING, pair_counts, peer_extract, run_peer
from .residuals import (STRIP_TURN_DEG, flight_axis, residual_pattern, residual_vectors,
                        strip_directions)

__all__ = [
    "BENCH_FILE", "MIN_PAIR_INLIERS", "PEER_MATCHING", "SHARED_STAGES", "STRIP_TURN_DEG",
    "BenchOptions", "agreement_with_first", "flight_axis", "pair_counts", "peer_extract",
    "residual_pattern", "residual_vectors", "run", "run_ours", "run_peer", "strip_directions",
    "summarise",
]
