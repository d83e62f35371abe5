"""The training job on a tiny configuration: every stage runs, losses are finite and fall,
a run killed with SIGKILL resumes to the same weights, checkpoints are atomic, bad
configurations and non-finite losses stop with clear messages, and DDP runs on 2 processes."""
import io
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
import torch

from epc import config as cfg
from epc import training as train_module
from epc.runs import save_checkpoint, saved_config
from epc.training import NonFiniteLoss, train

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def tiny_config(steps=4, **changes):
    c = cfg.preset("default")
    c.data = cfg.DataConfig(height=32, width=64, batch_size=2, train_sequences=1, test_sequences=1,
                            frames_per_sequence=6, cache_dir=None)
    c.model = cfg.ModelConfig(depth_width=1 / 16, motion_width=1 / 8, flow_width=1 / 8)
    for s in c.stages:
        s.steps = steps
    c.checkpoint_every, c.log_every, c.image_every = 3, 1, 2
    c.threads = 1
    for k, v in changes.items():
        setattr(c, k, v)
    return c


def write_config(path, config):
    cfg.save(config, str(path))
    return str(path)


def test_every_stage_runs_and_writes_the_evaluation(tmp_path):
    result = train(tiny_config(steps=2), str(tmp_path), progress=False)
    saved = json.loads((tmp_path / "eval.json").read_text())
    for task, keys in {"depth": ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"],
                       "flow": ["epe_all", "epe_noc", "epe_occ"], "odometry": ["ate_mean", "ate_std"],
                       "segmentation": ["pixel_acc", "mean_acc", "miou", "fwiou"]}.items():
        for key in keys:
            assert key in saved[task] and key in saved["baselines"][task]
    assert list(saved["stages"]) == [s.name for s in tiny_config().stages]
    assert saved["protocol"]["moving_threshold"] == 0.5   # the synthetic protocol's, in metres
    # Every stage end also scores the mask at the threshold chosen on the validation worlds; a mono run's
    # segmentation takes the median-scaled depth.
    assert all("threshold" in stage["segmentation_calibrated"] for stage in saved["stages"].values())
    assert saved["protocol"]["segmentation_depth"] == "median_scaled"
    assert {"abs_rel_unscaled", "scale_ratio"} <= set(saved["depth"]) and "epe_moving" in saved["rigid_flow"]
    assert result["depth"]["abs_rel"] == saved["depth"]["abs_rel"]
    assert (tmp_path / "config.json").exists() and (tmp_path / "checkpoint.pt").exists()
    assert any((tmp_path / "tensorboard").iterdir())


def test_losses_are_finite_and_decrease_in_each_stage(monkeypatch, tmp_path):
    seen = []
    original = train_module.forward_losses

    def recording(nets, batch, stage, config):
        total, terms = original(nets, batch, stage, config)
        seen.append((stage.name, float(total.detach())))
        return total, terms

    monkeypatch.setattr(train_module, "forward_losses", recording)
    c = tiny_config(steps=10)
    c.stages = [c.stages[0], c.stages[1]]
    for s in c.stages:
        s.lr = 1e-3
    train(c, str(tmp_path), progress=False)
    for name in ("1_depth_motion", "2_flow"):
        losses = [v for n, v in seen if n == name]
        assert all(map(lambda v: v == v and abs(v) < float("inf"), losses))
        assert sum(losses[-3:]) < sum(losses[:3]), (name, losses)


def _run_cli(args, **kwargs):
    env = dict(os.environ, PYTHONPATH=ROOT, OMP_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, "-m", "epc.train", "--no-progress", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **kwargs)


