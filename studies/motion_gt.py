"""The camera/object motion split fed with the TRUE depth and scene flow of the synthetic world.

For every KITTI 2015-style scene of a synthetic world (frame 10 -> 11), the exact disparity and
forward scene flow of a perfect network (``mmsf.synth.oracle.oracle_clip``) go through
``mmsf.inference.motion.analyse_step``; the camera-motion ground truth is read back from the OXTS
packets and calibrations of the world's raw archives (``mmsf.data.formats.oxts``), the moving
objects from its ``obj_map``. Since the input is exact this isolates the fitting: errors should be
float rounding, the mask exact up to the opening at object borders.

Rows: ``robust`` with the default static threshold and with a tight one (exact input needs no slack),
``all-static fit`` (one weighted least-squares fit over every valid pixel, no robust loop, default
threshold), ``everything static`` (R = I, t = 0, nothing moves); ``GT PNGs``: the world's KITTI 2015
files as ``mmsf evaluate`` reads them (quantised): the split fed their scene flow, and evaluate's
camera-motion reference, the fit to their background pixels (camera columns only). ``--world`` needs
the ``--seed``, ``--drives``, ``--frames``, ``--kitti2015``, ``--height``, ``--width`` it was rendered with.

    python studies/motion_gt.py                       # renders a small world into a temp folder
    python studies/motion_gt.py --world out/synth     # an existing ``mmsf synth`` output
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from mmsf.data.acquire.manifest import read_manifest
from mmsf.data.formats.kitti2015 import read_disp_png, read_flow_png, read_obj_map
from mmsf.data.formats.oxts import camera_poses, step_motion
from mmsf.evaluation.metrics import FrameGT
from mmsf.evaluation.motion import kitti_gt_sceneflow, score_static_baseline, score_step
from mmsf.inference.motion import (
    MotionSettings,
    analyse_step,
    backproject_depth,
    depth_from_disparity,
    fit_camera_motion,
)
from mmsf.synth.oracle import oracle_clip
from mmsf.synth.scene import SYNTH_DATE, SynthConfig
from mmsf.synth.world import drive_scene, plan_world, render_world

ROWS = ("robust, default tau", "robust, exact-input tau", "all-static fit", "everything static",
        "GT PNGs, default tau", "GT PNGs, background fit")
# The default threshold tau(Z) = 0.05 m + 0.01 Z is sized for predicted depth; exact input needs none
# of that slack, and a tight one shows what the fit itself reaches (far slow movers included).
EXACT_INPUT = {"static_threshold": 0.01, "static_threshold_per_metre": 0.001}


def scene_scores(cfg: SynthConfig, world: Path, raw_root: Path, idx: int, *, fps: float,
                 settings: MotionSettings) -> dict[str, dict]:
    """Scores of KITTI 2015-style scene ``idx`` of the world rendered from ``cfg`` into ``world``
    (raw archives extracted under ``raw_root``), one entry per row of ``ROWS``."""
    plan = plan_world(cfg)
    name, centre = plan.kitti_scenes[idx]
    clip = oracle_clip(drive_scene(cfg, plan, name), centre - 1, 3)  # centre frame = the clip's middle
    k = clip.k[0].numpy().astype(np.float64)
    depth = depth_from_disparity(clip.disparity[0, 0, 0], fx=k[0, 0], width=cfg.width,
                                 baseline=float(clip.baseline[0]))
    flow = clip.sceneflow_forward[0, 0].numpy()
    gt = step_motion(camera_poses(raw_root / SYNTH_DATE / name), centre)
    training = world / "kitti2015" / "data_scene_flow" / "training"
    obj_map = read_obj_map(training / "obj_map" / f"{idx:06d}_10.png")
    points = backproject_depth(depth, k)
    truth = dict(gt_rotation=gt[:3, :3], gt_translation=gt[:3, 3], gt_points=points, gt_sceneflow=flow,
                 obj_map=obj_map, gt_valid=(depth >= settings.min_depth) & (depth <= settings.max_depth),
                 fps=fps)
    out = {}
    tight = dataclasses.replace(settings, **EXACT_INPUT)
    all_static = dataclasses.replace(settings, ransac_iterations=0, refine_iterations=0)
    for row, row_settings in zip(ROWS[:3], (settings, tight, all_static)):
        step = analyse_step(depth, flow, k, fps=fps, settings=row_settings)
        cam = step.camera
        scores = score_step(cam.rotation, cam.translation, cam.moving, step.labels,
                            {r.label: r.speed for r in step.regions}, reliable=cam.reliable, **truth)
        out[row] = dataclasses.asdict(scores)
    out[ROWS[3]] = dataclasses.asdict(score_static_baseline(depth.shape, **truth))
    # The KITTI 2015 files as evaluate reads them (disparities 1/256 px, flow 1/64 px): the split fed
    # their scene flow, and evaluate's camera-motion reference (the fit to their background pixels),
    # both scored against the OXTS camera motion. The reference row has no mask: only its camera
    # columns mean anything.
    gt_png = _frame_gt(training, idx)
    png_points, png_flow, png_valid = kitti_gt_sceneflow(gt_png, k, baseline=float(clip.baseline[0]))
    step = analyse_step(png_points[2], png_flow, k, fps=fps, settings=settings, valid=png_valid)
    cam = step.camera
    out[ROWS[4]] = dataclasses.asdict(score_step(
        cam.rotation, cam.translation, cam.moving, step.labels, {r.label: r.speed for r in step.regions},
        reliable=cam.reliable, **truth))
    ref = fit_camera_motion(png_points, png_flow, settings=settings, valid=png_valid & (gt_png.obj_map == 0))
    out[ROWS[5]] = dataclasses.asdict(score_step(
        ref.rotation, ref.translation, np.zeros(depth.shape, bool), np.zeros(depth.shape, np.int32), {},
        reliable=ref.reliable, **truth))
    return out


def _frame_gt(training: Path, idx: int) -> FrameGT:
    maps, name = {}, f"{idx:06d}_10.png"
    for key in ("disp_occ_0", "disp_occ_1", "disp_noc_0", "disp_noc_1"):
        maps[key], maps[f"{key}_valid"] = read_disp_png(training / key / name)
    for key in ("flow_occ", "flow_noc"):
        maps[key], maps[f"{key}_valid"] = read_flow_png(training / key / name)
    maps["obj_map"] = read_obj_map(training / "obj_map" / name)
    return FrameGT(**maps)


def _summary(per_scene: list[dict[str, dict]]) -> dict[str, dict[str, float]]:
    table = {}
    for row in ROWS:
        scenes = [s[row] for s in per_scene]

        def mean(get, scenes=scenes) -> float:
            return float(np.nanmean([get(s) for s in scenes]))

        def worst(get, scenes=scenes) -> float:
            return float(np.nanmax([get(s) for s in scenes]))

        matched = [o["error"] for s in scenes for o in s["speed"]["objects"] if o["region"]]

        table[row] = {
            "t_err_mm": 1e3 * mean(lambda s: s["camera"]["translation"]),
            "t_err_max_mm": 1e3 * worst(lambda s: s["camera"]["translation"]),
            "t_err_rel_%": 100 * mean(lambda s: s["camera"]["translation_relative"]),
            "r_err_deg": mean(lambda s: s["camera"]["rotation"]),
            "iou": mean(lambda s: s["mask"]["iou"]),
            "f1": mean(lambda s: s["mask"]["f1"]),
            "v_err_m/s": mean(lambda s: s["speed"]["mean_error"]),
            "v_err_match": float(np.mean(matched)) if matched else float("nan"),
            "matched": sum(s["speed"]["matched"] for s in scenes),
            "objects": sum(len(s["speed"]["objects"]) for s in scenes),
            "unreliable": sum(not s["reliable"] for s in scenes),
        }
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--world", type=Path, help="an `mmsf synth` output (default: render one)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--drives", type=int, default=4)
    parser.add_argument("--frames", type=int, default=21)
    parser.add_argument("--kitti2015", type=int, default=6)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=416)
    parser.add_argument("--fps", type=float, default=10.0)
    parser.add_argument("--json", type=Path, help="write per-scene scores and the summary here")
    args = parser.parse_args()
    cfg = SynthConfig(seed=args.seed, drives=args.drives, frames=args.frames, kitti2015=args.kitti2015,
                      height=args.height, width=args.width)
    with tempfile.TemporaryDirectory() as tmp:
        world = args.world or Path(tmp) / "world"
        if args.world is None:
            render_world(cfg, world, progress=False)
        raw_root = Path(tmp) / "raw"
        for entry in read_manifest(world / "raw_manifest.tsv"):
            with zipfile.ZipFile(world / entry.url) as zf:
                zf.extractall(raw_root)
        settings = MotionSettings()
        per_scene = [scene_scores(cfg, world, raw_root, i, fps=args.fps, settings=settings)
                     for i in range(len(plan_world(cfg).kitti_scenes))]
    table = _summary(per_scene)
    print(f"{len(per_scene)} scenes, {cfg.height}x{cfg.width}, oracle depth + scene flow, GT from OXTS")
    keys = list(next(iter(table.values())))
    print(f"{'':24s}" + "".join(f"{k:>12.12s}" for k in keys))
    for row, values in table.items():
        print(f"{row:24s}" + "".join(f"{v:12.4g}" for v in values.values()))
    if args.json:
        args.json.write_text(json.dumps({"summary": table, "scenes": per_scene}, indent=1, default=float))


if __name__ == "__main__":
    main()
