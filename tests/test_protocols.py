"""Every constant and equation of the evaluation protocols, pinned by hand-derived numbers.

Each case is built so that a plausible wrong formula gives a different number: errors that are not
symmetric, medians that differ from means, values on both sides of (and exactly on) every threshold,
crop bounds where int() and round() disagree, confusion matrices with unequal classes. File decoders
are checked on bytes written here by hand (cv2 / struct), not through the package's own writers.
Reference values on real files (../shared/data) are skipped when that folder is absent.
"""
import json
import math
import os
import shutil
import struct

import cv2
import numpy as np
import pytest
import torch

from conftest import SHARED
from epc import eval as cli
from epc import metrics as ev
from epc.protocols import checkpoint as ckpt
from epc.protocols import synthetic as synthetic_eval
from epc.geometry import pose_vec_to_mat
from epc.data import io

DATA = os.path.join(SHARED, "data")


def data_dir(name):
    path = os.path.join(DATA, name)
    if not os.path.isdir(path):
        pytest.skip(f"reference data {path} absent (shared data folder not mounted)")
    return path


def row(*values):
    """A (1, n) float64 array: the protocols want 2-D maps."""
    return np.array([values], dtype=np.float64)


# ------------------------------------------------------------------------------------------------
# Depth metrics.
# ------------------------------------------------------------------------------------------------

def test_depth_errors_asymmetric_values():
    g, p = row(2.0, 5.0, 10.0), row(3.0, 4.0, 14.0)
    e = ev.depth_errors(g, p)
    # Divided by gt (not pred), squared for sq_rel, root of the mean, natural log.
    assert e["abs_rel"] == pytest.approx((1 / 2 + 1 / 5 + 4 / 10) / 3, rel=1e-14)
    assert e["sq_rel"] == pytest.approx((1 / 2 + 1 / 5 + 16 / 10) / 3, rel=1e-14)
    assert e["rmse"] == pytest.approx(math.sqrt((1 + 1 + 16) / 3), rel=1e-14)
    logs = [math.log(2 / 3), math.log(5 / 4), math.log(10 / 14)]
    assert e["rmse_log"] == pytest.approx(math.sqrt(sum(x * x for x in logs) / 3), rel=1e-14)


def test_depth_thresholds_both_directions_and_strict():
    g = 10.0
    # ratio max(g/p, p/g): 1.24 (p > g), exactly 1.25, 1.26 (p < g), 1.55, 1.57 (p < g), 1.94, 1.96 (p < g)
    p = [g * 1.24, g * 1.25, g / 1.26, g * 1.55, g / 1.57, g * 1.94, g / 1.96]
    e = ev.depth_errors(np.full((1, 7), g), np.array([p]))
    # 1.25 = 1.25, 1.5625 = 1.25^2, 1.953125 = 1.25^3; "<", so the ratio 1.25 itself is not in a1.
    assert (e["a1"], e["a2"], e["a3"]) == (1 / 7, 4 / 7, 6 / 7)
    assert ev.DEPTH_THRESHOLDS == (1.25, 1.5625, 1.953125)


def test_depth_errors_ignores_gt_zero_only():
    e = ev.depth_errors(row(0.0, 4.0), row(1.0, 2.0))
    assert e["abs_rel"] == 0.5 and e["a3"] == 0.0  # ratio 2 > 1.953125


# ------------------------------------------------------------------------------------------------
# KITTI Eigen protocol: mask, median scaling, clamp, crop, resize.
# ------------------------------------------------------------------------------------------------

def test_kitti_depth_mask_median_then_clamp():
    # gt 1e-3 (not > 1e-3) and 80 (not < 80) are left out; their predictions (100) would move the medians.
    gt = row(1e-3, 80.0, 2.0, 4.0, 8.0, 60.0)
    pred = row(100.0, 100.0, 1e-5, 1.0, 2.0, 30.0)
    e = ev.eval_depth_kitti(gt, pred, garg_crop=False)
    # median(2, 4, 8, 60) = 6 (mean 18.5), median(1e-5, 1, 2, 30) = 1.5: scale 4, THEN clamp to
    # [1e-3, 80]: 4e-5 -> 1e-3 and 120 -> 80.
    assert e["scale"] == 4.0 and e["n_pixels"] == 4.0
    assert e["abs_rel"] == pytest.approx(((2 - 1e-3) / 2 + 0 + 0 + 20 / 60) / 4, rel=1e-12)
    assert e["rmse"] == pytest.approx(math.sqrt(((2 - 1e-3) ** 2 + 400) / 4), rel=1e-12)
    assert e["a1"] == 0.5
    # Without scaling (stereo): the same clamp applies to the raw prediction.
    e = ev.eval_depth_kitti(gt, pred, garg_crop=False, median_scaling=False)
    assert e["scale"] == 1.0
    assert e["abs_rel"] == pytest.approx(((2 - 1e-3) / 2 + 3 / 4 + 6 / 8 + 30 / 60) / 4, rel=1e-12)


def test_kitti_depth_cap_50():
    gt = row(2.0, 4.0, 8.0, 45.0, 60.0)
    pred = row(1e-5, 1.0, 2.0, 30.0, 7.0)
    e = ev.eval_depth_kitti(gt, pred, garg_crop=False, cap=50.0)
    # 60 m is out; scale = median(2, 4, 8, 45) / median(1e-5, 1, 2, 30) = 6 / 1.5; 120 clamps to 50, not 80.
    assert e["scale"] == 4.0 and e["n_pixels"] == 4.0
    assert e["abs_rel"] == pytest.approx(((2 - 1e-3) / 2 + 5 / 45) / 4, rel=1e-12)
    assert ev.MIN_DEPTH == 1e-3 and ev.MAX_DEPTH == 80.0


@pytest.mark.parametrize("size, bounds", [
    ((375, 1242), (153, 371, 44, 1197)),   # KITTI: 371.96 truncates to 371 (round would give 372)
    ((370, 306), (151, 366, 10, 295)),     # 151.0000007, 366.9999993 -> 366, 10.9999993 -> 10, 295.0000007
    ((3700, 3060), (1510, 3669, 109, 2950)),
])
def test_garg_crop_fractions(size, bounds):
    m = ev.garg_crop_mask(*size)
    rows, cols = np.nonzero(m.any(1))[0], np.nonzero(m.any(0))[0]
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == bounds
    assert m.sum() == (bounds[1] - bounds[0]) * (bounds[3] - bounds[2])  # a full rectangle


def test_kitti_depth_median_only_inside_the_crop():
    H, W = 370, 306
    gt = np.full((H, W), 10.0)
    pred = np.full((H, W), 1.0)                  # outside the crop: scale 10 would fit there
    pred[151:366, 10:295] = 5.0                  # inside: scale 2
    e = ev.eval_depth_kitti(gt, pred)
    assert e["scale"] == 2.0 and e["abs_rel"] == 0.0 and e["n_pixels"] == 215 * 285


def test_resize_depth_half_pixel_bilinear_and_disparity_mode():
    # cv2 INTER_LINEAR, 2 -> 4 columns: source x = (x + 0.5) / 2 - 0.5 = -0.25, 0.25, 0.75, 1.25 (edges clamp).
    out = ev.resize_depth(row(2.0, 6.0), (1, 4))
    np.testing.assert_allclose(out, row(2.0, 3.0, 5.0, 6.0), rtol=1e-6)
    inv = ev.resize_depth(row(2.0, 6.0), (1, 4), "disparity")  # resized 1 / depth, inverted back
    np.testing.assert_allclose(inv, 1 / row(0.5, 0.75 * 0.5 + 0.25 / 6, 0.25 * 0.5 + 0.75 / 6, 1 / 6), rtol=1e-6)
    # eval_depth_kitti resizes the prediction to the GT size before anything else.
    e = ev.eval_depth_kitti(np.full((2, 4), 4.0), np.array([[2.0, 6.0]]), median_scaling=False, garg_crop=False)
    assert e["abs_rel"] == pytest.approx((2 / 4 + 1 / 4 + 1 / 4 + 2 / 4) / 4, rel=1e-6)


def test_stereo_disparity_to_depth():
    # depth = 0.54 * f / disp; a network's width-normalised disparity is multiplied by W first.
    assert ev.KITTI_BASELINE == 0.54
    d = ev.disparity_to_depth(row(0.1 * 1242, -1.0, 0.0), focal=721.5377)
    np.testing.assert_allclose(d, row(0.54 * 721.5377 / 124.2, 0.0, 0.0), rtol=1e-14)
    np.testing.assert_allclose(ev.depth_to_disparity(row(5.4), 100.0), row(10.0), rtol=1e-14)


