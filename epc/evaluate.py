"""Evaluation metrics and benchmark protocols: depth, optical flow, scene flow, odometry, segmentation.

Every protocol lives here once; the command line (`python -m epc.eval`) and training-time validation
both call these functions. The protocols follow /work/shared/docs/evaluation.md, which names the public
code each one reproduces (SfMLearner / monodepth2 for depth and the 5-frame ATE, the KITTI 2015
devkit for flow and scene flow, the KITTI odometry devkit and kitti-odom-eval for odometry).

Conventions
-----------
* Inputs are numpy arrays or torch tensors (any float dtype, any device); metrics are computed in
  float64 numpy and returned as dicts of python floats.
* Flow fields are (H, W, 2) with [..., 0] = u (x, pixels) and [..., 1] = v (y, pixels), the layout
  the file readers return. Channel-first (2, H, W) input, as the networks emit it, is accepted and
  transposed when the layout is unambiguous (first axis 2, last axis not 2); anything else raises.
* Depths are metres, disparities pixels, masks boolean (H, W).
* Poses are (N, 4, 4) camera-to-world matrices (KITTI pose files: T_w_ci, frame 0 = identity).

>>> import numpy as np
>>> gt = np.full((4, 4), 10.0)
>>> round(depth_errors(gt, gt * 1.1)["abs_rel"], 6)
0.1
"""
import math

import numpy as np

# ----------------------------------------------------------------------------------------------------
# Constants of the protocols (evaluation.md).
# ----------------------------------------------------------------------------------------------------

# Depth, KITTI Eigen split (SfMLearner / monodepth2).
MIN_DEPTH = 1e-3
MAX_DEPTH = 80.0
# Garg crop as fractions of the GT size: rows [top, bottom), cols [left, right) (monodepth2
# evaluate_depth.py; the bounds are truncated to int after multiplying by H or W).
GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)
DEPTH_THRESHOLDS = (1.25, 1.25 ** 2, 1.25 ** 3)
# Stereo baseline of the KITTI colour cameras (P_rect_02 / P_rect_03), metres.
KITTI_BASELINE = 0.54

# KITTI 2015 outliers (devkit tau = [3, 0.05]): error > 3 px AND error > 5 % of the GT magnitude.
KITTI_OUTLIER_ABS = 3.0
KITTI_OUTLIER_REL = 0.05
# KITTI 2012 flow outliers: error > 3 px, no relative rule.
KITTI2012_OUTLIER_REL = 0.0

# Odometry (KITTI odometry devkit, kitti-odom-eval): segment lengths (m) and the first-frame step.
ODOM_SEGMENT_LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)
ODOM_STEP_FRAMES = 10
# SfMLearner's snippet length for the ATE of the EPC++ table.
ATE_SNIPPET_LEN = 5
# Alignments offered by kitti-odom-eval (eval_odom.py --align).
ALIGNMENTS = ("scale", "scale_7dof", "6dof", "7dof")

