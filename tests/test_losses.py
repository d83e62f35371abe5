import pytest
import torch

import epc_ops
from epc_ops import reference
from epc_ops.bench import monodepth2_structural_cost
from epc import losses
from epc.geometry import pose_vec_to_mat
from epc.hmp import parse_motion
from epc.losses import LossWeights, snippet_losses
from epc.models import DepthNet, MotionNet, OptFlowNet
from op_specs import camera
from scenes import plane_scene


def textured(B=1, H=16, W=24, dtype=torch.float64):
    ys, xs = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    base = torch.stack([torch.sin(xs * 0.7) * torch.cos(ys * 0.5), torch.cos(xs * 0.3 + ys * 0.2), torch.sin(ys * 0.9)])
    return (0.5 + 0.4 * base).unsqueeze(0).expand(B, 3, H, W).contiguous()


def test_ssim_and_structural_cost():
    x = torch.rand(2, 3, 10, 12, dtype=torch.float64)
    torch.testing.assert_close(reference.ssim(x, x), torch.ones(2, 3, 10, 12, dtype=torch.float64))
    assert losses.structural_cost(x, x).abs().max() < 1e-12
    y = x + 0.1 * torch.randn_like(x)
    assert losses.structural_cost(x, y).min() > 0


def test_structural_cost_is_monodepth2s_formula():
    # The operator and its reference against the textbook F.pad + avg_pool2d SSIM (the benchmark's peer).
    x = torch.rand(2, 3, 9, 13, dtype=torch.float64)
    y = (x + 0.2 * torch.randn_like(x)).clamp(0, 1)
    expected = monodepth2_structural_cost(x, y)
    torch.testing.assert_close(reference.structural_cost(x, y), expected)
    torch.testing.assert_close(losses.structural_cost(x, y), expected)


def test_view_synthesis_is_zero_for_perfect_synthesis_and_respects_the_mask():
    image = torch.rand(1, 3, 8, 9, dtype=torch.float64)
    mask = torch.zeros(1, 1, 8, 9, dtype=torch.float64)
    mask[..., :, :4] = 1
    assert losses.view_synthesis_loss(image, image, mask) < 1e-12
    broken = image.clone()
    broken[..., :, 6:] = 1 - broken[..., :, 6:]     # wrong only where the mask is 0 (3x3 SSIM reaches column 5)
    assert losses.view_synthesis_loss(image, broken, mask) < 1e-12
    assert losses.view_synthesis_loss(image, broken, torch.ones_like(mask)) > 0.05


def test_second_order_smoothness_is_zero_for_constant_and_linear_fields():
    image = torch.rand(1, 3, 12, 14, dtype=torch.float64)
    ys, xs = torch.meshgrid(torch.arange(12.0, dtype=torch.float64), torch.arange(14.0, dtype=torch.float64), indexing="ij")
    for field in (torch.full((1, 1, 12, 14), 3.0, dtype=torch.float64), (2 * xs - 3 * ys + 1)[None, None]):
        assert losses.edge_aware_smoothness(field, image) < 1e-12
    quadratic = (xs ** 2)[None, None].requires_grad_()
    value = losses.edge_aware_smoothness(quadratic, image)
    assert value > 0
    (grad,) = torch.autograd.grad(value, quadratic)
    assert grad.abs().sum() > 0


def test_smoothness_is_weaker_across_image_edges():
    bumpy = torch.zeros(1, 1, 10, 10, dtype=torch.float64)
    bumpy[..., :, 5] = 1.0
    flat = torch.full((1, 3, 10, 10), 0.5, dtype=torch.float64)
    edge = flat.clone()
    edge[..., :, 5] = 1.0
    assert losses.edge_aware_smoothness(bumpy, edge) < 0.1 * losses.edge_aware_smoothness(bumpy, flat)


def test_disparity_smoothness_is_scale_invariant_and_flow_is_divided_by_20():
    image = torch.rand(1, 3, 9, 11, dtype=torch.float64)
    disp = torch.rand(1, 1, 9, 11, dtype=torch.float64) + 0.1
    torch.testing.assert_close(losses.disparity_smoothness(disp, image), losses.disparity_smoothness(5 * disp, image))
    flow = torch.randn(1, 2, 9, 11, dtype=torch.float64)
    torch.testing.assert_close(losses.flow_smoothness(flow, image), losses.edge_aware_smoothness(flow / 20, image))


