"""File formats of the real datasets: numpy in, numpy out.

Every reader checks what it reads and raises :class:`DataFileError` (a ``ValueError``) whose
message starts with the file's path and says what is wrong (truncated, wrong magic number, a
line without 12 numbers, a missing calibration key, ...); a missing file raises
``FileNotFoundError`` naming the file. Nothing here returns half-read data.

Conventions (see docs/evaluation.md):

- Flow is (H, W, 2) float32 in pixels, channel 0 = u (x, to the right), 1 = v (y, down).
- Image sizes returned by calibration helpers are (W, H), as KITTI's S_rect entries store them;
  arrays are (H, W, ...).
- Depth is in metres, 0 = no measurement.

Example (a round trip through a KITTI flow PNG)::

    >>> import numpy as np, os, tempfile
    >>> flow = np.zeros((4, 5, 2), np.float32); flow[..., 0] = 1.5
    >>> path = os.path.join(tempfile.mkdtemp(), "f.png")
    >>> write_kitti_flow_png(path, flow)
    >>> back, valid = read_kitti_flow_png(path)
    >>> float(back[0, 0, 0]), bool(valid.all())
    (1.5, True)
"""
import os

import cv2
import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "DataFileError", "read_kitti_flow_png", "write_kitti_flow_png", "read_flo", "write_flo",
    "flo_unknown_mask", "read_kitti_disparity_png", "write_kitti_disparity_png",
    "read_kitti_poses", "read_kitti_poses_indexed", "write_kitti_poses", "read_calib_file",
    "read_velodyne", "kitti_raw_intrinsics", "kitti_cam_to_cam_intrinsics",
    "kitti_projection_intrinsics", "velodyne_to_depth_raw", "project_velodyne_object",
    "velodyne_to_depth_object", "read_image", "read_png_mask", "read_sintel_cam",
    "FLO_MAGIC", "FLO_UNKNOWN_THRESHOLD",
]

FLO_MAGIC = 202021.25
FLO_UNKNOWN_THRESHOLD = 1e9     # Middlebury: |value| > 1e9 marks an unknown pixel
KITTI_FLOW_OFFSET = 2.0 ** 15   # KITTI flow PNG: value = flow * 64 + 2^15
KITTI_FLOW_SCALE = 64.0
KITTI_DISP_SCALE = 256.0        # KITTI disparity PNG: value = disparity * 256, 0 = invalid


