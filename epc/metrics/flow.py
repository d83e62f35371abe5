"""Optical-flow metrics: EPE and the KITTI outlier rate Fl, per split and pooled (KITTI 2012 / 2015
devkits, Sintel, Middlebury; docs/evaluation.md).

Flow fields are (H, W, 2) with [..., 0] = u (x, pixels) and [..., 1] = v (y, pixels), the layout the
file readers return. Channel-first (2, H, W) input, as the networks emit it, is accepted and
transposed when the layout is unambiguous (first axis 2, last axis not 2); anything else raises.
"""
import math
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from .common import _mask, _np, _same_shape, as_flow_hw2

if TYPE_CHECKING:   # torch in, torch out, without importing torch here
    import torch

# KITTI 2015 outliers (devkit tau = [3, 0.05]): error > 3 px AND error > 5 % of the GT magnitude.
KITTI_OUTLIER_ABS = 3.0
KITTI_OUTLIER_REL = 0.05
# KITTI 2012 flow outliers: error > 3 px, no relative rule.
KITTI2012_OUTLIER_REL = 0.0


def flow_errors(gt: ArrayLike, valid: ArrayLike, pred: ArrayLike, abs_thresh: float = KITTI_OUTLIER_ABS,
                rel_thresh: float = KITTI_OUTLIER_REL) -> dict[str, float]:
    """End-point error and KITTI outlier rate over the valid pixels of one image.

    gt, pred: (H, W, 2) flow in pixels ((2, H, W) accepted, see as_flow_hw2); valid: (H, W) bool.
    An outlier has EPE > abs_thresh px AND EPE > rel_thresh * |gt| (KITTI 2015 devkit flow_error.m,
    tau = [3, 0.05]; KITTI 2012: rel_thresh = 0). Returns epe (mean EPE), fl (outlier fraction),
    n (valid count) and n_outliers. With no valid pixel epe and fl are nan.
    """
    g, p = as_flow_hw2(gt, "gt"), as_flow_hw2(pred, "pred")
    _same_shape(g, p, ("gt", "pred"))
    v = _mask(valid, g.shape[:2], "valid")
    d = g[v] - p[v]
    epe = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)
    mag = np.sqrt(g[v][:, 0] ** 2 + g[v][:, 1] ** 2)
    out = (epe > abs_thresh) & (epe > rel_thresh * mag)
    n = int(v.sum())
    return {"epe": float(epe.mean()) if n else math.nan, "fl": float(out.mean()) if n else math.nan,
            "n": float(n), "n_outliers": float(out.sum())}


def upsample_flow(flow: "np.ndarray | torch.Tensor", size: tuple[int, int]) -> "np.ndarray | torch.Tensor":
    """Bilinear resize of flow to size = (H, W), scaling u by W / w and v by H / h (docs/evaluation.md).

    numpy (h, w, 2) -> numpy (H, W, 2) (cv2 INTER_LINEAR); torch (2, h, w) or (B, 2, h, w) -> torch of
    the same layout (F.interpolate, align_corners=False: the same half-pixel sampling).
    """
    H, W = size
    if hasattr(flow, "detach"):
        from ..geometry import resize_flow  # the one torch implementation

        x = flow[None] if flow.dim() == 3 else flow
        if x.dim() != 4 or x.shape[1] != 2:
            raise ValueError(f"flow: expected a torch (2, h, w) or (B, 2, h, w) tensor, got {tuple(flow.shape)}")
        y = resize_flow(x, (H, W))
        return y[0] if flow.dim() == 3 else y
    import cv2

    f = as_flow_hw2(flow).astype(np.float32)
    h, w = f.shape[:2]
    if (h, w) == (H, W):
        return f.astype(np.float64)
    y = cv2.resize(f, (W, H), interpolation=cv2.INTER_LINEAR).astype(np.float64)
    y[..., 0] *= W / w
    y[..., 1] *= H / h
    return y


