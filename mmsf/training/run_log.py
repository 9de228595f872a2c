"""What a training run reports: progress bar, TensorBoard, ``train_log.jsonl`` and per-rank sample keys.

Rank 0 owns the progress bar, TensorBoard (``DIR/tensorboard``) and ``DIR/train_log.jsonl`` (one JSON
record per line: ``{"event": "train"|"val"|"start"|"resume"|"end", "step": ..., ...}``). Every rank
appends the keys of the clips it trained on to ``DIR/ranks/rank-NNN.jsonl``, so it can be checked which
data each rank saw. On resume every log is cut back to the resumed step (lines of steps that were
lost with the process are dropped, a half-written last line too) and TensorBoard purges them.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from mmsf.geometry import disp_to_depth, sceneflow_to_flow
from mmsf.utils.io import atomic_write_text
from mmsf.viz.colors import disparity_to_color, flow_to_color

TRAIN_LOG = "train_log.jsonl"


def _truncate_jsonl(path: Path, *, max_step: int) -> None:
    """Keep the records with step <= max_step (and unparseable half-lines out), atomically."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue  # the half-written line of a killed process
        if record.get("step", 0) <= max_step:
            kept.append(line)
    atomic_write_text(path, "".join(f"{line}\n" for line in kept))


class Meter:
    """Running means of named scalars between two log lines."""

    def __init__(self) -> None:
        self._sums: dict[str, float] = {}
        self._counts: dict[str, int] = {}

    def add(self, values: dict[str, float]) -> None:
        for name, value in values.items():
            self._sums[name] = self._sums.get(name, 0.0) + float(value)
            self._counts[name] = self._counts.get(name, 0) + 1

    def pop(self) -> dict[str, float]:
        """The means since the last pop (then reset)."""
        means = {name: total / self._counts[name] for name, total in self._sums.items()}
        self._sums, self._counts = {}, {}
        return means


class RunLogger:
    """Create on every rank; only rank 0 writes the shared logs."""

    def __init__(self, out_dir: Path, *, rank: int, total_steps: int, start_step: int, resumed: bool):
        self.rank = rank
        self.is_main = rank == 0
        self.log_path = out_dir / TRAIN_LOG
        keys_path = out_dir / "ranks" / f"rank-{rank:03d}.jsonl"
        keys_path.parent.mkdir(parents=True, exist_ok=True)
        if resumed:
            _truncate_jsonl(keys_path, max_step=start_step)
            if self.is_main:
                _truncate_jsonl(self.log_path, max_step=start_step)
        elif keys_path.exists():
            keys_path.unlink()
        self._keys = keys_path.open("a", encoding="utf-8")
        self._log = None
        self.writer = None
        self.bar = None
        self._last_time = time.perf_counter()
        self._last_step = start_step
        if self.is_main:
            if not resumed and self.log_path.exists():
                self.log_path.unlink()
            self._log = self.log_path.open("a", encoding="utf-8")
            self.writer = SummaryWriter(
                str(out_dir / "tensorboard"), purge_step=start_step if resumed else None
            )
            self.bar = tqdm(total=total_steps, initial=start_step, desc="train", dynamic_ncols=True)

    def sample_keys(self, step: int, keys: list[str]) -> None:
        """Record which clips this rank used for the update of ``step`` (1-based count after it)."""
        self._keys.write(json.dumps({"step": step, "keys": list(keys)}) + "\n")

    def event(self, event: str, step: int, **fields: Any) -> None:
        if self._log is not None:
            self._log.write(json.dumps({"event": event, "step": step, **fields}, sort_keys=True) + "\n")
            self._log.flush()

    def throughput(self, step: int, clips_per_step: int) -> float:
        """Clips per second since the last call (all ranks together)."""
        now = time.perf_counter()
        rate = (step - self._last_step) * clips_per_step / max(now - self._last_time, 1e-9)
        self._last_time, self._last_step = now, step
        return rate

    def scalars(self, step: int, values: dict[str, float], *, group: str) -> None:
        """TensorBoard ``group/name`` scalars and one jsonl record."""
        if not self.is_main:
            return
        for name, value in values.items():
            self.writer.add_scalar(f"{group}/{name}", value, step)
        self.event(group, step, **values)

    def advance(self, n: int = 1, **postfix: float) -> None:
        if self.bar is not None:
            self.bar.update(n)
            if postfix:
                self.bar.set_postfix({k: f"{v:.4g}" for k, v in postfix.items()}, refresh=False)

    def images(self, step: int, pictures: dict[str, np.ndarray]) -> None:
        """(H, W, 3) uint8 RGB pictures."""
        if self.writer is not None:
            for name, picture in pictures.items():
                self.writer.add_image(f"images/{name}", picture, step, dataformats="HWC")

    def flush(self) -> None:
        self._keys.flush()
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        self._keys.close()
        if self._log is not None:
            self._log.close()
        if self.writer is not None:
            self.writer.close()
        if self.bar is not None:
            self.bar.close()


# --------------------------------------------------------------------------------------------------
# pictures


def prediction_pictures(
    *, image: torch.Tensor, disparity: torch.Tensor, sceneflow: torch.Tensor, intrinsics: torch.Tensor
) -> dict[str, np.ndarray]:
    """Pictures of the last centre frame of sample 0.

    image (3, H, W) in [0, 1]; disparity (1, H, W) as a fraction of width; sceneflow (3, H, W) m;
    intrinsics (3, 3) valid at (H, W). Returns {"image", "disparity", "flow"} (H, W, 3) uint8.
    """
    width = image.shape[-1]
    disp_px = disparity.detach().float()[None] * width
    k = intrinsics.detach().float()[None]
    depth = disp_to_depth(disp_px, k[:, 0, 0])
    flow = sceneflow_to_flow(sceneflow.detach().float()[None], depth, k)[0]
    return {
        "image": (image.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255).astype(np.uint8),
        "disparity": disparity_to_color(disp_px[0, 0].cpu().numpy()),
        "flow": flow_to_color(flow.permute(1, 2, 0).cpu().numpy()),
    }
