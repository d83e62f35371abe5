"""`python -m epc.eval` as a translation of its options into the protocols' keyword calls: a stereo
run's metric depth, the synthetic task's options, the programs' names, and the protocol functions
called directly."""
import importlib
import json
import os

import numpy as np
import pytest
import torch

from epc import config as cfg
from epc import eval as cli
from epc.protocols import benchmarks
from epc.protocols.files import EvalInputError
from epc.runs import build_networks, save_checkpoint
from kitti_cases import fake_kitti_raw, split_of
from test_train import tiny_config


def untrained_run(path, stereo):
    """A run directory holding the untrained networks of the tiny configuration (stereo: data.stereo)."""
    config = cfg.with_stereo(tiny_config()) if stereo else tiny_config()
    torch.manual_seed(0)
    nets = build_networks(config)
    os.makedirs(path)
    save_checkpoint(os.path.join(path, "checkpoint.pt"),
                    {"config": cfg.to_dict(config), "networks": {k: v.state_dict() for k, v in nets.items()}})
    return str(path)


@pytest.fixture(scope="module")
def kitti_raw(tmp_path_factory):
    """(KITTI raw root with 3 frames of one drive and their Velodyne scans, a split of 2 of them)."""
    base = tmp_path_factory.mktemp("raw")
    root = fake_kitti_raw(base / "raw")
    split = split_of(base / "split.txt", (0, 2))
    return root, split, str(base / "gt_cache")


def depth_of_run(kitti_raw, run, tmp_path, capsys, *flags):
    root, split, cache = kitti_raw
    out = tmp_path / "depth.json"
    code = cli.main(["depth", "--checkpoint", run, "--data-root", root, "--split-file", split, "--gt-cache", cache,
                     "--json", str(out), *flags])
    assert code == 0, capsys.readouterr().err
    capsys.readouterr()
    return json.loads(out.read_text())


def test_a_stereo_run_scores_metric_depth_unless_asked_for_median_scaling(kitti_raw, tmp_path, capsys):
    run = untrained_run(tmp_path / "stereo", stereo=True)
    metric = depth_of_run(kitti_raw, run, tmp_path, capsys)
    assert metric["protocol"]["median_scaling"] is False
    assert "stereo" in metric["protocol"]["run_depth"] and "--median-scaling" in metric["protocol"]["run_depth"]
    assert depth_of_run(kitti_raw, run, tmp_path, capsys, "--no-median-scaling")["metrics"] == metric["metrics"]
    scaled = depth_of_run(kitti_raw, run, tmp_path, capsys, "--median-scaling")
    assert scaled["protocol"]["median_scaling"] is True and scaled["counts"] == metric["counts"]
    assert scaled["metrics"]["abs_rel"] != metric["metrics"]["abs_rel"]


def test_a_mono_run_keeps_median_scaling_by_default(kitti_raw, tmp_path, capsys):
    run = untrained_run(tmp_path / "mono", stereo=False)
    scaled = depth_of_run(kitti_raw, run, tmp_path, capsys)
    assert scaled["protocol"]["median_scaling"] is True and "run_depth" not in scaled["protocol"]
    assert depth_of_run(kitti_raw, run, tmp_path, capsys, "--median-scaling")["metrics"] == scaled["metrics"]
    metric = depth_of_run(kitti_raw, run, tmp_path, capsys, "--no-median-scaling")
    assert metric["protocol"]["median_scaling"] is False
    assert metric["metrics"]["abs_rel"] != scaled["metrics"]["abs_rel"]


def test_the_command_line_leaves_its_arguments_as_parsed(kitti_raw, tmp_path, capsys, monkeypatch):
    # A run's depth is depth whatever --pred-kind says; the protocol says so without rewriting the options.
    parser, parsed = cli.build_parser(), []
    parse = parser.parse_args

    def keep(argv):
        args = parse(argv)
        parsed.append((args, dict(vars(args))))
        return args
    monkeypatch.setattr(parser, "parse_args", keep)
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    r = depth_of_run(kitti_raw, untrained_run(tmp_path / "mono", stereo=False), tmp_path, capsys,
                     "--pred-kind", "disparity")
    (args, as_parsed), = parsed
    assert vars(args) == as_parsed and args.pred_kind == "disparity" and r["protocol"]["pred_kind"] == "depth"


