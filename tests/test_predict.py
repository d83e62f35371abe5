"""python -m epc.predict end to end on a tiny trained checkpoint: real frames of ../shared/data
(a KITTI pair as a 2-frame sequence, 4 Sintel frames), a single image, a synthetic MJPG video,
and the error cases (exit code 2, a message naming the problem, no traceback)."""
import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from conftest import SHARED
from test_train import tiny_config

from epc import prediction, predict
from epc.data import io
from epc.data.base import resize_image
from epc.geometry import invert_transform, pose_vec_to_mat
from epc.runs import load_run
from epc.training import train

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(SHARED, "data")
KITTI_PAIR = os.path.join(DATA, "kitti2015_flow_pair")
SINTEL = os.path.join(DATA, "sintel_alley_1", "clean")


def need(path):
    if not os.path.exists(path):
        pytest.skip(f"shared data absent: {path}")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    run = tmp_path_factory.mktemp("predict") / "run"
    train(tiny_config(steps=1), str(run), progress=False)
    return str(run)


def run_main(args):
    """predict.main in-process; returns the exit code (argparse's SystemExit turned into its code)."""
    try:
        return predict.main(["--no-progress", *map(str, args)])
    except SystemExit as stop:
        return stop.code


def run_cli(args):
    env = dict(os.environ, PYTHONPATH=ROOT, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "epc.predict", *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)


def check_outputs(out, stems, size):
    """Every expected file of the frames named stems (in order) at input size (H, W), and no other
    depth; returns the poses."""
    H, W = size
    n = len(stems)
    assert sorted(os.listdir(out / "depth")) == sorted(f"{t}{ext}" for t in stems for ext in (".npy", ".png"))
    for t in stems:
        depth = np.load(out / "depth" / f"{t}.npy")
        assert depth.shape == (H, W) and depth.dtype == np.float32 and np.isfinite(depth).all() and depth.min() > 0
        assert cv2.imread(str(out / "depth" / f"{t}.png")).shape == (H, W, 3)
    for name in stems[:-1]:
        flow = np.load(out / "flow" / f"{name}.npy")
        assert flow.shape == (H, W, 2) and flow.dtype == np.float32 and np.isfinite(flow).all()
        decoded, valid = io.read_kitti_flow_png(str(out / "flow" / f"{name}_kitti.png"))
        inside = (np.abs(flow) < 511).all(axis=2)
        assert decoded.shape == (H, W, 2) and valid[inside].all()
        assert np.abs(decoded - flow)[inside].max() <= 1 / 128 + 1e-5
        for picture in (f"flow/{name}.png", f"visibility/{name}.png", f"moving/{name}.png",
                        f"moving/{name}_mask.png"):
            assert cv2.imread(str(out / picture)).shape == (H, W, 3), picture
    for folder in ("flow", "visibility", "moving"):   # nothing for the last frame
        assert not (out / folder / f"{stems[-1]}.png").exists()
    rows = np.loadtxt(out / "trajectory.txt", ndmin=2)
    assert rows.shape == (n, 12) and np.isfinite(rows).all()
    np.testing.assert_allclose(rows[0], np.eye(4)[:3].ravel(), atol=1e-12)
    picture = cv2.imread(str(out / "trajectory.png"))
    assert picture is not None and picture.ndim == 3
    return io.read_kitti_poses(str(out / "trajectory.txt"))


def test_kitti_pair_as_a_two_frame_sequence(checkpoint, tmp_path, capsys):
    need(KITTI_PAIR)
    frames = tmp_path / "frames"
    frames.mkdir()
    for name in ("frame1.png", "frame2.png"):
        shutil.copy(os.path.join(KITTI_PAIR, name), frames / name)
    (frames / "notes.txt").write_text("not a frame")   # other files are ignored
    out = tmp_path / "out"
    assert run_main(["--checkpoint", checkpoint, "--input", frames, "--out", out]) == 0
    H, W = cv2.imread(str(frames / "frame1.png")).shape[:2]
    poses = check_outputs(out, ["frame1", "frame2"], (H, W))   # the outputs keep the input names
    printed = capsys.readouterr().out
    assert "2 frame(s)" in printed and "network size 32x64" in printed and str(out) in printed
    # The ends: frame 0 stands in for its missing previous frame, so P_1 = inv(T_{0->1}), the
    # "next" pose of MotionNet on the triplet (target 0, previous 0, next 1).
    config, nets = load_run(checkpoint)
    x = [torch.from_numpy(resize_image(io.read_image(str(frames / f)), 32, 64).transpose(2, 0, 1).copy())[None]
         for f in ("frame1.png", "frame2.png")]
    with torch.no_grad():
        T = pose_vec_to_mat(nets["motion"].eval()(torch.cat([x[0], x[0], x[1]], 1))[:, 1])
    np.testing.assert_allclose(poses[1], invert_transform(T)[0].double().numpy(), atol=1e-6)


