"""epc.metrics.depth, pinned by hand-derived numbers: the depth errors and thresholds, the KITTI Eigen
protocol (mask, median scaling, clamp, Garg crop, resize) and Make3D's C1 protocol.
"""
import math

import numpy as np
import pytest

from epc import metrics as ev
from protocol_cases import row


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
