"""Pure-PyTorch references of the operators, with the C++ kernels' exact
semantics (docs/operators.md). They are the ground truth of the tests and the path that
`epc_ops.*` takes for tensors on any device other than the CPU; their
gradients come from autograd. Arguments are not checked here: the public
functions in `epc_ops` check them.
"""
import torch
import torch.nn.functional as F

MIN_PROJECTED_DEPTH = 1e-3  # SfMLearner's clamp of the projected z (points behind the camera)
SSIM_C1, SSIM_C2 = 0.01 ** 2, 0.03 ** 2   # SSIM's stabilisers for images in [0, 1] (docs/method.md, section 4)
SSIM_BETA = 0.85   # weight of the SSIM part of the structural matching cost (docs/method.md, section 4)


def _pixel_grid(H, W, like):
    ys = torch.arange(H, dtype=like.dtype, device=like.device).view(H, 1)
    xs = torch.arange(W, dtype=like.dtype, device=like.device).view(1, W)
    return xs, ys


def _bilinear_corners(flow, border):
    """Corner indices, weights and inside masks of the points p + flow(p).

    Returns [(index (B,H*W) long, weight (B,H,W), inside (B,H,W) bool)] for the
    corners (y0,x0), (y0,x1), (y1,x0), (y1,x1), and valid (B,1,H,W).
    """
    B, _, H, W = flow.shape
    xs, ys = _pixel_grid(H, W, flow)
    x, y = xs + flow[:, 0], ys + flow[:, 1]
    finite = torch.isfinite(x) & torch.isfinite(y)
    valid = finite & (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    zero = torch.zeros((), dtype=flow.dtype, device=flow.device)
    x, y = torch.where(finite, x, zero), torch.where(finite, y, zero)
    if border:
        # Clamp; the border itself counts as clamped (zero gradient), as in grid_sample.
        x = torch.where((x > 0) & (x < W - 1), x, x.detach().clamp(0, W - 1))
        y = torch.where((y > 0) & (y < H - 1), y, y.detach().clamp(0, H - 1))
    # Points with every corner outside (this includes huge flows) touch nothing.
    active = finite & (x >= -1) & (x <= W) & (y >= -1) & (y <= H)
    x, y = torch.where(active, x, zero), torch.where(active, y, zero)
    x0, y0 = x.detach().floor(), y.detach().floor()
    fx, fy = x - x0, y - y0
    corners = []
    for dy, dx, weight in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)),
                           (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, yi = x0 + dx, y0 + dy
        inside = active & (xi >= 0) & (xi <= W - 1) & (yi >= 0) & (yi <= H - 1)
        index = (yi.clamp(0, H - 1) * W + xi.clamp(0, W - 1)).long().reshape(B, H * W)
        corners.append((index, weight, inside))
    return corners, valid.unsqueeze(1).to(flow.dtype)


def warp(x, flow, padding_mode="zeros"):
    """Reference of epc_ops.warp: (warped (B,C,H,W), valid (B,1,H,W))."""
    B, C, H, W = x.shape
    corners, valid = _bilinear_corners(flow, padding_mode == "border")
    planes = x.reshape(B, C, H * W)
    out = x.new_zeros(B, C, H, W)
    for index, weight, inside in corners:
        sample = planes.gather(2, index.unsqueeze(1).expand(B, C, H * W)).view(B, C, H, W)
        out = out + weight.unsqueeze(1) * torch.where(inside.unsqueeze(1), sample, 0.0)
    return out, valid


def splat(values, flow):
    """Reference of epc_ops.splat: one scatter_add over the four corners."""
    B, C, H, W = values.shape
    corners, _ = _bilinear_corners(flow, border=False)
    index = torch.cat([i for i, _, _ in corners], 1).unsqueeze(1).expand(B, C, 4 * H * W)
    source = torch.cat(
        [torch.where(inside.unsqueeze(1), weight.unsqueeze(1) * values, 0.0).reshape(B, C, H * W)
         for _, weight, inside in corners], 2)
    return values.new_zeros(B, C, H * W).scatter_add(2, index, source).view(B, C, H, W)


def visibility(flow):
    """Reference of epc_ops.visibility: clamp(splat(1, flow), 0, 1), no gradient."""
    with torch.no_grad():
        ones = flow.new_ones(flow.shape[0], 1, *flow.shape[2:])
        return splat(ones, flow.detach()).clamp_(0, 1)


def cost_volume(f1, f2, max_displacement=4):
    """Reference of epc_ops.cost_volume: the loop over the (2d+1)^2 shifts."""
    d = max_displacement
    H, W = f1.shape[2:]
    padded = F.pad(f2, (d, d, d, d))
    return torch.stack([(f1 * padded[:, :, dy:dy + H, dx:dx + W]).mean(1)
                        for dy in range(2 * d + 1) for dx in range(2 * d + 1)], 1)


def rigid_flow(depth, K, T, min_depth=MIN_PROJECTED_DEPTH):
    """Reference of epc_ops.rigid_flow, composed as monodepth2 does it."""
    B, _, H, W = depth.shape
    xs, ys = _pixel_grid(H, W, depth)
    pixels = torch.stack([xs.expand(H, W), ys.expand(H, W), torch.ones_like(xs).expand(H, W)])
    pixels = pixels.view(1, 3, H * W)
    camera = torch.linalg.inv(K) @ pixels * depth.reshape(B, 1, H * W)
    moved = T[:, :3, :3] @ camera + T[:, :3, 3:]
    projected = K @ moved
    z = projected[:, 2:3].clamp(min=min_depth)
    flow = projected[:, :2] / z - pixels[:, :2]
    return flow.view(B, 2, H, W), z.view(B, 1, H, W)


def _reflect_pad1(x):
    """Pads the last two dims by one with reflection (F.pad's "reflect"); a size-1 dim repeats
    its only entry (where F.pad refuses)."""
    for dim in (2, 3):
        n = x.shape[dim]
        index = [1, *range(n), n - 2] if n > 1 else [0, 0, 0]
        x = x.index_select(dim, torch.tensor(index, device=x.device))
    return x


def _box_mean3(x):
    """The mean of every 3x3 window of x (B, C, H, W) -> (B, C, H - 2, W - 2), as avg_pool2d(x, 3, 1)
    computes it (written with slices so that C = 0 works too)."""
    H, W = x.shape[2] - 2, x.shape[3] - 2
    return sum(x[:, :, i:i + H, j:j + W] for i in range(3) for j in range(3)) / 9


def ssim(x, y):
    """SSIM map over 3x3 windows (mean of the reflection-padded planes), in [-1, 1] up to rounding;
    unclamped (the structural cost clamps (1 - SSIM) / 2)."""
    x, y = _reflect_pad1(x), _reflect_pad1(y)
    mu_x, mu_y = _box_mean3(x), _box_mean3(y)
    sigma_x = _box_mean3(x * x) - mu_x ** 2
    sigma_y = _box_mean3(y * y) - mu_y ** 2
    sigma_xy = _box_mean3(x * y) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    denominator = (mu_x ** 2 + mu_y ** 2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return numerator / denominator


def structural_cost(image, synthesized, beta=SSIM_BETA):
    """Reference of epc_ops.structural_cost: (B, 1, H, W) mean over channels of
    (1 - beta) |image - synthesized| + beta clamp((1 - SSIM) / 2, 0, 1) (NaN for C = 0, as a mean
    over nothing). The clamp is monodepth2's: SSIM < 0 (anti-correlated windows) keeps its
    gradient; the clamp acts only on rounding outside [-1, 1]."""
    l1 = (1 - beta) * (image - synthesized).abs()
    if image.shape[2] == 0 or image.shape[3] == 0:
        return l1.mean(1, keepdim=True)   # empty, still in the graph
    return (l1 + beta * ((1 - ssim(image, synthesized)) / 2).clamp(0, 1)).mean(1, keepdim=True)
