"""epc.protocols.benchmarks through ``python -m epc.eval``, on prediction files: the depth PNG and
disparity decoding, the flow benchmarks' pooling, odometry over sequences and indexed estimates,
scene flow's invalid estimates, and reference values on real files (../shared/data, skipped when
that folder is absent).
"""
import json
import os
import shutil

import cv2
import numpy as np
import pytest

from conftest import SHARED
from epc import eval as cli
from epc.data import io
from protocol_cases import straight_poses

DATA = os.path.join(SHARED, "data")


def data_dir(name):
    path = os.path.join(DATA, name)
    if not os.path.isdir(path):
        pytest.skip(f"reference data {path} absent (shared data folder not mounted)")
    return path


def test_cli_depth_png_gt_disparity_predictions_cap(tmp_path):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    depth = np.zeros((6, 8))
    depth[1:5, 1:7] = 10.0
    depth[2, 2] = 60.0                 # counted at cap 80, left out at cap 50
    assert cv2.imwrite(str(tmp_path / "gt" / "a.png"), (depth * 256).astype(np.uint16))   # metres * 256
    disp = np.full((6, 8), 0.05)       # inverse depth: 1 / 20 m
    np.save(tmp_path / "pred" / "a.npy", disp)
    base = ["depth", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"), "--pred-kind", "disparity",
            "--no-garg-crop", "--json"]
    # Metric (no scaling), cap 50: 23 pixels of 10 m predicted at 20 m.
    assert cli.main(base + [str(tmp_path / "a.json"), "--cap", "50", "--no-median-scaling"]) == 0
    r = json.loads((tmp_path / "a.json").read_text())
    assert r["metrics"]["abs_rel"] == pytest.approx(1.0, rel=1e-12) and r["counts"]["pixels"] == 23
    assert cli.main(base + [str(tmp_path / "b.json"), "--no-median-scaling"]) == 0
    r = json.loads((tmp_path / "b.json").read_text())
    assert r["counts"]["pixels"] == 24 and r["metrics"]["abs_rel"] == pytest.approx((23 + 40 / 60) / 24, rel=1e-12)
    # Median scaling (the default) halves it: exact at 10 m.
    assert cli.main(base + [str(tmp_path / "c.json"), "--cap", "50"]) == 0
    r = json.loads((tmp_path / "c.json").read_text())
    assert r["metrics"]["abs_rel"] == pytest.approx(0, abs=1e-12) and r["metrics"]["scale"] == pytest.approx(0.5)


