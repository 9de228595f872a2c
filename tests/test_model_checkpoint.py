"""Checkpoint round trip and corruption detection (mmsf.models.checkpoint)."""

import collections
import random
import zipfile

import numpy as np
import pytest
import torch

from mmsf.models import build_model, load_checkpoint, read_checkpoint, save_checkpoint


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_model("lstm_no_warp", baseline=0.5, validity_threshold=0.25)


def training_extra(model):
    params = list(model.parameters())[:4]
    opt = torch.optim.Adam(params, lr=2e-4)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=[23, 39, 47, 54], gamma=0.5)
    sum(p.sum() for p in params).backward()
    opt.step()
    sched.step()
    return {
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "step": 1234,
        "rng": {"torch": torch.get_rng_state(), "python": random.getstate(),
                "numpy": np.random.get_state()[1].tolist()},
        "config": {"lr": 2e-4, "name": "selfsup", "milestones": [23, 39], "flag": True, "none": None},
    }


def test_round_trip_rebuilds_model_and_extra(tmp_path, model):
    extra = training_extra(model)
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, model=model, extra=extra)
    assert not list(tmp_path.glob(".*tmp*"))  # atomic: no temp file left behind
    loaded = load_checkpoint(path)
    assert loaded.spec == model.spec
    assert loaded.baseline == 0.5
    for (k1, v1), (k2, v2) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k1 == k2 and torch.equal(v1, v2)
    content = read_checkpoint(path)
    assert content["step"] == 1234 and content["config"] == extra["config"]
    assert content["rng"]["python"] == extra["rng"]["python"]
    assert torch.equal(content["rng"]["torch"], extra["rng"]["torch"])
    assert isinstance(content["scheduler"]["milestones"], collections.Counter)
    opt = torch.optim.Adam(list(loaded.parameters())[:4], lr=1.0)
    opt.load_state_dict(content["optimizer"])
    assert opt.param_groups[0]["lr"] == pytest.approx(2e-4)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=[1], gamma=0.1)
    sched.load_state_dict(content["scheduler"])
    assert sched.last_epoch == 1 and sched.milestones == collections.Counter([23, 39, 47, 54])


def test_truncated_file_is_detected(tmp_path, model):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, model=model)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=str(path)):
        read_checkpoint(path)


def test_flipped_byte_in_tensor_data_is_detected(tmp_path, model):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, model=model)
    with zipfile.ZipFile(path) as zf:
        info = max((i for i in zf.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    raw = bytearray(path.read_bytes())
    name_len = int.from_bytes(raw[info.header_offset + 26: info.header_offset + 28], "little")
    extra_len = int.from_bytes(raw[info.header_offset + 28: info.header_offset + 30], "little")
    offset = info.header_offset + 30 + name_len + extra_len + info.file_size // 2
    raw[offset] ^= 0x10
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="checksum mismatch"):
        read_checkpoint(path)
    with pytest.raises(ValueError, match=str(path)):
        load_checkpoint(path)


def test_refuses_foreign_and_bad_extra(tmp_path, model):
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": model.state_dict()}, foreign)
    with pytest.raises(ValueError, match="not an mmsf checkpoint"):
        read_checkpoint(foreign)
    with pytest.raises(FileNotFoundError):
        read_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(TypeError, match=r"extra\['rng'\]\[1\]: numpy.ndarray"):
        save_checkpoint(tmp_path / "x.pt", model=model, extra={"rng": np.random.get_state()})
    with pytest.raises(ValueError, match="reserved"):
        save_checkpoint(tmp_path / "x.pt", model=model, extra={"state_dict": {}})
    assert not (tmp_path / "x.pt").exists()