class DataFileError(ValueError):
    """A data file exists but cannot be used; the message starts with the file's path."""

    def __init__(self, path: str, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


def _require_file(path):
    if not os.path.isfile(path):
        what = "is a directory, not a file" if os.path.isdir(path) else "no such file"
        raise FileNotFoundError(f"{path}: {what}")


def _imread(path, flags):
    _require_file(path)
    # np.fromfile + imdecode: also works for non-ASCII paths, and an empty file gives None.
    data = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise DataFileError(path, "cannot be decoded as an image (empty, truncated or corrupt)")
    return img


# ---------------------------------------------------------------------------------------------
# Images
# ---------------------------------------------------------------------------------------------

def read_image(path: str) -> np.ndarray:
    """An image file as float32 (H, W, 3) RGB in [0, 1].

    Grey images are repeated to three channels; 16-bit images are divided by 65535.
    Raises FileNotFoundError / DataFileError naming the file when it is absent or unreadable.
    """
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[..., :3]
    elif img.shape[2] != 3:
        raise DataFileError(path, f"image has {img.shape[2]} channels, expected 1, 3 or 4")
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(img.dtype)
    if scale is None:
        raise DataFileError(path, f"unsupported image dtype {img.dtype}")
    rgb = np.ascontiguousarray(img[..., ::-1])
    return (rgb.astype(np.float32) / np.float32(scale)).astype(np.float32)


def read_png_mask(path: str) -> np.ndarray:
    """A single-channel 8/16-bit mask PNG as bool (H, W): True where the value is > 0.

    Used for Sintel occlusions/invalid masks (255 = set) and KITTI obj_map (0 = background).
    """
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:
        img = img[..., 0]
    return img > 0


# ---------------------------------------------------------------------------------------------
# Optical flow
# ---------------------------------------------------------------------------------------------

def read_kitti_flow_png(path: str) -> tuple[np.ndarray, np.ndarray]:
    """A KITTI 2012/2015 flow PNG.

    Returns (flow float32 (H, W, 2) in pixels, valid bool (H, W)). File channels (R, G, B) =
    (u, v, valid) as uint16: u = (R - 2^15) / 64, v = (G - 2^15) / 64, valid = B > 0 (OpenCV
    reads BGR, so u = img[..., 2], v = img[..., 1]). Like the devkit's flow_read.m, the flow of
    invalid pixels is set to 0.
    """
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 3 or img.shape[2] != 3:
        raise DataFileError(path, f"KITTI flow PNG must have 3 channels, got shape {img.shape}")
    if img.dtype != np.uint16:
        raise DataFileError(path, f"KITTI flow PNG must be 16-bit, got {img.dtype}")
    img = img.astype(np.float32)
    flow = (img[..., [2, 1]] - np.float32(KITTI_FLOW_OFFSET)) / np.float32(KITTI_FLOW_SCALE)
    valid = img[..., 0] > 0
    flow[~valid] = 0.0
    return flow.astype(np.float32), valid


def write_kitti_flow_png(path: str, flow: ArrayLike, valid: ArrayLike | None = None) -> None:
    """Writes flow (H, W, 2) pixels as a KITTI flow PNG (uint16, R = u*64 + 2^15, G = v, B = valid).

    valid: bool (H, W); default = every pixel whose flow is finite. Values are rounded and clipped
    to [0, 65535] (|flow| up to 512 px); invalid pixels are written as R = G = B = 0.
    """
    flow = np.asarray(flow, dtype=np.float64)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"{path}: flow must be (H, W, 2), got shape {flow.shape}")
    finite = np.isfinite(flow).all(axis=2)
    valid = finite if valid is None else (np.asarray(valid, dtype=bool) & finite)
    if valid.shape != flow.shape[:2]:
        raise ValueError(f"{path}: valid must be {flow.shape[:2]}, got {valid.shape}")
    enc = np.clip(np.round(np.where(finite[..., None], flow, 0.0) * KITTI_FLOW_SCALE
                           + KITTI_FLOW_OFFSET), 0, 65535)
    enc[~valid] = 0
    bgr = np.stack([valid.astype(np.float64), enc[..., 1], enc[..., 0]], axis=2).astype(np.uint16)
    if not cv2.imwrite(str(path), bgr):
        raise OSError(f"{path}: cv2.imwrite failed")


def read_flo(path: str) -> np.ndarray:
    """A Middlebury / MPI-Sintel .flo file as float32 (H, W, 2).

    Layout: float32 magic 202021.25, int32 width, int32 height, then H*W (u, v) float32 pairs,
    row-major, little-endian. Middlebury's unknown pixels (values > 1e9) are returned as they
    are: mask them with :func:`flo_unknown_mask`.
    """
    _require_file(path)
    with open(path, "rb") as f:
        data = f.read()
    if len(data) < 12:
        raise DataFileError(path, f"too short for a .flo header ({len(data)} bytes, need 12)")
    magic = np.frombuffer(data, dtype="<f4", count=1)[0]
    if magic != np.float32(FLO_MAGIC):
        raise DataFileError(path, f"wrong .flo magic number {magic!r} (expected {FLO_MAGIC})")
    w, h = (int(x) for x in np.frombuffer(data, dtype="<i4", count=2, offset=4))
    if w <= 0 or h <= 0 or w > 100000 or h > 100000:
        raise DataFileError(path, f"implausible .flo size width={w} height={h}")
    expected = 12 + 8 * w * h
    if len(data) != expected:
        state = "truncated" if len(data) < expected else "has trailing bytes"
        raise DataFileError(path, f".flo file {state}: {len(data)} bytes, expected {expected} "
                                  f"for {w}x{h}")
    return np.frombuffer(data, dtype="<f4", offset=12).reshape(h, w, 2).astype(np.float32)


def write_flo(path: str, flow: ArrayLike) -> None:
    """Writes flow (H, W, 2) as a .flo file (magic 202021.25, int32 w, int32 h, float32 u,v)."""
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"{path}: flow must be (H, W, 2), got shape {flow.shape}")
    h, w = flow.shape[:2]
    with open(path, "wb") as f:
        f.write(np.array([FLO_MAGIC], dtype="<f4").tobytes())
        f.write(np.array([w, h], dtype="<i4").tobytes())
        f.write(np.ascontiguousarray(flow, dtype="<f4").tobytes())


