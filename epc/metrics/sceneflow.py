"""Disparity and scene-flow metrics of KITTI 2015 (D1, D2, FL, SF; devkit rules, docs/evaluation.md)."""
import math

import numpy as np
from numpy.typing import ArrayLike

from .common import _mask, _np, _same_shape, as_flow_hw2
from .depth import KITTI_BASELINE, depth_to_disparity
from .flow import KITTI_OUTLIER_ABS, KITTI_OUTLIER_REL


def disparity_errors(gt: ArrayLike, pred: ArrayLike, valid: ArrayLike | None = None,
                     abs_thresh: float = KITTI_OUTLIER_ABS, rel_thresh: float = KITTI_OUTLIER_REL) -> dict[str, float]:
    """D1 outlier rate and mean absolute error of a disparity map (devkit disp_error.m).

    gt, pred: (H, W) disparity in pixels; valid: (H, W) bool (default gt > 0). Outlier: |d - d*| > 3 px
    and > 5 % of d*. Invalid estimates should be passed as -1, as the MATLAB devkit's disp_read.m
    does (the C++ evaluator interpolates them instead). Returns d1, epe (mean |d - d*|), n, n_outliers.
    """
    g, p = _np(gt), _np(pred)
    _same_shape(g, p, ("gt", "pred"))
    v = g > 0 if valid is None else _mask(valid, g.shape, "valid")
    e = np.abs(g[v] - p[v])
    out = (e > abs_thresh) & (e > rel_thresh * np.abs(g[v]))
    n = int(v.sum())
    return {"d1": float(out.mean()) if n else math.nan, "epe": float(e.mean()) if n else math.nan,
            "n": float(n), "n_outliers": float(out.sum())}


def sceneflow_outliers(disp0_gt: ArrayLike, disp1_gt: ArrayLike, flow_gt: ArrayLike, flow_valid: ArrayLike,
                       disp0: ArrayLike, disp1: ArrayLike, flow: ArrayLike,
                       obj_map: ArrayLike | None = None) -> dict[str, float]:
    """Outlier counts of KITTI 2015 scene flow for one image (devkit evaluate_scene_flow).

    disp0_gt / disp1_gt: (H, W) disp_occ_0 / disp_occ_1 in pixels, <= 0 = invalid; flow_gt (H, W, 2) and
    flow_valid (H, W) from flow_occ; disp0 / disp1 / flow: the dense estimates (same sizes).
    D1 on disp0_gt valid, D2 on disp1_gt valid, FL on flow valid, SF (any of the three) on pixels valid
    in all three. Returns counts {"{d1,d2,fl,sf}_{all,bg,fg}_{n,out}": float}; obj_map (0 = background)
    gives bg / fg, without it only _all.
    """
    g0, g1 = _np(disp0_gt), _np(disp1_gt)
    fg_, fv = as_flow_hw2(flow_gt, "flow_gt"), _mask(flow_valid, g0.shape, "flow_valid")
    p0, p1, pf = _np(disp0), _np(disp1), as_flow_hw2(flow, "flow")
    for name, a in (("disp1_gt", g1), ("disp0", p0), ("disp1", p1)):
        _same_shape(g0, a, ("disp0_gt", name))
    _same_shape(fg_, pf, ("flow_gt", "flow"))

    def outl(err, mag):
        return (err > KITTI_OUTLIER_ABS) & (err > KITTI_OUTLIER_REL * mag)

    v0, v1 = g0 > 0, g1 > 0
    o0 = outl(np.abs(g0 - p0), np.abs(g0))
    o1 = outl(np.abs(g1 - p1), np.abs(g1))
    epe = np.sqrt(((fg_ - pf) ** 2).sum(-1))
    of = outl(epe, np.sqrt((fg_ ** 2).sum(-1)))
    vs = v0 & v1 & fv
    osf = o0 | o1 | of
    regions = {"all": np.ones_like(v0)}
    if obj_map is not None:
        fgm = _mask(_np(obj_map) > 0, g0.shape, "obj_map")
        regions.update(bg=~fgm, fg=fgm)
    out = {}
    for name, v, o in (("d1", v0, o0), ("d2", v1, o1), ("fl", fv, of), ("sf", vs, osf)):
        for r, rm in regions.items():
            out[f"{name}_{r}_n"] = float((v & rm).sum())
            out[f"{name}_{r}_out"] = float((v & rm & o).sum())
    return out


class SceneFlowAccumulator:
    """Pools sceneflow_outliers counts over images (the devkit's rule); result() -> D1/D2/FL/SF rates
    per region ("d1_all", "sf_fg", ...) and the pixel counts ("n_d1_all", ...)."""

    def __init__(self) -> None:
        self.counts = {}
        self.n_images = 0

    def add(self, *args: ArrayLike, **kwargs: ArrayLike) -> dict[str, float]:
        c = sceneflow_outliers(*args, **kwargs)
        for k, v in c.items():
            self.counts[k] = self.counts.get(k, 0.0) + v
        self.n_images += 1
        return c

    def result(self) -> dict[str, float]:
        if not self.n_images:
            raise ValueError("no image was evaluated")
        out = {}
        for k in self.counts:
            if k.endswith("_n"):
                base = k[:-2]
                n = self.counts[k]
                out[base] = self.counts[base + "_out"] / n if n else math.nan
                out["n_" + base] = n
        out["n_images"] = float(self.n_images)
        return out


def mono_sceneflow_disparities(depth0: ArrayLike, depth1: ArrayLike, disp0_gt: ArrayLike, focal: float,
                               baseline: float = KITTI_BASELINE) -> tuple[np.ndarray, np.ndarray, float]:
    """Monocular depths -> disparities for D1 / D2 (our documented choice; docs/evaluation.md "Scene flow").

    depth0: (H, W) predicted depth of frame t; depth1: (H, W) depth at frame t+1 of the 3D point seen at
    each pixel of frame t (the moved point: the z of T * depth0 * K^-1 p for rigid motion, plus the
    object's motion); disp0_gt: (H, W) disp_occ_0, px. Both depths are multiplied by one ratio =
    median(f b / disp0_gt) / median(depth0) over valid GT pixels (the mono scale is unknown), then
    disp = f * b / depth. Returns (disp0, disp1, ratio).
    """
    d0, d1, g = _np(depth0), _np(depth1), _np(disp0_gt)
    v = g > 0
    if not v.any():
        raise ValueError("disp0_gt has no valid pixel")
    gt_depth = focal * baseline / g[v]
    ratio = float(np.median(gt_depth) / np.median(d0[v]))
    return depth_to_disparity(d0 * ratio, focal, baseline), depth_to_disparity(d1 * ratio, focal, baseline), ratio
