"""Memorisation study: can the self-supervised recipe learn one clip's independently moving object?

One KITTI 2015-style scene of the synthetic world (rendered here exactly as ``mmsf synth`` renders it:
the same plan, drive scene, images and devkit GT), one clip of it, the experiment's own model builder,
step module (network passes + ``selfsup_loss``), Adam and schedule; the model is trained on that clip
alone and scored on the same scene with the evaluation's own code (``mmsf.evaluation.evaluator``):
D1 / Fl all and fg (``obj_map`` > 0, the moving boxes) against steps, for every setting of a study
YAML (overrides of the base experiment), at every listed network size.

    python studies/memorise.py --study studies/configs/memorise.yaml --out results/study/memorise

writes OUT/study.json (every curve point), OUT/study.md (one table row per setting and size: the
metrics at the end, and the first step at which Fl-fg fell below 100 % and below the zero-motion
Fl-fg) and OUT/learning_curve.png (Fl-fg, Fl-all, D1-all against steps, one colour per setting).
Scores: the benchmark's time step (clip 07..11, its last step, 10 -> 11) and, when the clip trained on
is another window, that window's step centred on frame 10 (``mmsf.evaluation.evaluator.predict_batch``).

``--loss-check`` scores the loss itself instead of training: the exact disparity and scene flow of the
clip (``mmsf.synth.oracle``) against the same outputs with the moving objects' scene flow replaced by
the motion a static point there would have (the object "moves with the background"), per loss term and
scale. A loss whose value at the truth is not below the other one is blind to the objects' motion.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
import yaml

from mmsf.config import from_dict, to_dict
from mmsf.data.formats import kitti2015
from mmsf.data.loading.augment import StereoClip
from mmsf.data.loading.batch import collate
from mmsf.data.loading.config import LoaderConfig
from mmsf.data.loading.loader import process_clip
from mmsf.evaluation import evaluator
from mmsf.evaluation.metrics import frame_counts
from mmsf.geometry import sceneflow_to_flow
from mmsf.losses import FinetuneLossConfig, finetune_loss, selfsup_loss
from mmsf.models import build_model
from mmsf.models.outputs import SceneFlowOutput
from mmsf.synth.oracle import exact_sceneflow, output_pyramid
from mmsf.synth.render import render_image, scene_flow_ground_truth
from mmsf.synth.scene import SynthConfig, make_drive_scene
from mmsf.synth.world import plan_world
from mmsf.training.config import ExperimentConfig
from mmsf.training.learning_curve import chart
from mmsf.training.schedule import build_scheduler, detach_disparity_at
from mmsf.training.self_supervised import SelfSupStep
from mmsf.utils.io import atomic_write_text
from mmsf.viz.figures import write_png

REPO = Path(__file__).resolve().parents[1]
STUDY_KEYS = {"base", "world", "scene", "first_frame", "sizes", "steps", "eval_every", "threads", "common",
              "settings"}
COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207),
           (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34)]
BENCHMARK_FIRST = 7  # the benchmark clip is multiview frames 07..11 (mmsf.evaluation.evaluator)


# --------------------------------------------------------------------------------------------------
# the clip


@dataclasses.dataclass(frozen=True)
class SceneClip:
    """A KITTI 2015-style scene of the synthetic world: its drive scene, the raw frame of its frame 10
    and the uint8 BGR frames 07..13 of both views (as the shards hold them) with the devkit GT."""

    scene: object
    centre: int
    clip: StereoClip  # frames 07..13, GT of frame 10


def kitti_scene(world: SynthConfig, index: int):
    """(drive scene, raw frame of frame 10) of KITTI 2015-style scene ``index``: the drive built exactly
    as ``mmsf.synth.world.render_world`` builds it (same plan, drive number, length and anchors)."""
    plan = plan_world(world)
    if not 0 <= index < len(plan.kitti_scenes):
        raise ValueError(f"scene {index}: the world has {len(plan.kitti_scenes)} KITTI 2015-style scenes")
    name, centre = plan.kitti_scenes[index]
    number = plan.drives.index(name) + 1
    anchors = tuple(c for n, c in plan.kitti_scenes if n == name)
    scene = make_drive_scene(seed=world.seed, drive_index=number, num_frames=plan.frames[number - 1],
                             anchor_frames=anchors, height=world.height, width=world.width)
    return scene, centre


def _gt_maps(scene, centre: int) -> dict[str, torch.Tensor]:
    """The devkit GT of frame ``centre`` through the KITTI PNG codecs (the shards' exact values)."""
    gt = scene_flow_ground_truth(scene, centre)
    out: dict[str, torch.Tensor] = {}
    for name, valid in (("disp_occ_0", gt.disp_occ_0), ("disp_noc_0", gt.disp_noc_0)):
        d, v = kitti2015.decode_disp_png(kitti2015.encode_disp_png(gt.disp_0, valid), name)
        out[name], out[f"{name}_valid"] = torch.from_numpy(d)[None], torch.from_numpy(v)[None]
    for name, valid in (("disp_occ_1", gt.disp_occ_1), ("disp_noc_1", gt.disp_noc_1)):
        d, v = kitti2015.decode_disp_png(kitti2015.encode_disp_png(gt.disp_1, valid), name)
        out[name], out[f"{name}_valid"] = torch.from_numpy(d)[None], torch.from_numpy(v)[None]
    for name, valid in (("flow_occ", gt.flow_occ), ("flow_noc", gt.flow_noc)):
        f, v = kitti2015.decode_flow_png(kitti2015.encode_flow_png(gt.flow, valid), name)
        out[name] = torch.from_numpy(np.ascontiguousarray(f.transpose(2, 0, 1)))
        out[f"{name}_valid"] = torch.from_numpy(v)[None]
    obj = kitti2015.decode_obj_map(kitti2015.encode_obj_map(gt.obj_map), "obj_map")
    out["obj_map"] = torch.from_numpy(obj.astype(np.int64))[None]
    return out


def scene_clip(world: SynthConfig, index: int) -> SceneClip:
    """Scene ``index`` as the KITTI 2015 shards hold it (frames 07..13, GT of frame 10)."""
    scene, centre = kitti_scene(world, index)
    frames = range(centre - 3, centre + 4)

    def view(right: bool) -> list[np.ndarray]:  # the renderer gives RGB, the decoded PNGs are BGR
        return [cv2.cvtColor(render_image(scene, f, right=right), cv2.COLOR_RGB2BGR) for f in frames]

    k = np.asarray(scene.k, dtype=np.float64)
    clip = StereoClip(view(False), view(True), k.copy(), k.copy(), float(scene.baseline),
                      gt=_gt_maps(scene, centre), k_gt=k.copy())
    return SceneClip(scene=scene, centre=centre, clip=clip)


def clip_batch(sc: SceneClip, *, first: int, frames: int, hw: tuple[int, int], with_gt: bool):
    """A ``ClipBatch`` of ``frames`` frames from multiview frame ``first`` (07..13 are stored), resized to
    ``hw`` by the loader's own ``process_clip`` (no augmentation), with the GT when ``with_gt``."""
    off = first - BENCHMARK_FIRST
    if off < 0 or off + frames > len(sc.clip.left):
        raise ValueError(f"frames {first}..{first + frames - 1} are not all stored (07..13)")
    window = slice(off, off + frames)
    cut = dataclasses.replace(sc.clip, left=sc.clip.left[window], right=sc.clip.right[window],
                              gt=sc.clip.gt if with_gt else None, k_gt=sc.clip.k_gt if with_gt else None)
    cfg = LoaderConfig(frames=frames, height=hw[0], width=hw[1], crop_hw=None, augment=False,
                       shuffle_buffer=0, batch_size=1, num_workers=0, resampled=False, epoch_samples=None,
                       strict=True, seed=0)
    rendered = process_clip(cut, cfg, torch.Generator().manual_seed(0))
    return collate([(rendered, "kitti2015-000000", tuple(range(first, first + frames)))])


# --------------------------------------------------------------------------------------------------
# the loss at the truth (--loss-check)


def _frozen_boxes(scene, frame: int):
    """``scene`` with every box held at its pose of ``frame``: what the world would be if nothing moved."""
    n = scene.num_frames
    boxes = tuple(dataclasses.replace(b, centres=np.repeat(b.centres[frame][None], n, 0),
                                      yaws=np.full(n, b.yaws[frame])) for b in scene.boxes)
    return dataclasses.replace(scene, boxes=boxes)


def exact_outputs(sc: SceneClip, *, first: int, frames: int, hw: tuple[int, int], levels: int):
    """The exact outputs of the clip's centre frames at network size ``hw`` (bilinear, align_corners as
    the loader's resize): {"truth", "static"} -> (SceneFlowOutput, right disparities), plus the moving
    pixels ``(1, S, 1, h, w)`` bool. "static": the moving boxes' scene flow replaced by the scene flow a
    static point on them would have (the objects move with the background); disparities are the truth."""
    scene = sc.scene
    base = sc.centre - 3 + (first - BENCHMARK_FIRST)  # raw frame of the clip's first frame
    fx, b, w0 = float(scene.k[0, 0]), float(scene.baseline), scene.width
    disp, disp_r, maps = [], [], {"truth": ([], []), "static": ([], [])}
    for t in range(base + 1, base + frames - 1):
        z, fwd = exact_sceneflow(scene, t, t + 1)
        _, bwd = exact_sceneflow(scene, t, t - 1)
        z_r, _ = exact_sceneflow(scene, t, t, right=True)
        frozen = _frozen_boxes(scene, t)
        _, fwd_s = exact_sceneflow(frozen, t, t + 1)
        _, bwd_s = exact_sceneflow(frozen, t, t - 1)
        disp.append(fx * b / z / w0)
        disp_r.append(fx * b / z_r / w0)
        for name, (f, bk) in (("truth", (fwd, bwd)), ("static", (fwd_s, bwd_s))):
            maps[name][0].append(f)
            maps[name][1].append(bk)

    def at_hw(arrays) -> torch.Tensor:
        x = torch.tensor(np.stack(arrays), dtype=torch.float32)
        x = x[:, None] if x.ndim == 3 else x
        return F.interpolate(x, size=hw, mode="bilinear", align_corners=True)[None]

    d, d_r = at_hw(disp), at_hw(disp_r)
    out = {}
    for name, (f, bk) in maps.items():
        out[name] = (SceneFlowOutput(disparity=output_pyramid(d, levels),
                                     sceneflow_forward=output_pyramid(at_hw(f), levels),
                                     sceneflow_backward=output_pyramid(at_hw(bk), levels)),
                     output_pyramid(d_r, levels))
    moving = ((at_hw(maps["truth"][0]) - at_hw(maps["static"][0])).norm(dim=2, keepdim=True) > 1e-3)
    return out, moving


PATH = (-0.25, 0.0, 0.25, 0.5, 0.75, 1.0, 1.25)  # scene flow = static + a * (truth - static)
PATH_PARTS = ("sf_photo", "sf_point", "sf_smooth", "sf_outer", "sf")


def loss_path(sc: SceneClip, experiment: ExperimentConfig, *, first: int, hw: tuple[int, int]) -> dict:
    """The scene-flow loss parts (``selfsup_loss``'s, weighted as they enter the total) along the path
    from "the objects move with the background" (a = 0) to the truth (a = 1), only the moving pixels'
    scene flow changing, the true disparity throughout; for all scales together and for each alone.
    -> {"moving_pixels", "path", "scales": {"all"|"0"|..: {part: [value at each a]}}}."""
    frames = experiment.train_data.frames
    loss = experiment.loss
    levels = len(loss.scale_weights)
    batch = clip_batch(sc, first=first, frames=frames, hw=hw, with_gt=False)
    outputs, moving = exact_outputs(sc, first=first, frames=frames, hw=hw, levels=levels)
    (truth, disparity_right), (static, _) = outputs["truth"], outputs["static"]
    factor = {"sf_photo": 1.0, "sf_point": loss.point_weight, "sf_smooth": loss.sf_smooth_weight,
              "sf_outer": loss.outer_flow_weight, "sf": 1.0}
    rows: dict = {"moving_pixels": int(moving.sum()), "path": list(PATH), "scales": {}}
    for s in [None, *range(levels)]:
        weights = loss.scale_weights if s is None else tuple(
            float(loss.scale_weights[s]) if i == s else 0.0 for i in range(levels))
        config = dataclasses.replace(loss, scale_weights=weights)
        row = {part: [] for part in PATH_PARTS}
        for a in PATH:
            def blend(x, y, a=a):
                return [u + a * (v - u) for u, v in zip(x, y)]

            forward = blend(static.sceneflow_forward, truth.sceneflow_forward)
            backward = blend(static.sceneflow_backward, truth.sceneflow_backward)
            output = SceneFlowOutput(disparity=truth.disparity, sceneflow_forward=forward,
                                     sceneflow_backward=backward)
            with torch.no_grad():
                _, parts = selfsup_loss(left=batch.left, right=batch.right, k_left=batch.k_left,
                                        output=output, disparity_right=disparity_right,
                                        baseline=batch.baseline, detach_disparity=True, config=config)
            for part in PATH_PARTS:
                row[part].append(factor[part] * float(parts.get(part, 0.0)))
        rows["scales"]["all" if s is None else str(s)] = row
    return rows


def print_loss_path(rows: dict) -> None:
    """One row per scale and part: the loss at each a minus the loss at a = 0 ("moves with the
    background"); negative from a = 0.25 on means a descent direction towards the truth."""
    print(f"moving pixels (all centre frames): {rows['moving_pixels']}")
    print("| scale | part | " + " | ".join(f"a={a:g}" for a in rows["path"]) + " |")
    print("|---" * (len(rows["path"]) + 2) + "|")
    zero = rows["path"].index(0.0)
    for s, row in rows["scales"].items():
        for part in ("sf_photo", "sf_outer", "sf"):
            values = row[part]
            print(f"| {s} | {part} | " + " | ".join(f"{v - values[zero]:+.4f}" for v in values) + " |")


# --------------------------------------------------------------------------------------------------
# scores


def static_flow(sc: SceneClip) -> np.ndarray:
    """``(H, W, 2)`` optical flow 10 -> 11 at GT resolution if the moving boxes stood still (the flow
    of "the object moves with the background")."""
    scene = sc.scene
    z, sf = exact_sceneflow(_frozen_boxes(scene, sc.centre), sc.centre, sc.centre + 1)
    k = torch.tensor(scene.k, dtype=torch.float64)[None]
    flow = sceneflow_to_flow(torch.from_numpy(sf)[None], torch.from_numpy(z)[None, None], k)
    return flow[0].permute(1, 2, 0).numpy().astype(np.float32)


def scores(model, batch, *, offset: int, flow_static: np.ndarray) -> dict[str, float]:
    """D1 / Fl (occ GT, all and fg, %) of the step centred on frame 10 of the 5-frame window at stored
    frame ``offset`` (0: the benchmark's 07..11, its last step; 1: 08..12, its middle step), the fg flow
    EPE (px) and ``obj_motion``: how much of the object's own motion (truth minus the static flow) the
    predicted flow holds on the fg pixels, least squares (0: moves with the background, 1: the truth)."""
    (pred,) = evaluator.predict_batch(model, batch, flip_pp=False, offset=offset)
    gt = evaluator.frame_gt(batch.gt, 0)
    counts = frame_counts(gt=gt, estimate=pred.estimate())["occ"]
    out = {}
    for metric in ("D1", "Fl"):
        c = counts[metric]  # rows bg, fg, all; columns outliers, pixels, ...
        out[f"{metric}_all"] = 100.0 * c[2, 0] / max(c[2, 1], 1)
        out[f"{metric}_fg"] = 100.0 * c[1, 0] / max(c[1, 1], 1)
    fg = gt.flow_occ_valid & (gt.obj_map > 0)
    own = (gt.flow_occ - flow_static)[fg].astype(np.float64)
    learnt = (pred.flow - flow_static)[fg].astype(np.float64)
    out["EPE_fg"] = float(np.linalg.norm(pred.flow[fg] - gt.flow_occ[fg], axis=-1).mean())
    out["obj_motion"] = float((learnt * own).sum() / max((own * own).sum(), 1e-12))
    return out


# --------------------------------------------------------------------------------------------------
# training on the one clip


def merge(base: dict, overrides: dict) -> dict:
    """``base`` with ``overrides`` merged in (nested dicts); the strict loader rejects unknown keys."""
    out = copy.deepcopy(base)
    for key, value in overrides.items():
        nested = isinstance(value, dict) and isinstance(out.get(key), dict)
        out[key] = merge(out[key], value) if nested else value
    return out


OBJECTIVES = ("selfsup", "supervised", "supervised_epe")


def train_on_clip(experiment: ExperimentConfig, sc: SceneClip, *, hw: tuple[int, int], first: int, steps: int,
                  eval_every: int, objective: str = "selfsup", log=print) -> list[dict]:
    """Train a fresh model of ``experiment`` on the clip from multiview frame ``first`` alone for
    ``steps`` Adam updates; -> the curve: at step 0, every ``eval_every`` steps and at the end, the
    ``scores`` of the benchmark step ("bench_*") and of the middle step of 08..12 ("mid_*"), and the
    mean training loss of the steps since the last point ("loss"). ``objective`` "supervised": the
    fine-tuning loss's supervised terms alone (``finetune_loss`` with a zero self-supervised part) on
    the last step of the benchmark clip, the network's control (can it hold the object's motion at all?);
    "supervised_epe": the same with the plain end-point error as the flow penalty (``flow_penalty: epe``)."""
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    torch.manual_seed(experiment.run.seed)
    model = build_model(experiment.model.preset, **experiment.model.overrides)
    step_module = SelfSupStep(model, loss_config=experiment.loss, amp=False)
    opt = experiment.optimizer
    optimizer = torch.optim.Adam(model.parameters(), lr=opt.lr, betas=opt.betas, eps=opt.eps,
                                 weight_decay=opt.weight_decay)
    schedule = experiment.schedule
    scheduler = build_scheduler(optimizer, milestones=schedule.milestones, gamma=schedule.gamma,
                                warmup_steps=schedule.warmup_steps)
    frames = experiment.train_data.frames
    supervised = objective.startswith("supervised")
    train = clip_batch(sc, first=BENCHMARK_FIRST if supervised else first, frames=frames, hw=hw,
                       with_gt=supervised)
    evaluation = clip_batch(sc, first=BENCHMARK_FIRST, frames=7, hw=hw, with_gt=True)
    flow_static = static_flow(sc)
    curve, losses, started = [], [], time.time()
    for step in range(steps + 1):
        if step % eval_every == 0 or step == steps:
            model.eval()
            with torch.no_grad():
                loss = float(np.mean(losses)) if losses else float("nan")
                point = {"step": step, "loss": loss, "seconds": round(time.time() - started, 1)}
                losses = []
                for prefix, offset in (("bench", 0), ("mid", 1)):
                    point.update({f"{prefix}_{k}": v for k, v in
                                  scores(model, evaluation, offset=offset, flow_static=flow_static).items()})
            curve.append(point)
            log(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in point.items()}))
        if step == steps:
            break
        model.train()
        optimizer.zero_grad(set_to_none=True)
        detach = detach_disparity_at(step=step, detach_steps=experiment.detach_steps)
        if supervised:
            output = model(train.left, train.k_left)
            penalty = "epe" if objective == "supervised_epe" else "robust"
            total, _ = finetune_loss(selfsup_total=train.left.new_zeros(()), output_pp=output, gt=train.gt,
                                     config=FinetuneLossConfig(flow_penalty=penalty))
        else:
            total, _, _ = step_module(train, detach)
        total.backward()
        optimizer.step()
        scheduler.step()
        losses.append(float(total.detach()))
    return curve