def flo_unknown_mask(flow: ArrayLike) -> np.ndarray:
    """bool (H, W): True where a .flo pixel is unknown (|u| or |v| > 1e9, or not finite)."""
    flow = np.asarray(flow)
    bad = ~np.isfinite(flow) | (np.abs(np.nan_to_num(flow, nan=0.0)) > FLO_UNKNOWN_THRESHOLD)
    return bad.any(axis=-1)


# ---------------------------------------------------------------------------------------------
# Disparity
# ---------------------------------------------------------------------------------------------

def read_kitti_disparity_png(path: str) -> tuple[np.ndarray, np.ndarray]:
    """A KITTI disparity PNG (uint16, one channel): (disp float32 (H, W) px, valid bool (H, W)).

    disparity = value / 256; value 0 = invalid (its disparity is returned as 0).
    """
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 2:
        raise DataFileError(path, f"KITTI disparity PNG must have one channel, got {img.shape}")
    if img.dtype != np.uint16:
        raise DataFileError(path, f"KITTI disparity PNG must be 16-bit, got {img.dtype}")
    return (img.astype(np.float32) / np.float32(KITTI_DISP_SCALE)), img > 0


def write_kitti_disparity_png(path: str, disp: ArrayLike, valid: ArrayLike | None = None) -> None:
    """Writes disparity (H, W) px as a KITTI disparity PNG (uint16 value = round(disp * 256)).

    valid: bool (H, W); default = finite and > 0. Valid pixels are written as at least 1 (so a
    valid disparity below 1/512 px stays valid), invalid ones as 0; values clip at 65535/256.
    """
    disp = np.asarray(disp, dtype=np.float64)
    if disp.ndim != 2:
        raise ValueError(f"{path}: disparity must be (H, W), got shape {disp.shape}")
    finite = np.isfinite(disp)
    valid = (finite & (disp > 0)) if valid is None else (np.asarray(valid, dtype=bool) & finite)
    enc = np.clip(np.round(np.where(finite, disp, 0.0) * KITTI_DISP_SCALE), 1, 65535)
    enc[~valid] = 0
    if not cv2.imwrite(str(path), enc.astype(np.uint16)):
        raise OSError(f"{path}: cv2.imwrite failed")


# ---------------------------------------------------------------------------------------------
# Poses
# ---------------------------------------------------------------------------------------------

def _read_number_lines(path, counts):
    _require_file(path)
    rows = []
    with open(path, "r") as f:
        lines = f.read().splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    for i, line in enumerate(lines, 1):
        parts = line.split()
        if len(parts) not in counts:
            raise DataFileError(path, f"line {i} has {len(parts)} values, expected "
                                      f"{' or '.join(map(str, counts))}")
        try:
            rows.append([float(p) for p in parts])
        except ValueError as e:
            raise DataFileError(path, f"line {i} is not numeric ({e})") from None
    if not rows:
        raise DataFileError(path, "file holds no poses")
    return rows


def _to_4x4(rows12):
    a = np.asarray(rows12, dtype=np.float64).reshape(-1, 3, 4)
    out = np.zeros((a.shape[0], 4, 4))
    out[:, :3] = a
    out[:, 3, 3] = 1.0
    return out


def read_kitti_poses(path: str) -> np.ndarray:
    """A KITTI odometry pose file as float64 (N, 4, 4).

    One line per frame: 12 floats, the row-major 3x4 [R | t] (camera-to-world: camera i in the
    frame of camera 0 at frame 0). A line with any other count raises DataFileError naming the
    file and line; blank trailing lines are ignored.
    """
    return _to_4x4(_read_number_lines(path, (12,)))


def read_kitti_poses_indexed(path: str) -> tuple[np.ndarray, np.ndarray]:
    """kitti-odom-eval's estimate layout "frame_index + 12 floats" per line.

    Returns (indices int64 (N,), poses float64 (N, 4, 4)).
    """
    rows = np.asarray(_read_number_lines(path, (13,)))
    return rows[:, 0].astype(np.int64), _to_4x4(rows[:, 1:])


