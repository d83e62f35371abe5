"""Plain-PyTorch evaluations of the method's equations, written from the equations themselves
(bilinear sampling by F.grid_sample, splatting by a Python loop, rigid projection by explicit
matrix products), so the tests compare epc's HMP and losses with a second implementation.
Every constant is written out here as a literal on purpose: a change of the code's constant must
make the two disagree. The per-pixel matching cost is epc_ops.reference.structural_cost (its own
formula is tested elsewhere), called with beta = 0.85 given explicitly."""
import math

import torch
import torch.nn.functional as F

from epc_ops import reference

BETA = 0.85
ALPHA_E = 10.0
FLOW_DIVISOR = 20.0
MIN_Z = 1e-3
MASK_EPS = 1e-7


def grid(H, W, dtype):
    ys, xs = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    return xs, ys


def sample(x, flow, padding):
    """x bilinearly sampled at p + flow(p) (pixel units, pixel centres at integers)."""
    B, _, H, W = x.shape
    xs, ys = grid(H, W, x.dtype)
    gx = (xs + flow[:, 0]) / (W - 1) * 2 - 1
    gy = (ys + flow[:, 1]) / (H - 1) * 2 - 1
    return F.grid_sample(x, torch.stack([gx, gy], -1), mode="bilinear", padding_mode=padding, align_corners=True)


def inside(flow):
    """1 where p + flow(p) lies in [0, W-1] x [0, H-1]."""
    B, _, H, W = flow.shape
    xs, ys = grid(H, W, flow.dtype)
    x, y = xs + flow[:, 0], ys + flow[:, 1]
    return ((x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)).to(flow.dtype).unsqueeze(1)


def visibility(flow_st):
    """V(p_t) = clamp(sum over source pixels of the bilinear weight they put on p_t, 0, 1)."""
    f = flow_st.detach().numpy()
    B, _, H, W = f.shape
    mass = torch.zeros(B, 1, H, W, dtype=flow_st.dtype)
    for b in range(B):
        for i in range(H):
            for j in range(W):
                x, y = j + f[b, 0, i, j], i + f[b, 1, i, j]
                x0, y0 = math.floor(x), math.floor(y)
                for xi in (x0, x0 + 1):
                    for yi in (y0, y0 + 1):
                        if 0 <= xi < W and 0 <= yi < H:
                            mass[b, 0, yi, xi] += (1 - abs(x - xi)) * (1 - abs(y - yi))
    return mass.clamp(0, 1)


def rays(K, H, W, pixels=None):
    """K^-1 h(p), (B, 3, H, W)."""
    if pixels is None:
        xs, ys = grid(H, W, K.dtype)
        pixels = torch.stack([xs, ys, torch.ones_like(xs)])[None].expand(K.shape[0], 3, H, W)
    return torch.einsum("bij,bjhw->bihw", torch.linalg.inv(K), pixels)


def move(T, points):
    return torch.einsum("bij,bjhw->bihw", T[:, :3, :3], points) + T[:, :3, 3][..., None, None]


def rigid(depth, K, T):
    """(p_st - p_t, clamped projected depth) for h(p_st) = pi(K T D K^-1 h(p_t))."""
    B, _, H, W = depth.shape
    q = torch.einsum("bij,bjhw->bihw", K, move(T, depth * rays(K, H, W)))
    z = q[:, 2:].clamp(min=MIN_Z)
    xs, ys = grid(H, W, depth.dtype)
    return torch.stack([q[:, 0] / z[:, 0] - xs, q[:, 1] / z[:, 0] - ys], 1), z


def hmp(depth_t, depth_s, flow_ts, flow_st, K, T, alpha_s):
    B, _, H, W = depth_t.shape
    flow, z = rigid(depth_t, K, T)
    V = visibility(flow_st)
    P_t = depth_t * rays(K, H, W)
    TP_t = move(T, P_t)
    D_sf = sample(depth_s, flow_ts, "border")
    xs, ys = grid(H, W, depth_t.dtype)
    h_sf = torch.stack([xs + flow_ts[:, 0], ys + flow_ts[:, 1], torch.ones_like(flow_ts[:, 0])], 1)
    M_d = V * (D_sf * rays(K, H, W, h_sf) - TP_t)
    S = 1 - torch.exp(-alpha_s * torch.linalg.vector_norm(M_d, dim=1, keepdim=True))
    return dict(visibility=V, moving_mask=S, background_motion=TP_t - P_t, dynamic_motion=M_d, rigid_flow=flow,
                projected_depth=z, sampled_depth=D_sf)


def cost(image, synthesized):
    return reference.structural_cost(image, synthesized, BETA)


def masked_mean(value, mask):
    return (mask * value).sum() / (mask.sum() + MASK_EPS)


def smoothness(field, image):
    """mean |d2 O| exp(-10 mean_c |d2 I|) along x, plus the same along y."""
    def d2x(a):
        return a[..., :, 2:] - 2 * a[..., :, 1:-1] + a[..., :, :-2]

    def d2y(a):
        return a[..., 2:, :] - 2 * a[..., 1:-1, :] + a[..., :-2, :]

    wx = torch.exp(-ALPHA_E * d2x(image).abs().mean(1, keepdim=True))
    wy = torch.exp(-ALPHA_E * d2y(image).abs().mean(1, keepdim=True))
    return (d2x(field).abs() * wx).mean() + (d2y(field).abs() * wy).mean()


