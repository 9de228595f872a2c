"""``mmsf import-official``: released-name checkpoints are converted exactly or refused."""

import argparse

import pytest
import torch

from mmsf.commands import import_official
from mmsf.models import build_model, load_checkpoint
from mmsf.models.official import released_to_ours


def run_command(argv):
    parser = argparse.ArgumentParser()
    import_official.add_arguments(parser)
    return import_official.run(parser.parse_args(argv))


@pytest.fixture(scope="module")
def official():
    torch.manual_seed(0)
    return build_model("official")


def released_state(model, prefix="_model."):
    inverse = {ours: rel for rel, ours in released_to_ours().items()}
    return {prefix + inverse[k]: v.clone() for k, v in model.state_dict().items()}


def save_released(path, state):
    opt = torch.optim.Adam([torch.zeros(2, requires_grad=True)], lr=2e-4)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=[23, 39, 47, 54], gamma=0.5)
    # MultiStepLR keeps a Counter: it must pass the weights_only allow-list.
    assert type(sched.state_dict()["milestones"]).__name__ == "Counter"
    torch.save({"state_dict": state, "epoch": 62, "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(), "total_loss": 0.5}, path)


def test_mapping_covers_the_official_preset_exactly(official):
    assert sorted(released_to_ours().values()) == sorted(official.state_dict())
    assert "flow_estimators.0.featprop_softsplat.conv1x1.0.weight" in released_to_ours()


@pytest.mark.parametrize("prefix", ["_model.", "_model.module."])
def test_converts_released_checkpoint(tmp_path, official, prefix):
    src, out = tmp_path / "released.ckpt", tmp_path / "converted.pt"
    save_released(src, released_state(official, prefix))
    assert run_command([str(src), "--out", str(out)]) == 0
    model = load_checkpoint(out)
    assert model.spec["preset"] == "official"
    for key, value in official.state_dict().items():
        assert torch.equal(model.state_dict()[key], value), key


def test_refuses_mismatching_state_dicts(tmp_path, official):
    state = released_state(official)
    missing = dict(state)
    del missing["_model.flow_estimators.2.conv_lstm.0.bias"]
    unexpected = dict(state, **{"_model.context_networks.convs.0.0.weight": torch.zeros(1)})
    reshaped = dict(state)
    reshaped["_model.upconv_layers.1.conv1.0.weight"] = torch.zeros(32, 96, 3, 3)
    cases = [
        (missing, "missing key '_model.flow_estimators.2.conv_lstm.0.bias'"),
        (unexpected, "unexpected key '_model.context_networks.convs.0.0.weight'"),
        (reshaped, r"shape mismatch for '_model.upconv_layers.1.conv1.0.weight': \(32, 96, 3, 3\)"),
    ]
    for i, (bad, message) in enumerate(cases):
        src, out = tmp_path / f"bad{i}.ckpt", tmp_path / f"out{i}.pt"
        save_released(src, bad)
        with pytest.raises(ValueError, match=message):
            run_command([str(src), "--out", str(out)])
        assert not out.exists()


class NotAWeight:
    pass


def test_refuses_files_weights_only_rejects(tmp_path):
    src = tmp_path / "pickled.ckpt"
    torch.save({"state_dict": {}, "args": NotAWeight()}, src)
    with pytest.raises(ValueError, match="weights_only=True"):
        run_command([str(src), "--out", str(tmp_path / "o.pt")])
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.ckpt"):
        run_command([str(junk), "--out", str(tmp_path / "o.pt")])
    with pytest.raises(FileNotFoundError):
        run_command([str(tmp_path / "absent.ckpt"), "--out", str(tmp_path / "o.pt")])


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_refuses_non_finite_weights_naming_the_tensor(tmp_path, official, bad):
    state = released_state(official)
    name = next(k for k in state if k.endswith("weight"))
    state[name] = torch.full_like(state[name], bad)
    save_released(tmp_path / "bad.ckpt", state)
    n = state[name].numel()
    with pytest.raises(ValueError, match=rf"bad\.ckpt: weight tensor {name.removeprefix('_model.')} \(mmsf: "
                                         rf".*\) holds {n} of {n} non-finite"):
        run_command([str(tmp_path / "bad.ckpt"), "--out", str(tmp_path / "out.ckpt")])
    assert not (tmp_path / "out.ckpt").exists()