class FlowAccumulator:
    """Flow metrics pooled over many images, per split (mask) and, with obj_map, per region bg / fg.

    Each add() takes a prediction, the GT and a dict of named boolean masks (e.g. {"noc": ..., "occ":
    ..., "all": ...}). result() gives, per split s, both aggregations by name:
      epe_{s}_pooled: EPE mean over all pixels of all images (Sintel's rule);
      epe_{s}_per_image: per-image mean EPE averaged over images (the unsupervised papers' KITTI EPE);
      fl_{s}[_bg|_fg]_pooled: outliers summed over images / valid pixels summed (KITTI 2015 devkit);
      fl_{s}[_bg|_fg]_per_image: per-image outlier fraction averaged over images (DF-Net, GeoNet);
      n_{s}: pixels counted, n_images_{s}: images with at least one pixel in the split;
    and epe_{s} / fl_{s}[_bg|_fg] = the variant named by `epe_mode` / `fl_mode` (see protocol()).
    An image contributes to a per-image average only where it has pixels in that split / region.
    """

    def __init__(self, fl_mode: str = "pooled", epe_mode: str = "per_image", abs_thresh: float = KITTI_OUTLIER_ABS,
                 rel_thresh: float = KITTI_OUTLIER_REL) -> None:
        for name, mode in (("fl_mode", fl_mode), ("epe_mode", epe_mode)):
            if mode not in ("pooled", "per_image"):
                raise ValueError(f"{name} must be 'pooled' or 'per_image', got {mode!r}")
        self.fl_mode, self.epe_mode = fl_mode, epe_mode
        self.abs_thresh, self.rel_thresh = abs_thresh, rel_thresh
        self.sums = {}       # key -> [epe_sum, n, n_outliers]
        self.per_image = {}  # key -> list of (epe, fl)
        self.n_images = 0

    def add(self, pred: ArrayLike, gt: ArrayLike, masks: Mapping[str, ArrayLike],
            obj_map: ArrayLike | None = None) -> dict[str, dict[str, float]]:
        """pred (h, w, 2) (upsampled to the GT size if smaller), gt (H, W, 2), masks {name: (H, W) bool}.

        obj_map: optional (H, W), 0 = background, > 0 = (moving) object. Returns this image's
        flow_errors per split, keyed by split name.
        """
        g = as_flow_hw2(gt, "gt")
        p = as_flow_hw2(pred, "pred")
        if p.shape != g.shape:
            p = upsample_flow(p, g.shape[:2])
        regions = {"": None}
        if obj_map is not None:
            fg = _mask(_np(obj_map) > 0, g.shape[:2], "obj_map")
            regions = {"": None, "_bg": ~fg, "_fg": fg}
        image = {}
        for split, m in masks.items():
            m = _mask(m, g.shape[:2], f"mask {split!r}")
            for suffix, r in regions.items():
                mm = m if r is None else m & r
                e = flow_errors(g, mm, p, self.abs_thresh, self.rel_thresh)
                key = split + suffix
                s = self.sums.setdefault(key, [0.0, 0.0, 0.0])
                s[0] += e["epe"] * e["n"] if e["n"] else 0.0
                s[1] += e["n"]
                s[2] += e["n_outliers"]
                if e["n"]:
                    self.per_image.setdefault(key, []).append((e["epe"], e["fl"]))
                if not suffix:
                    image[split] = e
        self.n_images += 1
        return image

    def result(self) -> dict[str, float]:
        if not self.n_images:
            raise ValueError("no image was evaluated")
        out = {}
        for key, (epe_sum, n, n_out) in self.sums.items():
            rows = np.array(self.per_image.get(key, []), dtype=np.float64).reshape(-1, 2)
            fl_pooled = n_out / n if n else math.nan
            fl_img = float(rows[:, 1].mean()) if len(rows) else math.nan
            out[f"fl_{key}_pooled"] = fl_pooled
            out[f"fl_{key}_per_image"] = fl_img
            out[f"fl_{key}"] = fl_pooled if self.fl_mode == "pooled" else fl_img
            if "_" not in key:  # EPE and counts for whole splits only
                epe_pooled = epe_sum / n if n else math.nan
                epe_img = float(rows[:, 0].mean()) if len(rows) else math.nan
                out[f"epe_{key}_pooled"] = epe_pooled
                out[f"epe_{key}_per_image"] = epe_img
                out[f"epe_{key}"] = epe_pooled if self.epe_mode == "pooled" else epe_img
                out[f"n_{key}"] = n
                out[f"n_images_{key}"] = float(len(rows))
        out["n_images"] = float(self.n_images)
        return out

    def protocol(self) -> dict[str, str]:
        """Strings naming the variant that ran (for printing / JSON)."""
        return {"fl": f"{self.fl_mode} (fl_*_pooled = KITTI devkit: outliers summed over images / valid "
                      "pixels summed; fl_*_per_image = per-image fraction averaged over images)",
                "epe": f"{self.epe_mode} (epe_*_pooled = mean over all pixels of all images; "
                       "epe_*_per_image = per-image mean averaged over images)",
                "outlier": f"EPE > {self.abs_thresh} px and EPE > {self.rel_thresh} * |gt|"}


def kitti_flow_accumulator(benchmark: str = "kitti2015", fl_mode: str | None = None) -> FlowAccumulator:
    """FlowAccumulator set up for KITTI: 2015 -> 3 px & 5 % outliers, pooled Fl (devkit) by default;
    2012 -> 3 px outliers, per-image averaged (docs/evaluation.md). EPE: per-image average."""
    if benchmark == "kitti2015":
        return FlowAccumulator(fl_mode or "pooled", "per_image", KITTI_OUTLIER_ABS, KITTI_OUTLIER_REL)
    if benchmark == "kitti2012":
        return FlowAccumulator(fl_mode or "per_image", "per_image", KITTI_OUTLIER_ABS, KITTI2012_OUTLIER_REL)
    raise ValueError(f"benchmark must be 'kitti2015' or 'kitti2012', got {benchmark!r}")


def kitti_flow_masks(valid_occ: ArrayLike, valid_noc: ArrayLike | None = None) -> dict[str, np.ndarray]:
    """Splits of KITTI flow GT: all = flow_occ valid, noc = flow_noc valid, occ = all and not noc."""
    v_all = _np(valid_occ, bool)
    if valid_noc is None:
        return {"all": v_all}
    v_noc = _np(valid_noc, bool)
    return {"noc": v_noc, "occ": v_all & ~v_noc, "all": v_all}


def sintel_flow_masks(occlusion: ArrayLike, invalid: ArrayLike | None = None) -> dict[str, np.ndarray]:
    """Splits of Sintel: all = every pixel (minus `invalid` if given), noc = not occluded, occ = occluded.

    occlusion / invalid: (H, W), nonzero = occluded / invalid (the 0/255 PNGs of the dataset).
    """
    occ = _np(occlusion) > 0
    keep = np.ones_like(occ) if invalid is None else ~(_np(invalid) > 0)
    return {"all": keep, "noc": keep & ~occ, "occ": keep & occ}
