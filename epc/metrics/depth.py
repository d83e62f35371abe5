"""Depth metrics: the KITTI Eigen protocol (SfMLearner / monodepth2) and Make3D C1.

Depths are metres, disparities pixels, masks boolean (H, W); inputs numpy arrays or torch tensors,
results dicts of python floats (docs/evaluation.md).

>>> import numpy as np
>>> gt = np.full((4, 4), 10.0)
>>> round(depth_errors(gt, gt * 1.1)["abs_rel"], 6)
0.1
"""
from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike

from .common import _np, _same_shape

# KITTI Eigen split (SfMLearner / monodepth2).
MIN_DEPTH = 1e-3
MAX_DEPTH = 80.0
# Garg crop as fractions of the GT size: rows [top, bottom), cols [left, right) (monodepth2
# evaluate_depth.py; the bounds are truncated to int after multiplying by H or W).
GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)
DEPTH_THRESHOLDS = (1.25, 1.25 ** 2, 1.25 ** 3)
# Stereo baseline of the KITTI colour cameras (P_rect_02 / P_rect_03), metres.
KITTI_BASELINE = 0.54

# Make3D C1 protocol: depth cap, image 2:1 centre crop (rows of a 2272 x 1704 image) and the rows of
# the 55 x 305 laser grid covering the same band.
MAKE3D_MAX_DEPTH = 70.0
MAKE3D_IMAGE_SIZE = (2272, 1704)
MAKE3D_IMAGE_CROP_ROWS = ((2272 - 852) // 2, (2272 + 852) // 2)
MAKE3D_GRID_SIZE = (55, 305)
MAKE3D_GRID_CROP_ROWS = (17, 38)


def depth_errors(gt: ArrayLike, pred: ArrayLike) -> dict[str, float]:
    """The seven standard depth metrics over the pixels where gt > 0 (no scaling or cropping here).

    gt, pred: (H, W) (any equal shape), metres; pred must be > 0 where gt > 0.
    Returns abs_rel = mean(|gt - p| / gt), sq_rel = mean((gt - p)^2 / gt), rmse, rmse_log (natural
    log), a1 / a2 / a3 = fraction with max(gt / p, p / gt) < 1.25, 1.25^2, 1.25^3 (docs/evaluation.md,
    monodepth2 compute_errors).

    >>> import numpy as np
    >>> e = depth_errors(np.array([1.0, 2.0, 0.0]), np.array([1.0, 2.0, 5.0]))
    >>> e["abs_rel"], e["a1"]
    (0.0, 1.0)
    """
    gt, pred = _np(gt), _np(pred)
    _same_shape(gt, pred, ("gt", "pred"))
    m = gt > 0
    if not m.any():
        raise ValueError("depth_errors: no pixel with gt > 0")
    g, p = gt[m], pred[m]
    if not (p > 0).all():
        raise ValueError("depth_errors: pred must be > 0 where gt > 0 (clamp it first)")
    thresh = np.maximum(g / p, p / g)
    out = {}
    out["abs_rel"] = float(np.mean(np.abs(g - p) / g))
    out["sq_rel"] = float(np.mean((g - p) ** 2 / g))
    out["rmse"] = float(np.sqrt(np.mean((g - p) ** 2)))
    out["rmse_log"] = float(np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)))
    for name, t in zip(("a1", "a2", "a3"), DEPTH_THRESHOLDS):
        out[name] = float(np.mean(thresh < t))
    return out


def garg_crop_mask(height: int, width: int) -> np.ndarray:
    """(H, W) bool mask of the Garg crop: rows [0.40810811 H, 0.99189189 H), cols [0.03594771 W, 0.96405229 W)."""
    top, bottom, left, right = (int(f * s) for f, s in zip(GARG_CROP, (height, height, width, width)))
    m = np.zeros((height, width), dtype=bool)
    m[top:bottom, left:right] = True
    return m


def resize_depth(pred: ArrayLike, size: tuple[int, int], mode: str = "depth") -> np.ndarray:
    """Bilinear resize of a (h, w) depth map to size = (H, W).

    mode "depth" resizes depth (SfMLearner, docs/evaluation.md); "disparity" resizes 1 / depth and inverts
    back (monodepth2's variant). cv2 INTER_LINEAR = half-pixel bilinear (torch align_corners=False).
    """
    import cv2

    p = _np(pred)
    if p.ndim != 2:
        raise ValueError(f"pred: expected a (h, w) depth map, got {p.shape}")
    H, W = size
    if p.shape == (H, W):
        return p
    p = p.astype(np.float32)  # cv2 resizes float32
    if mode == "depth":
        return cv2.resize(p, (W, H), interpolation=cv2.INTER_LINEAR).astype(np.float64)
    if mode == "disparity":
        d = cv2.resize(1.0 / np.maximum(p, 1e-12), (W, H), interpolation=cv2.INTER_LINEAR)
        return 1.0 / np.maximum(d.astype(np.float64), 1e-12)
    raise ValueError(f"resize mode must be 'depth' or 'disparity', got {mode!r}")


