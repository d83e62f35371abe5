"""Pictures of depth, flow and masks (uint8 RGB arrays), for TensorBoard and epc.predict, and the
learning curves of a training run."""
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np


def colorize_depth(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) uint8 RGB: inverse depth through the magma-like INFERNO map
    (near = bright), normalised by its 95th percentile (or 1 / max_depth)."""
    inv = 1.0 / np.maximum(np.asarray(depth, dtype=np.float64), 1e-6)
    top = np.percentile(inv, 95) if max_depth is None else 1.0 / max_depth
    scaled = np.clip(inv / max(top, 1e-12), 0, 1)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1].copy()


def _color_wheel():
    """The Middlebury flow colour wheel (Baker et al.): 55 hues, RY GY GC CB BM MR."""
    segments = [(15, (255, 0, 0), (255, 255, 0)), (6, (255, 255, 0), (0, 255, 0)), (4, (0, 255, 0), (0, 255, 255)),
                (11, (0, 255, 255), (0, 0, 255)), (13, (0, 0, 255), (255, 0, 255)), (6, (255, 0, 255), (255, 0, 0))]
    wheel = []
    for n, a, b in segments:
        for k in range(n):
            t = k / n
            wheel.append([a[c] + (b[c] - a[c]) * t for c in range(3)])
    return np.array(wheel) / 255.0


WHEEL = _color_wheel()


def flow_to_color(flow: np.ndarray, max_magnitude: float | None = None) -> np.ndarray:
    """(H, W, 2) flow in pixels -> (H, W, 3) uint8 RGB with the Middlebury colour wheel: hue =
    direction, saturation = magnitude / max_magnitude (default: the largest finite magnitude)."""
    flow = np.asarray(flow, dtype=np.float64)
    u, v = flow[..., 0], flow[..., 1]
    bad = ~np.isfinite(u) | ~np.isfinite(v)
    u, v = np.where(bad, 0, u), np.where(bad, 0, v)
    mag = np.sqrt(u ** 2 + v ** 2)
    top = max_magnitude or max(mag.max(), 1e-9)
    mag = np.clip(mag / top, 0, 1)
    angle = np.arctan2(-v, -u) / np.pi                     # [-1, 1]
    pos = (angle + 1) / 2 * (len(WHEEL) - 1)
    k0 = np.floor(pos).astype(int)
    k1 = (k0 + 1) % len(WHEEL)
    f = (pos - k0)[..., None]
    col = (1 - f) * WHEEL[k0] + f * WHEEL[k1]
    col = 1 - mag[..., None] * (1 - col)                   # white at zero flow
    col[bad] = 0
    return (col * 255).round().astype(np.uint8)


def overlay_mask(image: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int] = (255, 40, 40),
                 alpha: float = 0.5) -> np.ndarray:
    """(H, W, 3) uint8 image with a soft (H, W) mask in [0, 1] blended in `colour`."""
    image = np.asarray(image, dtype=np.float64)
    m = np.clip(np.asarray(mask, dtype=np.float64), 0, 1)[..., None] * alpha
    return (image * (1 - m) + np.array(colour) * m).round().astype(np.uint8)


# The panels of the learning-curve picture: (title, ((task, metric, legend label), ...)).
CURVE_PANELS = (
    ("depth abs_rel (lower is better)", (("depth", "abs_rel", "abs_rel"),)),
    ("flow EPE, px (lower is better)", (("flow", "epe_all", "all"), ("flow", "epe_noc", "noc"),
                                        ("flow", "epe_occ", "occ"))),
    ("flow EPE on the visible moving pixels, px", (("flow", "epe_moving", "flow"),
                                                   ("rigid_flow", "epe_moving", "rigid flow of depth + pose"))),
    ("odometry 5-frame ATE, m (lower is better)", (("odometry", "ate_mean", "ATE"),)),
    ("segmentation IoU (higher is better)", (("segmentation", "miou", "mIoU"),
                                             ("segmentation", "iou_moving", "IoU moving"),
                                             ("segmentation_calibrated", "miou", "mIoU, validated threshold"))),
)
CURVE_COLOURS = ((31, 119, 180), (214, 39, 40), (44, 160, 44))   # RGB, one per line of a panel
_TEXT, _AXIS, _STAGE, _GRID = (40, 40, 40), (90, 90, 90), (150, 150, 150), (232, 232, 232)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
# Margins of a panel's plot area inside its cell: left (y labels), right, top (title, legend), bottom (x labels).
_MARGINS = (64, 16, 30, 34)


def plot_curves(curve: Sequence[Mapping[str, Any]], baselines: Mapping[str, Mapping[str, float]] | None,
                boundaries: Sequence[tuple[int, str]], size: tuple[int, int] = (960, 1280),
                panels: Sequence[tuple[str, Sequence[tuple[str, str, str]]]] = CURVE_PANELS) -> np.ndarray:
    """Held-out metrics against the global step, (H, W, 3) uint8 RGB of `size` = (H, W).

    curve: points {"stage", "step" (global), "metrics": {task: {metric: value}}} (epc.train's
    eval.json layout); baselines: {task: {metric: value}}, drawn as dashed horizontal lines in
    the colour of their metric; boundaries: (global step at which a stage ends, its name), drawn
    as grey vertical lines labelled with the name. Two panels a row; non-finite values are left
    out. The step axis begins at the start of the stage of the first point (the last boundary
    at or before it), so a long stage with its only point at its end takes no width."""
    height, width = size
    image = np.full((height, width, 3), 255, np.uint8)
    banner = 24
    cv2.putText(image, "held-out synthetic worlds: solid = networks, dashed = baseline, grey = stage ends",
                (10, 17), _FONT, 0.45, _TEXT, 1, cv2.LINE_AA)
    cols = min(2, max(1, len(panels)))
    rows = -(-len(panels) // cols)
    cell_h, cell_w = (height - banner) // max(rows, 1), width // cols
    x_range = _step_range(curve, boundaries)
    for k, (title, lines) in enumerate(panels):
        top, left = banner + (k // cols) * cell_h, (k % cols) * cell_w
        _panel(image, (left, top, cell_w, cell_h), title, lines, curve, baselines or {}, boundaries, x_range)
    return image


def _step_range(curve, boundaries):
    steps = [int(p["step"]) for p in curve]
    ends = sorted(int(b) for b, _ in boundaries)
    hi = max(ends + steps + [1])
    lo = max([0] + [b for b in ends if steps and b <= min(steps)]) if steps else 0
    if hi <= lo:
        hi = lo + 1
    pad = 0.03 * (hi - lo)
    return lo - pad, hi + pad


def _values(curve, baselines, lines):
    """(the curve's finite (step, value) runs per line, the baselines per line, (lo, hi) of all)."""
    series, flat = [], []
    for task, metric, _ in lines:
        points = [(int(p["step"]), float(p["metrics"].get(task, {}).get(metric, np.nan))) for p in curve]
        series.append(points)
        flat += [v for _, v in points if np.isfinite(v)]
    base = [float(baselines.get(task, {}).get(metric, np.nan)) for task, metric, _ in lines]
    flat += [v for v in base if np.isfinite(v)]
    lo, hi = (min(flat), max(flat)) if flat else (0.0, 1.0)
    if hi - lo < 1e-9:
        lo, hi = lo - max(abs(lo) * 0.05, 1e-3), hi + max(abs(hi) * 0.05, 1e-3)
    pad = 0.08 * (hi - lo)
    return series, base, (lo - pad, hi + pad)


def _panel(image, cell, title, lines, curve, baselines, boundaries, x_range):
    left, top, w, h = cell
    ml, mr, mt, mb = _MARGINS
    x0, y0, x1, y1 = left + ml, top + mt, left + w - mr, top + h - mb
    series, base, (lo, hi) = _values(curve, baselines, lines)

    def px(step):
        return int(round(x0 + (step - x_range[0]) / (x_range[1] - x_range[0]) * (x1 - x0)))

    def py(value):
        return int(round(y0 + (hi - value) / (hi - lo) * (y1 - y0)))

    for k in range(5):   # y ticks and grid
        value = lo + (hi - lo) * k / 4
        cv2.line(image, (x0, py(value)), (x1, py(value)), _GRID, 1)
        _text(image, f"{value:.3g}", (x0 - 6, py(value) + 4), align="right")
    tick = _nice_step((x_range[1] - x_range[0]) / 5)
    for step in np.arange(np.ceil(x_range[0] / tick) * tick, x_range[1], tick):
        cv2.line(image, (px(step), y1), (px(step), y1 + 4), _AXIS, 1)
        _text(image, f"{int(step)}", (px(step), y1 + 16), align="center")
    _text(image, "global step", (x1, y1 + 30), align="right")
    for end, name in boundaries:
        if x_range[0] <= end <= x_range[1]:
            cv2.line(image, (px(end), y0), (px(end), y1), _STAGE, 1)
            _vertical_text(image, name, px(end) - 3, y0 + 4)
    for k, points in enumerate(series):
        colour = CURVE_COLOURS[k % len(CURVE_COLOURS)]
        if np.isfinite(base[k]):
            _dashed(image, x0, x1, py(base[k]), colour)
        previous = None
        for step, value in points:
            if not np.isfinite(value):
                previous = None
                continue
            here = (px(step), py(value))
            if previous is not None:
                cv2.line(image, previous, here, colour, 2)
            cv2.circle(image, here, 3, colour, -1)
            previous = here
    cv2.rectangle(image, (x0, y0), (x1, y1), _AXIS, 1)
    cv2.putText(image, title, (x0, y0 - 10), _FONT, 0.45, _TEXT, 1, cv2.LINE_AA)
    x = x1
    for k, (_, _, label) in reversed(list(enumerate(lines))):   # legend, right-aligned on the title row
        (tw, _), _ = cv2.getTextSize(label, _FONT, 0.4, 1)
        x -= tw
        cv2.putText(image, label, (x, y0 - 10), _FONT, 0.4, _TEXT, 1, cv2.LINE_AA)
        x -= 22
        cv2.line(image, (x, y0 - 14), (x + 16, y0 - 14), CURVE_COLOURS[k % len(CURVE_COLOURS)], 2)
        x -= 12


def _nice_step(raw):
    """1, 2 or 5 times a power of ten, at least `raw`."""
    power = 10.0 ** np.floor(np.log10(max(raw, 1e-12)))
    return next(m * power for m in (1, 2, 5, 10) if m * power >= raw)


def _dashed(image, x0, x1, y, colour, on=8, off=6):
    for x in range(x0, x1, on + off):
        cv2.line(image, (x, y), (min(x + on, x1), y), colour, 2)


def _text(image, text, org, align="left", scale=0.38):
    (tw, _), _ = cv2.getTextSize(text, _FONT, scale, 1)
    x = org[0] - (tw if align == "right" else tw // 2 if align == "center" else 0)
    cv2.putText(image, text, (x, org[1]), _FONT, scale, _TEXT, 1, cv2.LINE_AA)


def _vertical_text(image, text, right, top, scale=0.36):
    """`text` read bottom to top, its last letter at `top`, its baseline against column `right`."""
    (tw, th), base = cv2.getTextSize(text, _FONT, scale, 1)
    canvas = np.full((th + base + 2, tw + 2, 3), 255, np.uint8)
    cv2.putText(canvas, text, (1, th + 1), _FONT, scale, _STAGE, 1, cv2.LINE_AA)
    rotated = np.rot90(canvas)            # counter-clockwise: the text reads upwards
    rh, rw = rotated.shape[:2]
    y0, x0 = max(top, 0), max(right - rw, 0)
    region = image[y0:y0 + rh, x0:x0 + rw]
    patch = rotated[:region.shape[0], :region.shape[1]]
    ink = patch.min(axis=2) < 250
    region[ink] = patch[ink]
