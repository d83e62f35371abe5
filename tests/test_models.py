import pytest
import torch

import epc_ops
from epc import geometry
from epc.models import DepthNet, MotionNet, OptFlowNet, count_parameters, unit_features


def test_paper_configuration_parameter_counts():
    depth_motion = count_parameters(DepthNet()) + count_parameters(MotionNet())
    assert abs(depth_motion - 33.2e6) <= 0.03 * 33.2e6, depth_motion   # the paper's 33.2M
    flow = count_parameters(OptFlowNet())
    assert abs(flow - 5.1e6) <= 0.03 * 5.1e6, flow                      # the paper's 5.1M (5,134,324)


def test_width_multiplier_shrinks_every_network():
    for net in (DepthNet, MotionNet, OptFlowNet):
        assert count_parameters(net(width=0.25)) < count_parameters(net()) / 8


def test_depthnet_scales_and_range():
    net = DepthNet(width=0.125, max_disp=0.3, min_disp=0.0)
    disps = net(torch.randn(2, 3, 64, 96))
    assert [tuple(d.shape) for d in disps] == [(2, 1, 64 >> s, 96 >> s) for s in range(4)]
    for d in disps:
        assert d.min() >= 0 and d.max() <= 0.3


def test_depthnet_stereo_outputs_and_batch_norm():
    net = DepthNet(width=0.125, batch_norm=True, outputs=2)
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    disps = net(torch.randn(2, 3, 32, 48))
    assert disps[0].shape == (2, 2, 32, 48) and disps[3].shape == (2, 2, 4, 6)


def test_motionnet_outputs_small_poses_per_source():
    poses = MotionNet(width=0.25)(torch.randn(3, 9, 64, 96))
    assert poses.shape == (3, 2, 6)
    with pytest.raises(ValueError, match="9 channels"):
        MotionNet(width=0.25)(torch.randn(1, 6, 64, 96))


def test_optflownet_scales_pixels_and_shared_pyramids():
    net = OptFlowNet(width=0.25).eval()
    with torch.no_grad():   # non-zero flow heads (they start at zero), so the outputs differ
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    a, b = torch.rand(1, 3, 64, 128), torch.rand(1, 3, 64, 128)
    flows = net(a, b)
    assert all(f.abs().max() > 0 for f in flows)
    assert [tuple(f.shape) for f in flows] == [(1, 2, 64 >> s, 128 >> s) for s in range(4)]
    forward, backward = net.forward_both(a, b)
    for x, y in zip(forward + backward, flows + net(b, a)):
        torch.testing.assert_close(x, y)


def test_optflownet_runs_the_cpp_operators(monkeypatch):
    calls = {"warp": 0, "cost_volume": 0}
    for name in calls:
        original = getattr(epc_ops, name)

        def counted(*args, _original=original, _name=name, **kwargs):
            calls[_name] += 1
            return _original(*args, **kwargs)

        monkeypatch.setattr(epc_ops, name, counted)
    OptFlowNet(width=0.25)(torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64))
    assert calls == {"warp": 4, "cost_volume": 5}   # levels 6..2; no warp at level 6


@pytest.mark.parametrize("net, size", [(DepthNet(width=0.125), (60, 96)), (OptFlowNet(width=0.25), (64, 100)),
                                       (MotionNet(width=0.25), (4, 96))])
def test_sizes_not_multiple_of_8_are_refused(net, size):
    image = torch.rand(1, 9 if isinstance(net, MotionNet) else 3, *size)
    with pytest.raises(ValueError, match="multiples of 8"):
        net(image, image) if isinstance(net, OptFlowNet) else net(image)


def test_upsample_flow_rescales_vectors():
    flow = torch.ones(1, 2, 4, 6)
    up = geometry.resize_flow(flow, (8, 24))
    assert torch.allclose(up[:, 0], torch.full((1, 8, 24), 4.0)) and torch.allclose(up[:, 1], torch.full((1, 8, 24), 2.0))


def test_untrained_optflownet_predicts_zero_flow_and_its_heads_learn():
    torch.manual_seed(0)
    net = OptFlowNet(width=0.25)
    a, b = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    flows = net(a, b)
    assert all(float(f.abs().max()) == 0.0 for f in flows)
    sum(((f - 1.0) ** 2).mean() for f in flows).backward()
    assert float(net.decoders[-1].flow.weight.grad.abs().max()) > 0
    assert float(net.context[-1].weight.grad.abs().max()) > 0


