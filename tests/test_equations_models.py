"""The networks' output scalings and sizes, from their heads: disp = max_disp * sigmoid(x) +
min_disp per scale, MotionNet's 0.01 and its (source, 6) layout, OptFlowNet's flows in pixels of
each output scale, and the parameter counts of the paper's configuration (width 1.0)."""
import math

import torch

from epc.models import DepthNet, MotionNet, OptFlowNet, count_parameters


def _conv(cin, cout, k):
    return k * k * cin * cout + cout


def test_depthnet_parameter_count_is_the_dispnet_of_the_method():
    # Encoder: 7 levels of two convs (kernels 7, 5, 3, 3, 3, 3, 3; channels 32 ... 512). Decoder: per
    # level a 3x3 deconv, a 3x3 conv over (deconv, skip, upsampled disparity from the fourth level
    # on) and, on the four finest levels, a 3x3 disparity conv.
    enc = [(32, 7), (64, 5), (128, 3), (256, 3), (512, 3), (512, 3), (512, 3)]
    dec = [512, 512, 256, 128, 64, 32, 16]
    total, cin = 0, 3
    for c, k in enc:
        total += _conv(cin, c, k) + _conv(c, c, k)
        cin = c
    skips = [512, 512, 256, 128, 64, 32, 0]
    for level, c in enumerate(dec):
        total += _conv(cin, c, 3) + _conv(c + skips[level] + (1 if level >= 4 else 0), c, 3)
        if level >= 3:
            total += _conv(c, 1, 3)
        cin = c
    assert count_parameters(DepthNet()) == total == 31_596_900


def test_motionnet_and_optflownet_parameter_counts():
    total, cin = 0, 9
    for c, k in [(16, 7), (32, 5), (64, 3), (128, 3), (256, 3), (256, 3), (256, 3)]:
        total += _conv(cin, c, k)
        cin = c
    total += _conv(256, 12, 1)
    assert count_parameters(MotionNet()) == total == 1_590_668
    assert round((count_parameters(DepthNet()) + total) / 1e4) == 3319        # the paper's 33.2M
    assert count_parameters(OptFlowNet()) == 5_134_324                        # the paper's 5.1M


def test_disparity_is_max_times_sigmoid_plus_min_at_every_scale():
    torch.manual_seed(0)
    net = DepthNet(width=1 / 16, max_disp=0.7, min_disp=0.05)
    biases = [-1.0, 0.3, 1.2, 2.0]           # predict[0] is the coarsest head
    with torch.no_grad():
        for head, b in zip(net.predict, biases):
            head.weight.zero_()
            head.bias.fill_(b)
    disps = net(torch.rand(2, 3, 32, 48))
    for s, d in enumerate(disps):
        assert d.shape == (2, 1, 32 >> s, 48 >> s)
        expected = 0.7 / (1 + math.exp(-biases[3 - s])) + 0.05
        torch.testing.assert_close(d, torch.full_like(d, expected), rtol=1e-6, atol=1e-7)


def test_motionnet_output_is_a_hundredth_of_its_head_per_source():
    net = MotionNet(width=1 / 8)
    head = torch.arange(12, dtype=torch.float32) - 5.0
    with torch.no_grad():
        net.pose.weight.zero_()
        net.pose.bias.copy_(head)
    poses = net(torch.rand(3, 9, 64, 64))
    torch.testing.assert_close(poses, (0.01 * head).view(1, 2, 6).expand(3, 2, 6), rtol=1e-6, atol=1e-8)


def test_flow_outputs_are_in_pixels_of_each_scale():
    # The coarsest decoder predicts a constant c in level-6 pixels (1/64 of the image) and the
    # context network adds d in level-2 pixels (1/4): the outputs at scales 1-3 (levels 3-5) are
    # the motion 64 c full-resolution pixels, 64 c / 2^s pixels at scale s; scale 0 (level 2) adds 4 d.
    torch.manual_seed(0)
    net = OptFlowNet(width=1 / 8)
    c, d = torch.tensor([0.25, -0.125]), torch.tensor([-0.5, 0.75])
    with torch.no_grad():
        net.decoders[0].flow.bias.copy_(c)
        net.context[-1].bias.copy_(d)
    flows = net(torch.rand(1, 3, 64, 128), torch.rand(1, 3, 64, 128))
    for s, f in enumerate(flows):
        assert f.shape == (1, 2, 64 >> s, 128 >> s)
        expected = 64 / 2 ** s * c + (4 * d if s == 0 else 0)
        torch.testing.assert_close(f, expected.view(1, 2, 1, 1).expand_as(f), rtol=1e-6, atol=1e-6)