def test_mean_accumulator_std_is_population():
    acc = ev.MeanAccumulator()
    for s in (1.0, 2.0, 6.0):
        acc.add({"abs_rel": s / 10, "scale": s, "n_pixels": 3.0})
    r = acc.result()
    assert r["scale"] == 3.0 and r["scale_std"] == pytest.approx(math.sqrt(14 / 3), rel=1e-14)
    assert r["abs_rel"] == pytest.approx(0.3) and r["n_pixels"] == 9.0 and r["n_images"] == 3.0


# ------------------------------------------------------------------------------------------------
# Make3D C1.
# ------------------------------------------------------------------------------------------------

def test_make3d_crop_cap_median_no_clamp():
    grid = np.full(ev.MAKE3D_GRID_SIZE, 5.0)       # rows outside 17..37 (prediction 10 there would be wrong)
    band = np.full((21, 305), 10.0)
    band[0, 0] = 70.0                              # not < 70: left out
    band[0, 1] = 0.0                               # no measurement
    band[0, 2] = 60.0
    grid[17:38] = band
    pred = np.full((21, 305), 2.0)                 # already the band's size: no resize
    pred[0, 0] = 1000.0                            # would matter if 70 m were counted
    pred[0, 2] = 100.0                             # scaled to 500: kept (no clamp at 70)
    e = ev.eval_depth_make3d(grid, pred)
    n = 21 * 305 - 2
    assert e["n_pixels"] == n and e["scale"] == 5.0   # median 10 / median 2
    assert e["abs_rel"] == pytest.approx(440 / 60 / n, rel=1e-12)
    assert e["sq_rel"] == pytest.approx(440 ** 2 / 60 / n, rel=1e-12)
    assert e["rmse"] == pytest.approx(math.sqrt(440 ** 2 / n), rel=1e-12)
    assert e["rmse_log"] == pytest.approx(abs(math.log(500 / 60)) / math.sqrt(n), rel=1e-12)


def test_make3d_image_crop_rows():
    img = np.arange(2272)[:, None] * np.ones((1, 3))
    c = ev.make3d_crop_image(img)
    assert (c[0, 0], c[-1, 0], len(c)) == (710, 1561, 852)
    half = ev.make3d_crop_image(np.arange(1136)[:, None] * np.ones((1, 3)))
    assert (half[0, 0], half[-1, 0]) == (355, 780)
    # A full-image prediction is cropped by the same fractions before the resize: garbage outside is ignored.
    full = np.full((284, 40), 1e4)
    full[89:195] = 3.0                              # rows round(710 / 8) .. round(1562 / 8)
    grid = np.full(ev.MAKE3D_GRID_SIZE, 6.0)
    e = ev.eval_depth_make3d(grid, full, pred_is_cropped=False)
    assert e["abs_rel"] == pytest.approx(0, abs=1e-12) and e["scale"] == pytest.approx(2.0)
    # Rows 89..194 exactly (88.75 rounds up, 195.25 down): on a row ramp a crop one row off scores differently.
    ramp = np.repeat(1.0 + np.arange(284.0)[:, None], 40, 1)
    grid = np.repeat(np.linspace(2.0, 30.0, 55)[:, None] ** 1.5, 305, 1)
    got = ev.eval_depth_make3d(grid, ramp, pred_is_cropped=False)
    assert got == ev.eval_depth_make3d(grid, ramp[89:195])
    for rows in (slice(88, 195), slice(89, 196), slice(88, 194)):
        assert got["abs_rel"] != ev.eval_depth_make3d(grid, ramp[rows])["abs_rel"]


# ------------------------------------------------------------------------------------------------
# Optical flow.
# ------------------------------------------------------------------------------------------------

# (gt vector, error vector, outlier?) for KITTI 2015's rule: EPE > 3 px AND EPE > 5 % of |gt| (L2).
FLOW_CASES = [
    ((60.0, 80.0), (3.0, 4.0), False),   # EPE 5 = exactly 5 % of 100: not ">"
    ((60.0, 80.0), (0.0, 5.5), True),    # 5.5 > 5
    ((0.0, 0.0), (3.0, 0.0), False),     # EPE 3 exactly: not "> 3"
    ((0.0, 0.0), (0.0, 3.2), True),
    ((60.0, 80.0), (0.0, 4.5), False),   # < 5 % of the L2 norm 100 (> 5 % of |u| = 60)
    ((60.0, 80.0), (6.0, 0.0), True),    # > 5 % of 100 (< 5 % of the L1 norm 140)
]


def _flow_case_arrays():
    gt = np.array([[c[0] for c in FLOW_CASES]])
    pred = gt + np.array([[c[1] for c in FLOW_CASES]])
    return gt, pred


def test_flow_epe_and_kitti2015_outlier_rule():
    gt, pred = _flow_case_arrays()
    valid = np.ones(gt.shape[:2], bool)
    e = ev.flow_errors(gt, valid, pred)
    assert e["epe"] == pytest.approx((5 + 5.5 + 3 + 3.2 + 4.5 + 6) / 6, rel=1e-14)  # L2 end-point error
    assert e["n_outliers"] == sum(c[2] for c in FLOW_CASES) == 3 and e["fl"] == 0.5
    assert (ev.KITTI_OUTLIER_ABS, ev.KITTI_OUTLIER_REL) == (3.0, 0.05)


def test_kitti2012_outlier_rule_in_the_accumulator():
    gt, pred = _flow_case_arrays()
    masks = {"all": np.ones(gt.shape[:2], bool)}
    a12 = ev.kitti_flow_accumulator("kitti2012")
    a12.add(pred, gt, masks)
    assert a12.result()["fl_all"] == 5 / 6          # every EPE > 3 (no 5 % rule)
    a15 = ev.kitti_flow_accumulator("kitti2015")
    a15.add(pred, gt, masks)
    assert a15.result()["fl_all"] == 0.5
    assert ev.KITTI2012_OUTLIER_REL == 0.0


def test_flow_accumulator_epe_per_image_vs_pooled_with_unequal_counts():
    # Image A: 1 valid pixel, EPE 10; image B: 3 valid pixels, EPE 2 each.
    gt = np.zeros((1, 3, 2))
    pa = gt.copy()
    pa[0, 0] = (6.0, 8.0)
    pb = gt.copy()
    pb[..., 1] = 2.0
    acc = ev.kitti_flow_accumulator("kitti2015")
    acc.add(pa, gt, {"all": np.array([[True, False, False]])})
    acc.add(pb, gt, {"all": np.ones((1, 3), bool)})
    r = acc.result()
    assert r["epe_all_per_image"] == 6.0 and r["epe_all_pooled"] == 4.0
    assert r["epe_all"] == 6.0                      # KITTI: per-image average (unsupervised papers)
    assert r["fl_all"] == 1 / 4 and r["fl_all_per_image"] == 0.5   # 2015 default: pooled (devkit)
    pooled = ev.FlowAccumulator(fl_mode="pooled", epe_mode="pooled")
    pooled.add(pa, gt, {"all": np.array([[True, False, False]])})
    pooled.add(pb, gt, {"all": np.ones((1, 3), bool)})
    assert pooled.result()["epe_all"] == 4.0


def test_kitti_flow_masks_occ_is_all_minus_noc():
    occ = np.array([[True, True, False, True]])
    noc = np.array([[True, False, False, False]])
    m = ev.kitti_flow_masks(occ, noc)
    assert m["all"].tolist() == [[True, True, False, True]]
    assert m["noc"].tolist() == [[True, False, False, False]]
    assert m["occ"].tolist() == [[False, True, False, True]]


def test_upsample_flow_anisotropic():
    small = np.zeros((2, 4, 2))
    small[..., 0], small[..., 1] = 1.0, 1.0
    big = ev.upsample_flow(small, (6, 8))           # H x3, W x2: u doubles, v triples
    np.testing.assert_allclose(big[..., 0], 2.0, rtol=1e-6)
    np.testing.assert_allclose(big[..., 1], 3.0, rtol=1e-6)
    t = ev.upsample_flow(torch.ones(2, 2, 4, dtype=torch.float64), (6, 8))
    assert torch.allclose(t[0], torch.full((6, 8), 2.0, dtype=torch.float64))
    assert torch.allclose(t[1], torch.full((6, 8), 3.0, dtype=torch.float64))


# ------------------------------------------------------------------------------------------------
# File decoders, checked on hand-written bytes.
# ------------------------------------------------------------------------------------------------

def test_kitti_flow_png_decoding_from_raw_values(tmp_path):
    # OpenCV's BGR = file order (valid, v, u) reversed: channel 0 = valid, 1 = v, 2 = u.
    bgr = np.zeros((1, 4, 3), np.uint16)
    bgr[0, 0] = (1, 2 ** 15 - 144, 2 ** 15 + 96)      # u = 1.5, v = -2.25
    bgr[0, 1] = (0, 40000, 40000)                     # invalid: flow reads 0
    bgr[0, 2] = (7, 65535, 0)                         # any B > 0 is valid; u = -512, v = 511.984375
    bgr[0, 3] = (1, 2 ** 15, 2 ** 15 + 1)             # u = 1/64
    path = str(tmp_path / "f.png")
    assert cv2.imwrite(path, bgr)
    flow, valid = io.read_kitti_flow_png(path)
    assert valid.tolist() == [[True, False, True, True]]
    assert flow[0].tolist() == [[1.5, -2.25], [0.0, 0.0], [-512.0, 511.984375], [1 / 64, 0.0]]


