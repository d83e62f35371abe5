"""Argument checks shared by the public operators (one place, reused).

Every message names the operator, the argument and what was expected.
"""
import torch

FLOAT_DTYPES = (torch.float32, torch.float64, torch.bfloat16, torch.float16)


def tensor(op, name, t, layout):
    """t must be a floating-point tensor whose rank matches `layout`, e.g. "(B, C, H, W)"."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{op}: argument '{name}' must be a torch.Tensor {layout}, got {type(t).__name__}")
    if t.dtype not in FLOAT_DTYPES:
        raise TypeError(
            f"{op}: argument '{name}' must be a floating-point tensor (float32 or float64; "
            f"bfloat16/float16 are computed in float32), got {t.dtype}"
        )
    rank = layout.split(")")[0].count(",") + 1  # "(B, 3, 4) or (B, 4, 4)" -> 3
    if t.dim() != rank:
        raise ValueError(f"{op}: argument '{name}' must have shape {layout}, got {tuple(t.shape)}")


def same_dtype_and_device(op, named):
    """named: [(name, tensor), ...], all of one dtype and one device."""
    (first_name, first), *rest = named
    for name, t in rest:
        if t.dtype != first.dtype:
            raise TypeError(
                f"{op}: arguments '{first_name}' and '{name}' must have the same dtype, "
                f"got {first.dtype} and {t.dtype}"
            )
        if t.device != first.device:
            raise ValueError(
                f"{op}: arguments '{first_name}' and '{name}' must be on the same device, "
                f"got {first.device} and {t.device}"
            )


def flow_like(op, flow, other, other_name):
    """flow (B, 2, H, W) with the batch and spatial size of `other` (B, *, H, W)."""
    tensor(op, "flow", flow, "(B, 2, H, W)")
    if flow.shape[1] != 2:
        raise ValueError(f"{op}: argument 'flow' must have exactly 2 channels (u, v), got shape {tuple(flow.shape)}")
    if (flow.shape[0], *flow.shape[2:]) != (other.shape[0], *other.shape[2:]):
        raise ValueError(
            f"{op}: argument 'flow' {tuple(flow.shape)} must match the batch size and spatial size "
            f"(B, _, H, W) of '{other_name}' {tuple(other.shape)}"
        )
    same_dtype_and_device(op, [(other_name, other), ("flow", flow)])


def int_at_least(op, name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{op}: argument '{name}' must be an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{op}: argument '{name}' must be >= {minimum}, got {value}")
