"""The renderer of the synthetic world (epc.data.synthetic.world): images with exact ground truth.

Textures are fixed to surfaces (multi-scale value noise, stripes, per-object colours;
object-local, so they move with the moving cars) with Lambert shading, so photometric matching
works.

Everything is ray-cast with vectorised numpy (and a few torch calls): the ground
analytically, every box (buildings, cars, poles) with the slab test restricted to
the rectangle of the image it projects to. The camera only yaws, so a ray's x and z
directions depend on its column and its y direction on its row: each box's slab test
splits into terms per (box, column) and per (box, row), tabulated for all boxes at
once, and a box costs a handful of broadcast numpy calls on its rectangle. Shading
reads a hit's texture column, window column, light and colour from its (box, column)
entry and computes per sample only what varies with the height on the face (the side
patterns are a lookup by texel row). Images are the mean of 2 x 2 sub-pixel samples
(``supersampling``); depth, flows, occlusion and the moving mask are computed exactly at
the pixel centres. A 128x416 view is shaded in one piece (few numpy calls, so the
RENDER_THREADS frame threads, default 2, seldom wait for the GIL), torch's own threads
pinned to one meanwhile (OpenMP threads spinning at barriers cost more than they bring on
a shared machine). The output is deterministic for a seed (and independent of the thread
count) and cached by every generation parameter plus CACHE_VERSION. At 128x416 with 2 x 2
supersampling it renders 53-60 frames/s on an otherwise idle 2-core Intel Xeon (docs/timings.md, "Synthetic world renderer", has the
measurements).
"""
import contextlib
import hashlib
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass

import numpy as np
import torch

from ...atomic import atomic_write
from .world import (CAMERA_HEIGHT, GROUND_ID, ROAD_HALF_WIDTH, SKY_DEPTH, SKY_ID, STEREO_BASELINE, WorldOptions,
                    intrinsics, make_world)

_F = np.float32

# ----------------------------------------------------------------------------- textures

TEXTURE_SIZE = 512  # power of two: lookups wrap with a bit mask
_LATTICE = 64       # value-noise lattice period (cells): the texture tiles seamlessly


def _lattice(seed):
    """(64, 64) table of the value-noise lattice: entry [b, a] is the hashed value of cell (a, b)."""
    a = torch.arange(_LATTICE).view(1, -1)
    b = torch.arange(_LATTICE).view(-1, 1)
    h = (a * 73856093) ^ (b * 19349663) ^ (seed * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).to(torch.float32) / 65535.0


def _noise_octave(coords, seed):
    """Smooth value noise in [0, 1] on the grid coords x coords (rows v, columns u): the
    lattice is hashed once per cell and looked up, then blended with smoothstep weights."""
    cell = torch.floor(coords)
    f = coords - cell
    f = f * f * (3 - 2 * f)
    i = cell.long() % _LATTICE
    j = (i + 1) % _LATTICE
    table = _lattice(seed)
    fu, fv = f.view(1, -1), f.view(-1, 1)
    rows, rows_next = table.index_select(0, i), table.index_select(0, j)
    top = rows.index_select(1, i) * (1 - fu) + rows.index_select(1, j) * fu
    bottom = rows_next.index_select(1, i) * (1 - fu) + rows_next.index_select(1, j) * fu
    return top * (1 - fv) + bottom * fv


_TEXTURES = {}
_MAX_TEXTURES = 16


def _texture(seed):
    """A tiling 512 x 512 fractal noise texture (three octaves), flattened, made once per seed:
    the renderer looks it up instead of evaluating noise at every sample. Returns (the noise,
    the box surfaces' shade 0.55 + 0.45 noise), numpy float32."""
    if seed not in _TEXTURES:
        g = torch.arange(TEXTURE_SIZE, dtype=torch.float32) * (_LATTICE / TEXTURE_SIZE)
        tex = sum(_noise_octave(g * s, seed + k) / (k + 1) for k, s in enumerate((1, 4, 16))) / 1.8333
        if len(_TEXTURES) >= _MAX_TEXTURES:
            _TEXTURES.pop(next(iter(_TEXTURES)))
        tex = tex.flatten().numpy()
        _TEXTURES[seed] = tex, _F(0.55) + _F(0.45) * tex
    return _TEXTURES[seed]


# ----------------------------------------------------------------------------- ray casting

@dataclass
class Hits:
    """Pixel-centre ground truth of a view, (H, W) numpy arrays."""

    depth: np.ndarray     # float32 camera z
    ids: np.ndarray       # int32 GROUND_ID, SKY_ID or 1 + box index
    points: tuple         # float32 world hit points x, y, z


