"""epc.metrics (metrics, protocols) and epc.eval (command line).

Hand-made arrays with known answers, then the reference values of docs/evaluation.md and the
PROVENANCE.txt files of ../shared/data (skipped when that folder is absent).
"""
import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import SHARED
from epc import eval as cli
from epc import metrics as ev

DATA = os.path.join(SHARED, "data")
ROOT = os.path.join(os.path.dirname(__file__), "..")


def data_dir(name):
    path = os.path.join(DATA, name)
    if not os.path.isdir(path):
        pytest.skip(f"reference data {path} absent (shared data folder not mounted)")
    return path


def io():
    return pytest.importorskip("epc.data.io", reason="epc.data.io (file readers) not available")


# ------------------------------------------------------------------------------------------------
# Depth.
# ------------------------------------------------------------------------------------------------

def test_depth_errors_perfect_and_by_hand():
    gt = np.array([[1.0, 2.0], [4.0, 0.0]])
    e = ev.depth_errors(gt, gt.copy())
    assert e == {"abs_rel": 0.0, "sq_rel": 0.0, "rmse": 0.0, "rmse_log": 0.0, "a1": 1.0, "a2": 1.0, "a3": 1.0}
    pred = np.array([[2.0, 2.0], [2.0, 123.0]])  # the gt = 0 pixel is ignored
    e = ev.depth_errors(gt, pred)
    assert e["abs_rel"] == pytest.approx((1 / 1 + 0 + 2 / 4) / 3)
    assert e["sq_rel"] == pytest.approx((1 / 1 + 0 + 4 / 4) / 3)
    assert e["rmse"] == pytest.approx(math.sqrt((1 + 0 + 4) / 3))
    assert e["rmse_log"] == pytest.approx(math.sqrt(2 * math.log(2) ** 2 / 3))
    # ratios max(gt/p, p/gt) = 2, 1, 2: a1 counts 1 of 3, a2 (< 1.5625) too, a3 (< 1.953) too.
    assert (e["a1"], e["a2"], e["a3"]) == pytest.approx((1 / 3, 1 / 3, 1 / 3))
    e = ev.depth_errors(torch.tensor([1.0, 1.0]), torch.tensor([1.2, 1.9]))  # torch in, floats out
    assert (e["a1"], e["a2"], e["a3"]) == pytest.approx((0.5, 0.5, 1.0)) and isinstance(e["a1"], float)
    with pytest.raises(ValueError, match="pred must be > 0"):
        ev.depth_errors(gt, np.zeros_like(gt))


def test_garg_crop_bounds_and_kitti_protocol():
    H, W = 375, 1242
    m = ev.garg_crop_mask(H, W)
    rows, cols = np.nonzero(m.any(1))[0], np.nonzero(m.any(0))[0]
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == (153, 371, 44, 1197)  # int(f * size)
    rng = np.random.default_rng(0)
    gt = np.where(rng.random((H, W)) < 0.2, rng.uniform(2, 90, (H, W)), 0.0)
    # A prediction 3x too small is perfect after median scaling; without it it is not.
    e = ev.eval_depth_kitti(gt, gt / 3)
    assert e["abs_rel"] == pytest.approx(0, abs=1e-12) and e["scale"] == pytest.approx(3)
    assert e["n_pixels"] == ((gt > 1e-3) & (gt < 80) & m).sum()
    assert ev.eval_depth_kitti(gt, gt / 3, median_scaling=False)["abs_rel"] > 0.5
    # Cap 50: only 1e-3 < gt < 50 counts; the clamp is at the cap.
    e50 = ev.eval_depth_kitti(gt, np.full_like(gt, 1000.0), median_scaling=False, cap=50.0)
    g = gt[(gt > 1e-3) & (gt < 50) & m]
    assert e50["n_pixels"] == g.size and e50["abs_rel"] == pytest.approx(np.mean(np.abs(g - 50) / g))
    assert ev.eval_depth_kitti(gt, gt, garg_crop=False)["n_pixels"] == ((gt > 1e-3) & (gt < 80)).sum()
    # A constant low-resolution prediction is resized to the GT size (depth or disparity alike).
    for mode in ("depth", "disparity"):
        e = ev.eval_depth_kitti(gt, np.full((96, 320), 7.0), median_scaling=False, resize=mode)
        assert e["n_pixels"] > 0 and ev.resize_depth(np.full((4, 4), 7.0), (9, 9), mode) == pytest.approx(7.0)


