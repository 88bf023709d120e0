"""Evaluation metrics (paper "Scene Level Motion Forecasting Metrics" and supplementary):
pure, masked functions per scene plus dataset reductions."""
from ilvm_jax.metrics.collision import (collision_rate_by_horizon, first_collision_step,
                                        future_headings, ground_truth_overlap_rate,
                                        scene_collision_rate)
from ilvm_jax.metrics.detection import (average_precision, detection_ap, match_detections,
                                        precision_recall_curve, score_threshold_at_recall)
from ilvm_jax.metrics.displacement import (WEIGHT_KEYS, actor_displacement_errors, l2_errors,
                                           reduce_scenes, scene_displacement_errors)
from ilvm_jax.metrics.hit_rate import (cumulative_hit_rate, default_thresholds,
                                       hit_rate_counts, reduce_hit_rate)
from ilvm_jax.metrics.track_errors import (along_cross_errors, ground_truth_headings,
                                           track_error_breakdown)
