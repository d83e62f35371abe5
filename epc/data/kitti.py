"""KITTI datasets as torch Datasets: raw snippets, 2012/2015 flow training folders, odometry.

Every dataset returns a dict of tensors in the layout of the synthetic snippets dataset:

- "target": (3, H, W) float32 RGB in [0, 1], the middle frame, resized to (height, width);
- "sources": (S, 3, H, W) the other frames of the snippet in time order (S = 2: previous, next);
- "K": (3, 3) float32 intrinsics scaled to the output size (fx, cx by W_new / W_orig; fy, cy by
  H_new / H_orig);
- with stereo=True: "target_right": (3, H, W) the stereo partner of the target, and "baseline":
  float32 scalar, metres, SIGNED: + when the partner is the right camera of the pair (a left
  target, the usual case), - when the target is itself the right camera and the partner is the
  left one (the partner always sits at x = +baseline in the target's camera frame, which is what
  epc.geometry.stereo_transform expects);
- "orig_size": (2,) int64 (H, W) of the images as stored;
- ground truth under named keys, ALWAYS AT THE ORIGINAL RESOLUTION (the protocols evaluate
  there; see docs/evaluation.md), e.g. "depth_gt" (1, H0, W0) metres, "flow_gt" (2, H0, W0),
  "flow_valid" (1, H0, W0) bool. Image sizes vary between KITTI drives, so batch ground truth
  with batch_size=1 or a custom collate.

Missing or corrupt files raise an error naming the file (FileNotFoundError /
epc.data.io.DataFileError). Files are checked for existence when the dataset is built; with
verify=True every file is also decoded then. With skip_bad=True the samples whose files fail
those checks are dropped instead, counted in ``dataset.skipped`` (reasons in
``dataset.skipped_reasons``) and reported with warnings.warn. A file that breaks later, in
__getitem__, always raises.

Example::

    ds = KittiRawSnippets("/data/kitti_raw", split_path("eigen", "test_files.txt"),
                          height=128, width=416, edge="repeat", with_depth_gt=True)
    sample = ds[0]   # target (3,128,416), sources (2,3,128,416), K, depth_gt (1,375,1242)
"""
import hashlib
import os
import re
from collections.abc import Iterable, Sequence

import numpy as np
import torch

from ..atomic import atomic_write
from . import io
from .base import SnippetDataset, to_map

__all__ = ["split_path", "KittiRawSnippets", "kitti_training_snippets", "KittiFlow", "KittiOdometry"]

SPLITS_DIR = os.path.join(os.path.dirname(__file__), "splits")
_STEREO_PARTNER = {0: 1, 1: 0, 2: 3, 3: 2}


def split_path(name: str, filename: str) -> str:
    """Path of a split list shipped with epc: ``split_path("eigen", "test_files.txt")``.

    Shipped (see splits/eigen/README.txt): eigen/test_files.txt (697 frames),
    eigen/test_scenes.txt (28 drives), eigen/static_frames.txt (SfMLearner's static frames).
    """
    path = os.path.join(SPLITS_DIR, name, filename)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such split list shipped with epc")
    return path


# ---------------------------------------------------------------------------------------------
# KITTI raw
# ---------------------------------------------------------------------------------------------

_RAW_PATH = re.compile(r"^(?P<date>[^/]+)/(?P<drive>[^/]+)/image_0(?P<cam>[0-3])/data/"
                       r"(?P<frame>\d+)\.(png|jpg)$")


def _read_lines(path):
    io._require_file(path)
    with open(path) as f:
        return [ln.strip() for ln in f if ln.strip()]


def _parse_raw_split_line(line, path, lineno, cameras):
    """-> list of (date, drive, frame int, camera) for one split-file line."""
    m = _RAW_PATH.match(line.replace("\\", "/"))
    if m:
        return [(m["date"], m["drive"], int(m["frame"]), int(m["cam"]))]
    parts = line.split()
    side = {"l": 2, "r": 3, "2": 2, "3": 3, "0": 0, "1": 1}
    try:
        if "/" in parts[0] and len(parts) in (2, 3):        # monodepth2: "date/drive 69 l"
            date, drive = parts[0].rstrip("/").split("/")
            cams = [side[parts[2]]] if len(parts) == 3 else list(cameras)
            return [(date, drive, int(parts[1]), c) for c in cams]
        if len(parts) in (3, 4):                             # "date drive frame [side]"
            cams = [side[parts[3]]] if len(parts) == 4 else list(cameras)
            return [(parts[0], parts[1], int(parts[2]), c) for c in cams]
    except (KeyError, ValueError):
        pass
    raise io.DataFileError(path, f"line {lineno} is not a KITTI raw frame "
                                 f"('date/drive/image_02/data/NNNNNNNNNN.png', 'date/drive N l' "
                                 f"or 'date drive N [l|r]'): {line[:80]!r}")


