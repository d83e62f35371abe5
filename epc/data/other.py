"""Non-KITTI datasets: MPI-Sintel, Make3D, and a plain folder of frames or a video file.

Same sample layout, error and skip_bad rules as every loader (epc.data.base; epc.data.kitti's
module docstring has the details).

Default intrinsics: where a dataset stores none and no K is given, K comes from a horizontal
field of view (DEFAULT_FOV_DEG = 75 degrees): fx = fy = W / (2 tan(fov / 2)), cx = W / 2,
cy = H / 2, for the stored image size W x H (then scaled with the image as usual).

Example::

    ds = FrameFolderSnippets("my_drive/", height=128, width=416)          # 75 degree FoV
    ds = VideoSnippets("drive.mp4", height=128, width=416, K=K_at_stored_size)
"""
import math
import os
import re
import warnings
from collections.abc import Iterable, Sequence

import cv2
import numpy as np
import torch

from . import io
from .base import SnippetDataset, resize_image, scale_intrinsics_to_size, to_chw, to_map

__all__ = ["DEFAULT_FOV_DEG", "intrinsics_from_fov", "Sintel", "Make3D", "FrameFolderSnippets",
           "VideoSnippets", "footage_snippets"]

DEFAULT_FOV_DEG = 75.0
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv")


def intrinsics_from_fov(width: float, height: float, fov_deg: float = DEFAULT_FOV_DEG) -> np.ndarray:
    """K (3, 3) float64 of a pinhole camera with square pixels and horizontal field of view
    fov_deg: fx = fy = W / (2 tan(fov / 2)), cx = W / 2, cy = H / 2."""
    if not 0 < fov_deg < 180:
        raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
    f = width / (2.0 * math.tan(math.radians(fov_deg) / 2.0))
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


class _FovDefault:
    """Mixin: K from the user, else from the field of view of the stored image size."""

    def _default_K(self, orig_size, entry):
        if self.user_K is not None:
            return self.user_K
        return intrinsics_from_fov(orig_size[1], orig_size[0], self.fov_deg)


# ---------------------------------------------------------------------------------------------
# MPI-Sintel
# ---------------------------------------------------------------------------------------------

