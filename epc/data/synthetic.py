"""A procedural driving world with exact ground truth: the built-in default data.

A camera drives along a road (ground plane with lane markings) between building
facades at varying distances, past parked cars and poles, among independently
moving cars, under a far sky. Textures are fixed to surfaces (multi-scale value
noise, stripes, per-object colours) with Lambert shading, so photometric
matching works. Everything is ray-cast in torch: the ground analytically, every
box (buildings, cars, poles) with the slab test restricted to the rectangle of
the image it projects to, so the cost follows the boxes' screen area.

World frame: x right, y down, z forward at the start; the ground is y = +1.65 m
(KITTI's camera height). Camera-to-world poses; intrinsics KITTI-like scaled to
the resolution (fx = 0.58 W, fy = 1.92 H, centre at the image centre).
"""
import hashlib
import math
import os
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F

CAMERA_HEIGHT = 1.65
STEREO_BASELINE = 0.54
SKY_DEPTH = 1000.0           # depth of sky pixels (finite, beyond every evaluation cap)
ROAD_HALF_WIDTH = 4.0
LANE_X = 1.75                # the camera drives in the right lane
GROUND_ID, SKY_ID = 0, -1


@dataclass
class WorldOptions:
    """Generation parameters (all part of the cache key)."""

    speed_range: tuple = (0.5, 1.5)      # metres per frame
    max_yaw_deg: float = 2.5              # gentle turns
    num_moving_cars: int = 4
    supersampling: int = 2                # s x s samples per pixel for the images (odd s: the centre one is the GT)
    stereo: bool = True


@dataclass
class Box:
    lo: np.ndarray      # (3,) min corner at frame 0 (world)
    hi: np.ndarray      # (3,) max corner at frame 0
    colour: np.ndarray  # (3,)
    kind: str           # "building", "car", "pole"
    velocity: np.ndarray  # (3,) metres per frame (zeros for static)


