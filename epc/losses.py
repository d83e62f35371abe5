"""The losses of EPC++ (docs/method.md, section 4), built on the HMP and epc_ops.

Normalisations the paper leaves open, chosen as the peers do:
  * every masked sum is divided by the mask's sum (``masked_mean``), so a loss
    does not shrink when the mask does;
  * smoothness: disparity is divided by its per-image mean first (scale
    invariance, as monodepth2 / Wang et al.), flow by 20 (as UnDepthflow);
    the edge weight uses the image's second-order gradient as the paper's
    equation writes it (``edge_order=1`` gives UnDepthflow's first-order one);
    the result is the mean over pixels and channels of both directions;
  * vector differences (flow, 2 components) are L1 over components;
  * masks carry no gradient: V is detached by construction and S is detached
    where it masks a loss, so the depth view synthesis sends nothing into
    OptFlowNet through its mask.
Where each consistency term trains (Algorithm 1): L_dc and L_mc train depth and
motion with the flow held fixed (the flow is detached there); L_fc trains the
flow with the rigid flow held fixed.
"""
from collections.abc import Sequence
from dataclasses import dataclass, fields
from functools import partial

import torch
import torch.nn.functional as F

import epc_ops

from .config import FC_REGIONS, REPROJECTIONS
from .geometry import in_view, invert_transform, scale_intrinsics, stereo_transform
from .hmp import ParsedMotion, parse_motion

# Named profiler ranges (``python -m epc.bench step`` reports them; next to free when not profiling).
scope = torch.profiler.record_function

BETA = epc_ops.reference.SSIM_BETA   # weight of the SSIM part of the structural matching cost
ALPHA_E = 10.0             # edge-aware smoothness sharpness
FLOW_SMOOTHNESS_SCALE = 20.0
EPS = 1e-7


def structural_cost(image: torch.Tensor, synthesized: torch.Tensor, beta: float = BETA) -> torch.Tensor:
    """s(I, I^) = (1 - beta) |I - I^| + beta clamp((1 - SSIM(I, I^)) / 2, 0, 1), mean over channels:
    (B, 1, H, W). SSIM over 3x3 windows (reflection padding, C1 = 0.01^2, C2 = 0.03^2); the clamp is
    monodepth2's and UnDepthflow's (the paper has none). One C++ operator, epc_ops.structural_cost:
    forward+backward 5-6x monodepth2's PyTorch SSIM, and accurate to float32 rounding where that
    formula is not (docs/operators.md, "Accuracy" and "Benchmark")."""
    return epc_ops.structural_cost(image, synthesized, beta)