def test_cosine_cost_volume_ignores_each_pixels_contrast_and_offset():
    # unit_features: a pixel's vector minus its channel mean, at unit length; the cost volume of two
    # such maps is the cosine of the vectors divided by C: 1 / C where they are equal.
    torch.manual_seed(0)
    x = torch.randn(2, 8, 5, 7, dtype=torch.float64)
    gain = torch.rand(2, 1, 5, 7, dtype=torch.float64) * 10 + 0.1
    offset = torch.randn(2, 1, 5, 7, dtype=torch.float64)
    u = unit_features(x)
    close = dict(rtol=1e-5, atol=1e-5)   # exact but for the 1e-6 that guards a flat pixel's division
    torch.testing.assert_close(unit_features(gain * x + offset), u, **close)
    torch.testing.assert_close(u.norm(dim=1), torch.ones(2, 5, 7, dtype=torch.float64), **close)
    centre = epc_ops.cost_volume(u, u, 2)[:, 12]
    torch.testing.assert_close(centre, torch.full_like(centre, 1 / 8), **close)
    # one pixel against its neighbour to the right: the mean-free cosine, computed by hand
    a, b = x[0, :, 2, 3] - x[0, :, 2, 3].mean(), x[0, :, 2, 4] - x[0, :, 2, 4].mean()
    expected = float(a @ b / (a.norm() * b.norm())) / 8
    assert abs(float(epc_ops.cost_volume(u, u, 2)[0, 13, 2, 3]) - expected) < 1e-6


def test_optflownet_cost_volume_choice_changes_the_flow():
    torch.manual_seed(0)
    dot = OptFlowNet(width=0.25, cost="dot")
    cosine = OptFlowNet(width=0.25, cost="cosine")
    cosine.load_state_dict(dot.state_dict())
    with torch.no_grad():
        for p in list(dot.parameters()) + list(cosine.parameters()):
            p.add_(0.05)   # non-zero heads: the same weights, two cost volumes
    a, b = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    assert float((dot(a, b)[0] - cosine(a, b)[0]).abs().max()) > 1e-3
    with pytest.raises(ValueError, match="cost must be one of"):
        OptFlowNet(cost="l2")
    with pytest.raises(ValueError, match="init must be one of"):
        OptFlowNet(init="xavier")


def test_he_initialisation_keeps_the_activation_scale():
    # He's normal: std sqrt(2 / (1 + 0.1^2) / fan_in), biases zero, flow heads zero; torch's default
    # (uniform, a = sqrt(5)) draws a std of 1 / sqrt(3 fan_in) and shrinks the features level by level.
    torch.manual_seed(0)
    net = OptFlowNet(width=0.25, init="he")
    conv = net.decoders[0].layers[0][0]
    fan_in = conv.weight[0].numel()
    assert abs(float(conv.weight.std()) / (2 / 1.01 / fan_in) ** 0.5 - 1) < 0.05
    assert float(conv.bias.abs().max()) == 0.0
    assert all(float(h.weight.abs().max()) == 0 for h in [d.flow for d in net.decoders] + [net.context[-1]])
    image = torch.rand(2, 3, 64, 192)
    with torch.no_grad():
        he_level2 = float(net.features(image)[1].std())
        torch.manual_seed(0)
        default_level2 = float(OptFlowNet(width=0.25, init="pytorch").features(image)[1].std())
    assert he_level2 > 3 * default_level2, (he_level2, default_level2)   # 0.23 against 0.05