def make_world(seed, num_frames, options):
    rng = np.random.default_rng(seed)
    # Camera path: smoothly varying speed and yaw.
    phase, period = rng.uniform(0, 2 * math.pi), rng.uniform(40, 90)
    lo_s, hi_s = options.speed_range
    speeds = lo_s + (hi_s - lo_s) * (0.5 + 0.5 * np.sin(2 * math.pi * np.arange(num_frames) / rng.uniform(30, 80) + rng.uniform(0, 6)))
    yaws = math.radians(options.max_yaw_deg) * np.sin(2 * math.pi * np.arange(num_frames) / period + phase)
    positions = np.zeros((num_frames, 3))
    positions[0] = (LANE_X, 0.0, 0.0)
    for i in range(1, num_frames):
        positions[i] = positions[i - 1] + speeds[i - 1] * np.array([math.sin(yaws[i - 1]), 0.0, math.cos(yaws[i - 1])])
    poses = np.zeros((num_frames, 4, 4))
    for i, (p, yaw) in enumerate(zip(positions, yaws)):
        c, s = math.cos(yaw), math.sin(yaw)
        poses[i, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        poses[i, :3, 3] = p
        poses[i, 3, 3] = 1
    z_end = positions[-1, 2] + 150
    boxes = []
    for side in (-1, 1):
        z = -30.0
        while z < z_end:          # building blocks with gaps, at varying setbacks
            length = rng.uniform(8, 22)
            face = ROAD_HALF_WIDTH + rng.uniform(2.5, 9)
            height = rng.uniform(5, 16)
            x0, x1 = (face, face + 8) if side > 0 else (-face - 8, -face)
            boxes.append(Box(np.array([x0, CAMERA_HEIGHT - height, z]), np.array([x1, CAMERA_HEIGHT, z + length]),
                             rng.uniform(0.25, 0.85, 3), "building", np.zeros(3)))
            z += length + rng.uniform(0, 6)
        z = rng.uniform(0, 10)
        while z < z_end:          # parked cars
            x = side * (ROAD_HALF_WIDTH + 0.9)
            boxes.append(Box(np.array([x - 0.9, CAMERA_HEIGHT - 1.5, z]), np.array([x + 0.9, CAMERA_HEIGHT, z + 4.2]),
                             rng.uniform(0.1, 0.9, 3), "car", np.zeros(3)))
            z += 4.2 + rng.uniform(3, 25)
        z = rng.uniform(0, 15)
        while z < z_end:          # poles
            x = side * (ROAD_HALF_WIDTH + 1.8)
            boxes.append(Box(np.array([x - 0.12, CAMERA_HEIGHT - 5.5, z]), np.array([x + 0.12, CAMERA_HEIGHT, z + 0.24]),
                             np.array([0.55, 0.55, 0.6]), "pole", np.zeros(3)))
            z += rng.uniform(12, 30)
    for k in range(options.num_moving_cars):   # moving cars: same direction (right lane) or oncoming (left)
        oncoming = k % 2 == 1
        x = -LANE_X if oncoming else LANE_X + rng.uniform(-0.3, 0.3)
        z = rng.uniform(10, 45) + (30 if oncoming else 0)
        v = -rng.uniform(0.4, 1.2) if oncoming else rng.uniform(0.2, 1.8)
        boxes.append(Box(np.array([x - 0.9, CAMERA_HEIGHT - 1.5, z]), np.array([x + 0.9, CAMERA_HEIGHT, z + 4.2]),
                         rng.uniform(0.1, 0.95, 3), "car", np.array([0.0, 0.0, v])))
    return poses, boxes


def intrinsics(height, width):
    return torch.tensor([[0.58 * width, 0, 0.5 * width], [0, 1.92 * height, 0.5 * height], [0, 0, 1.0]])


# ----------------------------------------------------------------------------- ray casting

TEXTURE_SIZE = 512  # power of two: lookups wrap with a bit mask


def _value_noise(u, v, seed):
    """Smooth value noise in [0, 1] at coordinates u, v (any shape)."""
    iu, iv = torch.floor(u), torch.floor(v)
    fu, fv = u - iu, v - iv
    fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    iu, iv = iu.long(), iv.long()

    def lattice(a, b):
        a, b = a % 64, b % 64  # period 64 lattice cells: the texture tiles seamlessly
        h = (a * 73856093) ^ (b * 19349663) ^ (seed * 83492791)
        h = (h ^ (h >> 13)) * 1274126177
        return ((h ^ (h >> 16)) & 0xFFFF).to(u.dtype) / 65535.0

    top = lattice(iu, iv) * (1 - fu) + lattice(iu + 1, iv) * fu
    bottom = lattice(iu, iv + 1) * (1 - fu) + lattice(iu + 1, iv + 1) * fu
    return top * (1 - fv) + bottom * fv


_TEXTURES = {}


def _texture(seed):
    """A tiling 512 x 512 fractal noise texture (three octaves), made once per seed: the
    renderer looks it up instead of evaluating noise at every sample."""
    if seed not in _TEXTURES:
        g = torch.arange(TEXTURE_SIZE, dtype=torch.float32) * (64 / TEXTURE_SIZE)
        v, u = torch.meshgrid(g, g, indexing="ij")
        tex = sum(_value_noise(u * s, v * s, seed + k) / (k + 1) for k, s in enumerate((1, 4, 16))) / 1.8333
        _TEXTURES[seed] = tex.flatten().contiguous()
    return _TEXTURES[seed]


def _lookup(texture, u, v):
    """Nearest texel at surface coordinates (u, v); 8 texels per unit, wrapping."""
    mask = TEXTURE_SIZE - 1
    iu = (u * 8).floor().long() & mask
    iv = (v * 8).floor().long() & mask
    return texture[iv * TEXTURE_SIZE + iu]


@dataclass
class Hits:
    depth: torch.Tensor   # (H, W) camera z
    ids: torch.Tensor     # (H, W) long: GROUND_ID, SKY_ID or 1 + box index
    axis: torch.Tensor    # (H, W) long: the box face's normal axis (0, 1, 2), 1 for the ground
    points: torch.Tensor  # (H, W, 3) world hit points


def cast(pose, K, height, width, lo, hi, rects, scale=1):
    """Casts one ray per pixel of a camera with pose (4, 4) and intrinsics K.

    scale > 1 casts a scale x scale denser grid of the same view (supersampling);
    rects are the boxes' pixel rectangles at scale 1 (from :func:`screen_rectangles`).
    """
    R, c = pose[:3, :3], pose[:3, 3]
    Hs, Ws = height * scale, width * scale
    # Sample q of the dense grid sits at (q + 0.5) / scale - 0.5 in pixels of the view.
    xs = (torch.arange(Ws, dtype=torch.float32) + 0.5) / scale - 0.5
    ys = (torch.arange(Hs, dtype=torch.float32) + 0.5) / scale - 0.5
    dirs_cam = torch.stack([((xs - K[0, 2]) / K[0, 0]).expand(Hs, Ws),
                            ((ys - K[1, 2]) / K[1, 1]).view(-1, 1).expand(Hs, Ws),
                            torch.ones(Hs, Ws)], -1)          # z = 1: t is the camera depth
    dirs = dirs_cam @ R.T
    depth = torch.full((Hs, Ws), SKY_DEPTH)
    ids = torch.full((Hs, Ws), SKY_ID, dtype=torch.long)
    axis = torch.ones((Hs, Ws), dtype=torch.long)
    t_ground = (CAMERA_HEIGHT - c[1]) / dirs[..., 1].clamp(min=1e-6)
    ground = (dirs[..., 1] > 1e-6) & (t_ground < SKY_DEPTH)
    depth = torch.where(ground, t_ground, depth)
    ids[ground] = GROUND_ID
    # Boxes: each tested only on the rectangle of pixels its (near-clipped) projection covers.
    for b, (r0, r1, c0, c1) in rects:
        r0, r1, c0, c1 = r0 * scale, r1 * scale, c0 * scale, c1 * scale
        d = dirs[r0:r1, c0:c1]
        inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
        t1, t2 = (lo[b] - c) * inv, (hi[b] - c) * inv
        near, near_axis = torch.minimum(t1, t2).max(-1)
        far = torch.maximum(t1, t2).min(-1).values
        current = depth[r0:r1, c0:c1]
        hit = (near < far) & (near > 0.05) & (near < current)
        current.copy_(torch.where(hit, near, current))
        ids[r0:r1, c0:c1].masked_fill_(hit, b + 1)
        axis[r0:r1, c0:c1] = torch.where(hit, near_axis, axis[r0:r1, c0:c1])
    points = c + dirs * depth.unsqueeze(-1)
    return Hits(depth, ids, axis, points)


_EDGES = torch.tensor([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])
_CORNER_BITS = torch.tensor([[(k >> 2) & 1, (k >> 1) & 1, k & 1] for k in range(8)], dtype=torch.bool)


def screen_rectangles(lo, hi, pose, K, height, width, near=0.1, max_depth=SKY_DEPTH):
    """[(box index, (r0, r1, c0, c1))] of the boxes in view: the pixel rectangle covered by
    each box's projection after clipping it at the near plane. All boxes at once."""
    corners = torch.where(_CORNER_BITS, hi.unsqueeze(1), lo.unsqueeze(1))            # (B, 8, 3)
    world_to_cam = torch.linalg.inv(pose)
    cam = corners @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    a, b = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]                                   # (B, 12, 3)
    s = ((near - a[..., 2]) / (b[..., 2] - a[..., 2] + 1e-12)).clamp(0, 1).unsqueeze(-1)
    crossing = a + s * (b - a)
    crosses = (a[..., 2] - near) * (b[..., 2] - near) < 0
    points = torch.cat([cam, crossing], 1)                                              # (B, 20, 3)
    usable = torch.cat([cam[..., 2] > near, crosses], 1)
    z = points[..., 2].clamp(min=near)
    u = K[0, 0] * points[..., 0] / z + K[0, 2]
    v = K[1, 1] * points[..., 1] / z + K[1, 2]
    big = torch.tensor(1e9)
    umin = torch.where(usable, u, big).min(1).values
    umax = torch.where(usable, u, -big).max(1).values
    vmin = torch.where(usable, v, big).min(1).values
    vmax = torch.where(usable, v, -big).max(1).values
    c0 = (umin.floor() - 1).clamp(0, width)
    c1 = (umax.ceil() + 2).clamp(0, width)
    r0 = (vmin.floor() - 1).clamp(0, height)
    r1 = (vmax.ceil() + 2).clamp(0, height)
    nearest = torch.where(usable[:, :8], cam[..., 2], big).min(1).values
    visible = usable.any(1) & (c0 < c1) & (r0 < r1) & (nearest < max_depth)
    rows = torch.stack([r0, r1, c0, c1], 1).long()[visible].tolist()
    return list(zip(torch.nonzero(visible).flatten().tolist(), rows))


