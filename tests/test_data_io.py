"""epc.data.io: writer/reader round trips, errors naming the file, and the reference numbers of
the real files in ../shared/data (their PROVENANCE.txt)."""
import os
import shutil

import cv2
import numpy as np
import pytest

from epc.data import io

DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data")


def data(folder, *parts):
    path = os.path.join(DATA, folder)
    if not os.path.isdir(path):
        pytest.skip(f"real data folder {path} is absent (CI has ../shared/data)")
    return os.path.join(path, *parts)


def epe(flow, gt):
    return np.sqrt(((flow - gt) ** 2).sum(-1))


def raises_naming(path, exc=(ValueError, FileNotFoundError)):
    return pytest.raises(exc, match=str(path).replace("\\", "\\\\").replace(".", r"\."))


# ------------------------------------------------------------------ round trips

def test_kitti_flow_png_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    flow = (rng.uniform(-300, 300, (7, 9, 2)) * 64).round() / 64
    valid = rng.random((7, 9)) > 0.3
    path = tmp_path / "flow.png"
    io.write_kitti_flow_png(str(path), flow, valid)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (7, 9, 3)
    # file order (R, G, B) = (u, v, valid); OpenCV gives BGR.
    assert np.array_equal(raw[..., 0] > 0, valid)
    assert raw[valid][:, 2][0] == flow[valid][0, 0] * 64 + 2 ** 15
    back, v = io.read_kitti_flow_png(str(path))
    assert back.dtype == np.float32 and v.dtype == bool
    assert np.array_equal(v, valid)
    np.testing.assert_array_equal(back[valid], flow[valid].astype(np.float32))
    assert (back[~valid] == 0).all()
    io.write_kitti_flow_png(str(path), flow)               # default: all valid
    assert io.read_kitti_flow_png(str(path))[1].all()


def test_flo_round_trip_and_unknown_mask(tmp_path):
    rng = np.random.default_rng(1)
    flow = rng.normal(size=(5, 6, 2)).astype(np.float32)
    flow[1, 2] = 1.6666668e9
    flow[3, 4, 1] = np.nan
    path = tmp_path / "a.flo"
    io.write_flo(str(path), flow)
    assert os.path.getsize(path) == 12 + 5 * 6 * 8
    back = io.read_flo(str(path))
    assert back.shape == (5, 6, 2) and back.dtype == np.float32
    np.testing.assert_array_equal(back, flow)
    mask = io.flo_unknown_mask(back)
    assert mask.sum() == 2 and mask[1, 2] and mask[3, 4]


def test_disparity_png_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    disp = (rng.uniform(0, 200, (6, 8)) * 256).round() / 256
    disp[0, 0] = 0
    path = tmp_path / "d.png"
    io.write_kitti_disparity_png(str(path), disp)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.ndim == 2 and raw[0, 0] == 0
    back, valid = io.read_kitti_disparity_png(str(path))
    assert not valid[0, 0] and valid.sum() == 47
    np.testing.assert_array_equal(back, disp.astype(np.float32))
    mask = np.ones((6, 8), bool)
    mask[2, 3] = False
    io.write_kitti_disparity_png(str(path), disp, mask)
    assert not io.read_kitti_disparity_png(str(path))[1][2, 3]


def test_poses_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, :3, :] += rng.normal(size=(4, 3, 4))
    path = tmp_path / "p.txt"
    io.write_kitti_poses(str(path), poses)
    assert len(open(path).read().splitlines()) == 4
    back = io.read_kitti_poses(str(path))
    assert back.shape == (4, 4, 4) and back.dtype == np.float64
    np.testing.assert_allclose(back, poses, rtol=1e-8, atol=1e-9)
    np.savetxt(path, np.c_[np.arange(4), poses[:, :3].reshape(4, 12)])
    idx, p = io.read_kitti_poses_indexed(str(path))
    assert list(idx) == [0, 1, 2, 3]
    np.testing.assert_allclose(p, poses, rtol=1e-8, atol=1e-9)


