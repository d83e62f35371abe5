"""A fronto-parallel plane seen by a camera moving sideways, with one square
object sliding sideways on it: every HMP quantity is known in closed form."""
from dataclasses import dataclass

import torch

from op_specs import camera

H, W, Z = 16, 24, 10.0


@dataclass
class PlaneScene:
    depth: torch.Tensor      # (1, 1, H, W) target and source depth (the plane)
    K: torch.Tensor
    T: torch.Tensor          # T_{t->s}
    flow_ts: torch.Tensor
    flow_st: torch.Tensor
    object_mask: torch.Tensor  # (1, 1, H, W) bool
    object_motion: float       # metres along x
    rigid_pixels: float        # the camera's flow in pixels


def plane_scene(camera_shift=2.0, object_motion=0.0, dtype=torch.float64):
    K = camera(1, H, W, dtype)
    T = torch.eye(4, dtype=dtype)[None].clone()
    T[0, 0, 3] = camera_shift
    rigid = K[0, 0, 0].item() * camera_shift / Z
    depth = torch.full((1, 1, H, W), Z, dtype=dtype)
    mask = torch.zeros(1, 1, H, W, dtype=torch.bool)
    mask[..., 5:11, 8:15] = True
    flow_ts = torch.zeros(1, 2, H, W, dtype=dtype)
    flow_ts[:, 0] = rigid
    flow_ts[:, 0][mask[:, 0]] += K[0, 0, 0].item() * object_motion / Z
    return PlaneScene(depth, K, T, flow_ts, -flow_ts, mask, object_motion, rigid)
