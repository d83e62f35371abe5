"""`python -m epc.eval TASK --checkpoint RUN_DIR`: a tiny trained run on tiny fake benchmark folders
(real calibration files from ../shared/data), end to end through the same accumulators as --pred."""
import json
import math
import os
import shutil

import cv2
import numpy as np
import pytest
import torch

from epc import eval as cli
from epc.data import io
from epc.protocols import checkpoint as ckpt
from epc.training import train
from kitti_cases import fake_kitti_raw, split_of, textured
from test_data_loaders import DATE, data
from test_train import tiny_config


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("run")
    train(tiny_config(steps=1), str(path), progress=False)
    return str(path)


def run(capsys, argv):
    code = cli.main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def result(path):
    r = json.loads(path.read_text())
    assert r["protocol"]["predictions"].startswith("checkpoint ") and "32x64" in r["protocol"]["predictions"]
    return r


def finite(metrics, keys):
    for k in keys:
        assert math.isfinite(metrics[k]), (k, metrics[k])


@pytest.fixture
def kitti2015(tmp_path):
    """training/: 2 frames (10, 11; 000001 also 09), flow_occ/noc, disp_occ_0, obj_map, calib."""
    root = tmp_path / "training"
    size = (40, 120)
    for i in (0, 1):
        for n in (9, 10, 11) if i else (10, 11):
            textured(root / "image_2" / f"{i:06d}_{n}.png", 10 * i + n, size)
        valid = np.zeros(size, bool)
        valid[5:35] = True
        for d in ("flow_occ", "flow_noc", "obj_map", "calib_cam_to_cam"):
            os.makedirs(root / d, exist_ok=True)
        io.write_kitti_flow_png(str(root / "flow_occ" / f"{i:06d}_10.png"), np.full((*size, 2), 1.5, np.float32), valid)
        valid[5:10] = False
        io.write_kitti_flow_png(str(root / "flow_noc" / f"{i:06d}_10.png"), np.full((*size, 2), 1.5, np.float32), valid)
        obj = np.zeros(size, np.uint8)
        obj[10:30, 40:80] = 1
        cv2.imwrite(str(root / "obj_map" / f"{i:06d}_10.png"), obj)
        shutil.copy(data("kitti_raw_2011_09_26_calib", DATE, "calib_cam_to_cam.txt"),
                    root / "calib_cam_to_cam" / f"{i:06d}.txt")
    for d in ("disp_occ_0", "disp_occ_1"):
        os.makedirs(root / d)
        for i in (0, 1):
            io.write_kitti_disparity_png(str(root / d / f"{i:06d}_10.png"), np.full(size, 20.0 - (d[-1] == "1")))
    return root


def test_flow_kitti_and_sintel(run_dir, kitti2015, tmp_path, capsys):
    out = tmp_path / "flow.json"
    code, stdout, err = run(capsys, ["flow", "--gt", str(kitti2015), "--checkpoint", run_dir, "--json", str(out)])
    assert code == 0, err
    assert "fl_all" in stdout and "predictions" in stdout
    r = result(out)
    finite(r["metrics"], ("epe_all", "epe_noc", "epe_occ", "fl_all", "fl_noc", "fl_all_bg", "fl_all_fg"))
    assert r["counts"]["n_images"] == 2 and r["counts"]["n_all"] == 2 * 30 * 120
    assert r["counts"]["n_noc"] == 2 * 25 * 120
    # Sintel: training/final/scene/frame_%04d.png, flow/ + occlusions/ for frames 1 and 2.
    base = tmp_path / "sintel" / "training"
    for n in (1, 2, 3):
        textured(base / "final" / "s" / f"frame_{n:04d}.png", n, (24, 48))
    for n in (1, 2):
        os.makedirs(base / "flow" / "s", exist_ok=True)
        io.write_flo(str(base / "flow" / "s" / f"frame_{n:04d}.flo"), np.ones((24, 48, 2), np.float32))
        os.makedirs(base / "occlusions" / "s", exist_ok=True)
        cv2.imwrite(str(base / "occlusions" / "s" / f"frame_{n:04d}.png"), np.eye(24, 48, dtype=np.uint8) * 255)
    code, stdout, err = run(capsys, ["flow", "--benchmark", "sintel", "--gt", str(base), "--checkpoint", run_dir,
                                     "--size", "32x64", "--json", str(out)])
    assert code == 0, err
    r = result(out)
    finite(r["metrics"], ("epe_all", "epe_noc", "epe_occ"))
    assert r["counts"]["n_all"] == 2 * 24 * 48 and r["counts"]["n_occ"] == 2 * 24


