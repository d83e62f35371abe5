"""Every command example of the README runs: each `python -m epc.*` line of its code blocks is run
in-process in a folder holding what its placeholders name (a tiny trained run as runs/default, a
frame, a folder of frames, a video, pose files, depth files), with the synthetic world and the
networks made tiny and every stage a few steps long. The examples that need a dataset this
machine lacks (KITTI raw, KITTI 2015 training, Sintel's training folder, Make3D) are skipped by
name."""
import importlib
import os
import re
import shlex
import shutil

import cv2
import numpy as np
import pytest

from conftest import SHARED
from test_train import tiny_config

from epc.training import train

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(SHARED, "data")
# Placeholders that name datasets not on this machine.
ABSENT_DATASETS = {"/data/kitti_raw": "KITTI raw", "KITTI/training": "KITTI 2015 training",
                   "Sintel/training": "Sintel training", "MAKE3D_ROOT": "Make3D", "runs/kitti-": "a KITTI run",
                   "--preset kitti": "KITTI raw"}
MAX_STEPS = 3         # every --set stages.*.steps=N runs at most this many
STEPS_SCALE = "0.0005"  # every stage of the tiny runs: a step or two


def readme_commands():
    """The README's example command lines (indented code blocks), continuation lines joined, the
    trailing comments dropped."""
    with open(os.path.join(ROOT, "README.md")) as f:
        lines = f.read().splitlines()
    commands, k = [], 0
    while k < len(lines):
        line = lines[k]
        if re.match(r"^ {4}python -m epc\.", line):
            text = line.strip()
            while text.endswith("\\"):
                k += 1
                text = text[:-1] + " " + lines[k].strip()
            commands.append(re.sub(r"\s+#.*$", "", text))
        k += 1
    return commands


COMMANDS = readme_commands()


def runnable(command):
    """argv of a command: options in [brackets] kept, the first of a|b alternatives, steps capped."""
    text = re.sub(r"\[(--[^\]]*)\]", r"\1", command)   # [--option value]: kept; a list value [1,2] stays
    argv = []
    for word in shlex.split(text):
        word = word.split("|")[0]
        step = re.match(r"^(stages\.[^=]+\.steps)=(\d+)$", word)
        argv.append(f"{step.group(1)}={min(int(step.group(2)), MAX_STEPS)}" if step else word)
    return argv


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(a tiny finished run, a partial configuration that makes any synthetic run tiny)."""
    root = tmp_path_factory.mktemp("readme")
    c = tiny_config(steps=1)
    c.curve_every = None
    c.data.cache_dir = str(root / "cache")
    train(c, str(root / "run"), progress=False)
    partial = {"data": {k: getattr(c.data, k) for k in ("height", "width", "batch_size", "train_sequences",
                                                         "test_sequences", "validation_sequences",
                                                         "frames_per_sequence", "cache_dir")},
               "model": {k: getattr(c.model, k) for k in ("depth_width", "motion_width", "flow_width")},
               "threads": 1, "curve_every": None}
    return root / "run", partial


def lay_out(folder, tiny, with_run):
    """What the placeholders of the examples name, in folder (runs/default, the tiny run, where the
    command reads a run rather than writing one)."""
    run, partial = tiny
    if with_run:
        shutil.copytree(run, folder / "runs" / "default")
    import yaml
    for name in ("run.yaml", "tiny.yaml"):
        (folder / name).write_text(yaml.safe_dump(partial))
    shutil.copy(os.path.join(DATA, "kitti2015_flow_pair", "frame1.png"), folder / "frame.png")
    # A drive of 8 frames, 128 x 64: a KITTI frame panning 2 px a frame, as a folder and as a video.
    drive = [np.roll(cv2.resize(cv2.imread(str(folder / "frame.png")), (128, 64)), 2 * k, axis=1) for k in range(8)]
    (folder / "my_drive").mkdir()
    writer = cv2.VideoWriter(str(folder / "drive.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (128, 64))
    for k, frame in enumerate(drive):
        cv2.imwrite(str(folder / "my_drive" / f"{k:04d}.png"), frame)
        writer.write(frame)
    writer.release()
    for name in ("poses", "my_poses"):
        (folder / name).mkdir()
        shutil.copy(os.path.join(DATA, "kitti_odometry_poses", "gt_poses", "00.txt"), folder / name / "00.txt")
    rng = np.random.default_rng(0)
    gt = rng.uniform(2, 60, (2, 40, 120)).astype(np.float32)
    np.savez(folder / "gt_depths.npz", data=gt)
    np.save(folder / "pred_depths.npy", gt * rng.uniform(0.5, 1.5))


def with_tiny_settings(argv):
    """A training command made tiny: the tiny configuration laid over its preset (through its own
    --config where it has one), a few steps a stage; a resumed run keeps its own."""
    module = argv[2]
    if module != "epc.train" or "--resume" in argv:
        return argv
    argv = list(argv)
    if "--steps-scale" in argv:
        argv[argv.index("--steps-scale") + 1] = STEPS_SCALE
    else:
        argv += ["--steps-scale", STEPS_SCALE]
    if "--config" not in argv:
        argv += ["--config", "tiny.yaml"]
    return argv + ["--no-progress"]


@pytest.mark.parametrize("command", COMMANDS)
def test_the_readme_command_runs(command, tiny, tmp_path, monkeypatch):
    absent = [name for key, name in ABSENT_DATASETS.items() if key in command]
    if absent:
        pytest.skip(f"needs {absent[0]}, not on this machine")
    argv = with_tiny_settings(runnable(command))
    lay_out(tmp_path, tiny, with_run=argv[2] != "epc.train" or "--resume" in argv)
    monkeypatch.chdir(tmp_path)
    if "data.source=" in command:   # own footage: the video or frames laid out here, at the tiny size
        argv = [re.sub(r"^data\.(height|width)=\d+$", lambda m: f"data.{m.group(1)}=__", a) for a in argv]
        argv = [a.replace("data.height=__", "data.height=32").replace("data.width=__", "data.width=64")
                for a in argv] + ["--set", "data.height=32", "--set", "data.width=64"]
    try:
        code = importlib.import_module(argv[2]).main(argv[3:])
    except SystemExit as stop:   # argparse's refusals
        code = stop.code
    assert code == 0, f"{command}: exit code {code}"


def test_the_readme_has_examples_of_every_command_line():
    assert {runnable(c)[2] for c in COMMANDS} >= {"epc.train", "epc.eval", "epc.predict", "epc.export"}
    assert len(COMMANDS) >= 30
