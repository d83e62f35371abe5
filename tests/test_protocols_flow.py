"""epc.metrics.flow, pinned by hand-derived numbers: the end-point error, KITTI 2012's and 2015's
outlier rules, per-image and pooled means, the occ / noc masks and the flow's upsampling.
"""
import numpy as np
import pytest
import torch

from epc import metrics as ev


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