def test_segmentation(run_dir, kitti2015, tmp_path, capsys):
    out = tmp_path / "seg.json"
    code, stdout, err = run(capsys, ["segmentation", "--gt", str(kitti2015), "--checkpoint", run_dir,
                                     "--threshold", "0.5", "--json", str(out)])
    assert code == 0, err
    assert "miou" in stdout
    r = result(out)
    finite(r["metrics"], ("pixel_acc", "mean_acc", "fwiou"))
    assert r["counts"]["images"] == 2 and r["counts"]["pixels"] == 2 * 40 * 120
    assert r["counts"]["images_gt_scaled"] == 2 and "median of disp_occ_0" in r["protocol"]["depth_scale"]
    assert np.sum(r["protocol"]["confusion_matrix"]) == 2 * 40 * 120
    shutil.rmtree(kitti2015 / "disp_occ_0")              # no GT disparity: the network's own scale, said so
    code, stdout, err = run(capsys, ["segmentation", "--gt", str(kitti2015), "--checkpoint", run_dir, "--json", str(out)])
    assert code == 0, err
    r = result(out)
    assert r["counts"]["images_gt_scaled"] == 0 and "network units" in r["protocol"]["depth_scale"]
    assert r["counts"]["pixels"] == 2 * 40 * 120


def test_sceneflow(run_dir, kitti2015, tmp_path, capsys):
    out = tmp_path / "sf.json"
    code, stdout, err = run(capsys, ["sceneflow", "--gt", str(kitti2015), "--checkpoint", run_dir, "--json", str(out)])
    assert code == 0, err
    assert "sf_all" in stdout
    r = result(out)
    finite(r["metrics"], ("d1_all", "d2_all", "fl_all", "sf_all", "sf_bg", "sf_fg"))
    assert r["counts"]["n_images"] == 2 and r["counts"]["n_d1_all"] == 2 * 40 * 120
    assert r["counts"]["n_sf_all"] == 2 * 30 * 120 and "mono_disparities" in r["protocol"]


def test_make3d(run_dir, tmp_path, capsys):
    scipy_io = pytest.importorskip("scipy.io", reason="Make3D needs scipy (optional)")
    root = tmp_path / "make3d"
    os.makedirs(root / "Gridlaserdata")
    for name in ("a", "b"):
        textured(root / "Test134" / f"img-{name}.jpg", ord(name), (160, 120))
        grid = np.zeros((55, 305, 4))
        grid[..., 3] = np.linspace(5, 80, 305)
        scipy_io.savemat(str(root / "Gridlaserdata" / f"depth_sph_corr-{name}.mat"), {"Position3DGrid": grid})
    out = tmp_path / "m3d.json"
    code, stdout, err = run(capsys, ["make3d", "--gt", str(root), "--checkpoint", run_dir, "--json", str(out)])
    assert code == 0, err
    assert "abs_rel" in stdout
    r = result(out)
    finite(r["metrics"], ("abs_rel", "sq_rel", "rmse", "rmse_log"))
    assert r["counts"]["images"] == 2 and r["counts"]["pixels"] == 2 * 21 * (grid[0, :, 3] < 70).sum()   # rows 17..38