@dataclass
class View:
    """One cast of a view (numpy): the nearest hit of every sample and the tables it indexes.

    ``entry`` is 0 for the ground or the sky (``id_row`` says which) and otherwise 1 + the
    index of the winning (box, column) entry of the column tables, plus TOP_FACE if the hit
    is on the box's top (or bottom) face. A hit on an x- or z-facing side lies at depth
    ``near_xz`` of its entry, so everything about it but its height is a property of the
    entry."""

    shape: tuple          # (H, W) samples
    centre: np.ndarray    # (3,) camera centre
    dx: np.ndarray        # (W,) ray direction x per column (world; the camera is upright)
    dy: np.ndarray        # (H,) ray direction y per row
    dz: np.ndarray        # (W,) ray direction z per column (1 in the camera: t is the depth)
    depth: np.ndarray     # (H, W) float32 camera z of the nearest hit (SKY_DEPTH on the sky)
    entry: np.ndarray     # (H, W) int32, see above
    id_row: np.ndarray    # (H,) int32 GROUND_ID or SKY_ID: what a row sees where no box is
    depth_row: np.ndarray # (H,) float32 the depth of that ground (or sky) per row
    ground_from: int      # the first row that can see the ground
    box: np.ndarray       # per column-table entry (entry 0 a dummy): the box index,
    col: np.ndarray       # its column,
    near_xz: np.ndarray   # the entry distance of its x and z slabs (the depth of a side hit),
    axis_xz: np.ndarray   # which of the two that is (0 or 2, x on ties)


TOP_FACE = 1 << 30


def _upright(pose):
    """Whether the camera only yaws (its y axis is the world's): then a ray's x and z direction
    depend on its column only and its y direction on its row only."""
    R = pose[:3, :3]
    return bool(R[1, 0] == 0 and R[1, 1] == 1 and R[1, 2] == 0 and R[0, 1] == 0 and R[2, 1] == 0)


def _world_to_camera(pose):
    """The world-to-camera transform (4, 4) float32 of a camera-to-world pose (numpy), inverted
    in float64."""
    return np.linalg.inv(pose.astype(np.float64)).astype(_F)


def _reciprocal(d):
    return _F(1) / np.where(np.abs(d) < _F(1e-9), _F(1e-9), d)


def _remainder(a, period, inverse=None):
    """a modulo period, in [0, period] up to rounding (numpy's np.remainder is several times
    slower): a - floor(a / period) * period with the division a multiplication by inverse."""
    inverse = _F(1 / period) if inverse is None else inverse
    q = a * inverse
    np.floor(q, out=q)
    q *= period
    return a - q


def _box_entries(first: np.ndarray, end: np.ndarray):
    """The entries (box, k) for k in [first, end) of every box, stored box after box: (each box's
    first entry, its number of entries, per entry its box and its k)."""
    n = end - first
    start = np.cumsum(n) - n
    box = np.repeat(np.arange(len(n)), n)
    return start, n, box, np.arange(len(box)) - (start - first)[box]


@dataclass
class _Columns:
    """The column table of a cast: per (box, column of its rectangle) the x and z slabs."""

    start: np.ndarray     # (V,) each box's first entry
    width: np.ndarray     # (V,) its number of entries (columns)
    box: np.ndarray       # per entry: its box (an index into the visible boxes)
    col: np.ndarray       # its column
    near: np.ndarray      # float32 the entry distance of its x and z slabs
    far: np.ndarray       # float32 their exit distance
    axis: np.ndarray      # int32 which of the two slabs gives near (0 or 2)
    y_beats: np.ndarray   # float32 the y slab's entry distances above which a top or bottom face is hit
    code: np.ndarray      # int32 1 + the entry's index: its code in View.entry


def _column_table(dx: np.ndarray, dz: np.ndarray, lo_c: np.ndarray, hi_c: np.ndarray, c0: np.ndarray,
                  c1: np.ndarray) -> _Columns:
    """The x and z slabs of the boxes (corners lo_c, hi_c relative to the camera) on the columns
    [c0, c1) of their rectangles; dx, dz: the rays' x and z directions per column."""
    col_start, w, col_box, col = _box_entries(c0, c1)
    inv_x, inv_z = _reciprocal(dx)[col], _reciprocal(dz)[col]
    t1x, t2x = lo_c[col_box, 0] * inv_x, hi_c[col_box, 0] * inv_x
    t1z, t2z = lo_c[col_box, 2] * inv_z, hi_c[col_box, 2] * inv_z
    near_x, near_z = np.minimum(t1x, t2x), np.minimum(t1z, t2z)
    near_xz = np.maximum(near_x, near_z)
    far_xz = np.minimum(np.maximum(t1x, t2x), np.maximum(t1z, t2z))
    axis_xz = np.where(near_x >= near_z, 0, 2).astype(np.int32)     # the first axis on ties, as argmax
    # The y slab wins (a top or bottom face) if its entry distance is the largest, z losing ties.
    y_beats = np.where(axis_xz == 0, near_xz, np.nextafter(near_xz, _F(-np.inf)))
    code = np.arange(1, len(col_box) + 1, dtype=np.int32)
    return _Columns(col_start, w, col_box, col, near_xz, far_xz, axis_xz, y_beats, code)


