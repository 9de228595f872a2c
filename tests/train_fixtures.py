"""Tiny shard sets for the training tests (imported by them; holds no tests).

Clips follow the COMMON.md shard schema: ``l0..l4.png``, ``r0..r4.png``, ``calib.json``, ``meta.json``
(KITTI 2015 clips add the seven GT PNGs), written with the shard helper's ``write_shard_set``.
Frames are a smooth random texture that moves a pixel per frame; the right view is shifted by a few
pixels, so the photometric losses have real signal.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mmsf.config import read_config
from mmsf.data.formats.kitti2015 import encode_disp_png, encode_flow_png, encode_obj_map
from mmsf.data.shards.index import json_bytes, write_shard_set

HEIGHT, WIDTH = 32, 96
K = [[70.0, 0.0, 47.5], [0.0, 70.0, 15.5], [0.0, 0.0, 1.0]]


def _png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def _texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    coarse = rng.uniform(0, 255, size=(height // 4 + 2, width // 4 + 8, 3)).astype(np.float32)
    fine = cv2.resize(coarse, (coarse.shape[1] * 4, coarse.shape[0] * 4), interpolation=cv2.INTER_CUBIC)
    return np.clip(fine, 0, 255)


def clip_sample(key: str, index: int, *, frames: int = 5, kitti_id: int | None = None) -> dict:
    rng = np.random.default_rng(index)
    texture = _texture(rng, HEIGHT, WIDTH)
    sample = {"__key__": key}
    for t in range(frames):
        left = texture[:HEIGHT, 8 + t : 8 + t + WIDTH]
        right = texture[:HEIGHT, 5 + t : 5 + t + WIDTH]  # 3 px disparity
        sample[f"l{t}.png"] = _png(left.astype(np.uint8))
        sample[f"r{t}.png"] = _png(right.astype(np.uint8))
    sample["calib.json"] = json_bytes(
        {"k_left": K, "k_right": K, "baseline": 0.54, "image_size": [WIDTH, HEIGHT], "date": "2011_09_26"}
    )
    meta = {"drive": key.rsplit("-", 1)[0], "frames": list(range(index, index + frames)), "source": "test"}
    if kitti_id is not None:
        meta["kitti_id"] = kitti_id
        valid = rng.random((HEIGHT, WIDTH)) > 0.3
        disp = np.full((HEIGHT, WIDTH), 3.0, dtype=np.float32)
        for name in ("disp_occ_0", "disp_occ_1", "disp_noc_0", "disp_noc_1"):
            sample[f"{name}.png"] = encode_disp_png(disp, valid)
        flow = np.zeros((HEIGHT, WIDTH, 2), dtype=np.float32)
        flow[..., 0] = -1.0
        for name in ("flow_occ", "flow_noc"):
            sample[f"{name}.png"] = encode_flow_png(flow, valid)
        sample["obj_map.png"] = encode_obj_map((rng.random((HEIGHT, WIDTH)) > 0.8).astype(np.uint8))
    sample["meta.json"] = json_bytes(meta)
    return sample


def write_raw_shards(out_dir: Path, *, num_clips: int, num_shards: int, offset: int = 0) -> Path:
    keys = [
        f"2011_09_26_drive_{(offset + i) // 4:04d}_sync-{(offset + i) % 4 * 5:010d}" for i in range(num_clips)
    ]
    write_shard_set(
        out_dir=out_dir,
        keys=keys,
        make_sample=lambda i: clip_sample(keys[i], offset + i),
        num_shards=num_shards,
        seed=0,
        extra={"kind": "test-raw"},
        progress=False,
    )
    return out_dir


def write_kitti_shards(out_dir: Path, *, ids: list[int], num_shards: int) -> Path:
    keys = [f"kitti2015-{idx:06d}" for idx in ids]
    write_shard_set(
        out_dir=out_dir,
        keys=keys,
        make_sample=lambda i: clip_sample(keys[i], 1000 + ids[i], kitti_id=ids[i]),
        num_shards=num_shards,
        seed=0,
        extra={"kind": "test-kitti2015"},
        progress=False,
    )
    return out_dir


TINY_MODEL = {
    "encoder_channels": [8, 16, 24, 32, 48],
    "trunk_channels": [32, 32, 24],
    "head_channels": [16, 8],
}
EXPERIMENTS = Path(__file__).resolve().parent.parent / "configs" / "experiments"


def _tiny_loader(section: dict, **changes) -> dict:
    return {**section, "height": HEIGHT, "width": WIDTH, "num_workers": 0, **changes}


def tiny_selfsup_config(
    path: Path,
    *,
    total_steps: int = 6,
    milestones=(3,),
    ckpt_interval: int = 2,
    val_interval: int = 3,
    detach_steps: int = 2,
    **run,
) -> Path:
    """The shipped synthetic recipe, shrunk to the tiny frames, a tiny network and a few steps."""
    import yaml

    cfg = read_config(EXPERIMENTS / "synthetic_selfsup.yaml")
    cfg["model"]["overrides"] = TINY_MODEL
    cfg["train_data"] = _tiny_loader(cfg["train_data"], epoch_samples=4, shuffle_buffer=4)
    cfg["val_data"] = _tiny_loader(cfg["val_data"])
    cfg["schedule"] = {"total_steps": total_steps, "milestones": list(milestones), "gamma": 0.5}
    cfg["detach_steps"] = detach_steps
    cfg["run"].update(
        {
            "log_interval": 1,
            "ckpt_interval": ckpt_interval,
            "val_interval": val_interval,
            "val_clips": 2,
            "image_every": 2,
            **run,
        }
    )
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def tiny_finetune_config(path: Path, *, total_steps: int = 4, **run) -> Path:
    import yaml

    cfg = read_config(EXPERIMENTS / "synthetic_finetune.yaml")
    # a dataset-level crop plus the random scale crop: the GT is cropped to the same whole-pixel window
    cfg["kitti_data"] = _tiny_loader(cfg["kitti_data"], epoch_samples=3, shuffle_buffer=2,
                                     crop_hw=[HEIGHT - 2, WIDTH - 6], scale_range=[0.94, 1.0],
                                     max_translation=0.07)
    cfg["raw_data"] = _tiny_loader(cfg["raw_data"], epoch_samples=3, shuffle_buffer=2)
    cfg["val_data"] = _tiny_loader(cfg["val_data"])
    cfg["schedule"] = {"total_steps": total_steps, "milestones": [2], "gamma": 0.5}
    cfg["run"].update(
        {"log_interval": 1, "ckpt_interval": 2, "val_interval": 2, "val_clips": None, "image_every": 2, **run}
    )
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def run_command(name: str, argv: list[str]) -> int:
    """Run ``mmsf <name>`` in-process through its module's add_arguments/run (what cli.main does)."""
    import argparse
    import importlib

    module = importlib.import_module(f"mmsf.commands.{name}")
    parser = argparse.ArgumentParser(prog=f"mmsf {name}")
    module.add_arguments(parser)
    return module.run(parser.parse_args(argv))


