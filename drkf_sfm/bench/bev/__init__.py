"""The DiverseBEV protocol: relative-pose ground truth and rotation-binned pairs from any
GPS-tagged survey, and the pose mAA of feature methods on them. ``build`` (``drkf-sfm
bev-build``, ``build.py``) reconstructs the survey with GPS priors, geo-registers and undistorts
it and writes a BEV folder with ``bev.json`` (``schema.py``), using the camera geometry of
``geometry.py`` and the pair draw of ``sampling.py``; ``evaluate`` (``drkf-sfm bev-eval``,
``evaluate.py``) matches every pair with each method, estimates its relative pose and scores
the mAA (``bench.pose``), with the figures of ``plots.py``. The public names of those modules
are re-exported here, so ``from drkf_sfm.bench import bev; bev.build(...)`` works.
"""

from __future__ import annotations

from .. import pose
from ..tables import bev_counts_table as counts_table
from ..tables import bev_summary_table as markdown_table
from .build import HISTOGRAM_PNG, BuildOptions, build
from .evaluate import (PAIR_CACHE, RESULTS_JSON, FeatureCache, PairCache, cached_records,
                       evaluate, evaluate_pair, match_reprojection, matched_keypoints,
                       method_records, picture_pairs, read_pair_cache, summarize)
from .geometry import (CORRECT_PX, DEPTH_RADIUS_PX, View, depth_at, inplane_angle_deg,
                       load_depth, project, reprojection_errors, roll_camera, roll_image, rotz,
                       save_depth, sparse_depth, views_from_reconstruction)
from .plots import draw_matches, plot_curves, plot_histogram
from .sampling import (DEFAULT_MIN_COVISIBLE, Candidate, SyntheticPlan, bin_candidates,
                       bin_index, bin_label, candidate_pairs, num_bins, plan_synthetic,
                       sample_pairs, synthetic_name)
from .schema import (BEV_JSON, FORMAT_VERSION, IMAGE_KEYS, PAIR_KEYS, image_entry, load_bev,
                     validate_bev, write_bev)

__all__ = [
    "BEV_JSON", "CORRECT_PX", "DEFAULT_MIN_COVISIBLE", "DEPTH_RADIUS_PX", "FORMAT_VERSION",
    "HISTOGRAM_PNG", "IMAGE_KEYS", "PAIR_CACHE", "PAIR_KEYS", "RESULTS_JSON", "bin_candidates",
    "bin_index", "bin_label", "build", "BuildOptions", "cached_records", "Candidate",
    "candidate_pairs", "counts_table", "depth_at", "draw_matches", "evaluate", "evaluate_pair",
    "FeatureCache", "image_entry", "inplane_angle_deg", "load_bev", "load_depth",
    "markdown_table", "match_reprojection", "matched_keypoints", "method_records", "num_bins",
    "PairCache", "picture_pairs", "plan_synthetic", "plot_curves", "plot_histogram", "pose",
    "project", "read_pair_cache", "reprojection_errors", "roll_camera", "roll_image", "rotz",
    "sample_pairs", "save_depth", "sparse_depth", "summarize", "synthetic_name",
    "SyntheticPlan", "validate_bev", "View", "views_from_reconstruction", "write_bev",
]
