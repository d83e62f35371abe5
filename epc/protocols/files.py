"""Reading the benchmarks' files: ground truth and predictions in the standard formats (KITTI PNGs,
.flo, .npy stacks, pose files), with errors that name the file or folder that is missing."""
import glob
import os
from collections.abc import Iterator, Sequence

import numpy as np

from .. import metrics as ev
from ..data import io


class EvalInputError(ValueError):
    """A problem with the command's inputs (missing file, unknown layout)."""


def require(path: str, what: str = "file") -> str:
    if not os.path.exists(path):
        raise EvalInputError(f"{path}: no such {what}")
    return path


def find_file(base: str, rel_stem: str, exts: Sequence[str], what: str) -> str:
    """base/rel_stem + the first extension that exists; error naming every path tried."""
    tried = [os.path.join(base, rel_stem + e) for e in exts]
    for p in tried:
        if os.path.isfile(p):
            return p
    raise EvalInputError(f"missing {what}: none of {', '.join(tried)} exists")


def files_under(root: str, pattern: str) -> list[str]:
    files = sorted(glob.glob(os.path.join(root, "**", pattern), recursive=True))
    return [os.path.relpath(f, root) for f in files]


def load_npy(path: str, allow_pickle: bool = False) -> np.ndarray | np.lib.npyio.NpzFile:
    try:
        return np.load(path, allow_pickle=allow_pickle)
    except (OSError, ValueError) as e:
        raise EvalInputError(f"{path}: cannot be read as .npy ({e})") from None


def read_flow(path: str) -> np.ndarray:
    """Prediction flow from a KITTI PNG, a .flo or a .npy ((H, W, 2) or (2, H, W))."""
    if path.endswith(".png"):
        return io.read_kitti_flow_png(path)[0]
    if path.endswith(".flo"):
        return io.read_flo(path)
    try:
        return ev.as_flow_hw2(load_npy(path), path)
    except ValueError as e:
        raise EvalInputError(str(e)) from None


def depth_file_pairs(gt: str, pred: str) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """Yields (name, gt_depth, pred_array) for the depth layouts (see the depth help)."""
    io_stack = gt.endswith(".npz") or gt.endswith(".npy")
    if io_stack:
        # monodepth2's gt_depths.npz stores maps of several sizes as an object array under "data".
        g = load_npy(require(gt), allow_pickle=True)
        g = g["data"] if hasattr(g, "files") else g
        gts = [(f"{i:04d}", g[i]) for i in range(len(g))]
    else:
        rels = files_under(require(gt, "folder"), "*.png") + files_under(gt, "*.npy")
        if not rels:
            raise EvalInputError(f"{gt}: no .png or .npy depth file found")
        gts = [(os.path.splitext(r)[0], os.path.join(gt, r)) for r in sorted(rels)]
    if os.path.isfile(pred):
        p = load_npy(pred)
        p = p[p.files[0]] if hasattr(p, "files") else p
        p = p[:, 0] if p.ndim == 4 else p
        if len(p) != len(gts):
            raise EvalInputError(f"{pred}: holds {len(p)} predictions for {len(gts)} GT maps")
        preds = [p[i] for i in range(len(p))]
    else:
        require(pred, "folder")
        preds = [find_file(pred, name, (".npy",), "prediction") for name, _ in gts]
    for (name, g), p in zip(gts, preds):
        if isinstance(g, str):
            if g.endswith(".npy"):
                g = load_npy(g)
            else:  # KITTI depth PNG: uint16, depth = value / 256, 0 = none
                g = io.read_kitti_disparity_png(g)[0]  # the same encoding as disparity PNGs
        if isinstance(p, str):
            p = load_npy(p)
        yield name, np.asarray(g, np.float64), np.squeeze(np.asarray(p, np.float64))


def kitti_flow_files(gt: str) -> tuple[str, str, list[str]]:
    require(gt, "folder")
    occ_dir, noc_dir = os.path.join(gt, "flow_occ"), os.path.join(gt, "flow_noc")
    ref = occ_dir if os.path.isdir(occ_dir) else noc_dir
    if not os.path.isdir(ref):
        raise EvalInputError(f"{gt}: expected the KITTI layout flow_occ/*.png (and optionally flow_noc/, obj_map/)")
    names = sorted(os.path.basename(f) for f in glob.glob(os.path.join(ref, "*.png")))
    if not names:
        raise EvalInputError(f"{ref}: no flow PNG found")
    return occ_dir, noc_dir, names


def predicted_flow_path(pred: str, stem: str) -> str:
    for base in (pred, os.path.join(pred, "flow")):
        for ext in (".png", ".flo", ".npy"):
            if os.path.isfile(os.path.join(base, stem + ext)):
                return os.path.join(base, stem + ext)
    raise EvalInputError(f"missing prediction for {stem}: none of {pred}/{stem}.png|.flo|.npy "
                         f"(or {pred}/flow/...) exists")


def read_poses(path: str) -> tuple[np.ndarray | None, np.ndarray]:
    """12 floats per line, or kitti-odom-eval's "index + 12 floats": (frame_ids or None, poses)."""
    require(path)
    with open(path) as f:
        first = f.readline().split()
    if len(first) == 13:
        return io.read_kitti_poses_indexed(path)
    return None, io.read_kitti_poses(path)