def test_sigkill_then_resume_ends_with_the_same_weights(tmp_path):
    config = tiny_config(steps=6)
    config.checkpoint_every = 2
    config.stages = config.stages[:2]
    path = write_config(tmp_path / "tiny.json", config)
    reference = _run_cli(["--config", path, "--out", str(tmp_path / "full")])
    assert reference.wait(timeout=600) == 0, reference.stdout.read().decode()
    killed = _run_cli(["--config", path, "--out", str(tmp_path / "killed")])
    checkpoint = tmp_path / "killed" / "checkpoint.pt"
    deadline = time.time() + 300
    while time.time() < deadline:   # kill in the middle of stage 2
        if checkpoint.exists():
            state = torch.load(checkpoint, weights_only=False)
            if state["stage_index"] == 1 and state["step"] >= 2:
                break
        time.sleep(0.05)
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    assert killed.returncode == -signal.SIGKILL
    resumed = _run_cli(["--resume", str(tmp_path / "killed")])
    assert resumed.wait(timeout=600) == 0, resumed.stdout.read().decode()
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=False)["networks"]
    b = torch.load(checkpoint, weights_only=False)["networks"]
    for net in a:
        for key in a[net]:
            torch.testing.assert_close(a[net][key], b[net][key], rtol=1e-5, atol=1e-6)


class Exploding:
    def __reduce__(self):
        raise OSError("disk full (simulated kill during the write)")


def test_a_failed_checkpoint_write_keeps_the_previous_checkpoint(tmp_path):
    path = str(tmp_path / "checkpoint.pt")
    save_checkpoint(path, {"step": 1, "weights": torch.ones(3)})
    with pytest.raises(OSError):
        save_checkpoint(path, {"step": 2, "weights": torch.zeros(3), "bad": Exploding()})
    state = torch.load(path, weights_only=False)
    assert state["step"] == 1 and torch.equal(state["weights"], torch.ones(3))


def test_non_finite_loss_stops_naming_the_term_and_step(monkeypatch, tmp_path):
    original = train_module.snippet_losses
    calls = {"n": 0}

    def poisoned(*args, **kwargs):
        total, terms = original(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 5:
            terms.ds = terms.ds * float("nan")
            total = total + terms.ds
        return total, terms

    monkeypatch.setattr(train_module, "snippet_losses", poisoned)
    with pytest.raises(NonFiniteLoss, match=r"stage '1_depth_motion', step 4: term\(s\) \['ds'\]"):
        train(tiny_config(steps=6), str(tmp_path), progress=False)
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=False)   # the last good one
    assert state["step"] == 3
    assert all(torch.isfinite(v).all() for v in state["networks"]["depth"].values())


def test_incompatible_checkpoint_is_refused_naming_what_differs(tmp_path):
    train(tiny_config(steps=1), str(tmp_path), progress=False)
    other = tiny_config(steps=1)
    other.model.depth_width = 1 / 8
    other.stages[1].name = "2_optical_flow"
    other.checkpoint_every = 7                       # free to change: not listed
    with pytest.raises(ValueError, match="incompatible configuration") as error:
        train(other, str(tmp_path), resume=True, progress=False)
    message = str(error.value)
    assert str(tmp_path / "checkpoint.pt") in message
    assert "model.depth_width: checkpoint 0.0625, this run 0.125" in message
    assert "stages.1.name: checkpoint '2_flow', this run '2_optical_flow'" in message
    assert "checkpoint_every" not in message and "model.flow_width" not in message
    fewer = tiny_config(steps=1)
    fewer.stages = fewer.stages[:5]
    with pytest.raises(ValueError, match="stages.5.name: checkpoint '3b_flow_round2', this run absent"):
        train(fewer, str(tmp_path), resume=True, progress=False)


def test_a_run_saved_before_the_cost_volume_choice_reads_as_pwc_nets():
    saved = cfg.to_dict(cfg.preset("default"))
    for key in ("flow_cost", "flow_init", "motion_init", "depth_init"):
        del saved["model"][key]
    legacy = saved_config(saved).model
    assert (legacy.flow_cost, legacy.flow_init, legacy.motion_init, legacy.depth_init) == ("dot", "pytorch", "pytorch", "pytorch")
    today = saved_config(cfg.to_dict(cfg.preset("default"))).model
    assert (today.flow_cost, today.flow_init, today.motion_init, today.depth_init) == ("cosine", "he", "he", "pytorch")