def _row_table(dy: np.ndarray, lo_c: np.ndarray, hi_c: np.ndarray, r0: np.ndarray, r1: np.ndarray):
    """The row table of a cast: per (box, row of its rectangle [r0, r1)) the y slab, as (each box's
    first entry, its number of entries, the entry and the exit distances (entries, 1)); dy: the
    rays' y direction per row, lo_c, hi_c: the boxes' corners relative to the camera."""
    row_start, h, row_box, row = _box_entries(r0, r1)
    inv_y = _reciprocal(dy)[row]
    t1y, t2y = lo_c[row_box, 1] * inv_y, hi_c[row_box, 1] * inv_y
    return row_start, h, np.minimum(t1y, t2y)[:, None], np.maximum(t1y, t2y)[:, None]


def _slab_test_boxes(depth: np.ndarray, entry: np.ndarray, columns: _Columns, rows: tuple, rects: tuple,
                     flat: np.ndarray, close: np.ndarray) -> None:
    """Slab-tests every box on the samples of its rectangle (rects: r0, r1, c0, c1 of the sample
    grid), in index order with a strict depth test (so ties go to the lower index), updating
    depth and entry in place where it is hit nearer. A box costs a broadcast max, two mins, a
    compare and two masked copies on its rectangle, all in cache. flat: whether the box can show
    its top or bottom face; close: whether it needs the near > 0.05 test."""
    row_start, h, near_y, far_y = rows
    r0, r1, c0, c1 = rects
    near_xz, far_xz, y_beats, code = columns.near, columns.far, columns.y_beats, columns.code
    far = np.empty(depth.size, _F)
    for a0, a1, b0, b1, rr0, rr1, cc0, cc1, f, n in zip(
            row_start.tolist(), (row_start + h).tolist(), columns.start.tolist(),
            (columns.start + columns.width).tolist(),
            r0.tolist(), r1.tolist(), c0.tolist(), c1.tolist(), flat.tolist(), close.tolist()):
        ny = near_y[a0:a1]
        near = np.maximum(near_xz[b0:b1], ny)
        current = depth[rr0:rr1, cc0:cc1]
        limit = far[:near.size].reshape(near.shape)
        np.minimum(far_xz[b0:b1], far_y[a0:a1], out=limit)
        np.minimum(limit, current, out=limit)      # near < far and near < the depth so far
        hit = near < limit
        if n:
            hit &= near > _F(0.05)
        np.copyto(current, near, where=hit)
        codes = code[b0:b1]
        if f:
            codes = np.where(ny > y_beats[b0:b1], codes | TOP_FACE, codes)
        np.copyto(entry[rr0:rr1, cc0:cc1], codes, where=hit)


def cast(pose: np.ndarray, K: np.ndarray, height: int, width: int, lo: np.ndarray, hi: np.ndarray,
         boxes: tuple[np.ndarray, np.ndarray], scale: int = 1) -> View:
    """Casts one ray per sample of an upright camera (pose (4, 4), intrinsics K, numpy float32):
    a :class:`View` of the scale x scale denser grid for scale > 1 (supersampling).

    boxes are the visible boxes and their pixel rectangles at scale 1 (numpy, from
    :func:`screen_rectangles`). The ground is analytic; each box is slab-tested on the samples
    of its rectangle, in index order with a strict depth test (so ties go to the lower index).
    The slab test splits into terms per (box, column) (the x and z slabs) and per (box, row)
    (the y slab), tabulated for all boxes at once, so a box costs a handful of numpy calls on
    its rectangle (a broadcast max, two mins, a compare, two masked copies), all in cache.
    Bit-identical to a per-pixel slab test of every box in index order.
    """
    if not _upright(pose):
        raise ValueError("cast: the camera must be upright (yaw only), as make_world's are")
    R, c = pose[:3, :3], pose[:3, 3]
    Hs, Ws = height * scale, width * scale
    # Sample q of the dense grid sits at (q + 0.5) / scale - 0.5 in pixels of the view.
    xs = (np.arange(Ws, dtype=_F) + _F(0.5)) / _F(scale) - _F(0.5)
    ys = (np.arange(Hs, dtype=_F) + _F(0.5)) / _F(scale) - _F(0.5)
    xn, yn = (xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1]
    dx, dy, dz = xn * R[0, 0] + R[0, 2], yn, xn * R[2, 0] + R[2, 2]
    # Ground (rows below the horizon) or sky, per row.
    t_ground = (_F(CAMERA_HEIGHT) - c[1]) / np.maximum(dy, _F(1e-6))
    ground = (dy > _F(1e-6)) & (t_ground < _F(SKY_DEPTH))
    depth_row = np.where(ground, t_ground, _F(SKY_DEPTH))
    depth = np.repeat(depth_row[:, None], Ws, 1)
    entry = np.zeros((Hs, Ws), np.int32)
    index, rects = boxes
    V = len(index)
    r0, r1, c0, c1 = (rects * scale).T
    lo_c, hi_c = lo[index] - c, hi[index] - c
    columns = _column_table(dx, dz, lo_c, hi_c, c0, c1)
    rows = _row_table(dy, lo_c, hi_c, r0, r1)
    # Only a box whose top (bottom) is below (above) the camera can show that face; only a box
    # that reaches within 0.05 of the camera plane needs the near > 0.05 test.
    flat = (lo_c[:, 1] > 0) | (hi_c[:, 1] < 0)
    close = np.minimum.reduceat(columns.near, columns.start) <= _F(0.05) if V else flat
    _slab_test_boxes(depth, entry, columns, rows, (r0, r1, c0, c1), flat, close)
    z1 = np.zeros(1, np.int64)
    return View((Hs, Ws), c, dx, dy, dz, depth, entry, np.where(ground, GROUND_ID, SKY_ID).astype(np.int32),
                depth_row, Hs - int(ground.sum()), np.concatenate([z1, index[columns.box]]),
                np.concatenate([z1, columns.col]), np.concatenate([np.full(1, np.inf, _F), columns.near]),
                np.concatenate([z1.astype(np.int32), columns.axis]))