def test_sintel_frames_with_size_and_intrinsics(checkpoint, tmp_path, capsys):
    need(SINTEL)
    out = tmp_path / "out"
    code = run_main(["--checkpoint", os.path.join(checkpoint, "checkpoint.pt"), "--input", SINTEL, "--out", out,
                     "--size", "64x128", "--intrinsics", "1120,1120,511.5,217.5", "--moving-threshold", "0.001"])
    assert code == 0
    stems = sorted(f[:-4] for f in os.listdir(SINTEL) if f.endswith(".png"))
    n = len(stems)
    assert n >= 4
    H, W = cv2.imread(os.path.join(SINTEL, "frame_0001.png")).shape[:2]
    check_outputs(out, stems, (H, W))
    printed = capsys.readouterr().out
    assert f"{n} frame(s) of {W}x{H}" in printed and "network size 64x128" in printed


def test_single_image_writes_depth_only(checkpoint, tmp_path, capsys):
    need(KITTI_PAIR)
    out = tmp_path / "out"
    image = os.path.join(KITTI_PAIR, "frame1.png")
    assert run_main(["--checkpoint", checkpoint, "--input", image, "--out", out, "--fov", "90"]) == 0
    assert sorted(os.listdir(out)) == ["depth", "meta.json"]
    assert sorted(os.listdir(out / "depth")) == ["frame1.npy", "frame1.png"]
    assert np.load(out / "depth" / "frame1.npy").shape == cv2.imread(image).shape[:2]
    assert "depth only" in capsys.readouterr().out