# --------------------------------------------------------------------------------------------------
# the study: settings x sizes, table, picture


def load_study(path: Path) -> dict:
    study = yaml.safe_load(path.read_text(encoding="utf-8"))
    if not isinstance(study, dict):
        raise ValueError(f"{path}: a study is a mapping, got {type(study).__name__}")
    unknown = set(study) - STUDY_KEYS
    missing = {"base", "scene", "sizes", "steps", "settings"} - set(study)
    if unknown or missing:
        raise KeyError(f"{path}: unknown keys {sorted(unknown)}, missing keys {sorted(missing)}")
    return study


def size_name(hw) -> str:
    return f"{hw[0]}x{hw[1]}"


def setting_config(study: dict, name: str, *, where: str) -> tuple[ExperimentConfig, str]:
    """The experiment of setting ``name`` (base YAML + common + its overrides, loaded strictly) and its
    objective (the setting's ``objective`` key, default selfsup)."""
    overrides = dict(study["settings"][name] or {})
    objective = overrides.pop("objective", "selfsup")
    base = yaml.safe_load((REPO / study["base"]).read_text(encoding="utf-8"))
    data = merge(merge(base, study.get("common") or {}), overrides)
    return from_dict(ExperimentConfig, data, f"{where} (setting {name})"), objective


