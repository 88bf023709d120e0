"""Geometry shared by every module: SE(2) frames (`frames`), the BEV grid (`grid`) and
rotated boxes (`boxes`). Every name is re-exported here (`from ilvm_jax.geometry import
BevGrid`)."""
from ilvm_jax.geometry.boxes import (BOX_COLUMNS, box_corners, box_iou, box_iou_matrix,
                                     boxes_overlap, pack_boxes, separating_gap, unpack_boxes)
from ilvm_jax.geometry.frames import (array_module, from_frame, relative_pose,
                                      rotation_matrix, sumo_to_centre, to_frame, wrap_angle)
from ilvm_jax.geometry.grid import BevGrid

__all__ = ["BOX_COLUMNS", "BevGrid", "array_module", "box_corners", "box_iou",
           "box_iou_matrix", "boxes_overlap", "from_frame", "pack_boxes", "relative_pose",
           "rotation_matrix", "separating_gap", "sumo_to_centre", "to_frame", "unpack_boxes",
           "wrap_angle"]
