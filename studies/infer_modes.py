"""Accuracy of ``mmsf infer``'s two modes over long sequences: KITTI devkit D1 / Fl / SF (occ, all pixels)
and temporal consistency, per position in the sequence, on synthetic drives rendered afresh (a seed the
training world never used) with their exact ground truth.

    .venv/bin/python studies/infer_modes.py --checkpoint results/synthetic/models/selfsup/final.ckpt

Each drive is written as PNGs and run through ``infer_engine.run_inference`` (the code ``mmsf infer``
runs) in window mode and in stream mode with each ``--resets`` value; ``predictions.h5`` is read back and
scored frame by frame. Only frames that window mode also predicts (3 .. N-2) are scored, so every row
covers the same frames. Temporal consistency is the mean over GT-valid pixels p of
``|| sf_t(p) - sf_{t-1}(p - F_gt(p)) ||`` (m) between the results of consecutive frames as the mode writes
them (``mmsf.evaluation.temporal``): how much the scene flow of a point jumps from one frame to the next.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import torch
from common import parse_size  # studies/common.py, beside this script

from mmsf.evaluation import loading as model_and_data
from mmsf.evaluation import metrics
from mmsf.evaluation.temporal import temporal_consistency_sums
from mmsf.inference import engine as infer_engine
from mmsf.inference import sources as inference
from mmsf.synth.render import render_image, scene_flow_ground_truth
from mmsf.synth.scene import make_drive_scene


def frame_gt(gt) -> metrics.FrameGT:
    return metrics.FrameGT(
        disp_occ_0=gt.disp_0, disp_occ_0_valid=gt.disp_occ_0, disp_occ_1=gt.disp_1,
        disp_occ_1_valid=gt.disp_occ_1, disp_noc_0=gt.disp_0, disp_noc_0_valid=gt.disp_noc_0,
        disp_noc_1=gt.disp_1, disp_noc_1_valid=gt.disp_noc_1, flow_occ=gt.flow, flow_occ_valid=gt.flow_occ,
        flow_noc=gt.flow, flow_noc_valid=gt.flow_noc, obj_map=gt.obj_map)


def render_drive(folder: Path, *, seed: int, drive: int, frames: int, hw) -> tuple[np.ndarray, list]:
    scene = make_drive_scene(seed=seed, drive_index=drive, num_frames=frames, anchor_frames=(frames // 2,),
                             height=hw[0], width=hw[1])
    folder.mkdir(parents=True)
    for i in range(frames):
        cv2.imwrite(str(folder / f"{i:06d}.png"), cv2.cvtColor(render_image(scene, i, right=False),
                                                               cv2.COLOR_RGB2BGR))
    return scene.k, [frame_gt(scene_flow_ground_truth(scene, i)) for i in range(frames - 1)]


def bucket_of(index: int, edges: list[int]) -> str:
    for lo, hi in zip(edges[:-1], edges[1:]):
        if lo <= index < hi:
            return f"{lo}-{hi - 1}"
    raise ValueError(index)


def score(path: Path, gts: list, k: np.ndarray, edges: list[int], acc: dict) -> None:
    with h5py.File(path, "r") as f:
        index = f["frame_index"][:]
        fx, baseline = float(k[0, 0]), float(f.attrs["baseline"])
        previous = None
        for row, t in enumerate(index):
            disp, depth, sf, flow = (f[key][row] for key in ("disparity", "depth", "sceneflow",
                                                             "optical_flow"))
            current = (t, sf)
            if t < inference.CENTRE or t >= len(gts):
                previous = current
                continue
            gt = gts[t]
            ones = np.ones(disp.shape, bool)
            with np.errstate(divide="ignore"):
                disp_1 = fx * baseline / (depth + sf[..., 2])
            estimate = metrics.FrameEstimate(disp_0=disp, disp_0_valid=ones, disp_1=disp_1, disp_1_valid=ones,
                                             flow=flow, flow_valid=ones)
            entry = acc.setdefault(bucket_of(int(t), edges), {"devkit": metrics.DevkitAccumulator(),
                                                               "tc": [0.0, 0]})
            entry["devkit"].add(metrics.frame_counts(gt=gt, estimate=estimate))
            if previous is not None and previous[0] == t - 1:
                s, n = temporal_consistency_sums(sf_current=sf, sf_previous=previous[1], gt_flow=gt.flow_occ,
                                                 gt_valid=gt.flow_occ_valid)
                entry["tc"][0] += s
                entry["tc"][1] += n
            previous = current


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--drives", type=int, default=3)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--seed", type=int, default=1000, help="world seed of the test drives")
    parser.add_argument("--image-size", type=parse_size, default=(128, 416))
    parser.add_argument("--resets", default="0,10", help="stream --reset-every values to compare")
    parser.add_argument("--edges", default="3,10,20,40,60", help="frame-index bucket edges")
    parser.add_argument("--flip-pp", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None, help="also write the table as JSON here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device("cpu")
    model, record = model_and_data.load_model(args.checkpoint, device)
    hw = inference.network_resolution(record, height=None, width=None)
    edges = [int(e) for e in args.edges.split(",")]
    edges[-1] = max(edges[-1], args.frames)
    runs = [("window", 0)] + [("stream", int(r)) for r in args.resets.split(",")]
    table: dict = {f"{m} (reset {r})" if m == "stream" else m: {} for m, r in runs}
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="infer_modes_") as tmp:
        for d in range(args.drives):
            folder = Path(tmp) / f"drive{d}"
            k, gts = render_drive(folder, seed=args.seed, drive=d + 1, frames=args.frames, hw=args.image_size)
            intrinsics = f"{k[0, 0]},{k[1, 1]},{k[0, 2]},{k[1, 2]}"
            for (mode, reset), name in zip(runs, table):
                out = Path(tmp) / f"out{d}_{mode}_{reset}"
                source = inference.open_source(str(folder), min_frames=inference.MIN_FRAMES[mode])
                options = infer_engine.InferOptions(mode=mode, reset_every=reset, flip_pp=args.flip_pp,
                                                    progress=False)
                infer_engine.run_inference(model, source, out, hw=hw, device=device, intrinsics=intrinsics,
                                           calib=None, options=options)
                score(out / "predictions.h5", gts, k, edges, table[name])
            print(f"drive {d + 1}/{args.drives} done ({time.perf_counter() - start:.0f} s)", flush=True)
    result = {}
    for name, buckets in table.items():
        result[name] = {}
        for bucket, entry in sorted(buckets.items(), key=lambda kv: int(kv[0].split("-")[0])):
            summary = entry["devkit"].summary()
            tc_sum, tc_n = entry["tc"]
            result[name][bucket] = {m: summary["occ"][m]["all"] for m in ("D1", "Fl", "SF")}
            result[name][bucket]["TC_m"] = tc_sum / tc_n if tc_n else None
    buckets = list(next(iter(result.values())))
    flip = "on" if args.flip_pp else "off"
    print(f"\n{args.checkpoint}: {args.drives} drives x {args.frames} frames at {args.image_size[0]}x"
          f"{args.image_size[1]} (network {hw[0]}x{hw[1]}), flip post-processing {flip}")
    print("| mode | " + " | ".join(f"frames {b}: D1 / Fl / SF (%), TC (m)" for b in buckets) + " |")
    print("|---" * (len(buckets) + 1) + "|")
    for name, rows in result.items():
        cells = [f"{r['D1']:.2f} / {r['Fl']:.2f} / {r['SF']:.2f}, {r['TC_m']:.4f}" for r in rows.values()]
        print(f"| {name} | " + " | ".join(cells) + " |")
    if args.out:
        args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "result": result},
                                       indent=2))


if __name__ == "__main__":
    main()
