"""The networks of a trained run on a benchmark's frames (``python -m epc.eval TASK --checkpoint RUN``):
each adapter runs them at the network size and returns predictions at the ground truth's size, for
the same scoring code as prediction files. ``nets`` is an epc.runs.Networks; ``gt`` / ``root`` the
benchmark folder that holds both the ground truth and the input frames."""
import os
import warnings
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import cv2
import numpy as np
import torch

from .. import metrics as ev
from ..data import io
from ..data.base import SnippetDataset, resize_image, to_chw
from ..data.kitti import KittiFlow, KittiOdometry, KittiRawSnippets, split_path
from ..data.make3d import Make3D
from ..data.sintel import Sintel
from ..hmp import ParsedMotion, parse_motion
from ..runs import Networks, resize_map
from .files import EvalInputError, require


def samples_by_name(ds: SnippetDataset, suffix: str = "") -> Callable[[str], dict[str, Any]]:
    """stem -> the dataset sample named stem[:-len(suffix)]; error naming the stem when absent."""
    index = {n + suffix: i for i, n in enumerate(ds.names)}

    def get(stem):
        if stem not in index:
            raise EvalInputError(f"{stem}: GT file without input frames in the {type(ds).__name__} dataset")
        return ds[index[stem]]
    return get


def kitti_flow_samples(gt: str, nets: Networks, need_K: bool) -> Callable[[str], dict[str, Any]]:
    """KittiFlow of the KITTI folder gt at the network size (flow needs no intrinsics: identity K
    without calib)."""
    calib = any(os.path.isdir(os.path.join(gt, d)) for d in ("calib_cam_to_cam", "calib"))
    return samples_by_name(KittiFlow(gt, *nets.size, K=None if calib or need_K else np.eye(3)), "_10")


def flow_predictor(gt: str, nets: Networks, *, benchmark: str = "kitti2015", sintel_pass: str = "final"
                   ) -> Callable[[str, tuple[int, int]], np.ndarray]:
    """stem, GT size -> flow (H, W, 2) of the flow network on (frame t, t+1), upsampled with vector scaling.

    gt: the KITTI folder (image_2/, flow_occ/, ...) or Sintel's training/ (flow/, final/, clean/).
    benchmark: "kitti2015", "kitti2012" or "sintel".
    sintel_pass: Sintel only, the rendering pass whose frames are fed, "final" or "clean"."""
    if benchmark == "sintel":
        root = os.path.normpath(gt)
        with warnings.catch_warnings():  # frames without flow GT are left out; the GT files drive the loop
            warnings.simplefilter("ignore")
            ds = Sintel(os.path.dirname(root), *nets.size, pass_name=sintel_pass,
                        split=os.path.basename(root), skip_bad=True)
        get = samples_by_name(ds)
    else:
        get = kitti_flow_samples(gt, nets, need_K=False)
    return lambda stem, size: nets.flow_at(get(stem), size)


def depth_pairs(root: str, nets: Networks, *, split_file: str | None = None, gt_cache: str | None = None
                ) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """(name, gt depth, predicted depth at the network size) on KITTI raw frames (Velodyne GT).

    root: the KITTI raw root (DATE/calib_*.txt, DATE/DRIVE_sync/image_02/, velodyne_points/).
    split_file: the frame list (default the shipped Eigen test list, eigen/test_files.txt).
    gt_cache: a folder where the GT depth maps made from the scans are cached (None: no cache)."""
    split = split_file or split_path("eigen", "test_files.txt")
    ds = KittiRawSnippets(require(root, "folder"), split, *nets.size, cameras=(2,), edge="repeat",
                          with_depth_gt=True, depth_cache_dir=gt_cache or None)
    if not len(ds):
        raise EvalInputError(f"{split}: no frame of the split found under {root}")
    for i, name in enumerate(ds.names):
        s = ds[i]
        yield name, s["depth_gt"][0].double().numpy(), nets.depth(s["target"])[0, 0].double().numpy()