def test_consistency_terms_vanish_on_a_consistent_scene_and_not_otherwise():
    scene = plane_scene(camera_shift=2.0)
    parsed = parse_motion(scene.depth, scene.depth, scene.flow_ts, scene.flow_st, scene.K, scene.T, alpha_s=0.0)
    mask = parsed.visibility * (1 - parsed.moving_mask)
    assert losses.depth_consistency(parsed, mask) < 1e-12
    assert losses.masked_mean(losses.flow_difference(scene.flow_ts, parsed.rigid_flow), mask) < 1e-12
    wrong_depth = parse_motion(scene.depth, 1.2 * scene.depth, scene.flow_ts, scene.flow_st, scene.K, scene.T, 0.0)
    assert losses.depth_consistency(wrong_depth, mask) > 1.0
    moving = plane_scene(camera_shift=2.0, object_motion=1.0)
    assert losses.masked_mean(losses.flow_difference(moving.flow_ts, parsed.rigid_flow), mask) > 0.1
    # Occluded-region consistency looks only where V = 0.
    occluded = 1 - parsed.visibility
    assert occluded.sum() > 0
    flow = scene.flow_ts.clone()
    flow[..., :, :10] += 5.0   # wrong only where the pixels are visible
    assert losses.masked_mean(losses.flow_difference(flow, parsed.rigid_flow), occluded) < 1e-12


def test_weights_from_the_paper_vector():
    w = LossWeights.from_vector([1, 0, 1, 0, 0.05, 0.25, 0])
    assert (w.dvs, w.fvs, w.ds, w.fs, w.dc, w.mc, w.fc, w.cvs, w.cs) == (1, 0, 1, 0, 0.05, 0.25, 0, 4, 10)
    with pytest.raises(ValueError, match="7 lambdas"):
        LossWeights.from_vector([1, 0, 1])


def _shifted_snippet(shift=3, Z=2.0):
    """A fronto-parallel plane at depth Z seen by a camera translating along x: source 0 shows the
    target's content shifted by -shift pixels, source 1 by +shift, so the target's first `shift`
    columns fall outside source 0 and its last ones outside source 1."""
    H, W = 16, 40
    wide = textured(1, H, W + 2 * shift)
    target, sources = wide[..., shift:shift + W], [wide[..., 2 * shift:], wide[..., :W]]
    K = camera(1, H, W, torch.float64)
    tx = shift * Z / K[0, 0, 0].item()
    poses = []
    for sign in (-1, 1):
        T = torch.eye(4, dtype=torch.float64)[None].clone()
        T[0, 0, 3] = sign * tx
        poses.append(T)
    return target, sources, torch.full((1, 1, H, W), Z, dtype=torch.float64), K, poses


def test_minimum_reprojection_takes_the_source_that_sees_each_pixel():
    target, sources, depth, K, poses = _shifted_snippet()
    rvs = losses.rigid_view_synthesis_without_flow
    # Right depth: every pixel is seen by one source at least, so the minimum is exactly 0; the
    # in-view mean is not (SSIM windows next to the out-of-view columns reach the zero padding) ...
    assert rvs(target, sources, depth, K, poses, "min") < 1e-12
    assert rvs(target, sources, depth, K, poses, "inside_mean") > 0.005
    # ... and any other depth costs more.
    for wrong in (0.7, 1.5):
        assert rvs(target, sources, depth * wrong, K, poses, "min") > 0.01
    # Each pixel's gradient comes from the source it takes: where source 0 matches exactly, a garbage
    # source 1 (and its pose) receives none.
    pose_1 = poses[1].clone().requires_grad_()
    garbage = torch.rand_like(sources[1])
    value = rvs(target, [target, garbage], depth, K, [torch.eye(4, dtype=torch.float64)[None], pose_1], "min")
    value.backward()
    assert value < 1e-12 and pose_1.grad.abs().max() == 0
    with pytest.raises(ValueError, match="reprojection must be one of"):
        rvs(target, sources, depth, K, poses, "median")


def test_minimum_reprojection_weighs_as_the_sum_over_sources_when_they_agree():
    torch.manual_seed(0)
    image, other = torch.rand(2, 1, 3, 12, 16, dtype=torch.float64)
    K = camera(1, 12, 16, torch.float64)
    still = [torch.eye(4, dtype=torch.float64)[None]] * 2
    depth = torch.full((1, 1, 12, 16), 3.0, dtype=torch.float64)
    rvs = losses.rigid_view_synthesis_without_flow
    torch.testing.assert_close(rvs(image, [other, other], depth, K, still, "min"),
                               rvs(image, [other, other], depth, K, still, "inside_mean"))


@pytest.fixture(scope="module")
def tiny_nets():
    torch.manual_seed(0)
    flow_net = OptFlowNet(width=1 / 8)
    with torch.no_grad():   # its flow heads start at zero; a trained net's flow is not zero or smooth
        for head in [d.flow for d in flow_net.decoders] + [flow_net.context[-1]]:
            head.weight.normal_(0, 0.05)
    return DepthNet(width=1 / 16), MotionNet(width=1 / 8), flow_net