def write_kitti_poses(path: str, poses: ArrayLike) -> None:
    """Writes poses (N, 4, 4) or (N, 3, 4) as 12 floats per line (row-major 3x4), %.9e."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"{path}: poses must be (N, 4, 4) or (N, 3, 4), got {poses.shape}")
    np.savetxt(path, poses[:, :3, :].reshape(-1, 12), fmt="%.9e")


# ---------------------------------------------------------------------------------------------
# Calibration and LiDAR
# ---------------------------------------------------------------------------------------------

def read_calib_file(path: str) -> dict[str, np.ndarray]:
    """A "key: floats" calibration file as dict[str, float64 1-D array].

    Reads KITTI raw calib_cam_to_cam.txt / calib_velo_to_cam.txt, object calib/*.txt (P0..P3,
    R0_rect, Tr_velo_to_cam, ...) and odometry calib.txt. Entries whose values are not numbers
    (calib_time: 09-Jan-2012 13:57:47) are SKIPPED, as monodepth2's read_calib_file does.
    Blank lines are ignored; a non-blank line without ':' raises DataFileError.
    """
    _require_file(path)
    out = {}
    with open(path, "r") as f:
        for i, line in enumerate(f, 1):
            if not line.strip():
                continue
            if ":" not in line:
                raise DataFileError(path, f"line {i} is not 'key: values': {line.strip()[:60]!r}")
            key, value = line.split(":", 1)
            try:
                out[key.strip()] = np.array([float(x) for x in value.split()], dtype=np.float64)
            except ValueError:
                pass  # calib_time and other text entries
    return out


def _calib_entry(calib, key, path, size):
    if key not in calib:
        raise DataFileError(path, f"calibration key {key!r} missing (keys present: "
                                  f"{', '.join(sorted(calib)) or 'none'})")
    value = calib[key]
    if value.size != size:
        raise DataFileError(path, f"calibration key {key!r} has {value.size} values, "
                                  f"expected {size}")
    return value


def read_velodyne(path: str) -> np.ndarray:
    """A KITTI Velodyne scan (.bin) as float32 (N, 4): x forward, y left, z up (m), reflectance."""
    _require_file(path)
    size = os.path.getsize(path)
    if size % 16:
        raise DataFileError(path, f"size {size} bytes is not a multiple of 16 (4 float32 per "
                                  f"point): truncated or not a Velodyne scan")
    return np.fromfile(path, dtype="<f4").reshape(-1, 4).astype(np.float32)


def _stereo_pair(camera):
    if camera not in (0, 1, 2, 3):
        raise ValueError(f"camera must be 0, 1, 2 or 3, got {camera}")
    return (0, 1) if camera < 2 else (2, 3)


def kitti_raw_intrinsics(calib_dir: str, camera: int = 2) -> tuple[np.ndarray, tuple[int, int], float]:
    """Intrinsics of a KITTI raw camera from ``calib_dir/calib_cam_to_cam.txt``.

    Returns (K float64 (3, 3) = P_rect_0x[:, :3], image_size (W, H) ints from S_rect_0x,
    baseline_m): the stereo baseline of the pair holding ``camera`` (2/3 for colour, 0/1 for
    grey), (P_rect_left[0, 3] - P_rect_right[0, 3]) / P_rect_left[0, 0], positive (0.53272 m for
    2011_09_26's colour pair).
    """
    return kitti_cam_to_cam_intrinsics(os.path.join(calib_dir, "calib_cam_to_cam.txt"), camera)


def kitti_cam_to_cam_intrinsics(path: str, camera: int = 2) -> tuple[np.ndarray, tuple[int, int], float]:
    """:func:`kitti_raw_intrinsics` for a calib_cam_to_cam file given by its path (the KITTI
    2015 ``calib_cam_to_cam/%06d.txt`` files share the raw layout)."""
    calib = read_calib_file(path)
    left, right = _stereo_pair(camera)
    P = _calib_entry(calib, f"P_rect_0{camera}", path, 12).reshape(3, 4)
    P_l = _calib_entry(calib, f"P_rect_0{left}", path, 12).reshape(3, 4)
    P_r = _calib_entry(calib, f"P_rect_0{right}", path, 12).reshape(3, 4)
    size = _calib_entry(calib, f"S_rect_0{camera}", path, 2)
    baseline = (P_l[0, 3] - P_r[0, 3]) / P_l[0, 0]
    return P[:, :3].copy(), (int(round(size[0])), int(round(size[1]))), float(baseline)


def kitti_projection_intrinsics(path: str, camera: int = 2) -> tuple[np.ndarray, float]:
    """(K float64 (3, 3), baseline_m) from a "P0: ... P3:" calib file (KITTI object, KITTI 2012
    calib/*.txt, odometry sequences/NN/calib.txt). K = Px[:, :3]; baseline of the stereo pair
    holding ``camera``, (P_left[0, 3] - P_right[0, 3]) / P_left[0, 0]. No image size is stored
    in these files."""
    calib = read_calib_file(path)
    left, right = _stereo_pair(camera)
    P = _calib_entry(calib, f"P{camera}", path, 12).reshape(3, 4)
    P_l = _calib_entry(calib, f"P{left}", path, 12).reshape(3, 4)
    P_r = _calib_entry(calib, f"P{right}", path, 12).reshape(3, 4)
    return P[:, :3].copy(), float((P_l[0, 3] - P_r[0, 3]) / P_l[0, 0])


def _scatter_nearest(rows, cols, depth, shape):
    """Depth map (H, W) from integer pixels; duplicates keep the nearest; negatives to 0."""
    out = np.zeros(shape, dtype=np.float64)
    if depth.size:
        order = np.argsort(-depth, kind="stable")   # far first, so the nearest is written last
        out[rows[order], cols[order]] = depth[order]
    out[out < 0] = 0
    return out.astype(np.float32)


def velodyne_to_depth_raw(calib_dir: str, velo_path: str, camera: int = 2, image_size: tuple[int, int] | None = None,
                          depth: str = "velodyne_x") -> np.ndarray:
    """Sparse depth GT (H, W) float32 metres from a KITTI raw Velodyne scan (Eigen-split protocol).

    Exactly monodepth2's ``generate_depth_map`` (export_gt_depth.py calls it with
    vel_depth=True; SfMLearner's kitti_eval does the same):
    points with x >= 0; project with P_rect_0x @ R_rect_00 (4x4) @ [R|T velo->cam] (4x4) from
    calib_cam_to_cam.txt / calib_velo_to_cam.txt; pixel = round(u) - 1, round(v) - 1 (numpy
    round, half to even); keep pixels inside the image; duplicates keep the nearest; negative
    values become 0 (= no GT).

    image_size: (W, H); default S_rect_0x of the camera. depth: "velodyne_x" (default, the
    reference: the point's forward coordinate x in the Velodyne frame) or "camera_z" (the
    projection's third row, monodepth2's vel_depth=False variant).
    """
    if depth not in ("velodyne_x", "camera_z"):
        raise ValueError(f"depth must be 'velodyne_x' or 'camera_z', got {depth!r}")
    c2c_path = os.path.join(calib_dir, "calib_cam_to_cam.txt")
    v2c_path = os.path.join(calib_dir, "calib_velo_to_cam.txt")
    cam2cam = read_calib_file(c2c_path)
    velo2cam = read_calib_file(v2c_path)
    T = np.eye(4)
    T[:3, :3] = _calib_entry(velo2cam, "R", v2c_path, 9).reshape(3, 3)
    T[:3, 3] = _calib_entry(velo2cam, "T", v2c_path, 3)
    R_rect = np.eye(4)
    R_rect[:3, :3] = _calib_entry(cam2cam, "R_rect_00", c2c_path, 9).reshape(3, 3)
    P_rect = _calib_entry(cam2cam, f"P_rect_0{camera}", c2c_path, 12).reshape(3, 4)
    if image_size is None:
        s = _calib_entry(cam2cam, f"S_rect_0{camera}", c2c_path, 2)
        image_size = (int(round(s[0])), int(round(s[1])))
    W, H = (int(x) for x in image_size)

    velo = read_velodyne(velo_path).astype(np.float64)
    velo = velo[velo[:, 0] >= 0]
    velo[:, 3] = 1.0
    pts = (P_rect @ R_rect @ T @ velo.T).T
    with np.errstate(divide="ignore", invalid="ignore"):
        pts[:, :2] = pts[:, :2] / pts[:, 2:3]
    value = velo[:, 0] if depth == "velodyne_x" else pts[:, 2]
    u = np.round(pts[:, 0]) - 1
    v = np.round(pts[:, 1]) - 1
    keep = (u >= 0) & (v >= 0) & (u < W) & (v < H)   # NaN compares False: dropped
    return _scatter_nearest(v[keep].astype(np.int64), u[keep].astype(np.int64), value[keep], (H, W))


def project_velodyne_object(calib_path: str, velo_path: str, image_size: tuple[int, int], min_depth: float = 0.1
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Projects a KITTI object-benchmark scan into image 2 (object calib layout).

    x_img = P2 @ R0_rect (4x4) @ Tr_velo_to_cam (4x4) @ [x y z 1]^T. Keeps points with camera
    depth z > min_depth whose continuous pixel lies in the image, 0 <= u < W and 0 <= v < H
    (this convention reproduces the point counts of kitti_object_velodyne/PROVENANCE.txt:
    20285 and 18630). image_size: (W, H).

    Returns (uv float64 (N, 2) continuous pixel coordinates, depth_z float64 (N,) camera depth
    in metres (the projection's third row), velo float32 (N, 4) the kept points).
    """
    calib = read_calib_file(calib_path)
    P2 = _calib_entry(calib, "P2", calib_path, 12).reshape(3, 4)
    R0 = np.eye(4)
    R0[:3, :3] = _calib_entry(calib, "R0_rect", calib_path, 9).reshape(3, 3)
    Tr = np.eye(4)
    Tr[:3] = _calib_entry(calib, "Tr_velo_to_cam", calib_path, 12).reshape(3, 4)
    W, H = (int(x) for x in image_size)
    velo = read_velodyne(velo_path)
    X = np.concatenate([velo[:, :3].astype(np.float64), np.ones((len(velo), 1))], axis=1)
    p = (P2 @ R0 @ Tr @ X.T).T
    z = p[:, 2]
    front = z > min_depth
    uv = np.full((len(p), 2), -1.0)
    uv[front] = p[front, :2] / z[front, None]
    keep = front & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    return uv[keep], z[keep], velo[keep]


def velodyne_to_depth_object(calib_path: str, velo_path: str, image_size: tuple[int, int], depth: str = "camera_z",
                             min_depth: float = 0.1) -> np.ndarray:
    """Sparse depth (H, W) float32 metres from a KITTI object scan and its calib file.

    Points from :func:`project_velodyne_object`; pixel = floor(u), floor(v) (the pixel that
    contains the continuous coordinate; every kept point lands inside); duplicates keep the
    nearest. depth: "camera_z" (default, third projection row) or "velodyne_x" (the Eigen
    protocol's choice). image_size: (W, H).
    """
    if depth not in ("velodyne_x", "camera_z"):
        raise ValueError(f"depth must be 'velodyne_x' or 'camera_z', got {depth!r}")
    uv, z, velo = project_velodyne_object(calib_path, velo_path, image_size, min_depth)
    W, H = (int(x) for x in image_size)
    value = z if depth == "camera_z" else velo[:, 0].astype(np.float64)
    cols = np.minimum(np.floor(uv[:, 0]).astype(np.int64), W - 1)
    rows = np.minimum(np.floor(uv[:, 1]).astype(np.int64), H - 1)
    return _scatter_nearest(rows, cols, value, (H, W))


# ---------------------------------------------------------------------------------------------
# MPI-Sintel camera files
# ---------------------------------------------------------------------------------------------

def read_sintel_cam(path: str) -> tuple[np.ndarray, np.ndarray]:
    """An MPI-Sintel camdata_left/*.cam file: (K float64 (3, 3), extrinsic float64 (3, 4)).

    Layout: float32 magic 202021.25, then the 3x3 intrinsic and the 3x4 world-to-camera matrix
    as row-major float64 (172 bytes in all).
    """
    _require_file(path)
    with open(path, "rb") as f:
        data = f.read()
    if len(data) != 4 + 8 * 21:
        raise DataFileError(path, f"Sintel .cam file must be 172 bytes, got {len(data)}")
    if np.frombuffer(data, dtype="<f4", count=1)[0] != np.float32(FLO_MAGIC):
        raise DataFileError(path, "wrong Sintel .cam magic number (expected 202021.25)")
    m = np.frombuffer(data, dtype="<f8", offset=4)
    return m[:9].reshape(3, 3).copy(), m[9:].reshape(3, 4).copy()