def test_image_velodyne_calib_round_trip(tmp_path):
    img = np.zeros((4, 5, 3), np.uint8)
    img[..., 2] = 255                                        # red in BGR
    cv2.imwrite(str(tmp_path / "i.png"), img)
    rgb = io.read_image(str(tmp_path / "i.png"))
    assert rgb.dtype == np.float32 and rgb.shape == (4, 5, 3)
    assert rgb[..., 0].min() == 1.0 and rgb[..., 1:].max() == 0.0
    cv2.imwrite(str(tmp_path / "g.png"), np.full((3, 2), 51, np.uint8))
    assert np.allclose(io.read_image(str(tmp_path / "g.png")), 0.2)
    pts = np.arange(12, dtype=np.float32).reshape(3, 4)
    pts.tofile(tmp_path / "v.bin")
    np.testing.assert_array_equal(io.read_velodyne(str(tmp_path / "v.bin")), pts)
    (tmp_path / "c.txt").write_text("calib_time: 09-Jan-2012 13:57:47\nA: 1 2 3\n\nB: 4.5e1\n")
    calib = io.read_calib_file(str(tmp_path / "c.txt"))
    assert set(calib) == {"A", "B"}                          # text entries are skipped
    np.testing.assert_array_equal(calib["A"], [1, 2, 3])
    assert calib["B"][0] == 45.0


# ------------------------------------------------------------------ errors name the file

def test_missing_files_name_the_file(tmp_path):
    missing = tmp_path / "nothing_here.png"
    for reader in (io.read_kitti_flow_png, io.read_flo, io.read_kitti_disparity_png,
                   io.read_kitti_poses, io.read_calib_file, io.read_velodyne, io.read_image):
        with raises_naming(missing, FileNotFoundError):
            reader(str(missing))


def test_flo_errors(tmp_path):
    bad = tmp_path / "magic.flo"
    bad.write_bytes(np.array([123.0], "<f4").tobytes() + np.array([2, 2], "<i4").tobytes()
                    + bytes(32))
    with raises_naming(bad, io.DataFileError) as e:
        io.read_flo(str(bad))
    assert "magic" in str(e.value)
    trunc = tmp_path / "trunc.flo"
    io.write_flo(str(trunc), np.zeros((3, 4, 2), np.float32))
    trunc.write_bytes(trunc.read_bytes()[:-5])
    with raises_naming(trunc, io.DataFileError) as e:
        io.read_flo(str(trunc))
    assert "truncated" in str(e.value)
    short = tmp_path / "short.flo"
    short.write_bytes(b"PIEH")
    with raises_naming(short, io.DataFileError):
        io.read_flo(str(short))