def test_unreadable_checkpoint_is_refused_naming_the_file(tmp_path):
    (tmp_path / "checkpoint.pt").write_bytes(b"PK\x03\x04 truncated zip")
    with pytest.raises(ValueError, match=r"checkpoint\.pt: cannot be read as a checkpoint of epc\.train"):
        train(tiny_config(steps=1), str(tmp_path), resume=True, progress=False)
    torch.save({"weights": torch.ones(2)}, tmp_path / "checkpoint.pt")
    with pytest.raises(ValueError, match="it holds no config or networks"):
        train(tiny_config(steps=1), str(tmp_path), resume=True, progress=False)


@pytest.mark.parametrize("setting, message", [
    ("data.height=60", "data.height and data.width must be multiples of 8"),
    ("data.width=0", "at least 32"),
    ("data.height=abc", "data.height must be an integer, got 'abc'"),
    ("data.width=67108864", "32-bit pixel indices"),
    ("stages.0.lr=-0.001", "stage '1_depth_motion': learning rate must be > 0"),
    ("stages.0.lr=0", "learning rate must be > 0"),
    ("stages.2.lr=fast", "stages.2.lr must be a number, got 'fast'"),
    ("stages.1.train=pose", "train must be one of"),
    ("stages.0.weights.ds=-0.01", "stages.0.weights.ds (stage '1_depth_motion') must be a finite number >= 0"),
    ("stages.2_flow.weights.fc=NaN", "stages.1.weights.fc (stage '2_flow') must be a finite number >= 0"),
    ("stages.0.weights.dvs=abc", "stages.0.weights.dvs must be a number, got 'abc'"),
    ("stages.0.lambdas=[1,0,1,0,0,0,0]", "a stage's loss weights go by name, e.g. stages.0.weights.ds=0.01"),
    ("stages.0.weights=[1,0,1,0,0,0,0]", "set its fields one by one, stages.0.weights.<field>=value"),
    ("stereo_weights.cs=-1", "stereo_weights.cs must be a finite number >= 0"),
    ("stereo_weights=[4,10,1]", "the fields: cvs, cs, lr"),
    ("stages.9.steps=1", "no stage '9'; the stages are 0 = '1_depth_motion', 1 = '2_flow'"),
    ("stages.4_flow.steps=1", "no stage '4_flow'"),
    ("precision=fp16", "precision must be one of"),
    ("reprojection=average", "reprojection must be one of"),
    ("fc_region=everywhere", "fc_region must be one of"),
    ("model.flow_width=0", "model.flow_width must be a finite number > 0"),
    ("model.flow_cost=l2", "model.flow_cost must be one of"),
    ("model.flow_init=xavier", "model.flow_init must be one of"),
    ("model.motion_init=xavier", "model.motion_init must be one of"),
    ("image_every=0", "image_every must be >= 1"),
    ("data.stereo=yes", "data.stereo must be true or false"),
    ("data.nonsense=3", "unknown key 'data.nonsense'"),
])
def test_bad_configuration_fails_before_any_work(setting, message):
    c = cfg.preset("default")
    with pytest.raises(ValueError, match=re.escape(message)):
        cfg.validate(cfg.apply_override(c, setting))


def test_stages_can_be_set_by_name():
    c = cfg.apply_override(cfg.preset("default"), "stages.2_flow.steps=7")
    assert c.stages[1].steps == 7 and cfg.validate(c) is c


@pytest.mark.parametrize("text, message", [
    ("data: [1, 2]\n", "data must be a mapping"),
    ("stages:\n  - name: x\n    train: flow\n", "stages[0] lacks ['weights', 'alpha_s', 'lr', 'steps']"),
    ("data: {height: 96\n", "not valid YAML"),
])
def test_bad_configuration_file_names_the_file(tmp_path, text, message):
    path = tmp_path / "run.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=re.escape(message)) as error:
        cfg.load(str(path))
    assert str(path) in str(error.value)


def test_bad_cli_settings_stop_before_any_work(tmp_path):
    for setting, message in [("stages.9.steps=1", "no stage '9'"), ("stages.0.lr=-1", "learning rate must be > 0"),
                             ("data.height=60", "multiples of 8")]:
        proc = _run_cli(["--set", setting, "--out", str(tmp_path / "run")])
        out = proc.communicate(timeout=120)[0].decode()
        assert proc.returncode == 2 and message in out, out
    assert not any(tmp_path.iterdir())