def _hits(view):
    """The ground truth of a (scale 1) view: depth, ids and world points per pixel."""
    depth, c = view.depth, view.centre
    box_id = np.concatenate([np.zeros(1, np.int32), (view.box[1:] + 1).astype(np.int32)])
    ids = np.where(view.entry > 0, box_id.take(view.entry & (TOP_FACE - 1)), view.id_row[:, None])
    points = (c[0] + view.dx * depth, c[1] + view.dy[:, None] * depth, c[2] + view.dz * depth)
    return Hits(depth, ids, points)


_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])
_CORNER_BITS = np.array([[(k >> 2) & 1, (k >> 1) & 1, k & 1] for k in range(8)], dtype=bool)


def screen_rectangles(lo: np.ndarray, hi: np.ndarray, pose: np.ndarray, K: np.ndarray, height: int, width: int,
                      near: float = 0.1, max_depth: float = SKY_DEPTH) -> tuple[np.ndarray, np.ndarray]:
    """(box indices (V,), rectangles (V, 4) as r0, r1, c0, c1) of the boxes in view: the pixel
    rectangle covered by each box's projection after clipping it at the near plane, with a
    margin. All boxes at once (numpy float32; pose (4, 4) and K numpy)."""
    corners = np.where(_CORNER_BITS, hi[:, None], lo[:, None])                          # (B, 8, 3)
    world_to_cam = _world_to_camera(pose)
    cam = corners @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    a, b = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]                                   # (B, 12, 3)
    s = np.clip((_F(near) - a[..., 2]) / (b[..., 2] - a[..., 2] + _F(1e-12)), 0, 1)[..., None]
    crossing = a + s * (b - a)
    crosses = (a[..., 2] - _F(near)) * (b[..., 2] - _F(near)) < 0
    points = np.concatenate([cam, crossing], 1)                                         # (B, 20, 3)
    usable = np.concatenate([cam[..., 2] > _F(near), crosses], 1)
    z = np.maximum(points[..., 2], _F(near))
    u = K[0, 0] * points[..., 0] / z + K[0, 2]
    v = K[1, 1] * points[..., 1] / z + K[1, 2]
    big = _F(1e9)
    c0 = np.clip(np.floor(np.where(usable, u, big).min(1)) - 1, 0, width)
    c1 = np.clip(np.ceil(np.where(usable, u, -big).max(1)) + 2, 0, width)
    r0 = np.clip(np.floor(np.where(usable, v, big).min(1)) - 1, 0, height)
    r1 = np.clip(np.ceil(np.where(usable, v, -big).max(1)) + 2, 0, height)
    nearest = np.where(usable[:, :8], cam[..., 2], big).min(1)
    visible = usable.any(1) & (c0 < c1) & (r0 < r1) & (nearest < max_depth)
    index = np.flatnonzero(visible)
    return index, np.stack([r0, r1, c0, c1], 1).astype(np.int64)[index]


# ----------------------------------------------------------------------------- shading

SUN = torch.tensor([0.35, -0.85, 0.4]) / math.sqrt(0.35 ** 2 + 0.85 ** 2 + 0.4 ** 2)
_LAMBERT = (0.45 + 0.55 * SUN.abs()).numpy()   # diffuse light of x, y, z facing faces (0.45 + 0.55 |n . sun|)
_GROUND_LIGHT = 0.55 + 0.45 * float(-SUN[1])
_MASK = TEXTURE_SIZE - 1
# Side faces' patterns by texel row (16 per metre of height), repeating every _SIDE_PERIOD rows:
# cars and poles a dark band every 0.5 m, building columns plain or windows in the upper half
# of every 2 m storey. One lookup per sample instead of a remainder and two selects.
_SIDE_PERIOD = 32
_BANDS, _PLAIN, _WINDOWS = 0, _SIDE_PERIOD, 2 * _SIDE_PERIOD
_SIDE_DIM = np.ones(3 * _SIDE_PERIOD, _F)
_SIDE_DIM[_BANDS:_BANDS + _SIDE_PERIOD:8] = 0.5
_SIDE_DIM[_WINDOWS + 17:_WINDOWS + _SIDE_PERIOD] = 0.35
# Samples shaded at a time: a whole 128x416 view at 2 x 2, so that few numpy calls per view leave
# two render threads seldom waiting for the GIL (1 << 15 ran 2 threads at 55 frames/s, this
# 63-65); larger views still go in bands, bounding the temporaries.
_BAND = 1 << 18