def test_motionnet_he_initialisation_keeps_the_feature_scale():
    # He's normal for ReLU: std sqrt(2 / fan_in), biases zero. Through MotionNet's seven stride-2
    # convolutions torch's default leaves features a tenth of He's or less (0.01 against 0.16 on a
    # synthetic snippet): its poses then hardly depend on the input at the start.
    torch.manual_seed(0)
    net = MotionNet(width=0.5, init="he")
    conv = net.features[3][0]
    assert abs(float(conv.weight.std()) / (2 / conv.weight[0].numel()) ** 0.5 - 1) < 0.05
    assert float(conv.bias.abs().max()) == 0.0 and float(net.pose.bias.abs().max()) == 0.0
    frames = torch.rand(2, 9, 64, 192)
    with torch.no_grad():
        he_last = float(net.features(frames).std())
        torch.manual_seed(0)
        default_last = float(MotionNet(width=0.5, init="pytorch").features(frames).std())
    assert he_last > 5 * default_last, (he_last, default_last)
    with pytest.raises(ValueError, match="MotionNet: init must be one of"):
        MotionNet(init="xavier")


def _shifted_pairs(generator, n):
    """n textures I and the pairs (I(x + 4), I(x + 2)), (I(x + 4), I(x + 6)): true flows +2 and -2 px."""
    image = torch.nn.functional.interpolate(torch.rand(n, 3, 16, 18, generator=generator), (64, 72), mode="bicubic",
                                            align_corners=False)
    target = image[..., 4:68]
    return torch.cat([target, target]), torch.cat([image[..., 2:66], image[..., 6:70]])


@pytest.mark.parametrize("cost, init, learns", [("dot", "pytorch", False), ("cosine", "he", True)])
def test_optflownet_learns_to_tell_opposite_shifts_apart_only_from_he_init(cost, init, learns):
    # The same target towards a source shifted one way and one shifted the other: only reading the
    # cost volume separates them. At torch's initialisation the decoders never learn to, and the
    # network answers both pairs with one flow (docs/results.md, "OptFlowNet's initialisation and cost volume").
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(1)
    net = OptFlowNet(width=0.25, cost=cost, init=init)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    truth = torch.tensor([2.0, 2.0, -2.0, -2.0]).view(4, 1, 1)
    for _ in range(100):
        first, second = _shifted_pairs(generator, 2)
        flows = net(first, second)
        loss = sum((f[:, 0] - truth * f.shape[-1] / 64).abs()[:, 4:-4, 4:-4].mean() + f[:, 1].abs().mean()
                   for f in flows)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        u = net(*_shifted_pairs(torch.Generator().manual_seed(99), 2))[0][:, 0, 8:-8, 8:-8]
    towards, away = float(u[:2].mean()), float(u[2:].mean())
    if learns:   # +2.1 / -2.3 to -2.7 px, depending on the thread count's rounding
        assert towards > 1 and away < -1, (towards, away)
    else:
        assert abs(towards - away) < 0.05, (towards, away)


def test_depthnet_he_initialisation_spares_the_disparity_heads():
    # He's normal on every convolution of the encoder and decoder (a transposed convolution's fan in
    # is its input channels x k^2); the heads keep torch's default (std 1 / sqrt(3 fan_in), non-zero
    # biases), whose sigmoids start near 0.5 instead of saturated.
    torch.manual_seed(0)
    net = DepthNet(width=0.25, init="he")
    conv = net.encoder[3][0][0]
    assert abs(float(conv.weight.std()) / (2 / conv.weight[0].numel()) ** 0.5 - 1) < 0.05
    assert float(conv.bias.abs().max()) == 0.0
    deconv = net.upconvs[2][0]
    fan_in = deconv.weight.shape[0] * deconv.weight[0, 0].numel()
    assert abs(float(deconv.weight.std()) / (2 / fan_in) ** 0.5 - 1) < 0.05
    for head in net.predict:
        assert abs(float(head.weight.std()) / (3 * head.weight[0].numel()) ** -0.5 - 1) < 0.25
        assert float(head.bias.abs().max()) > 0
    image = torch.rand(2, 3, 64, 192)
    with torch.no_grad():   # the fifth encoder level (4 x 12 px here): 0.12 against 0.01
        he_level5 = float(_encode(net, image, 5).std())
        torch.manual_seed(0)
        default_level5 = float(_encode(DepthNet(width=0.25, init="pytorch"), image, 5).std())
    assert he_level5 > 5 * default_level5, (he_level5, default_level5)
    with pytest.raises(ValueError, match="DepthNet: init must be one of"):
        DepthNet(init="xavier")


def _encode(net, image, levels):
    for block in net.encoder[:levels]:
        image = block(image)
    return image