def _run(nets, weights, alpha_s=0.01, stereo=False):
    depth_net, motion_net, flow_net = nets
    for net in nets:
        net.zero_grad(set_to_none=True)
    torch.manual_seed(1)
    frames = [torch.rand(1, 3, 32, 48) for _ in range(3)]
    target, sources = frames[1], [frames[0], frames[2]]
    disp_t = depth_net(target)
    disp_s = [depth_net(s) for s in sources]
    poses = motion_net(torch.cat([target] + sources, 1))
    T = [pose_vec_to_mat(poses[:, k]) for k in range(2)]
    both = [flow_net.forward_both(target, s) for s in sources]
    K = camera(1, 32, 48, torch.float32)
    total, terms = snippet_losses(target, sources, disp_t, disp_s, [f for f, _ in both], [b for _, b in both],
                                  T, K, weights, alpha_s=alpha_s)
    total.backward()
    return total, terms


def _has_grad(net):
    return any(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())


ONLY = {name: LossWeights(**{k: (1.0 if k == name else 0.0) for k in
                             ["dvs", "fvs", "ds", "fs", "dc", "mc", "fc", "cvs", "cs", "lr"]})
        for name in ["dvs", "fvs", "ds", "fs", "dc", "mc", "fc"]}


@pytest.mark.parametrize("term, depth, motion, flow", [
    ("dvs", True, True, False),   # no gradient into OptFlowNet through the mask V (1 - S)
    ("ds", True, False, False),
    ("fvs", False, False, True),
    ("fs", False, False, True),
    ("dc", True, True, False),    # flow held fixed: depth and motion are guided by it
    ("mc", True, True, False),
    ("fc", False, False, True),   # rigid flow held fixed: flow is guided by depth
])
def test_each_term_trains_exactly_the_networks_it_should(tiny_nets, term, depth, motion, flow):
    total, terms = _run(tiny_nets, ONLY[term])
    assert torch.isfinite(total) and getattr(terms, term) > 0
    assert (_has_grad(tiny_nets[0]), _has_grad(tiny_nets[1]), _has_grad(tiny_nets[2])) == (depth, motion, flow)


def test_total_is_the_weighted_multiscale_sum(tiny_nets):
    weights = LossWeights.from_vector([1, 1, 1, 1, 0.05, 0.25, 0.005])
    total, terms = _run(tiny_nets, weights)
    expected = sum(getattr(weights, name) * value for name, value in terms.as_dict().items())
    torch.testing.assert_close(total, expected)
    assert terms.cvs == 0 and terms.cs == 0   # no stereo partner given


def test_flow_consistency_alone_skips_the_hmp_and_gives_the_same_value_and_gradient(tiny_nets):
    # Stage 3b's weights: L_fc needs the rigid flow and V only (no source depth, no HMP).
    weights = LossWeights.from_vector([0, 1, 0, 1, 0, 0, 0.005])
    assert not losses.needs_source_depth(weights, with_flow=True)
    assert losses.needs_source_depth(LossWeights.from_vector([1, 0, 1, 0, 0.05, 0.25, 0]), with_flow=True)
    assert not losses.needs_source_depth(LossWeights.from_vector([1, 0, 1, 0, 0, 0, 0]), with_flow=False)
    _, short = _run(tiny_nets, weights)
    short_grad = [p.grad.clone() for p in tiny_nets[2].parameters() if p.grad is not None]
    _, full = _run(tiny_nets, LossWeights.from_vector([1e-30, 1, 0, 1, 0, 0, 0.005]))   # takes the HMP path
    full_grad = [p.grad.clone() for p in tiny_nets[2].parameters() if p.grad is not None]
    torch.testing.assert_close(short.fc, full.fc)
    assert short.fc > 0
    for a, b in zip(short_grad, full_grad):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)


def test_stereo_terms_vanish_for_a_perfect_stereo_pair():
    # A plane at depth Z: the right image is the left one shifted by the disparity fx * b / Z.
    K = camera(1, 16, 48, torch.float64)
    baseline, Z = 0.54, 2.0
    shift = K[0, 0, 0].item() * baseline / Z
    left = textured(1, 16, 48 + 8)
    right = epc_ops.warp(left, torch.stack([torch.full((1, 16, 56), shift, dtype=torch.float64),
                                             torch.zeros(1, 16, 56, dtype=torch.float64)], 1))[0]
    left, right = left[..., :48], right[..., :48]
    disparities = torch.full((1, 2, 16, 48), 1 / Z, dtype=torch.float64)
    terms = losses.stereo_terms(left, right, disparities, K, baseline)
    assert terms["lr"] < 1e-9 and terms["cs"] < 1e-9
    assert terms["cvs"] < 0.02
    wrong = losses.stereo_terms(left, right, torch.full_like(disparities, 1 / (2 * Z)), K, baseline)
    assert wrong["cvs"] > 2 * terms["cvs"] + 0.02