def _texel_index(u, v):
    """Flat texel index (int64) of surface coordinates u, v (8 texels per unit, wrapping)."""
    iv = np.floor(v * _F(8)).astype(np.int64)
    iv &= _MASK
    iv <<= 9
    iu = np.floor(u * _F(8)).astype(np.int64)
    iu &= _MASK
    iv += iu
    return iv


def _entry_table(view: View, lo_e: np.ndarray, is_building: np.ndarray, colours: np.ndarray) -> torch.Tensor:
    """The shading properties of the column tables' entries (entry 0 a dummy) as the rows of one
    (6, entries) float32 table, so that a single index_select per band fetches all: v's origin,
    the texel column and the side pattern (both as int32 bits), then colour x light (3 rows).

    A side hit lies at depth near_xz of its entry, so its surface coordinate u (so its texel
    column and window column), its light and its box's colour, origin and pattern are
    properties of its (box, column) entry. lo_e and is_building: the entries' boxes' min
    corners and whether they are buildings."""
    c, dx, dz = view.centre, view.dx, view.dz
    box, col, axis = view.box, view.col, view.axis_xz
    # Per column-table entry: the side hit at depth near_xz.
    d_e = np.where(np.isfinite(view.near_xz), view.near_xz, _F(0))
    x_e, z_e = c[0] + dx[col] * d_e, c[2] + dz[col] * d_e
    u_e = np.where(axis == 0, z_e - lo_e[:, 2], x_e - lo_e[:, 0])
    table = np.empty((6, len(box)), _F)
    table[0] = lo_e[:, 1]                                                   # v's origin
    table[1].view(np.int32)[:] = np.floor((u_e * _F(2.0) + _F(101)) * _F(8)).astype(np.int32) & _MASK
    window = is_building & (_remainder(u_e, 2.5) > _F(1.4))
    table[2].view(np.int32)[:] = np.where(window, _WINDOWS, np.where(is_building, _PLAIN, _BANDS))
    table[3:] = colours[box].T * _LAMBERT[axis]
    return torch.from_numpy(table)


def _sky_gradient(rows: int) -> np.ndarray:
    """The sky's colour (3, rows) per sample row: light blue, paler towards the horizon."""
    sky_rows = torch.linspace(0, 1, rows).numpy()      # torch's float32 linspace
    return np.stack([_F(0.55) + _F(0.2) * sky_rows, _F(0.7) + _F(0.15) * sky_rows, _F(0.95) - _F(0.05) * sky_rows])


def _top_faces(view: View, lo_e: np.ndarray, is_building: np.ndarray, colours: np.ndarray, box_tex: np.ndarray):
    """(the flat indices of the samples on top faces, ascending; their (texel, colour x light (3, n),
    dim), or None if there are none). Top faces are few and both their surface coordinates vary,
    so they are shaded for the whole view at once: cars and poles dark stripes every 0.5 m,
    buildings' roofs dark patches."""
    Ws = view.shape[1]
    c, dx, dz = view.centre, view.dx, view.dz
    flat_depth, flat_entry = view.depth.reshape(-1), view.entry.reshape(-1)
    top = np.flatnonzero(flat_entry >= TOP_FACE)
    if not len(top):
        return top, None
    et, dt = flat_entry[top] & (TOP_FACE - 1), flat_depth[top]
    ct = top % Ws
    lt = lo_e[et]
    u = (c[0] + dx[ct] * dt) - lt[:, 0]
    vt = (c[2] + dz[ct] * dt) - lt[:, 2]
    bt = is_building[et]
    top_texel = box_tex.take(_texel_index(u * _F(2.0) + _F(101), vt * _F(2.0)))
    top_rgb = colours[view.box[et]].T * _LAMBERT[1]
    top_dim = np.ones(len(top), _F)
    np.copyto(top_dim, _F(0.5), where=~bt & (_remainder(vt, 0.5) < _F(0.08)))
    np.copyto(top_dim, _F(0.35), where=bt & (_remainder(u, 2.5) > _F(1.4)) & (_remainder(vt, 3.0) > _F(1.6)))
    return top, (top_texel, top_rgb, top_dim)


