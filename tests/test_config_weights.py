"""The loss weights in the configuration, by name: files, --set, validation, and saved runs that hold
them by position (a stage's `lambdas` [dvs, fvs, ds, fs, dc, mc, fc], `stereo_weights` [cvs, cs, lr])."""
import json
import re

import pytest

from epc import config as cfg
from epc import training
from epc.runs import saved_config


def _positional(config):
    """The configuration's dict with the weights by position."""
    data = cfg.to_dict(config)
    for stage in data["stages"]:
        w = stage.pop("weights")
        stage["lambdas"] = [w[n] for n in ("dvs", "fvs", "ds", "fs", "dc", "mc", "fc")]
    w = data["stereo_weights"]
    data["stereo_weights"] = [w["cvs"], w["cs"], w["lr"]]
    return data


@pytest.mark.parametrize("name", cfg.PRESETS)
def test_a_saved_run_with_positional_weights_reads_as_the_same_weights(name, tmp_path):
    config = cfg.preset(name)
    old = json.loads(json.dumps(_positional(config)))   # as config.json holds it
    (tmp_path / "config.json").write_text(json.dumps(old))
    for read in (cfg.from_dict(old), saved_config(old), cfg.load(str(tmp_path / "config.json"))):
        assert read == config
        assert [training.stage_weights(s, read) for s in read.stages] == \
               [training.stage_weights(s, config) for s in config.stages]


def test_the_default_run_saved_with_positional_weights():
    stages = [("1_depth_motion", "depth_motion", [1, 0, 0.01, 0, 0, 0, 0], 0.0, 2e-4, 2200),
              ("2_flow", "flow", [0, 1, 0, 1, 0, 0, 0], 0.0, 2e-3, 2000)]
    for r in (1, 2):
        stages += [(f"3a_depth_round{r}", "depth_motion", [1, 0, 0.01, 0, 0.05, 0, 0], 0.01, 2e-5, 70),
                   (f"3b_flow_round{r}", "flow", [0, 1, 0, 1, 0, 0, 0.005], 0.01, 2e-3, 500)]
    old = {"stages": [dict(zip(("name", "train", "lambdas", "alpha_s", "lr", "steps"), s)) for s in stages],
           "stereo_weights": [4.0, 0.1, 1.0]}
    c = cfg.from_dict(old)
    assert c == cfg.preset("default")
    w = training.stage_weights(c.stages[2], c)
    assert (w.dvs, w.fvs, w.ds, w.fs, w.dc, w.mc, w.fc, w.cvs, w.cs, w.lr) == (1, 0, 0.01, 0, 0.05, 0, 0, 4, 0.1, 1)


def test_a_positional_stage_reads_each_weight_by_its_name():
    data = {"stages": [{"name": "a", "train": "depth_motion", "lambdas": [1, 2, 3, 4, 5, 6, 7], "alpha_s": 0,
                        "lr": 1e-4, "steps": 1}], "stereo_weights": [8, 9, 10]}
    c = cfg.validate(cfg.from_dict(data))
    assert c.stages[0].weights == cfg.StageWeights(dvs=1, fvs=2, ds=3, fs=4, dc=5, mc=6, fc=7)
    assert c.stereo_weights == cfg.StereoWeights(cvs=8, cs=9, lr=10)


@pytest.mark.parametrize("stage, message", [
    ({"lambdas": [1, 0, 1]}, "stages[0].lambdas must be a list of 7 numbers [dvs, fvs, ds, fs, dc, mc, fc]"),
    ({"lambdas": [1, 0, 1, 0, 0, 0, 0], "weights": {"dvs": 1}}, "gives both weights and lambdas"),
    ({"weights": {"dvs": 1, "cvs": 4}}, "unknown keys ['cvs'] in stages[0].weights"),
    ({"weights": [1, 0, 1, 0, 0, 0, 0]}, "stages[0].weights must be a mapping of its fields"),
])
def test_bad_weights_in_a_file_are_refused(stage, message):
    data = {"stages": [{"name": "a", "train": "flow", "alpha_s": 0, "lr": 1e-4, "steps": 1, **stage}]}
    with pytest.raises(ValueError, match=re.escape(message)):
        cfg.from_dict(data)
    with pytest.raises(ValueError, match=re.escape("stereo_weights must be a list of 3 numbers [cvs, cs, lr]")):
        cfg.from_dict({"stereo_weights": [4, 10]})


def test_a_file_names_the_weights_it_uses(tmp_path):
    (tmp_path / "run.yaml").write_text(
        "stages:\n"
        "  - {name: depth, train: depth_motion, weights: {dvs: 1, ds: 0.01}, alpha_s: 0, lr: 2e-4, steps: 5}\n"
        "stereo_weights: {cs: 10}\n")
    c = cfg.validate(cfg.load(str(tmp_path / "run.yaml")))
    assert c.stages[0].weights == cfg.StageWeights(dvs=1, ds=0.01)   # the others are off
    assert c.stereo_weights == cfg.StereoWeights(cvs=4.0, cs=10, lr=1.0)   # the others keep their defaults
    saved = tmp_path / "config.json"
    cfg.save(c, str(saved))
    assert json.loads(saved.read_text())["stages"][0]["weights"]["ds"] == 0.01
    assert cfg.load(str(saved)) == c


def test_set_changes_one_weight_of_one_stage():
    c = cfg.preset("default")
    cfg.apply_override(c, "stages.0.weights.ds=1")
    cfg.apply_override(c, "stages.3b_flow_round1.weights.fc=0.02")
    cfg.apply_override(c, "stereo_weights.cs=10")
    cfg.validate(c)
    assert [s.weights.ds for s in c.stages] == [1, 0, 0.01, 0, 0.01, 0]
    assert [s.weights.fc for s in c.stages] == [0, 0, 0, 0.02, 0, 0.005]
    assert training.stage_weights(c.stages[0], c).cs == 10
    assert "stages.0.weights.ds" in cfg.flatten(c) and "stereo_weights.lr" in cfg.flatten(c)
