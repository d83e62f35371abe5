"""Learning curves: a run evaluates on the held-out worlds before its first step, at every stage
end and every curve_every steps inside each stage, keeps the points in eval.json and TensorBoard, draws
curves.png, and a resumed run keeps the points of the checkpoint; the per-class IoUs of the
synthetic protocol."""
import json
import re

import cv2
import numpy as np
import pytest

from epc import config as cfg
from epc import training as train_module
from epc.protocols.synthetic import scored_pixels
from epc.runs import build_datasets
from epc.training import train
from epc.visualize import CURVE_COLOURS, plot_curves
from test_train import tiny_config

# tiny_config(steps=4): six stages of 4 steps, ending at global steps 4, 8, ..., 24; with
# curve_every = 2 the untrained networks at step 0, then every stage its step 2 and its end.
STAGE_NAMES = ("1_depth_motion", "2_flow", "3a_depth_round1", "3b_flow_round1", "3a_depth_round2", "3b_flow_round2")
TINY_CURVE = [("1_depth_motion", 0)] + [(name, end + k) for end, name in zip(range(0, 24, 4), STAGE_NAMES) for k in (2, 4)]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("curves")
    config = tiny_config(steps=4, curve_every=2)
    result = train(config, str(out), progress=False)
    return config, out, result


def test_eval_json_keeps_every_curve_point(tiny_run):
    config, out, result = tiny_run
    saved = json.loads((out / "eval.json").read_text())
    assert [(p["stage"], p["step"]) for p in saved["curve"]] == TINY_CURVE
    ends = {stage: step for stage, step in TINY_CURVE}   # the last point of each stage is its end
    for point in saved["curve"]:
        if point["step"] == ends[point["stage"]]:
            assert point["metrics"] == saved["stages"][point["stage"]]
        assert set(point["metrics"]["segmentation"]) >= {"miou", "iou_static", "iou_moving"}
    assert saved["curve"][-1]["metrics"]["flow"] == saved["flow"]
    assert result["curve"] == saved["curve"]


def test_baselines_score_each_class_iou(tiny_run):
    # The all-static baseline: static IoU = the static pixels' share of the scored pixels (not the sky),
    # moving IoU = 0.
    config, out, _ = tiny_run
    saved = json.loads((out / "eval.json").read_text())
    test_set = build_datasets(config)[1]
    moving = np.stack([test_set[n]["moving_gt"][0].numpy() > 0.5 for n in range(len(test_set))])
    scored = np.stack([scored_pixels(test_set[n]["depth_gt"][0].numpy()) for n in range(len(test_set))])
    assert 0 < moving[scored].sum() < scored.sum() < scored.size
    seg = saved["baselines"]["segmentation"]
    assert seg["iou_static"] == pytest.approx(1 - moving[scored].mean(), abs=1e-12)
    assert seg["iou_moving"] == 0.0
    assert seg["miou"] == pytest.approx((seg["iou_static"] + seg["iou_moving"]) / 2)