def _ground_tones(view: View, tex: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the flat indices of the samples that see the ground, ascending, and their shade): the
    ground where seen (rows from ground_from on, no box), shaded for the whole view at once: the
    road with its dashed centre line and edge lines, tiled pavement beside it."""
    Ws = view.shape[1]
    c, dx, dz = view.centre, view.dx, view.dz
    g = view.ground_from
    rows, cols = np.nonzero(view.entry[g:] == 0)
    rows += g
    t_g = view.depth_row.take(rows)
    seen = rows * Ws + cols
    x, z = c[0] + dx[cols] * t_g, c[2] + dz[cols] * t_g
    ax = np.abs(x)
    road = ax < _F(ROAD_HALF_WIDTH)
    tone = tex.take(_texel_index(np.where(road, x * _F(1.5), x * _F(0.7) + _F(37)),
                                 np.where(road, z * _F(1.5), z * _F(0.7))))
    tone = np.where(road, _F(0.28) + _F(0.25) * tone, _F(0.5) + _F(0.3) * tone)
    pavement = np.flatnonzero(~road)     # tiles: joints every 1.2 m off the road
    xp, zp = x[pavement], z[pavement]
    tiles = (_remainder(zp, 1.2) < _F(0.06)) | (_remainder(xp, 1.2) < _F(0.06))
    tone[pavement[tiles]] *= _F(0.6)
    centre = np.flatnonzero(ax < _F(0.08))     # the dashed centre line and the edge lines
    tone[centre[_remainder(z[centre], 6.0) < _F(3.0)]] = _F(0.92)
    tone[np.abs(ax - _F(ROAD_HALF_WIDTH - 0.15)) < _F(0.08)] = _F(0.92)
    tone *= _F(_GROUND_LIGHT)
    return seen, tone


def _shade_band(view: View, r0: int, r1: int, table: torch.Tensor, box_tex: np.ndarray, top: tuple,
                sky: np.ndarray, ground: tuple) -> np.ndarray:
    """The shaded samples (3, r1 - r0, Ws) of the sample rows [r0, r1) of a view.

    Box hits are shaded from the entry table (:func:`_entry_table`), fetched for the band's
    samples by one index_select; per sample only the height coordinate v and what follows from
    it are computed. Side faces' dark bands and windows are a lookup by texel row (_SIDE_DIM).
    top: (flat indices, shading) of the top-face hits (:func:`_top_faces`), pasted over the
    side shading; sky: :func:`_sky_gradient`; ground: (flat indices, tones) (:func:`_ground_tones`)."""
    Ws = view.shape[1]
    c, dy = view.centre, view.dy
    depth, entry = view.depth[r0:r1], view.entry[r0:r1]
    e = (entry & (TOP_FACE - 1)).reshape(-1)
    lo_y, iu, pattern, *rgb = table.index_select(1, torch.from_numpy(e)).numpy()
    v = (c[1] + dy[r0:r1, None] * depth).reshape(-1)
    v -= lo_y
    t = np.floor(v * _F(16)).astype(np.int64)     # (v * 2) * 8, exactly: the texel row, unwrapped
    dim = _SIDE_DIM.take((t & (_SIDE_PERIOD - 1)) + pattern.view(np.int32))
    t &= _MASK
    t <<= 9
    t += iu.view(np.int32)
    texel = box_tex.take(t)
    top, top_shading = top
    t0, t1 = np.searchsorted(top, (r0 * Ws, r1 * Ws))
    if t1 > t0:
        top_texel, top_rgb, top_dim = top_shading
        at = top[t0:t1] - r0 * Ws
        texel[at], dim[at] = top_texel[t0:t1], top_dim[t0:t1]
        for k in range(3):
            rgb[k][at] = top_rgb[k, t0:t1]
    texel *= dim
    out = np.empty((3, r1 - r0, Ws), _F)
    g0 = min(max(view.ground_from, r0), r1)      # rows [r0, g0) see the sky, the rest the ground
    sky_seen = entry[:g0 - r0] == 0
    seen, tone = ground
    s0, s1 = np.searchsorted(seen, (r0 * Ws, r1 * Ws))
    for k in range(3):
        np.multiply(rgb[k], texel, out=out[k].reshape(-1))     # (colour * light) * (texel * dim)
        np.copyto(out[k, :g0 - r0], sky[k, r0:g0, None], where=sky_seen)
        out[k].reshape(-1)[seen[s0:s1] - r0 * Ws] = tone[s0:s1]
    return out


def _pixel_means(samples: np.ndarray, s: int) -> np.ndarray:
    """The means (3, h, w) of the s x s windows of samples (3, h * s, w * s)."""
    # The window's samples summed in row-major order, over s * s (as avg_pool2d). Every sample
    # lies in [0, 1] by construction (colours, lights, shades and tones <= 1), so the means need
    # no clipping.
    total = samples[:, 0::s, 0::s] + samples[:, 0::s, 1::s] if s > 1 else samples.copy()
    for i in range(s):
        for j in range(s):
            if i * s + j > 1:
                total += samples[:, i::s, j::s]
    if s > 1:
        total /= _F(s * s)
    return total


def _image(view, lo, colours, building, seed, s):
    """The anti-aliased RGB image (3, H, W) of a view cast at scale s: its samples shaded —
    textures fixed to each surface (object-local for boxes, whose min corners at this frame
    are lo), Lambert shading, a sky gradient — and averaged over each pixel's s x s samples.

    Box hits are shaded from the column tables (:func:`_entry_table`, :func:`_shade_band`), the
    few top-face hits on their own (:func:`_top_faces`), the ground only where it is seen
    (:func:`_ground_tones`). Views of over _BAND samples are shaded in bands of rows.
    """
    Hs, Ws = view.shape
    tex, box_tex = _texture(seed)
    lo_e, is_building = lo[view.box], building[view.box]
    table = _entry_table(view, lo_e, is_building, colours)
    sky = _sky_gradient(Hs)
    top = _top_faces(view, lo_e, is_building, colours, box_tex)
    ground = _ground_tones(view, tex)
    H, W = Hs // s, Ws // s
    image = np.empty((3, H, W), _F)
    band = max(1, _BAND // (Ws * s)) * s
    for r0 in range(0, Hs, band):
        r1 = min(Hs, r0 + band)
        image[:, r0 // s:r1 // s] = _pixel_means(_shade_band(view, r0, r1, table, box_tex, top, sky, ground), s)
    return image


# ----------------------------------------------------------------------------- sequences

CACHE_VERSION = 5   # part of the cache key: bump whenever the rendered output changes
# Frames rendered at once, on threads (numpy releases the GIL; the output does not depend on it).
# Measured at 128x416, 2 x 2 supersampling, on an otherwise idle 2-core Intel Xeon: 2 threads 64 frames/s
# against 48 for 1 (the shading is bound by memory traffic, so not 2x).
RENDER_THREADS = min(2, os.cpu_count() or 1)


@contextlib.contextmanager
def _torch_threads(n):
    """torch's intra-op threads set to n meanwhile: the few torch calls here are small, and
    OpenMP threads spinning at barriers cost far more than they bring on a busy machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _render_view(pose, K, height, width, lo, hi, colours, building, seed, samples, centre=True):
    """(centre hits or None, anti-aliased image (3, H, W)) of a view (numpy in and out): the
    image is the mean of samples x samples sub-pixel casts; for odd `samples` the centre
    sub-sample doubles as the exact pixel-centre ground truth, otherwise the pixel centres get a
    cast of their own."""
    boxes = screen_rectangles(lo, hi, pose, K, height, width)
    dense = cast(pose, K, height, width, lo, hi, boxes, samples)
    image = _image(dense, lo, colours, building, seed, samples)
    if not centre:
        return None, image
    if samples % 2 == 1:
        hits, k = _hits(dense), samples // 2
        return Hits(hits.depth[k::samples, k::samples], hits.ids[k::samples, k::samples],
                    tuple(p[k::samples, k::samples] for p in hits.points)), image
    return _hits(cast(pose, K, height, width, lo, hi, boxes)), image


