"""Evaluation metrics, one module per task: depth (KITTI Eigen, Make3D), flow (KITTI, Sintel,
Middlebury), scene flow (KITTI 2015), odometry (KITTI devkit, kitti-odom-eval, 5-frame ATE) and
moving-object segmentation. The benchmark protocols (epc.protocols), epc.eval and training-time
evaluation all call these functions; docs/evaluation.md describes each protocol.

Inputs are numpy arrays or torch tensors (any float dtype, any device); metrics are computed in
float64 numpy and returned as dicts of python floats. Depths are metres, disparities pixels, masks
boolean (H, W), flows (H, W, 2) (u, v) in pixels, poses (N, 4, 4) camera-to-world.
"""
from .common import as_flow_hw2
from .depth import (DEPTH_THRESHOLDS, GARG_CROP, KITTI_BASELINE, MAKE3D_GRID_CROP_ROWS, MAKE3D_GRID_SIZE,
                    MAKE3D_IMAGE_CROP_ROWS, MAKE3D_IMAGE_SIZE, MAKE3D_MAX_DEPTH, MAX_DEPTH, MIN_DEPTH, MeanAccumulator,
                    depth_errors, depth_to_disparity, disparity_to_depth, eval_depth_kitti, eval_depth_make3d,
                    garg_crop_mask, make3d_crop_image, resize_depth)
from .flow import (KITTI2012_OUTLIER_REL, KITTI_OUTLIER_ABS, KITTI_OUTLIER_REL, FlowAccumulator, flow_errors,
                   kitti_flow_accumulator, kitti_flow_masks, sintel_flow_masks, upsample_flow)
from .odometry import (ALIGNMENTS, ATE_SNIPPET_LEN, ODOM_SEGMENT_LENGTHS, ODOM_STEP_FRAMES, align_trajectory,
                       ate_5frame, ate_5frame_sequence, kitti_odometry_errors, odometry_toolbox_eval,
                       relative_pose_errors, step_errors, trajectory_ate, trajectory_distances, umeyama_alignment)
from .sceneflow import (SceneFlowAccumulator, disparity_errors, mono_sceneflow_disparities, sceneflow_outliers)
from .segmentation import (KITTI_MOVING_THRESHOLD, SEGMENTATION_STATISTICS, SYNTHETIC_MOVING_THRESHOLD, ConfusionMatrix,
                           segmentation_scores)
