"""atomic_write, the one way the package replaces a file (config.json, checkpoints, curves.png, the
data caches): bytes, text or a writer function, through a temporary file beside the target; a
failed write keeps the previous file and leaves nothing behind; durable writes are fsynced."""
import json
import os

import numpy as np
import pytest
import torch

from epc import atomic, config as cfg
from epc.atomic import atomic_write
from epc.data.base import stack_samples


def test_bytes_text_and_writer_functions(tmp_path):
    path = str(tmp_path / "out")
    atomic_write(path, b"\x00\x01")
    assert open(path, "rb").read() == b"\x00\x01"
    atomic_write(path, '{"a": "\u00e9"}')
    assert json.loads(open(path, encoding="utf-8").read()) == {"a": "\u00e9"}
    atomic_write(path, lambda f: np.savez_compressed(f, depth=np.arange(3, dtype=np.float32)))
    with np.load(path) as data:   # no ".npz" appended: the function wrote into the open file
        assert data["depth"].tolist() == [0, 1, 2]
    atomic_write(path, lambda f: torch.save({"w": torch.ones(2)}, f))
    assert torch.equal(torch.load(path)["w"], torch.ones(2))
    assert os.listdir(tmp_path) == ["out"]


def test_the_temporary_file_lies_beside_the_target(tmp_path):
    seen = []
    atomic_write(str(tmp_path / "target.json"), lambda f: seen.append(f.name) or f.write(b"{}"))
    assert os.path.dirname(seen[0]) == str(tmp_path) and os.path.basename(seen[0]).startswith(".target.json.")
    assert not os.path.exists(seen[0])


class Failing(RuntimeError):
    pass


def test_a_failed_write_keeps_the_previous_file_and_no_temporary_one(tmp_path):
    path = str(tmp_path / "config.json")
    atomic_write(path, "old")

    def half(f):
        f.write(b"new, then")
        raise Failing

    with pytest.raises(Failing):
        atomic_write(path, half)
    assert open(path).read() == "old" and os.listdir(tmp_path) == ["config.json"]


@pytest.mark.parametrize("durable", [False, True])
def test_durable_writes_are_fsynced_before_the_rename(durable, tmp_path, monkeypatch):
    events = []
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: events.append("fsync"))
    real_replace = os.replace
    monkeypatch.setattr(atomic.os, "replace", lambda a, b: events.append("replace") or real_replace(a, b))
    atomic_write(str(tmp_path / "checkpoint.pt"), b"state", durable=durable)
    assert events == (["fsync", "replace"] if durable else ["replace"])


def test_config_save_writes_indented_json(tmp_path):
    config = cfg.preset("default")
    cfg.save(config, str(tmp_path / "config.json"))
    assert (tmp_path / "config.json").read_text() == json.dumps(cfg.to_dict(config), indent=2)


def test_stack_samples_stacks_every_key_or_the_ones_asked():
    items = [{"target": torch.full((3, 2, 2), float(k)), "K": torch.eye(3) * k} for k in range(3)]
    batch = stack_samples(items)
    assert list(batch) == ["target", "K"] and batch["target"].shape == (3, 3, 2, 2)
    assert torch.equal(batch["K"][2], torch.eye(3) * 2)
    assert list(stack_samples(items, ("K",))) == ["K"]