def test_mean_accumulator_averages_images_and_sums_pixels():
    acc = ev.MeanAccumulator()
    acc.add({"abs_rel": 0.1, "scale": 2.0, "n_pixels": 10.0})
    acc.add({"abs_rel": 0.3, "scale": 4.0, "n_pixels": 30.0})
    r = acc.result()
    assert r == pytest.approx({"abs_rel": 0.2, "scale": 3.0, "scale_std": 1.0, "n_pixels": 40.0, "n_images": 2.0})


def test_disparity_depth_conversion_and_make3d():
    assert ev.disparity_to_depth(np.array([54.0, 0.0]), 100.0) == pytest.approx([1.0, 0.0])
    assert ev.depth_to_disparity(np.array([2.0]), 100.0, 0.5) == pytest.approx([25.0])
    grid = np.full(ev.MAKE3D_GRID_SIZE, 10.0)
    grid[20, 5] = 75.0  # beyond 70 m: not counted
    e = ev.eval_depth_make3d(grid, np.full((128, 256), 2.0))
    assert e["abs_rel"] == pytest.approx(0) and e["scale"] == pytest.approx(5)
    assert e["n_pixels"] == 21 * 305 - 1 and set(e) == {"abs_rel", "sq_rel", "rmse", "rmse_log", "scale", "n_pixels"}
    assert ev.make3d_crop_image(np.zeros((2272, 1704))).shape == (852, 1704)


# ------------------------------------------------------------------------------------------------
# Flow.
# ------------------------------------------------------------------------------------------------

def test_flow_errors_known_outliers_and_layouts():
    gt = np.zeros((2, 3, 2))
    gt[..., 0] = 100.0
    gt[1, :, 0] = 10.0
    pred = gt.copy()
    pred[0, 0, 0] += 4.0   # |gt| = 100: 4 px > 3 but < 5 px (5 %) -> inlier
    pred[0, 1, 0] += 6.0   # 6 px > 5 px -> outlier
    pred[1, 0, 1] += 3.5   # |gt| = 10: 3.5 > 3 and > 0.5 -> outlier
    pred[1, 1, 1] += 2.9   # below 3 px -> inlier
    pred[1, 2, 0] += 50.0  # outlier, but not valid
    valid = np.ones((2, 3), bool)
    valid[1, 2] = False
    e = ev.flow_errors(gt, valid, pred)
    assert e == pytest.approx({"epe": (4 + 6 + 3.5 + 2.9) / 5, "fl": 2 / 5, "n": 5.0, "n_outliers": 2.0})
    assert ev.flow_errors(gt, valid, gt)["epe"] == 0 and ev.flow_errors(gt, valid, gt)["fl"] == 0
    # KITTI 2012 rule (no 5 %): the 4 px error is an outlier too.
    assert ev.flow_errors(gt, valid, pred, rel_thresh=ev.KITTI2012_OUTLIER_REL)["n_outliers"] == 3
    # Channel-first input (torch, as networks emit) gives the same numbers.
    t = ev.flow_errors(torch.from_numpy(gt).permute(2, 0, 1), torch.from_numpy(valid),
                       torch.from_numpy(pred).permute(2, 0, 1))
    assert t == pytest.approx(e)
    with pytest.raises(ValueError, match=r"\(H, W, 2\)"):
        ev.flow_errors(np.zeros((3, 4, 3)), np.ones((3, 4), bool), np.zeros((3, 4, 3)))
    with pytest.raises(ValueError, match="valid"):
        ev.flow_errors(gt, np.ones((3, 2), bool), pred)
    assert math.isnan(ev.flow_errors(gt, np.zeros((2, 3), bool), pred)["epe"])


def test_upsample_flow_scales_vectors_numpy_and_torch():
    small = np.zeros((4, 5, 2), np.float32)
    small[..., 0], small[..., 1] = 1.0, -2.0
    big = ev.upsample_flow(small, (12, 10))
    assert big.shape == (12, 10, 2)
    assert np.allclose(big[..., 0], 2.0) and np.allclose(big[..., 1], -6.0)
    rng = np.random.default_rng(1)
    f = rng.normal(size=(6, 7, 2)).astype(np.float32)
    t = ev.upsample_flow(torch.from_numpy(f).permute(2, 0, 1)[None], (18, 21))[0].permute(1, 2, 0).numpy()
    assert np.allclose(t, ev.upsample_flow(f, (18, 21)), atol=1e-5)


