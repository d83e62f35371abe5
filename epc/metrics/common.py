"""Input handling shared by the metrics: one checked helper each (numpy or torch in, float64 numpy out)."""
import numpy as np
from numpy.typing import ArrayLike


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


def as_flow_hw2(flow: ArrayLike, name: str = "flow") -> np.ndarray:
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