def _flow_between(hits_a, pose_b, K, velocities, step, hits_b, flow, occlusion=None):
    """Writes the flow (2, H, W) from view a to view b (the object motion between them is
    velocity * step) into flow and, if given, the occlusion (1, H, W) into occlusion: 1 where a
    pixel of a is hidden in b or leaves the image. numpy; pose_b and K torch."""
    H, W = hits_a.depth.shape
    world_to_cam = _world_to_camera(pose_b.numpy())
    R, t = world_to_cam[:3, :3], world_to_cam[:3, 3]
    moved = []
    for k in range(3):     # world points moved with their objects
        p = hits_a.points[k]
        if velocities[:, k].any():
            p = p + np.concatenate([np.zeros(2, _F), velocities[:, k] * _F(step)]).take(hits_a.ids + 1)
        moved.append(p)
    cam = []
    for k in range(3):     # moved @ R.T + t, skipping the zero factors of an upright camera
        acc = np.full((H, W), t[k], _F)
        for j in range(3):
            if R[k, j] == 1:
                acc += moved[j]
            elif R[k, j] != 0:
                acc += R[k, j] * moved[j]
        cam.append(acc)
    cx, cy, cz = cam
    Kn = K.numpy()
    z = np.maximum(cz, _F(1e-3))
    u = Kn[0, 0] * cx / z + Kn[0, 2]
    v = Kn[1, 1] * cy / z + Kn[1, 2]
    np.subtract(u, np.arange(W, dtype=_F), out=flow[0])
    np.subtract(v, np.arange(H, dtype=_F)[:, None], out=flow[1])
    if occlusion is None:
        return
    inside = (u >= 0) & (u <= _F(W - 1)) & (v >= 0) & (v <= _F(H - 1)) & (cz > _F(1e-3))
    seen = np.clip(np.round(v), 0, H - 1).astype(np.intp) * W + np.clip(np.round(u), 0, W - 1).astype(np.intp)
    seen_depth, seen_id = hits_b.depth.take(seen), hits_b.ids.take(seen)
    visible = inside & ((seen_id == hits_a.ids) | (np.abs(seen_depth - cz) < _F(0.03) * cz + _F(0.05)))
    visible &= cz <= seen_depth * _F(1.03) + _F(0.1)
    np.logical_not(visible, out=occlusion[0], casting="unsafe")


def _world_tensors(seed: int, num_frames: int, opts: WorldOptions):
    """The world of a sequence as arrays: (camera-to-world poses (N, 4, 4), the boxes' min and max
    corners and velocities (B, 3) at frame 0, torch float32; their colours (B, 3) float32 and
    whether each is a building, numpy; whether an id moves, numpy, indexed by id + 1)."""
    poses_np, boxes = make_world(seed, num_frames, opts)
    poses = torch.tensor(poses_np, dtype=torch.float32)
    lo = torch.tensor(np.stack([b.lo for b in boxes]), dtype=torch.float32)
    hi = torch.tensor(np.stack([b.hi for b in boxes]), dtype=torch.float32)
    velocities = torch.tensor(np.stack([b.velocity for b in boxes]), dtype=torch.float32)
    colours = torch.tensor(np.stack([b.colour for b in boxes]), dtype=torch.float32).numpy()
    building = np.array([b.kind == "building" for b in boxes])
    moving_box = np.concatenate([[False, False], (velocities.abs().sum(-1) > 0).numpy()])   # by id + 1
    return poses, lo, hi, velocities, colours, building, moving_box