def test_png_errors(tmp_path):
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\nthis is not a png")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    for reader in (io.read_image, io.read_kitti_flow_png, io.read_kitti_disparity_png):
        for path in (corrupt, empty):
            with raises_naming(path, io.DataFileError):
                reader(str(path))
    eight_bit = tmp_path / "rgb8.png"
    cv2.imwrite(str(eight_bit), np.zeros((3, 3, 3), np.uint8))
    with raises_naming(eight_bit, io.DataFileError):
        io.read_kitti_flow_png(str(eight_bit))                # flow must be 16-bit
    with raises_naming(eight_bit, io.DataFileError):
        io.read_kitti_disparity_png(str(eight_bit))           # disparity: one channel


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_truncated_and_corrupt_images_name_the_file(tmp_path, ext):
    rng = np.random.default_rng(5)
    ok, encoded = cv2.imencode(ext, (rng.random((48, 64, 3)) * 255).astype(np.uint8))
    data = encoded.tobytes()
    cases = {"truncated_half": data[:len(data) // 2], "truncated_end": data[:-3],
             "header_only": data[:30], "garbage": b"\x00\x01 not an image at all " * 8}
    if ext == ".png":   # every PNG chunk has a CRC: flipped bytes in the pixel data are found
        flipped = bytearray(data)
        for k in range(len(data) // 2, len(data) // 2 + 8):
            flipped[k] ^= 0x5A
        cases["flipped_bytes"] = bytes(flipped)
    for name, content in cases.items():
        path = tmp_path / f"{name}{ext}"
        path.write_bytes(content)
        with raises_naming(path, io.DataFileError) as e:
            io.read_image(str(path))
        assert "truncated or corrupt" in str(e.value), (name, str(e.value))
    (tmp_path / f"whole{ext}").write_bytes(data)
    assert io.read_image(str(tmp_path / f"whole{ext}")).shape == (48, 64, 3)


def test_pose_calib_velodyne_errors(tmp_path):
    poses = tmp_path / "poses.txt"
    poses.write_text(" ".join(["1"] * 12) + "\n" + " ".join(["1"] * 11) + "\n")
    with raises_naming(poses, io.DataFileError) as e:
        io.read_kitti_poses(str(poses))
    assert "line 2" in str(e.value) and "12" in str(e.value)
    poses.write_text(" ".join(["x"] * 12) + "\n")
    with raises_naming(poses, io.DataFileError):
        io.read_kitti_poses(str(poses))
    calib = tmp_path / "calib_cam_to_cam.txt"
    calib.write_text("P_rect_02: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with raises_naming(calib, io.DataFileError) as e:
        io.kitti_raw_intrinsics(str(tmp_path))
    assert "P_rect_03" in str(e.value) or "S_rect_02" in str(e.value)
    calib.write_text("this line has no colon\n")
    with raises_naming(calib, io.DataFileError):
        io.read_calib_file(str(calib))
    velo = tmp_path / "v.bin"
    velo.write_bytes(bytes(20))
    with raises_naming(velo, io.DataFileError):
        io.read_velodyne(str(velo))
    obj = tmp_path / "obj.txt"
    obj.write_text("P2: 1 0 0 0 0 1 0 0 0 0 1 0\nR0_rect: 1 0 0 0 1 0 0 0 1\n")
    velo.write_bytes(bytes(32))
    with raises_naming(obj, io.DataFileError) as e:
        io.velodyne_to_depth_object(str(obj), str(velo), (10, 5))
    assert "Tr_velo_to_cam" in str(e.value)


# ------------------------------------------------------------------ reference numbers

def test_sintel_alley_1_flo_and_zero_flow_epe():
    flow = io.read_flo(data("sintel_alley_1", "flow", "frame_0002.flo"))
    assert flow.shape == (436, 1024, 2) and flow.dtype == np.float32
    assert not io.flo_unknown_mask(flow).any()
    assert flow[..., 0].min() == pytest.approx(-10.64, abs=5e-3)
    assert flow[..., 0].max() == pytest.approx(2.19, abs=5e-3)
    assert flow[..., 1].min() == pytest.approx(-3.52, abs=5e-3)
    assert flow[..., 1].max() == pytest.approx(4.63, abs=5e-3)
    occ = io.read_png_mask(data("sintel_alley_1", "occlusions", "frame_0002.png"))
    invalid = io.read_png_mask(data("sintel_alley_1", "invalid", "frame_0002.png"))
    assert occ.sum() == 9912 and invalid.sum() == 80
    e = epe(0 * flow, flow)
    # all = every pixel (invalid ones included), noc = not occluded, occ = occluded (255).
    assert e.mean() == pytest.approx(2.9831, abs=5e-5)
    assert e[~occ].mean() == pytest.approx(2.9394, abs=5e-5)
    assert e[occ].mean() == pytest.approx(4.9082, abs=5e-5)
    img = io.read_image(data("sintel_alley_1", "final", "frame_0002.png"))
    assert img.shape == (436, 1024, 3)


def test_kitti2015_flow_pair():
    flow, valid = io.read_kitti_flow_png(data("kitti2015_flow_pair", "flow_gt.png"))
    assert flow.shape == (375, 1242, 2) and valid.sum() == 75453
    assert flow[valid][:, 0].min() == -184.25 and flow[valid][:, 1].max() == 53.265625
    e = epe(0 * flow, flow)[valid]
    assert e.mean() == pytest.approx(51.0097, abs=5e-5)
    mag = np.sqrt((flow[valid] ** 2).sum(-1))
    assert ((e > 3) & (e > 0.05 * mag)).mean() == pytest.approx(0.9650, abs=5e-5)


def test_kitti2015_devkit_demo():
    gt, valid = io.read_kitti_flow_png(data("kitti2015_devkit_demo", "flow_gt.png"))
    est, est_valid = io.read_kitti_flow_png(data("kitti2015_devkit_demo", "flow_est.png"))
    assert valid.sum() == 111326 and est_valid.all()
    assert gt[valid][:, 0].min() == pytest.approx(-223.5, abs=0.05)
    assert gt[valid][:, 0].max() == pytest.approx(157.6, abs=0.05)
    e = epe(est, gt)[valid]
    mag = np.sqrt((gt[valid] ** 2).sum(-1))
    assert e.mean() == pytest.approx(12.20072, abs=5e-6)
    assert ((e > 3) & (e > 0.05 * mag)).mean() == pytest.approx(0.20687890, abs=5e-9)
    d, dv = io.read_kitti_disparity_png(data("kitti2015_devkit_demo", "disp_gt.png"))
    de, dev = io.read_kitti_disparity_png(data("kitti2015_devkit_demo", "disp_est.png"))
    assert dv.sum() == 111326
    assert d[dv].min() == pytest.approx(4.74, abs=5e-3)
    assert d[dv].max() == pytest.approx(115.93, abs=5e-3)
    assert dev.mean() == pytest.approx(0.995, abs=5e-4)
    err = np.abs(np.where(dev, de, -1.0) - d)[dv]         # devkit reads invalid estimates as -1
    assert err.mean() == pytest.approx(2.37146, abs=5e-6)
    assert ((err > 3) & (err > 0.05 * d[dv])).mean() == pytest.approx(0.13623053, abs=5e-9)


def test_middlebury_rubberwhale():
    flow = io.read_flo(data("middlebury_flow_rubberwhale", "flow10.flo"))
    assert flow.shape == (388, 584, 2)
    unknown = io.flo_unknown_mask(flow)
    assert unknown.sum() == 3622
    assert flow[unknown].min() == pytest.approx(1.6666668e9)     # returned as stored
    assert epe(0 * flow, flow)[~unknown].mean() == pytest.approx(1.25604, abs=5e-6)


@pytest.mark.parametrize("frame, size, count, zmin, zmax, scan", [
    ("000000", (1224, 370), 20285, 4.22, 72.73, 115384),
    ("000001", (1242, 375), 18630, 4.77, 76.73, 120268)])
def test_object_velodyne_projection(frame, size, count, zmin, zmax, scan):
    calib = data("kitti_object_velodyne", "training", "calib", f"{frame}.txt")
    velo = data("kitti_object_velodyne", "training", "velodyne", f"{frame}.bin")
    image = io.read_image(data("kitti_object_velodyne", "training", "image_2", f"{frame}.png"))
    assert image.shape[1::-1] == size
    assert io.read_velodyne(velo).shape == (scan, 4)
    # PROVENANCE convention: P2 @ R0_rect @ Tr_velo_to_cam, z > 0.1, 0 <= u < W, 0 <= v < H.
    uv, z, pts = io.project_velodyne_object(calib, velo, size)
    assert len(z) == count and pts.shape == (count, 4)
    assert z.min() == pytest.approx(zmin, abs=5e-3) and z.max() == pytest.approx(zmax, abs=5e-3)
    depth = io.velodyne_to_depth_object(calib, velo, size)
    assert depth.shape == (size[1], size[0]) and depth.dtype == np.float32
    hit = depth > 0
    assert 0.99 * count < hit.sum() <= count                  # a few share a pixel
    assert depth[hit].min() == pytest.approx(zmin, abs=5e-3)
    assert depth.max() == pytest.approx(zmax, abs=5e-3)
    baseline = io.kitti_projection_intrinsics(calib)[1]
    assert baseline == pytest.approx({"000000": 0.5373, "000001": 0.5327}[frame], abs=5e-5)


def test_kitti_odometry_pose_files():
    for seq, n in (("00", 4541), ("09", 1591), ("10", 1201)):
        poses = io.read_kitti_poses(data("kitti_odometry_poses", "gt_poses", f"{seq}.txt"))
        assert poses.shape == (n, 4, 4)
        np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)   # first line = identity
        np.testing.assert_array_equal(poses[:, 3], np.tile([0, 0, 0, 1.0], (n, 1)))
    for seq, n in (("09", 1591), ("10", 1201)):
        est = io.read_kitti_poses(data("kitti_odometry_poses", "estimates", "example_1",
                                       f"{seq}.txt"))
        assert len(est) == n
    for seq, n, first in (("09", 1589, 2), ("10", 1197, 4)):
        path = data("kitti_odometry_poses", "estimates", "example_0", f"{seq}.txt")
        idx, est = io.read_kitti_poses_indexed(path)
        assert len(est) == n and idx[0] == first
        with raises_naming(path, io.DataFileError):              # 13 numbers, not 12
            io.read_kitti_poses(path)


def test_kitti_raw_intrinsics():
    calib_dir = data("kitti_raw_2011_09_26_calib", "2011_09_26")
    K, size, baseline = io.kitti_raw_intrinsics(calib_dir, camera=2)
    np.testing.assert_array_equal(K, [[721.5377, 0, 609.5593], [0, 721.5377, 172.854],
                                      [0, 0, 1]])
    assert size == (1242, 375)
    assert baseline == pytest.approx(0.53272, abs=1e-5)            # 0.5327254
    assert baseline == pytest.approx((44.85728 + 339.5242) / 721.5377, rel=1e-12)
    K3, _, b3 = io.kitti_raw_intrinsics(calib_dir, camera=3)
    assert b3 == baseline and K3[0, 0] == 721.5377
    assert io.kitti_raw_intrinsics(calib_dir, camera=0)[2] == pytest.approx(387.5744 / 721.5377)
    calib = io.read_calib_file(os.path.join(calib_dir, "calib_cam_to_cam.txt"))
    assert "calib_time" not in calib and calib["P_rect_02"][3] == 44.85728


def test_velodyne_to_depth_raw_protocol(tmp_path):
    """Eigen GT on synthetic points through the real 2011_09_26 calibration, against a
    point-by-point transcription of monodepth2's generate_depth_map(vel_depth=True)."""
    calib_dir = data("kitti_raw_2011_09_26_calib", "2011_09_26")
    rng = np.random.default_rng(4)
    pts = np.c_[rng.uniform(-5, 60, 20000), rng.uniform(-20, 20, 20000),
                rng.uniform(-2, 2, 20000), rng.uniform(0, 1, 20000)].astype(np.float32)
    pts = np.r_[pts, pts[:50] * np.float32([1.5, 1.5, 1.5, 1])]   # same ray, farther: duplicates
    velo = tmp_path / "0000000000.bin"
    pts.tofile(velo)
    depth = io.velodyne_to_depth_raw(calib_dir, str(velo))
    assert depth.shape == (375, 1242) and depth.dtype == np.float32

    c = io.read_calib_file(os.path.join(calib_dir, "calib_cam_to_cam.txt"))
    v = io.read_calib_file(os.path.join(calib_dir, "calib_velo_to_cam.txt"))
    T = np.eye(4)
    T[:3] = np.c_[v["R"].reshape(3, 3), v["T"]]
    R = np.eye(4)
    R[:3, :3] = c["R_rect_00"].reshape(3, 3)
    P = c["P_rect_02"].reshape(3, 4) @ R @ T
    ref = np.zeros((375, 1242))
    for x, y, z, _ in pts.astype(np.float64):
        if x < 0:
            continue
        p = P @ [x, y, z, 1.0]
        u, w = np.round(p[0] / p[2]) - 1, np.round(p[1] / p[2]) - 1
        if 0 <= u < 1242 and 0 <= w < 375:
            cur = ref[int(w), int(u)]
            ref[int(w), int(u)] = x if cur == 0 else min(cur, x)
    np.testing.assert_allclose(depth, ref, rtol=1e-6)
    assert (depth > 0).sum() > 1000
    zdepth = io.velodyne_to_depth_raw(calib_dir, str(velo), depth="camera_z")
    assert np.array_equal(zdepth > 0, depth > 0) and not np.array_equal(zdepth, depth)


def test_velodyne_to_depth_raw_missing_calib(tmp_path):
    calib_dir = data("kitti_raw_2011_09_26_calib", "2011_09_26")
    shutil.copy(os.path.join(calib_dir, "calib_cam_to_cam.txt"), tmp_path)
    np.zeros((2, 4), np.float32).tofile(tmp_path / "v.bin")
    with raises_naming(tmp_path / "calib_velo_to_cam.txt", FileNotFoundError):
        io.velodyne_to_depth_raw(str(tmp_path), str(tmp_path / "v.bin"))