def masked_mean(value: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """sum_p mask(p) value(p) / sum_p mask(p); value (B, 1, H, W), mask (B, 1, H, W)."""
    return (mask * value).sum() / (mask.sum() + EPS)


def view_synthesis_loss(image: torch.Tensor, synthesized: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """L_vs = sum_p V_*(p) s(I(p), I^(p)), normalised by the mask sum."""
    return masked_mean(structural_cost(image, synthesized), mask)


def _second_differences(x):
    return (x[..., :, 2:] - 2 * x[..., :, 1:-1] + x[..., :, :-2],
            x[..., 2:, :] - 2 * x[..., 1:-1, :] + x[..., :-2, :])


def edge_aware_smoothness(field: torch.Tensor, image: torch.Tensor, alpha_e: float = ALPHA_E,
                          edge_order: int = 2) -> torch.Tensor:
    """L_s = mean_p |nabla^2 O(p)| exp(-alpha_e |nabla^k I(p)|), both directions, k = edge_order."""
    fx, fy = _second_differences(field)
    if edge_order == 2:
        ix, iy = _second_differences(image)
    else:
        ix, iy = image[..., :, 1:-1] - image[..., :, :-2], image[..., 1:-1, :] - image[..., :-2, :]
    wx = torch.exp(-alpha_e * ix.abs().mean(1, keepdim=True))
    wy = torch.exp(-alpha_e * iy.abs().mean(1, keepdim=True))
    return (fx.abs() * wx).mean() + (fy.abs() * wy).mean()


def disparity_smoothness(disp: torch.Tensor, image: torch.Tensor, **kwargs) -> torch.Tensor:
    """Smoothness of disparity divided by its per-image mean (scale invariant)."""
    return edge_aware_smoothness(disp / (disp.mean((2, 3), keepdim=True) + EPS), image, **kwargs)


def flow_smoothness(flow: torch.Tensor, image: torch.Tensor, **kwargs) -> torch.Tensor:
    """Smoothness of flow / 20."""
    return edge_aware_smoothness(flow / FLOW_SMOOTHNESS_SCALE, image, **kwargs)


def depth_consistency(parsed: ParsedMotion, mask: torch.Tensor) -> torch.Tensor:
    """L_dc = sum_p V (1 - S) |D_s(p_sf) - D^_s(p_st)|, normalised; the flow (hence p_sf) is held fixed
    by the caller passing a parse made with a detached flow."""
    return masked_mean((parsed.sampled_depth - parsed.projected_depth).abs(), mask)


def flow_difference(flow: torch.Tensor, rigid_flow: torch.Tensor) -> torch.Tensor:
    """|p_sf - p_st| = |F_{t->s} - rigid flow|, L1 over the two components: (B, 1, H, W)."""
    return (flow - rigid_flow).abs().sum(1, keepdim=True)


@dataclass
class LossWeights:
    """The lambda vector of Algorithm 1 plus the stereo weights."""

    dvs: float = 1.0
    fvs: float = 0.0
    ds: float = 1.0
    fs: float = 0.0
    dc: float = 0.0
    mc: float = 0.0
    fc: float = 0.0
    cvs: float = 4.0   # stereo view synthesis
    cs: float = 10.0   # stereo smoothness
    lr: float = 1.0    # left-right disparity consistency (weight not given in the paper)

    @classmethod
    def from_vector(cls, lambdas: Sequence[float], **stereo: float) -> "LossWeights":
        """From the paper's [l_dvs, l_fvs, l_ds, l_fs, l_dc, l_mc, l_fc]."""
        if len(lambdas) != 7:
            raise ValueError(f"LossWeights.from_vector: expected 7 lambdas [dvs, fvs, ds, fs, dc, mc, fc], got {list(lambdas)}")
        return cls(*map(float, lambdas), **stereo)


@dataclass
class LossTerms:
    """Every term summed over scales (and source frames), before weighting."""

    dvs: torch.Tensor
    fvs: torch.Tensor
    ds: torch.Tensor
    fs: torch.Tensor
    dc: torch.Tensor
    mc: torch.Tensor
    fc: torch.Tensor
    cvs: torch.Tensor
    cs: torch.Tensor
    lr: torch.Tensor

    def as_dict(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _pyramid(image, num_scales):
    """The image at 1, 1/2, ..., 1/2^(num_scales-1) of its size, each pixel the mean of the ones it
    covers (area interpolation; for sides divisible by 2^s that is avg_pool2d, the same numbers
    at twice the speed on a 2-core Intel Xeon)."""
    H, W = image.shape[2:]
    out = [image]
    for s in range(1, num_scales):
        k = 2 ** s
        out.append(F.avg_pool2d(image, k) if H % k == 0 and W % k == 0
                   else F.interpolate(image, size=(H >> s, W >> s), mode="area"))
    return out


# Which networks' outputs each term reads (the stereo terms read the target's disparity too).
DEPTH_TERMS = ("dvs", "ds", "dc", "mc", "fc")
FLOW_TERMS = ("fvs", "fs", "dc", "mc", "fc")
SOURCE_DEPTH_TERMS = ("dvs", "dc", "mc")   # through the HMP, where flow exists


def needed_networks(weights: LossWeights) -> tuple[bool, bool]:
    """(depth and motion needed, flow needed) for these loss weights."""
    return (any(getattr(weights, n) != 0 for n in DEPTH_TERMS), any(getattr(weights, n) != 0 for n in FLOW_TERMS))


def needs_source_depth(weights: LossWeights, with_flow: bool) -> bool:
    """Whether a term uses the source frames' depth: only the HMP does (M_d, hence S, and L_dc),
    which runs where flow exists and view synthesis, L_dc or L_mc train the depth. Without flow
    (stage 1) and for L_fc alone (stage 3b: the rigid flow, from the target's depth) it is not."""
    return with_flow and any(getattr(weights, n) != 0 for n in SOURCE_DEPTH_TERMS)


def flow_consistency_region(visibility: torch.Tensor, rigid_flow: torch.Tensor, region: str) -> torch.Tensor:
    """Where L_fc teaches the flow the rigid flow: "occluded" = 1 - V (the paper; V from the flow's own
    backward splat); "occluded_or_out_of_view" = 1 - V * [p_st inside the source]: the pixels the
    rigid flow carries out of the source too. An untrained flow (near zero) splats onto almost every
    pixel, so its V marks few of them occluded (default run after stage 2: 7% of the pixels against
    24% in the ground truth, 68% of which leave the view), and the paper's region starts nearly empty.
    "all" = every pixel, the paper's ablation "EPC++ all region" (its Table of flow variants)."""
    if region == "all":
        return torch.ones_like(visibility)
    if region == "occluded":
        return 1 - visibility
    if region == "occluded_or_out_of_view":
        return 1 - visibility * in_view(rigid_flow)
    raise ValueError(f"fc_region must be one of {FC_REGIONS}, got {region!r}")


def grouped_masked_mean(value: torch.Tensor, mask: torch.Tensor, groups: int) -> torch.Tensor:
    """The sum over `groups` equal chunks of the batch of each chunk's masked_mean: the batched form
    of one masked_mean per chunk (each normalised by its own mask sum)."""
    num = (mask * value).reshape(groups, -1).sum(1)
    return (num / (mask.reshape(groups, -1).sum(1) + EPS)).sum()


def flow_photometric_terms(I_t: torch.Tensor, sources: Sequence[torch.Tensor], flows_ts: Sequence[torch.Tensor],
                           flows_st: Sequence[torch.Tensor], with_fvs: bool = True, with_fs: bool = True
                           ) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """(L_vs(F), L_s(F), [V_t per source]) of one scale, both directions of every source summed: each
    flow warps the other frame onto its own, masked by its own frame's visibility (the splat of the
    reverse flow). All 2 x sources flows of the scale go through one call of each operator, batched:
    the same numbers as one call per flow, in fewer calls (docs/timings.md, "The flow stages' step")."""
    S, B = len(sources), I_t.shape[0]
    zero = I_t.new_zeros(())
    flows = torch.cat([*flows_ts, *flows_st])           # starting at t, .., t, s_1, .., s_S
    images = torch.cat([I_t] * S + list(sources))       # the frame each flow starts at
    fvs = fs = zero
    with scope("loss.fvs"):
        visibility = epc_ops.visibility(torch.cat([*flows_st, *flows_ts]))
        if with_fvs:
            others = torch.cat(list(sources) + [I_t] * S)
            cost = structural_cost(images, epc_ops.warp(others, flows)[0])
            fvs = grouped_masked_mean(cost, visibility, 2 * S)
    if with_fs:
        with scope("loss.fs"):   # the batch mean of equal groups is the mean of the group means
            fs = 2 * S * flow_smoothness(flows, images)
    return fvs, fs, list(visibility[:S * B].split(B))


def rigid_view_synthesis_without_flow(image: torch.Tensor, sources: Sequence[torch.Tensor], depth: torch.Tensor,
                                      K: torch.Tensor, poses_ts: Sequence[torch.Tensor],
                                      reprojection: str) -> torch.Tensor:
    """L_vs(D) of one scale where no flow exists yet (stage 1: V = 1, S = 0), summed over the sources.

    reprojection "min" (the default run): per pixel, the smaller structural cost of the sources
    (monodepth2's minimum reprojection; a match outside a source samples its border, so that
    source's cost is high there and the other one is taken), mean over pixels, times the number
    of sources so that it weighs as the sum does. Without it, pixels seen in one source only
    (the image borders under forward motion) get no consistent gradient, and DepthNet drifts to
    infinite depth there (measured: abs_rel 0.70 against 0.29 after 1,500 steps).
    reprojection "inside_mean" (the paper's sum over sources, V = 1): each source's cost over
    the pixels whose match falls inside it, normalised by their number.
    """
    if reprojection not in REPROJECTIONS:
        raise ValueError(f"reprojection must be one of {REPROJECTIONS}, got {reprojection!r}")
    per_source = []   # "min": each source's cost map; "inside_mean": each source's in-view mean
    for I_s, T in zip(sources, poses_ts):
        rigid, _ = epc_ops.rigid_flow(depth, K, T)
        synthesized, inside = epc_ops.warp(I_s, rigid, "border" if reprojection == "min" else "zeros")
        cost = structural_cost(image, synthesized)
        per_source.append(cost if reprojection == "min" else masked_mean(cost, inside))
    if reprojection == "min":
        return len(per_source) * torch.stack(per_source).min(0).values.mean()
    return sum(per_source)


def _check_inputs(weights: LossWeights, disp_target, disp_sources, flows_ts, stereo) -> None:
    """ValueError naming the input that a weighted term needs where it is None."""
    needs_flow = [n for n in FLOW_TERMS if getattr(weights, n) != 0]
    if flows_ts is None and needs_flow:
        raise ValueError(f"snippet_losses: the terms {needs_flow} need flows, but flows_ts is None")
    if disp_target is None and (needed_networks(weights)[0] or stereo is not None):
        raise ValueError("snippet_losses: the weighted depth terms need disp_target, got None")
    if disp_sources is None and needs_source_depth(weights, flows_ts is not None):
        raise ValueError("snippet_losses: with flows, the dvs, dc and mc terms need disp_sources, got None")


@dataclass
class _Scale:
    """One scale l of a snippet: the images and K at 1/2^l, and the networks' outputs at that scale."""

    level: int
    image: torch.Tensor                           # I_t
    sources: list[torch.Tensor]                   # I_s, per source
    right: torch.Tensor | None                    # I_t's stereo partner
    K: torch.Tensor
    disp: torch.Tensor | None                     # I_t's disparity (a second channel: the partner's)
    depth: torch.Tensor | None                    # D_t = 1 / disp[:, :1]
    source_disps: list[torch.Tensor] | None
    flows_ts: list[torch.Tensor] | None
    flows_st: list[torch.Tensor] | None
    visibilities: list[torch.Tensor | None]       # V_t per source, once the flow's photometric terms made it


def _scales(target, sources, right, disp_target, disp_sources, flows_ts, flows_st, K, num_scales):
    """The snippet at each scale, finest first (lazily: a scale's depth is made when its turn comes)."""
    targets = _pyramid(target, num_scales)
    source_pyramids = [_pyramid(s, num_scales) for s in sources]
    rights = _pyramid(right, num_scales) if right is not None else None

    def at(per_source, l):
        return [maps[l] for maps in per_source] if per_source is not None else None

    for l in range(num_scales):
        disp = disp_target[l] if disp_target is not None else None
        yield _Scale(l, targets[l], at(source_pyramids, l), rights[l] if rights is not None else None,
                     scale_intrinsics(K, 1 / 2 ** l, 1 / 2 ** l), disp, 1 / disp[:, :1] if disp is not None else None,
                     at(disp_sources, l), at(flows_ts, l), at(flows_st, l), [None] * len(sources))


def _flow_photometric_scale_terms(scale: _Scale, weights: LossWeights, flow_scales: int | None
                                  ) -> dict[str, torch.Tensor]:
    """L_vs(F) and L_s(F) of one scale, on the finest flow_scales scales only (None: all); keeps each source's
    V_t on the scale, for L_fc."""
    if (weights.fvs == 0 and weights.fs == 0) or (flow_scales is not None and scale.level >= flow_scales):
        return {}
    fvs, fs, scale.visibilities = flow_photometric_terms(scale.image, scale.sources, scale.flows_ts, scale.flows_st,
                                                         weights.fvs != 0, weights.fs != 0)
    return {"fvs": fvs, "fs": 2 ** scale.level * fs}


def _flow_consistency(flow_ts: torch.Tensor, rigid_flow: torch.Tensor, visibility: torch.Tensor,
                      region: str) -> torch.Tensor:
    """L_fc of one source: |F_{t->s} - rigid flow| over flow_consistency_region, the rigid flow held fixed
    (L_fc trains the flow only)."""
    rigid = rigid_flow.detach()
    return masked_mean(flow_difference(flow_ts, rigid), flow_consistency_region(visibility, rigid, region))


def _terms_without_flow(scale: _Scale, poses_ts: Sequence[torch.Tensor], weights: LossWeights,
                        reprojection: str) -> dict[str, torch.Tensor]:
    """Stage 1, no flow yet (V = 1, S = 0): L_vs(D), the sources combined as `reprojection` says."""
    if weights.dvs == 0:
        return {}
    with scope("loss.dvs"):
        return {"dvs": rigid_view_synthesis_without_flow(scale.image, scale.sources, scale.depth, scale.K, poses_ts,
                                                         reprojection)}


def _flow_consistency_terms(scale: _Scale, poses_ts: Sequence[torch.Tensor], weights: LossWeights,
                            fc_region: str) -> dict[str, torch.Tensor]:
    """L_fc alone (the rounds' flow stages): it needs only V and the rigid flow of the target's depth, held
    fixed; no HMP, no source depth. (weights: the regimes' common signature.)"""
    fc = scale.image.new_zeros(())
    for F_ts, F_st, V_t, T in zip(scale.flows_ts, scale.flows_st, scale.visibilities, poses_ts, strict=True):
        with scope("loss.consistency"):
            with torch.no_grad():
                rigid, _ = epc_ops.rigid_flow(scale.depth, scale.K, T)
            V_t = epc_ops.visibility(F_st) if V_t is None else V_t
            fc = fc + _flow_consistency(F_ts, rigid, V_t, fc_region)
    return {"fc": fc}


def _hmp_terms(scale: _Scale, poses_ts: Sequence[torch.Tensor], weights: LossWeights, alpha_s: float,
               fc_region: str) -> dict[str, torch.Tensor]:
    """Where a term reads the sources' depth (the rounds' depth stages): per source, the HMP parses the flow
    into the rigid flow and the moving mask S. The depth-side terms (L_vs(D), L_dc, L_mc) see the flow as
    fixed; the flow-side term L_fc sees the rigid flow as fixed."""
    zero = scale.image.new_zeros(())
    terms = {"dvs": zero, "dc": zero, "mc": zero, "fc": zero}
    for s, I_s in enumerate(scale.sources):
        F_ts, F_st = scale.flows_ts[s], scale.flows_st[s]
        depth_s = 1 / scale.source_disps[s][:, :1]
        with scope("hmp"):
            parsed = parse_motion(scale.depth, depth_s, F_ts.detach(), F_st.detach(), scale.K, poses_ts[s], alpha_s)
            rigid_mask = parsed.visibility * (1 - parsed.moving_mask.detach())
        with scope("loss.dvs"):
            if weights.dvs != 0:
                # V_d = V (1 - S), and only where the rigid match falls inside the source (as in stage 1).
                synthesized, inside = epc_ops.warp(I_s, parsed.rigid_flow)
                terms["dvs"] = terms["dvs"] + view_synthesis_loss(scale.image, synthesized, rigid_mask * inside)
        with scope("loss.consistency"):
            if weights.dc != 0:
                terms["dc"] = terms["dc"] + depth_consistency(parsed, rigid_mask)
            if weights.mc != 0:
                terms["mc"] = terms["mc"] + masked_mean(flow_difference(F_ts.detach(), parsed.rigid_flow), rigid_mask)
            if weights.fc != 0:
                terms["fc"] = terms["fc"] + _flow_consistency(F_ts, parsed.rigid_flow, parsed.visibility, fc_region)
    return terms


def snippet_losses(target: torch.Tensor, sources: Sequence[torch.Tensor],
                   disp_target: Sequence[torch.Tensor] | None,
                   disp_sources: Sequence[Sequence[torch.Tensor]] | None,
                   flows_ts: Sequence[Sequence[torch.Tensor]] | None,
                   flows_st: Sequence[Sequence[torch.Tensor]] | None,
                   poses_ts: Sequence[torch.Tensor], K: torch.Tensor, weights: LossWeights,
                   alpha_s: float = 0.0, stereo: tuple[torch.Tensor, float | torch.Tensor] | None = None,
                   reprojection: str = "inside_mean", fc_region: str = "occluded", flow_scales: int | None = None
                   ) -> tuple[torch.Tensor, LossTerms]:
    """All loss terms of one batch of snippets, and the weighted total (docs/method.md, section 4).

    Args:
        target: (B, 3, H, W) I_t. sources: list of (B, 3, H, W) I_s.
        disp_target: 4 disparities of I_t (finest first, (B, 1 or 2, H/2^l, W/2^l); depth = 1/disp;
            with 2 channels the second is the stereo partner's).
        disp_sources: per source, its 4 disparities. (disp_target may be None when no term
            needs depth, disp_sources when :func:`needs_source_depth` says so.)
        flows_ts, flows_st: per source, 4 flows F_{t->s} and F_{s->t} in pixels of each scale; None
            before a flow network exists (stage 1): then V = 1 and S = 0, and the terms that need
            flow (fvs, fs, dc, mc, fc) must have weight 0.
        poses_ts: per source, (B, 4, 4) T_{t->s}. K: (B, 3, 3) at full resolution.
        weights: :class:`LossWeights`. alpha_s: moving-mask sharpness.
        stereo: optional ``(image_right (B,3,H,W), baseline)``: adds the stereo terms, using the
            second disparity channel of disp_target as the right image's; baseline is a number or
            a (B,) tensor of each sample's signed baseline (see :func:`epc.geometry.stereo_transform`).
        reprojection: how L_vs(D) combines the sources where no flow exists (stage 1), see
            :func:`rigid_view_synthesis_without_flow`.
        fc_region: where L_fc applies, see :func:`flow_consistency_region`.
        flow_scales: L_vs(F) and L_s(F) on the finest this many scales only (None: all, the paper's).

    Returns:
        (total, LossTerms). The total is
        sum_l [dvs L_vs(D) + fvs L_vs(F) + 2^l ds L_s(D) + 2^l fs L_s(F) + dc L_dc + mc L_mc + fc L_fc
               + cvs L_vs(I_c) + cs L_s(I_c) + lr L_lr].
        Terms whose weight is 0 are not computed (reported as 0).
    """
    num_scales = len(disp_target) if disp_target is not None else len(flows_ts[0])
    _check_inputs(weights, disp_target, disp_sources, flows_ts, stereo)
    # The regime: the terms each scale adds to L_s(D), the flow's photometric terms and the stereo terms.
    if flows_ts is None:                                  # stage 1
        regime = partial(_terms_without_flow, reprojection=reprojection)
    elif needs_source_depth(weights, with_flow=True):     # the full HMP (the rounds' depth stages)
        regime = partial(_hmp_terms, alpha_s=alpha_s, fc_region=fc_region)
    elif weights.fc != 0:                                 # L_fc alone (the rounds' flow stages)
        regime = partial(_flow_consistency_terms, fc_region=fc_region)
    else:                                                 # none (stage 2)
        regime = None
    zero = target.new_zeros(())
    sums = {f.name: zero for f in fields(LossTerms)}
    total = zero
    right = stereo[0] if stereo is not None else None
    for scale in _scales(target, sources, right, disp_target, disp_sources, flows_ts, flows_st, K, num_scales):
        terms = dict.fromkeys(sums, zero)
        if weights.ds != 0:
            with scope("loss.ds"):
                terms["ds"] = 2 ** scale.level * disparity_smoothness(scale.disp[:, :1], scale.image)
        if scale.flows_ts is not None:
            terms.update(_flow_photometric_scale_terms(scale, weights, flow_scales))
        if regime is not None:
            terms.update(regime(scale, poses_ts, weights))
        if stereo is not None and (weights.cvs != 0 or weights.cs != 0 or weights.lr != 0):
            with scope("loss.stereo"):
                terms.update(stereo_terms(scale.image, scale.right, scale.disp, scale.K, stereo[1]))
        for name, value in terms.items():   # LossTerms' order, scale by scale
            sums[name] = sums[name] + value
            total = total + getattr(weights, name) * value
    return total, LossTerms(**sums)


def stereo_terms(image_left: torch.Tensor, image_right: torch.Tensor, disparities: torch.Tensor, K: torch.Tensor,
                 baseline: float | torch.Tensor) -> dict[str, torch.Tensor]:
    """Stereo losses for the left image and its right partner at one scale.

    disparities: (B, 2, H, W): the left and the right image's disparity (both from the left image).
    baseline: a number or (B,) signed baselines (the partner at x = +baseline).
    Returns {"cvs": view synthesis of each image from the other through the rigid stereo flow,
    masked by the visibility of that flow; "cs": smoothness of the right disparity;
    "lr": |disp_left - disp_right sampled at the left pixels' matches|, masked}.
    """
    disp_l, disp_r = disparities[:, :1], disparities[:, 1:2]
    B = image_left.shape[0]
    T_lr = stereo_transform(baseline, B, image_left.dtype, image_left.device)
    flow_lr, _ = epc_ops.rigid_flow(1 / disp_l, K, T_lr)
    flow_rl, _ = epc_ops.rigid_flow(1 / disp_r, K, invert_transform(T_lr))
    V_l, V_r = epc_ops.visibility(flow_rl), epc_ops.visibility(flow_lr)
    cvs = view_synthesis_loss(image_left, epc_ops.warp(image_right, flow_lr)[0], V_l) \
        + view_synthesis_loss(image_right, epc_ops.warp(image_left, flow_rl)[0], V_r)
    lr = masked_mean((disp_l - epc_ops.warp(disp_r, flow_lr, "border")[0]).abs(), V_l)
    return {"cvs": cvs, "cs": disparity_smoothness(disp_r, image_right), "lr": lr}