def read_static_frames(path: str) -> set[tuple[str, int]]:
    """SfMLearner's static_frames.txt ("date drive frame" lines) -> set of (drive, frame int)."""
    out = set()
    for i, line in enumerate(_read_lines(path), 1):
        parts = line.split()
        if len(parts) != 3 or not parts[2].isdigit():
            raise io.DataFileError(path, f"line {i} is not 'date drive frame': {line[:80]!r}")
        out.add((parts[1], int(parts[2])))
    return out


def _read_scene_list(spec):
    """Drive names like 2011_09_26_drive_0117 from a path, "eigen", or an iterable."""
    if spec is None:
        return set()
    if isinstance(spec, str):
        path = split_path("eigen", "test_scenes.txt") if spec == "eigen" else spec
        return {ln.split()[0] for ln in _read_lines(path)}
    return set(spec)


def _drive_of(name):
    """'2011_09_26_drive_0117' from a sample name 'date/date_drive_XXXX_sync/image_0x/data/N.png'."""
    return name.split("/")[1].replace("_sync", "")


def kitti_training_snippets(root: str, height: int | None, width: int | None, split: str = "eigen_zhou",
                            split_file: str | None = None, allow_test_drives: bool = False,
                            **kwargs) -> "KittiRawSnippets":
    """The KITTI raw training set of the kitti presets.

    split "eigen_zhou" (the paper's, SfMLearner's): the drives of the 28 Eigen test scenes left out and
    SfMLearner's static frames removed; "all": no filter. split_file, if given, lists the frames to
    start from (else every frame under root). A set that still holds a frame of an Eigen test drive
    (split "all", or a split file naming one) raises ValueError unless allow_test_drives is true:
    training on them makes the depth evaluation's numbers incomparable with published ones.
    Other keyword arguments go to :class:`KittiRawSnippets`.
    """
    if split not in ("eigen_zhou", "all"):
        raise ValueError(f"kitti_training_snippets: split must be 'eigen_zhou' or 'all', got {split!r}")
    if split == "eigen_zhou":
        kwargs.update(exclude_scenes="eigen", static_frames=split_path("eigen", "static_frames.txt"))
    dataset = KittiRawSnippets(root, split_file, height, width, **kwargs)
    if not allow_test_drives:
        test_drives = _read_scene_list("eigen")
        leaked = [n for n in dataset.names if _drive_of(n) in test_drives]
        if leaked:
            drives = sorted({_drive_of(n) for n in leaked})
            raise ValueError(f"the KITTI training set holds {len(leaked)} frame(s) of {len(drives)} Eigen test drive(s) "
                             f"({', '.join(drives[:3])}{', ...' if len(drives) > 3 else ''}; first: {leaked[0]}); "
                             "use data.split = 'eigen_zhou', or set data.allow_test_drives = true to train on them")
    return dataset