def test_cli_kitti_zero_flow_reference(tmp_path):
    d = data_dir("kitti2015_flow_pair")
    (tmp_path / "gt" / "flow_occ").mkdir(parents=True)
    (tmp_path / "pred").mkdir()
    shutil.copy(os.path.join(d, "flow_gt.png"), tmp_path / "gt" / "flow_occ" / "000000_10.png")
    np.save(tmp_path / "pred" / "000000_10.npy", np.zeros((2, 375, 1242), np.float32))   # channel-first
    out = tmp_path / "k.json"
    assert cli.main(["flow", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"), "--json", str(out)]) == 0
    m = json.loads(out.read_text())["metrics"]
    assert round(m["epe_all"], 4) == 51.0097 and round(100 * m["fl_all"], 2) == 96.50


def test_cli_sintel_and_middlebury_reference(tmp_path):
    sd = data_dir("sintel_alley_1")
    gt = tmp_path / "sintel"
    (gt / "flow" / "alley_1").mkdir(parents=True)
    (gt / "occlusions" / "alley_1").mkdir(parents=True)
    shutil.copy(os.path.join(sd, "flow", "frame_0002.flo"), gt / "flow" / "alley_1")
    shutil.copy(os.path.join(sd, "occlusions", "frame_0002.png"), gt / "occlusions" / "alley_1")
    (tmp_path / "zero" / "alley_1").mkdir(parents=True)
    np.save(tmp_path / "zero" / "alley_1" / "frame_0002.npy", np.zeros((436, 1024, 2), np.float32))
    out = tmp_path / "s.json"
    assert cli.main(["flow", "--benchmark", "sintel", "--gt", str(gt), "--pred", str(tmp_path / "zero"),
                     "--json", str(out)]) == 0
    m = json.loads(out.read_text())["metrics"]
    assert (round(m["epe_all"], 4), round(m["epe_noc"], 4), round(m["epe_occ"], 4)) == (2.9831, 2.9394, 4.9082)
    md = data_dir("middlebury_flow_rubberwhale")
    (tmp_path / "mb").mkdir()
    (tmp_path / "mzero").mkdir()
    shutil.copy(os.path.join(md, "flow10.flo"), tmp_path / "mb")
    np.save(tmp_path / "mzero" / "flow10.npy", np.zeros((388, 584, 2), np.float32))
    out = tmp_path / "m.json"
    assert cli.main(["flow", "--benchmark", "middlebury", "--gt", str(tmp_path / "mb"),
                     "--pred", str(tmp_path / "mzero"), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert round(r["metrics"]["epe_all"], 5) == 1.25604 and r["counts"]["n_all"] == 584 * 388 - 3622


def test_cli_sintel_pools_pixels_over_frames(tmp_path):
    gt = tmp_path / "gt"
    (gt / "flow" / "s").mkdir(parents=True)
    (gt / "occlusions" / "s").mkdir(parents=True)
    (tmp_path / "pred" / "s").mkdir(parents=True)
    # Frame a: |gt| = 5, 1, 10 with pixel 1 occluded; frame b: |gt| = 2 everywhere, nothing occluded.
    frames = {"a": ([[3.0, 4.0], [0.0, 1.0], [6.0, 8.0]], [0, 255, 0]), "b": ([[2.0, 0.0]] * 3, [0, 0, 0])}
    for name, (flow, occ) in frames.items():
        io.write_flo(str(gt / "flow" / "s" / f"{name}.flo"), np.array([flow], np.float32))
        assert cv2.imwrite(str(gt / "occlusions" / "s" / f"{name}.png"), np.array([occ], np.uint8))
        np.save(tmp_path / "pred" / "s" / f"{name}.npy", np.zeros((1, 3, 2), np.float32))
    out = tmp_path / "r.json"
    assert cli.main(["flow", "--benchmark", "sintel", "--gt", str(gt), "--pred", str(tmp_path / "pred"),
                     "--json", str(out)]) == 0
    m = json.loads(out.read_text())["metrics"]
    # Mean over every pixel of every frame (per-frame averaging would give (7.5 + 2) / 2 for noc).
    assert m["epe_all"] == pytest.approx((5 + 1 + 10 + 6) / 6, rel=1e-6)
    assert m["epe_noc"] == pytest.approx((5 + 10 + 6) / 5, rel=1e-6)
    assert m["epe_occ"] == pytest.approx(1.0, rel=1e-6)


def test_cli_odometry_means_over_sequences(tmp_path):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    n = 300
    for s in ("09", "10"):
        io.write_kitti_poses(str(tmp_path / "gt" / f"{s}.txt"), straight_poses(n, 1.0))
    io.write_kitti_poses(str(tmp_path / "pred" / "09.txt"), straight_poses(n, 1.0))
    io.write_kitti_poses(str(tmp_path / "pred" / "10.txt"), straight_poses(n, 1.1))
    out = tmp_path / "o.json"
    assert cli.main(["odometry", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"),
                     "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    segs = [0.1 * (L + 1) / L for L in (100, 200) for _ in range((n - L - 2) // 10 + 1)]
    assert r["per_sequence"]["10"]["t_err"] == pytest.approx(np.mean(segs) * 100, rel=1e-6)
    assert r["metrics"]["mean_t_err"] == pytest.approx(np.mean(segs) * 100 / 2, rel=1e-6)
    assert r["counts"]["segments"] == 2 * len(segs) and r["counts"]["snippets"] == 2 * (n - 4)


def test_cli_odometry_indexed_estimates(tmp_path):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    n = 40
    gt = straight_poses(n, 1.0)
    gt[:, 0, 3] = 0.01 * np.arange(n) ** 2                # a curved path
    io.write_kitti_poses(str(tmp_path / "gt" / "09.txt"), gt)
    est = gt[2:].copy()
    est[:, :3, 3] *= 2.0
    np.savetxt(tmp_path / "pred" / "09.txt", np.c_[np.arange(2, n), est[:, :3].reshape(-1, 12)])
    out = tmp_path / "o.json"
    assert cli.main(["odometry", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred"),
                     "--json", str(out)]) == 0
    r = json.loads(out.read_text())["per_sequence"]["09"]
    # The snippet ATE runs on the GT frames of the estimate (2..39): 34 snippets, exact up to scale.
    assert r["n_snippets"] == 34 and r["ate_mean"] == pytest.approx(0, abs=1e-9)


def test_sceneflow_devkit_demo_reference(tmp_path):
    d = data_dir("kitti2015_devkit_demo")
    gt, est = tmp_path / "gt", tmp_path / "est"
    for folder, src in (("disp_occ_0", "disp_gt"), ("disp_occ_1", "disp_gt"), ("flow_occ", "flow_gt")):
        (gt / folder).mkdir(parents=True, exist_ok=True)
        shutil.copy(os.path.join(d, src + ".png"), gt / folder / "000000_10.png")
    for folder, src in (("disp_0", "disp_est"), ("disp_1", "disp_est"), ("flow", "flow_est")):
        (est / folder).mkdir(parents=True, exist_ok=True)
        shutil.copy(os.path.join(d, src + ".png"), est / folder / "000000_10.png")
    out = tmp_path / "sf.json"
    assert cli.main(["sceneflow", "--gt", str(gt), "--pred", str(est), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    # docs/evaluation.md: D1 0.13623053 (invalid estimates as -1), Fl 0.20687890, n = 111326.
    assert round(r["metrics"]["d1_all"], 8) == 0.13623053 and round(r["metrics"]["d2_all"], 8) == 0.13623053
    assert round(r["metrics"]["fl_all"], 8) == 0.20687890
    assert r["counts"]["n_d1_all"] == 111326 and r["counts"]["n_fl_all"] == 111326
    assert 0.20687890 <= r["metrics"]["sf_all"] <= 0.13623053 + 0.20687890


def test_cli_sceneflow_invalid_estimates_read_as_minus_one(tmp_path):
    for folder in ("disp_occ_0", "disp_occ_1", "flow_occ"):
        (tmp_path / "gt" / folder).mkdir(parents=True)
    for folder in ("disp_0", "disp_1", "flow"):
        (tmp_path / "est" / folder).mkdir(parents=True)
    name = "000000_10.png"
    gt_disp = (np.array([[2.5, 2.5, 40.0]]) * 256).astype(np.uint16)   # value / 256 px
    for folder in ("disp_occ_0", "disp_occ_1"):
        assert cv2.imwrite(str(tmp_path / "gt" / folder / name), gt_disp)
    # Estimate: pixel 0 invalid (0 in the PNG), pixel 1 exact, pixel 2 off by 4 px (> 3 and > 5 % of 40): outlier.
    est = (np.array([[0.0, 2.5, 44.0]]) * 256).astype(np.uint16)
    for folder in ("disp_0", "disp_1"):
        assert cv2.imwrite(str(tmp_path / "est" / folder / name), est)
    flow = np.zeros((1, 3, 3), np.uint16)
    flow[..., 0], flow[..., 1:] = 1, 2 ** 15              # valid, zero flow
    assert cv2.imwrite(str(tmp_path / "gt" / "flow_occ" / name), flow)
    assert cv2.imwrite(str(tmp_path / "est" / "flow" / name), flow)
    out = tmp_path / "r.json"
    assert cli.main(["sceneflow", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "est"),
                     "--json", str(out)]) == 0
    m = json.loads(out.read_text())["metrics"]
    # Invalid estimate -> -1: |-1 - 2.5| = 3.5 > 3 (as 0 it would be 2.5, an inlier).
    assert m["d1_all"] == pytest.approx(2 / 3) and m["d2_all"] == pytest.approx(2 / 3) and m["fl_all"] == 0.0
    assert m["sf_all"] == pytest.approx(2 / 3)
