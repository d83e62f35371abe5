"""Small geometry helpers: rotations, rigid transforms, back-projection.

Conventions: T_{t->s} maps points of the target camera to the source camera;
poses are (B, 4, 4); depths (B, 1, H, W) in metres (or the network's unit);
intrinsics K (B, 3, 3) in pixels of the image they are used with.
"""
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F


def euler_to_rotation(angles: torch.Tensor) -> torch.Tensor:
    """(B, 3) Euler angles (rx, ry, rz) in radians -> (B, 3, 3) rotation R = Rx @ Ry @ Rz (SfMLearner).

    >>> import math, torch
    >>> R = euler_to_rotation(torch.tensor([[0.0, 0.0, math.pi / 2]]))
    >>> [round(v, 6) + 0.0 for v in (R[0] @ torch.tensor([1.0, 0.0, 0.0])).tolist()]
    [0.0, 1.0, 0.0]
    """
    rx, ry, rz = angles.unbind(-1)
    zero, one = torch.zeros_like(rx), torch.ones_like(rx)
    cx, sx, cy, sy, cz, sz = rx.cos(), rx.sin(), ry.cos(), ry.sin(), rz.cos(), rz.sin()
    Rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], -1).view(-1, 3, 3)
    Ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1).view(-1, 3, 3)
    Rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], -1).view(-1, 3, 3)
    return Rx @ Ry @ Rz


def pose_vec_to_mat(pose: torch.Tensor) -> torch.Tensor:
    """(B, 6) (tx, ty, tz, rx, ry, rz) -> (B, 4, 4) rigid transform [R | t]."""
    B = pose.shape[0]
    T = torch.zeros(B, 4, 4, dtype=pose.dtype, device=pose.device)
    T[:, :3, :3] = euler_to_rotation(pose[:, 3:])
    T[:, :3, 3] = pose[:, :3]
    T[:, 3, 3] = 1
    return T


def invert_transform(T: torch.Tensor) -> torch.Tensor:
    """Inverse of (B, 4, 4) rigid transforms: [R^T | -R^T t]."""
    R_inv = T[:, :3, :3].transpose(1, 2)
    out = torch.zeros_like(T)
    out[:, :3, :3] = R_inv
    out[:, :3, 3] = -(R_inv @ T[:, :3, 3:]).squeeze(-1)
    out[:, 3, 3] = 1
    return out


def interpolate_transform(T0: torch.Tensor, T1: torch.Tensor, s: float) -> torch.Tensor:
    """(B, 4, 4) rigid transforms the fraction s of the way from T0 to T1: the rotation turned by s times
    the angle of R1 R0^T about its axis, the translation (1 - s) t0 + s t1; s = 0 gives T0, 1 gives T1, and
    s outside [0, 1] extrapolates. The axis comes from the quaternion's signs, so an exactly 180-degree
    R1 R0^T may take the other of its two axes."""
    m = T1[:, :3, :3] @ T0[:, :3, :3].transpose(1, 2)   # R1 R0^T
    # Quaternion (w, v) of m, each |component| from the diagonal, v's signs from the skew part.
    trace_terms = torch.stack([1 + m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2], 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
                               1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], 1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2]], -1)
    q = trace_terms.clamp_min(0).sqrt() / 2
    skew = torch.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1)
    v = torch.copysign(q[:, 1:], skew)
    v_norm = v.norm(dim=-1, keepdim=True)
    half_angle = torch.atan2(v_norm[:, 0], q[:, 0])
    axis = v / v_norm.clamp_min(1e-30)
    angle = 2 * half_angle * s
    zero = torch.zeros_like(angle)
    cross = torch.stack([zero, -axis[:, 2], axis[:, 1], axis[:, 2], zero, -axis[:, 0],
                         -axis[:, 1], axis[:, 0], zero], -1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=T0.dtype, device=T0.device)
    turn = eye + angle.sin()[:, None, None] * cross + (1 - angle.cos())[:, None, None] * (cross @ cross)
    out = T0.clone()
    out[:, :3, :3] = turn @ T0[:, :3, :3]
    out[:, :3, 3] = (1 - s) * T0[:, :3, 3] + s * T1[:, :3, 3]
    return out