class KittiRawSnippets(SnippetDataset):
    """3-frame snippets (t-1, t, t+1) of one KITTI raw drive and one camera.

    root: the raw dataset root holding ``date/date_drive_XXXX_sync/image_0{2,3}/data/%010d.png``
    and per-date ``date/calib_cam_to_cam.txt`` (+ calib_velo_to_cam.txt for depth GT).

    split_file: the target frames, one per line, in any of these layouts:
      "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png" (SfMLearner test
      lists, e.g. ``split_path("eigen", "test_files.txt")``), "2011_09_26/..._sync 69 l"
      (monodepth2 splits; l = image_02, r = image_03), or "2011_09_26 ..._sync 0000000069
      [l|r]". Lines that name no camera yield one sample per camera in ``cameras`` (left and
      right cameras as separate videos). split_file=None: every frame of every drive found
      under root (the Eigen/Zhou training split is then ``split_file=None,
      exclude_scenes="eigen", static_frames=split_path("eigen", "static_frames.txt")``).

    static_frames: optional path of a list in SfMLearner's static_frames.txt format ("date drive
      frame"): those target frames are removed (for every camera).
    exclude_scenes: drives to leave out: a path of a list ("2011_09_26_drive_0117" lines),
      "eigen" (the 28 test drives), or an iterable of names.
    edge: what to do when a neighbour lies beyond the first/last frame of the drive: "skip"
      (default; the snippet is left out and counted in ``self.edge_skipped``) or "repeat" (the
      target stands in for the missing neighbour; "has_neighbours" (2,) bool says which are real
      - use this to evaluate all 697 Eigen frames). A neighbour inside the drive's frame range
      whose file is missing is an error (FileNotFoundError naming it; skip_bad drops it).
    with_depth_gt: adds "depth_gt" (1, H0, W0) metres from the frame's Velodyne scan
      (``velodyne_points/data/%010d.bin``) by the Eigen protocol, io.velodyne_to_depth_raw,
      with the depth value ``depth`` ("velodyne_x" reference, or "camera_z").
    depth_cache_dir: if given, every generated GT depth map is cached there (compressed .npz,
      keyed by drive, frame, camera, depth mode and image size) and read back on later runs.
    """

    def __init__(self, root: str, split_file: str | None, height: int | None, width: int | None, stereo: bool = False,
                 cameras: Sequence[int] = (2, 3), static_frames: str | None = None,
                 exclude_scenes: str | Iterable[str] | None = None, edge: str = "skip", with_depth_gt: bool = False,
                 depth: str = "velodyne_x", skip_bad: bool = False, verify: bool = False,
                 depth_cache_dir: str | None = None) -> None:
        super().__init__(height, width, stereo, skip_bad, verify)
        if edge not in ("skip", "repeat"):
            raise ValueError(f"edge must be 'skip' or 'repeat', got {edge!r}")
        self.root = root
        self.edge = edge
        self.with_depth_gt = with_depth_gt
        self.depth = depth
        self.depth_cache_dir = os.path.expanduser(depth_cache_dir) if depth_cache_dir else None
        self.edge_skipped = 0
        self.static_removed = 0
        self._frames_cache = {}
        self._calib_cache = {}
        static = read_static_frames(static_frames) if static_frames else set()
        excluded = _read_scene_list(exclude_scenes)

        if split_file is None:
            frames = self._scan(root, cameras)
        else:
            frames = []
            for i, line in enumerate(_read_lines(split_file), 1):
                frames += _parse_raw_split_line(line, split_file, i, cameras)

        def candidates():
            for date, drive, frame, cam in frames:
                if drive.replace("_sync", "") in excluded or drive in excluded:
                    continue
                if (drive, frame) in static:
                    self.static_removed += 1
                    continue
                name = f"{date}/{drive}/image_0{cam}/data/{frame:010d}.png"
                try:
                    entry = self._make_entry(date, drive, frame, cam)
                except (FileNotFoundError, io.DataFileError) as e:
                    entry = e
                if entry is not None:
                    yield name, entry

        self._finish(candidates())

    @staticmethod
    def _scan(root, cameras):
        frames = []
        for date in sorted(os.listdir(root)) if os.path.isdir(root) else []:
            ddir = os.path.join(root, date)
            if not os.path.isdir(ddir):
                continue
            for drive in sorted(os.listdir(ddir)):
                for cam in cameras:
                    idir = os.path.join(ddir, drive, f"image_0{cam}", "data")
                    if os.path.isdir(idir):
                        for fn in sorted(os.listdir(idir)):
                            stem, ext = os.path.splitext(fn)
                            if stem.isdigit() and ext in (".png", ".jpg"):
                                frames.append((date, drive, int(stem), cam))
        if not frames:
            raise FileNotFoundError(f"{root}: no KITTI raw frames "
                                    f"(date/drive/image_0x/data/NNNNNNNNNN.png) found")
        return frames

    def _frame_range(self, image_dir):
        if image_dir not in self._frames_cache:
            found = []
            if os.path.isdir(image_dir):
                found = [int(os.path.splitext(f)[0]) for f in os.listdir(image_dir)
                         if os.path.splitext(f)[0].isdigit()]
            self._frames_cache[image_dir] = (min(found), max(found)) if found else None
        return self._frames_cache[image_dir]

    def _calib(self, date, cam):
        key = (date, cam)
        if key not in self._calib_cache:
            K, _, baseline = io.kitti_raw_intrinsics(os.path.join(self.root, date), cam)
            self._calib_cache[key] = (K, baseline)
        return self._calib_cache[key]

    def _make_entry(self, date, drive, frame, cam):
        drive_dir = os.path.join(self.root, date, drive)
        image_dir = os.path.join(drive_dir, f"image_0{cam}", "data")
        target = os.path.join(image_dir, f"{frame:010d}.png")
        span = self._frame_range(image_dir)
        if span is None or not os.path.isfile(target):
            raise FileNotFoundError(f"{target}: no such file (target frame)")
        sources, real = [], []
        for n in (frame - 1, frame + 1):
            if span[0] <= n <= span[1]:
                sources.append(os.path.join(image_dir, f"{n:010d}.png"))
                real.append(True)
            elif self.edge == "skip":
                self.edge_skipped += 1
                return None
            else:
                sources.append(target)
                real.append(False)
        K, baseline = self._calib(date, cam)
        entry = {"target": target, "sources": sources, "K": K,
                 "extra": {"has_neighbours": torch.tensor(real)}, "gt": {}}
        if self.stereo:
            partner = _STEREO_PARTNER[cam]
            entry["right"] = os.path.join(drive_dir, f"image_0{partner}", "data",
                                          f"{frame:010d}.png")
            entry["baseline"] = baseline if cam in (0, 2) else -baseline
        if self.with_depth_gt:
            entry["velo"] = os.path.join(drive_dir, "velodyne_points", "data", f"{frame:010d}.bin")
            entry["calib_dir"] = os.path.join(self.root, date)
            entry["camera"] = cam
            for fn in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
                io._require_file(os.path.join(entry["calib_dir"], fn))
        return entry

    def _entry_files(self, entry):
        files = super()._entry_files(entry)
        return files + [entry["velo"]] if "velo" in entry else files

    def _load(self, entry):
        sample = super()._load(entry)
        if "velo" in entry:
            H0, W0 = (int(x) for x in sample["orig_size"])
            sample["depth_gt"] = to_map(self._depth_gt(entry, W0, H0))
        return sample

    def _depth_gt(self, entry, W0, H0):
        """The Eigen-protocol GT depth of an entry, through the cache when there is one."""
        cache = None
        if self.depth_cache_dir:
            # Keyed by the scan's absolute path, size and time stamp too: another root or a changed
            # scan never reads a stale map.
            velo = os.path.abspath(entry["velo"])
            st = os.stat(velo) if os.path.exists(velo) else None
            stamp = f"{st.st_size}-{st.st_mtime_ns}" if st else "gone"
            key = hashlib.sha1(f"{velo}|{stamp}|{entry['camera']}|{self.depth}|{W0}x{H0}".encode()).hexdigest()[:20]
            cache = os.path.join(self.depth_cache_dir, f"{os.path.basename(velo)}.{key}.npz")
            if os.path.exists(cache):
                with np.load(cache) as data:
                    return data["depth"]
        depth = io.velodyne_to_depth_raw(entry["calib_dir"], entry["velo"], entry["camera"],
                                         image_size=(W0, H0), depth=self.depth)
        if cache:
            os.makedirs(self.depth_cache_dir, exist_ok=True)
            atomic_write(cache, lambda f: np.savez_compressed(f, depth=depth.astype(np.float32)))
        return depth