def disparity_smoothness(disp, image):
    return smoothness(disp / (disp.mean((2, 3), keepdim=True) + MASK_EPS), image)


def area_down(image, s):
    B, C, H, W = image.shape
    k = 2 ** s
    return image.reshape(B, C, H // k, k, W // k, k).mean((3, 5))


def scaled_K(K, s):
    K = K.clone()
    K[:, :2] = K[:, :2] / 2 ** s
    return K


def snippet_terms(target, sources, disp_t, disp_s, flows_ts, flows_st, poses, K, alpha_s):
    """Every term of the full loss summed over scales and sources (the flow-stage and consistency
    stages, flows given), with the paper's stop-gradients: the HMP sees the flow fixed, S is a
    fixed mask, L_fc sees the rigid flow fixed."""
    names = ("dvs", "fvs", "ds", "fs", "dc", "mc", "fc")
    out = {n: 0.0 for n in names}
    for l in range(len(disp_t)):
        K_l = scaled_K(K, l)
        I_t = area_down(target, l)
        D_t = 1 / disp_t[l]
        out["ds"] = out["ds"] + 2 ** l * disparity_smoothness(disp_t[l], I_t)
        for s, source in enumerate(sources):
            I_s = area_down(source, l)
            F_ts, F_st = flows_ts[s][l], flows_st[s][l]
            V_t, V_s = visibility(F_st), visibility(F_ts)
            out["fvs"] = out["fvs"] + masked_mean(cost(I_t, sample(I_s, F_ts, "zeros")), V_t) \
                + masked_mean(cost(I_s, sample(I_t, F_st, "zeros")), V_s)
            out["fs"] = out["fs"] + 2 ** l * (smoothness(F_ts / FLOW_DIVISOR, I_t)
                                              + smoothness(F_st / FLOW_DIVISOR, I_s))
            p = hmp(D_t, 1 / disp_s[s][l], F_ts.detach(), F_st.detach(), K_l, poses[s], alpha_s)
            mask = p["visibility"] * (1 - p["moving_mask"].detach())
            out["dvs"] = out["dvs"] + masked_mean(cost(I_t, sample(I_s, p["rigid_flow"], "zeros")), mask)
            out["dc"] = out["dc"] + masked_mean((p["sampled_depth"] - p["projected_depth"]).abs(), mask)
            out["mc"] = out["mc"] + masked_mean((F_ts.detach() - p["rigid_flow"]).abs().sum(1, keepdim=True), mask)
            out["fc"] = out["fc"] + masked_mean((F_ts - p["rigid_flow"].detach()).abs().sum(1, keepdim=True),
                                                1 - p["visibility"])
    return out


def stage1_view_synthesis(target, sources, disp_t, poses, K, mode):
    """sum_l L_vs(D_l) without flow (V = 1, S = 0): "min" = number of sources x the mean of the
    per-pixel minimum cost (border sampling); "inside_mean" = sum over sources of the cost's mean
    over the pixels whose match is inside the source (zero padding)."""
    total = 0.0
    for l in range(len(disp_t)):
        K_l, I_t = scaled_K(K, l), area_down(target, l)
        costs = []
        for source, T in zip(sources, poses):
            flow, _ = rigid(1 / disp_t[l], K_l, T)
            I_s = area_down(source, l)
            if mode == "min":
                costs.append(cost(I_t, sample(I_s, flow, "border")))
            else:
                costs.append(masked_mean(cost(I_t, sample(I_s, flow, "zeros")), inside(flow)))
        if mode == "min":
            total = total + len(costs) * torch.stack(costs).min(0).values.mean()
        else:
            total = total + sum(costs)
    return total


def stereo_terms(left, right, disparities, K, baseline):
    """The stereo terms at one scale: T_{l->r} = translation by (-b, 0, 0)."""
    B = left.shape[0]
    T = torch.eye(4, dtype=left.dtype).repeat(B, 1, 1)
    T[:, 0, 3] = -baseline
    T_inv = torch.eye(4, dtype=left.dtype).repeat(B, 1, 1)
    T_inv[:, 0, 3] = baseline
    d_l, d_r = disparities[:, :1], disparities[:, 1:2]
    flow_lr, _ = rigid(1 / d_l, K, T)
    flow_rl, _ = rigid(1 / d_r, K, T_inv)
    V_l, V_r = visibility(flow_rl), visibility(flow_lr)
    cvs = masked_mean(cost(left, sample(right, flow_lr, "zeros")), V_l) \
        + masked_mean(cost(right, sample(left, flow_rl, "zeros")), V_r)
    lr = masked_mean((d_l - sample(d_r, flow_lr, "border")).abs(), V_l)
    return {"cvs": cvs, "cs": disparity_smoothness(d_r, right), "lr": lr}