def trajectory(root: str, nets: Networks, seq: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(gt poses, frame ids, chained MotionNet poses) of one sequence of the KITTI odometry root
    (sequences/NN/image_2/, poses/NN.txt)."""
    pose_path = require(os.path.join(root, "poses", f"{seq}.txt"))
    ds = KittiOdometry(root, [seq], *nets.size)
    if not len(ds):
        raise EvalInputError(f"{root}/sequences/{seq}: fewer than 3 frames")
    est = nets.trajectory(ds[i] for i in range(len(ds)))
    first = int(ds[0]["frame_index"]) - 1
    return io.read_kitti_poses(pose_path), np.arange(first, first + len(est)), est


def parse_frame_pair(nets: Networks, s: Mapping[str, Any], scale: float | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, ParsedMotion]:
    """HMP of a KittiFlow sample, frame t against t+1: (depth_t, depth_t+1, flow t -> t+1, ParsedMotion),
    depths and pose translation multiplied by scale (None: network units)."""
    depth = nets.depth(torch.stack([s["target"], s["sources"][1]]))
    fw, bw = nets.flows(s["target"], s["sources"][1])
    T = nets.poses(s["target"], s["sources"][0], s["sources"][1])[:, 1].float()
    k = 1.0 if scale is None else scale
    T[:, :3, 3] *= k
    return depth * k, fw, parse_motion(depth[:1] * k, depth[1:] * k, fw, bw, s["K"][None], T, 0.0)


def moving_predictor(gt: str, nets: Networks, *, moving_threshold: float = ev.KITTI_MOVING_THRESHOLD
                     ) -> Callable[[str, tuple[int, int]], tuple[np.ndarray, float | None]]:
    """stem, GT size -> (moving mask (H, W) bool, depth scale): HMP ||M_d|| > moving_threshold of frame t
    against t+1, depth and pose median-scaled to the depth of disp_occ_0 (f * 0.54 m / d) where there.

    gt: the KITTI 2015 training folder (image_2/, calib_cam_to_cam/, disp_occ_0/ optional).
    moving_threshold: metres where disp_occ_0 gives the scale, else the network's depth units."""
    get = kitti_flow_samples(gt, nets, need_K=True)

    def predict(stem, size):
        s = get(stem)
        H0, W0 = size
        depth = nets.depth(s["target"])
        scale = None
        if "disp_gt" in s:
            fx = float(s["K"][0, 0]) * W0 / nets.size[1]
            gt = ev.disparity_to_depth(s["disp_gt"][0].double().numpy(), fx)
            valid = s["disp_valid"][0].numpy() & (gt > 0)
            if valid.any():
                scale = float(np.median(gt[valid]) / np.median(resize_map(depth[0], (H0, W0))[valid]))
        parsed = parse_frame_pair(nets, s, scale)[2]
        m = parsed.moving(moving_threshold)[0, 0].numpy().astype(np.uint8)
        return cv2.resize(m, (W0, H0), interpolation=cv2.INTER_NEAREST) > 0, scale
    return predict


MONO_SCENEFLOW = ("disp0 = f b / (k D_t); disp1 = f b / (k D1) with D1 the depth in frame t+1 of the point seen at "
                  "each pixel of t: D_t+1(p + F) where the HMP visibility V > 0.5, else the rigid z of T phi(p | D_t); "
                  "k = median(f b / disp_occ_0) / median(D_t) per image (epc.metrics.mono_sceneflow_disparities, "
                  f"b = {ev.KITTI_BASELINE} m); flow = the flow network, upsampled with vector scaling")


def sceneflow_predictor(gt: str, nets: Networks
                        ) -> Callable[[str, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """stem, disp_occ_0 -> (disp0, disp1, flow) at the GT size, as MONO_SCENEFLOW says; gt is the KITTI
    2015 training folder (image_2/, calib_cam_to_cam/, disp_occ_0/)."""
    get = kitti_flow_samples(gt, nets, need_K=True)

    def predict(stem, disp0_gt):
        s = get(stem)
        size = disp0_gt.shape
        depth, fw, parsed = parse_frame_pair(nets, s)
        d1 = torch.where(parsed.visibility > 0.5, parsed.sampled_depth, parsed.projected_depth)
        fx = float(s["K"][0, 0]) * size[1] / nets.size[1]
        p0, p1, _ = ev.mono_sceneflow_disparities(resize_map(depth[0], size), resize_map(d1, size), disp0_gt, fx)
        return p0, p1, ev.upsample_flow(fw, size)[0].permute(1, 2, 0).double().numpy()
    return predict


def make3d_pairs(root: str, nets: Networks) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """(name, GT grid, depth of the 2:1 centre crop) on root/Test134 + root/Gridlaserdata (needs scipy)."""
    ds = Make3D(require(root, "folder"), None, None)
    for i, name in enumerate(ds.names):
        s = ds[i]
        crop = ev.make3d_crop_image(s["target"].permute(1, 2, 0).numpy())
        x = to_chw(resize_image(crop, *nets.size))
        yield name, s["depth_gt"][0].double().numpy(), nets.depth(x)[0, 0].double().numpy()