# ---------------------------------------------------------------------------------------------
# KITTI 2012 / 2015 flow and scene-flow training folders
# ---------------------------------------------------------------------------------------------

# ground-truth folders -> (key prefix, loader kind); KITTI 2015 names first, then KITTI 2012.
_KITTI_FLOW_GT = [
    ("flow_occ", "flow", "flow_png"), ("flow_noc", "flow_noc", "flow_png"),
    ("disp_occ_0", "disp", "disp_png"), ("disp_occ", "disp", "disp_png"),
    ("disp_noc_0", "disp_noc", "disp_png"), ("disp_noc", "disp_noc", "disp_png"),
    ("disp_occ_1", "disp1", "disp_png"), ("disp_noc_1", "disp1_noc", "disp_png"),
    ("obj_map", "obj_map", "obj_map"),
]


class KittiFlow(SnippetDataset):
    """KITTI 2015 (scene flow) or 2012 (flow) training folder: target = frame 10, sources =
    (frame 9, frame 11).

    root: the ``training`` folder. Images from ``image_2/%06d_10.png`` (2015) or, when absent,
    ``colored_0/`` (2012); the stereo partner from image_3 / colored_1. Frame 9 exists only in
    the multi-view extension: when it is missing the target stands in for it and
    "has_neighbours" (2,) bool is (False, True); require_previous=True makes it an error.
    Frame 11 is required.

    Ground truth (original resolution), for each folder present:
      flow_occ -> "flow_gt" (2, H0, W0), "flow_valid" (1, H0, W0) bool  (all pixels, "occ")
      flow_noc -> "flow_noc_gt", "flow_noc_valid"                         (non-occluded)
      disp_occ_0 (2012: disp_occ) -> "disp_gt" (1, H0, W0) px, "disp_valid"
      disp_noc_0 (2012: disp_noc) -> "disp_noc_gt", "disp_noc_valid"
      disp_occ_1 -> "disp1_gt", "disp1_valid" (frame 11's disparity at frame 10's pixels)
      obj_map -> "obj_map" (1, H0, W0) int64, 0 = background, and "moving_gt" (1, H0, W0)
        float32 = obj_map > 0 (the moving class of the segmentation protocol)
    A GT folder that exists but lacks a frame's file is an error (or skipped with skip_bad).

    K: from ``calib_cam_to_cam/%06d.txt`` (2015) or ``calib/%06d.txt`` (2012 P0..P3 layout),
    else the K argument (3, 3) at the stored resolution (the same for every frame); without
    either, building fails naming the missing calib file.
    """

    def __init__(self, root: str, height: int | None, width: int | None, stereo: bool = False,
                 K: np.ndarray | None = None, baseline: float | None = None, require_previous: bool = False,
                 skip_bad: bool = False, verify: bool = False) -> None:
        super().__init__(height, width, stereo, skip_bad, verify)
        self.root = root
        left = "image_2" if os.path.isdir(os.path.join(root, "image_2")) else "colored_0"
        right = "image_3" if left == "image_2" else "colored_1"
        self.image_dir = os.path.join(root, left)
        self.right_dir = os.path.join(root, right)
        if not os.path.isdir(self.image_dir):
            raise FileNotFoundError(f"{os.path.join(root, 'image_2')}: no such directory "
                                    f"(nor colored_0/): not a KITTI flow training folder")
        self.user_K = None if K is None else np.asarray(K, dtype=np.float64)
        self.user_baseline = baseline
        ids = sorted(int(m.group(1)) for m in
                     (re.match(r"^(\d{6})_10\.png$", f) for f in os.listdir(self.image_dir)) if m)
        if not ids:
            raise FileNotFoundError(f"{self.image_dir}: no %06d_10.png frames found")
        gt_dirs, seen = [], set()
        for folder, key, kind in _KITTI_FLOW_GT:
            if key not in seen and os.path.isdir(os.path.join(root, folder)):
                gt_dirs.append((folder, key, kind))
                seen.add(key)
        self.gt_folders = [g[0] for g in gt_dirs]

        def candidates():
            for i in ids:
                try:
                    yield f"{i:06d}", self._make_entry(i, gt_dirs, require_previous)
                except (FileNotFoundError, io.DataFileError) as e:
                    yield f"{i:06d}", e

        self._finish(candidates())

    def _calibration(self, i, cam):
        c2c = os.path.join(self.root, "calib_cam_to_cam", f"{i:06d}.txt")
        proj = os.path.join(self.root, "calib", f"{i:06d}.txt")
        if os.path.isfile(c2c):
            K, _, baseline = io.kitti_cam_to_cam_intrinsics(c2c, cam)
        elif os.path.isfile(proj):
            K, baseline = io.kitti_projection_intrinsics(proj, cam)
        elif self.user_K is not None:
            K, baseline = self.user_K, self.user_baseline
        else:
            raise FileNotFoundError(f"{c2c}: no such file (nor {proj}); pass K= (and baseline= "
                                    f"for stereo) to use fixed intrinsics")
        if self.user_K is not None:
            K = self.user_K
        if self.user_baseline is not None:
            baseline = self.user_baseline
        return K, baseline

    def _make_entry(self, i, gt_dirs, require_previous):
        frame = lambda d, n: os.path.join(d, f"{i:06d}_{n:02d}.png")  # noqa: E731
        target, prev, nxt = frame(self.image_dir, 10), frame(self.image_dir, 9), \
            frame(self.image_dir, 11)
        has_prev = os.path.isfile(prev)
        if not has_prev and require_previous:
            raise FileNotFoundError(f"{prev}: no such file (previous frame; require_previous)")
        K, baseline = self._calibration(i, 2)
        entry = {"target": target, "sources": [prev if has_prev else target, nxt], "K": K,
                 "extra": {"has_neighbours": torch.tensor([has_prev, True])},
                 "gt": {key: (kind, os.path.join(self.root, folder, f"{i:06d}_10.png"))
                        for folder, key, kind in gt_dirs}}
        if self.stereo:
            if baseline is None:
                raise FileNotFoundError(f"no calibration for frame {i:06d}: pass baseline=")
            entry["right"] = frame(self.right_dir, 10)
            entry["baseline"] = baseline
        return entry


