"""The stereo terms (view synthesis of each image from the other, smoothness of the right
disparity, left-right consistency) against tests/equations.py, at one scale and summed over the
four scales of the full loss (no 2^l on them, unlike L_s(D)). The baseline is given per sample."""
import torch

import equations as eq
from epc import losses
from epc.losses import LossWeights, snippet_losses
from op_specs import camera

B, H, W = 2, 32, 40
TOL = dict(rtol=1e-9, atol=1e-12)


def _scene(seed=0):
    g = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    base = 0.5 + 0.3 * torch.sin(0.5 * xs + 0.3 * ys)[None, None]
    left = (base + 0.15 * torch.rand(B, 3, H, W, generator=g, dtype=torch.float64)).clamp(0, 1)
    right = (base.roll(-2, 3) + 0.15 * torch.rand(B, 3, H, W, generator=g, dtype=torch.float64)).clamp(0, 1)
    disparities = [0.1 + 0.2 * torch.rand(B, 2, H >> l, W >> l, generator=g, dtype=torch.float64) for l in range(4)]
    baseline = torch.full((B,), 0.54, dtype=torch.float64)
    return left, right, disparities, camera(B, H, W, torch.float64), baseline


def test_stereo_terms_at_one_scale_are_the_equations():
    left, right, disparities, K, baseline = _scene()
    d_code = disparities[0].clone().requires_grad_()
    d_eq = disparities[0].clone().requires_grad_()
    got = losses.stereo_terms(left, right, d_code, K, baseline)
    want = eq.stereo_terms(left, right, d_eq, K, 0.54)
    for name in ("cvs", "cs", "lr"):
        torch.testing.assert_close(got[name], want[name], **TOL)
        assert want[name] > 1e-3
        torch.testing.assert_close(torch.autograd.grad(got[name], d_code, retain_graph=True)[0],
                                   torch.autograd.grad(want[name], d_eq, retain_graph=True)[0],
                                   rtol=1e-7, atol=1e-10)
    # The matches move 1.3 to 3.8 pixels: the left image's visibility is partial.
    V_l = eq.visibility(eq.rigid(1 / disparities[0][:, 1:2], K, _translation(0.54))[0])
    assert (V_l == 0).any() and ((V_l > 0) & (V_l < 1)).any() and (V_l == 1).any()


def _translation(tx, ty=0.0, tz=0.0):
    T = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    T[:, :3, 3] = torch.tensor([tx, ty, tz], dtype=torch.float64)
    return T


def test_the_left_image_moves_left_in_the_right_camera():
    # A point at depth Z appears fx * b / Z pixels further left in the right image: the stereo view
    # synthesis is exact for a right image built that way and not for the opposite sign.
    K = camera(1, H, W, torch.float64)
    fx, Z, b = K[0, 0, 0].item(), 3.0, 0.54
    shift = fx * b / Z
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W + 8, dtype=torch.float64),
                            indexing="ij")
    wide = (0.5 + 0.4 * torch.sin(0.6 * xs) * torch.cos(0.4 * ys)).expand(1, 3, H, W + 8)
    flow = torch.stack([torch.full_like(xs, shift), torch.zeros_like(xs)])[None]
    left, right = wide[..., 4:4 + W], eq.sample(wide, flow, "zeros")[..., 4:4 + W]    # right(x) = left(x + shift)
    disp = torch.full((1, 2, H, W), 1 / Z, dtype=torch.float64)
    good = losses.stereo_terms(left, right, disp, K, torch.full((1,), b, dtype=torch.float64))
    bad = losses.stereo_terms(right, left, disp, K, torch.full((1,), b, dtype=torch.float64))
    assert good["lr"] < 1e-12 and good["cvs"] < 0.03 and bad["cvs"] > 2 * good["cvs"] + 0.05


def test_stereo_terms_are_summed_over_scales_in_the_full_loss():
    left, right, disparities, K, baseline = _scene(1)
    g = torch.Generator().manual_seed(2)
    sources = [torch.rand(B, 3, H, W, generator=g, dtype=torch.float64) for _ in range(2)]
    # (not a pure x-translation: matches exactly on row 0 would be inside or not by rounding)
    poses = [_translation(0.1, 0.02, 0.05), _translation(-0.1, -0.01, 0.1)]
    weights = LossWeights.from_vector([1, 0, 1, 0, 0, 0, 0], cvs=4, cs=10, lr=0.5)
    total, terms = snippet_losses(left, sources, disparities, None, None, None, poses, K, weights,
                                  stereo=(right, baseline), reprojection="inside_mean")
    want = {"cvs": 0.0, "cs": 0.0, "lr": 0.0}
    for l in range(4):
        t = eq.stereo_terms(eq.area_down(left, l), eq.area_down(right, l), disparities[l], eq.scaled_K(K, l), 0.54)
        for name in want:
            want[name] = want[name] + t[name]
    for name in want:
        torch.testing.assert_close(getattr(terms, name), want[name], **TOL)
    dvs = eq.stage1_view_synthesis(left, sources, [d[:, :1] for d in disparities], poses, K, "inside_mean")
    ds = sum(2 ** l * eq.disparity_smoothness(disparities[l][:, :1], eq.area_down(left, l)) for l in range(4))
    torch.testing.assert_close(total, dvs + ds + 4 * want["cvs"] + 10 * want["cs"] + 0.5 * want["lr"], **TOL)
