"""The end of a KITTI run: its depth on the Eigen test split when data.root holds the split's frames
(eval.json and the table, median-scaled for a mono run, metric for a stereo one), else one line
saying why no evaluation ran and how to run it later, and the run still succeeds. A fake KITTI raw
root (real calibration from ../shared/data, textured frames, random Velodyne points) stands in for
the data; a small split file stands in for the shipped 697-frame Eigen list."""
import json
import os

import numpy as np
import pytest

from epc import config as cfg
from epc import training
from epc.protocols import checkpoint as ckpt
from epc.runs import build_networks
from kitti_cases import fake_kitti_raw
from test_data_loaders import DATE, DRIVE
from test_train import tiny_config

DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def kitti_raw(root, frames=5, velodyne=True):
    """A KITTI raw root of one drive (not an Eigen test drive): camera 2 frames and their scans."""
    return fake_kitti_raw(root, frames, velodyne)


def kitti_config(root, stereo=False, steps=1):
    c = tiny_config(steps=steps)
    c.data.source, c.data.root = "kitti", root
    return cfg.with_stereo(c) if stereo else c


@pytest.fixture
def small_split(tmp_path, monkeypatch):
    """The Eigen test list, as score_depth reads it, made two frames of the fake drive."""
    split = tmp_path / "test_files.txt"
    split.write_text("".join(f"{DATE}/{DRIVE}/image_02/data/{n:010d}.png\n" for n in (1, 3)))
    asked = []
    monkeypatch.setattr(ckpt, "split_path", lambda *name: asked.append(name) or str(split))
    return asked


@pytest.mark.parametrize("stereo", [False, True])
def test_the_depth_is_scored_when_the_split_is_there(stereo, small_split, tmp_path, capsys):
    config = kitti_config(kitti_raw(tmp_path / "raw"), stereo)
    out = tmp_path / "run"
    out.mkdir()
    result = training.evaluate_kitti_depth(config, build_networks(config), str(out), str(tmp_path / "gt_cache"))
    assert small_split == [("eigen", "test_files.txt")]   # the shipped list, nothing else
    saved = json.loads((out / "eval.json").read_text())
    assert saved == result and set(saved) == {"depth", "benchmark", "protocol", "counts"}
    assert all(np.isfinite(saved["depth"][k]) for k in DEPTH_KEYS)
    assert saved["counts"]["images"] == 2 and saved["benchmark"] == "kitti_eigen"
    # As `epc.eval depth --checkpoint` scores it: a stereo run's depth is metric.
    assert saved["protocol"]["median_scaling"] is (not stereo)
    assert ("run_depth" in saved["protocol"]) is stereo
    assert "32x64" in saved["protocol"]["predictions"]
    printed = capsys.readouterr().out
    assert "abs_rel" in printed and "median_scaling" in printed
    assert len(list((tmp_path / "gt_cache").glob("*.npz"))) == 2


@pytest.mark.parametrize("missing", ["frames", "velodyne"])
def test_a_missing_split_says_so_in_one_line(missing, tmp_path, capsys):
    # The shipped Eigen list names frames of the 28 test drives, which this root lacks; or a split
    # whose frames are there but not their scans.
    root = kitti_raw(tmp_path / "raw", velodyne=False)
    out = tmp_path / "run"
    out.mkdir()
    config = kitti_config(root)
    if missing == "velodyne":
        split = tmp_path / "split.txt"
        split.write_text(f"{DATE}/{DRIVE}/image_02/data/0000000001.png\n")
        expected = os.path.join(root, DATE, DRIVE, "velodyne_points", "data", "0000000001.bin")
        with pytest.MonkeyPatch.context() as m:
            m.setattr(ckpt, "split_path", lambda *name: str(split))
            result = training.evaluate_kitti_depth(config, build_networks(config), str(out), None)
    else:
        first = open(ckpt.split_path("eigen", "test_files.txt")).readline().strip()
        expected = os.path.join(root, first)
        result = training.evaluate_kitti_depth(config, build_networks(config), str(out), None)
    assert result is None and not (out / "eval.json").exists()
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("epc.train: no depth evaluation ran: ") and expected in lines[0]
    assert f"python -m epc.eval depth --checkpoint {out} --data-root KITTI_RAW" in lines[0]


@pytest.mark.parametrize("split_there", [True, False])
def test_a_kitti_run_ends_with_its_depth_or_the_line(split_there, tmp_path, monkeypatch, capsys):
    root = kitti_raw(tmp_path / "raw")
    if split_there:
        split = tmp_path / "test_files.txt"
        split.write_text(f"{DATE}/{DRIVE}/image_02/data/0000000002.png\n")
        monkeypatch.setattr(ckpt, "split_path", lambda *name: str(split))
    monkeypatch.setattr(training, "KITTI_DEPTH_GT_CACHE", str(tmp_path / "gt_cache"))
    out = tmp_path / "run"
    result = training.train(kitti_config(root), str(out), progress=False)
    printed = capsys.readouterr().out
    assert (out / "checkpoint.pt").exists()
    if split_there:
        assert json.loads((out / "eval.json").read_text()) == result
        assert result["counts"]["images"] == 1 and "abs_rel" in printed
        assert len(list((tmp_path / "gt_cache").glob("*.npz"))) == 1
    else:   # the results the checkpoint keeps: a KITTI run has no held-out set to evaluate its stages on
        assert result == {"stages": {}, "curve": []} and not (out / "eval.json").exists()
        assert printed.count("no depth evaluation ran") == 1
