"""Moving-object segmentation metrics (2 classes, pooled confusion matrix; docs/evaluation.md)."""
import numpy as np
from numpy.typing import ArrayLike

from ..config import SEGMENTATION_STATISTIC_NAMES
from .common import _mask, _np, _same_shape

# ||M_d|| above which the HMP marks a pixel as moving, one per protocol (docs/evaluation.md).
KITTI_MOVING_THRESHOLD = 3.0       # the paper's M_d > 3; depth scaled to metres by disp_occ_0 where it exists
SYNTHETIC_MOVING_THRESHOLD = 0.5   # metres per frame (the synthetic world's cars move 0.2-1.8 m a frame)
# What a calibrated moving mask may threshold, per pixel, from the HMP of (t, t+1)
# (epc.protocols.synthetic.motion_statistics computes them), in the configuration's order.
_STATISTIC_DESCRIPTIONS = {
    "motion": "||M_d||, metres per frame (the paper's)",
    "motion_over_depth": "||M_d|| / D_t (scale-free)",
    "flow_residual": "|F - rigid flow| / max(|rigid flow|, 1 px) (2D, relative)",
}
SEGMENTATION_STATISTICS = {name: _STATISTIC_DESCRIPTIONS[name] for name in SEGMENTATION_STATISTIC_NAMES}

class ConfusionMatrix:
    """Confusion matrix accumulated over images; rows = GT class, columns = predicted class.

    Scores (docs/evaluation.md): pixel_acc = trace / total; mean_acc = mean over classes of diag / row sum;
    IoU = diag / (row + col - diag); miou = mean IoU; fwiou = sum(row frequency * IoU); iou_<c> = the
    IoU of class c alone (NaN for a class absent from both GT and prediction). Classes absent from
    both are left out of the means.
    """

    def __init__(self, num_classes: int = 2) -> None:
        self.num_classes = num_classes
        self.matrix = np.zeros((num_classes, num_classes), dtype=np.int64)

    def add(self, gt: ArrayLike, pred: ArrayLike, valid: ArrayLike | None = None) -> "ConfusionMatrix":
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

    def scores(self) -> dict[str, float]:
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
                **{f"iou_{c}": float(iou[c]) for c in range(self.num_classes)},
                "n": float(total)}


def segmentation_scores(gt_mask: ArrayLike, pred_mask: ArrayLike) -> dict[str, float]:
    """Two-class scores of one image: gt_mask, pred_mask (H, W) bool or {0, 1} (obj_map > 0 = moving).

    Returns pixel_acc, mean_acc, miou, fwiou, iou_0 (static), iou_1 (moving), n (ConfusionMatrix;
    pool images with it instead).
    """
    g, p = _np(gt_mask) > 0, _np(pred_mask) > 0
    return ConfusionMatrix(2).add(g, p).scores()