def steps_for(study: dict, hw) -> int:
    steps = study["steps"]
    return int(steps[size_name(hw)] if isinstance(steps, dict) else steps)


def world_config(study: dict) -> SynthConfig:
    # the pipeline's world (configs/pipeline.yaml, data.synthetic)
    defaults = dict(seed=0, drives=10, frames=40, kitti2015=40, height=128, width=416)
    return SynthConfig(**{**defaults, **(study.get("world") or {})})


def first_below(curve: list[dict], key: str, level: float) -> int | None:
    return next((p["step"] for p in curve if p["step"] > 0 and p[key] < level), None)


def collect(study: dict, out: Path, zero: dict[str, float]) -> dict:
    result = {"zero_motion": zero, "runs": {}}
    for hw in study["sizes"]:
        for name in study["settings"]:
            path = out / size_name(hw) / f"{name}.json"
            if path.is_file():
                result["runs"][f"{size_name(hw)}/{name}"] = json.loads(path.read_text(encoding="utf-8"))
    return result


def table(result: dict) -> str:
    zero = result["zero_motion"]
    lines = [f"Zero motion on this scene: Fl-all {zero['Fl_all']:.1f}, Fl-fg {zero['Fl_fg']:.1f}.", "",
             "| size | setting | steps | bench D1-all | D1-fg | Fl-all | Fl-fg | EPE-fg px | object motion "
             "| first step Fl-fg < 100 | < zero motion | middle step Fl-fg | middle object motion |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, run in result["runs"].items():
        size, name = key.split("/")
        c = run["curve"]
        last = c[-1]
        below = first_below(c, "bench_Fl_fg", 100.0)
        below_zero = first_below(c, "bench_Fl_fg", zero["Fl_fg"] - 1.0)
        lines.append(
            f"| {size} | {name} | {last['step']} | {last['bench_D1_all']:.1f} | {last['bench_D1_fg']:.1f} | "
            f"{last['bench_Fl_all']:.1f} | {last['bench_Fl_fg']:.1f} | {last['bench_EPE_fg']:.2f} | "
            f"{last['bench_obj_motion']:.2f} | {below if below is not None else '–'} | "
            f"{below_zero if below_zero is not None else '–'} | {last['mid_Fl_fg']:.1f} | "
            f"{last['mid_obj_motion']:.2f} |")
    return "\n".join(lines) + "\n"


def picture(result: dict, path: Path) -> None:
    """Fl-fg, Fl-all, D1-all and the object-motion share against steps; one colour per setting, dashed
    at the second size."""
    names = list(dict.fromkeys(k.split("/")[1] for k in result["runs"]))
    sizes = list(dict.fromkeys(k.split("/")[0] for k in result["runs"]))
    panels = {"bench_Fl_fg": [], "bench_Fl_all": [], "bench_D1_all": [], "bench_obj_motion": []}
    top = 1.0
    for key, run in result["runs"].items():
        size, name = key.split("/")
        x = np.array([p["step"] for p in run["curve"]], float)
        top = max(top, float(x.max()))
        colour = COLOURS[names.index(name) % len(COLOURS)]
        for metric, series in panels.items():
            y = np.array([p[metric] for p in run["curve"]], float)
            series.append((x, y, f"{name} {size}", colour, sizes.index(size) > 0))
    zero = result["zero_motion"]
    title = {"bench_Fl_fg": f"Fl-fg (%), benchmark step; zero motion {zero['Fl_fg']:.1f}",
             "bench_Fl_all": f"Fl-all (%); zero motion {zero['Fl_all']:.1f}", "bench_D1_all": "D1-all (%)",
             "bench_obj_motion": "share of the object's own motion in the predicted flow (1 = truth)"}
    y_range = {"bench_Fl_fg": (0.0, 100.0), "bench_Fl_all": (0.0, 100.0), "bench_D1_all": (0.0, 100.0),
               "bench_obj_motion": (-0.5, 1.5)}
    height = max(340, 60 + 18 * sum(len(s) for s in panels.values()) // len(panels))
    images = [chart(series, title=title[m], x_range=(0.0, top), y_range=y_range[m], size=(height, 1000))
              for m, series in panels.items()]
    write_png(path, np.concatenate(images, axis=0))


def zero_motion(sc: SceneClip) -> dict[str, float]:
    """Fl-all / Fl-fg of a zero flow on the scene (the devkit rule reduces to |gt| > 3 px)."""
    gt = sc.clip.gt
    valid = gt["flow_occ_valid"][0].numpy()
    fg = valid & (gt["obj_map"][0].numpy() > 0)
    bad = np.linalg.norm(gt["flow_occ"].numpy(), axis=0) > 3.0
    return {"Fl_all": 100.0 * (bad & valid).sum() / valid.sum(),
            "Fl_fg": 100.0 * (bad & fg).sum() / max(fg.sum(), 1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--study", type=Path, default=REPO / "studies/configs/memorise.yaml")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--only", nargs="*", default=None, help="run only these settings")
    p.add_argument("--sizes", nargs="*", default=None, help="run only these sizes (HxW)")
    p.add_argument("--steps", type=int, default=None, help="steps per run instead of the study's")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--loss-check", action="store_true",
                   help="score the loss at the truth against 'objects move with the background'; no training")
    p.add_argument("--collect-only", action="store_true", help="only (re)write study.json/.md/.png")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    study = load_study(args.study)
    sizes = [tuple(hw) for hw in study["sizes"] if args.sizes is None or size_name(hw) in args.sizes]
    names = [n for n in study["settings"] if args.only is None or n in args.only]
    sc = scene_clip(world_config(study), int(study["scene"]))
    first = int(study.get("first_frame", BENCHMARK_FIRST))
    if args.loss_check:
        results = {}
        for hw in sizes:
            for name in names:
                experiment, _ = setting_config(study, name, where=str(args.study))
                rows = loss_path(sc, experiment, first=first, hw=hw)
                print(f"\n{size_name(hw)}, setting {name}, clip from frame {first:02d}", flush=True)
                print_loss_path(rows)
                results[f"{size_name(hw)}/{name}"] = rows
        atomic_write_text(args.out / "loss_path.json", json.dumps(results, indent=1))
        return 0
    if not args.collect_only:
        for hw in sizes:
            for name in names:
                path = args.out / size_name(hw) / f"{name}.json"
                steps = args.steps or steps_for(study, hw)
                if path.is_file() and json.loads(path.read_text())["curve"][-1]["step"] >= steps:
                    continue
                experiment, objective = setting_config(study, name, where=str(args.study))
                print(f"--- {size_name(hw)} {name} ({objective}, {steps} steps)", flush=True)
                curve = train_on_clip(experiment, sc, hw=hw, first=first, steps=steps,
                                      eval_every=int(study.get("eval_every", 25)), objective=objective,
                                      log=lambda s: print(s, flush=True))
                record = {"setting": name, "size": list(hw), "objective": objective,
                          "overrides": study["settings"][name] or {}, "experiment": to_dict(experiment),
                          "curve": curve}
                atomic_write_text(path, json.dumps(record, indent=1))
    result = collect(study, args.out, zero_motion(sc))
    atomic_write_text(args.out / "study.json", json.dumps(result, indent=1))
    atomic_write_text(args.out / "study.md", table(result))
    if result["runs"]:
        picture(result, args.out / "learning_curve.png")
    print(table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
