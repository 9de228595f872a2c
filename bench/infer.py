"""Benchmark ``mmsf infer``: frames/s of the whole stream-mode run (decoding, network, HDF5 writing and
pictures in their threads) against one bare model time step on the same frames, and against window mode.

    .venv/bin/python bench/infer.py                         # CPU default: 64x208 network, 128x416 frames
    .venv/bin/python bench/infer.py --size 256x832 --image-size 375x1242 --frames 60 --device cuda

Per round the three are run back to back on the same PNG sequence (rounds alternate the order, so a
shared machine's load drifts affect all alike); the ratios are per round, then the median is taken:

* bare: ``model.stream_step`` on frames decoded, resized and on the device beforehand (no flip
  post-processing, nothing written) — the network's cost of one new frame;
* stream: ``infer_engine.run_inference`` in stream mode from PNG files to ``predictions.h5`` (+ the panel
  PNGs with ``--pictures``), no flip post-processing;
* window: the same in window mode (5 encoder passes and 3 time steps per frame).

Each is run in every precision of ``--precisions`` (default fp32 and, where the device has native bf16,
bf16: the network under bf16 autocast as ``mmsf infer --precision bf16`` runs it), all in the same rounds.

Targets: stream / bare >= 0.8, stream / window >= 2.5. Frames/s count input frames; on a short sequence
window mode's 4 warm-up frames (no result before the 5th) flatter it, so the ratio per result frame is
printed as well, and ``--frames 100`` gives the rate of a video.
"""

from __future__ import annotations

import argparse
import copy
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from common import median, parse_size, print_speedups, sync  # bench/common.py

from mmsf.inference import engine as infer_engine
from mmsf.inference import sources as inference
from mmsf.models import build_model
from mmsf.synth.render import render_image
from mmsf.synth.scene import make_drive_scene
from mmsf.utils.memory import keep_freed_memory
from mmsf.utils.precision import device_supports_bf16, with_precision


