"""Metrics: the KITTI road devkit (MaxF, AP, PRE, REC, FPR, FNR, BEV), depth SILog, normal angular errors."""

from roadseg_model.metrics.bev import BevGrid, bev_homography, bev_lookup, label_to_bev, to_bev
from roadseg_model.metrics.dense import NormalAccumulator, SilogAccumulator, angular_errors, silog
from roadseg_model.metrics.road import (
    MetricError,
    RoadCounts,
    RoadEvaluator,
    counts_from_label,
    eval_counts,
    evaluate_road,
    road_scores,
    thresholds,
    to_probability,
)

__all__ = [
    "BevGrid",
    "bev_homography",
    "bev_lookup",
    "label_to_bev",
    "to_bev",
    "NormalAccumulator",
    "SilogAccumulator",
    "angular_errors",
    "silog",
    "MetricError",
    "RoadCounts",
    "RoadEvaluator",
    "counts_from_label",
    "eval_counts",
    "evaluate_road",
    "road_scores",
    "thresholds",
    "to_probability",
]
