"""Weights a user can load: python -m epc.export writes the networks and the configuration as plain
tensors and a JSON string (torch.load with weights_only=True), epc.load_weights gives back networks
whose depth is bitwise the run's, and Networks.depth_of_image takes an image of any size."""
import json
import os

import cv2
import numpy as np
import pytest
import torch

import epc
from epc import config as cfg
from epc import eval as eval_cli
from epc import export, predict
from epc.runs import load_networks, load_weights, save_weights
from epc.training import train


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    c = cfg.preset("default")
    c.data = cfg.DataConfig(height=32, width=64, batch_size=2, train_sequences=1, test_sequences=1,
                            frames_per_sequence=6, cache_dir=None)
    c.model = cfg.ModelConfig(depth_width=1 / 16, motion_width=1 / 8, flow_width=1 / 8)
    c.stages = c.stages[:2]
    for s in c.stages:
        s.steps = 1
    c.threads = 1
    train(c, str(out), progress=False)
    return str(out)


def test_export_writes_weights_that_load_without_pickled_code(run_dir, tmp_path, capsys):
    path = tmp_path / "weights.pt"
    assert export.main([run_dir, "--out", str(path)]) == 0
    assert str(path) in capsys.readouterr().out
    state = torch.load(path, weights_only=True)
    checkpoint = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    assert set(state["networks"]) == {"depth", "motion", "flow"}
    for name, saved in checkpoint["networks"].items():
        assert list(state["networks"][name]) == list(saved)
        assert all(torch.equal(state["networks"][name][k], v) for k, v in saved.items())
    assert json.loads(state["config"]) == checkpoint["config"]
    # The file holds neither the optimizer nor random states; the checkpoint itself is refused by weights_only.
    assert set(state) == {"format", "config", "mask_rule", "networks"}
    stage = checkpoint["config"]["stages"][-1]["name"]
    calibrated = checkpoint["results"]["stages"][stage]["segmentation_calibrated"]
    assert json.loads(state["mask_rule"]) == {"statistic": checkpoint["config"]["segmentation_statistic"],
                                              "threshold": calibrated["threshold"], "scale": calibrated["scale"]}
    with pytest.raises(Exception):
        torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)


def test_out_is_a_directory_or_a_pt_file(run_dir, tmp_path, capsys):
    # --out DIR (created, no trailing separator needed): DIR/weights.pt, as train's and predict's --out.
    assert export.main([run_dir, "--out", str(tmp_path / "exported")]) == 0
    assert (tmp_path / "exported" / "weights.pt").is_file()
    assert str(tmp_path / "exported" / "weights.pt") in capsys.readouterr().out
    assert export.main([run_dir, "--out", str(tmp_path / "named.pt")]) == 0 and (tmp_path / "named.pt").is_file()
    (tmp_path / "a_file").write_text("")
    with pytest.raises(SystemExit):
        export.main([run_dir, "--out", str(tmp_path / "a_file")])
    assert "a_file: exists and is not a directory" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        export.main([run_dir, "--out", str(tmp_path / "missing" / "w.pt")])
    assert "does not exist" in capsys.readouterr().err
    epc.load_weights(str(tmp_path / "exported"))   # the directory itself loads too


def test_loaded_networks_give_bitwise_the_runs_depth(run_dir, tmp_path):
    export.main([run_dir, "--out", str(tmp_path) + os.sep])   # a directory: DIR/weights.pt
    config, loaded = epc.load_weights(str(tmp_path / "weights.pt"))
    _, original = load_networks(run_dir)
    assert (config.data.height, config.data.width) == (32, 64) and config.model.depth_width == 1 / 16
    image = torch.rand(2, 3, 32, 64, generator=torch.Generator().manual_seed(0))
    assert torch.equal(loaded.depth(image), original.depth(image))
    pairs = zip(loaded.flows(image, image.flip(0)), original.flows(image, image.flip(0)))
    assert all(torch.equal(a, b) for a, b in pairs)
    assert torch.equal(loaded.poses(image, image, image.flip(0)), original.poses(image, image, image.flip(0)))
    # Saving the loaded networks again gives the same tensors.
    again = save_weights(config, loaded, str(tmp_path / "again.pt"))
    a, b = torch.load(again, weights_only=True), torch.load(tmp_path / "weights.pt", weights_only=True)
    assert all(torch.equal(a["networks"][n][k], v) for n in b["networks"] for k, v in b["networks"][n].items())


