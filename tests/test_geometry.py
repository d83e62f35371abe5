import math

import torch

import epc_ops
from epc.geometry import (backproject, euler_to_rotation, interpolate_transform, invert_transform, pose_vec_to_mat,
                          scale_intrinsics, transform_points)
from op_specs import camera


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float64)


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float64)


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)


def test_euler_angles_compose_as_rx_ry_rz():
    angles = torch.tensor([[0.3, -0.2, 0.7], [0.0, 0.5, 0.0]], dtype=torch.float64)
    R = euler_to_rotation(angles)
    for k, (a, b, c) in enumerate(angles.tolist()):
        torch.testing.assert_close(R[k], rot_x(a) @ rot_y(b) @ rot_z(c))
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(2, 3, 3))


def test_pose_vector_to_matrix_and_inverse():
    pose = torch.tensor([[0.1, -0.2, 0.9, 0.01, 0.02, -0.03]], dtype=torch.float64)
    T = pose_vec_to_mat(pose)
    torch.testing.assert_close(T[0, :3, 3], pose[0, :3])
    torch.testing.assert_close(T[0, :3, :3], rot_x(0.01) @ rot_y(0.02) @ rot_z(-0.03))
    torch.testing.assert_close(T @ invert_transform(T), torch.eye(4, dtype=torch.float64)[None])


def test_backprojection_and_transform_reproduce_the_rigid_flow_operator():
    depth = 1 + torch.rand(2, 1, 5, 7, dtype=torch.float64)
    K = camera(2, 5, 7, torch.float64)
    T = pose_vec_to_mat(torch.tensor([[0.1, 0.0, 0.3, 0.02, -0.01, 0.03], [0.0, 0.1, -0.2, 0.0, 0.04, 0.0]],
                                     dtype=torch.float64))
    moved = transform_points(T, backproject(depth, K))
    projected = torch.einsum("bij,bjhw->bihw", K, moved)
    flow, z = epc_ops.rigid_flow(depth, K, T)
    ys, xs = torch.meshgrid(torch.arange(5.0, dtype=torch.float64), torch.arange(7.0, dtype=torch.float64), indexing="ij")
    torch.testing.assert_close(projected[:, 0] / projected[:, 2] - xs, flow[:, 0])
    torch.testing.assert_close(projected[:, 2:], z)


def test_scale_intrinsics():
    K = camera(1, 128, 416, torch.float64)
    half = scale_intrinsics(K, 0.5, 0.25)
    assert half[0, 0, 0] == K[0, 0, 0] / 2 and half[0, 0, 2] == K[0, 0, 2] / 2
    assert half[0, 1, 1] == K[0, 1, 1] / 4 and half[0, 1, 2] == K[0, 1, 2] / 4 and half[0, 2, 2] == 1


def _rigid(R, t):
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = R, torch.tensor(t, dtype=torch.float64)
    return T[None]


def test_interpolate_transform_turns_about_the_relative_axis():
    # From R0 to R1 = rot_z(1.2) R0 (any R0): s = 0.25 turns by 0.3 about z, the translation a quarter.
    R0 = rot_x(0.4) @ rot_y(-0.7)
    T0, T1 = _rigid(R0, [1.0, 2.0, 3.0]), _rigid(rot_z(1.2) @ R0, [5.0, 2.0, -1.0])
    torch.testing.assert_close(interpolate_transform(T0, T1, 0.25), _rigid(rot_z(0.3) @ R0, [2.0, 2.0, 2.0]))
    torch.testing.assert_close(interpolate_transform(T0, T1, 0.0), T0)
    torch.testing.assert_close(interpolate_transform(T0, T1, 1.0), T1)
    torch.testing.assert_close(interpolate_transform(T0, T1, 2.0)[0, :3, :3], rot_z(2.4) @ R0)
    # 179 degrees about a tilted axis (a sign or half-angle slip shows here), and no rotation at all.
    axis_R = rot_y(0.5) @ rot_x(math.radians(179)) @ rot_y(-0.5)
    half = interpolate_transform(T0, _rigid(axis_R @ R0, [1.0, 2.0, 3.0]), 0.5)[0, :3, :3]
    torch.testing.assert_close(half, rot_y(0.5) @ rot_x(math.radians(89.5)) @ rot_y(-0.5) @ R0)
    torch.testing.assert_close(interpolate_transform(T0, T0, 0.3), T0)