# ---------------------------------------------------------------------------------------------
# KITTI odometry
# ---------------------------------------------------------------------------------------------

class KittiOdometry(SnippetDataset):
    """Snippets of KITTI odometry sequences: ``root/sequences/NN/image_{2,3}/%06d.png``,
    ``root/sequences/NN/calib.txt`` (P0..P3) and, where they exist, ``root/poses/NN.txt``.

    sequences: e.g. ["09", "10"] (ints are zero-padded). snippet_length: odd number of frames
    (3 for training; 5 for SfMLearner's 5-frame ATE); "sources" holds the other
    snippet_length - 1 frames in time order (for 3: previous, next). Snippets are centred on
    every frame that has enough neighbours (edge frames are left out). camera: 2 (colour left,
    default), 3, or 0/1 for the grey pair (image_0/image_1).

    With a pose file: "poses" (L, 4, 4) float64 (the key of epc.data.synthetic), the
    camera-to-world poses of the snippet's frames in time order (target included, at index
    L // 2); a pose file whose line count differs from the number of images is an error naming
    it. "frame_index" int64: the target's
    frame number.
    """

    def __init__(self, root: str, sequences: Sequence[str | int], height: int | None, width: int | None,
                 stereo: bool = False, camera: int = 2, snippet_length: int = 3, skip_bad: bool = False,
                 verify: bool = False) -> None:
        super().__init__(height, width, stereo, skip_bad, verify)
        if snippet_length < 3 or snippet_length % 2 == 0:
            raise ValueError(f"snippet_length must be odd and >= 3, got {snippet_length}")
        self.root = root
        self.snippet_length = snippet_length
        half = snippet_length // 2
        cand = []
        for seq in sequences:
            seq = f"{int(seq):02d}" if str(seq).isdigit() else str(seq)
            try:
                cand += self._sequence(seq, camera, half)
            except (FileNotFoundError, io.DataFileError) as e:
                cand.append((seq, e))
        self._finish(cand)

    def _sequence(self, seq, camera, half):
        sdir = os.path.join(self.root, "sequences", seq)
        idir = os.path.join(sdir, f"image_{camera}")
        if not os.path.isdir(idir):
            raise FileNotFoundError(f"{idir}: no such directory")
        frames = sorted(int(os.path.splitext(f)[0]) for f in os.listdir(idir)
                        if os.path.splitext(f)[0].isdigit())
        if not frames:
            raise FileNotFoundError(f"{idir}: no %06d.png frames")
        if frames != list(range(frames[0], frames[0] + len(frames))):
            missing = sorted(set(range(frames[0], frames[-1] + 1)) - set(frames))[0]
            raise FileNotFoundError(f"{os.path.join(idir, f'{missing:06d}.png')}: no such file "
                                    f"(gap in the sequence)")
        K, baseline = io.kitti_projection_intrinsics(os.path.join(sdir, "calib.txt"), camera)
        pose_path = os.path.join(self.root, "poses", f"{seq}.txt")
        poses = None
        if os.path.isfile(pose_path):
            poses = io.read_kitti_poses(pose_path)
            if len(poses) != frames[-1] + 1:
                raise io.DataFileError(pose_path, f"{len(poses)} poses for {frames[-1] + 1} "
                                                  f"images in {idir}")
        out = []
        name = lambda d, n: os.path.join(d, f"{n:06d}.png")  # noqa: E731
        for t in frames[half:len(frames) - half]:
            window = list(range(t - half, t + half + 1))
            entry = {"target": name(idir, t), "K": K,
                     "sources": [name(idir, n) for n in window if n != t],
                     "extra": {"frame_index": torch.tensor(t, dtype=torch.int64)}}
            if poses is not None:
                entry["extra"]["poses"] = torch.from_numpy(poses[window])
            if self.stereo:
                entry["right"] = name(os.path.join(sdir, f"image_{_STEREO_PARTNER[camera]}"), t)
                entry["baseline"] = baseline if camera in (0, 2) else -baseline
            out.append((f"{seq}/{t:06d}", entry))
        return out