def test_kitti_flow_png_writer_raw_values(tmp_path):
    path = str(tmp_path / "w.png")
    flow = np.array([[[1.5, -2.25], [600.0, -600.0], [0.25, 0.0]]])
    io.write_kitti_flow_png(path, flow, np.array([[True, True, False]]))
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    assert raw[0].tolist() == [[1, 2 ** 15 - 144, 2 ** 15 + 96], [1, 0, 65535], [0, 0, 0]]


def test_kitti_disparity_png_decoding_from_raw_values(tmp_path):
    path = str(tmp_path / "d.png")
    assert cv2.imwrite(path, np.array([[0, 256, 1000, 65535, 1]], np.uint16))
    disp, valid = io.read_kitti_disparity_png(path)
    assert disp.tolist() == [[0.0, 1.0, 3.90625, 65535 / 256, 1 / 256]]
    assert valid.tolist() == [[False, True, True, True, True]]           # every value > 0 is valid
    io.write_kitti_disparity_png(path, row(2.5, 1 / 1024, 0.0, 300.0))
    # round(2.5 * 256) = 640; a tiny valid disparity stays valid (1); 0 = invalid; clip at 65535.
    assert cv2.imread(path, cv2.IMREAD_UNCHANGED).tolist() == [[640, 1, 0, 65535]]


def test_flo_layout_from_raw_bytes(tmp_path):
    w, h = 3, 2
    values = []
    for r in range(h):
        for c in range(w):
            values += [10.0 * r + c, -(10.0 * r + c) - 0.5]   # interleaved (u, v), row-major
    path = tmp_path / "a.flo"
    path.write_bytes(struct.pack("<fii", 202021.25, w, h) + struct.pack(f"<{2 * w * h}f", *values))
    flow = io.read_flo(str(path))
    assert flow.shape == (2, 3, 2)
    assert flow[1, 2].tolist() == [12.0, -12.5] and flow[0, 1].tolist() == [1.0, -1.5]
    io.write_flo(str(tmp_path / "b.flo"), flow)
    assert (tmp_path / "b.flo").read_bytes() == path.read_bytes()


def test_flo_unknown_threshold():
    f = np.array([[[9.9e8, 0.0], [1.1e9, 0.0], [0.0, -1.1e9], [1e9, 1e9], [np.inf, 0.0]]])
    assert io.flo_unknown_mask(f).tolist() == [[False, True, True, False, True]]  # |value| > 1e9


# ------------------------------------------------------------------------------------------------
# Disparity (D1) and scene flow (D1, D2, FL, SF).
# ------------------------------------------------------------------------------------------------

def test_disparity_outlier_rule_uses_gt_magnitude():
    gt = row(70.0, 100.0, 10.0, 10.0, 0.0)
    est = row(73.6, 103.5, 13.0, 6.5, 1.0)
    # 3.6 > 3 and > 3.5 (5 % of 70, not of 73.6); 3.5 < 5; exactly 3; 3.5 > 3 and > 0.5; gt 0 = invalid.
    e = ev.disparity_errors(gt, est)
    assert e["n"] == 4 and e["n_outliers"] == 2 and e["d1"] == 0.5
    assert e["epe"] == pytest.approx((3.6 + 3.5 + 3.0 + 3.5) / 4, rel=1e-12)
    e = ev.disparity_errors(gt, est, valid=np.array([[True, True, False, False, False]]))
    assert e["n"] == 2 and e["d1"] == 0.5


def test_sceneflow_d1_d2_fl_sf_by_hand():
    # Six pixels; obj_map marks pixels 4 and 5 as foreground.
    g0 = row(100.0, 70.0, 100.0, 100.0, 0.0, 100.0)
    g1 = row(100.0, 100.0, 70.0, 100.0, 100.0, 0.0)
    p0 = row(100.0, 73.6, 100.0, 100.0, 50.0, 100.0)   # D1 outlier at 1 (5 % of g0 = 3.5)
    p1 = row(100.0, 103.6, 73.6, 100.0, 100.0, 0.0)      # D2 outlier at 2 only (3.6 < 5 % of 100 at 1)
    fg = np.zeros((1, 6, 2))
    fg[..., 0] = 10.0
    fe = fg.copy()
    fe[0, 3, 1] = 4.0                                   # FL outlier at 3
    fe[0, 4, 1] = 4.0                                   # FL outlier at 4 (its D1 GT is invalid)
    fv = np.array([[True, True, True, True, True, False]])
    obj = np.array([[0, 0, 0, 0, 2, 1]])
    c = ev.sceneflow_outliers(g0, g1, fg, fv, p0, p1, fe, obj)
    assert (c["d1_all_n"], c["d1_all_out"], c["d1_fg_n"], c["d1_bg_out"]) == (5, 1, 1, 1)
    assert (c["d2_all_n"], c["d2_all_out"], c["d2_fg_n"]) == (5, 1, 1)
    assert (c["fl_all_n"], c["fl_all_out"], c["fl_fg_out"], c["fl_bg_out"]) == (5, 2, 1, 1)
    # SF: valid in all three GT maps = pixels 0..3; outlier where any of D1, D2, FL is: 1, 2, 3.
    assert (c["sf_all_n"], c["sf_all_out"], c["sf_bg_n"], c["sf_fg_n"]) == (4, 3, 4, 0)
    acc = ev.SceneFlowAccumulator()
    acc.add(g0, g1, fg, fv, p0, p1, fe, obj)
    acc.add(g0, g1, fg, fv, g0, g1, fg, obj)            # a perfect image: pooled counts, not a mean of rates
    r = acc.result()
    assert r["sf_all"] == 3 / 8 and r["fl_all"] == 2 / 10 and r["d2_fg"] == 0.0 and r["n_sf_all"] == 8


def test_mono_sceneflow_disparities_median_over_valid_gt():
    fb = 100.0 * 0.54
    gt_disp = row(fb / 2, fb / 4, fb / 12, 0.0)         # GT depths 2, 4, 12 and one invalid pixel
    d0, d1, ratio = ev.mono_sceneflow_disparities(row(1.0, 2.0, 4.0, 100.0), row(3.0, 3.0, 3.0, 3.0), gt_disp, 100.0)
    # median(2, 4, 12) / median(1, 2, 4) = 2; over all four pixels 4 / 3; of means 6 / (7 / 3) = 18 / 7
    assert ratio == pytest.approx(2.0, rel=1e-14)
    np.testing.assert_allclose(d0, row(fb / 2, fb / 4, fb / 8, fb / 200), rtol=1e-14)
    np.testing.assert_allclose(d1, np.full((1, 4), fb / 6), rtol=1e-14)


