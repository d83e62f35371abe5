"""The calibrated moving mask's protocol (epc.protocols.synthetic.evaluate_networks with validation
worlds), on tiny trained runs: the threshold is the one with the best mIoU on the validation worlds,
not on the held-out ones; its depth scale is the validation worlds' scale ratio for a mono run and 1
for a stereo run, whose fixed-threshold mask is scored on its metric depth, unscaled. Each test is
built where the other choice gives another number."""
import json
import os

import numpy as np
import pytest

from test_train import tiny_config

from epc import config as cfg
from epc.protocols.synthetic import calibrate_threshold, evaluate_networks, scored_pixels
from epc.runs import Networks, build_datasets, build_validation_set, read_saved_run
from epc.training import train


def trained(root, stereo):
    c = tiny_config(steps=3)
    c.curve_every, c.image_every = None, 1000
    if stereo:
        cfg.with_stereo(c)
    train(c, str(root), progress=False)
    saved = read_saved_run(str(root))
    nets = Networks(saved.modules(), (c.data.height, c.data.width))
    return c, nets, build_datasets(c)[1], build_validation_set(c)


@pytest.fixture(scope="module")
def mono(tmp_path_factory):
    return trained(tmp_path_factory.mktemp("mono") / "run", stereo=False)


@pytest.fixture(scope="module")
def stereo(tmp_path_factory):
    root = tmp_path_factory.mktemp("stereo") / "run"
    return (*trained(root, stereo=True), root)


def best_threshold_on(nets, worlds, metric_depth):
    """The threshold of the best mIoU on `worlds` themselves, from the rule's statistic there."""
    values = {}
    evaluate_networks(nets, worlds, 2, metric_depth=metric_depth, validation=worlds, calibrated_values=values)
    pooled, labels = [], []
    for n in range(len(worlds)):
        item = worlds[n]
        scored = scored_pixels(item["depth_gt"][0].numpy())
        pooled.append(values[(int(item["sequence"]), int(item["frame"]))][scored])
        labels.append(item["moving_gt"][0].numpy()[scored] > 0.5)
    return calibrate_threshold(np.concatenate(pooled), np.concatenate(labels))[0]


def test_the_threshold_is_chosen_on_the_validation_worlds(mono):
    c, nets, held_out, validation = mono
    on_validation = best_threshold_on(nets, validation, False)
    on_held_out = best_threshold_on(nets, held_out, False)
    assert on_validation != on_held_out   # the test can tell the two apart
    result = evaluate_networks(nets, held_out, 2, validation=validation)
    assert result["segmentation_calibrated"]["threshold"] == on_validation


def test_a_mono_runs_scale_is_the_validation_worlds_ratio(mono):
    c, nets, held_out, validation = mono
    ratio = evaluate_networks(nets, validation, 2)["depth"]["scale_ratio"]
    held_out_ratio = evaluate_networks(nets, held_out, 2)["depth"]["scale_ratio"]
    assert ratio != held_out_ratio
    assert evaluate_networks(nets, held_out, 2, validation=validation)["segmentation_calibrated"]["scale"] == ratio


def test_a_stereo_runs_mask_is_scored_on_its_metric_depth(stereo):
    c, nets, held_out, validation, root = stereo
    metric = evaluate_networks(nets, held_out, 2, metric_depth=True, validation=validation)
    scaled = evaluate_networks(nets, held_out, 2, metric_depth=False, validation=validation)
    assert metric["segmentation_calibrated"]["scale"] == 1.0 != scaled["segmentation_calibrated"]["scale"]
    # A fixed threshold that marks pixels of this barely trained run: per-image median scaling changes them.
    threshold = metric["segmentation_calibrated"]["threshold"]
    fixed = [evaluate_networks(nets, held_out, 2, moving_threshold=threshold, metric_depth=m)["segmentation"]
             for m in (True, False)]
    assert fixed[0]["pixel_acc"] != fixed[1]["pixel_acc"]
    with open(os.path.join(root, "eval.json")) as f:
        saved = json.load(f)
    assert saved["protocol"]["segmentation_depth"] == "metric"
    assert saved["segmentation"] == metric["segmentation"]
    assert saved["segmentation_calibrated"] == metric["segmentation_calibrated"]
