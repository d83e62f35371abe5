"""The moving mask a user sees is the one the evaluation scores: epc.predict, run on a trained run's
held-out synthetic frames, marks the pixels of the run's calibrated rule (eval.json
"segmentation_calibrated"), which needs no ground truth; from the run and from its exported
weights alike."""
import json
import os

import cv2
import numpy as np
import pytest

from test_train import tiny_config

from epc import export, predict
from epc.protocols.synthetic import evaluate_networks
from epc.prediction import Predictor, run_intrinsics
from epc.runs import Networks, build_datasets, build_validation_set, read_saved_run
from epc.training import train


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("mask") / "run"
    train(tiny_config(steps=3), str(out), progress=False)
    return str(out)


@pytest.fixture(scope="module")
def evaluation(run):
    """(the run's rule, the evaluation's calibrated statistic of every held-out frame, its result)."""
    saved = read_saved_run(run)
    c = saved.config
    _, test_set = build_datasets(c)
    values = {}
    nets = Networks(saved.modules(), (c.data.height, c.data.width))
    result = evaluate_networks(nets, test_set, c.data.batch_size, metric_depth=c.data.stereo,
                               validation=build_validation_set(c), statistic=c.segmentation_statistic,
                               calibrated_values=values)
    return saved.mask_rule, values, result, test_set


def held_out_frames(test_set):
    """The first held-out world's frames as epc.predict's frame source gives them."""
    images = test_set.sequences[0]["images"]
    return [(f"frame {i}", f"{i:06d}", images[i].permute(1, 2, 0).numpy()) for i in range(images.shape[0])]


def predicted_masks(checkpoint, frames, out):
    """epc.predict's binary masks {frame: (H, W) bool} of a run or weights file, as its command line
    builds the predictor (the run's intrinsics and rule), on frames at the network size."""
    saved = read_saved_run(checkpoint)
    h, w = saved.config.data.height, saved.config.data.width
    K, _ = run_intrinsics(saved.config, w, h)
    Predictor(Networks(saved.modules(), (h, w)), K, saved.mask_rule, 0.01, out).run(frames, progress=False)
    return {int(f.split("_")[0]): np.load(os.path.join(out, "moving", f))
            for f in os.listdir(os.path.join(out, "moving")) if f.endswith("_mask.npy")}


def assert_same_mask(predicted, statistic, threshold):
    """Equal but where the statistic lies within float rounding of the threshold: predict runs the
    networks a frame at a time, the evaluation on batches, and batched convolutions differ from
    single ones in the last bits."""
    evaluated = statistic > threshold
    rounding = np.abs(statistic - threshold) <= 1e-4 * max(threshold, 1e-6)
    assert predicted.shape == evaluated.shape
    assert np.array_equal(predicted[~rounding], evaluated[~rounding])


def test_the_runs_rule_is_the_evaluations_calibrated_mask(run, evaluation):
    rule, _, result, _ = evaluation
    with open(os.path.join(run, "eval.json")) as f:
        calibrated = json.load(f)["segmentation_calibrated"]
    assert rule is not None and rule.statistic == "motion"
    assert (rule.threshold, rule.scale) == (calibrated["threshold"], calibrated["scale"])
    assert result["segmentation_calibrated"]["threshold"] == rule.threshold   # the same networks, the same choice
    assert result["segmentation_calibrated"]["iou_moving"] == calibrated["iou_moving"]


@pytest.mark.parametrize("source", ["run", "weights"])
def test_predict_marks_the_pixels_the_evaluation_scores(run, evaluation, tmp_path, source):
    rule, values, _, test_set = evaluation
    checkpoint = run
    if source == "weights":
        checkpoint = str(tmp_path / "weights.pt")
        assert export.main([run, "--out", checkpoint]) == 0
        assert read_saved_run(checkpoint).mask_rule == rule
    masks = predicted_masks(checkpoint, held_out_frames(test_set), str(tmp_path / "out"))
    scored = {i: v for (k, i), v in values.items() if k == 0}
    assert scored and set(scored) <= set(masks)
    for i, statistic in scored.items():
        assert_same_mask(masks[i], statistic, rule.threshold)
    marked_by_eval = np.mean([(v > rule.threshold).mean() for v in scored.values()])
    marked_by_predict = np.mean([masks[i].mean() for i in scored])
    assert 0 < marked_by_eval < 0.5 and marked_by_predict == pytest.approx(marked_by_eval, abs=1e-3)


def test_the_command_line_writes_the_rule_and_the_runs_camera(run, evaluation, tmp_path):
    rule, _, _, test_set = evaluation
    frames = tmp_path / "frames"
    frames.mkdir()
    for _, stem, rgb in held_out_frames(test_set)[:3]:
        cv2.imwrite(str(frames / f"{stem}.png"), np.round(rgb[..., ::-1] * 255).astype(np.uint8))
    out = tmp_path / "out"
    assert predict.main(["--no-progress", "--checkpoint", run, "--input", str(frames), "--out", str(out)]) == 0
    with open(out / "meta.json") as f:
        meta = json.load(f)
    assert meta["moving_mask"]["threshold"] == rule.threshold and meta["moving_mask"]["scale"] == rule.scale
    assert meta["moving_mask_source"] == "calibrated on the run's validation worlds"
    assert meta["depth_scale"] == rule.scale and meta["frames"] == ["000000", "000001", "000002"]
    K = test_set.sequences[0]["K"].double().numpy()
    np.testing.assert_array_equal(np.array(meta["intrinsics"]), K)   # the run's camera, by default


def test_the_api_gives_predicts_mask(run, evaluation, tmp_path):
    from epc.runs import load_networks
    rule, _, _, test_set = evaluation
    frames = held_out_frames(test_set)[:3]
    masks = predicted_masks(run, frames, str(tmp_path / "out"))
    _, networks = load_networks(run)
    assert networks.mask_rule == rule
    K = test_set.sequences[0]["K"].numpy()
    api = networks.moving_mask_of_images(frames[1][2], frames[2][2], K, rgb0=frames[0][2])
    assert api.shape == masks[1].shape and (api == masks[1]).mean() > 0.999
    with pytest.raises(ValueError, match="no calibrated moving-mask rule"):
        networks.mask_rule = None
        networks.moving_mask_of_images(frames[1][2], frames[2][2], K)