def test_sceneflow_devkit_demo_reference(tmp_path):
    d = data_dir("kitti2015_devkit_demo")
    gt, est = tmp_path / "gt", tmp_path / "est"
    for folder, src in (("disp_occ_0", "disp_gt"), ("disp_occ_1", "disp_gt"), ("flow_occ", "flow_gt")):
        (gt / folder).mkdir(parents=True, exist_ok=True)
        shutil.copy(os.path.join(d, src + ".png"), gt / folder / "000000_10.png")
    for folder, src in (("disp_0", "disp_est"), ("disp_1", "disp_est"), ("flow", "flow_est")):
        (est / folder).mkdir(parents=True, exist_ok=True)
        shutil.copy(os.path.join(d, src + ".png"), est / folder / "000000_10.png")
    out = tmp_path / "sf.json"
    assert cli.main(["sceneflow", "--gt", str(gt), "--pred", str(est), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    # docs/evaluation.md: D1 0.13623053 (invalid estimates as -1), Fl 0.20687890, n = 111326.
    assert round(r["metrics"]["d1_all"], 8) == 0.13623053 and round(r["metrics"]["d2_all"], 8) == 0.13623053
    assert round(r["metrics"]["fl_all"], 8) == 0.20687890
    assert r["counts"]["n_d1_all"] == 111326 and r["counts"]["n_fl_all"] == 111326
    assert 0.20687890 <= r["metrics"]["sf_all"] <= 0.13623053 + 0.20687890


# ------------------------------------------------------------------------------------------------
# Odometry.
# ------------------------------------------------------------------------------------------------

def _straight(n, step):
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, 2, 3] = np.arange(n) * step
    return P


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_step_errors_by_hand():
    # True steps of 1, 2 and 0 m along z; estimates: 0.5 m along z, 2 m along x, 0.3 m along y.
    true = np.tile(np.eye(4), (3, 1, 1))
    true[:, 2, 3] = [1.0, 2.0, 0.0]
    est = np.tile(np.eye(4), (3, 1, 1))
    est[0, 2, 3], est[1, 0, 3], est[2, 1, 3] = 0.5, 2.0, 0.3
    r = ev.step_errors(true, est)
    # Errors 0.5, sqrt(8), 0.3: median 0.5. Ratios over the moving steps only: 0.5 and 1 (10th / 90th
    # percentiles by linear interpolation: 0.55 and 0.95); a scale error alone would leave the ATE at 0.
    assert r["step_error_median"] == pytest.approx(0.5, rel=1e-12)
    assert r["step_ratio_p10"] == pytest.approx(0.55, rel=1e-12)
    assert r["step_ratio_p90"] == pytest.approx(0.95, rel=1e-12)
    assert ev.step_errors(true, true)["step_error_median"] == 0.0
    with pytest.raises(ValueError, match="est_steps"):
        ev.step_errors(true, est[:2])


def test_ate_5frame_sequence_mean_std_by_hand():
    gt = _straight(6, 1.0)
    est = gt.copy()
    est[5, 0, 3] = 1.0        # snippet 0 (frames 0-4) exact; snippet 1 (frames 1-5) has a 1 m lateral error
    r = ev.ate_5frame_sequence(gt, est)
    # snippet 1: gt z = 0..4, pred the same plus x = 1 at the end; scale 30 / 31;
    # residuals (s - 1) z and s: sum = 30 / 961 + 900 / 961; ate = sqrt(930) / 31 / 5.
    a = math.sqrt(930) / 31 / 5
    assert r["n_snippets"] == 2.0
    assert r["ate_mean"] == pytest.approx(a / 2, rel=1e-12) and r["ate_std"] == pytest.approx(a / 2, rel=1e-12)
    assert ev.ATE_SNIPPET_LEN == 5


def test_ate_5frame_snippets_in_their_first_frame():
    # A turning trajectory and the same trajectory seen from another world frame: identical snippets.
    n = 7
    gt = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        gt[k, :3, :3] = _rz(0.3 * k)
        gt[k, :3, 3] = (2.0 * math.cos(0.3 * k), 2.0 * math.sin(0.3 * k), 0.5 * k)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = _rz(1.1), (5.0, -3.0, 2.0)
    r = ev.ate_5frame_sequence(gt, A[None] @ gt)
    assert r["ate_mean"] == pytest.approx(0, abs=1e-12) and r["n_snippets"] == 3.0
    # Positions in world coordinates would not agree: the first-frame re-expression matters.
    w = ev.ate_5frame(gt[:5, :3, 3], (A[None] @ gt)[:5, :3, 3])["ate"]
    assert w > 0.1


def test_ate_5frame_divides_after_the_root():
    gt = np.zeros((5, 3))
    gt[:, 2] = np.arange(5.0)
    pred = gt.copy()
    pred[2, 1] = 2.0          # scale stays sum(gt p) / sum(p^2) = 30 / 34
    s = 30 / 34
    resid = (s - 1) ** 2 * 30 + (s * 2) ** 2
    assert ev.ate_5frame(gt, pred)["ate"] == pytest.approx(math.sqrt(resid) / 5, rel=1e-12)


def test_kitti_odometry_rotation_error_deg_per_100m():
    # Rolling about the direction of travel: E = Rz(-alpha (l - f)), no translation error.
    n, alpha = 1000, 1e-4
    gt = _straight(n, 1.0)
    est = gt.copy()
    for k in range(n):
        est[k, :3, :3] = _rz(alpha * k)
    r = ev.kitti_odometry_errors(gt, est)
    per_segment = [alpha * (L + 1) / L for L in ev.ODOM_SEGMENT_LENGTHS for _ in range((n - L - 2) // 10 + 1)]
    assert r["n_segments"] == len(per_segment)
    assert r["r_err"] == pytest.approx(np.mean(per_segment) * 180 / math.pi * 100, rel=1e-7)
    assert r["t_err"] == pytest.approx(0, abs=1e-9)
    assert ev.ODOM_SEGMENT_LENGTHS == (100, 200, 300, 400, 500, 600, 700, 800) and ev.ODOM_STEP_FRAMES == 10


def test_trajectory_ate_and_rpe_by_hand():
    gt = _straight(3, 0.0)
    gt[1, 0, 3], gt[2, 0, 3] = 1.0, 2.0
    est = gt.copy()
    est[1, :3, :3] = _rz(0.2)
    est[1, 1, 3] = 2.0                                   # frame 1: off by 2 m in y, rotated 0.2 rad
    step = np.eye(4)
    step[0, 3] = 1.0
    est[2] = est[1] @ step                               # frame 1 -> 2 exact
    # RPE: pair 0-1 err = [Rz(0.2) | (0, 2, 0)], pair 1-2 err = I.
    r = ev.relative_pose_errors(gt, est)
    assert r["rpe_trans"] == pytest.approx(1.0, rel=1e-12)
    assert r["rpe_rot"] == pytest.approx(math.degrees(0.2) / 2, rel=1e-9)
    e2 = est[2, :3, 3] - gt[2, :3, 3]
    a = ev.trajectory_ate(gt, est)["ate_rmse"]
    assert a == pytest.approx(math.sqrt((0 + 4 + (e2 ** 2).sum()) / 3), rel=1e-12)


def test_alignment_scale_formulas():
    gt = np.tile(np.eye(4), (3, 1, 1))
    gt[1, :3, 3], gt[2, :3, 3] = (2.0, 0.0, 0.0), (0.0, 3.0, 0.0)
    est = np.tile(np.eye(4), (3, 1, 1))
    est[1, :3, 3], est[2, :3, 3] = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)
    est[2, :3, :3] = _rz(0.5)
    aligned, info = ev.align_trajectory(gt, est, "scale")
    assert info["scale"] == 2.5                           # (2 + 3) / (1 + 1)
    np.testing.assert_array_equal(aligned[:, :3, 3], est[:, :3, 3] * 2.5)
    np.testing.assert_array_equal(aligned[:, :3, :3], est[:, :3, :3])
    # Sim(3) scale only (scale_7dof) and SE(3) (6dof) on an exact similarity.
    rng = np.random.default_rng(5)
    g = np.tile(np.eye(4), (10, 1, 1))
    g[:, :3, 3] = rng.normal(size=(10, 3)) * 5
    R, t, c = _rz(0.7), np.array([1.0, 2.0, -1.0]), 3.0
    e = g.copy()
    e[:, :3, 3] = (g[:, :3, 3] - t) @ R / c
    al, info = ev.align_trajectory(g, e, "scale_7dof")
    assert info["scale"] == pytest.approx(c, rel=1e-12)
    np.testing.assert_allclose(al[:, :3, 3], e[:, :3, 3] * c, rtol=1e-12)
    e6 = g.copy()
    e6[:, :3, 3] = (g[:, :3, 3] - t) @ R
    e6[:, :3, :3] = R.T[None] @ g[:, :3, :3]
    al, info = ev.align_trajectory(g, e6, "6dof")
    assert info["scale"] == 1.0 and np.allclose(al, g, atol=1e-12)


def test_umeyama_handles_a_reflection():
    # Points on a plane mirrored: the best rotation (det +1) is not the reflection.
    x = np.array([[1.0, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]]).T
    y = x.copy()
    y[0] *= -1
    R, t, c = ev.umeyama_alignment(x, y, with_scale=True)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # Covariance diag(-1/2, 1/2, 0), sigma_x = 1: the sign flip lands on the zero singular value,
    # R = diag(-1, 1, -1), c = (1/2 + 1/2) / 1 = 1.
    np.testing.assert_allclose(R, np.diag([-1.0, 1.0, -1.0]), atol=1e-12)
    assert c == pytest.approx(1.0) and np.allclose(t, 0)
    R, t, c = ev.umeyama_alignment(x, 2 * x + 1, with_scale=True)
    assert c == pytest.approx(2.0) and np.allclose(R, np.eye(3)) and np.allclose(t, 1.0)


def test_cli_odometry_means_over_sequences(tmp_path):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    n = 300
    for s in ("09", "10"):
        io.write_kitti_poses(str(tmp_path / "gt" / f"{s}.txt"), _straight(n, 1.0))
    io.write_kitti_poses(str(tmp_path / "pred" / "09.txt"), _straight(n, 1.0))
    io.write_kitti_poses(str(tmp_path / "pred" / "10.txt"), _straight(n, 1.1))
    out = tmp_path / "o.json"
    assert cli.main(["odometry", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"),
                     "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    segs = [0.1 * (L + 1) / L for L in (100, 200) for _ in range((n - L - 2) // 10 + 1)]
    assert r["per_sequence"]["10"]["t_err"] == pytest.approx(np.mean(segs) * 100, rel=1e-6)
    assert r["metrics"]["mean_t_err"] == pytest.approx(np.mean(segs) * 100 / 2, rel=1e-6)
    assert r["counts"]["segments"] == 2 * len(segs) and r["counts"]["snippets"] == 2 * (n - 4)


# ------------------------------------------------------------------------------------------------
# Segmentation (two classes, pooled confusion matrix).
# ------------------------------------------------------------------------------------------------

def test_confusion_scores_unequal_classes():
    # rows = GT: [[TN 6, FP 1], [FN 2, TP 1]]
    gt = np.array([0] * 7 + [1] * 3)
    pred = np.array([0] * 6 + [1] + [0, 0, 1])
    cm = ev.ConfusionMatrix(2).add(gt, pred)
    assert cm.matrix.tolist() == [[6, 1], [2, 1]]
    s = cm.scores()
    iou0, iou1 = 6 / (7 + 8 - 6), 1 / (3 + 2 - 1)
    assert s["pixel_acc"] == pytest.approx(0.7, rel=1e-14)
    assert s["mean_acc"] == pytest.approx((6 / 7 + 1 / 3) / 2, rel=1e-14)
    assert s["miou"] == pytest.approx((iou0 + iou1) / 2, rel=1e-14)
    assert s["fwiou"] == pytest.approx(0.7 * iou0 + 0.3 * iou1, rel=1e-14)
    assert s["n"] == 10.0


def test_confusion_class_absent_from_gt_but_predicted():
    s = ev.segmentation_scores(row(0, 0, 0, 0), row(0, 0, 0, 1))
    # [[3, 1], [0, 0]]: mean_acc over GT classes only, mIoU counts the predicted class (IoU 0).
    assert s["pixel_acc"] == 0.75 and s["mean_acc"] == 0.75
    assert s["miou"] == 0.375 and s["fwiou"] == 0.75


def test_confusion_pooled_and_valid_mask():
    cm = ev.ConfusionMatrix(2)
    cm.add(row(1, 1, 0, 0), row(1, 0, 0, 1), valid=row(1, 1, 1, 0) > 0)
    cm.add(row(0, 0), row(0, 0))
    # pooled [[3, 0], [1, 1]]; the mean of per-image pixel accuracies would be (2/3 + 1) / 2
    assert cm.matrix.tolist() == [[3, 0], [1, 1]] and cm.scores()["pixel_acc"] == 0.8
    # obj_map ids > 1 are "moving" for the two-class score
    assert ev.segmentation_scores(row(0, 3, 5), row(0, 1, 0))["pixel_acc"] == pytest.approx(2 / 3)


# ------------------------------------------------------------------------------------------------
# Command-line science: depth decoding, Sintel / Middlebury folders.
# ------------------------------------------------------------------------------------------------

def test_cli_depth_png_gt_disparity_predictions_cap(tmp_path):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    depth = np.zeros((6, 8))
    depth[1:5, 1:7] = 10.0
    depth[2, 2] = 60.0                 # counted at cap 80, left out at cap 50
    assert cv2.imwrite(str(tmp_path / "gt" / "a.png"), (depth * 256).astype(np.uint16))   # metres * 256
    disp = np.full((6, 8), 0.05)       # inverse depth: 1 / 20 m
    np.save(tmp_path / "pred" / "a.npy", disp)
    base = ["depth", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"), "--pred-kind", "disparity",
            "--no-garg-crop", "--json"]
    # Metric (no scaling), cap 50: 23 pixels of 10 m predicted at 20 m.
    assert cli.main(base + [str(tmp_path / "a.json"), "--cap", "50", "--no-median-scaling"]) == 0
    r = json.loads((tmp_path / "a.json").read_text())
    assert r["metrics"]["abs_rel"] == pytest.approx(1.0, rel=1e-12) and r["counts"]["pixels"] == 23
    assert cli.main(base + [str(tmp_path / "b.json"), "--no-median-scaling"]) == 0
    r = json.loads((tmp_path / "b.json").read_text())
    assert r["counts"]["pixels"] == 24 and r["metrics"]["abs_rel"] == pytest.approx((23 + 40 / 60) / 24, rel=1e-12)
    # Median scaling (the default) halves it: exact at 10 m.
    assert cli.main(base + [str(tmp_path / "c.json"), "--cap", "50"]) == 0
    r = json.loads((tmp_path / "c.json").read_text())
    assert r["metrics"]["abs_rel"] == pytest.approx(0, abs=1e-12) and r["metrics"]["scale"] == pytest.approx(0.5)


def test_cli_sintel_and_middlebury_reference(tmp_path):
    sd = data_dir("sintel_alley_1")
    gt = tmp_path / "sintel"
    (gt / "flow" / "alley_1").mkdir(parents=True)
    (gt / "occlusions" / "alley_1").mkdir(parents=True)
    shutil.copy(os.path.join(sd, "flow", "frame_0002.flo"), gt / "flow" / "alley_1")
    shutil.copy(os.path.join(sd, "occlusions", "frame_0002.png"), gt / "occlusions" / "alley_1")
    (tmp_path / "zero" / "alley_1").mkdir(parents=True)
    np.save(tmp_path / "zero" / "alley_1" / "frame_0002.npy", np.zeros((436, 1024, 2), np.float32))
    out = tmp_path / "s.json"
    assert cli.main(["flow", "--benchmark", "sintel", "--gt", str(gt), "--pred", str(tmp_path / "zero"),
                     "--json", str(out)]) == 0
    m = json.loads(out.read_text())["metrics"]
    assert (round(m["epe_all"], 4), round(m["epe_noc"], 4), round(m["epe_occ"], 4)) == (2.9831, 2.9394, 4.9082)
    md = data_dir("middlebury_flow_rubberwhale")
    (tmp_path / "mb").mkdir()
    (tmp_path / "mzero").mkdir()
    shutil.copy(os.path.join(md, "flow10.flo"), tmp_path / "mb")
    np.save(tmp_path / "mzero" / "flow10.npy", np.zeros((388, 584, 2), np.float32))
    out = tmp_path / "m.json"
    assert cli.main(["flow", "--benchmark", "middlebury", "--gt", str(tmp_path / "mb"),
                     "--pred", str(tmp_path / "mzero"), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert round(r["metrics"]["epe_all"], 5) == 1.25604 and r["counts"]["n_all"] == 584 * 388 - 3622


def test_cli_kitti_zero_flow_reference(tmp_path):
    d = data_dir("kitti2015_flow_pair")
    (tmp_path / "gt" / "flow_occ").mkdir(parents=True)
    (tmp_path / "pred").mkdir()
    shutil.copy(os.path.join(d, "flow_gt.png"), tmp_path / "gt" / "flow_occ" / "000000_10.png")
    np.save(tmp_path / "pred" / "000000_10.npy", np.zeros((2, 375, 1242), np.float32))   # channel-first
    out = tmp_path / "k.json"
    assert cli.main(["flow", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"), "--json", str(out)]) == 0
    m = json.loads(out.read_text())["metrics"]
    assert round(m["epe_all"], 4) == 51.0097 and round(100 * m["fl_all"], 2) == 96.50


# ------------------------------------------------------------------------------------------------
# Synthetic held-out protocol: the trivial baselines on a hand-made dataset.
# ------------------------------------------------------------------------------------------------

class _Data:
    def __init__(self, items, sequences):
        self.items, self.sequences = items, sequences

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def _item(depth, u, v, occlusion, moving):
    t = lambda a: torch.tensor([[a]], dtype=torch.float32)  # noqa: E731  (1, 1, 4) maps
    return {"depth_gt": t(depth), "flow_gt": torch.cat([t(u), t(v)]), "occlusion_gt": t(occlusion),
            "moving_gt": t(moving)}


def _synthetic_fixture():
    # Training depths: valid (1e-3 < d < 80) are 3, 5, 40: median 5 (mean 16; of every d > 0: 40).
    train = _Data([], [{"depth": torch.tensor([[0.0, 1e-3, 80.0, 90.0, 100.0, 3.0, 5.0, 40.0]])}])
    items = [_item([0.0, 10.0, 4.0, 90.0], [3.0, 0.0, -6.0, 0.0], [4.0, 1.0, 8.0, 0.0], [0.0, 1.0, 0.6, 0.4],
                   [0.0, 1.0, 1.0, 0.0]),
             _item([20.0, 0.0, 0.0, 0.0], [2.0] * 4, [0.0] * 4, [0.0] * 4, [0.0, 0.0, 0.0, 1.0])]
    seqs = [{"poses": torch.from_numpy(_straight(5, 1.0))}, {"poses": torch.from_numpy(_straight(6, 2.0))}]
    return train, _Data(items, seqs)


def test_synthetic_baselines_by_hand():
    b = synthetic_eval.baselines(*_synthetic_fixture())
    d = b["depth"]
    # Constant 5 m, no median scaling. Image 1: gt 10, 4 (0 and 90 m left out); image 2: gt 20. Mean of images.
    assert d["abs_rel"] == pytest.approx(((5 / 10 + 1 / 4) / 2 + 15 / 20) / 2, rel=1e-12)
    assert d["sq_rel"] == pytest.approx(((25 / 10 + 1 / 4) / 2 + 225 / 20) / 2, rel=1e-12)
    assert d["rmse"] == pytest.approx((math.sqrt(13) + 15) / 2, rel=1e-12)
    assert d["rmse_log"] == pytest.approx((math.sqrt((math.log(2) ** 2 + math.log(1.25) ** 2) / 2)
                                           + math.log(4)) / 2, rel=1e-6)
    assert (d["a1"], d["a2"], d["a3"]) == (0.0, 0.25, 0.25)   # ratios 2, 1.25 | 4
    # Unscaled is the same constant; gt / pred over the scored pixels: 2, 0.8 | 4, median 2.
    assert d["abs_rel_unscaled"] == d["abs_rel"] and d["scale_ratio"] == pytest.approx(2.0)
    # Zero flow: EPE = |gt|, pooled over pixels. occluded = occlusion > 0.5: image 1 pixels 1, 2.
    f = b["flow"]
    assert f["epe_all"] == pytest.approx((5 + 1 + 10 + 0 + 4 * 2) / 8, rel=1e-6)
    assert f["epe_noc"] == pytest.approx((5 + 0 + 4 * 2) / 6, rel=1e-6)
    assert f["epe_occ"] == pytest.approx((1 + 10) / 2, rel=1e-6)
    # Identity poses: positions all at the origin, scale 0, ate = sqrt(sum |gt|^2) / 5 per snippet.
    a = math.sqrt(30) / 5
    o = b["odometry"]
    assert o["ate_mean"] == pytest.approx((a + 2 * a + 2 * a) / 3, rel=1e-9)   # 1 + 2 snippets
    assert o["ate_std"] == pytest.approx(a * math.sqrt(2) / 3, rel=1e-9)
    # Every step of both sequences (4 of 1 m, 5 of 2 m) missed by its whole length; no step's length kept.
    assert o["step_error_median"] == pytest.approx(2.0) and (o["step_ratio_p10"], o["step_ratio_p90"]) == (0.0, 0.0)
    # All static (nothing predicted moving) against the 0 / 1 moving_gt, on the pixels the depth is scored on
    # (gt 10, 4 | 20: moving, moving | static): [[1, 0], [2, 0]]. On all 8 pixels it would be [[5, 0], [3, 0]].
    s = b["segmentation"]
    assert (s["pixel_acc"], s["mean_acc"]) == (pytest.approx(1 / 3), 0.5)
    assert s["iou_static"] == pytest.approx(1 / 3) and s["iou_moving"] == 0.0
    assert s["miou"] == pytest.approx(1 / 6) and s["fwiou"] == pytest.approx(1 / 9)


def test_synthetic_median_scale_mask():
    gt = row(0.0, 1e-3, 80.0, 2.0, 4.0, 30.0)
    pred = row(9.0, 9.0, 9.0, 1.0, 1.0, 3.0)
    assert synthetic_eval._median_scale(pred, gt) == 4.0         # median(2, 4, 30) / median(1, 1, 3)
    assert synthetic_eval._median_scale(pred, row(0, 0, 0, 0, 0, 0)) == 1.0
    assert synthetic_eval.DEPTH_CAP == 80.0


class _OracleNets:
    """Stands in for epc.runs.Networks on _oracle_dataset: reads the frame index from the image.

    depth: half the GT (median scaling must find 2), except pixel (0, 0), outside the Garg crop, at the
    GT itself (2x too far after scaling); flow: the GT plus (1, 0) px on occluded pixels; poses: the GT
    frame-to-frame motion with translations halved (the 5-frame ATE fits the scale)."""

    def __init__(self, seq):
        self.seq = seq

    def _frames(self, x):
        return [int(round(float(v) * 100)) for v in x[:, 0, 0, 0]]

    def depth(self, x):
        d = torch.stack([self.seq["depth"][i] * 0.5 for i in self._frames(x)])
        d[:, 0, 0, 0] *= 2
        return d

    def flows(self, a, b):
        fw = torch.stack([self.seq["flow"][i] + self.seq["occ"][i] * torch.tensor([1.0, 0.0])[:, None, None]
                          for i in self._frames(a)])
        return fw, torch.zeros_like(fw)

    def poses(self, target, prev, nxt):
        P = self.seq["poses"]
        out = []
        for i in self._frames(target):
            pair = [torch.linalg.inv(P[j]) @ P[i] for j in (i - 1, i + 1)]   # T_{i -> j}
            for T in pair:
                T[:3, 3] *= 0.5
            out.append(torch.stack(pair))
        return torch.stack(out)


def _oracle_dataset(n=7, H=8, W=12):
    P = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    for k in range(n):
        a = 0.15 * k
        P[k, :3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        P[k, :3, 3] = torch.tensor([0.3 * k * k, 0.1 * k, 1.2 * k])
    depth = torch.stack([torch.full((1, H, W), 10.0 + k) for k in range(n)])
    depth[:, 0, H - 1, W - 1] = 100.0                    # beyond 80 m: not counted
    occ = torch.zeros(n, 1, H, W)
    occ[:, 0, :, 0] = 1.0                                # column 0 occluded
    flow = torch.stack([torch.stack([torch.full((H, W), float(k)), torch.full((H, W), -1.0)]) for k in range(n)])
    seq = {"poses": P, "depth": depth, "occ": occ, "flow": flow}
    K = torch.tensor([[10.0, 0, W / 2], [0, 10.0, H / 2], [0, 0, 1.0]])
    img = [torch.full((3, H, W), k / 100) for k in range(n)]
    moving = torch.zeros(1, H, W)
    moving[0, 2, :4] = 1.0                               # one car: 3 visible pixels and an occluded one
    items = [{"target": img[i], "sources": torch.stack([img[i - 1], img[i + 1]]), "K": K, "depth_gt": depth[i],
              "flow_gt": flow[i], "occlusion_gt": occ[i], "moving_gt": moving,
              "poses": P[i - 1:i + 2], "sequence": torch.tensor(0), "frame": torch.tensor(i)} for i in range(1, n - 1)]
    return _OracleNets(seq), _Data(items, [{"poses": P}])


def test_synthetic_evaluate_networks_protocol():
    nets, data = _oracle_dataset()
    r = synthetic_eval.evaluate_networks(nets, data, batch_size=2)
    # Depth: median scaling (x2), no Garg crop, 95 counted pixels; pixel (0, 0) is off by gt (= 10 + i).
    d = r["depth"]
    assert d["abs_rel"] == pytest.approx(1 / 95, rel=1e-6)
    assert d["sq_rel"] == pytest.approx(13 / 95, rel=1e-6)             # mean over i = 1..5 of (10 + i) / 95
    assert d["rmse"] == pytest.approx(13 / math.sqrt(95), rel=1e-6)
    assert d["a1"] == pytest.approx(94 / 95, rel=1e-6)
    # Flow: error 1 px on the 8 occluded pixels of 96, pooled over the 5 images.
    assert r["flow"] == pytest.approx({"epe_all": 1 / 12, "epe_noc": 0.0, "epe_occ": 1.0, "epe_moving": 0.0}, abs=1e-6)
    # Odometry: chained T_{i -> i+1}^-1 rebuild the (rotating) trajectory up to scale: ATE 0.
    assert r["odometry"]["ate_mean"] == pytest.approx(0, abs=1e-6)
    # Steps: the halved translations times the depth's scale 2 are the true steps (unscaled: ratios 0.5).
    o = r["odometry"]
    assert o["step_error_median"] == pytest.approx(0, abs=1e-5)
    assert (o["step_ratio_p10"], o["step_ratio_p90"]) == (pytest.approx(1, rel=1e-5), pytest.approx(1, rel=1e-5))
    assert set(r["segmentation"]) == {"pixel_acc", "mean_acc", "miou", "fwiou", "iou_static", "iou_moving"}
    # Unscaled, the depth is half the GT but at pixel (0, 0): abs_rel 0.5 on 94 of 95 pixels; gt / pred is 2
    # on 470 of the 475 scored pixels of the five images.
    assert d["abs_rel_unscaled"] == pytest.approx(47 / 95, rel=1e-6) and d["scale_ratio"] == 2.0
    # The car's visible pixels: the flow is exact there (above); the rigid flow (half depth and half translation:
    # the true geometry) misses the GT flow (k, -1) by what the projection says, computed here in float64.
    want = []
    for i in range(1, 6):
        P = data.sequences[0]["poses"]
        T = torch.linalg.inv(P[i + 1]) @ P[i]
        K = data.items[0]["K"].double()
        for x in (1, 2, 3):
            X = (10.0 + i) * torch.linalg.inv(K) @ torch.tensor([x, 2.0, 1.0], dtype=torch.float64)
            p = K @ (T[:3, :3] @ X + T[:3, 3])
            want.append(float(torch.linalg.norm(p[:2] / p[2] - torch.tensor([x, 2.0]) - torch.tensor([i, -1.0]))))
    assert r["rigid_flow"]["epe_moving"] == pytest.approx(sum(want) / len(want), rel=1e-4)


def test_synthetic_segmentation_rewards_the_true_depth_flow_and_pose():
    # The protocol's moving mask from the ground truth itself (both frames' depth, both flows, the true
    # T_{t->t+1}) on held-out worlds must beat the all-static mask by far; on every pixel it could not as
    # well: the sky (1000 m, carried with the camera) has ||M_d|| = the camera's step there.
    from epc.data.synthetic import SyntheticSnippets
    data = SyntheticSnippets("test", num_sequences=2, frames_per_sequence=8, height=64, width=192)
    truth, everywhere, static = (ev.ConfusionMatrix(2) for _ in range(3))
    for n in range(len(data)):
        item = data[n]
        seq, i = data.sequences[int(item["sequence"])], int(item["frame"])
        gt = item["depth_gt"][0].numpy()
        T = (torch.linalg.inv(seq["poses"][i + 1].double()) @ seq["poses"][i].double()).float()[None]
        predicted = synthetic_eval.moving_mask(item["depth_gt"][None], seq["depth"][i + 1][None],
                                               item["flow_gt"][None], seq["flow_backward"][i][None], item["K"], T)
        moving, scored = item["moving_gt"][0].numpy() > 0.5, synthetic_eval.scored_pixels(gt)
        truth.add(moving, predicted, scored)
        everywhere.add(moving, predicted)
        static.add(moving, np.zeros_like(moving), scored)
    truth, everywhere, static = truth.scores(), everywhere.scores(), static.scores()
    assert truth["miou"] > static["miou"] + 0.15 and truth["iou_1"] > 0.3       # measured 0.702 / 0.446 vs 0.483
    assert everywhere["miou"] < truth["miou"] - 0.1                              # measured 0.563
    # evaluate_networks(truth=every input) scores exactly that, whatever the networks say.
    seg = synthetic_eval.evaluate_networks(_ConstantNets(), data, truth=("depth", "pose", "flow"))["segmentation"]
    assert (seg["miou"], seg["iou_moving"]) == (pytest.approx(truth["miou"], abs=1e-12),
                                                pytest.approx(truth["iou_1"], abs=1e-12))
    learned = synthetic_eval.evaluate_networks(_ConstantNets(), data, truth=("depth", "flow"))["segmentation"]
    assert learned["miou"] < truth["miou"] - 0.1             # identity pose: every static pixel moves by the step
    # error_scale 0 moves every learned input onto its ground truth: the same scores again.
    seg = synthetic_eval.evaluate_networks(_ConstantNets(), data, error_scale=0.0)["segmentation"]
    assert (seg["miou"], seg["iou_moving"]) == (pytest.approx(truth["miou"], abs=1e-12),
                                                pytest.approx(truth["iou_1"], abs=1e-12))
    # The threshold chosen on validation worlds (here the same worlds) scores there what it scored in the
    # choice, about as well as the fixed 0.5 m or better, for each statistic.
    for statistic in synthetic_eval.SEGMENTATION_STATISTICS:
        calibrated = synthetic_eval.evaluate_networks(_ConstantNets(), data, truth=("depth", "pose", "flow"),
                                                      validation=data, statistic=statistic)["segmentation_calibrated"]
        assert calibrated["miou"] == calibrated["validation_miou"] and calibrated["miou"] > truth["miou"] - 0.02
    with pytest.raises(ValueError, match="statistic: expected one of motion, motion_over_depth, flow_residual"):
        synthetic_eval.evaluate_networks(_ConstantNets(), data, statistic="speed")
    with pytest.raises(ValueError, match=r"error_scale: expected a finite number >= 0, got -0.5"):
        synthetic_eval.evaluate_networks(_ConstantNets(), data, error_scale=-0.5)
    with pytest.raises(ValueError, match="truth: expected some of depth, pose, flow, got speed"):
        synthetic_eval.evaluate_networks(_ConstantNets(), data, truth=("speed",))


def test_calibrate_threshold_takes_the_best_miou_of_the_grid():
    motion = np.array([0.1, 0.2, 0.6, 0.9, 1.5])
    moving = np.array([False, False, True, True, False])
    # 0.15: static IoU 1/3, moving 2/4; 0.5: 2/3 and 2/3; 1.0: 2/5 and 0.
    threshold, scores = synthetic_eval.calibrate_threshold(motion, moving, (0.15, 0.5, 1.0))
    assert threshold == 0.5 and scores["miou"] == pytest.approx(2 / 3) and scores["iou_moving"] == pytest.approx(2 / 3)
    assert synthetic_eval.segmentation_at(motion, moving, 0.15)["miou"] == pytest.approx((1 / 3 + 1 / 2) / 2)
    assert synthetic_eval.segmentation_at(motion, moving, 1.0)["miou"] == pytest.approx(0.2)
    # By default the candidates are the statistic's quantiles 0.5 to 0.999.
    assert synthetic_eval.candidate_thresholds(motion, 3).tolist() == pytest.approx([0.6, 0.8994, 1.4976])


def test_toward_truth_scales_each_inputs_error():
    true_d, learned_d = torch.full((1, 1, 2, 2), 2.0), torch.full((1, 1, 2, 2), 8.0)
    # Depth geometrically (relative errors scale): halfway from 2 to 8 is 4 (linearly it would be 5).
    (half, _) = synthetic_eval.toward_truth("depth", (learned_d, learned_d), (true_d, true_d), 0.5)
    assert torch.allclose(half, torch.full_like(half, 4.0))
    true_f, learned_f = torch.zeros(1, 2, 2, 2), torch.tensor([4.0, -2.0]).view(1, 2, 1, 1).expand(1, 2, 2, 2)
    (quarter, _) = synthetic_eval.toward_truth("flow", (learned_f, learned_f), (true_f, true_f), 0.25)
    assert torch.equal(quarter, torch.tensor([1.0, -0.5]).view(1, 2, 1, 1).expand(1, 2, 2, 2))
    # Pose: a 0.4 rad error about y becomes 0.1 rad, a (2, 0, 0) m translation error 0.5 m.
    true_T = pose_vec_to_mat(torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.1, 0.0]], dtype=torch.float64))
    learned_T = pose_vec_to_mat(torch.tensor([[2.0, 0.0, 1.0, 0.0, 0.5, 0.0]], dtype=torch.float64))
    want = pose_vec_to_mat(torch.tensor([[0.5, 0.0, 1.0, 0.0, 0.2, 0.0]], dtype=torch.float64))
    assert torch.allclose(synthetic_eval.toward_truth("pose", learned_T, true_T, 0.25), want, atol=1e-12)
    with pytest.raises(ValueError, match="name: expected one of depth, pose, flow, got 'speed'"):
        synthetic_eval.toward_truth("speed", learned_T, true_T, 0.5)


class _ConstantNets:
    """epc.runs.Networks' interface with nothing learned: depth 1, identity poses, zero flow."""

    def depth(self, x):
        return torch.ones(x.shape[0], 1, *x.shape[2:])

    def flows(self, a, b):
        zero = torch.zeros(a.shape[0], 2, *a.shape[2:])
        return zero, zero

    def poses(self, target, prev, nxt):
        return torch.eye(4, dtype=torch.float64).repeat(target.shape[0], 2, 1, 1)


def test_ate_5frame_first_position_offset_not_removed():
    # SfMLearner aligns the first positions only; the scale is then fitted about the origin.
    gt = np.array([[1.0, 0.0, k] for k in range(5)])
    pred = np.array([[0.0, 0.0, 2.0 * k] for k in range(5)])
    # p = (1, 0, 2k); s = (5 + 60) / (5 + 120) = 0.52; residuals (-0.48, 0, 0.04 k): 5 * 0.2304 + 0.0016 * 30.
    assert ev.ate_5frame(gt, pred)["ate"] == pytest.approx(math.sqrt(1.2) / 5, rel=1e-12)


def test_umeyama_scale_with_reflection_sign():
    # y mirrors x in its first axis (non-planar points): cov = diag(-1/3, 4/3, 3), sigma_x = 14/3; the best
    # rotation is I with the sign flip on the smallest singular value: c = (3 + 4/3 - 1/3) / (14/3) = 6/7.
    x = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 2, 0], [0, -2, 0], [0, 0, 3], [0, 0, -3]]).T
    y = x * np.array([[-1.0], [1.0], [1.0]])
    R, t, c = ev.umeyama_alignment(x, y, with_scale=True)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    assert c == pytest.approx(6 / 7, rel=1e-12) and np.allclose(t, 0)


def test_cli_sintel_pools_pixels_over_frames(tmp_path):
    gt = tmp_path / "gt"
    (gt / "flow" / "s").mkdir(parents=True)
    (gt / "occlusions" / "s").mkdir(parents=True)
    (tmp_path / "pred" / "s").mkdir(parents=True)
    # Frame a: |gt| = 5, 1, 10 with pixel 1 occluded; frame b: |gt| = 2 everywhere, nothing occluded.
    frames = {"a": ([[3.0, 4.0], [0.0, 1.0], [6.0, 8.0]], [0, 255, 0]), "b": ([[2.0, 0.0]] * 3, [0, 0, 0])}
    for name, (flow, occ) in frames.items():
        io.write_flo(str(gt / "flow" / "s" / f"{name}.flo"), np.array([flow], np.float32))
        assert cv2.imwrite(str(gt / "occlusions" / "s" / f"{name}.png"), np.array([occ], np.uint8))
        np.save(tmp_path / "pred" / "s" / f"{name}.npy", np.zeros((1, 3, 2), np.float32))
    out = tmp_path / "r.json"
    assert cli.main(["flow", "--benchmark", "sintel", "--gt", str(gt), "--pred", str(tmp_path / "pred"),
                     "--json", str(out)]) == 0
    m = json.loads(out.read_text())["metrics"]
    # Mean over every pixel of every frame (per-frame averaging would give (7.5 + 2) / 2 for noc).
    assert m["epe_all"] == pytest.approx((5 + 1 + 10 + 6) / 6, rel=1e-6)
    assert m["epe_noc"] == pytest.approx((5 + 10 + 6) / 5, rel=1e-6)
    assert m["epe_occ"] == pytest.approx(1.0, rel=1e-6)


def test_cli_sceneflow_invalid_estimates_read_as_minus_one(tmp_path):
    for folder in ("disp_occ_0", "disp_occ_1", "flow_occ"):
        (tmp_path / "gt" / folder).mkdir(parents=True)
    for folder in ("disp_0", "disp_1", "flow"):
        (tmp_path / "est" / folder).mkdir(parents=True)
    name = "000000_10.png"
    gt_disp = (np.array([[2.5, 2.5, 40.0]]) * 256).astype(np.uint16)   # value / 256 px
    for folder in ("disp_occ_0", "disp_occ_1"):
        assert cv2.imwrite(str(tmp_path / "gt" / folder / name), gt_disp)
    # Estimate: pixel 0 invalid (0 in the PNG), pixel 1 exact, pixel 2 off by 4 px (> 3 and > 5 % of 40): outlier.
    est = (np.array([[0.0, 2.5, 44.0]]) * 256).astype(np.uint16)
    for folder in ("disp_0", "disp_1"):
        assert cv2.imwrite(str(tmp_path / "est" / folder / name), est)
    flow = np.zeros((1, 3, 3), np.uint16)
    flow[..., 0], flow[..., 1:] = 1, 2 ** 15              # valid, zero flow
    assert cv2.imwrite(str(tmp_path / "gt" / "flow_occ" / name), flow)
    assert cv2.imwrite(str(tmp_path / "est" / "flow" / name), flow)
    out = tmp_path / "r.json"
    assert cli.main(["sceneflow", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "est"),
                     "--json", str(out)]) == 0
    m = json.loads(out.read_text())["metrics"]
    # Invalid estimate -> -1: |-1 - 2.5| = 3.5 > 3 (as 0 it would be 2.5, an inlier).
    assert m["d1_all"] == pytest.approx(2 / 3) and m["d2_all"] == pytest.approx(2 / 3) and m["fl_all"] == 0.0
    assert m["sf_all"] == pytest.approx(2 / 3)


def test_cli_odometry_indexed_estimates(tmp_path):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    n = 40
    gt = _straight(n, 1.0)
    gt[:, 0, 3] = 0.01 * np.arange(n) ** 2                # a curved path
    io.write_kitti_poses(str(tmp_path / "gt" / "09.txt"), gt)
    est = gt[2:].copy()
    est[:, :3, 3] *= 2.0
    np.savetxt(tmp_path / "pred" / "09.txt", np.c_[np.arange(2, n), est[:, :3].reshape(-1, 12)])
    out = tmp_path / "o.json"
    assert cli.main(["odometry", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"),
                     "--json", str(out)]) == 0
    r = json.loads(out.read_text())["per_sequence"]["09"]
    # The snippet ATE runs on the GT frames of the estimate (2..39): 34 snippets, exact up to scale.
    assert r["n_snippets"] == 34 and r["ate_mean"] == pytest.approx(0, abs=1e-9)


def test_odometry_toolbox_re_expresses_in_the_first_estimated_frame():
    # The estimate in another world frame (A @ P): after re-expression in its first frame it is the GT.
    n = 30
    gt = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        gt[k, :3, :3] = _rz(0.05 * k)
        gt[k, :3, 3] = (0.1 * k * k, 0.5 * k, 2.0 * k)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = _rz(0.9), (10.0, -4.0, 3.0)
    r = ev.odometry_toolbox_eval(gt, A[None] @ gt, align=None)
    assert r["ate_rmse"] == pytest.approx(0, abs=1e-9) and r["rpe_trans"] == pytest.approx(0, abs=1e-9)
    assert r["scale"] == 1.0


class _FakeNets:
    def __init__(self, size, depth):
        self.size, self._depth = size, depth

    def depth(self, image):
        return torch.full((1, 1, *self.size), self._depth)


def test_checkpoint_moving_scale_uses_the_focal_at_gt_size(monkeypatch):
    # Network at 4 x 8 with fx = 10 there; GT at 8 x 16, so fx = 20 at the GT size. disp_occ_0 = 2 px
    # (one invalid pixel): GT depth 20 * 0.54 / 2 = 5.4 m; the network says 2 -> scale 2.7.
    disp = torch.full((1, 8, 16), 2.0)
    disp[0, 0, 0] = 0.0
    sample = {"K": torch.tensor([[10.0, 0, 4], [0, 10.0, 2], [0, 0, 1]]), "disp_gt": disp, "disp_valid": disp > 0,
              "target": torch.zeros(3, 4, 8)}
    nets = _FakeNets((4, 8), 2.0)
    seen = []

    class Parsed:
        def moving(self, threshold):
            return torch.zeros(1, 1, 4, 8)

    def fake_hmp(n, s, scale=None):
        seen.append(scale)
        return None, None, Parsed()

    monkeypatch.setattr(ckpt, "kitti_flow_samples", lambda args, nets, need_K: lambda stem: sample)
    monkeypatch.setattr(ckpt, "parse_frame_pair", fake_hmp)
    args = cli.build_parser().parse_args(["segmentation", "--gt", "unused", "--checkpoint", "unused"])
    mask, scale = ckpt.moving_predictor(args, nets)("000000_10", (8, 16))
    assert scale == pytest.approx(2.7, rel=1e-12) and seen == [scale]
    assert mask.shape == (8, 16) and not mask.any()


def test_checkpoint_sceneflow_depth_of_the_moved_point(monkeypatch):
    # D1 uses the depth sampled in frame t+1 where the HMP visibility V > 0.5, the rigid z elsewhere.
    vis = torch.tensor([[[[1.0, 0.9, 0.2, 0.0], [1.0, 0.0, 1.0, 0.0]]]])
    parsed = type("P", (), {"visibility": vis, "sampled_depth": torch.full_like(vis, 4.0),
                            "projected_depth": torch.full_like(vis, 8.0)})()
    sample = {"K": torch.tensor([[100.0, 0, 2], [0, 100.0, 1], [0, 0, 1]])}
    nets = _FakeNets((2, 4), 2.0)
    fw = torch.zeros(1, 2, 2, 4)
    fw[:, 0] = 1.5
    monkeypatch.setattr(ckpt, "kitti_flow_samples", lambda args, nets, need_K: lambda stem: sample)
    monkeypatch.setattr(ckpt, "parse_frame_pair", lambda n, s, scale=None: (torch.full((2, 1, 2, 4), 2.0), fw, parsed))
    args = cli.build_parser().parse_args(["sceneflow", "--gt", "unused", "--checkpoint", "unused"])
    # disp_occ_0 = 27 px: GT depth 100 * 0.54 / 27 = 2 m = the network's depth, ratio 1.
    p0, p1, flow = ckpt.sceneflow_predictor(args, nets)("000000_10", np.full((2, 4), 27.0))
    np.testing.assert_allclose(p0, np.full((2, 4), 27.0), rtol=1e-12)
    np.testing.assert_allclose(p1, [[13.5, 13.5, 6.75, 6.75], [13.5, 6.75, 13.5, 6.75]], rtol=1e-12)
    assert flow.shape == (2, 4, 2) and np.allclose(flow[..., 0], 1.5) and np.allclose(flow[..., 1], 0)