def eval_depth_kitti(gt_depth: ArrayLike, pred_depth: ArrayLike, median_scaling: bool = True,
                     cap: float = MAX_DEPTH, garg_crop: bool = True, resize: str = "depth") -> dict[str, float]:
    """KITTI Eigen protocol for one image (docs/evaluation.md "Depth").

    gt_depth: (H, W) metres, 0 = no measurement (projected velodyne). pred_depth: (h, w) metres (or the
    network's unit when median_scaling). The prediction is resized bilinearly to (H, W) (`resize`, see
    resize_depth), evaluated where MIN_DEPTH < gt < cap inside the Garg crop; mono (median_scaling=True)
    multiplies it by median(gt) / median(pred) over those pixels; it is then clamped to [MIN_DEPTH, cap].
    Returns depth_errors' seven metrics plus scale (the median ratio, 1.0 without scaling) and n_pixels.
    """
    gt = _np(gt_depth)
    if gt.ndim != 2:
        raise ValueError(f"gt_depth: expected (H, W), got {gt.shape}")
    pred = resize_depth(pred_depth, gt.shape, resize)
    mask = (gt > MIN_DEPTH) & (gt < cap)
    if garg_crop:
        mask &= garg_crop_mask(*gt.shape)
    if not mask.any():
        raise ValueError("eval_depth_kitti: no GT pixel inside the mask")
    g, p = gt[mask], pred[mask]
    scale = 1.0
    if median_scaling:
        scale = float(np.median(g) / np.median(p))
        p = p * scale
    p = np.clip(p, MIN_DEPTH, cap)
    out = depth_errors(g, p)
    out["scale"] = scale
    out["n_pixels"] = float(mask.sum())
    return out


class MeanAccumulator:
    """Per-image metrics dicts -> their mean over images (the depth protocols' aggregation).

    `n_pixels` is summed, not averaged; `scale` also gets its std (monodepth2 prints both).
    """

    def __init__(self) -> None:
        self.rows = []

    def add(self, metrics: Mapping[str, float]) -> Mapping[str, float]:
        self.rows.append(dict(metrics))
        return metrics

    def result(self) -> dict[str, float]:
        if not self.rows:
            raise ValueError("no image was evaluated")
        out = {}
        for k in self.rows[0]:
            v = np.array([r[k] for r in self.rows], dtype=np.float64)
            if k == "n_pixels":
                out[k] = float(v.sum())
            else:
                out[k] = float(v.mean())
                if k == "scale":
                    out["scale_std"] = float(v.std())
        out["n_images"] = float(len(self.rows))
        return out


def disparity_to_depth(disp: ArrayLike, focal: float, baseline: float = KITTI_BASELINE) -> np.ndarray:
    """Depth (m) = baseline * focal / disparity (px); 0 where disp <= 0.

    For a network's width-normalised disparity pass disp * W (docs/evaluation.md "Stereo").
    """
    d = _np(disp)
    out = np.zeros_like(d)
    ok = d > 0
    out[ok] = baseline * focal / d[ok]
    return out


def depth_to_disparity(depth: ArrayLike, focal: float, baseline: float = KITTI_BASELINE) -> np.ndarray:
    """Disparity (px) = focal * baseline / depth (m); 0 where depth <= 0."""
    return disparity_to_depth(depth, focal, baseline)  # the same formula both ways


def make3d_crop_image(image: np.ndarray) -> np.ndarray:
    """2:1 centre crop of a Make3D image (H = 2272 rows): rows 710 .. 1562, all columns."""
    a = image
    r0, r1 = (int(round(f * a.shape[0] / MAKE3D_IMAGE_SIZE[0])) for f in MAKE3D_IMAGE_CROP_ROWS)
    return a[r0:r1]


def eval_depth_make3d(gt_grid: ArrayLike, pred_depth: ArrayLike, pred_is_cropped: bool = True) -> dict[str, float]:
    """Make3D C1 protocol for one image (docs/evaluation.md "Make3D").

    gt_grid: (55, 305) laser depth grid, metres. pred_depth: (h, w) metres, predicted on the 2:1 centre
    crop of the image (pred_is_cropped=True) or on the full image (it is then cropped by the same row
    fractions). The GT is cropped to grid rows 17..38, the prediction resized bilinearly to that band,
    evaluated where 0 < gt < 70 m after per-image median scaling (no clamp). Returns abs_rel, sq_rel,
    rmse, rmse_log (natural log), scale, n_pixels.
    """
    gt = _np(gt_grid)
    if gt.shape != MAKE3D_GRID_SIZE:
        raise ValueError(f"gt_grid: expected the Make3D grid {MAKE3D_GRID_SIZE}, got {gt.shape}")
    gt = gt[MAKE3D_GRID_CROP_ROWS[0]:MAKE3D_GRID_CROP_ROWS[1]]
    pred = _np(pred_depth)
    if not pred_is_cropped:
        pred = make3d_crop_image(pred)
    pred = resize_depth(pred, gt.shape, "depth")
    mask = (gt > 0) & (gt < MAKE3D_MAX_DEPTH)
    if not mask.any():
        raise ValueError("eval_depth_make3d: no GT pixel below 70 m")
    g, p = gt[mask], pred[mask]
    scale = float(np.median(g) / np.median(p))
    e = depth_errors(g, p * scale)
    return {k: e[k] for k in ("abs_rel", "sq_rel", "rmse", "rmse_log")} | {
        "scale": scale, "n_pixels": float(mask.sum())}
