"""epc.data.kitti / sintel / make3d / footage: loaders on tiny fake dataset folders (tmp_path), with the
real calibration files copied from ../shared/data."""
import math
import os
import shutil
import sys
import warnings

import cv2
import numpy as np
import pytest
import torch

from epc.data import io
from epc.data.base import DEFAULT_FOV_DEG, intrinsics_from_fov
from epc.data.kitti import KittiFlow, KittiOdometry, KittiRawSnippets, split_path
from epc.data.kitti import _parse_raw_split_line
from epc.data.footage import FrameFolderSnippets, VideoSnippets
from epc.data.make3d import Make3D
from epc.data.sintel import Sintel

DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data")
DATE, DRIVE = "2011_09_26", "2011_09_26_drive_0001_sync"
FX, CX, CY = 721.5377, 609.5593, 172.854          # P_rect_02 of 2011_09_26


def data(folder, *parts):
    path = os.path.join(DATA, folder)
    if not os.path.isdir(path):
        pytest.skip(f"real data folder {path} is absent (CI has ../shared/data)")
    return os.path.join(path, *parts)


def write_frame(path, value, size=(375, 1242)):
    """A constant grey frame: its value (0..255) identifies it after loading."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    assert cv2.imwrite(str(path), np.full((*size, 3), value, np.uint8))


def value(t):
    return round(float(t.mean()) * 255)


@pytest.fixture
def raw_root(tmp_path):
    """KITTI raw layout: one date (real calib), one drive, frames 0..4 of cameras 2 and 3."""
    root = tmp_path / "raw"
    calib = data("kitti_raw_2011_09_26_calib", DATE)
    os.makedirs(root / DATE)
    for fn in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        shutil.copy(os.path.join(calib, fn), root / DATE)
    for cam in (2, 3):
        for n in range(5):
            write_frame(root / DATE / DRIVE / f"image_0{cam}" / "data" / f"{n:010d}.png",
                        10 * n + cam)
    return root


def split(tmp_path, lines):
    path = tmp_path / "split.txt"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


# ------------------------------------------------------------------ KITTI raw

def test_raw_snippet_layout_and_K(raw_root, tmp_path):
    s = split(tmp_path, [f"{DATE}/{DRIVE}/image_02/data/0000000000.png",      # edge: skipped
                         f"{DATE}/{DRIVE}/image_02/data/0000000002.png",
                         f"{DATE}/{DRIVE} 3 r"])                                # monodepth2 line
    ds = KittiRawSnippets(str(raw_root), s, height=128, width=416)
    assert len(ds) == 2 and ds.edge_skipped == 1 and ds.skipped == 0
    assert ds.names[0] == f"{DATE}/{DRIVE}/image_02/data/0000000002.png"
    a = ds[0]
    assert a["target"].shape == (3, 128, 416) and a["target"].dtype == torch.float32
    assert a["sources"].shape == (2, 3, 128, 416)
    assert [value(a["target"]), value(a["sources"][0]), value(a["sources"][1])] == [22, 12, 32]
    assert "target_right" not in a and "baseline" not in a
    sx, sy = 416 / 1242, 128 / 375
    expected = torch.tensor([[FX * sx, 0, CX * sx], [0, FX * sy, CY * sy], [0, 0, 1]])
    torch.testing.assert_close(a["K"], expected)
    assert a["orig_size"].tolist() == [375, 1242]
    b = ds[1]                                                # camera 3, its own video
    assert [value(b["target"]), value(b["sources"][0]), value(b["sources"][1])] == [33, 23, 43]
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    assert batch["sources"].shape == (2, 2, 3, 128, 416) and batch["K"].shape == (2, 3, 3)


def test_raw_stereo_and_edge_repeat(raw_root, tmp_path):
    s = split(tmp_path, [f"{DATE} {DRIVE} 0000000000 l", f"{DATE} {DRIVE} 0000000002 r"])
    ds = KittiRawSnippets(str(raw_root), s, 64, 208, stereo=True, edge="repeat")
    assert len(ds) == 2 and ds.edge_skipped == 0
    a, b = ds[0], ds[1]
    assert a["has_neighbours"].tolist() == [False, True]
    assert value(a["sources"][0]) == value(a["target"]) == 2
    assert value(a["target_right"]) == 3
    assert a["baseline"].item() == pytest.approx(0.53272, abs=1e-5)       # right partner
    assert value(b["target_right"]) == 22
    assert b["baseline"].item() == pytest.approx(-0.53272, abs=1e-5)      # left partner
    assert b["has_neighbours"].tolist() == [True, True]


def test_raw_scan_static_frames_and_excluded_scenes(raw_root, tmp_path):
    ds = KittiRawSnippets(str(raw_root), None, 32, 104)
    assert len(ds) == 6 and ds.edge_skipped == 4           # frames 1..3 of both cameras
    static = tmp_path / "static.txt"
    static.write_text(f"{DATE} {DRIVE} 0000000002\n")
    ds = KittiRawSnippets(str(raw_root), None, 32, 104, static_frames=str(static))
    assert len(ds) == 4 and ds.static_removed == 2
    assert all("0000000002" not in n for n in ds.names)
    ds = KittiRawSnippets(str(raw_root), None, 32, 104, cameras=(2,),
                          exclude_scenes=["2011_09_26_drive_0001"])
    assert len(ds) == 0


def test_raw_missing_neighbour_and_skip_bad(raw_root, tmp_path):
    gone = raw_root / DATE / DRIVE / "image_02" / "data" / "0000000002.png"
    os.remove(gone)
    s = split(tmp_path, [f"{DATE} {DRIVE} {n} l" for n in (1, 3)] + [f"{DATE} {DRIVE} 9 l"])
    with pytest.raises(FileNotFoundError, match="0000000002.png"):
        KittiRawSnippets(str(raw_root), s, 32, 104)
    with pytest.warns(UserWarning, match="skipped 3 bad"):
        ds = KittiRawSnippets(str(raw_root), s, 32, 104, skip_bad=True)
    assert len(ds) == 0 and ds.skipped == 3
    assert any("0000000009.png" in r for r in ds.skipped_reasons)      # missing target


def test_raw_missing_calib(raw_root, tmp_path):
    os.remove(raw_root / DATE / "calib_cam_to_cam.txt")
    s = split(tmp_path, [f"{DATE} {DRIVE} 2 l"])
    with pytest.raises(FileNotFoundError, match="calib_cam_to_cam.txt"):
        KittiRawSnippets(str(raw_root), s, 32, 104)


def test_raw_corrupt_frame(raw_root, tmp_path):
    bad = raw_root / DATE / DRIVE / "image_02" / "data" / "0000000003.png"
    bad.write_bytes(b"not a png")
    s = split(tmp_path, [f"{DATE} {DRIVE} 2 l", f"{DATE} {DRIVE} 3 l"])
    ds = KittiRawSnippets(str(raw_root), s, 32, 104)           # existence only
    with pytest.raises(io.DataFileError, match="0000000003.png"):
        ds[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = KittiRawSnippets(str(raw_root), s, 32, 104, verify=True, skip_bad=True)
    assert len(ds) == 0 and ds.skipped == 2


def test_raw_depth_gt(raw_root, tmp_path):
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(2, 50, 3000), rng.uniform(-10, 10, 3000),
                rng.uniform(-1.5, 1, 3000), np.ones(3000)].astype(np.float32)
    velo = raw_root / DATE / DRIVE / "velodyne_points" / "data" / "0000000002.bin"
    os.makedirs(velo.parent)
    pts.tofile(velo)
    s = split(tmp_path, [f"{DATE} {DRIVE} 2 l", f"{DATE} {DRIVE} 3 l"])
    with pytest.raises(FileNotFoundError, match="0000000003.bin"):
        KittiRawSnippets(str(raw_root), s, 32, 104, with_depth_gt=True)
    with pytest.warns(UserWarning, match="0000000003.bin"):
        ds = KittiRawSnippets(str(raw_root), s, 32, 104, with_depth_gt=True, skip_bad=True)
    assert len(ds) == 1
    depth = ds[0]["depth_gt"]
    assert depth.shape == (1, 375, 1242)                      # GT at the original size
    ref = io.velodyne_to_depth_raw(str(raw_root / DATE), str(velo))
    np.testing.assert_array_equal(depth[0].numpy(), ref)
    assert (ref > 0).sum() > 500
    # The GT cache: generated once, then read back even without the scan.
    cache = tmp_path / "gt_cache"
    with pytest.warns(UserWarning):
        cached = KittiRawSnippets(str(raw_root), s, 32, 104, with_depth_gt=True, skip_bad=True,
                                  depth_cache_dir=str(cache))
    np.testing.assert_array_equal(cached[0]["depth_gt"][0].numpy(), ref)
    assert len(list(cache.glob("*.npz"))) == 1
    np.testing.assert_array_equal(cached[0]["depth_gt"][0].numpy(), ref)   # read from the cache
    pts[:, 0] *= 0.5
    pts.tofile(velo)                                       # a changed scan is not served stale
    os.utime(velo, ns=(1, 1))
    assert not np.array_equal(cached[0]["depth_gt"][0].numpy(), ref)


def test_shipped_eigen_split():
    files = open(split_path("eigen", "test_files.txt")).read().split()
    assert len(files) == 697
    assert files[0] == "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png"
    frames = [f for i, ln in enumerate(files) for f in _parse_raw_split_line(ln, "x", i, (2,))]
    assert len(frames) == 697 and {c for *_, c in frames} == {2}
    scenes = {ln.strip() for ln in open(split_path("eigen", "test_scenes.txt")) if ln.strip()}
    assert len(scenes) == 28
    assert {d.replace("_sync", "") for _, d, _, _ in frames} == scenes
    static = open(split_path("eigen", "static_frames.txt")).read().splitlines()
    assert len(static) == 8044
    with pytest.raises(FileNotFoundError, match="no such split"):
        split_path("eigen", "nope.txt")


# ------------------------------------------------------------------ KITTI 2012 / 2015 flow

@pytest.fixture
def flow_root(tmp_path):
    root = tmp_path / "training"
    size = (30, 100)
    for i in (0, 1):
        for n in (10, 11):
            write_frame(root / "image_2" / f"{i:06d}_{n}.png", 10 * i + n, size)
            write_frame(root / "image_3" / f"{i:06d}_{n}.png", 100 + 10 * i + n, size)
        flow = np.full((*size, 2), float(i + 1), np.float32)
        valid = np.zeros(size, bool)
        valid[5:20] = True
        os.makedirs(root / "flow_occ", exist_ok=True)
        os.makedirs(root / "flow_noc", exist_ok=True)
        os.makedirs(root / "disp_occ_0", exist_ok=True)
        os.makedirs(root / "obj_map", exist_ok=True)
        io.write_kitti_flow_png(str(root / "flow_occ" / f"{i:06d}_10.png"), flow, valid)
        valid[5:10] = False
        io.write_kitti_flow_png(str(root / "flow_noc" / f"{i:06d}_10.png"), flow, valid)
        io.write_kitti_disparity_png(str(root / "disp_occ_0" / f"{i:06d}_10.png"),
                                     np.full(size, 7.5))
        cv2.imwrite(str(root / "obj_map" / f"{i:06d}_10.png"), np.eye(*size, dtype=np.uint8))
    write_frame(root / "image_2" / "000001_09.png", 19, size)
    os.makedirs(root / "calib_cam_to_cam")
    for i in (0, 1):
        shutil.copy(data("kitti_raw_2011_09_26_calib", DATE, "calib_cam_to_cam.txt"),
                    root / "calib_cam_to_cam" / f"{i:06d}.txt")
    return root


def test_kitti_flow_layout_and_gt(flow_root):
    ds = KittiFlow(str(flow_root), 16, 50, stereo=True)
    assert len(ds) == 2 and ds.names == ["000000", "000001"]
    a, b = ds[0], ds[1]
    assert a["has_neighbours"].tolist() == [False, True]           # no _09 for 000000
    assert [value(a["target"]), value(a["sources"][0]), value(a["sources"][1])] == [10, 10, 11]
    assert [value(b["sources"][0]), value(b["sources"][1])] == [19, 21]
    assert b["has_neighbours"].tolist() == [True, True]
    assert value(a["target_right"]) == 110
    assert a["baseline"].item() == pytest.approx(0.53272, abs=1e-5)
    torch.testing.assert_close(a["K"][0, 0], torch.tensor(FX * 50 / 100))
    torch.testing.assert_close(a["K"][1, 2], torch.tensor(CY * 16 / 30))
    assert a["flow_gt"].shape == (2, 30, 100) and a["flow_valid"].shape == (1, 30, 100)
    assert a["flow_valid"].sum() == 15 * 100 and a["flow_noc_valid"].sum() == 10 * 100
    assert b["flow_gt"][:, 10, 10].tolist() == [2.0, 2.0]
    assert a["disp_gt"].shape == (1, 30, 100) and a["disp_gt"].max() == 7.5
    assert a["obj_map"].dtype == torch.int64 and a["obj_map"].sum() == 30
    assert a["moving_gt"].dtype == torch.float32 and a["moving_gt"].sum() == 30
    with pytest.raises(FileNotFoundError, match="000000_09.png"):
        KittiFlow(str(flow_root), 16, 50, require_previous=True)


def test_kitti_flow_calib_and_missing_gt(flow_root):
    shutil.rmtree(flow_root / "calib_cam_to_cam")
    with pytest.raises(FileNotFoundError, match="calib_cam_to_cam"):
        KittiFlow(str(flow_root), 16, 50)
    K = np.array([[100.0, 0, 50], [0, 100, 15], [0, 0, 1]])
    ds = KittiFlow(str(flow_root), None, None, K=K)
    assert ds[0]["target"].shape == (3, 30, 100)
    np.testing.assert_allclose(ds[0]["K"].numpy(), K)
    os.remove(flow_root / "flow_noc" / "000001_10.png")
    with pytest.raises(FileNotFoundError, match="flow_noc.000001_10.png"):
        KittiFlow(str(flow_root), 16, 50, K=K)
    with pytest.warns(UserWarning, match="skipped 1"):
        ds = KittiFlow(str(flow_root), 16, 50, K=K, skip_bad=True)
    assert len(ds) == 1 and ds.skipped == 1


# ------------------------------------------------------------------ KITTI odometry

@pytest.fixture
def odom_root(tmp_path):
    root = tmp_path / "odometry"
    for cam in (2, 3):
        for n in range(5):
            write_frame(root / "sequences" / "09" / f"image_{cam}" / f"{n:06d}.png",
                        10 * n + cam, (20, 60))
    shutil.copy(data("kitti_object_velodyne", "training", "calib", "000001.txt"),
                root / "sequences" / "09" / "calib.txt")
    poses = io.read_kitti_poses(data("kitti_odometry_poses", "gt_poses", "09.txt"))[:5]
    os.makedirs(root / "poses")
    io.write_kitti_poses(str(root / "poses" / "09.txt"), poses)
    return root, poses


def test_kitti_odometry(odom_root):
    root, poses = odom_root
    ds = KittiOdometry(str(root), [9], 20, 60, stereo=True)
    assert len(ds) == 3 and ds.names[0] == "09/000001"
    a = ds[0]
    assert [value(a["target"]), value(a["sources"][0]), value(a["sources"][1])] == [12, 2, 22]
    assert value(a["target_right"]) == 13
    assert a["baseline"].item() == pytest.approx(0.5327, abs=5e-5)
    assert a["poses"].shape == (3, 4, 4) and a["frame_index"].item() == 1
    np.testing.assert_allclose(a["poses"].numpy(), poses[0:3], atol=1e-8)
    torch.testing.assert_close(a["K"][0, 0], torch.tensor(FX))      # P2 of object frame 000001
    ds5 = KittiOdometry(str(root), ["09"], 20, 60, snippet_length=5)
    assert len(ds5) == 1 and ds5[0]["sources"].shape == (4, 3, 20, 60)
    io.write_kitti_poses(str(root / "poses" / "09.txt"), poses[:4])
    with pytest.raises(io.DataFileError, match="09.txt"):
        KittiOdometry(str(root), ["09"], 20, 60)


# ------------------------------------------------------------------ Sintel

def test_sintel_real_alley_1(tmp_path):
    src = data("sintel_alley_1")
    base = tmp_path / "sintel" / "training"
    for folder in ("final", "clean", "flow", "occlusions", "invalid"):
        shutil.copytree(os.path.join(src, folder), base / folder / "alley_1")
    with pytest.raises(FileNotFoundError, match="frame_0001.flo"):
        Sintel(str(tmp_path / "sintel"), 218, 512)          # flow GT only for frame 2
    with pytest.warns(UserWarning, match="skipped 2"):
        ds = Sintel(str(tmp_path / "sintel"), 218, 512, skip_bad=True)
    assert len(ds) == 1 and ds.names == ["alley_1/frame_0002"]
    s = ds[0]
    assert s["target"].shape == (3, 218, 512) and s["sources"].shape == (2, 3, 218, 512)
    assert s["flow_gt"].shape == (2, 436, 1024) and bool(s["flow_valid"].all())
    e = s["flow_gt"].numpy()
    e = np.sqrt((e ** 2).sum(0))
    occ = s["occlusion_gt"][0].numpy()
    assert e.mean() == pytest.approx(2.9831, abs=5e-5)
    assert e[~occ].mean() == pytest.approx(2.9394, abs=5e-5)
    assert e[occ].mean() == pytest.approx(4.9082, abs=5e-5)
    assert s["invalid_gt"].sum() == 80
    ref = io.read_image(os.path.join(src, "final", "frame_0003.png"))
    ref = cv2.resize(ref, (512, 218), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(s["sources"][1].numpy().transpose(1, 2, 0), ref)
    f = 1024 / (2 * math.tan(math.radians(DEFAULT_FOV_DEG) / 2)) / 2
    torch.testing.assert_close(s["K"], torch.tensor([[f, 0, 256], [0, f, 109],
                                                     [0, 0, 1]]))
    assert "75" in ds.intrinsics_source


# ------------------------------------------------------------------ Make3D, folders, videos

def test_make3d(tmp_path):
    scipy_io = pytest.importorskip("scipy.io", reason="Make3D needs scipy (optional)")
    root = tmp_path / "make3d"
    write_frame(root / "Test134" / "img-a.jpg", 90, (68, 51))
    os.makedirs(root / "Gridlaserdata")
    grid = np.zeros((55, 305, 4))
    grid[..., 3] = 12.5
    scipy_io.savemat(str(root / "Gridlaserdata" / "depth_sph_corr-a.mat"),
                     {"Position3DGrid": grid})
    ds = Make3D(str(root), 64, 48)
    s = ds[0]
    assert "sources" not in s and s["target"].shape == (3, 64, 48)
    assert s["depth_gt"].shape == (1, 55, 305) and s["depth_gt"].max() == 12.5
    write_frame(root / "Test134" / "img-b.jpg", 90, (68, 51))
    with pytest.raises(FileNotFoundError, match="depth_sph_corr-b.mat"):
        Make3D(str(root), 64, 48)


def test_make3d_without_scipy(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "scipy", None)
    monkeypatch.setitem(sys.modules, "scipy.io", None)
    with pytest.raises(ImportError, match="needs scipy"):
        Make3D(str(tmp_path), 64, 48)


def test_frame_folder_default_fov(tmp_path):
    for n in range(4):
        write_frame(tmp_path / "frames" / f"f{n:03d}.jpg", 40 * n, (40, 80))
    ds = FrameFolderSnippets(str(tmp_path / "frames"), 20, 40)
    assert len(ds) == 2 and ds.names == ["f001.jpg", "f002.jpg"]
    s = ds[1]
    assert abs(value(s["target"]) - 80) <= 2 and abs(value(s["sources"][1]) - 120) <= 2
    K = intrinsics_from_fov(80, 40)
    assert K[0, 0] == pytest.approx(80 / (2 * math.tan(math.radians(37.5))))
    np.testing.assert_allclose(s["K"].numpy(), K / 2 * [[1], [1], [2]], rtol=1e-6)
    Kg = np.array([[50.0, 0, 40], [0, 50, 20], [0, 0, 1]])
    np.testing.assert_allclose(FrameFolderSnippets(str(tmp_path / "frames"), None, None,
                                                   K=Kg)[0]["K"].numpy(), Kg)
    (tmp_path / "frames" / "f001.jpg").write_bytes(b"garbage")
    with pytest.raises(io.DataFileError, match="f001.jpg"):
        FrameFolderSnippets(str(tmp_path / "frames"), 20, 40, verify=True)


def test_video(tmp_path):
    path = str(tmp_path / "clip.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 32))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG .avi")
    for n in range(5):
        writer.write(np.full((32, 64, 3), 50 * n, np.uint8))
    writer.release()
    ds = VideoSnippets(path, 16, 32, fov_deg=90)
    assert len(ds) == 3
    s = ds[0]
    assert s["target"].shape == (3, 16, 32) and s["sources"].shape == (2, 3, 16, 32)
    assert abs(value(s["target"]) - 50) <= 3 and abs(value(s["sources"][1]) - 100) <= 3
    torch.testing.assert_close(s["K"], torch.tensor([[16.0, 0, 16], [0, 16, 8], [0, 0, 1]]))
    bogus = tmp_path / "bogus.avi"
    bogus.write_bytes(b"not a video at all")
    with pytest.raises(io.DataFileError, match="bogus.avi"):
        VideoSnippets(str(bogus), 16, 32)