def read_log(path: Path) -> list[dict]:
    import json

    return [json.loads(line) for line in path.read_text().splitlines()]


def conv_dtype_spy(monkeypatch, module):
    """Record (training?, output dtype) of the first convolution layer (``ConvAct``: on the CPU inference
    path oneDNN's fused convolution runs instead of its ``nn.Conv2d``) of every model
    ``module.build_model`` makes or ``module.load_checkpoint`` loads: bf16 outputs mean the forward ran
    under autocast."""
    from mmsf.models.layers import ConvAct

    calls = []

    def spy(model):
        conv = next(m for m in model.modules() if isinstance(m, ConvAct))
        conv.register_forward_hook(lambda m, args, out: calls.append((m.training, out.dtype)))
        return model

    for name in ("build_model", "load_checkpoint"):
        if hasattr(module, name):
            real = getattr(module, name)
            monkeypatch.setattr(module, name, lambda *a, _real=real, **k: spy(_real(*a, **k)))
    return calls


def empty_shard_set(shard_dir: Path) -> None:
    """Replace every tar of a shard set by a valid tar holding no sample, recorded as such in its index
    (the lazy reader checks each tar's size and members against ``index.json``)."""
    import hashlib
    import json
    import tarfile

    index = json.loads((shard_dir / "index.json").read_text())
    for shard in index["shards"]:
        path = shard_dir / shard["name"]
        with tarfile.open(path, "w"):
            pass
        shard.update(bytes=path.stat().st_size, sha256=hashlib.sha256(path.read_bytes()).hexdigest(),
                     member_crc32={}, samples=[], num_samples=0)
    index["num_samples"] = 0
    (shard_dir / "index.json").write_text(json.dumps(index))