def test_flow_accumulator_pooled_vs_per_image_and_regions():
    # Image A: 4 valid px, 1 outlier (fg); image B: 1 valid px, 1 outlier (bg).
    gt = np.zeros((2, 2, 2))
    gt[..., 0] = 10.0
    pa = gt.copy()
    pa[0, 0, 0] += 5.0
    obj = np.array([[1, 0], [0, 0]])
    acc = ev.kitti_flow_accumulator("kitti2015")
    acc.add(pa, gt, ev.kitti_flow_masks(np.ones((2, 2), bool), np.array([[True, True], [True, False]])), obj)
    vb = np.zeros((2, 2), bool)
    vb[1, 1] = True
    pb = gt.copy()
    pb[1, 1, 1] += 4.0
    acc.add(pb, gt, ev.kitti_flow_masks(vb, vb), obj)
    r = acc.result()
    assert r["fl_all_pooled"] == pytest.approx(2 / 5) and r["fl_all_per_image"] == pytest.approx((1 / 4 + 1) / 2)
    assert r["fl_all"] == r["fl_all_pooled"]  # the devkit's rule is the default for 2015
    assert r["fl_all_fg_pooled"] == 1.0 and r["fl_all_bg_pooled"] == pytest.approx(1 / 4)
    assert r["fl_noc_pooled"] == pytest.approx(2 / 4)
    # occ = valid in flow_occ but not in flow_noc: only image A's pixel (1, 1), no error there.
    assert r["n_occ"] == 1 and r["epe_occ"] == 0.0 and r["n_images_occ"] == 1
    assert r["epe_all_per_image"] == pytest.approx((5 / 4 + 4) / 2) and r["epe_all_pooled"] == pytest.approx(9 / 5)
    assert r["n_all"] == 5 and r["n_images"] == 2
    assert ev.kitti_flow_accumulator("kitti2012").fl_mode == "per_image"
    # A half-resolution prediction is upsampled with its vectors scaled.
    acc = ev.FlowAccumulator()
    acc.add(np.full((1, 1, 2), 5.0), np.full((2, 2, 2), 10.0), {"all": np.ones((2, 2), bool)})
    assert acc.result()["epe_all"] == pytest.approx(0)


def test_sintel_masks():
    occ = np.array([[0, 255], [0, 0]], np.uint8)
    inv = np.array([[0, 0], [255, 0]], np.uint8)
    m = ev.sintel_flow_masks(occ)
    assert m["all"].all() and m["occ"].sum() == 1 and m["noc"].sum() == 3
    assert ev.sintel_flow_masks(occ, inv)["all"].sum() == 3


# ------------------------------------------------------------------------------------------------
# Disparity, scene flow.
# ------------------------------------------------------------------------------------------------

def test_disparity_and_sceneflow_outliers_by_hand():
    d0 = np.array([[100.0, 20.0, 0.0]])
    p0 = np.array([[104.0, 24.0, 50.0]])  # 4 px at 100 (< 5 px): inlier; 4 px at 20: outlier; invalid GT
    e = ev.disparity_errors(d0, p0)
    assert e == pytest.approx({"d1": 0.5, "epe": 4.0, "n": 2.0, "n_outliers": 1.0})
    d1 = np.array([[50.0, 0.0, 30.0]])
    p1 = np.array([[50.0, 0.0, 40.0]])      # outlier at the third pixel
    fgt = np.zeros((1, 3, 2))
    fest = fgt.copy()
    fest[0, 0] = (10.0, 0.0)                # flow outlier at the first pixel
    fv = np.array([[True, True, True]])
    obj = np.array([[1, 0, 0]])
    c = ev.sceneflow_outliers(d0, d1, fgt, fv, p0, p1, fest, obj)
    assert (c["d1_all_n"], c["d1_all_out"]) == (2, 1)
    assert (c["d2_all_n"], c["d2_all_out"]) == (2, 1)
    assert (c["fl_all_n"], c["fl_all_out"], c["fl_fg_out"], c["fl_bg_out"]) == (3, 1, 1, 0)
    # SF: only pixel 0 is valid in all three GT maps; its flow is an outlier.
    assert (c["sf_all_n"], c["sf_all_out"], c["sf_fg_n"], c["sf_bg_n"]) == (1, 1, 1, 0)
    acc = ev.SceneFlowAccumulator()
    acc.add(d0, d1, fgt, fv, p0, p1, fest, obj)
    acc.add(d0, d1, fgt, fv, d0, d1, fgt, obj)  # a perfect second image
    r = acc.result()
    assert r["d1_all"] == pytest.approx(1 / 4) and r["sf_all"] == pytest.approx(1 / 2) and math.isnan(r["sf_bg"])
    # Mono depths -> disparities with the median ratio to the GT depth f b / disp.
    disp0, disp1, ratio = ev.mono_sceneflow_disparities(np.full((1, 3), 2.0), np.full((1, 3), 4.0),
                                                        np.array([[27.0, 27.0, 0.0]]), focal=100.0)
    assert ratio == pytest.approx(1.0) and disp0 == pytest.approx(27.0) and disp1 == pytest.approx(13.5)