class Sintel(_FovDefault, SnippetDataset):
    """MPI-Sintel: ``root/{training,test}/{clean,final}/scene/frame_%04d.png``.

    Samples: target = frame i, sources = (frame i-1, frame i+1), for every frame that has a
    next frame. The first frame of a scene has no previous one: the target stands in for it and
    "has_neighbours" (2,) bool says so (require_previous=True leaves such frames out instead).

    Ground truth (training, original resolution), from flow/, occlusions/, invalid/ where
    present: "flow_gt" (2, H0, W0) = flow i -> i+1 (flow/scene/frame_%04d.flo); "flow_valid"
    (1, H0, W0) all True (Sintel's EPE "all" averages over every pixel, the 'invalid' ones
    included: that reproduces 2.9831 on alley_1); "occlusion_gt" (1, H0, W0) bool (255 in
    occlusions/ = occluded; "noc" EPE uses ~occlusion_gt, "occ" EPE occlusion_gt; the key name
    of epc.data.synthetic); "invalid_gt" (1, H0, W0) bool.

    K: camdata_left/scene/frame_%04d.cam where it exists (Sintel depth training data), else the
    K argument, else the DEFAULT_FOV_DEG default; ``self.intrinsics_source`` says which.
    """

    def __init__(self, root: str, height: int | None, width: int | None, pass_name: str = "final",
                 split: str = "training", scenes: Iterable[str] | None = None, K: np.ndarray | None = None,
                 fov_deg: float | None = None, require_previous: bool = False, stereo: bool = False,
                 skip_bad: bool = False, verify: bool = False) -> None:
        if stereo:
            raise ValueError("Sintel loader: stereo is not supported")
        super().__init__(height, width, False, skip_bad, verify)
        self.user_K = None if K is None else np.asarray(K, dtype=np.float64)
        self.fov_deg = DEFAULT_FOV_DEG if fov_deg is None else fov_deg
        base = os.path.join(root, split)
        pdir = os.path.join(base, pass_name)
        if not os.path.isdir(pdir):
            raise FileNotFoundError(f"{pdir}: no such directory (expected "
                                    f"root/{split}/{{clean,final}}/scene/frame_%04d.png)")
        scenes = sorted(os.listdir(pdir)) if scenes is None else list(scenes)
        sources = set()

        def candidates():
            for scene in scenes:
                sdir = os.path.join(pdir, scene)
                if not os.path.isdir(sdir):
                    yield scene, FileNotFoundError(f"{sdir}: no such scene directory")
                    continue
                ids = sorted(int(m.group(1)) for m in (re.match(r"^frame_(\d{4})\.png$", f)
                                                       for f in os.listdir(sdir)) if m)
                for i in ids[:-1]:
                    frame = lambda n: os.path.join(sdir, f"frame_{n:04d}.png")  # noqa: E731
                    has_prev = i - 1 >= ids[0]
                    if not has_prev and require_previous:
                        continue
                    entry = {"target": frame(i), "K": None,
                             "sources": [frame(i - 1) if has_prev else frame(i), frame(i + 1)],
                             "extra": {"has_neighbours": torch.tensor([has_prev, True])},
                             "gt": {}}
                    cam = os.path.join(base, "camdata_left", scene, f"frame_{i:04d}.cam")
                    if os.path.isfile(cam):
                        entry["K"] = io.read_sintel_cam(cam)[0]
                        sources.add("camdata")
                    else:
                        sources.add("given K" if self.user_K is not None else
                                    f"default horizontal FoV {self.fov_deg} deg")
                    for folder, key, kind in (("flow", "flow_gt", "flo"),
                                              ("occlusions", "occlusion_gt", "mask_png"),
                                              ("invalid", "invalid_gt", "mask_png")):
                        if os.path.isdir(os.path.join(base, folder, scene)):
                            ext = ".flo" if kind == "flo" else ".png"
                            entry["gt"][key] = (kind, os.path.join(base, folder, scene,
                                                                   f"frame_{i:04d}{ext}"))
                    yield f"{scene}/frame_{i:04d}", entry

        self._finish(candidates())
        self.intrinsics_source = ", ".join(sorted(sources))

    def _load(self, entry):
        sample = super()._load(entry)
        if "flow_gt" in sample:
            sample["flow_valid"] = torch.ones(1, *sample["flow_gt"].shape[1:], dtype=torch.bool)
        return sample


# ---------------------------------------------------------------------------------------------
# Make3D
# ---------------------------------------------------------------------------------------------

class Make3D(_FovDefault, SnippetDataset):
    """Make3D test set (single images, so NO "sources"): ``root/Test134/img-NAME.jpg`` and
    ``root/Gridlaserdata/depth_sph_corr-NAME.mat`` (Position3DGrid 55 x 305 x 4; depth =
    [:, :, 3], metres).

    Returns "target" (3, H, W), "K" (no intrinsics are stored: the K argument or the
    DEFAULT_FOV_DEG default), "orig_size", "depth_gt" (1, 55, 305). Reading .mat files needs
    scipy (not a dependency of epc): without it, building raises ImportError saying so.
    """

    def __init__(self, root: str, height: int | None, width: int | None, image_dir: str = "Test134",
                 depth_dir: str = "Gridlaserdata", K: np.ndarray | None = None, fov_deg: float | None = None,
                 skip_bad: bool = False, verify: bool = False) -> None:
        try:
            import scipy.io  # noqa: F401
        except ImportError as e:
            raise ImportError("Make3D: reading the depth .mat files needs scipy, which epc does "
                              "not install: pip install scipy") from e
        super().__init__(height, width, False, skip_bad, verify)
        self.user_K = None if K is None else np.asarray(K, dtype=np.float64)
        self.fov_deg = DEFAULT_FOV_DEG if fov_deg is None else fov_deg
        idir, ddir = os.path.join(root, image_dir), os.path.join(root, depth_dir)
        if not os.path.isdir(idir):
            raise FileNotFoundError(f"{idir}: no such directory")
        names = sorted(f for f in os.listdir(idir) if f.startswith("img-") and
                       os.path.splitext(f)[1].lower() in (".jpg", ".jpeg", ".png"))
        if not names:
            raise FileNotFoundError(f"{idir}: no img-*.jpg images")
        self._finish(
            (os.path.splitext(f)[0][4:],
             {"target": os.path.join(idir, f), "sources": [], "K": None,
              "gt": {"depth_gt": ("make3d_mat", os.path.join(
                  ddir, "depth_sph_corr-" + os.path.splitext(f)[0][4:] + ".mat"))}})
            for f in names)

    def _load_gt(self, key, kind, path, entry):
        if kind != "make3d_mat":
            return super()._load_gt(key, kind, path, entry)
        import scipy.io
        io._require_file(path)
        try:
            grid = scipy.io.loadmat(path)["Position3DGrid"]
        except KeyError:
            raise io.DataFileError(path, "no 'Position3DGrid' variable") from None
        except Exception as e:  # scipy raises assorted errors for corrupt files
            raise io.DataFileError(path, f"cannot be read as a .mat file ({e})") from None
        if grid.ndim != 3 or grid.shape[2] < 4:
            raise io.DataFileError(path, f"Position3DGrid has shape {grid.shape}, expected "
                                         f"(55, 305, 4)")
        return {key: to_map(grid[:, :, 3].astype(np.float32))}

    def _load(self, entry):
        sample = super()._load(entry)
        del sample["sources"]
        return sample