def test_unknown_preset_and_cli_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown preset"):
        cfg.preset("kitti-mega")
    proc = _run_cli(["--preset", "kitti-mega", "--out", str(tmp_path)])
    out = proc.communicate(timeout=120)[0].decode()
    assert proc.returncode == 2 and "unknown preset" in out
    assert not any(tmp_path.iterdir())


def test_yaml_config_and_overrides(tmp_path):
    (tmp_path / "run.yaml").write_text("seed: 3\ndata:\n  height: 96\n  width: 320\nprecision: bf16\n")
    c = cfg.load(str(tmp_path / "run.yaml"))
    assert (c.seed, c.data.height, c.data.width, c.precision) == (3, 96, 320, "bf16")
    assert c.stages[0].name == "1_depth_motion"     # unspecified fields keep the defaults
    cfg.apply_override(c, "stages.2.weights.dc=0.1")
    cfg.apply_override(c, "stages.2_flow.weights.fc=0.02")
    assert c.stages[2].weights == cfg.StageWeights(dvs=1, ds=0.01, dc=0.1)
    assert c.stages[1].weights.fc == 0.02 and c.stages[4].weights.dc == 0.05   # that stage only


def test_kitti_presets_follow_the_paper():
    mono, stereo = cfg.preset("kitti-mono"), cfg.preset("kitti-stereo")
    assert (mono.data.height, mono.data.width, mono.data.batch_size) == (256, 832, 4)
    assert [s.steps for s in mono.stages] == [180_000, 100_000, 10_000, 30_000, 10_000, 30_000]
    assert [s.lr for s in mono.stages] == [2e-4, 2e-4, 2e-5, 2e-5, 2e-5, 2e-5]
    assert mono.stages[2].weights == cfg.StageWeights(dvs=1, ds=1, dc=0.05, mc=0.25)
    assert mono.stages[3].weights.fc == 0.005
    assert stereo.stages[0].steps == 145_000 and stereo.stages[0].weights.dvs == 2.5
    assert stereo.stages[3].weights.fc == 0.02
    assert stereo.data.stereo and mono.stages[2].alpha_s == 0.01 and mono.stages[0].alpha_s == 0
    assert mono.stages[0].weights == cfg.StageWeights(dvs=1, ds=1)
    assert mono.reprojection == stereo.reprojection == "inside_mean"
    assert mono.model.flow_cost == stereo.model.flow_cost == "dot"   # PWC-Net's correlation


def test_default_run_departs_from_the_paper_only_where_measured():
    # lambda_ds 0.01 (the paper's 1 flattens the mean-normalised disparity), lambda_mc 0, the per-pixel
    # minimum reprojection in stage 1, the flow stages at lr 2e-3 with the photometric terms on the finest
    # scale, and L_fc on the paper's region (1 - V) at the paper's lambda_fc; every other lambda, alpha_s
    # and learning rate is Algorithm 1's.
    c = cfg.preset("default")
    assert c.reprojection == "min" and c.fc_region == "occluded" and c.model.flow_cost == "cosine"
    assert c.flow_scales == 1
    W = cfg.StageWeights
    assert [s.weights for s in c.stages[:4]] == [W(dvs=1, ds=0.01), W(fvs=1, fs=1), W(dvs=1, ds=0.01, dc=0.05),
                                                 W(fvs=1, fs=1, fc=0.005)]
    assert [s.lr for s in c.stages] == [2e-4, 2e-3, 2e-5, 2e-3, 2e-5, 2e-3]
    assert [s.alpha_s for s in c.stages] == [0, 0, 0.01, 0.01, 0.01, 0.01]


def test_stereo_and_bf16_steps_are_finite(tmp_path):
    c = cfg.with_stereo(tiny_config(steps=1, precision="bf16"))
    c.stages = c.stages[:3]
    result = train(c, str(tmp_path), progress=False)
    assert result["depth"]["abs_rel"] == result["depth"]["abs_rel"]   # not NaN


