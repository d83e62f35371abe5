"""Make3D: the test set's single images and laser depth grids (epc.protocols.checkpoint scores
depth on them).

Same sample layout, error and skip_bad rules as every loader (epc.data.base; epc.data.kitti's
module docstring has the details), without "sources".

Example::

    ds = Make3D("make3d/", height=None, width=None)   # root/Test134/, root/Gridlaserdata/
"""
import os

import numpy as np

from . import io
from .base import FovDefaultIntrinsics, SnippetDataset, to_map

__all__ = ["Make3D"]


class Make3D(FovDefaultIntrinsics, SnippetDataset):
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
        self._init_intrinsics(K, fov_deg)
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
