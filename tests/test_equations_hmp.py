"""The holistic 3D motion parser against the equations: a hand-derived scene (target and source
depths that differ) and a general one (rotation and translation, non-identity intrinsics, a
mixed batch, non-rigid flows, matches leaving the image, points behind the camera) compared with
the plain-PyTorch evaluation of tests/equations.py, values and gradients, float64."""
import pytest
import torch

import epc_ops
import equations as eq
from epc.geometry import pose_vec_to_mat
from epc.hmp import parse_motion

TOL = dict(rtol=1e-10, atol=1e-12)
FIELDS = ("visibility", "moving_mask", "background_motion", "dynamic_motion", "rigid_flow", "projected_depth",
          "sampled_depth")


def _K(B, f, cx, cy, fy=None):
    K = torch.tensor([[f, 0, cx], [0, f if fy is None else fy, cy], [0, 0, 1]], dtype=torch.float64)
    return K.expand(B, 3, 3).contiguous()


def test_dynamic_motion_and_mask_by_hand_with_different_source_depth():
    # Still camera, target depth 10, source depth 12, flow (a, 0) everywhere: the source point
    # seen at p_sf is 12 K^-1 (x + a, y, 1), the target point 10 K^-1 (x, y, 1).
    H, W, f, fy, cx, cy, a, alpha = 6, 9, 5.0, 7.0, 4.0, 2.5, 0.75, 0.2
    K = _K(1, f, cx, cy, fy)
    D_t, D_s = torch.full((1, 1, H, W), 10.0, dtype=torch.float64), torch.full((1, 1, H, W), 12.0, dtype=torch.float64)
    flow_ts = torch.zeros(1, 2, H, W, dtype=torch.float64)
    flow_ts[:, 0] = a
    parsed = parse_motion(D_t, D_s, flow_ts, -flow_ts, K, torch.eye(4, dtype=torch.float64)[None], alpha)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    # V: the backward flow (-a, 0) splats column j onto j - a: column W-1 receives (1 - a) only.
    V = torch.ones(H, W, dtype=torch.float64)
    V[:, -1] = 1 - a
    M = torch.stack([12 * (xs + a - cx) / f - 10 * (xs - cx) / f, 12 * (ys - cy) / fy - 10 * (ys - cy) / fy,
                     torch.full_like(xs, 2.0)]) * V
    torch.testing.assert_close(parsed.visibility[0, 0], V, **TOL)
    torch.testing.assert_close(parsed.dynamic_motion[0], M, **TOL)
    torch.testing.assert_close(parsed.moving_mask[0, 0], 1 - torch.exp(-alpha * M.pow(2).sum(0).sqrt()), **TOL)
    torch.testing.assert_close(parsed.sampled_depth, D_s, **TOL)
    torch.testing.assert_close(parsed.background_motion, torch.zeros(1, 3, H, W, dtype=torch.float64), **TOL)
    torch.testing.assert_close(parsed.rigid_flow, torch.zeros(1, 2, H, W, dtype=torch.float64), **TOL)


def test_background_motion_and_rigid_flow_by_hand():
    # Two pixels at depth 4, K with f = 2, c = 0: pixel (x, 0) back-projects to 4 (x / 2, 0, 1).
    K = _K(1, 2.0, 0.0, 0.0)
    depth = torch.full((1, 1, 1, 2), 4.0, dtype=torch.float64)
    # 90 degrees about y then translation (1, 2, 3): (X, Y, Z) -> (Z, Y, -X) + t.
    T = pose_vec_to_mat(torch.tensor([[1.0, 2.0, 3.0, 0.0, torch.pi / 2, 0.0]], dtype=torch.float64))
    flow = torch.zeros(1, 2, 1, 2, dtype=torch.float64)
    parsed = parse_motion(depth, depth, flow, flow, K, T, 0.0)
    X = torch.tensor([[0.0, 0.0, 4.0], [2.0, 0.0, 4.0]], dtype=torch.float64)          # pixels (0, 0) and (1, 0)
    moved = torch.stack([X[:, 2] + 1, X[:, 1] + 2, -X[:, 0] + 3], 1)                  # (5, 2, 3) and (5, 2, 1)
    torch.testing.assert_close(parsed.background_motion[0, :, 0].T, moved - X, **TOL)
    torch.testing.assert_close(parsed.projected_depth[0, 0, 0], moved[:, 2], **TOL)
    u = 2 * moved[:, 0] / moved[:, 2] - torch.tensor([0.0, 1.0], dtype=torch.float64)
    v = 2 * moved[:, 1] / moved[:, 2]
    torch.testing.assert_close(parsed.rigid_flow[0, :, 0].T, torch.stack([u, v], 1), **TOL)


