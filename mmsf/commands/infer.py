"""``mmsf infer``: depth and scene flow for a monocular image sequence or video.

Per output frame N (the window's frame index 3, see ``mmsf.evaluation.inference``) it writes
``OUT/NNNNNN.npz`` (``depth`` m (H, W), ``disparity`` px (H, W), ``sceneflow`` m (H, W, 3) for N -> N+1,
``optical_flow`` px (H, W, 2), ``intrinsics`` (3, 3), ``source`` name), ``OUT/NNNNNN.png`` (input,
disparity, optical flow and scene flow colour side by side) and, with ``--ply``, ``OUT/NNNNNN.ply``
(the back-projected frame coloured by the image; points at the 80 m depth cap are left out).
All maps are at the input images' resolution.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="mmsf checkpoint (.ckpt)")
    parser.add_argument("--images", required=True, help="image folder, glob pattern (quoted) or video file")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy in px at the images' resolution")
    parser.add_argument("--calib", default=None, help="KITTI calib_cam_to_cam.txt (P_rect_02)")
    parser.add_argument("--height", type=int, default=None, help="network input height (default: checkpoint)")
    parser.add_argument("--width", type=int, default=None, help="network input width (default: checkpoint)")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--ply", action="store_true", help="also write coloured point clouds")
    parser.add_argument("--ascii-ply", action="store_true", help="ASCII instead of binary .ply")
    parser.add_argument("--no-flip-pp", action="store_true", help="skip the flip post-processing")
    parser.add_argument("--no-pictures", action="store_true", help="skip the PNG pictures")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _write_outputs(out, index: int, *, name: str, image, k, maps: dict, args) -> None:
    import io

    import numpy as np

    from mmsf import geometry
    from mmsf.utils.io import atomic_write_bytes
    from mmsf.viz import colors, figures, ply

    stem = out / f"{index:06d}"
    buf = io.BytesIO()
    np.savez_compressed(buf, source=np.array(name), intrinsics=k.astype(np.float64), **maps)
    atomic_write_bytes(stem.with_suffix(".npz"), buf.getvalue())
    if not args.no_pictures:
        panels = [
            image,
            colors.disparity_to_color(maps["disparity"]),
            colors.flow_to_color(maps["optical_flow"]),
            colors.sceneflow_to_color(maps["sceneflow"]),
        ]
        labels = [name, "disparity", "optical flow", "scene flow (LAB)"]
        figures.write_png(stem.with_suffix(".png"), figures.grid(panels, labels=labels, columns=2))
    if args.ply:
        # the depth clamp piles far-away pixels (sky) at 80 m; leave them out of the cloud
        points, cols = ply.depth_to_point_cloud(
            depth=maps["depth"], k=k, image=image, max_depth=geometry.DEPTH_MAX * 0.999
        )
        ply.write_ply(stem.with_suffix(".ply"), points=points, colors=cols, binary=not args.ascii_ply)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np
    import torch
    import torch.nn.functional as F
    from tqdm import tqdm

    from mmsf import geometry
    from mmsf.evaluation import evaluator, inference, session

    device = session.resolve_device(args.device)
    frames, total = inference.iter_frames(
        args.images
    )  # errors (missing, < 5 frames) before loading the model
    model, extra = session.load_model(args.checkpoint, device)
    hw = session.network_hw(extra, height=args.height, width=args.width, checkpoint=args.checkpoint)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    k_orig = k_net = None
    written = 0
    progress = tqdm(
        desc="infer", unit="frame", total=None if total is None else total - 4, disable=args.quiet
    )
    for index, window in inference.windows(frames, source=args.images):
        images = [img for _, img in window]
        image_hw = images[0].shape[:2]
        if k_orig is None:
            k_orig = inference.resolve_intrinsics(
                intrinsics=args.intrinsics, calib=args.calib, image_hw=image_hw
            )
            k_net = geometry.resize_intrinsics(k_orig, tuple(image_hw), hw)
        clip = torch.from_numpy(np.stack(images)).to(device).permute(0, 3, 1, 2).float() / 255.0
        clip = F.interpolate(clip, size=hw, mode="bilinear", align_corners=False).unsqueeze(0)
        with torch.inference_mode():
            pred = evaluator.run_model(
                model,
                clip,
                torch.as_tensor(k_net, dtype=torch.float32, device=device)[None],
                flip_pp=not args.no_flip_pp,
            )
            maps = evaluator.to_gt_resolution(
                disparity=pred.disparity[0][:, -1],
                sceneflow=pred.sceneflow_forward[0][:, -1],
                k=torch.as_tensor(k_orig, dtype=torch.float32, device=device)[None],
                gt_hw=tuple(image_hw),
            )
        arrays = {
            "depth": evaluator.to_numpy_hwc(maps["depth"][0]),
            "disparity": evaluator.to_numpy_hwc(maps["disp_0"][0]),
            "sceneflow": evaluator.to_numpy_hwc(maps["sceneflow"][0]),
            "optical_flow": evaluator.to_numpy_hwc(maps["flow"][0]),
        }
        _write_outputs(
            out,
            index,
            name=window[inference.CENTRE][0],
            image=images[inference.CENTRE],
            k=k_orig,
            maps=arrays,
            args=args,
        )
        written += 1
        progress.update(1)
    progress.close()
    if not args.quiet:
        print(f"wrote {written} frame(s) to {out}")
    return 0
