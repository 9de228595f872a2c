"""What ``evaluate``, ``export-kitti``, ``infer`` and the learning curve load: the checkpoint's network and
its input resolution, the KITTI 2015-style shards.

Kept apart from the pure metric code so that the metric never imports the model or the loader.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from mmsf.data.loading.config import LoaderConfig
from mmsf.data.loading.loader import make_loader
from mmsf.data.shards.index import INDEX_NAME, read_index, shard_urls
from mmsf.models.checkpoint import CheckpointRecord, read_record, stored_config
from mmsf.utils.io import file_sha256
from mmsf.utils.precision import resolve_precision, with_precision

log = logging.getLogger(__name__)
# sections of a stored experiment config whose loader settings give the evaluation resolution,
# in order of preference (validation data is never augmented or cropped)
_LOADER_SECTIONS = ("val_data", "kitti_data", "train_data", "raw_data")
# the member every sample with KITTI 2015 ground truth holds (``mmsf.data.loading.decode``), and the shard
# kinds written without any (index.json "kind")
GT_MEMBER = "disp_occ_0.png"
NO_GT_KINDS = {"kitti_raw": "KITTI raw clips, mmsf shard", "wsvd": "stereo video clips, mmsf curate-wsvd"}


def load_model(checkpoint: str | Path, device: torch.device) -> tuple[torch.nn.Module, CheckpointRecord]:
    """Read ``checkpoint`` once; return its network (eval mode, on ``device``) and its record."""
    record = read_record(checkpoint)
    return record.build_model().to(device).eval(), record


def non_finite_tensors(model: torch.nn.Module) -> list[str]:
    """Names of the floating-point parameters and buffers of ``model`` holding a NaN or inf."""
    tensors = [*model.named_parameters(), *model.named_buffers()]
    return [name for name, t in tensors if t.is_floating_point() and not bool(torch.isfinite(t).all())]


def describe_non_finite(model: torch.nn.Module, checkpoint: str | Path) -> str | None:
    """``"<checkpoint>: non-finite weights in N tensor(s) (names)"``, or None when every weight is finite."""
    bad = non_finite_tensors(model)
    if not bad:
        return None
    names = ", ".join(bad[:5]) + (f", ... ({len(bad) - 5} more)" if len(bad) > 5 else "")
    return f"{checkpoint}: non-finite weights (NaN/inf) in {len(bad)} tensor(s): {names}"


def require_finite_weights(model: torch.nn.Module, checkpoint: str | Path, *, command: str) -> None:
    """Refuse a network whose weights hold NaN/inf: it can only give non-finite maps, which a submission
    stores as missing pixels and a picture as noise (ValueError naming the checkpoint and the tensors)."""
    problem = describe_non_finite(model, checkpoint)
    if problem is not None:
        raise ValueError(f"{problem}; {command} refuses such a checkpoint (its outputs are NaN)")


def set_precision(model: torch.nn.Module, device: torch.device, choice: str) -> torch.nn.Module:
    """``model`` run in the arithmetic ``--precision choice`` (auto | fp32 | bf16) resolves to on ``device``
    (``mmsf.utils.precision``); the resolved one is ``model.precision``."""
    chosen = resolve_precision(choice, device, task="inference")
    log.info("precision %s (--precision %s on %s)", chosen, choice, device)
    return with_precision(model, device, chosen)


def _stored_loaders(extra: dict) -> list[tuple[str, dict]]:
    """(section, loader settings) of the stored experiment config (``extra["config"]``), in the order of
    ``_LOADER_SECTIONS``: the one reading of it that the resolution and the intrinsics convention share."""
    config = stored_config(extra)
    if config is None:
        return []
    return [(s, config[s]) for s in _LOADER_SECTIONS if isinstance(config.get(s), dict)]


def network_hw(
    extra: dict, *, height: int | None, width: int | None, checkpoint: str | Path
) -> tuple[int, int]:
    """The model's input resolution: explicit flags win, else the checkpoint's stored experiment config
    (``extra["config"][<loader section>]["height"/"width"]``, ``extra``: ``CheckpointRecord.extra``); an
    error when neither is available."""
    if height is not None and width is not None:
        return int(height), int(width)
    for section, loader in _stored_loaders(extra):
        if loader.get("height") and loader.get("width"):
            log.info("input resolution %sx%s from the checkpoint's config (%s)", loader["height"],
                     loader["width"], section)
            return int(loader["height"]), int(loader["width"])
    raise ValueError(f"{checkpoint}: no stored config with the input resolution; pass --height and --width")


def kitti_batches(data_dir: str | Path, *, hw: tuple[int, int], extra: dict | None = None, workers: int = 0,
                  frames: int = 5):
    """One un-augmented, un-cropped pass over a KITTI 2015-style shard set in index order, batch size 1
    (image sizes vary), on this process alone (no rank split even under torchrun). The intrinsics
    convention (``exact_intrinsics``) follows the checkpoint's stored loader config when present.
    ``frames``: 5 (07..11) or, for shards with the diagnostic frames (``shard_frames``), 7 (07..13).

    Returns (iterable of ClipBatch, sha256 of the set's index.json).
    """
    data_dir = Path(data_dir)
    ground_truth_index(data_dir)
    urls = shard_urls(data_dir)
    exact = next((bool(loader["exact_intrinsics"]) for _, loader in _stored_loaders(extra or {})
                  if "exact_intrinsics" in loader), True)
    cfg = LoaderConfig(
        frames=frames,
        height=hw[0],
        width=hw[1],
        crop_hw=None,
        augment=False,
        shuffle_buffer=0,
        batch_size=1,
        num_workers=workers,
        resampled=False,
        epoch_samples=None,
        strict=True,
        seed=0,
        windows="first",
        shardshuffle=False,
        exact_intrinsics=exact,
        rank=0,
        world_size=1,
    )
    return make_loader(urls, cfg), file_sha256(data_dir / INDEX_NAME)


def ground_truth_index(data_dir: str | Path) -> dict:
    """The validated index.json (``read_index``) of a shard set with KITTI 2015 ground truth; a set of
    clips without GT (a raw or video clip set, e.g. ``shards/val`` given for ``shards/kitti2015_val``)
    is a ValueError naming the folder and the kind its index.json gives."""
    data_dir = Path(data_dir)
    try:
        index = read_index(data_dir)
    except FileNotFoundError:
        raise FileNotFoundError(f"{data_dir / INDEX_NAME}: shard index not found") from None
    kind = index.get("kind")
    members = [name for entry in index["shards"] for name in entry.get("member_crc32", {})]
    has_gt = any(name.endswith(f".{GT_MEMBER}") for name in members) if members else kind not in NO_GT_KINDS
    if kind in NO_GT_KINDS or not has_gt:
        what = f"{kind!r} ({NO_GT_KINDS[kind]})" if kind in NO_GT_KINDS else repr(kind or "not given")
        raise ValueError(f"{data_dir}: this shard set has no ground truth (index.json kind {what}, no "
                         f"{GT_MEMBER} members); evaluation needs a KITTI 2015 set written by "
                         f"mmsf shard-kitti2015")
    return index


def shard_frames(data_dir: str | Path) -> list[int]:
    """The multiview frames a KITTI 2015 shard set holds, from its validated index.json (07..11 unless it
    was written with ``--diagnostic-frames``); a set without ground truth is an error
    (``ground_truth_index``)."""
    return [int(f) for f in ground_truth_index(data_dir).get("frames", (7, 8, 9, 10, 11))]
