"""python -m epc.train as a user drives it: --resume honours what a continuation can change (a
stage made longer trains its extra steps) and refuses, by name, every flag and key it cannot;
--config is laid over --preset; an existing run directory is refused unless --resume or
--overwrite; YAML's 1e-3 is a number."""
import json
import os
import shutil

import pytest
import torch

from test_train import tiny_config, write_config

from epc import config as cfg
from epc import train as train_cli


def run_main(args):
    """epc.train.main in-process; the exit code (argparse's SystemExit turned into its code)."""
    try:
        return train_cli.main(["--no-progress", *map(str, args)])
    except SystemExit as stop:
        return stop.code


def two_stage_config(steps=2):
    c = tiny_config(steps=steps)
    c.stages = c.stages[:2]
    c.curve_every = None
    return c


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    path = write_config(root / "tiny.json", two_stage_config())
    assert run_main(["--config", path, "--out", root / "run"]) == 0
    return root


def networks(run):
    return torch.load(os.path.join(run, "checkpoint.pt"), weights_only=False)["networks"]


def test_a_finished_stage_made_longer_trains_its_extra_steps(finished_run, tmp_path, capsys):
    # The continuation of the finished 2-step stage 2_flow to 4 steps ends where a run configured
    # with 4 steps from the start ends.
    longer = two_stage_config()
    longer.stages[1].steps = 4
    assert run_main(["--config", write_config(tmp_path / "longer.json", longer), "--out", tmp_path / "ref"]) == 0
    run = tmp_path / "continued"
    shutil.copytree(finished_run / "run", run)
    assert run_main(["--resume", run, "--set", "stages.2_flow.steps=4"]) == 0
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    assert state["stage_index"] == 2 and cfg.from_dict(state["config"]).stages[1].steps == 4
    reference = networks(tmp_path / "ref")
    for net, weights in networks(run).items():
        for key, value in weights.items():
            torch.testing.assert_close(value, reference[net][key], rtol=1e-5, atol=1e-6)
    assert json.load(open(run / "eval.json"))["stages"]["2_flow"]   # the stage's evaluation at its new end


@pytest.mark.parametrize("flags, named", [
    (["--preset", "synthetic-long"], "--preset"),
    (["--config", "x.yaml"], "--config"),
    (["--stereo"], "--stereo"),
    (["--split-file", "x.txt"], "--split-file"),
    (["--steps-scale", "2"], "--steps-scale"),
    (["--overwrite"], "--overwrite"),
    (["--out", "elsewhere"], "--out"),
])
def test_resume_refuses_each_flag_it_cannot_honour(finished_run, flags, named, capsys):
    assert run_main(["--resume", finished_run / "run", *flags]) == 2
    assert named in capsys.readouterr().err


@pytest.mark.parametrize("setting, named", [
    ("stages.0.lr=0.001", "stages.0.lr"),
    ("seed=3", "seed"),
    ("data.height=64", "data.height"),
    ("stages.0.steps=5", "stages.0.steps"),    # finished before the stage just finished
    ("stages.1.steps=1", "stages.1.steps"),    # the stage just finished, shorter
])
def test_resume_refuses_each_key_it_cannot_honour(finished_run, setting, named, capsys):
    assert run_main(["--resume", finished_run / "run", "--set", setting]) == 2
    assert f"{named}: checkpoint" in capsys.readouterr().err


def test_resume_of_exported_weights_is_refused_with_the_reason(finished_run, tmp_path, capsys):
    from epc import export
    assert export.main([str(finished_run / "run"), "--out", str(tmp_path / "exported")]) == 0
    assert run_main(["--resume", tmp_path / "exported"]) == 2
    assert "no optimizer state" in capsys.readouterr().err


def test_an_existing_run_directory_needs_resume_or_overwrite(finished_run, tmp_path, capsys):
    path = write_config(tmp_path / "tiny.json", two_stage_config(steps=1))
    assert run_main(["--config", path, "--out", finished_run / "run"]) == 2
    err = capsys.readouterr().err
    assert "--resume" in err and "--overwrite" in err
    out = tmp_path / "run"
    assert run_main(["--config", path, "--out", out]) == 0
    events = os.listdir(out / "tensorboard")
    assert run_main(["--config", path, "--out", out, "--overwrite"]) == 0
    assert len(os.listdir(out / "tensorboard")) == len(events)   # new events, not appended to the old ones
    assert cfg.from_dict(torch.load(out / "checkpoint.pt", weights_only=False)["config"]).stages[0].steps == 1


def test_config_is_laid_over_the_preset(tmp_path):
    path = tmp_path / "tweaks.yaml"
    path.write_text("data:\n  batch_size: 2\nstages:\n  - {name: only, train: flow, weights: {fvs: 1}, alpha_s: 0, "
                    "lr: 1e-3, steps: 5}\n")
    args = train_cli.build_parser().parse_args(["--preset", "kitti-mono", "--config", str(path)])
    c = train_cli.new_config(args)
    kitti = cfg.preset("kitti-mono")
    assert c.data.batch_size == 2 and (c.data.source, c.data.height, c.data.width) == ("kitti", 256, 832)
    assert c.model == kitti.model and c.reprojection == kitti.reprojection == "inside_mean"
    assert [(s.name, s.lr, s.steps) for s in c.stages] == [("only", 0.001, 5)]


def test_stereo_then_config_then_set(tmp_path):
    path = tmp_path / "tweaks.json"
    path.write_text(json.dumps({"model": {"max_disp": 0.2}}))
    args = train_cli.build_parser().parse_args(["--stereo", "--config", str(path), "--set", "model.min_disp=0.001"])
    c = train_cli.new_config(args)
    for assignment in args.set:
        cfg.apply_override(c, assignment)
    assert c.data.stereo and (c.model.max_disp, c.model.min_disp) == (0.2, 0.001)


@pytest.mark.parametrize("how", ["set", "yaml"])
def test_a_learning_rate_written_1e_3_trains_at_0_001(tmp_path, how, monkeypatch):
    seen = []
    real = torch.optim.Adam

    def adam(params, lr, **kw):
        seen.append(lr)
        return real(params, lr=lr, **kw)

    monkeypatch.setattr(torch.optim, "Adam", adam)
    c = two_stage_config(steps=1)
    c.stages = c.stages[:1]
    base = write_config(tmp_path / "tiny.json", c)
    if how == "set":
        args = ["--config", base, "--set", "stages.0.lr=1e-3"]
    else:
        (tmp_path / "lr.yaml").write_text("stages:\n" + "".join(
            f"  - {{name: {s.name}, train: {s.train}, alpha_s: {s.alpha_s}, lr: 1e-3, steps: 1, "
            f"weights: {json.dumps(cfg.to_dict(c)['stages'][0]['weights'])}}}\n" for s in c.stages)
            + "".join(f"{k}: {json.dumps(v)}\n" for k, v in cfg.to_dict(c).items() if k != "stages"))
        args = ["--config", tmp_path / "lr.yaml"]
    assert run_main([*args, "--out", tmp_path / "run"]) == 0
    assert seen == [0.001]


def test_the_help_gives_the_presets_step_counts(capsys):
    assert run_main(["--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    default, long = (sum(s.steps for s in cfg.preset(n).stages) for n in ("default", "synthetic-long"))
    assert f"{long / default:.1f}x the steps ({long:,} against {default:,})" in text