@pytest.mark.parametrize("size", [(16, 24), (18, 26), (9, 13)], ids=str)
def test_pyramid_is_area_interpolation(size):
    # Sides divisible by 2^s take avg_pool2d, the others F.interpolate: the same numbers either way.
    image = torch.rand(2, 3, *size)
    H, W = size
    for s, level in enumerate(losses._pyramid(image, 4)):
        expected = image if s == 0 else torch.nn.functional.interpolate(image, size=(H >> s, W >> s), mode="area")
        torch.testing.assert_close(level, expected, rtol=0, atol=1e-6)


def test_batched_flow_terms_equal_one_call_per_source_and_direction():
    # The flow stage's photometric terms run every flow of a scale through one operator call; the
    # numbers must be those of the per-pair formula: each direction masked by its own frame's visibility,
    # each masked mean normalised by its own mask, the smoothness summed over pairs.
    torch.manual_seed(3)
    B, H, W = 2, 16, 24
    I_t = torch.rand(B, 3, H, W)
    sources = [torch.rand(B, 3, H, W) for _ in range(2)]
    f_ts = [(4 * torch.randn(B, 2, H, W)).requires_grad_() for _ in range(2)]
    f_st = [(4 * torch.randn(B, 2, H, W)).requires_grad_() for _ in range(2)]
    fvs, fs, vis = losses.flow_photometric_terms(I_t, sources, f_ts, f_st)
    expect_fvs = expect_fs = 0
    for I_s, a, b in zip(sources, f_ts, f_st):
        V_t, V_s = epc_ops.visibility(b), epc_ops.visibility(a)
        expect_fvs = expect_fvs + losses.view_synthesis_loss(I_t, epc_ops.warp(I_s, a)[0], V_t) \
            + losses.view_synthesis_loss(I_s, epc_ops.warp(I_t, b)[0], V_s)
        expect_fs = expect_fs + losses.flow_smoothness(a, I_t) + losses.flow_smoothness(b, I_s)
    torch.testing.assert_close(fvs, expect_fvs)
    torch.testing.assert_close(fs, expect_fs)
    for V, b in zip(vis, f_st):
        torch.testing.assert_close(V, epc_ops.visibility(b))
    grads = torch.autograd.grad(fvs + fs, f_ts + f_st)
    expect = torch.autograd.grad(expect_fvs + expect_fs, f_ts + f_st)
    for g, e in zip(grads, expect):
        torch.testing.assert_close(g, e)
    # a wrong normalisation (one mask sum over the whole batch) gives another number here
    assert not torch.allclose(fvs, 4 * losses.masked_mean(
        losses.structural_cost(torch.cat([I_t, I_t, *sources]),
                               epc_ops.warp(torch.cat([*sources, I_t, I_t]), torch.cat(f_ts + f_st))[0]),
        epc_ops.visibility(torch.cat(f_st + f_ts))))


def test_optflownet_with_a_list_of_sources_equals_one_call_per_source():
    torch.manual_seed(0)
    net = OptFlowNet(width=0.25).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    t, a, b = (torch.rand(2, 3, 64, 96) for _ in range(3))
    with torch.no_grad():
        forward, backward = net(t, [a, b], both_directions=True)
        one_way = net(t, [a, b])
        for s in range(4):
            torch.testing.assert_close(forward[s], torch.cat([net(t, a)[s], net(t, b)[s]]))
            torch.testing.assert_close(backward[s], torch.cat([net(a, t)[s], net(b, t)[s]]))
            torch.testing.assert_close(one_way[s], forward[s])


def test_flow_consistency_region_adds_the_pixels_the_rigid_flow_carries_out_of_view():
    H, W = 4, 5
    visibility = torch.ones(1, 1, H, W)
    visibility[0, 0, 1, 2] = 0.25                       # partly occluded inside the view
    rigid = torch.zeros(1, 2, H, W)
    rigid[:, 0] = -1.5                                  # every pixel moves 1.5 px left: columns 0 and 1 leave
    paper = losses.flow_consistency_region(visibility, rigid, "occluded")
    wider = losses.flow_consistency_region(visibility, rigid, "occluded_or_out_of_view")
    expect_paper = torch.zeros(1, 1, H, W)
    expect_paper[0, 0, 1, 2] = 0.75
    torch.testing.assert_close(paper, expect_paper)
    expect_wider = expect_paper.clone()
    expect_wider[0, 0, :, :2] = 1.0                     # x + u = -1.5, -0.5 < 0; column 2 lands on 0.5
    torch.testing.assert_close(wider, expect_wider)
    torch.testing.assert_close(losses.flow_consistency_region(visibility, rigid, "all"), torch.ones(1, 1, H, W))
    with pytest.raises(ValueError, match="fc_region"):
        losses.flow_consistency_region(visibility, rigid, "everywhere")
