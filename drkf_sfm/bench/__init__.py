"""Benchmarks of the features and of the SfM pipeline. The homography benchmark (``drkf-sfm
eval-homography``: datasets in ``homography.py``, MMA in ``metrics.py``, the run in
``evaluate.py``, figures in ``plots.py``, the sub-command in ``cli.py``); the DiverseBEV
relative-pose benchmark (``bev/``; ``drkf-sfm bev-build`` and ``bev-eval`` from ``bev_cli.py``;
pose errors and mAA in ``pose.py``); the SfM benchmark against pycolmap's own SIFT pipeline
(``sfm_compare/``); the feature store both feature benchmarks share (``feature_store.py``); and
the markdown tables of them all (``tables.py``), which the scripts in ``pipelines/`` only print.
"""