def write_frames(folder, names, H=32, W=64):
    """Random frames named `names` (with their extensions) in a new folder."""
    folder.mkdir()
    rng = np.random.default_rng(0)
    for name in names:
        cv2.imwrite(str(folder / name), rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    return folder


def write_video(path, n, H=60, W=100):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    assert writer.isOpened()
    yy, xx = np.mgrid[0:H, 0:W]
    for k in range(n):
        frame = np.stack([(xx * 2 + 6 * k) % 256, (yy * 4) % 256, ((xx + yy + 3 * k) * 3) % 256], 2)
        writer.write(frame.astype(np.uint8))
    writer.release()
    return path


def test_synthetic_video(checkpoint, tmp_path, capsys):
    H, W, n = 60, 100, 5   # not multiples of 8: the network input is resized, the outputs are not
    path = write_video(tmp_path / "clip.avi", n, H, W)
    out = tmp_path / "out"
    assert run_main(["--checkpoint", checkpoint, "--input", path, "--out", out]) == 0
    check_outputs(out, [f"{t:06d}" for t in range(n)], (H, W))
    captured = capsys.readouterr()
    assert "(video)" in captured.out and captured.err == ""   # --no-progress: nothing on stderr


def test_stride_and_max_frames_keep_the_original_frame_numbers(checkpoint, tmp_path, capsys):
    video = write_video(tmp_path / "clip.avi", 7)
    out = tmp_path / "video"
    assert run_main(["--checkpoint", checkpoint, "--input", video, "--out", out, "--stride", "2"]) == 0
    poses = check_outputs(out, ["000000", "000002", "000004", "000006"], (60, 100))
    assert len(poses) == 4 and "4 frame(s)" in capsys.readouterr().out
    out = tmp_path / "video_max"
    assert run_main(["--checkpoint", checkpoint, "--input", video, "--out", out, "--stride", "3",
                     "--max-frames", "2"]) == 0
    check_outputs(out, ["000000", "000003"], (60, 100))
    assert capsys.readouterr().err == ""   # stopped by --max-frames: no shortfall warning
    folder = write_frames(tmp_path / "frames", [f"img_{k:02d}.jpg" for k in range(6)])
    out = tmp_path / "folder"
    assert run_main(["--checkpoint", checkpoint, "--input", folder, "--out", out, "--stride", "2",
                     "--max-frames", "2"]) == 0
    check_outputs(out, ["img_00", "img_02"], (32, 64))


def test_a_video_shorter_than_its_header_warns_once(checkpoint, tmp_path, capsys, monkeypatch):
    real = cv2.VideoCapture

    class Promising:   # a container whose header counts 3 frames more than it holds
        def __init__(self, path):
            self.cap = real(path)

        def get(self, prop):
            return self.cap.get(prop) + (3 if prop == cv2.CAP_PROP_FRAME_COUNT else 0)

        def __getattr__(self, name):
            return getattr(self.cap, name)

    monkeypatch.setattr(prediction.cv2, "VideoCapture", Promising)
    video = write_video(tmp_path / "clip.avi", 4)
    assert run_main(["--checkpoint", checkpoint, "--input", video, "--out", tmp_path / "out"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert err == [f"epc.predict: warning: {video}: the video's header promises 7 frames, 4 decoded"]
    check_outputs(tmp_path / "out", [f"{t:06d}" for t in range(4)], (60, 100))


def test_ctrl_c_keeps_the_frames_done_and_their_trajectory(checkpoint, tmp_path, capsys, monkeypatch):
    folder = write_frames(tmp_path / "frames", [f"f{k}.png" for k in range(6)])
    parse, calls = prediction.parse_motion, []

    def interrupted_at_the_third_pair(*args):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt   # what Ctrl-C raises, here while frame f2 -> f3 is parsed
        return parse(*args)

    monkeypatch.setattr(prediction, "parse_motion", interrupted_at_the_third_pair)
    out = tmp_path / "out"
    assert run_main(["--checkpoint", checkpoint, "--input", folder, "--out", out]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"epc.predict: interrupted (Ctrl-C) after frame f3 (4 of 6); the outputs so far and "
                   f"trajectory.txt (4 poses) are in {out}"]
    assert sorted(os.listdir(out / "depth")) == [f"f{k}{e}" for k in range(4) for e in (".npy", ".png")]
    assert sorted(os.listdir(out / "flow")) == [f"f{k}{e}" for k in range(2) for e in (".npy", ".png", "_kitti.png")]
    rows = np.loadtxt(out / "trajectory.txt", ndmin=2)   # f3's pose came before the interrupted parse
    assert rows.shape == (4, 12) and np.isfinite(rows).all() and (out / "trajectory.png").is_file()


def test_the_progress_bar_into_a_log_and_with_no_progress(checkpoint, tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(12):
        cv2.imwrite(str(folder / f"{k:02d}.png"), np.full((32, 64, 3), 20 * k, np.uint8))
    args = ["--checkpoint", checkpoint, "--input", str(folder), "--out", str(tmp_path / "out")]
    assert predict.main(args) == 0
    lines = capsys.readouterr().err.splitlines()   # not a terminal: whole lines, the start and the end
    assert len(lines) == 2 and lines[0].startswith("epc.predict") and "12/12" in lines[1], lines
    assert predict.main(args + ["--no-progress"]) == 0
    assert capsys.readouterr().err == ""


def test_cli_errors_exit_2_without_traceback(checkpoint, tmp_path):
    need(KITTI_PAIR)
    image = os.path.join(KITTI_PAIR, "frame1.png")
    missing = tmp_path / "nowhere"
    result = run_cli(["--checkpoint", missing, "--input", image, "--out", tmp_path / "o1"])
    assert result.returncode == 2 and "no checkpoint" in result.stderr and str(missing) in result.stderr
    assert "Traceback" not in result.stderr
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG not really")
    result = run_cli(["--checkpoint", checkpoint, "--input", broken, "--out", tmp_path / "o2", "--no-progress"])
    assert result.returncode == 2 and str(broken) in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "o2").exists()   # nothing written for an unreadable input


@pytest.mark.parametrize("case", ["bad_size", "bad_size_text", "empty_folder", "missing_input", "not_a_video",
                                  "garbage_checkpoint", "incompatible_checkpoint", "bad_intrinsics", "mixed_sizes",
                                  "unreadable_frame", "same_stem", "bad_stride", "bad_max_frames"])
def test_error_cases(case, checkpoint, tmp_path, capsys):
    need(KITTI_PAIR)
    image = os.path.join(KITTI_PAIR, "frame1.png")
    ckpt, source, extra = checkpoint, image, []
    if case == "bad_size":
        extra, expected = ["--size", "30x64"], "multiples of 8"
    elif case == "bad_size_text":
        extra, expected = ["--size", "big"], "expected HxW"
    elif case == "empty_folder":
        source = tmp_path / "empty"
        source.mkdir()
        (source / "readme.txt").write_text("no frames here")
        expected = "no frames"
    elif case == "missing_input":
        source, expected = tmp_path / "missing.mp4", "no such file"
    elif case == "not_a_video":
        source = tmp_path / "notes.txt"
        source.write_text("hello")
        expected = "cannot be read as an image or opened as a video"
    elif case == "garbage_checkpoint":
        ckpt = tmp_path / "checkpoint.pt"
        ckpt.write_bytes(b"not a checkpoint")
        expected = "cannot be read as a checkpoint"
    elif case == "incompatible_checkpoint":
        state = torch.load(os.path.join(checkpoint, "checkpoint.pt"), map_location="cpu", weights_only=False)
        state["config"]["model"]["depth_width"] = 0.5
        ckpt = tmp_path / "other.pt"
        torch.save(state, ckpt)
        expected = "does not match"
    elif case == "bad_intrinsics":
        extra, expected = ["--intrinsics", "1,2,3"], "fx,fy,cx,cy"
    elif case == "mixed_sizes":
        source = tmp_path / "mixed"
        source.mkdir()
        shutil.copy(image, source / "a.png")
        cv2.imwrite(str(source / "b.png"), np.zeros((40, 80, 3), np.uint8))
        shutil.copy(image, source / "c.png")
        expected = "b.png: frame is 80x40 (WxH), the first frame"
    elif case == "unreadable_frame":   # the last frame of the folder: found before any frame is run
        source = tmp_path / "broken"
        source.mkdir()
        for name in ("a.png", "b.png"):
            shutil.copy(image, source / name)
        (source / "c.png").write_bytes(b"\x89PNG cut short")
        expected = "c.png"
    elif case == "same_stem":
        source = tmp_path / "stems"
        source.mkdir()
        shutil.copy(image, source / "a.png")
        cv2.imwrite(str(source / "a.jpg"), cv2.imread(image))
        expected = "has the name 'a' of a.jpg too"
    elif case == "bad_stride":
        extra, expected = ["--stride", "0"], "--stride: must be an integer >= 1"
    elif case == "bad_max_frames":
        extra, expected = ["--max-frames", "0"], "--max-frames: must be an integer >= 1"
    code = run_main(["--checkpoint", ckpt, "--input", source, "--out", tmp_path / "out", *extra])
    err = capsys.readouterr().err
    assert code == 2 and expected in err, err
    if case in ("empty_folder", "missing_input", "not_a_video", "mixed_sizes", "unreadable_frame", "same_stem"):
        assert str(source) in err
        assert not (tmp_path / "out").exists()   # stopped before any frame was run or written
    if case in ("garbage_checkpoint", "incompatible_checkpoint"):
        assert str(ckpt) in err


def test_the_moving_mask_is_the_norm_of_m_d_over_the_threshold(checkpoint, tmp_path, monkeypatch):
    # The HMP replaced by a known parse: ||M_d|| = 5 on the left half, 1 on the right, and S = 0.9
    # everywhere. ||M_d|| > 3 marks the left half only (S > 0.5 would mark everything).
    from epc.hmp import ParsedMotion

    def known_parse(depth_t, *args):
        B, _, h, w = depth_t.shape
        dynamic = torch.zeros(B, 3, h, w)
        dynamic[:, 0, :, : w // 2], dynamic[:, 0, :, w // 2:] = 5.0, 1.0
        ones = torch.ones(B, 1, h, w)
        return ParsedMotion(ones, 0.9 * ones, dynamic, dynamic, torch.zeros(B, 2, h, w), ones, ones)

    from epc import hmp

    monkeypatch.setattr(prediction, "parse_motion", known_parse)   # V and S
    monkeypatch.setattr(hmp, "parse_motion", known_parse)          # the mask's rule
    frames = write_frames(tmp_path / "frames", ["0.png", "1.png"])
    out = tmp_path / "out"
    assert run_main(["--checkpoint", checkpoint, "--input", frames, "--out", out, "--moving-threshold", "3"]) == 0
    image = cv2.imread(str(frames / "0.png"))
    tinted = (cv2.imread(str(out / "moving" / "0_mask.png")) != image).any(2)
    assert tinted[:, :32].all() and not tinted[:, 32:].any()
    assert np.array_equal(np.load(out / "moving" / "0_mask.npy"), tinted)
    assert (cv2.imread(str(out / "moving" / "0.png")) != image).any(2).all()   # S itself everywhere
