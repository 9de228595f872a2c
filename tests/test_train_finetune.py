"""`mmsf finetune`: KITTI/raw alternation, supervised terms, SF-all validation, resume, metric plumbing."""

from __future__ import annotations

import pytest
import torch
from train_fixtures import (
    TINY_MODEL,
    conv_dtype_spy,
    read_log,
    run_command,
    tiny_finetune_config,
    write_kitti_shards,
    write_raw_shards,
)

from mmsf.data.loading.batch import ClipBatch, KittiGT
from mmsf.models import build_model, read_checkpoint, save_checkpoint
from mmsf.models.outputs import SceneFlowOutput
from mmsf.training.semi_supervised import sf_validation_sums

torch.set_num_threads(1)


def _clip_with_gt(disparity_px: float, hg: int = 20, wg: int = 60) -> ClipBatch:
    disp = torch.full((1, 1, hg, wg), disparity_px)
    ones = torch.ones((1, 1, hg, wg), dtype=torch.bool)
    flow = torch.zeros((1, 2, hg, wg))
    k = torch.tensor([[[50.0, 0.0, 30.0], [0.0, 50.0, 10.0], [0.0, 0.0, 1.0]]])
    maps = {
        f"{name}{suffix}": (ones if suffix else disp)
        for name in ("disp_occ_0", "disp_occ_1", "disp_noc_0", "disp_noc_1")
        for suffix in ("", "_valid")
    }
    gt = KittiGT(
        **maps,
        flow_occ=flow,
        flow_occ_valid=ones,
        flow_noc=flow,
        flow_noc_valid=ones,
        obj_map=torch.zeros((1, 1, hg, wg), dtype=torch.int64),
        k=k,
    )
    frames = torch.zeros((1, 5, 3, 8, 24))
    return ClipBatch(
        left=frames,
        right=frames,
        k_left=k / 2.5,
        k_right=k / 2.5,
        baseline=torch.tensor([0.54]),
        keys=["kitti2015-000002"],
        gt=gt,
    )


class _ConstantModel(torch.nn.Module):
    """Test double: a constant disparity (fraction of width) and zero scene flow at every pixel."""

    def __init__(self, disparity_fraction: float):
        super().__init__()
        self.disparity_fraction = disparity_fraction

    def forward(self, frames, intrinsics):
        b, _, _, h, w = frames.shape
        sf = [torch.zeros((b, 3, 3, h, w))]
        return SceneFlowOutput(
            disparity=[torch.full((b, 3, 1, h, w), self.disparity_fraction)],
            sceneflow_forward=sf,
            sceneflow_backward=sf,
        )


@pytest.mark.parametrize("predicted_px,expected_d1", [(5.0, 0.0), (12.0, 100.0)])
def test_sf_validation_sums_are_devkit_percentages(predicted_px, expected_d1):
    sums = sf_validation_sums(_ConstantModel(predicted_px / 60), _clip_with_gt(5.0))
    pixels = 20 * 60
    assert sums["D1"] == (pytest.approx(expected_d1 * pixels), pixels)
    assert sums["D2"] == (pytest.approx(expected_d1 * pixels), pixels)  # sf_z = 0: d(t+1) = d(t)
    assert sums["Fl"] == (0.0, pixels)  # zero scene flow projects to zero flow = the GT
    assert sums["SF"] == (pytest.approx(expected_d1 * pixels), pixels)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ft")
    init = root / "init.ckpt"
    torch.manual_seed(0)
    save_checkpoint(init, model=build_model("mmsf", **TINY_MODEL))
    return {
        "init": init,
        "kitti": write_kitti_shards(root / "kitti", ids=[0, 1, 3], num_shards=2),
        "raw": write_raw_shards(root / "raw", num_clips=4, num_shards=2),
        "val": write_kitti_shards(root / "val", ids=[2, 34], num_shards=1),
    }