@pytest.mark.parametrize("root_flag", ["--data-root", "--gt"])
def test_depth_eigen_from_velodyne(root_flag, run_dir, tmp_path, capsys, monkeypatch):
    root = tmp_path / "raw"
    fake_kitti_raw(root)
    split = tmp_path / "split.txt"
    split_of(split, (0, 2))   # edges: repeat
    out = tmp_path / "depth.json"
    if root_flag == "--data-root":   # one command: the shipped Eigen test list, here standing for the 697 frames
        asked = []
        monkeypatch.setattr(ckpt, "split_path", lambda *name: asked.append(name) or str(split))
        args = ["depth", "--checkpoint", run_dir, "--data-root", str(root)]
    else:
        args = ["depth", "--gt", str(root), "--split-file", str(split), "--checkpoint", run_dir]
    code, stdout, err = run(capsys, args + ["--json", str(out), "--gt-cache", str(tmp_path / "gt_cache")])
    if root_flag == "--data-root":
        assert asked == [("eigen", "test_files.txt")]
    assert code == 0, err
    assert "abs_rel" in stdout
    assert len(list((tmp_path / "gt_cache").glob("*.npz"))) == 2   # velodyne GT generated once, cached
    r = result(out)
    finite(r["metrics"], ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"))
    assert r["counts"]["images"] == 2 and r["counts"]["pixels"] > 200
    assert r["protocol"]["median_scaling"] is True and r["protocol"]["pred_kind"] == "depth"


def test_odometry_chained_poses(run_dir, tmp_path, capsys):
    root = tmp_path / "odometry"
    n = 120
    for t in range(n):
        textured(root / "sequences" / "09" / "image_2" / f"{t:06d}.png", t, (24, 72))
    shutil.copy(data("kitti_object_velodyne", "training", "calib", "000001.txt"), root / "sequences" / "09" / "calib.txt")
    os.makedirs(root / "poses")
    io.write_kitti_poses(str(root / "poses" / "09.txt"),
                         io.read_kitti_poses(data("kitti_odometry_poses", "gt_poses", "09.txt"))[:n])
    out = tmp_path / "odo.json"
    code, stdout, err = run(capsys, ["odometry", "--gt", str(root), "--seqs", "09", "--checkpoint", run_dir,
                                     "--json", str(out)])
    assert code == 0, err
    assert "sequence 09" in stdout and "t_err" in stdout
    r = result(out)
    finite(r["per_sequence"]["09"], ("t_err", "r_err", "ate_rmse", "ate_mean", "ate_std"))
    assert r["counts"]["sequences"] == 1 and r["counts"]["frames"] == n
    assert r["counts"]["snippets"] == n - 4 and r["counts"]["segments"] > 0


def test_checkpoint_errors(run_dir, kitti2015, tmp_path, capsys):
    gt = str(kitti2015)
    code, _, err = run(capsys, ["flow", "--gt", gt, "--checkpoint", str(tmp_path / "no_run")])
    assert code == 2 and "no_run" in err and "no checkpoint" in err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    code, _, err = run(capsys, ["flow", "--gt", gt, "--checkpoint", str(bad)])
    assert code == 2 and "bad.pt" in err and "cannot be read as a checkpoint" in err
    state = torch.load(os.path.join(run_dir, "checkpoint.pt"), map_location="cpu", weights_only=False)
    state["networks"]["flow"] = {k: v[..., :1] for k, v in state["networks"]["flow"].items()}
    torch.save(state, tmp_path / "other.pt")                 # incompatible: flow weights of other shapes
    code, _, err = run(capsys, ["flow", "--gt", gt, "--checkpoint", str(tmp_path / "other.pt")])
    assert code == 2 and "other.pt" in err and "flow network does not match" in err
    code, _, err = run(capsys, ["flow", "--gt", gt, "--checkpoint", run_dir, "--size", "30x64"])
    assert code == 2 and "--size" in err
    code, _, err = run(capsys, ["flow", "--gt", gt, "--checkpoint", run_dir, "--pred", gt])
    assert code == 2 and "not both" in err
    code, _, err = run(capsys, ["flow", "--benchmark", "middlebury", "--gt", gt, "--checkpoint", run_dir])
    assert code == 2 and "not available yet for this task" in err
    shutil.rmtree(kitti2015 / "calib_cam_to_cam")       # segmentation needs the intrinsics
    code, _, err = run(capsys, ["segmentation", "--gt", gt, "--checkpoint", run_dir])
    assert code == 2 and "calib_cam_to_cam" in err