# ---------------------------------------------------------------------------------------------
# Plain folders of frames and video files
# ---------------------------------------------------------------------------------------------

class FrameFolderSnippets(_FovDefault, SnippetDataset):
    """3-frame snippets of a folder of frames (sorted by file name; png/jpg/bmp/ppm/tif).

    K: (3, 3) at the stored image size, else the DEFAULT_FOV_DEG (75 degrees horizontal)
    default, or ``fov_deg``. The first and last frame are only used as neighbours.
    """

    def __init__(self, folder: str, height: int | None, width: int | None, K: np.ndarray | None = None,
                 fov_deg: float | None = None, skip_bad: bool = False, verify: bool = False) -> None:
        super().__init__(height, width, False, skip_bad, verify)
        self.user_K = None if K is None else np.asarray(K, dtype=np.float64)
        self.fov_deg = DEFAULT_FOV_DEG if fov_deg is None else fov_deg
        if not os.path.isdir(folder):
            raise FileNotFoundError(f"{folder}: no such directory")
        files = sorted(os.path.join(folder, f) for f in os.listdir(folder)
                       if os.path.splitext(f)[1].lower() in IMAGE_EXTENSIONS)
        if len(files) < 3:
            raise FileNotFoundError(f"{folder}: {len(files)} image file(s), a snippet needs 3")
        self._finish((os.path.basename(files[i]),
                      {"target": files[i], "sources": [files[i - 1], files[i + 1]], "K": None})
                     for i in range(1, len(files) - 1))


class VideoSnippets(_FovDefault, torch.utils.data.Dataset):
    """3-frame snippets of a video file read with cv2.VideoCapture.

    All frames are decoded once when the dataset is built and kept, resized to
    (height, width), as uint8 in memory (about H * W * 3 bytes per frame); ``max_frames`` caps
    how many. K and fov_deg as in FrameFolderSnippets (K at the video's stored size). A file
    that cannot be opened, or holds fewer than 3 frames, raises an error naming it.
    """

    def __init__(self, path: str, height: int | None, width: int | None, K: np.ndarray | None = None,
                 fov_deg: float | None = None, max_frames: int | None = None) -> None:
        io._require_file(path)
        self.user_K = None if K is None else np.asarray(K, dtype=np.float64)
        self.fov_deg = DEFAULT_FOV_DEG if fov_deg is None else fov_deg
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise io.DataFileError(path, "cv2.VideoCapture cannot open it as a video")
        frames, self.orig_size = [], None
        try:
            while max_frames is None or len(frames) < max_frames:
                ok, bgr = cap.read()
                if not ok:
                    break
                if self.orig_size is None:
                    self.orig_size = bgr.shape[:2]
                frames.append(resize_image(bgr[..., ::-1], height, width))
        finally:
            cap.release()
        if len(frames) < 3:
            raise io.DataFileError(path, f"decoded {len(frames)} frame(s), a snippet needs 3")
        self.frames = frames
        self.size = frames[0].shape[:2]
        K0 = self._default_K(self.orig_size, None)
        self.K = torch.from_numpy(scale_intrinsics_to_size(K0, self.orig_size, self.size)).float()

    def __len__(self) -> int:
        return len(self.frames) - 2

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self):
            raise IndexError(i)
        f = lambda j: to_chw(self.frames[j].astype(np.float32) / 255.0)  # noqa: E731
        return {"target": f(i + 1), "sources": torch.stack([f(i), f(i + 2)]), "K": self.K.clone(),
                "orig_size": torch.tensor(self.orig_size, dtype=torch.int64)}