SUN = torch.tensor([0.35, -0.85, 0.4]) / math.sqrt(0.35 ** 2 + 0.85 ** 2 + 0.4 ** 2)


def shade(hits, lo, colours, building, velocities, frame, seed):
    """RGB (H, W, 3) of the hit points: textures fixed to each surface (object-local for
    boxes). Computed for every sample with selects (no boolean indexing: it is slower)."""
    H, W = hits.depth.shape
    tex = _texture(seed)
    p = hits.points
    x, z = p[..., 0], p[..., 2]
    # Ground: asphalt inside the road, tiled pavement outside, lane markings.
    road = x.abs() < ROAD_HALF_WIDTH
    tone = torch.where(road, 0.28 + 0.25 * _lookup(tex, x * 1.5, z * 1.5), 0.5 + 0.3 * _lookup(tex, x * 0.7 + 37, z * 0.7))
    tiles = (~road) & ((torch.remainder(z, 1.2) < 0.06) | (torch.remainder(x, 1.2) < 0.06))
    marking = ((x.abs() < 0.08) & (torch.remainder(z, 6.0) < 3.0)) | ((x.abs() - (ROAD_HALF_WIDTH - 0.15)).abs() < 0.08)
    tone = torch.where(marking, 0.92, torch.where(tiles, tone * 0.6, tone)) * (0.55 + 0.45 * float(-SUN[1]))
    ground_rgb = tone.unsqueeze(-1).expand(H, W, 3)
    # Boxes: surface coordinates of the hit face, in the object's own frame.
    b = (hits.ids - 1).clamp(min=0)
    local = p - (lo[b] + velocities[b] * frame)
    a = hits.axis
    u = torch.where(a == 0, local[..., 2], local[..., 0])
    v = torch.where(a == 1, local[..., 2], local[..., 1])
    box_rgb = (0.55 + 0.45 * _lookup(tex, u * 2.0 + 101, v * 2.0)).unsqueeze(-1) * colours[b]
    is_building = building[b]
    windows = is_building & (torch.remainder(u, 2.5) > 1.4) & (torch.remainder(v, 3.0) > 1.6)
    stripes = (~is_building) & (torch.remainder(v, 0.5) < 0.08)
    dim = torch.where(windows, 0.35, torch.where(stripes, 0.5, 1.0)).unsqueeze(-1)
    lambert = SUN.abs()[a]  # |n . sun| for the axis-aligned face normal
    box_rgb = box_rgb * dim * (0.45 + 0.55 * lambert).unsqueeze(-1)
    rows = torch.linspace(0, 1, H).view(H, 1, 1)
    sky_rgb = torch.cat([0.55 + 0.2 * rows, 0.7 + 0.15 * rows, 0.95 - 0.05 * rows], -1).expand(H, W, 3)
    ids = hits.ids.unsqueeze(-1)
    return torch.where(ids > 0, box_rgb, torch.where(ids == GROUND_ID, ground_rgb, sky_rgb)).clamp(0, 1)