def test_two_process_distributed_training(tmp_path):
    config = tiny_config(steps=2)
    config.stages = config.stages[:2]
    path = write_config(tmp_path / "tiny.json", config)
    env = dict(os.environ, PYTHONPATH=ROOT, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29517",
                           "-m", "epc.train", "--no-progress", "--config", path, "--out", str(tmp_path / "ddp")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / "ddp" / "eval.json").exists()


def test_eval_cli_scores_a_trained_run(tmp_path, capsys):
    from epc import eval as eval_cli

    train(tiny_config(steps=1), str(tmp_path / "run"), progress=False)
    assert eval_cli.main(["synthetic", "--checkpoint", str(tmp_path / "run"), "--json", str(tmp_path / "e.json")]) == 0
    result = json.loads((tmp_path / "e.json").read_text())
    saved = json.loads((tmp_path / "run" / "eval.json").read_text())
    # One layout: the tasks, the baselines and the protocol as in eval.json, the same numbers.
    for task in ("depth", "flow", "rigid_flow", "odometry", "segmentation", "segmentation_calibrated", "baselines"):
        assert result[task] == saved[task], task
    assert saved["protocol"].items() <= result["protocol"].items()
    printed = capsys.readouterr().out
    assert "depth.abs_rel" in printed and "baselines.flow.epe_all" in printed


def test_non_finite_gradients_stop_fp32_and_are_skipped_in_bf16(monkeypatch, tmp_path):
    def poison(nets, trainable):
        for p in nets[trainable[0]].parameters():
            p.grad = torch.full_like(p, float("nan"))
            break
        return train_module.__dict__["_real_non_finite"](nets, trainable)

    monkeypatch.setitem(train_module.__dict__, "_real_non_finite", train_module.non_finite_gradients)
    monkeypatch.setattr(train_module, "non_finite_gradients", poison)
    c = tiny_config(steps=2)
    c.stages = c.stages[:1]
    with pytest.raises(NonFiniteLoss, match="non-finite gradient at stage '1_depth_motion', step 0"):
        train(c, str(tmp_path / "fp32"), progress=False)
    c.precision = "bf16"
    train(c, str(tmp_path / "bf16"), progress=False)   # both updates skipped: weights stay finite
    state = torch.load(tmp_path / "bf16" / "checkpoint.pt", weights_only=False)
    assert all(torch.isfinite(v.float()).all() for v in state["networks"]["depth"].values())


def test_non_finite_gradients_names_each_bad_parameter_and_changes_no_gradient(monkeypatch):
    nets = {"a": torch.nn.Linear(3, 4), "b": torch.nn.Conv2d(2, 2, 3)}
    for net in nets.values():
        for p in net.parameters():
            p.grad = torch.randn_like(p)
    nets["a"].bias.grad[0] = 1e-45         # a denormal and a huge value survive the fused check's x1
    nets["b"].weight.grad[0, 0, 0, 0] = 3e38
    before = {k: [p.grad.clone() for p in v.parameters()] for k, v in nets.items()}
    assert train_module.non_finite_gradients(nets, ["a", "b"]) == []
    for k, net in nets.items():
        assert all(torch.equal(p.grad, q) for p, q in zip(net.parameters(), before[k]))
    nets["a"].weight.grad[1, 2] = float("nan")
    nets["b"].bias.grad[1] = -float("inf")
    assert train_module.non_finite_gradients(nets, ["a", "b"]) == ["a.weight", "b.bias"]
    assert train_module.non_finite_gradients(nets, ["b"]) == ["b.bias"]
    # Without the fused pass (a torch that lacks the private function), the same answer.
    monkeypatch.delattr(torch, "_amp_foreach_non_finite_check_and_unscale_")
    assert train_module.non_finite_gradients(nets, ["a", "b"]) == ["a.weight", "b.bias"]


@pytest.fixture(scope="module")
def tiny_train_set():
    return train_module.build_datasets(tiny_config())[0]