def depth_files(tmp_path):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    rng = np.random.default_rng(1)
    np.save(tmp_path / "gt" / "a.npy", np.where(rng.random((40, 60)) < 0.5, rng.uniform(1, 90, (40, 60)), 0.0))
    np.save(tmp_path / "pred" / "a.npy", rng.uniform(1, 40, (20, 30)))
    return str(tmp_path / "gt"), str(tmp_path / "pred")


def test_prediction_files_are_median_scaled_unless_told_not_to(tmp_path, capsys):
    gt, pred = depth_files(tmp_path)
    out = tmp_path / "r.json"
    for flags, scaled in (((), True), (("--median-scaling",), True), (("--no-median-scaling",), False)):
        assert cli.main(["depth", "--gt", gt, "--pred", pred, "--json", str(out), *flags]) == 0
        assert json.loads(out.read_text())["protocol"]["median_scaling"] is scaled
    capsys.readouterr()


def test_a_protocol_called_directly_gives_the_command_lines_result(tmp_path, capsys):
    gt, pred = depth_files(tmp_path)
    out = tmp_path / "r.json"
    assert cli.main(["depth", "--gt", gt, "--pred", pred, "--cap", "50", "--no-garg-crop", "--no-median-scaling",
                     "--pred-kind", "disparity", "--resize", "disparity", "--json", str(out)]) == 0
    capsys.readouterr()
    direct = benchmarks.score_depth(gt, pred, cap=50.0, garg_crop=False, median_scaling=False,
                                    pred_kind="disparity", resize="disparity")
    assert direct == json.loads(out.read_text())
    assert benchmarks.TASKS["depth"] is benchmarks.score_depth


def test_the_protocols_take_their_options_by_keyword_and_one_source(tmp_path):
    gt, pred = depth_files(tmp_path)
    with pytest.raises(TypeError):
        benchmarks.score_depth(gt, pred, None, "disparity")
    with pytest.raises(ValueError, match="give pred .* one of them"):
        benchmarks.score_depth(gt)
    with pytest.raises(ValueError, match="not both"):
        benchmarks.score_flow(gt, pred, nets=object())
    with pytest.raises(EvalInputError, match="not available yet"):
        benchmarks.score_flow(gt, nets=object(), benchmark="middlebury")


def test_synthetic_takes_a_run_and_no_ground_truth_folders(capsys):
    with pytest.raises(SystemExit):
        cli.main(["synthetic", "--help"])
    help_text = capsys.readouterr().out
    assert "--checkpoint RUN_DIR" in help_text and "run directory" in help_text and "unused" not in help_text
    assert "--gt" not in help_text and "--pred" not in help_text
    with pytest.raises(SystemExit):
        cli.main(["synthetic"])
    assert "required: --checkpoint" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["synthetic", "--checkpoint", "run", "--gt", "folder"])
    assert "unrecognized arguments: --gt" in capsys.readouterr().err


@pytest.mark.parametrize("module", ["epc.eval", "epc.bench", "epc.export", "epc.train", "epc.predict",
                                    "epc_ops.bench"])
def test_every_command_line_is_named_as_it_is_run(module, capsys):
    with pytest.raises(SystemExit):
        importlib.import_module(module).main(["--help"])
    assert capsys.readouterr().out.startswith(f"usage: python -m {module} ")


def test_the_eval_tasks_are_named_with_their_program(capsys):
    with pytest.raises(SystemExit):
        cli.main(["flow", "--help"])
    assert capsys.readouterr().out.startswith("usage: python -m epc.eval flow ")