# ----------------------------------------------------------------------------- sequences

def _render_view(pose, K, height, width, lo, hi, scene, frame, seed, samples):
    """(centre hits, anti-aliased image (3, H, W)): the image is the mean of samples x samples
    sub-pixel casts, and for odd `samples` the centre sub-sample doubles as the exact
    pixel-centre ground truth, so no extra cast is needed."""
    rects = screen_rectangles(lo, hi, pose, K, height, width)
    dense = cast(pose, K, height, width, lo, hi, rects, samples)
    rgb = shade(dense, lo, *scene, frame, seed).permute(2, 0, 1)
    image = F.avg_pool2d(rgb.unsqueeze(0), samples).squeeze(0) if samples > 1 else rgb
    if samples % 2 == 1:
        k = samples // 2
        centre = Hits(dense.depth[k::samples, k::samples], dense.ids[k::samples, k::samples],
                      dense.axis[k::samples, k::samples], dense.points[k::samples, k::samples])
    else:
        centre = cast(pose, K, height, width, lo, hi, rects)
    return centre, image.contiguous()


def _flow_between(hits_a, pose_b, K, velocities, step, hits_b):
    """Flow from view a to view b (the object motion between them is velocity * step),
    and occlusion (1 where a pixel of a is hidden in b or leaves the image)."""
    H, W = hits_a.depth.shape
    moved = hits_a.points.clone()
    obj = hits_a.ids > 0
    moved[obj] = moved[obj] + velocities[hits_a.ids[obj] - 1] * step
    world_to_cam = torch.linalg.inv(pose_b)
    cam = moved @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    z = cam[..., 2].clamp(min=1e-3)
    u = K[0, 0] * cam[..., 0] / z + K[0, 2]
    v = K[1, 1] * cam[..., 1] / z + K[1, 2]
    xs = torch.arange(W, dtype=torch.float32).view(1, W)
    ys = torch.arange(H, dtype=torch.float32).view(H, 1)
    flow = torch.stack([u - xs, v - ys])
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1) & (cam[..., 2] > 1e-3)
    ui, vi = u.round().clamp(0, W - 1).long(), v.round().clamp(0, H - 1).long()
    seen_depth = hits_b.depth[vi, ui]
    seen_id = hits_b.ids[vi, ui]
    visible = inside & ((seen_id == hits_a.ids) | ((seen_depth - cam[..., 2]).abs() < 0.03 * cam[..., 2] + 0.05))
    visible = visible & (cam[..., 2] <= seen_depth * 1.03 + 0.1)
    return flow, (~visible).float().unsqueeze(0)


