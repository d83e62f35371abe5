"""epc.metrics.sceneflow, pinned by hand-derived numbers: disparity D1 and scene flow D1, D2, FL, SF,
pooled over images, and the monocular disparities of the scene-flow protocol.
"""
import numpy as np
import pytest

from epc import metrics as ev
from protocol_cases import row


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
