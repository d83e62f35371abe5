import torch

import epc_ops
from op_specs import camera, small_motion


def test_identity_motion_gives_zero_flow_and_the_same_depth():
    depth = 1 + torch.rand(2, 1, 6, 9, dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    flow, z = epc_ops.rigid_flow(depth, camera(2, 6, 9, torch.float64), T)
    torch.testing.assert_close(flow, torch.zeros_like(flow))
    torch.testing.assert_close(z, depth)


def test_sideways_translation_gives_disparity():
    # Camera moves by tx: a point at depth Z moves by -fx * tx / Z pixels, vertically not at all.
    depth = 2 + 10 * torch.rand(1, 1, 5, 8, dtype=torch.float64)
    K = camera(1, 5, 8, torch.float64)
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, 0, 3] = 0.54
    flow, z = epc_ops.rigid_flow(depth, K, T)
    torch.testing.assert_close(flow[:, 0], K[0, 0, 0] * 0.54 / depth[:, 0])
    torch.testing.assert_close(flow[:, 1], torch.zeros_like(flow[:, 1]))
    torch.testing.assert_close(z, depth)


def test_3x4_and_4x4_transforms_agree():
    depth = 1 + torch.rand(2, 1, 4, 5)
    K, T = camera(2, 4, 5, torch.float32), small_motion(2, torch.float32)
    a = epc_ops.rigid_flow(depth, K, T)
    b = epc_ops.rigid_flow(depth, K, T[:, :3])
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def test_points_behind_the_camera_are_clamped_without_z_gradient():
    depth = torch.full((1, 1, 3, 3), 2.0, dtype=torch.float64, requires_grad=True)
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, 2, 3] = -5.0          # moves every point 5 m behind the camera
    flow, z = epc_ops.rigid_flow(depth, camera(1, 3, 3, torch.float64), T)
    assert torch.all(z == 1e-3) and torch.isfinite(flow).all()
    (grad,) = torch.autograd.grad(z.sum(), depth)
    assert torch.all(grad == 0)
