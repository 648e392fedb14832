"""bench/tables.py: the homography, upsampling and BEV summary tables (the format of docs/results.md)."""

from __future__ import annotations

from drkf_sfm.bench import tables


def _mma(v: float) -> dict:
    return {str(t): v for t in range(1, 11)}


def test_homography_table_rows_missing_split_and_time():
    results = {"splits": {
        "standard": {"methods": {"a": {"mma": _mma(0.5), "mean_keypoints": 1000.4,
                                       "mean_matches": 300.6, "time_per_image_s": 0.2}}},
        "rotated": {"methods": {"a": {"mma": _mma(0.25), "mean_keypoints": 999.0,
                                      "mean_matches": 100.0, "time_per_image_s": 0.4},
                                "b": {"mma": _mma(1.0), "mean_keypoints": 10.0,
                                      "mean_matches": 5.0, "time_per_image_s": None}}}}}
    lines = tables.homography_table(results).splitlines()
    assert lines[0] == ("| method | standard MMA@1/3/5/10 | standard #kp | standard #matches | "
                        "rotated MMA@1/3/5/10 | rotated #kp | rotated #matches | s/img |")
    assert lines[1] == "|" + "---|" * 8
    assert lines[2] == "| a | 0.50/0.50/0.50/0.50 | 1000 | 301 | 0.25/0.25/0.25/0.25 | 999 | 100 | 0.30 |"
    assert lines[3] == "| b | n/a | n/a | n/a | 1.00/1.00/1.00/1.00 | 10 | 5 | n/a |"
    assert tables.homography_table(results, at=(1,)).splitlines()[2].startswith("| a | 0.50 | 1000 |")


def test_upsample_table():
    results = {"splits": {"rotated": {"methods": {"drkf x2": {
        "mma": _mma(0.125), "mean_matches": 41.5, "time_per_image_s": 1.234}}}}}
    assert tables.upsample_table(results).splitlines()[2] == \
        "| rotated | drkf x2 | 0.12/0.12/0.12/0.12 | 42 | 1.23 |"


def test_bev_summary_and_counts_tables():
    e = {"maa_rot": 0.5, "maa_trans": 0.25, "maa_both": 0.125, "n_pairs": 24, "failed": 2,
         "mean_matches": 99.5, "mean_inliers": 40.4}
    lines = tables.bev_summary_table({"sift": e}).splitlines()
    assert lines[0].startswith("| method | mAA rot | mAA trans | mAA both | pairs |")
    assert lines[2] == "| sift | 0.500 | 0.250 | 0.125 | 24 | 2 | 100 | 40 |"
    meta = {"real_counts_per_bin": {"0": 3, "180": 1}, "synthetic_counts_per_bin": {"180": 2, "0": 0}}
    assert tables.bev_counts_table(meta).splitlines() == [
        "| bin [deg] | 0 | 180 |", "|---|---|---|", "| real | 3 | 1 |", "| synthetic | 0 | 2 |"]