def render_sequence(seed, num_frames, height, width, cache_dir=None, **options):
    """Renders a sequence of the synthetic world with exact ground truth.

    Args:
        seed: scene and trajectory seed (deterministic). num_frames >= 2.
        height, width: image size. cache_dir: if given, results are cached there as .npz,
            keyed by every generation parameter.
        options: fields of :class:`WorldOptions`.

    Returns:
        dict of tensors: images (N,3,H,W) in [0,1]; images_right (N,3,H,W) (if stereo);
        depth (N,1,H,W) camera z in metres (SKY_DEPTH on the sky); K (3,3); poses (N,4,4)
        camera-to-world; baseline (metres); flow_forward (N-1,2,H,W) frame i -> i+1 and
        flow_backward (N-1,2,H,W) frame i+1 -> i, object motion included, pixels;
        occlusion (N-1,1,H,W) 1 where a pixel of frame i is not visible in frame i+1;
        moving_mask (N,1,H,W) 1 on moving objects.
    """
    opts = WorldOptions(**options)
    if num_frames < 2:
        raise ValueError(f"render_sequence: num_frames must be >= 2, got {num_frames}")
    if height < 8 or width < 8:
        raise ValueError(f"render_sequence: image size must be at least 8 x 8, got {height} x {width}")
    key = None
    if cache_dir is not None:
        key = hashlib.sha1(repr((seed, num_frames, height, width, sorted(asdict(opts).items()), 1)).encode()).hexdigest()[:16]
        path = os.path.join(cache_dir, f"synthetic_{key}.npz")
        if os.path.exists(path):
            with np.load(path) as data:
                return {k: torch.from_numpy(data[k]) for k in data.files}
    poses_np, boxes = make_world(seed, num_frames, opts)
    poses = torch.tensor(poses_np, dtype=torch.float32)
    K = intrinsics(height, width)
    lo = torch.tensor(np.stack([b.lo for b in boxes]), dtype=torch.float32)
    hi = torch.tensor(np.stack([b.hi for b in boxes]), dtype=torch.float32)
    velocities = torch.tensor(np.stack([b.velocity for b in boxes]), dtype=torch.float32)
    colours = torch.tensor(np.stack([b.colour for b in boxes]), dtype=torch.float32)
    building = torch.tensor([b.kind == "building" for b in boxes])
    moving_box = velocities.abs().sum(-1) > 0
    scene = (colours, building, velocities)
    right_offset = torch.eye(4)
    right_offset[0, 3] = STEREO_BASELINE
    images, images_right, hits = [], [], []
    for i in range(num_frames):
        lo_i, hi_i = lo + velocities * i, hi + velocities * i
        centre, image = _render_view(poses[i], K, height, width, lo_i, hi_i, scene, i, seed, opts.supersampling)
        hits.append(centre)
        images.append(image)
        if opts.stereo:
            images_right.append(_render_view(poses[i] @ right_offset, K, height, width, lo_i, hi_i, scene, i, seed,
                                             opts.supersampling)[1])
    forward, backward, occlusion = [], [], []
    for i in range(num_frames - 1):
        f, occ = _flow_between(hits[i], poses[i + 1], K, velocities, 1.0, hits[i + 1])
        b, _ = _flow_between(hits[i + 1], poses[i], K, velocities, -1.0, hits[i])
        forward.append(f)
        backward.append(b)
        occlusion.append(occ)
    out = {
        "images": torch.stack(images),
        "depth": torch.stack([h.depth for h in hits]).unsqueeze(1),
        "K": K,
        "poses": poses,
        "baseline": torch.tensor(STEREO_BASELINE),
        "flow_forward": torch.stack(forward),
        "flow_backward": torch.stack(backward),
        "occlusion": torch.stack(occlusion),
        "moving_mask": torch.stack([((h.ids > 0) & moving_box[(h.ids - 1).clamp(min=0)]).float() for h in hits]).unsqueeze(1),
    }
    if opts.stereo:
        out["images_right"] = torch.stack(images_right)
    if key is not None:
        os.makedirs(cache_dir, exist_ok=True)
        tmp = os.path.join(cache_dir, f".synthetic_{key}.{os.getpid()}.npz")
        np.savez_compressed(tmp, **{k: v.numpy() for k, v in out.items()})
        os.replace(tmp, path)
    return out


