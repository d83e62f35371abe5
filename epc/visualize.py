"""Pictures of depth, flow and masks (uint8 RGB arrays), for TensorBoard and epc.predict."""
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