def _general_scene(seed=0):
    g = torch.Generator().manual_seed(seed)
    B, H, W = 2, 12, 17
    K = _K(B, 9.0, 8.3, 5.6, 11.0)
    K[1, 0, 0], K[1, 0, 2] = 10.5, 7.9
    D_t = 2 + 2 * torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)
    D_s = 3 + 3 * torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)
    flow_ts = 3 * (torch.rand(B, 2, H, W, generator=g, dtype=torch.float64) - 0.5)
    flow_ts[:, 0, :, -3:] += 4.0                 # some matches leave the image on the right
    flow_st = 2.5 * (torch.rand(B, 2, H, W, generator=g, dtype=torch.float64) - 0.5)
    T = pose_vec_to_mat(torch.tensor([[0.3, -0.2, 0.5, 0.05, -0.08, 0.1], [-0.4, 0.1, -0.3, -0.06, 0.04, -0.12]],
                                     dtype=torch.float64))
    return D_t, D_s, flow_ts, flow_st, K, T


def _grad_inputs(scene):
    return [x.clone().requires_grad_() for x in scene]


@pytest.mark.parametrize("field", FIELDS)
def test_every_output_is_the_equation_in_value_and_gradient(field):
    scene = _general_scene()
    mine, theirs = _grad_inputs(scene), _grad_inputs(scene)
    got = getattr(parse_motion(*mine, alpha_s=0.4), field)
    want = eq.hmp(*theirs, alpha_s=0.4)[field]
    torch.testing.assert_close(got, want, **TOL)
    weights = torch.rand(got.shape, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    if not want.requires_grad:           # V: no gradient at all
        assert not got.requires_grad and field == "visibility"
        return
    g_got = torch.autograd.grad((weights * got).sum(), mine, allow_unused=True)
    g_want = torch.autograd.grad((weights * want).sum(), theirs, allow_unused=True)
    for name, a, b, x in zip(("depth_t", "depth_s", "flow_ts", "flow_st", "K", "T"), g_got, g_want, mine):
        if name == "K":
            continue   # intrinsics are data, not trained
        a = torch.zeros_like(x) if a is None else a
        b = torch.zeros_like(x) if b is None else b
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10, msg=lambda m: f"{field} d/d{name}: {m}")


def test_the_general_scene_exercises_every_case():
    D_t, D_s, flow_ts, flow_st, K, T = _general_scene()
    p = eq.hmp(D_t, D_s, flow_ts, flow_st, K, T, 0.4)
    V = p["visibility"]
    assert (V == 0).any() and (V == 1).any() and ((V > 0.1) & (V < 0.9)).any()
    assert (eq.inside(flow_ts) == 0).sum() > 10                       # border padding matters
    assert ((p["moving_mask"] > 0.2) & (p["moving_mask"] < 0.9)).float().mean() > 0.3
    norm = p["dynamic_motion"].pow(2).sum(1).sqrt()
    assert ((norm > 1.5) & (V[:, 0] > 0)).any() and ((norm < 0.8) & (V[:, 0] > 0)).any()  # ||M|| vs ||M||^2


def test_points_behind_the_camera_project_with_z_clamped_to_1e_3():
    D_t, D_s, flow_ts, flow_st, K, _ = _general_scene(1)
    T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    T[:, 2, 3] = -3.0                          # z' = D - 3: negative for the nearer half of the pixels
    parsed = parse_motion(D_t, D_s, flow_ts, flow_st, K, T, 0.0)
    behind = (D_t - 3.0) < 1e-3
    assert behind.float().mean() > 0.2 and (~behind).float().mean() > 0.2
    torch.testing.assert_close(parsed.projected_depth, torch.where(behind, 1e-3, D_t - 3.0), **TOL)
    want, _ = eq.rigid(D_t, K, T)
    torch.testing.assert_close(parsed.rigid_flow, want, rtol=1e-10, atol=1e-7)
    flow, z = epc_ops.rigid_flow(D_t, K, T)
    torch.testing.assert_close(z, parsed.projected_depth, **TOL)
    torch.testing.assert_close(flow, want, rtol=1e-10, atol=1e-7)


def test_visibility_is_the_clamped_splat_of_ones_by_hand():
    # Three source pixels land on target (0, 1): columns 0 and 1 with all their mass, column 2 with half of
    # it, 1 + 1 + 0.5 = 2.5 -> clamp 1; the half-pixel shifts leave halves on columns 2 and 3.
    flow = torch.zeros(1, 2, 1, 4, dtype=torch.float64)
    flow[0, 0] = torch.tensor([1.0, 0.0, -0.5, 0.5])
    # Column 0 -> 1 (mass 1 on 1), column 1 stays (1 on 1), column 2 -> 1.5 (0.5 on 1, 0.5 on 2),
    # column 3 -> 3.5 (0.5 on 3, 0.5 off the image).
    V = epc_ops.visibility(flow)
    torch.testing.assert_close(V[0, 0, 0], torch.tensor([0.0, 1.0, 0.5, 0.5], dtype=torch.float64), **TOL)
    torch.testing.assert_close(epc_ops.splat(torch.ones(1, 1, 1, 4, dtype=torch.float64), flow)[0, 0, 0],
                               torch.tensor([0.0, 2.5, 0.5, 0.5], dtype=torch.float64), **TOL)
    flow.requires_grad_()
    assert not epc_ops.visibility(flow).requires_grad