def write_sequence(folder: Path, *, frames: int, hw: tuple[int, int]) -> np.ndarray:
    """Render a synthetic drive as PNGs; returns its intrinsics."""
    scene = make_drive_scene(seed=11, drive_index=1, num_frames=frames, anchor_frames=(frames // 2,),
                             height=hw[0], width=hw[1])
    for i in range(frames):
        image = render_image(scene, i, right=False)
        cv2.imwrite(str(folder / f"{i:06d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    return scene.k


def bare_steps(model, folder: Path, k_image: np.ndarray, *, hw, device) -> float:
    """Seconds of the bare time steps over the sequence (frames prepared beforehand)."""
    from mmsf.data.formats.kitti_raw import read_image

    images = [read_image(p) for p in sorted(folder.glob("*.png"))]
    k_net = inference.network_intrinsics(k_image, images[0].shape[:2], hw)
    k = torch.as_tensor(k_net, dtype=torch.float32, device=device)[None]
    frames = [inference.resize_frame(torch.from_numpy(im).to(device).permute(2, 0, 1)[None].float() / 255, hw)
              for im in images]
    sync(device)
    start = time.perf_counter()
    state = None
    with torch.inference_mode():
        for frame in frames:
            _, state = model.stream_step(frame, k, state)
    sync(device)
    return time.perf_counter() - start


def engine_run(model, folder: Path, out: Path, k_image, *, hw, device, mode, pictures, compression,
               motion) -> float:
    source = inference.open_source(str(folder), min_frames=inference.MIN_FRAMES[mode])
    options = infer_engine.InferOptions(mode=mode, flip_pp=False, pictures=pictures, progress=False,
                                        compression=compression, motion=motion)
    intrinsics = f"{k_image[0, 0]},{k_image[1, 1]},{k_image[0, 2]},{k_image[1, 2]}"
    sync(device)
    start = time.perf_counter()
    result = infer_engine.run_inference(model, source, out, hw=hw, device=device, intrinsics=intrinsics,
                                        calib=None, options=options)
    sync(device)
    assert result.frames_in == len(list(folder.glob("*.png")))
    assert result.frames_out == result.frames_in - (2 if mode == "stream" else 4)  # warm-up frames
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="mmsf")
    parser.add_argument("--size", type=parse_size, default=(64, 208), help="network input HxW")
    parser.add_argument("--image-size", type=parse_size, default=(128, 416), help="frame HxW")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads on CPU")
    parser.add_argument("--pictures", action="store_true", help="also draw the panel PNG of every frame")
    parser.add_argument("--h5-compression", choices=("gzip", "lzf", "none"), default="gzip")
    parser.add_argument("--no-motion", action="store_true",
                        help="leave out the camera / object motion split of every frame (on in `mmsf infer`)")
    parser.add_argument("--precisions", default=None,
                        help="comma-separated fp32,bf16 (default: both where the device has native bf16)")
    args = parser.parse_args()
    keep_freed_memory()  # as every mmsf command does (mmsf.utils.memory; bench/memory.py)
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.threads)
    precisions = (args.precisions.split(",") if args.precisions
                  else ["fp32", "bf16"] if device_supports_bf16(device) else ["fp32"])
    torch.manual_seed(0)
    base = build_model(args.preset).to(device).eval()
    models = {p: with_precision(copy.deepcopy(base), device, p) for p in precisions}
    with tempfile.TemporaryDirectory(prefix="bench_infer_") as tmp:
        folder = Path(tmp) / "seq"
        folder.mkdir()
        k = write_sequence(folder, frames=args.frames, hw=args.image_size)
        common = dict(hw=args.size, device=device)
        compression = None if args.h5_compression == "none" else args.h5_compression

        def runs():
            fns = {}
            for p, model in models.items():
                fns[f"{p} bare"] = lambda m=model: bare_steps(m, folder, k, **common)
                for mode in ("stream", "window"):
                    fns[f"{p} {mode}"] = lambda m=model, mode=mode, p=p: engine_run(
                        m, folder, Path(tmp) / f"{p}-{mode}", k, mode=mode, pictures=args.pictures,
                        compression=compression, motion=not args.no_motion, **common)
            return fns

        for fn in runs().values():  # warm-up
            fn()
        rounds = []
        for r in range(args.rounds):
            items = list(runs().items())
            order = items if r % 2 == 0 else items[::-1]
            rounds.append({name: fn() for name, fn in order})
    n = args.frames

    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu, {args.threads} thread(s)"
    setting = (f"{args.preset} at {args.size[0]}x{args.size[1]}, frames {args.image_size[0]}x"
               f"{args.image_size[1]}, {n} frames, {args.rounds} rounds, {where}, "
               f"pictures {'on' if args.pictures else 'off'}, motion {'off' if args.no_motion else 'on'}, "
               f"predictions.h5 {args.h5_compression}")
    print(setting)
    print(f"{'frames/s':24s}" + "".join(f"{p:>10s}" for p in precisions))
    for name in ("bare", "stream", "window"):
        print(f"  {name:22s}" + "".join(f"{median(n / rd[f'{p} {name}'] for rd in rounds):10.2f}"
                                        for p in precisions))
    for p in precisions:
        vs_bare = median(rd[f"{p} bare"] / rd[f"{p} stream"] for rd in rounds)
        vs_window = median(rd[f"{p} window"] / rd[f"{p} stream"] for rd in rounds)
        print(f"{p}: stream / bare time step: {vs_bare:.2f}x (target >= 0.8)")
        print(f"{p}: stream / window:         {vs_window:.2f}x (target >= 2.5)")
        # per result: stream mode's first result comes with frame 3, window mode's with frame 5
        per_result = vs_window * (n - 2) / (n - 4)
        print(f"{p}: stream / window, per result frame: {per_result:.2f}x ({n - 2} vs {n - 4} results)")
    if "fp32" in precisions:
        print_speedups(rounds, reference="fp32", others=[p for p in precisions if p != "fp32"],
                       kinds=("bare", "stream"))


if __name__ == "__main__":
    main()