# Make3D C1 protocol: depth cap, image 2:1 centre crop (rows of a 2272 x 1704 image) and the rows of
# the 55 x 305 laser grid covering the same band.
MAKE3D_MAX_DEPTH = 70.0
MAKE3D_IMAGE_SIZE = (2272, 1704)
MAKE3D_IMAGE_CROP_ROWS = ((2272 - 852) // 2, (2272 + 852) // 2)
MAKE3D_GRID_SIZE = (55, 305)
MAKE3D_GRID_CROP_ROWS = (17, 38)


# ----------------------------------------------------------------------------------------------------
# Input handling: one checked helper each, reused everywhere.
# ----------------------------------------------------------------------------------------------------

def _np(x, dtype=np.float64):
    """numpy copy-free view (or conversion) of a numpy array / torch tensor as `dtype`."""
    if hasattr(x, "detach"):  # torch.Tensor, without importing torch here
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def _mask(x, shape, name):
    m = _np(x, dtype=bool)
    if m.shape != tuple(shape):
        raise ValueError(f"{name}: expected a boolean mask of shape {tuple(shape)}, got {m.shape}")
    return m


def as_flow_hw2(flow, name="flow"):
    """Flow as float64 (H, W, 2); accepts (2, H, W) when unambiguous (see the module docstring)."""
    f = _np(flow)
    if f.ndim == 3 and f.shape[-1] == 2:
        return f
    if f.ndim == 3 and f.shape[0] == 2:
        return np.moveaxis(f, 0, -1)
    raise ValueError(f"{name}: expected flow of shape (H, W, 2) (or (2, H, W)), got {f.shape}")


def _same_shape(a, b, names):
    if a.shape != b.shape:
        raise ValueError(f"{names[0]} has shape {a.shape} but {names[1]} has shape {b.shape}")


# ----------------------------------------------------------------------------------------------------
# Depth.
# ----------------------------------------------------------------------------------------------------

def depth_errors(gt, pred):
    """The seven standard depth metrics over the pixels where gt > 0 (no scaling or cropping here).

    gt, pred: (H, W) (any equal shape), metres; pred must be > 0 where gt > 0.
    Returns abs_rel = mean(|gt - p| / gt), sq_rel = mean((gt - p)^2 / gt), rmse, rmse_log (natural
    log), a1 / a2 / a3 = fraction with max(gt / p, p / gt) < 1.25, 1.25^2, 1.25^3 (evaluation.md,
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


def garg_crop_mask(height, width):
    """(H, W) bool mask of the Garg crop: rows [0.40810811 H, 0.99189189 H), cols [0.03594771 W, 0.96405229 W)."""
    top, bottom, left, right = (int(f * s) for f, s in zip(GARG_CROP, (height, height, width, width)))
    m = np.zeros((height, width), dtype=bool)
    m[top:bottom, left:right] = True
    return m


def resize_depth(pred, size, mode="depth"):
    """Bilinear resize of a (h, w) depth map to size = (H, W).

    mode "depth" resizes depth (SfMLearner, evaluation.md); "disparity" resizes 1 / depth and inverts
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


def eval_depth_kitti(gt_depth, pred_depth, median_scaling=True, cap=MAX_DEPTH, garg_crop=True, resize="depth"):
    """KITTI Eigen protocol for one image (evaluation.md "Depth").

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

    def __init__(self):
        self.rows = []

    def add(self, metrics):
        self.rows.append(dict(metrics))
        return metrics

    def result(self):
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


def disparity_to_depth(disp, focal, baseline=KITTI_BASELINE):
    """Depth (m) = baseline * focal / disparity (px); 0 where disp <= 0.

    For a network's width-normalised disparity pass disp * W (evaluation.md "Stereo").
    """
    d = _np(disp)
    out = np.zeros_like(d)
    ok = d > 0
    out[ok] = baseline * focal / d[ok]
    return out


def depth_to_disparity(depth, focal, baseline=KITTI_BASELINE):
    """Disparity (px) = focal * baseline / depth (m); 0 where depth <= 0."""
    return disparity_to_depth(depth, focal, baseline)  # the same formula both ways


def make3d_crop_image(image):
    """2:1 centre crop of a Make3D image (H = 2272 rows): rows 710 .. 1562, all columns."""
    a = image
    r0, r1 = (int(round(f * a.shape[0] / MAKE3D_IMAGE_SIZE[0])) for f in MAKE3D_IMAGE_CROP_ROWS)
    return a[r0:r1]


def eval_depth_make3d(gt_grid, pred_depth, pred_is_cropped=True):
    """Make3D C1 protocol for one image (evaluation.md "Make3D").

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


# ----------------------------------------------------------------------------------------------------
# Optical flow.
# ----------------------------------------------------------------------------------------------------

def flow_errors(gt, valid, pred, abs_thresh=KITTI_OUTLIER_ABS, rel_thresh=KITTI_OUTLIER_REL):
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


def upsample_flow(flow, size):
    """Bilinear resize of flow to size = (H, W), scaling u by W / w and v by H / h (evaluation.md).

    numpy (h, w, 2) -> numpy (H, W, 2) (cv2 INTER_LINEAR); torch (2, h, w) or (B, 2, h, w) -> torch of
    the same layout (F.interpolate, align_corners=False: the same half-pixel sampling).
    """
    H, W = size
    if hasattr(flow, "detach"):
        from .models import upsample_flow as upsample_flow_torch  # the one torch implementation

        x = flow[None] if flow.dim() == 3 else flow
        if x.dim() != 4 or x.shape[1] != 2:
            raise ValueError(f"flow: expected a torch (2, h, w) or (B, 2, h, w) tensor, got {tuple(flow.shape)}")
        y = upsample_flow_torch(x, (H, W))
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

    def __init__(self, fl_mode="pooled", epe_mode="per_image", abs_thresh=KITTI_OUTLIER_ABS,
                 rel_thresh=KITTI_OUTLIER_REL):
        for name, mode in (("fl_mode", fl_mode), ("epe_mode", epe_mode)):
            if mode not in ("pooled", "per_image"):
                raise ValueError(f"{name} must be 'pooled' or 'per_image', got {mode!r}")
        self.fl_mode, self.epe_mode = fl_mode, epe_mode
        self.abs_thresh, self.rel_thresh = abs_thresh, rel_thresh
        self.sums = {}       # key -> [epe_sum, n, n_outliers]
        self.per_image = {}  # key -> list of (epe, fl)
        self.n_images = 0

    def add(self, pred, gt, masks, obj_map=None):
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

    def result(self):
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

    def protocol(self):
        """Strings naming the variant that ran (for printing / JSON)."""
        return {"fl": f"{self.fl_mode} (fl_*_pooled = KITTI devkit: outliers summed over images / valid "
                      "pixels summed; fl_*_per_image = per-image fraction averaged over images)",
                "epe": f"{self.epe_mode} (epe_*_pooled = mean over all pixels of all images; "
                       "epe_*_per_image = per-image mean averaged over images)",
                "outlier": f"EPE > {self.abs_thresh} px and EPE > {self.rel_thresh} * |gt|"}


def kitti_flow_accumulator(benchmark="kitti2015", fl_mode=None):
    """FlowAccumulator set up for KITTI: 2015 -> 3 px & 5 % outliers, pooled Fl (devkit) by default;
    2012 -> 3 px outliers, per-image averaged (evaluation.md). EPE: per-image average."""
    if benchmark == "kitti2015":
        return FlowAccumulator(fl_mode or "pooled", "per_image", KITTI_OUTLIER_ABS, KITTI_OUTLIER_REL)
    if benchmark == "kitti2012":
        return FlowAccumulator(fl_mode or "per_image", "per_image", KITTI_OUTLIER_ABS, KITTI2012_OUTLIER_REL)
    raise ValueError(f"benchmark must be 'kitti2015' or 'kitti2012', got {benchmark!r}")


def kitti_flow_masks(valid_occ, valid_noc=None):
    """Splits of KITTI flow GT: all = flow_occ valid, noc = flow_noc valid, occ = all and not noc."""
    v_all = _np(valid_occ, bool)
    if valid_noc is None:
        return {"all": v_all}
    v_noc = _np(valid_noc, bool)
    return {"noc": v_noc, "occ": v_all & ~v_noc, "all": v_all}


def sintel_flow_masks(occlusion, invalid=None):
    """Splits of Sintel: all = every pixel (minus `invalid` if given), noc = not occluded, occ = occluded.

    occlusion / invalid: (H, W), nonzero = occluded / invalid (the 0/255 PNGs of the dataset).
    """
    occ = _np(occlusion) > 0
    keep = np.ones_like(occ) if invalid is None else ~(_np(invalid) > 0)
    return {"all": keep, "noc": keep & ~occ, "occ": keep & occ}


# ----------------------------------------------------------------------------------------------------
# Disparity and scene flow (KITTI 2015).
# ----------------------------------------------------------------------------------------------------

def disparity_errors(gt, pred, valid=None, abs_thresh=KITTI_OUTLIER_ABS, rel_thresh=KITTI_OUTLIER_REL):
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


def sceneflow_outliers(disp0_gt, disp1_gt, flow_gt, flow_valid, disp0, disp1, flow, obj_map=None):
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

    def __init__(self):
        self.counts = {}
        self.n_images = 0

    def add(self, *args, **kwargs):
        c = sceneflow_outliers(*args, **kwargs)
        for k, v in c.items():
            self.counts[k] = self.counts.get(k, 0.0) + v
        self.n_images += 1
        return c

    def result(self):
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


def mono_sceneflow_disparities(depth0, depth1, disp0_gt, focal, baseline=KITTI_BASELINE):
    """Monocular depths -> disparities for D1 / D2 (our documented choice; evaluation.md "Scene flow").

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


# ----------------------------------------------------------------------------------------------------
# Odometry.
# ----------------------------------------------------------------------------------------------------

def _poses(x, name):
    p = _np(x)
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f"{name}: expected (N, 4, 4) poses, got {p.shape}")
    return p


def ate_5frame(gt_xyz, pred_xyz):
    """SfMLearner's snippet ATE (kitti_eval/pose_evaluation_utils.py compute_ate), one snippet.

    gt_xyz, pred_xyz: (N, 3) positions (m) of the snippet's frames, both in the first frame's
    coordinates. The prediction is shifted so that the first positions agree, scaled by
    s = sum(gt * pred) / sum(pred^2), and ate = sqrt(sum((s * pred - gt)^2)) / N (not an RMSE).
    """
    g, p = _np(gt_xyz), _np(pred_xyz)
    _same_shape(g, p, ("gt_xyz", "pred_xyz"))
    if g.ndim != 2 or g.shape[1] != 3:
        raise ValueError(f"gt_xyz: expected (N, 3) positions, got {g.shape}")
    p = p + (g[0] - p[0])[None]
    denom = np.sum(p ** 2)
    scale = np.sum(g * p) / denom if denom > 0 else 0.0
    return {"ate": float(np.sqrt(np.sum((p * scale - g) ** 2)) / g.shape[0])}


def ate_5frame_sequence(gt_poses, est_poses, snippet_len=ATE_SNIPPET_LEN):
    """Mean and std of ate_5frame over every snippet of `snippet_len` consecutive frames of a sequence.

    gt_poses: (N, 4, 4) camera-to-world. est_poses: either (N, 4, 4) (a full trajectory, e.g. chained
    network poses) or (N - snippet_len + 1, snippet_len, 4, 4) (one network output per snippet, each in
    any frame). Each snippet is re-expressed in its first frame (inv(P_i) P_{i+k}, as SfMLearner's
    generate_pose_snippets.py / dump_pose_seq_TUM do) before ate_5frame. Snippet i starts at frame i
    (SfMLearner's snippet centred on target frame i + 2). Returns ate_mean, ate_std (numpy std,
    ddof=0), n_snippets.
    """
    g = _poses(gt_poses, "gt_poses")
    e = _np(est_poses)
    S = g.shape[0] - snippet_len + 1
    if S < 1:
        raise ValueError(f"need at least {snippet_len} GT poses, got {g.shape[0]}")
    if e.ndim == 3:
        e = _poses(e, "est_poses")
        _same_shape(g, e, ("gt_poses", "est_poses"))
        e = np.stack([e[i:i + snippet_len] for i in range(S)])
    elif e.shape != (S, snippet_len, 4, 4):
        raise ValueError(f"est_poses: expected ({g.shape[0]}, 4, 4) or ({S}, {snippet_len}, 4, 4), got {e.shape}")
    ates = []
    for i in range(S):
        gs = np.linalg.inv(g[i])[None] @ g[i:i + snippet_len]
        es = np.linalg.inv(e[i, 0])[None] @ e[i]
        ates.append(ate_5frame(gs[:, :3, 3], es[:, :3, 3])["ate"])
    a = np.array(ates)
    return {"ate_mean": float(a.mean()), "ate_std": float(a.std()), "n_snippets": float(S)}


def trajectory_distances(poses):
    """(N,) cumulative path length (m) along the positions of (N, 4, 4) poses (devkit)."""
    t = _poses(poses, "poses")[:, :3, 3]
    return np.concatenate([[0.0], np.cumsum(np.sqrt(((t[1:] - t[:-1]) ** 2).sum(-1)))])


def kitti_odometry_errors(gt_poses, est_poses, frame_ids=None, lengths=ODOM_SEGMENT_LENGTHS,
                          step=ODOM_STEP_FRAMES):
    """KITTI odometry devkit t_err (%) and r_err (deg / 100 m), no alignment.

    gt_poses: (N, 4, 4) camera-to-world GT of the whole sequence. est_poses: (M, 4, 4) estimates of the
    GT frames frame_ids (M ints; default 0..N-1 with M = N). For every first frame f = 0, step, 2 step,
    ... and every length L, the last frame l is the first with path length (from the GT) > dist[f] + L;
    segments whose f or l has no estimate are skipped. E = inv(inv(P_est[f]) P_est[l]) inv(P_gt[f])
    P_gt[l]; r = arccos(clip((trace(R_E) - 1) / 2, -1, 1)), t = ||t_E||, each divided by L; t_err and
    r_err average over all segments (devkit evaluate_odometry.cpp, kitti-odom-eval). Returns t_err,
    r_err, n_segments.
    """
    g = _poses(gt_poses, "gt_poses")
    e = _poses(est_poses, "est_poses")
    N = g.shape[0]
    ids = np.arange(N) if frame_ids is None else np.asarray(frame_ids, dtype=np.int64)
    if ids.shape != (e.shape[0],):
        raise ValueError(f"frame_ids: expected {e.shape[0]} frame indices (one per estimate), got {ids.shape}")
    if ids.size and (ids.min() < 0 or ids.max() >= N):
        raise ValueError(f"frame_ids must lie in [0, {N}), got [{ids.min()}, {ids.max()}]")
    est = {int(i): e[k] for k, i in enumerate(ids)}
    dist = trajectory_distances(g)
    r_errs, t_errs = [], []
    for f in range(0, N, step):
        if f not in est:
            continue
        for L in lengths:
            later = np.nonzero(dist[f:] > dist[f] + L)[0]
            if not later.size:
                continue
            last = f + int(later[0])
            if last not in est:
                continue
            d_gt = np.linalg.inv(g[f]) @ g[last]
            d_est = np.linalg.inv(est[f]) @ est[last]
            E = np.linalg.inv(d_est) @ d_gt
            c = 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)
            r_errs.append(np.arccos(max(min(c, 1.0), -1.0)) / L)
            t_errs.append(np.sqrt((E[:3, 3] ** 2).sum()) / L)
    if not t_errs:
        return {"t_err": math.nan, "r_err": math.nan, "n_segments": 0.0}
    return {"t_err": float(np.mean(t_errs) * 100), "r_err": float(np.mean(r_errs) / np.pi * 180 * 100),
            "n_segments": float(len(t_errs))}


def umeyama_alignment(x, y, with_scale=False):
    """Least-squares Sim(3) / SE(3) (R, t, c) minimising ||y - (c R x + t)|| (Umeyama, PAMI 1991).

    x, y: (3, n) corresponding points (x = estimate, y = reference). Returns R (3, 3), t (3,), c
    (1.0 unless with_scale). Follows kitti-odom-eval's umeyama_alignment.
    """
    x, y = _np(x), _np(y)
    _same_shape(x, y, ("x", "y"))
    m, n = x.shape
    mx, my = x.mean(1), y.mean(1)
    sigma_x = ((x - mx[:, None]) ** 2).sum() / n
    cov = (y - my[:, None]) @ (x - mx[:, None]).T / n
    u, d, vt = np.linalg.svd(cov)
    s = np.eye(m)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[m - 1, m - 1] = -1
    R = u @ s @ vt
    c = float(np.trace(np.diag(d) @ s) / sigma_x) if with_scale else 1.0
    t = my - c * R @ mx
    return R, t, c


def align_trajectory(gt_poses, est_poses, mode):
    """kitti-odom-eval's optional alignment of estimated poses to corresponding GT poses.

    gt_poses, est_poses: (M, 4, 4), row k of each = the same frame. mode:
      "scale": translations *= sum(gt_xyz * est_xyz) / sum(est_xyz^2);
      "scale_7dof": translations *= the Umeyama Sim(3) scale (rotation and shift not applied);
      "7dof": Sim(3) Umeyama (scale the translations, then left-multiply by [R | t]);
      "6dof": SE(3) Umeyama (no scale).
    Returns (aligned (M, 4, 4), {"scale": c}). The toolbox first re-expresses both trajectories in their
    first estimated frame: see odometry_toolbox_eval.
    """
    g, e = _poses(gt_poses, "gt_poses"), _poses(est_poses, "est_poses").copy()
    _same_shape(g, e, ("gt_poses", "est_poses"))
    if mode not in ALIGNMENTS:
        raise ValueError(f"alignment must be one of {ALIGNMENTS}, got {mode!r}")
    xg, xe = g[:, :3, 3], e[:, :3, 3]
    if mode == "scale":
        c = float(np.sum(xe * xg) / np.sum(xe ** 2))
        e[:, :3, 3] *= c
        return e, {"scale": c}
    R, t, c = umeyama_alignment(xe.T, xg.T, with_scale=mode != "6dof")
    e[:, :3, 3] *= c
    if mode in ("7dof", "6dof"):
        A = np.eye(4)
        A[:3, :3], A[:3, 3] = R, t
        e = A[None] @ e
    return e, {"scale": c}


def trajectory_ate(gt_poses, est_poses):
    """RMSE (m) of the position errors over corresponding (M, 4, 4) poses (kitti-odom-eval compute_ATE;
    not SfMLearner's snippet ATE)."""
    g, e = _poses(gt_poses, "gt_poses"), _poses(est_poses, "est_poses")
    _same_shape(g, e, ("gt_poses", "est_poses"))
    return {"ate_rmse": float(np.sqrt(np.mean(((g[:, :3, 3] - e[:, :3, 3]) ** 2).sum(-1))))}


def relative_pose_errors(gt_poses, est_poses):
    """Mean translation (m) and rotation (deg) error of consecutive relative poses (kitti-odom-eval
    compute_RPE): err_k = inv(inv(G_k) G_k+1) inv(E_k) E_k+1 over corresponding (M, 4, 4) poses."""
    g, e = _poses(gt_poses, "gt_poses"), _poses(est_poses, "est_poses")
    _same_shape(g, e, ("gt_poses", "est_poses"))
    rel_g = np.linalg.inv(g[:-1]) @ g[1:]
    rel_e = np.linalg.inv(e[:-1]) @ e[1:]
    err = np.linalg.inv(rel_g) @ rel_e
    t = np.sqrt((err[:, :3, 3] ** 2).sum(-1))
    c = 0.5 * (np.trace(err[:, :3, :3], axis1=1, axis2=2) - 1.0)
    r = np.arccos(np.clip(c, -1.0, 1.0))
    return {"rpe_trans": float(t.mean()), "rpe_rot": float(np.degrees(r.mean()))}


def odometry_toolbox_eval(gt_poses, est_poses, frame_ids=None, align=None):
    """One sequence through kitti-odom-eval's eval_odom.py pipeline (its printed numbers).

    gt_poses: (N, 4, 4) whole-sequence GT; est_poses (M, 4, 4) for GT frames frame_ids (default 0..N-1;
    must be consecutive for the RPE). Steps: both trajectories re-expressed in the first estimated frame
    (inv(P[ids[0]]) P), optional align_trajectory (align None = the KITTI devkit, no alignment), then
    kitti_odometry_errors, trajectory_ate and relative_pose_errors. Returns t_err (%), r_err
    (deg / 100 m), ate_rmse (m), rpe_trans (m), rpe_rot (deg), scale, n_segments.
    Path lengths come from the raw GT (the devkit's rule); the toolbox's own differ only for estimates
    with gaps.
    """
    g = _poses(gt_poses, "gt_poses")
    e = _poses(est_poses, "est_poses")
    ids = np.arange(g.shape[0]) if frame_ids is None else np.asarray(frame_ids, dtype=np.int64)
    if ids.shape != (e.shape[0],):
        raise ValueError(f"frame_ids: expected {e.shape[0]} frame indices, got {ids.shape}")
    order = np.argsort(ids, kind="stable")
    ids, e = ids[order], e[order]
    gs = np.linalg.inv(g[ids[0]])[None] @ g[ids]
    es = np.linalg.inv(e[0])[None] @ e
    scale = 1.0
    if align is not None and align != "none":
        es, info = align_trajectory(gs, es, align)
        scale = info["scale"]
    g_full = g.copy()
    g_full[ids] = gs  # only a left-multiplication: segment errors are unchanged by it
    out = kitti_odometry_errors(g_full, es, ids)
    out.update(trajectory_ate(gs, es))
    if len(ids) > 1 and not np.all(np.diff(ids) == 1):
        raise ValueError("odometry_toolbox_eval: the RPE needs estimates of consecutive frames")
    out.update(relative_pose_errors(gs, es) if len(ids) > 1 else {"rpe_trans": math.nan, "rpe_rot": math.nan})
    out["scale"] = scale
    return out


# ----------------------------------------------------------------------------------------------------
# Moving-object segmentation.
# ----------------------------------------------------------------------------------------------------

# ||M_d|| above which the HMP marks a pixel as moving, one per protocol (docs/evaluation.md).
KITTI_MOVING_THRESHOLD = 3.0       # the paper's M_d > 3; depth scaled to metres by disp_occ_0 where it exists
SYNTHETIC_MOVING_THRESHOLD = 0.5   # metres per frame (the synthetic world's cars move 0.2-1.8 m a frame)

class ConfusionMatrix:
    """Confusion matrix accumulated over images; rows = GT class, columns = predicted class.

    Scores (evaluation.md): pixel_acc = trace / total; mean_acc = mean over classes of diag / row sum;
    IoU = diag / (row + col - diag); miou = mean IoU; fwiou = sum(row frequency * IoU). Classes
    absent from both GT and prediction are left out of the means.
    """

    def __init__(self, num_classes=2):
        self.num_classes = num_classes
        self.matrix = np.zeros((num_classes, num_classes), dtype=np.int64)

    def add(self, gt, pred, valid=None):
        """gt, pred: (H, W) integer class maps (or bool masks); valid: optional (H, W) bool."""
        g, p = _np(gt, np.int64), _np(pred, np.int64)
        _same_shape(g, p, ("gt", "pred"))
        if valid is not None:
            v = _mask(valid, g.shape, "valid")
            g, p = g[v], p[v]
        k = self.num_classes
        for name, a in (("gt", g), ("pred", p)):
            if a.size and (a.min() < 0 or a.max() >= k):
                raise ValueError(f"{name}: class ids must lie in [0, {k}), got [{a.min()}, {a.max()}]")
        self.matrix += np.bincount(g.ravel() * k + p.ravel(), minlength=k * k).reshape(k, k)
        return self

    def scores(self):
        m = self.matrix.astype(np.float64)
        total = m.sum()
        if total == 0:
            raise ValueError("empty confusion matrix")
        diag, rows, cols = np.diag(m), m.sum(1), m.sum(0)
        present = (rows + cols) > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            acc = diag / rows
            iou = diag / (rows + cols - diag)
        freq = rows / total
        return {"pixel_acc": float(diag.sum() / total),
                "mean_acc": float(np.mean(acc[rows > 0])),
                "miou": float(np.mean(iou[present])),
                "fwiou": float(np.sum(freq[rows > 0] * iou[rows > 0])),
                "n": float(total)}


def segmentation_scores(gt_mask, pred_mask):
    """Two-class scores of one image: gt_mask, pred_mask (H, W) bool or {0, 1} (obj_map > 0 = moving).

    Returns pixel_acc, mean_acc, miou, fwiou, n (ConfusionMatrix; pool images with it instead).
    """
    g, p = _np(gt_mask) > 0, _np(pred_mask) > 0
    return ConfusionMatrix(2).add(g, p).scores()