def _parameters_after_one_step(stage_index, train_set):
    """Every parameter after one train_step of stage `stage_index` from the fixed seed."""
    c = tiny_config(steps=1)
    torch.manual_seed(c.seed)
    nets = train_module.build_networks(c)
    stage = c.stages[stage_index]
    trainable = train_module.stage_networks(nets, stage)
    optimizer = train_module.make_optimizer(nets, trainable, stage)
    batch = train_module.collate(train_set, train_module.batch_indices(0, c.data.batch_size, len(train_set),
                                                                       c.seed, stage_index))
    total, _, bad = train_module.train_step(nets, nets, trainable, optimizer, batch, stage, c, 0)
    assert torch.isfinite(total) and not bad
    return {f"{n}.{k}": v.detach().clone() for n, net in nets.items() for k, v in net.state_dict().items()}


# The consistency rounds 3a (trains depth and motion) and 3b (trains flow): each runs all three
# networks, every operator and every loss term of its stage kind.
@pytest.mark.parametrize("stage_index", [2, 3])
def test_one_training_step_is_bitwise_reproducible(stage_index, tiny_train_set, threads):
    """Repeated runs of a step from the fixed seed give the same bits, with 1 thread and with 2.
    Between 1 and 2 threads the bits differ (by up to ~1e-8 here) although every epc_ops
    operator is thread-count independent (test_ops_common): torch's own CPU kernels are not,
    e.g. oneDNN's convolution weight gradient and MotionNet's forward pass."""
    runs = {}
    for n in (1, 2, 1, 2):
        threads(n)
        runs.setdefault(n, []).append(_parameters_after_one_step(stage_index, tiny_train_set))
    initial = _initial_parameters()
    assert any(not torch.equal(runs[1][0][k], initial[k]) for k in initial), "the step changed no parameter"
    for n, (first, again) in runs.items():
        different = [k for k in first if not torch.equal(first[k], again[k])]
        assert not different, (n, different[:5])
    for k in initial:
        torch.testing.assert_close(runs[1][0][k], runs[2][0][k], rtol=0, atol=1e-6)


def _initial_parameters():
    c = tiny_config()
    torch.manual_seed(c.seed)
    return {f"{n}.{k}": v for n, net in train_module.build_networks(c).items() for k, v in net.state_dict().items()}


def test_cli_names_a_truncated_checkpoint_a_missing_config_and_a_close_key(tmp_path):
    # A run whose checkpoint was cut short (a copy interrupted): one line naming the file, none of torch's text.
    run = tmp_path / "run"
    run.mkdir()
    write_config(run / "config.json", tiny_config(steps=1))
    buffer = io.BytesIO()
    torch.save({"config": {}, "networks": {"w": torch.ones(1000)}}, buffer)
    (run / "checkpoint.pt").write_bytes(buffer.getvalue()[: len(buffer.getvalue()) // 2])
    proc = _run_cli(["--resume", str(run)])
    err = proc.communicate(timeout=120)[0].decode()
    assert proc.returncode == 2 and "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and f"{run / 'checkpoint.pt'}: cannot be read as a checkpoint" in lines[0]
    assert "truncated" in lines[0] and "miniz" not in lines[0], lines[0]
    # A missing --config file, and an unknown --set key with the close ones named.
    proc = _run_cli(["--config", str(tmp_path / "run.yaml"), "--out", str(tmp_path / "x")])
    err = proc.communicate(timeout=120)[0].decode()
    assert proc.returncode == 2 and f"--config {tmp_path / 'run.yaml'}: no such file" in err, err
    with pytest.raises(ValueError, match=r"unknown key 'data.heigth'; did you mean 'data.height'\?"):
        cfg.apply_override(cfg.preset("default"), "data.heigth=96")
    with pytest.raises(ValueError, match=r"did you mean 'stages.0.lr'"):
        cfg.apply_override(cfg.preset("default"), "stages.0.lrr=1")
    with pytest.raises(ValueError, match=r"unknown key 'zzz'$"):
        cfg.apply_override(cfg.preset("default"), "zzz=1")
    assert not (tmp_path / "x").exists()
