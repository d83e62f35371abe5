"""The holistic 3D motion parser (HMP) of EPC++: no learnable parameters.

Given the depths of the target and a source frame, the optical flow both ways,
the intrinsics and the camera motion, it splits every target pixel into rigid
background, moving object or occluded (docs/method.md, section 3):

    phi(p | D)  = D(p) K^-1 h(p)                         back-projection
    p_st        = pi(K T phi(p_t | D_t))                 rigid correspondence, epc_ops.rigid_flow
    p_sf        = p_t + F_{t->s}(p_t)                    flow correspondence
    V           = clamp(splat(1, F_{s->t}), 0, 1)        visibility, epc_ops.visibility
    M_b         = T phi(p_t | D_t) - phi(p_t | D_t)      background 3D motion
    M_d         = V [phi(p_sf | D_s) - T phi(p_t | D_t)] dynamic 3D motion
    S           = 1 - exp(-alpha_s ||M_d||_2)            soft moving-object mask
"""
from dataclasses import dataclass

import torch

import epc_ops

from .geometry import backproject, pixel_grid, transform_points

@dataclass
class ParsedMotion:
    """HMP outputs for one (target, source) pair at one scale; all (B, *, H, W)."""

    visibility: torch.Tensor         # V (B,1): 1 visible in the source, 0 occluded; no gradient
    moving_mask: torch.Tensor        # S (B,1) in [0, 1)
    background_motion: torch.Tensor  # M_b (B,3), scene units
    dynamic_motion: torch.Tensor     # M_d (B,3)
    rigid_flow: torch.Tensor         # p_st - p_t (B,2), pixels
    projected_depth: torch.Tensor    # D^_s(p_st) (B,1)
    sampled_depth: torch.Tensor      # D_s(p_sf) (B,1), bilinear sample of the source depth (border padding)

    def moving(self, threshold: float) -> torch.Tensor:
        """Binary segmentation (B,1): ||M_d|| > threshold (each protocol's threshold:
        epc.metrics.KITTI_MOVING_THRESHOLD, SYNTHETIC_MOVING_THRESHOLD)."""
        return (channel_norm(self.dynamic_motion) > threshold).to(self.dynamic_motion.dtype)


def channel_norm(v: torch.Tensor) -> torch.Tensor:
    """The Euclidean norm over dim 1, keepdim: (B, C, H, W) -> (B, 1, H, W). A sum of squares, not
    torch.linalg.vector_norm (20x slower over dim 1 on a 2-core Intel Xeon: 18 ms a call at 128x416); the
    clamp keeps the gradient finite (zero) where v is exactly 0, as on occluded pixels."""
    return (v * v).sum(1, keepdim=True).clamp_min(1e-24).sqrt()


def parse_motion(depth_t: torch.Tensor, depth_s: torch.Tensor, flow_ts: torch.Tensor, flow_st: torch.Tensor,
                 K: torch.Tensor, T_ts: torch.Tensor, alpha_s: float) -> ParsedMotion:
    """Runs the HMP for one scale.

    Args:
        depth_t, depth_s: (B, 1, H, W) depths of the target and the source frame.
        flow_ts, flow_st: (B, 2, H, W) optical flow target->source and source->target, pixels.
        K: (B, 3, 3) intrinsics at this scale. T_ts: (B, 4, 4) or (B, 3, 4) T_{t->s}.
        alpha_s: the moving-mask sharpness (0 in the first stages, so S = 0; then 0.01).

    Returns:
        :class:`ParsedMotion`. Gradients flow to depths, flows and T everywhere
        except through V (it is a mask; every peer stops that gradient).
    """
    rigid, projected_depth = epc_ops.rigid_flow(depth_t, K, T_ts)
    visibility = epc_ops.visibility(flow_st)
    points_t = backproject(depth_t, K)
    moved_t = transform_points(T_ts, points_t)
    # Border padding: a match just outside the image takes the nearest depth, not 0.
    sampled_depth, _ = epc_ops.warp(depth_s, flow_ts, "border")
    B, _, H, W = depth_t.shape
    flow_pixels = pixel_grid(H, W, depth_t)[:, :2] + flow_ts
    h_sf = torch.cat([flow_pixels, torch.ones_like(depth_t)], 1)
    points_sf = backproject(sampled_depth, K, h_sf)
    dynamic = visibility * (points_sf - moved_t)
    moving = 1 - torch.exp(-alpha_s * channel_norm(dynamic))
    return ParsedMotion(visibility, moving, moved_t - points_t, dynamic, rigid, projected_depth, sampled_depth)



def motion_statistics(parsed: ParsedMotion, depth_t: torch.Tensor, flow_ts: torch.Tensor) -> dict[str, torch.Tensor]:
    """Every per-pixel statistic a moving mask may threshold (epc.metrics.SEGMENTATION_STATISTICS),
    (B, 1, H, W), from the HMP of (t, t+1) and the inputs it parsed."""
    motion = channel_norm(parsed.dynamic_motion)
    residual = channel_norm(flow_ts - parsed.rigid_flow) / channel_norm(parsed.rigid_flow).clamp_min(1.0)
    return {"motion": motion, "motion_over_depth": motion / depth_t, "flow_residual": parsed.visibility * residual}


def motion_statistic(name: str, depth_t: torch.Tensor, depth_next: torch.Tensor, flow_ts: torch.Tensor,
                     flow_st: torch.Tensor, K: torch.Tensor, T_next: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) statistic `name` of the HMP of frame t against t+1: depths (B, 1, H, W), flows
    (B, 2, H, W) t->t+1 and t+1->t, K (B, 3, 3), T_next = T_{t->t+1} (B, 4, 4)."""
    parsed = parse_motion(depth_t, depth_next, flow_ts, flow_st, K, T_next, 0.0)
    return motion_statistics(parsed, depth_t, flow_ts)[name]


@dataclass(frozen=True)
class MovingMaskRule:
    """A moving-object mask that needs no ground truth: ``statistic`` (of SEGMENTATION_STATISTICS) of
    the HMP of (t, t+1) above ``threshold``, the depths and the camera's translation first multiplied
    by ``scale`` (the network's depth units -> metres: 1 for a metric, stereo-trained depth, the
    validation worlds' median gt / pred for a mono run). The synthetic evaluation scores its
    calibrated mask with this rule and epc.predict draws it, so both mark the same pixels."""

    statistic: str
    threshold: float
    scale: float = 1.0

    def statistic_map(self, *inputs: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) statistic of motion_statistic's inputs in network units."""
        return motion_statistic(self.statistic, *scaled_inputs(self.scale, *inputs))

    def mask(self, *inputs: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) bool of motion_statistic's inputs in network units."""
        return self.statistic_map(*inputs) > self.threshold


def scaled_inputs(scale: float, depth_t: torch.Tensor, depth_next: torch.Tensor, flow_ts: torch.Tensor,
                  flow_st: torch.Tensor, K: torch.Tensor, T_next: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """motion_statistic's inputs with the depths and the translation of T_next multiplied by scale."""
    T = T_next.clone()
    T[:, :3, 3] *= scale
    return depth_t * scale, depth_next * scale, flow_ts, flow_st, K, T