# ------------------------------------------------------------------------------------------------
# Odometry.
# ------------------------------------------------------------------------------------------------

def _straight(n, step):
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, 2, 3] = np.arange(n) * step
    return P


def test_ate_5frame_by_hand():
    gt = np.array([[0, 0, 0], [0, 0, 1], [0, 0, 2], [0, 0, 3], [0, 0, 4.0]])
    # Shifted and half scale: perfect after the first-frame shift and the scale fit.
    assert ev.ate_5frame(gt, gt * 0.5 + 7.0)["ate"] == pytest.approx(0, abs=1e-12)
    pred = gt.copy()
    pred[4, 0] = 1.0  # scale stays sum(gt p) / sum(p^2) = 30 / 31
    s = 30 / 31
    expected = math.sqrt(np.sum((pred * s - gt) ** 2)) / 5  # divides by N after the root
    assert ev.ate_5frame(gt, pred)["ate"] == pytest.approx(expected)
    g = _straight(12, 1.0)
    r = ev.ate_5frame_sequence(g, _straight(12, 3.0))
    assert r == pytest.approx({"ate_mean": 0.0, "ate_std": 0.0, "n_snippets": 8.0}, abs=1e-12)
    snippets = np.stack([np.linalg.inv(g[i])[None] @ g[i:i + 5] for i in range(8)])
    assert ev.ate_5frame_sequence(g, snippets)["ate_mean"] == pytest.approx(0, abs=1e-12)