# ---------------------------------------------------------------------------------------------
# One's own footage: training and held-out snippets of videos or frame folders
# ---------------------------------------------------------------------------------------------

def _footage_parts(root, source):
    """The videos (source "video") or frame folders (source "frames") under root, sorted by name."""
    has_images = lambda d: sum(os.path.splitext(f)[1].lower() in IMAGE_EXTENSIONS for f in os.listdir(d))  # noqa: E731
    if source == "video":
        if not os.path.isdir(root):
            return [root]
        parts = sorted(os.path.join(root, f) for f in os.listdir(root)
                       if os.path.splitext(f)[1].lower() in VIDEO_EXTENSIONS)
        what = f"no video files ({', '.join(VIDEO_EXTENSIONS)})"
    elif source == "frames":
        if not os.path.isdir(root):
            raise FileNotFoundError(f"{root}: no such directory")
        if has_images(root):
            return [root]
        parts = sorted(p for p in (os.path.join(root, f) for f in os.listdir(root))
                       if os.path.isdir(p) and has_images(p))
        what = "no image files and no sub-folders of image files"
    else:
        raise ValueError(f"source must be 'video' or 'frames', got {source!r}")
    if not parts:
        raise FileNotFoundError(f"{root}: {what}")
    return parts


def footage_snippets(root: str, source: str, height: int, width: int, intrinsics: Sequence[float] | None = None,
                     fov_deg: float | None = None, held_out_fraction: float = 0.0
                     ) -> tuple[torch.utils.data.Dataset, torch.utils.data.Dataset | None]:
    """(training snippets, held-out snippets or None) of one's own footage at (height, width).

    root: a video file or a folder of videos (source "video"), a folder of frames or a folder of
    frame folders (source "frames"). intrinsics: [fx, fy, cx, cy] at the stored size, else
    ``fov_deg`` (default DEFAULT_FOV_DEG). The last ``held_out_fraction`` of each video's frames
    (at least 3 where the fraction is > 0) make the held-out snippets; no training snippet uses
    any of them. Frames whose aspect ratio differs from width / height are resized with a warning
    (K is scaled per axis, so the geometry stays right, but the picture is stretched)."""
    K = None
    if intrinsics is not None:
        fx, fy, cx, cy = (float(v) for v in intrinsics)
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    train, held_out = [], []
    for part in _footage_parts(root, source):
        ds = (VideoSnippets(part, height, width, K=K, fov_deg=fov_deg) if source == "video" else
              FrameFolderSnippets(part, height, width, K=K, fov_deg=fov_deg))
        orig = tuple(int(v) for v in (ds.orig_size if source == "video" else ds[0]["orig_size"]))
        if abs(orig[1] / orig[0] - width / height) > 0.01 * width / height:
            warnings.warn(f"{part}: frames of {orig[1]}x{orig[0]} (aspect {orig[1] / orig[0]:.3f}) are resized to "
                          f"{width}x{height} (aspect {width / height:.3f}); set data.height / data.width to keep "
                          "the aspect ratio", stacklevel=2)
        frames = len(ds) + 2   # snippet i holds frames i, i + 1, i + 2
        kept = max(3, math.ceil(frames * held_out_fraction)) if held_out_fraction > 0 else 0
        if frames - kept < 3:
            raise io.DataFileError(part, f"{frames} frames cannot give {kept} held-out frames and 3 to train on "
                                         "(a longer video, or data.held_out_fraction = 0)")
        train.append(torch.utils.data.Subset(ds, range(frames - kept - 2)))
        if kept:
            held_out.append(torch.utils.data.Subset(ds, range(frames - kept, frames - 2)))
    concat = lambda parts: parts[0] if len(parts) == 1 else torch.utils.data.ConcatDataset(parts)  # noqa: E731
    return concat(train), (concat(held_out) if held_out else None)