def stereo_transform(baseline: float | torch.Tensor, batch: int, dtype: torch.dtype = torch.float32,
                     device: torch.device | str | None = None) -> torch.Tensor:
    """(batch, 4, 4) T_{target->partner}: a pure x-translation by -baseline (the partner sits at
    x = +baseline). baseline: one number for the whole batch or a (batch,) tensor, one signed
    baseline per sample."""
    baseline = torch.as_tensor(baseline, dtype=dtype, device=device)
    if baseline.dim() > 1 or (baseline.dim() == 1 and baseline.shape[0] != batch):
        raise ValueError(f"stereo_transform: baseline must be a number or a ({batch},) tensor, got shape "
                         f"{tuple(baseline.shape)}")
    T = torch.eye(4, dtype=dtype, device=device).repeat(batch, 1, 1)
    T[:, 0, 3] = -baseline
    return T


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """K for an image resized by (sx, sy): fx, cx scale with x; fy, cy with y."""
    K = K.clone()
    K[..., 0, :] = K[..., 0, :] * sx
    K[..., 1, :] = K[..., 1, :] * sy
    return K


def pixel_grid(H: int, W: int, like: torch.Tensor) -> torch.Tensor:
    """(1, 3, H, W) homogeneous pixel coordinates h(p) = (j, i, 1)."""
    ys, xs = torch.meshgrid(torch.arange(H, dtype=like.dtype, device=like.device),
                            torch.arange(W, dtype=like.dtype, device=like.device), indexing="ij")
    return torch.stack([xs, ys, torch.ones_like(xs)]).unsqueeze(0)


def in_view(flow: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W): 1 where p + flow(p) lies inside [0, W-1] x [0, H-1] (the frame the flow points into),
    else 0; no gradient."""
    H, W = flow.shape[2:]
    grid = pixel_grid(H, W, flow)[:, :2] + flow.detach()
    x, y = grid[:, :1], grid[:, 1:]
    return ((x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)).to(flow.dtype)


def backproject(depth: torch.Tensor, K: torch.Tensor, pixels: torch.Tensor | None = None) -> torch.Tensor:
    """phi(p | D) = D(p) K^-1 h(p): (B, 1, H, W) depth -> (B, 3, H, W) camera points.

    pixels: (B or 1, 3, H, W) homogeneous pixel positions (default: the pixel grid).
    """
    B, _, H, W = depth.shape
    if pixels is None:
        pixels = pixel_grid(H, W, depth)
    rays = torch.einsum("bij,bjhw->bihw", torch.linalg.inv(K), pixels.expand(B, 3, H, W))
    return depth * rays


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Applies (B, 4, 4) or (B, 3, 4) transforms to (B, 3, H, W) points."""
    return torch.einsum("bij,bjhw->bihw", T[:, :3, :3], points) + T[:, :3, 3, None, None]


def resize_flow(flow: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of a (B, 2, h, w) flow in pixels to `size` (H, W), the vectors rescaled with it
    (u by W / w, v by H / h; align_corners=False)."""
    H, W = size
    h, w = flow.shape[2:]
    if (h, w) == (H, W):
        return flow
    up = F.interpolate(flow, size=(H, W), mode="bilinear", align_corners=False)
    return up * torch.tensor([W / w, H / h], dtype=flow.dtype, device=flow.device).view(1, 2, 1, 1)


def chain_poses(steps: Sequence[np.ndarray]) -> np.ndarray:
    """Camera-to-world poses (N + 1, 4, 4) float64 of N frame-to-frame steps T_{t->t+1}: P_0 = I,
    P_{t+1} = P_t inv(T_{t->t+1})."""
    chain = [np.eye(4)]
    for T in steps:
        chain.append(chain[-1] @ np.linalg.inv(T))
    return np.stack(chain)
