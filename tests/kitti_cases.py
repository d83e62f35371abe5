"""Fake KITTI folders for the tests: textured frames (blurred noise) and, for KITTI raw, the real
calibration of 2011_09_26 from ../shared/data and random Velodyne points."""
import os
import shutil

import cv2
import numpy as np

from test_data_loaders import DATE, DRIVE, data


def textured(path, seed, size):
    """A blurred-noise RGB frame of size (H, W) at path (its folders made)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    img = np.random.default_rng(seed).integers(0, 255, (*size, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), cv2.GaussianBlur(img, (5, 5), 2))


def fake_kitti_raw(root, frames=3, velodyne=True):
    """A KITTI raw root (a pathlib.Path) of one drive, not an Eigen test drive: camera 2's frames at
    375 x 1242 and, with velodyne, a scan of 4,000 random points each. Returns str(root)."""
    os.makedirs(root / DATE)
    for fn in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        shutil.copy(data("kitti_raw_2011_09_26_calib", DATE, fn), root / DATE)
    rng = np.random.default_rng(0)
    for n in range(frames):
        textured(root / DATE / DRIVE / "image_02" / "data" / f"{n:010d}.png", n, (375, 1242))
        if velodyne:
            velo = root / DATE / DRIVE / "velodyne_points" / "data" / f"{n:010d}.bin"
            os.makedirs(velo.parent, exist_ok=True)
            np.c_[rng.uniform(2, 50, 4000), rng.uniform(-10, 10, 4000), rng.uniform(-1.5, 1, 4000),
                  np.ones(4000)].astype(np.float32).tofile(velo)
    return str(root)


def split_of(path, frames):
    """A frame list of the fake drive's frames at path; returns str(path)."""
    path.write_text("".join(f"{DATE}/{DRIVE}/image_02/data/{n:010d}.png\n" for n in frames))
    return str(path)