def _run_stages(*stages) -> None:
    """Runs each (function, count) of stages on range(count), on RENDER_THREADS threads (numpy
    releases the GIL), a stage once the one before has finished."""
    if RENDER_THREADS > 1:
        with ThreadPoolExecutor(RENDER_THREADS) as pool:
            for function, count in stages:
                list(pool.map(function, range(count)))
    else:
        for function, count in stages:
            for i in range(count):
                function(i)


def _render(seed: int, num_frames: int, height: int, width: int, opts: WorldOptions) -> dict[str, torch.Tensor]:
    """What :func:`render_sequence` returns, rendered: the frames, then the flows between them."""
    poses, lo, hi, velocities, colours, building, moving_box = _world_tensors(seed, num_frames, opts)
    K = intrinsics(height, width)
    right_offset = torch.eye(4)
    right_offset[0, 3] = STEREO_BASELINE
    K_n = K.numpy()
    v = velocities.numpy()
    N, H, W = num_frames, height, width
    images = np.empty((N, 3, H, W), _F)
    images_right = np.empty((N, 3, H, W), _F) if opts.stereo else None
    depth, moving = np.empty((N, 1, H, W), _F), np.empty((N, 1, H, W), _F)
    forward, backward = np.empty((N - 1, 2, H, W), _F), np.empty((N - 1, 2, H, W), _F)
    occlusion = np.empty((N - 1, 1, H, W), _F)
    hits = [None] * N

    def frame(i):
        lo_i, hi_i = (lo + velocities * i).numpy(), (hi + velocities * i).numpy()
        scene = (lo_i, hi_i, colours, building, seed, opts.supersampling)
        hits[i], images[i] = _render_view(poses[i].numpy(), K_n, H, W, *scene)
        depth[i, 0] = hits[i].depth
        moving[i, 0] = moving_box.take(hits[i].ids + 1)
        if opts.stereo:
            right = (poses[i] @ right_offset).numpy()
            images_right[i] = _render_view(right, K_n, H, W, *scene, centre=False)[1]

    def flows(i):
        _flow_between(hits[i], poses[i + 1], K, v, 1.0, hits[i + 1], forward[i], occlusion[i])
        _flow_between(hits[i + 1], poses[i], K, v, -1.0, hits[i], backward[i])

    with _torch_threads(1):
        _texture(seed)
        _run_stages((frame, N), (flows, N - 1))
    out = {"images": images, "depth": depth, "K": K, "poses": poses, "baseline": torch.tensor(STEREO_BASELINE),
           "flow_forward": forward, "flow_backward": backward, "occlusion": occlusion, "moving_mask": moving}
    out = {k: torch.from_numpy(a) if isinstance(a, np.ndarray) else a for k, a in out.items()}
    if opts.stereo:
        out["images_right"] = torch.from_numpy(images_right)
    return out


def render_sequence(seed: int, num_frames: int, height: int, width: int, cache_dir: str | None = None,
                    **options) -> dict[str, torch.Tensor]:
    """Renders a sequence of the synthetic world with exact ground truth.

    Args:
        seed: scene and trajectory seed (deterministic). num_frames >= 2.
        height, width: image size. cache_dir: if given, results are cached there as .npz,
            keyed by every generation parameter and CACHE_VERSION.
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
        key = hashlib.sha1(repr((seed, num_frames, height, width, sorted(asdict(opts).items()),
                                 CACHE_VERSION)).encode()).hexdigest()[:16]
        cache_dir = os.path.expanduser(cache_dir)   # "~/.cache/..." is the user's, not a folder named "~"
        path = os.path.join(cache_dir, f"synthetic_{key}.npz")
        if os.path.exists(path):
            with np.load(path) as data:
                return {k: torch.from_numpy(data[k]) for k in data.files}
    out = _render(seed, num_frames, height, width, opts)
    if key is not None:
        os.makedirs(cache_dir, exist_ok=True)
        atomic_write(path, lambda f: np.savez_compressed(f, **{k: v.numpy() for k, v in out.items()}))
    return out


def benchmark(height: int = 128, width: int = 416, frames: int = 20, **options) -> tuple[float, float]:
    """(wall-clock, CPU-time) frames per second of render_sequence (no cache), in this process.
    On a shared machine the CPU-time figure is the one to compare with an idle machine's."""
    import time

    render_sequence(0, 2, height, width, **options)  # warm-up: textures, allocator
    start, cpu = time.perf_counter(), time.process_time()
    render_sequence(1, frames, height, width, **options)
    return frames / (time.perf_counter() - start), frames / (time.process_time() - cpu)

