"""What a user looks at, from epc.predict: on a video of 40 frames of a held-out synthetic world, the
summary pictures (image, depth, flow, occlusion, mask side by side), their MPEG-4 video (decoded
and counted), the point clouds and meta.json are written and read back."""
import json
import os

import cv2
import numpy as np
import pytest

from test_train import tiny_config

from epc import predict
from epc.data.synthetic import SyntheticSnippets
from epc.prediction import MOVING_COLOUR, SUMMARY_PANEL_WIDTH
from epc.training import train
from epc.visualize import overlay_mask

FRAMES = 40


@pytest.fixture(scope="module")
def predicted(tmp_path_factory):
    root = tmp_path_factory.mktemp("outputs")
    train(tiny_config(steps=1), str(root / "run"), progress=False)
    c = tiny_config()
    world = SyntheticSnippets("test", 1, frames_per_sequence=FRAMES, height=c.data.height, width=c.data.width)
    video = str(root / "world.mp4")
    writer = cv2.VideoWriter(video, cv2.VideoWriter_fourcc(*"mp4v"), 12.0, (c.data.width, c.data.height))
    for image in world.sequences[0]["images"]:
        writer.write(np.round(image.permute(1, 2, 0).numpy()[..., ::-1] * 255).astype(np.uint8))
    writer.release()
    out = root / "out"
    assert predict.main(["--no-progress", "--checkpoint", str(root / "run"), "--input", video, "--out", str(out),
                         "--video", str(out / "summary.mp4"), "--ply"]) == 0
    return out, c.data.height, c.data.width


def test_a_summary_picture_per_frame_pair_with_the_panels_side_by_side(predicted):
    out, H, W = predicted
    names = sorted(os.listdir(out / "summary"))
    assert names == [f"{t:06d}.png" for t in range(FRAMES - 1)]
    summary = cv2.imread(str(out / "summary" / names[5]))[..., ::-1]
    assert summary.shape == (H, 5 * W, 3) and W <= SUMMARY_PANEL_WIDTH
    below_label = slice(16, None)   # the panels' labels are drawn in their top rows
    depth = cv2.imread(str(out / "depth" / "000005.png"))[..., ::-1]
    flow = cv2.imread(str(out / "flow" / "000005.png"))[..., ::-1]
    np.testing.assert_array_equal(summary[below_label, W:2 * W], depth[below_label])
    np.testing.assert_array_equal(summary[below_label, 2 * W:3 * W], flow[below_label])
    # The mask panel: the image tinted red exactly where moving/t_mask.npy is true.
    image, mask = summary[below_label, :W], np.load(out / "moving" / "000005_mask.npy")[below_label]
    expected = overlay_mask(image, mask.astype(np.float64), MOVING_COLOUR, alpha=0.6)
    np.testing.assert_array_equal(summary[below_label, 4 * W:], expected)


def test_the_colour_scales_are_fixed_over_the_sequence(predicted):
    # A pixel of depth d has one colour in every frame: the same normalisation (the first frame's).
    out, _, _ = predicted
    colours = {}
    for t in range(FRAMES):
        depth = np.load(out / "depth" / f"{t:06d}.npy")
        png = cv2.imread(str(out / "depth" / f"{t:06d}.png"))
        for d, c in zip(depth.ravel()[::97], png.reshape(-1, 3)[::97]):
            colours.setdefault(round(float(d), 6), set()).add(tuple(c))
    assert all(len(c) == 1 for c in colours.values())


def test_the_video_decodes_to_one_frame_per_summary(predicted):
    out, H, W = predicted
    cap = cv2.VideoCapture(str(out / "summary.mp4"))
    assert cap.isOpened() and cap.get(cv2.CAP_PROP_FPS) == pytest.approx(12.0)
    count, first = 0, None
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        first = frame if first is None else first
        count += 1
    cap.release()
    assert count == FRAMES - 1 and first.shape == (H, 5 * W, 3)
    reference = cv2.imread(str(out / "summary" / "000000.png")).astype(np.float64)
    assert np.abs(first.astype(np.float64) - reference).mean() < 12   # lossy, but the same picture


def test_meta_json_and_the_point_clouds(predicted):
    out, H, W = predicted
    meta = json.loads((out / "meta.json").read_text())
    assert meta["frames"] == [f"{t:06d}" for t in range(FRAMES)] and meta["input_size"] == [H, W]
    assert meta["network_size"] == [H, W] and meta["counts"]["video"] == FRAMES - 1
    K, scale = np.array(meta["intrinsics"]), meta["depth_scale"]
    np.testing.assert_allclose(K, [[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1]], rtol=1e-6)
    assert meta["moving_mask"]["scale"] == scale and scale > 0
    with open(out / "ply" / "000003.ply", "rb") as f:
        header = b""
        while not header.endswith(b"end_header\n"):
            header += f.readline()
        vertex = np.frombuffer(f.read(), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                                ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    assert f"element vertex {H * W}".encode() in header and vertex.size == H * W
    depth = np.load(out / "depth" / "000003.npy")
    v, u = 7, 11   # a known pixel: D(p) K^-1 (u, v, 1) in metres
    point = scale * depth[v, u] * np.linalg.inv(K) @ np.array([u, v, 1.0])
    k = v * W + u
    np.testing.assert_allclose([vertex["x"][k], vertex["y"][k], vertex["z"][k]], point, rtol=1e-5)