# ----------------------------------------------------------------------------- snippets

TRAIN_SEED_BASE, TEST_SEED_BASE = 0, 1_000_000   # disjoint worlds for training and testing


class SyntheticSnippets(torch.utils.data.Dataset):
    """3-frame snippets (target = middle frame) of rendered sequences.

    Items have the layout of the real-data loaders: ``target`` (3,H,W), ``sources`` (2,3,H,W)
    (previous, next), ``K`` (3,3), with stereo ``target_right`` (3,H,W) and ``baseline``; and
    the ground truth: ``depth_gt`` (1,H,W), ``flow_gt`` (2,H,W) target -> next frame,
    ``occlusion_gt`` (1,H,W) of that flow, ``moving_gt`` (1,H,W), ``poses`` (3,4,4)
    camera-to-world of the three frames, ``sequence`` and ``frame`` indices.
    Train and test worlds come from disjoint seeds.
    """

    def __init__(self, split="train", num_sequences=4, frames_per_sequence=20, height=128, width=416, stereo=False,
                 cache_dir=None, **options):
        if split not in ("train", "test"):
            raise ValueError(f"SyntheticSnippets: split must be 'train' or 'test', got {split!r}")
        if frames_per_sequence < 3:
            raise ValueError(f"SyntheticSnippets: frames_per_sequence must be >= 3, got {frames_per_sequence}")
        base = TRAIN_SEED_BASE if split == "train" else TEST_SEED_BASE
        self.stereo = stereo
        self.sequences = [render_sequence(base + k, frames_per_sequence, height, width, cache_dir=cache_dir,
                                          stereo=stereo, **options) for k in range(num_sequences)]
        self.index = [(k, i) for k in range(num_sequences) for i in range(1, frames_per_sequence - 1)]

    def __len__(self):
        return len(self.index)

    def __getitem__(self, n):
        k, i = self.index[n]
        seq = self.sequences[k]
        item = {
            "target": seq["images"][i], "sources": torch.stack([seq["images"][i - 1], seq["images"][i + 1]]),
            "K": seq["K"], "depth_gt": seq["depth"][i], "flow_gt": seq["flow_forward"][i],
            "occlusion_gt": seq["occlusion"][i], "moving_gt": seq["moving_mask"][i], "poses": seq["poses"][i - 1:i + 2],
            "sequence": torch.tensor(k), "frame": torch.tensor(i),
        }
        if self.stereo:
            item["target_right"] = seq["images_right"][i]
            item["baseline"] = seq["baseline"]
        return item


def benchmark(height=128, width=416, frames=20, **options):
    """Frames per second of render_sequence (no cache), in this process."""
    import time

    render_sequence(0, 2, height, width, **options)  # warm-up: textures, allocator
    start = time.perf_counter()
    render_sequence(1, frames, height, width, **options)
    return frames / (time.perf_counter() - start)


if __name__ == "__main__":
    for ss in (2, 1):
        for stereo in (False, True):
            fps = benchmark(supersampling=ss, stereo=stereo)
            print(f"render_sequence 128x416, supersampling {ss}x{ss}, stereo {stereo}: {fps:.1f} frames/s")