def test_curves_png_is_written(tiny_run):
    _, out, _ = tiny_run
    data = (out / "curves.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (960, 1280, 3)
    assert (image.min(axis=2) < 200).sum() > 5000   # axes, text and curves on the white page


def test_tensorboard_gets_the_heldout_scalars(tiny_run):
    _, out, result = tiny_run
    event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    events = event_accumulator.EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    tags = events.Tags()["scalars"]
    for tag in ("heldout/depth/abs_rel", "heldout/flow/epe_all", "heldout/flow/epe_noc", "heldout/flow/epe_occ",
                "heldout/odometry/ate_mean", "heldout/segmentation/miou", "heldout/segmentation/iou_moving"):
        assert tag in tags, (tag, tags)
    scalars = events.Scalars("heldout/flow/epe_all")
    assert [s.step for s in scalars] == [step for _, step in TINY_CURVE]
    assert [s.value for s in scalars] == pytest.approx([p["metrics"]["flow"]["epe_all"] for p in result["curve"]])


class Interrupted(RuntimeError):
    pass


def test_a_resumed_run_keeps_its_curve(monkeypatch, tmp_path):
    config = tiny_config(steps=6, curve_every=2)
    config.stages = config.stages[:2]
    config.checkpoint_every = 3
    reference = train(config, str(tmp_path / "full"), progress=False)["curve"]
    # 2_flow (global steps 6..12) takes points at its steps 2 and 4 and at its end; the run stops in
    # its fifth step, after the point of step 4 but with the checkpoint of step 3 as the last one.
    original = train_module.train_step

    def stopping(nets, wrapped, trainable, optimizer, batch, stage, config, step):
        if stage.name == "2_flow" and step == 4:
            raise Interrupted
        return original(nets, wrapped, trainable, optimizer, batch, stage, config, step)

    monkeypatch.setattr(train_module, "train_step", stopping)
    with pytest.raises(Interrupted):
        train(config, str(tmp_path / "stopped"), progress=False)
    monkeypatch.setattr(train_module, "train_step", original)
    evaluated = []
    evaluate = train_module.evaluate_networks

    def counting(*args, **kwargs):
        evaluated.append(1)
        return evaluate(*args, **kwargs)

    monkeypatch.setattr(train_module, "evaluate_networks", counting)
    resumed = train(config, str(tmp_path / "stopped"), resume=True, progress=False)["curve"]
    expected = [("1_depth_motion", k) for k in (0, 2, 4, 6)] + [("2_flow", 8), ("2_flow", 10), ("2_flow", 12)]
    assert [(p["stage"], p["step"]) for p in reference] == expected
    assert [(p["stage"], p["step"]) for p in resumed] == expected
    assert len(evaluated) == 2   # steps 4 and 6 of 2_flow: the earlier points came from the checkpoint
    for a, b in zip(reference, resumed):
        for task in a["metrics"]:
            assert b["metrics"][task] == pytest.approx(a["metrics"][task], rel=1e-5, abs=1e-7)


def test_curve_every_is_validated_and_the_default_run_gets_its_points():
    with pytest.raises(ValueError, match=re.escape("curve_every must be >= 1, got 0")):
        cfg.validate(cfg.apply_override(cfg.preset("default"), "curve_every=0"))
    assert cfg.validate(cfg.apply_override(cfg.preset("default"), "curve_every=null")).curve_every is None
    # curve_every 200: stage 1 (2,200 steps) at 200, ..., 2,000; 2_flow (2,000 steps) at 200, ..., 1,800;
    # the 3b rounds (500 steps) at 200 and 400, the 3a rounds (70 steps) at their ends only: with step 0
    # and the six stage ends, 30 points.
    c = cfg.preset("default")
    inside = [(s.name, k) for s in c.stages for k in range(1, s.steps + 1) if train_module.curve_due(s, k, c)]
    assert inside == [("1_depth_motion", k) for k in range(200, 2200, 200)] + [
        ("2_flow", k) for k in range(200, 2000, 200)] + [
        ("3b_flow_round1", 200), ("3b_flow_round1", 400), ("3b_flow_round2", 200), ("3b_flow_round2", 400)]
    assert 1 + len(inside) + len(c.stages) == 30
    off = cfg.apply_override(cfg.preset("default"), "curve_every=null")
    assert not any(train_module.curve_due(s, k, off) for s in off.stages for k in range(1, s.steps + 1))


def _colour_rows(image, colour, min_count):
    """Centres of the runs of consecutive rows holding at least min_count pixels of `colour`."""
    counts = np.all(image == np.array(colour, np.uint8), axis=2).sum(axis=1)
    rows = np.flatnonzero(counts >= min_count)
    runs = np.split(rows, np.flatnonzero(np.diff(rows) > 1) + 1) if rows.size else []
    return [float(r.mean()) for r in runs]


def test_plot_draws_the_baseline_at_its_value():
    # One line: flat at 1 over steps 0-12, flat at 0 over steps 18-30, and its baseline at 0.25.
    # The value axis is linear, so the baseline's row lies 3/4 of the way from row(1) to row(0).
    points = [(0, 1.0), (12, 1.0), (18, 0.0), (30, 0.0)]
    curve = [{"stage": "a", "step": s, "metrics": {"depth": {"abs_rel": v}}} for s, v in points]
    panel = (("depth", (("depth", "abs_rel", "abs_rel"), ("depth", "missing", "none"))),)
    image = plot_curves(curve, {"depth": {"abs_rel": 0.25}}, [(12, "a"), (30, "b")], size=(300, 400),
                        panels=panel)
    assert image.shape == (300, 400, 3) and image.dtype == np.uint8
    rows = _colour_rows(image, CURVE_COLOURS[0], 80)
    assert len(rows) == 3, rows   # the two flat parts and the dashed baseline
    top, base, bottom = rows
    assert abs((base - top) / (bottom - top) - 0.75) <= 1 / (bottom - top)
    # The baseline is dashed: its row is broken into many pieces (dashes of 8 + 6 px over ~320 px).
    plot = np.all(image == np.array(CURVE_COLOURS[0], np.uint8), axis=2)
    row = plot[round(base)].astype(int)
    assert np.count_nonzero(np.diff(row) == 1) >= 15
    # A metric with no finite value draws nothing but its legend swatch, on the title row above the plot.
    second = np.flatnonzero(np.all(image == np.array(CURVE_COLOURS[1], np.uint8), axis=2).any(axis=1))
    assert 0 < second.size <= 4 and second.max() < top - 10
    # The boundary of stage "a" (step 12) lies 12/30 of the way from the point at step 0 to the one
    # at step 30 (markers of radius 3 around them).
    near_top = plot[int(top) - 1:int(top) + 2].any(axis=0)
    near_bottom = plot[int(bottom) - 1:int(bottom) + 2].any(axis=0)
    x_first, x_last = np.flatnonzero(near_top)[0] + 3, np.flatnonzero(near_bottom)[-1] - 3
    grey = np.all(image == np.array((150, 150, 150), np.uint8), axis=2).sum(axis=0)
    x_stage = int(np.argmax(grey[:x_first + (x_last - x_first) * 2 // 3]))
    assert abs(x_stage - (x_first + 12 / 30 * (x_last - x_first))) <= 1.5