def _finetune(config, out, data, *extra):
    return run_command(
        "finetune",
        [
            "--config",
            str(config),
            "--init",
            str(data["init"]),
            "--out",
            str(out),
            "--kitti-shards",
            str(data["kitti"]),
            "--raw-shards",
            str(data["raw"]),
            "--val-shards",
            str(data["val"]),
            "--device",
            "cpu",
            *extra,
        ],
    )


def test_finetune_alternates_and_validates_sf(tmp_path, data):
    config = tiny_finetune_config(tmp_path / "ft.yaml", total_steps=4)
    assert _finetune(config, tmp_path / "run", data) == 0
    keys = [r["keys"][0] for r in read_log(tmp_path / "run" / "ranks" / "rank-000.jsonl")]
    assert [k.startswith("kitti2015-") for k in keys] == [True, False, True, False]
    log = read_log(tmp_path / "run" / "train_log.jsonl")
    train = [r for r in log if r["event"] == "train"]
    assert all("flow" in r and "disp1" in r for r in train[::2])  # KITTI steps: supervised terms
    assert all("flow" not in r and "selfsup_dp" in r for r in train[1::2])  # raw steps: self-supervised only
    val = [r for r in log if r["event"] == "val"]
    assert [r["step"] for r in val] == [2, 4]
    assert all(0.0 <= r[m] <= 100.0 for r in val for m in ("D1", "D2", "Fl", "SF"))
    best = read_checkpoint(tmp_path / "run" / "checkpoints" / "best.ckpt")
    assert best["val_key"] == "SF" and best["val_value"] == min(r["SF"] for r in val)
    assert read_checkpoint(tmp_path / "run" / "final.ckpt")["step"] == 4


def test_finetune_resume_is_bit_identical(tmp_path, data):
    config = tiny_finetune_config(tmp_path / "ft.yaml", total_steps=3, val_interval=0)
    assert _finetune(config, tmp_path / "straight", data) == 0
    assert _finetune(config, tmp_path / "pieces", data, "--max-steps", "2") == 0
    assert _finetune(config, tmp_path / "pieces", data, "--resume") == 0
    a = read_checkpoint(tmp_path / "straight" / "final.ckpt")["state_dict"]
    b = read_checkpoint(tmp_path / "pieces" / "final.ckpt")["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_finetune_val_shards_need_val_data(tmp_path, data):
    import yaml

    config = tiny_finetune_config(tmp_path / "ft.yaml", total_steps=3)
    cfg = yaml.safe_load(config.read_text())
    cfg["val_data"] = None
    config.write_text(yaml.safe_dump(cfg))
    with pytest.raises(ValueError, match="val_data: null"):
        _finetune(config, tmp_path / "run", data)


def test_finetune_bf16_autocast_covers_every_training_pass(tmp_path, data, monkeypatch):
    import mmsf.training.semi_supervised as finetune

    calls = conv_dtype_spy(monkeypatch, finetune)
    finals = {}
    for amp in (True, False):
        config = tiny_finetune_config(tmp_path / f"ft-{amp}.yaml", total_steps=3, amp=amp, val_interval=2)
        calls.clear()
        assert _finetune(config, tmp_path / f"run-{amp}", data, "--max-steps", "2") == 0
        # KITTI step: left, right-view and flipped-left passes; raw step: left and right-view passes
        training = [dtype for is_training, dtype in calls if is_training]
        assert len(training) == 5 and set(training) == {torch.bfloat16 if amp else torch.float32}, calls
        # SF-all validation scores the float32 prediction either way (2 val clips, flip post-processed)
        assert [dtype for is_training, dtype in calls if not is_training] == [torch.float32] * 4
        finals[amp] = read_checkpoint(tmp_path / f"run-{amp}" / "final.ckpt")["state_dict"]
    logs = {amp: read_log(tmp_path / f"run-{amp}" / "train_log.jsonl") for amp in finals}
    first = {amp: next(r for r in log if r["event"] == "train") for amp, log in logs.items()}
    assert first[True]["total"] != first[False]["total"]
    assert first[True]["total"] == pytest.approx(first[False]["total"], rel=0.05)
    assert any(not torch.equal(v, finals[False][k]) for k, v in finals[True].items())