def test_kitti_odometry_errors_straight_line_scale_error():
    n = 1000
    gt, est = _straight(n, 1.0), _straight(n, 1.1)
    r = ev.kitti_odometry_errors(gt, est)
    # Segment (f, L): last frame = f + L + 1 (the first with distance strictly > L).
    n_seg = sum((n - 1 - (L + 1)) // 10 + 1 for L in ev.ODOM_SEGMENT_LENGTHS)
    assert r["n_segments"] == n_seg and r["r_err"] == pytest.approx(0, abs=1e-9)
    expected = np.mean([0.1 * (L + 1) / L for L in ev.ODOM_SEGMENT_LENGTHS
                        for _ in range((n - 1 - (L + 1)) // 10 + 1)]) * 100
    assert r["t_err"] == pytest.approx(expected)
    assert ev.kitti_odometry_errors(gt, gt)["t_err"] == pytest.approx(0, abs=1e-12)
    # A subset of frames: segments touching missing frames are skipped.
    sub = ev.kitti_odometry_errors(gt, est[5:], frame_ids=np.arange(5, n))
    assert sub["n_segments"] == n_seg - len(ev.ODOM_SEGMENT_LENGTHS)  # f = 0 has no estimate
    with pytest.raises(ValueError, match="frame_ids"):
        ev.kitti_odometry_errors(gt, est[5:])


def test_umeyama_and_alignment_modes_recover_a_similarity():
    rng = np.random.default_rng(3)
    gt = np.tile(np.eye(4), (30, 1, 1))
    gt[:, :3, 3] = rng.normal(size=(30, 3)) * 10
    a = 0.4
    R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    t, c = np.array([1.0, -2.0, 3.0]), 2.5
    # est = the GT seen through the inverse similarity: x_est = R^T (x_gt - t) / c.
    est = gt.copy()
    est[:, :3, 3] = (gt[:, :3, 3] - t) @ R / c
    est[:, :3, :3] = R.T[None] @ gt[:, :3, :3]
    R_, t_, c_ = ev.umeyama_alignment(est[:, :3, 3].T, gt[:, :3, 3].T, with_scale=True)
    assert np.allclose(R_, R) and np.allclose(t_, t) and c_ == pytest.approx(c)
    aligned, info = ev.align_trajectory(gt, est, "7dof")
    assert np.allclose(aligned, gt) and info["scale"] == pytest.approx(c)
    assert ev.trajectory_ate(gt, aligned)["ate_rmse"] == pytest.approx(0, abs=1e-9)
    assert ev.relative_pose_errors(gt, aligned)["rpe_trans"] == pytest.approx(0, abs=1e-9)
    assert ev.align_trajectory(gt, est, "6dof")[1]["scale"] == 1.0
    scaled, info = ev.align_trajectory(gt, np.concatenate([gt[:, :3], gt[:, 3:]], 1) * [1, 1, 1, 1], "scale")
    assert info["scale"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="alignment"):
        ev.align_trajectory(gt, est, "8dof")


# ------------------------------------------------------------------------------------------------
# Segmentation.
# ------------------------------------------------------------------------------------------------

def test_confusion_matrix_by_hand():
    gt = np.array([[0, 0, 0, 1], [0, 0, 1, 1]])
    pred = np.array([[0, 0, 1, 1], [0, 1, 1, 0]])
    # rows = gt: [[TN=3, FP=2], [FN=1, TP=2]]
    cm = ev.ConfusionMatrix(2).add(gt, pred)
    assert cm.matrix.tolist() == [[3, 2], [1, 2]]
    s = cm.scores()
    iou0, iou1 = 3 / (5 + 4 - 3), 2 / (3 + 4 - 2)
    assert s["pixel_acc"] == pytest.approx(5 / 8)
    assert s["mean_acc"] == pytest.approx((3 / 5 + 2 / 3) / 2)
    assert s["miou"] == pytest.approx((iou0 + iou1) / 2)
    assert s["fwiou"] == pytest.approx(5 / 8 * iou0 + 3 / 8 * iou1)
    assert ev.segmentation_scores(gt > 0, pred > 0) == pytest.approx(s)
    # Pooled over images = the scores of the summed matrix, not the mean of per-image scores.
    cm.add(np.zeros((2, 2), int), np.zeros((2, 2), int))
    assert cm.matrix.tolist() == [[7, 2], [1, 2]] and cm.scores()["pixel_acc"] == pytest.approx(9 / 12)
    perfect = ev.segmentation_scores(np.zeros((3, 3)), np.zeros((3, 3)))  # class 1 absent: left out
    assert perfect["miou"] == 1.0 and perfect["mean_acc"] == 1.0
    with pytest.raises(ValueError, match="class ids"):
        ev.ConfusionMatrix(2).add(np.full((2, 2), 2), np.zeros((2, 2)))


def test_per_class_iou_by_hand():
    # rows = gt: static [TN=5, FP=2], moving [FN=1, TP=3]: unequal classes, 7 static and 4 moving pixels.
    gt = np.array([0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1])
    pred = np.array([0, 0, 0, 0, 0, 1, 1, 0, 1, 1, 1])
    s = ev.ConfusionMatrix(2).add(gt, pred).scores()
    assert s["iou_0"] == 5 / (7 + 6 - 5) == 0.625          # diag / (row + col - diag)
    assert s["iou_1"] == 3 / (4 + 5 - 3) == 0.5
    assert s["miou"] == pytest.approx(0.5625) and s["pixel_acc"] == pytest.approx(8 / 11)
    # Three classes, class 2 absent from GT and prediction: its IoU is NaN and stays out of the mean.
    s3 = ev.ConfusionMatrix(3).add(gt, pred).scores()
    assert (s3["iou_0"], s3["iou_1"]) == (0.625, 0.5) and np.isnan(s3["iou_2"]) and s3["miou"] == pytest.approx(0.5625)


# ------------------------------------------------------------------------------------------------
# Reference values on real files (docs/evaluation.md, data PROVENANCE.txt).
# ------------------------------------------------------------------------------------------------

def test_kitti2015_devkit_demo_d1_fl():
    rd = io()
    d = data_dir("kitti2015_devkit_demo")
    fg, fv = rd.read_kitti_flow_png(os.path.join(d, "flow_gt.png"))
    fe, _ = rd.read_kitti_flow_png(os.path.join(d, "flow_est.png"))
    e = ev.flow_errors(fg, fv, fe)
    assert e["n"] == 111326
    assert round(e["fl"], 8) == 0.20687890 and round(e["epe"], 5) == 12.20072
    dg, _ = rd.read_kitti_disparity_png(os.path.join(d, "disp_gt.png"))
    de, dv = rd.read_kitti_disparity_png(os.path.join(d, "disp_est.png"))
    de = np.where(dv, de, -1.0)  # invalid estimates read as -1, as the devkit's disp_read.m
    e = ev.disparity_errors(dg, de)
    assert e["n"] == 111326
    assert round(e["d1"], 8) == 0.13623053 and round(e["epe"], 5) == 2.37146


def test_kitti2015_pair_zero_flow():
    rd = io()
    gt, valid = rd.read_kitti_flow_png(os.path.join(data_dir("kitti2015_flow_pair"), "flow_gt.png"))
    e = ev.flow_errors(gt, valid, np.zeros_like(gt))
    assert round(e["epe"], 4) == 51.0097 and round(100 * e["fl"], 2) == 96.50


def test_sintel_alley_zero_flow():
    rd = io()
    d = data_dir("sintel_alley_1")
    gt = rd.read_flo(os.path.join(d, "flow", "frame_0002.flo"))
    occ = rd.read_png_mask(os.path.join(d, "occlusions", "frame_0002.png"))
    acc = ev.FlowAccumulator(epe_mode="pooled")
    acc.add(np.zeros_like(gt), gt, ev.sintel_flow_masks(occ))  # every pixel counts in "all"
    r = acc.result()
    assert (round(r["epe_all"], 4), round(r["epe_noc"], 4), round(r["epe_occ"], 4)) == (2.9831, 2.9394, 4.9082)


def test_middlebury_rubberwhale_zero_flow():
    rd = io()
    gt = rd.read_flo(os.path.join(data_dir("middlebury_flow_rubberwhale"), "flow10.flo"))
    known = ~rd.flo_unknown_mask(gt)
    assert known.sum() == 584 * 388 - 3622
    e = ev.flow_errors(np.where(known[..., None], gt, 0.0), known, np.zeros_like(gt))
    assert round(e["epe"], 5) == 1.25604


# kitti_odometry_poses PROVENANCE: (estimate, seq, align) -> t_err %, r_err deg/100m, ATE m, RPE m, RPE deg.
# "7dof" rows of example_0 are the author's printed run (A); the others are the toolbox re-run (B).
ODOM_REFERENCE = {
    ("example_0", "09", "7dof"): (2.884112511407129, 0.24905618674615418, 8.38661922878607,
                                  0.34341307706920193, 0.0633886066529585),
    ("example_0", "10", "7dof"): (3.297839536933298, 0.3045899519453301, 6.630158107185018,
                                  0.04735256371856307, 0.06626406473816236),
    ("example_0", "09", None): (72.1091818572665, 0.24905618674614854, 349.64043511743375,
                                1.0223113061968447, 0.06338860665304986),
    ("example_0", "10", None): (82.06997133666252, 0.30458995194531213, 425.3822009779384,
                                0.7328702692628459, 0.066264064737402),
    ("example_0", "09", "scale"): (2.866391190849176, 0.24905618674614854, 10.638550474032817,
                                   0.3409092352361217, 0.06338860665304986),
    ("example_0", "10", "scale"): (3.90214616331609, 0.30458995194531213, 12.934527718274921,
                                   0.04553298862166616, 0.066264064737402),
    ("example_0", "09", "6dof"): (72.1091818572665, 0.2490561867461473, 215.43533486317136,
                                  1.0223113061968445, 0.06338860665289262),
    ("example_0", "10", "6dof"): (82.06997133666252, 0.3045899519453097, 201.57921166337275,
                                  0.7328702692628455, 0.0662640647377132),
    ("example_1", "09", None): (2.6068429403874416, 0.2877072219866306, 17.91905484308417,
                                0.05570204120424306, 0.036988072625262096),
    ("example_1", "10", None): (2.293174110927859, 0.3693346740063347, 9.035133416415603,
                                0.04655480689332087, 0.042595750678515516),
    ("example_1", "09", "7dof"): (2.5275350772661893, 0.28770722198663884, 10.729499518772638,
                                  0.05423468934767247, 0.03698807262496486),
    ("example_1", "10", "7dof"): (2.221192216697038, 0.3693346740063242, 3.356234594532662,
                                  0.046699069040075696, 0.042595750677515185),
}


@pytest.mark.parametrize("estimate,seq,align", list(ODOM_REFERENCE))
def test_odometry_toolbox_reference(estimate, seq, align):
    """kitti-odom-eval's printed numbers. t_err / r_err with align=None are the plain KITTI devkit metric
    (no alignment); the toolbox's ATE is the position RMSE after the named alignment (7dof for the
    author's printed example_0 run), both trajectories re-expressed in the first estimated frame."""
    rd = io()
    d = data_dir("kitti_odometry_poses")
    gt = rd.read_kitti_poses(os.path.join(d, "gt_poses", f"{seq}.txt"))
    path = os.path.join(d, "estimates", estimate, f"{seq}.txt")
    ids, est = rd.read_kitti_poses_indexed(path) if estimate == "example_0" else (None, rd.read_kitti_poses(path))
    r = ev.odometry_toolbox_eval(gt, est, ids, align)
    got = (r["t_err"], r["r_err"], r["ate_rmse"], r["rpe_trans"], r["rpe_rot"])
    # The reference printed ~16 digits; numpy's summation order differs from the toolbox's loop.
    assert got == pytest.approx(ODOM_REFERENCE[(estimate, seq, align)], rel=1e-9)
    if align is None:  # the devkit function itself, without the toolbox's re-basing
        assert ev.kitti_odometry_errors(gt, est, ids)["t_err"] == pytest.approx(got[0], rel=1e-9)


# ------------------------------------------------------------------------------------------------
# Command line.
# ------------------------------------------------------------------------------------------------

def test_cli_flow_end_to_end_on_devkit_demo(tmp_path):
    io()
    d = data_dir("kitti2015_devkit_demo")
    (tmp_path / "gt" / "flow_occ").mkdir(parents=True)
    (tmp_path / "pred").mkdir()
    shutil.copy(os.path.join(d, "flow_gt.png"), tmp_path / "gt" / "flow_occ" / "000000_10.png")
    shutil.copy(os.path.join(d, "flow_est.png"), tmp_path / "pred" / "000000_10.png")
    out = tmp_path / "result.json"
    proc = subprocess.run([sys.executable, "-m", "epc.eval", "flow", "--gt", str(tmp_path / "gt"),
                           "--pred", str(tmp_path / "pred"), "--benchmark", "kitti2015", "--json", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "fl_all" in proc.stdout and "0.20688" in proc.stdout
    r = json.loads(out.read_text())
    assert round(r["metrics"]["fl_all"], 8) == 0.20687890 and round(r["metrics"]["epe_all"], 5) == 12.20072
    assert r["counts"]["n_all"] == 111326 and r["counts"]["n_images"] == 1
    assert r["protocol"]["fl"].startswith("pooled") and "per_image" in r["protocol"]["fl"]
    # Missing prediction: the error names the file.
    os.remove(tmp_path / "pred" / "000000_10.png")
    assert cli.main(["flow", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred")]) == 2


def test_cli_errors_name_the_file_and_unavailable_modes(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli.main(["synthetic"])
    assert "required: --checkpoint" in capsys.readouterr().err
    assert cli.main(["synthetic", "--checkpoint", str(tmp_path / "no_run")]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["synthetic", "--checkpoint", str(tmp_path / "no_run"), "--truth", "depth,speed"])
    assert "--truth: truth: expected some of depth, pose, flow, got speed" in capsys.readouterr().err
    assert cli.main(["depth", "--gt", str(tmp_path), "--checkpoint", "x.pt"]) == 2
    assert "x.pt: no checkpoint" in capsys.readouterr().err
    assert cli.main(["flow", "--benchmark", "middlebury", "--gt", str(tmp_path), "--checkpoint", "x.pt"]) == 2
    assert "not available yet for this task" in capsys.readouterr().err
    (tmp_path / "gt" / "flow_occ").mkdir(parents=True)
    (tmp_path / "gt" / "flow_occ" / "000000_10.png").write_bytes(b"")
    (tmp_path / "pred").mkdir()
    (tmp_path / "pred" / "000000_10.png").write_bytes(b"not a png")
    assert cli.main(["flow", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred")]) == 2
    assert "000000_10.png" in capsys.readouterr().err


def test_cli_json_and_its_former_name_out(tmp_path, capsys):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    np.save(tmp_path / "gt" / "a.npy", np.full((4, 6), 10.0))
    np.save(tmp_path / "pred" / "a.npy", np.full((4, 6), 5.0))
    base = ["depth", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"), "--no-garg-crop"]
    assert cli.main(base + ["--json", str(tmp_path / "new" / "r.json")]) == 0
    assert capsys.readouterr().err == ""
    # --out FILE, the former name, writes the same file with a one-line warning.
    assert cli.main(base + ["--out", str(tmp_path / "old.json")]) == 0
    err = capsys.readouterr().err
    assert err == "epc.eval: warning: --out FILE is deprecated, use --json FILE\n"
    new, old = (json.loads(p.read_text()) for p in (tmp_path / "new" / "r.json", tmp_path / "old.json"))
    assert new == old and new["metrics"]["abs_rel"] == pytest.approx(0, abs=1e-12)
    assert cli.main(base + ["--json", "a.json", "--out", "b.json"]) == 2
    assert "not both" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["flow", "-h"])
    assert "--json FILE" in capsys.readouterr().out


def test_cli_depth_data_root_goes_with_checkpoint(tmp_path, capsys):
    assert cli.main(["depth", "--data-root", str(tmp_path), "--pred", str(tmp_path)]) == 2
    assert "--data-root: the KITTI raw root goes with --checkpoint" in capsys.readouterr().err
    assert cli.main(["depth", "--data-root", str(tmp_path), "--gt", str(tmp_path), "--checkpoint", "x.pt"]) == 2
    assert "give --data-root or --gt, not both" in capsys.readouterr().err
    assert cli.main(["depth", "--pred", str(tmp_path)]) == 2
    assert "--gt GT is required (with --checkpoint: --data-root KITTI_RAW_ROOT)" in capsys.readouterr().err
    assert cli.main(["depth", "--data-root", str(tmp_path / "none"), "--checkpoint", "x.pt"]) == 2
    assert "x.pt: no checkpoint" in capsys.readouterr().err


def test_cli_odometry_depth_segmentation_in_process(tmp_path, capsys):
    rd = io()
    # Odometry on a straight synthetic sequence with a 10 % scale error; "scale" alignment removes it.
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    rd.write_kitti_poses(tmp_path / "gt" / "09.txt", _straight(300, 1.0))
    rd.write_kitti_poses(tmp_path / "pred" / "09.txt", _straight(300, 1.1))
    out = tmp_path / "odo.json"
    assert cli.main(["odometry", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"),
                     "--align", "scale", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["per_sequence"]["09"]["t_err"] == pytest.approx(0, abs=1e-6) and r["protocol"]["alignment"] == "scale"
    assert r["counts"]["frames"] == 300
    # Depth: .npy GT and a prediction 2x too small -> perfect after median scaling.
    (tmp_path / "dgt").mkdir()
    (tmp_path / "dpred").mkdir()
    g = np.where(np.random.default_rng(0).random((40, 60)) < 0.5, 10.0, 0.0)
    np.save(tmp_path / "dgt" / "a.npy", g)
    np.save(tmp_path / "dpred" / "a.npy", np.full((20, 30), 5.0))
    out = tmp_path / "depth.json"
    assert cli.main(["depth", "--gt", str(tmp_path / "dgt"), "--pred", str(tmp_path / "dpred"),
                     "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["metrics"]["abs_rel"] == pytest.approx(0, abs=1e-9) and r["counts"]["images"] == 1
    assert r["protocol"]["cap"] == 80.0 and "depth" in r["protocol"]["resize"]
    # Segmentation from obj_map PNGs.
    import cv2
    (tmp_path / "sgt" / "obj_map").mkdir(parents=True)
    (tmp_path / "spred").mkdir()
    cv2.imwrite(str(tmp_path / "sgt" / "obj_map" / "000000_10.png"), np.array([[0, 0, 0, 1], [0, 0, 1, 1]], np.uint8))
    cv2.imwrite(str(tmp_path / "spred" / "000000_10.png"), np.array([[0, 0, 255, 255], [0, 255, 255, 0]], np.uint8))
    out = tmp_path / "seg.json"
    assert cli.main(["segmentation", "--gt", str(tmp_path / "sgt"), "--pred", str(tmp_path / "spred"),
                     "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["metrics"]["pixel_acc"] == pytest.approx(5 / 8) and r["counts"]["pixels"] == 8
    capsys.readouterr()