def test_depth_of_an_image_of_any_size(run_dir):
    _, nets = load_networks(run_dir)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (32, 64, 3), dtype=np.uint8)
    # At the network size: the depth of the image scaled to [0, 1], nothing resized.
    expected = nets.depth(torch.from_numpy(rgb.transpose(2, 0, 1).astype(np.float32) / 255.0))[0, 0].numpy()
    assert np.array_equal(nets.depth_of_image(rgb), expected)
    # The same image at twice the size (each pixel a 2 x 2 block): area-averaged back to the same pixels,
    # and the depth comes back at the image's size, bilinearly upsampled.
    big = np.repeat(np.repeat(rgb, 2, 0), 2, 1)
    upsampled = torch.nn.functional.interpolate(torch.from_numpy(expected)[None, None].double(), size=(64, 128),
                                                mode="bilinear", align_corners=False)[0, 0].numpy()
    depth = nets.depth_of_image(big)
    assert depth.shape == (64, 128) and depth.dtype == np.float32
    np.testing.assert_allclose(depth, upsampled, rtol=1e-6)
    odd = nets.depth_of_image(rng.integers(0, 256, (50, 90, 3), dtype=np.uint8))
    assert odd.shape == (50, 90) and np.isfinite(odd).all() and (odd > 0).all()
    with pytest.raises(ValueError, match="RGB image"):
        nets.depth_of_image(rgb[..., 0])


def test_flow_of_two_images_of_any_size(run_dir):
    _, nets = load_networks(run_dir)
    rng = np.random.default_rng(1)
    a, b = (rng.integers(0, 256, (32, 64, 3), dtype=np.uint8) for _ in range(2))
    tensor = lambda x: torch.from_numpy(x.transpose(2, 0, 1).astype(np.float32) / 255.0)  # noqa: E731
    expected = nets.flows(tensor(a), tensor(b))[0][0].permute(1, 2, 0).numpy()
    assert np.array_equal(nets.flow_of_images(a, b), expected)
    # At twice the size: the same flow field upsampled, its vectors doubled (pixels of the larger image).
    double = lambda x: np.repeat(np.repeat(x, 2, 0), 2, 1)  # noqa: E731
    flow = nets.flow_of_images(double(a), double(b))
    upsampled = torch.nn.functional.interpolate(torch.from_numpy(expected).permute(2, 0, 1)[None].double(),
                                                size=(64, 128), mode="bilinear", align_corners=False)
    np.testing.assert_allclose(flow, 2 * upsampled[0].permute(1, 2, 0).numpy(), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="differ in shape"):
        nets.flow_of_images(a, double(b))


def test_bad_inputs_are_named(run_dir, tmp_path, capsys):
    with pytest.raises(ValueError, match="checkpoint.pt: cannot be read as the weights of python -m epc.export"):
        load_weights(os.path.join(run_dir, "checkpoint.pt"))
    with pytest.raises(FileNotFoundError, match="nothing.pt: no such file"):
        load_weights(str(tmp_path / "nothing.pt"))
    with pytest.raises(SystemExit):
        export.main([str(tmp_path / "no_run")])
    assert "no_run" in capsys.readouterr().err


def test_weights_go_wherever_a_run_does_with_its_numbers(run_dir, tmp_path):
    """epc.eval synthetic and epc.predict on the exported weights.pt give the run's numbers, to every digit."""
    weights = str(tmp_path / "weights.pt")
    assert export.main([run_dir, "--out", weights]) == 0
    results = []
    for source in (run_dir, weights):
        out = tmp_path / f"eval_{len(results)}.json"
        assert eval_cli.main(["synthetic", "--checkpoint", source, "--json", str(out)]) == 0
        results.append(json.loads(out.read_text()))
    assert {k: v for k, v in results[0].items() if k != "protocol"} == \
        {k: v for k, v in results[1].items() if k != "protocol"}
    frames = tmp_path / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):
        cv2.imwrite(str(frames / f"{k}.png"), rng.integers(0, 255, (40, 70, 3), dtype=np.uint8))
    for n, source in enumerate((run_dir, weights)):
        assert predict.main(["--no-progress", "--checkpoint", source, "--input", str(frames),
                             "--out", str(tmp_path / f"pred_{n}")]) == 0
    for folder, name in (("depth", "1.npy"), ("flow", "1.npy"), ("moving", "1_mask.npy")):
        assert np.array_equal(np.load(tmp_path / "pred_0" / folder / name), np.load(tmp_path / "pred_1" / folder / name))
    meta = [json.loads((tmp_path / f"pred_{n}" / "meta.json").read_text()) for n in range(2)]
    assert meta[0]["moving_mask"] == meta[1]["moving_mask"] and meta[0]["moving_mask_source"].startswith("calibrated")
