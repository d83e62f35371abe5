import torch

from epc.hmp import parse_motion
from scenes import plane_scene


def test_static_scene_has_no_dynamic_motion():
    scene = plane_scene(camera_shift=2.0)
    parsed = parse_motion(scene.depth, scene.depth, scene.flow_ts, scene.flow_st, scene.K, scene.T, alpha_s=0.5)
    torch.testing.assert_close(parsed.rigid_flow, scene.flow_ts)
    torch.testing.assert_close(parsed.dynamic_motion, torch.zeros_like(parsed.dynamic_motion))
    assert parsed.moving_mask.abs().max() < 1e-9
    # Background motion: every point moves by the camera's translation.
    expected = torch.tensor([2.0, 0.0, 0.0], dtype=torch.float64).view(1, 3, 1, 1).expand(1, 3, 16, 24)
    torch.testing.assert_close(parsed.background_motion, expected)
    torch.testing.assert_close(parsed.projected_depth, scene.depth)
    torch.testing.assert_close(parsed.sampled_depth, scene.depth)


def test_moving_object_shows_its_3d_motion_and_a_high_mask():
    scene = plane_scene(camera_shift=2.0, object_motion=1.5)
    parsed = parse_motion(scene.depth, scene.depth, scene.flow_ts, scene.flow_st, scene.K, scene.T, alpha_s=2.0)
    inside = scene.object_mask[0, 0] & (parsed.visibility[0, 0] > 0.99)
    assert inside.sum() >= 20
    motion = parsed.dynamic_motion[0]
    torch.testing.assert_close(motion[0][inside], torch.full((int(inside.sum()),), 1.5, dtype=torch.float64))
    torch.testing.assert_close(motion[1:, inside], torch.zeros(2, int(inside.sum()), dtype=torch.float64))
    background = ~scene.object_mask[0, 0]
    assert motion[:, background].abs().max() < 1e-9
    assert parsed.moving_mask[0, 0][inside].min() > 0.95          # 1 - exp(-2 * 1.5)
    assert parsed.moving_mask[0, 0][background].max() < 1e-9
    assert torch.equal(parsed.moving(3.0)[0, 0].bool(), torch.zeros_like(inside))   # 1.5 m < threshold 3
    assert torch.equal(parsed.moving(threshold=1.0)[0, 0][inside].bool(), torch.ones_like(inside[inside]))


def test_occluded_pixels_are_not_visible():
    scene = plane_scene(camera_shift=2.0)
    flow_st = torch.zeros_like(scene.flow_st)
    flow_st[:, 0] = 3.0   # the source content moves 3 px right: target columns 0-2 receive nothing
    parsed = parse_motion(scene.depth, scene.depth, scene.flow_ts, flow_st, scene.K, scene.T, alpha_s=0.0)
    assert torch.all(parsed.visibility[..., :3] == 0) and torch.all(parsed.visibility[..., 3:] == 1)
    assert torch.all(parsed.dynamic_motion[..., :3] == 0)   # M_d is masked by V
    assert not parsed.visibility.requires_grad


def test_alpha_zero_gives_no_moving_mask():
    scene = plane_scene(object_motion=2.0)
    parsed = parse_motion(scene.depth, scene.depth, scene.flow_ts, scene.flow_st, scene.K, scene.T, alpha_s=0.0)
    assert torch.all(parsed.moving_mask == 0)


def test_channel_norm_matches_vector_norm_and_has_a_zero_gradient_at_zero():
    from epc.hmp import channel_norm
    v = torch.randn(2, 3, 4, 5, dtype=torch.float64)
    v[0, :, 1, 2] = 0
    v.requires_grad_()
    torch.testing.assert_close(channel_norm(v), torch.linalg.vector_norm(v, dim=1, keepdim=True))
    grad, = torch.autograd.grad(channel_norm(v).sum(), v)
    assert torch.isfinite(grad).all() and (grad[0, :, 1, 2] == 0).all()
    torch.testing.assert_close(grad[1], (v / torch.linalg.vector_norm(v, dim=1, keepdim=True))[1].detach())
