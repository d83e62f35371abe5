"""Training on one's own footage: a real clip (MPI-Sintel frames written as an MJPG video) and a
folder of frames train from the command line and from Python, the held-out part is the last
frames and is never trained on, and its view-synthesis errors reach eval.json."""
import glob
import json
import math
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

import epc_ops.reference
from epc import config as cfg
from epc.data.footage import footage_snippets
from epc.training import train

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FRAMES = sorted(glob.glob(os.path.join(ROOT, "..", "shared", "data", "sintel_alley_1", "clean", "*.png")))
# A 10-frame clip of the 4 real frames played forward, back and forward: 1 2 3 4 3 2 1 2 3 4.
ORDER = [0, 1, 2, 3, 2, 1, 0, 1, 2, 3]
TINY = ["data.height=32", "data.width=64", "data.batch_size=2", "model.depth_width=0.0625",
        "model.motion_width=0.125", "model.flow_width=0.125", "threads=1", "checkpoint_every=100",
        "image_every=100", "data.held_out_fraction=0.3"]

pytestmark = pytest.mark.skipif(len(FRAMES) < 4, reason="../shared/data/sintel_alley_1 is absent")


def write_clip(path):
    h, w = cv2.imread(FRAMES[0]).shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
    for k in ORDER:
        writer.write(cv2.imread(FRAMES[k]))
    writer.release()
    return str(path)


def write_frames(folder):
    folder.mkdir()
    for n, k in enumerate(ORDER):
        cv2.imwrite(str(folder / f"{n:03d}.png"), cv2.imread(FRAMES[k]))
    return str(folder)


def check_eval(path, stages):
    saved = json.loads(open(path).read())
    assert list(saved["stages"]) == stages
    for numbers in [saved["photometric"]] + [saved["stages"][s]["photometric"] for s in stages]:
        assert set(numbers) == {"rigid", "flow"}
        assert all(math.isfinite(v) and 0 < v < 1 for v in numbers.values()), numbers
    identity = saved["baselines"]["photometric"]["identity"]
    assert math.isfinite(identity) and 0 < identity < 1
    return saved


def test_trains_on_a_real_video_from_the_command_line(tmp_path):
    clip = write_clip(tmp_path / "clip.avi")
    env = dict(os.environ, PYTHONPATH=ROOT, OMP_NUM_THREADS="1")
    sets = [a for s in ["data.source=video"] + TINY for a in ("--set", s)]
    run = subprocess.run([sys.executable, "-m", "epc.train", "--no-progress", "--data-root", clip, "--out",
                          str(tmp_path / "run"), "--steps-scale", "0.001", *sets], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    # 1024 x 436 frames at 64 x 32: the aspect ratio changes, and the user is told.
    assert "aspect" in run.stderr and "1024x436" in run.stderr
    saved = check_eval(tmp_path / "run" / "eval.json", [s.name for s in cfg.preset("default").stages])
    assert "Held-out view synthesis" in run.stdout
    assert saved["protocol"]["identity"].startswith("the source unwarped")
    events = os.listdir(tmp_path / "run" / "tensorboard")
    assert events and (tmp_path / "run" / "checkpoint.pt").exists()


def test_the_held_out_frames_are_the_last_ones_and_never_trained_on(tmp_path):
    folder = write_frames(tmp_path / "frames")
    with pytest.warns(UserWarning, match="aspect"):
        train_set, held_out = footage_snippets(folder, "frames", 32, 64, held_out_fraction=0.3)
    names = lambda subset: [subset.dataset.names[i] for i in subset.indices]  # noqa: E731
    # 10 frames, 30% held out = frames 7, 8, 9: one held-out snippet (target 8); training targets 1..5
    # (the last, 5, uses frame 6 as its source).
    assert names(train_set) == [f"{n:03d}.png" for n in range(1, 6)]
    assert names(held_out) == ["008.png"]
    # Fewer than 3 frames left to train on is refused, naming the folder.
    with pytest.raises(ValueError, match="frames cannot give"), pytest.warns(UserWarning, match="aspect"):
        footage_snippets(folder, "frames", 32, 64, held_out_fraction=0.8)


def tiny_config(root, source, steps=2):
    c = cfg.preset("default")
    for s in TINY + [f"data.source={source}", f"data.root={root}"]:
        cfg.apply_override(c, s)
    c.stages = c.stages[:2]
    for s in c.stages:
        s.steps = steps
    return c


def test_a_folder_of_frame_folders_trains_from_python(tmp_path):
    # Two "videos" as two folders of frames; intrinsics given at the stored size.
    root = tmp_path / "footage"
    root.mkdir()
    write_frames(root / "a"), write_frames(root / "b")
    c = tiny_config(str(root), "frames")
    c.data.intrinsics = [1120.0, 1120.0, 511.5, 217.5]
    with pytest.warns(UserWarning, match="aspect"):
        result = train(c, str(tmp_path / "run"), progress=False)
    saved = check_eval(tmp_path / "run" / "eval.json", ["1_depth_motion", "2_flow"])
    assert result["photometric"] == saved["photometric"]
    # The baseline, recomputed with the pure-PyTorch reference: the two held-out snippets (one per
    # folder, both of frames 7, 8, 9), the target against each unwarped source, mean over pixels.
    with pytest.warns(UserWarning, match="aspect"):
        _, held_out = footage_snippets(str(root), "frames", 32, 64, held_out_fraction=0.3)
    costs = []
    for k in range(len(held_out)):
        item = held_out[k]
        for s in item["sources"]:
            cost = epc_ops.reference.structural_cost(item["target"][None].double(), s[None].double())
            costs.append(float(cost.mean()))
    assert len(costs) == 4
    assert saved["baselines"]["photometric"]["identity"] == pytest.approx(np.mean(costs), rel=1e-5)


@pytest.mark.parametrize("setting, message", [
    ("data.source=video", "needs --data-root"),
    ("data.root=/nonexistent.mp4", "no such file or folder"),
    ("data.fov_deg=180", "fov_deg must be in"),
    ("data.intrinsics=[1,2,3]", "intrinsics must be 4 finite numbers"),
    ("data.held_out_fraction=1", "held_out_fraction must be in"),
])
def test_bad_footage_settings_are_refused(setting, message, tmp_path):
    c = cfg.preset("default")
    c.data.source, c.data.root = "video", write_clip(tmp_path / "clip.avi")
    if setting == "data.source=video":
        c.data.root = None
    cfg.apply_override(c, setting)
    with pytest.raises(ValueError, match=message):
        cfg.validate(c)
