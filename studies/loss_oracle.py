"""Where the self-supervised scene-flow loss has its optimum, at each network input resolution.

Renders clips of the synthetic world's training drives at each size, with their exact disparity and
scene flow (``mmsf.synth.oracle``), and scores the experiment's scene-flow loss (``parts["sf"]`` of
``mmsf.losses.selfsup_loss``: the photometric, 3D point, smoothness and outer-flow terms, every scale of
the pyramid, the true disparity) on the true scene flow multiplied by a factor s. A loss whose optimum is
the truth has its minimum at s = 1; a minimum below 1 means that training on it shortens the flow
however long it runs. With ``--checkpoint``, the model's own outputs on the same clips (at the
checkpoint's resolution) are scored too, next to the truth's.

    python studies/loss_oracle.py --config configs/experiments/synthetic_selfsup_long.yaml \\
        --sizes 64x208 128x416 256x832 --clips 6 --out results/bench/loss_oracle

prints one table per size (the loss at each s as a ratio to the loss of the truth) and writes OUT.json
and OUT.png (loss / loss of the truth against s, one curve per size).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from common import parse_size  # studies/common.py, beside this script
from tqdm import tqdm

from mmsf.config import load_config
from mmsf.losses import selfsup_loss
from mmsf.models.outputs import SceneFlowOutput
from mmsf.synth.oracle import OracleClip, oracle_clip, output_pyramid
from mmsf.synth.scene import make_drive_scene
from mmsf.training.config import ExperimentConfig

REPO = Path(__file__).resolve().parents[1]
from mmsf.training.learning_curve import chart  # noqa: E402
from mmsf.viz.figures import write_png  # noqa: E402

FACTORS = (0.0, 0.25, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.25, 1.5)
COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189)]


def loss_parts(clip: OracleClip, output: SceneFlowOutput, disparity_right: list[torch.Tensor], loss_config
               ) -> dict[str, float]:
    """The parts of the self-supervised loss of ``output`` on ``clip`` (``selfsup_loss``'s ``parts``)."""
    with torch.no_grad():
        _, parts = selfsup_loss(left=clip.left, right=clip.right, k_left=clip.k, output=output,
                                disparity_right=disparity_right, baseline=clip.baseline,
                                detach_disparity=True, config=loss_config)
    return {key: float(value) for key, value in parts.items()}


def truth_scaled(clip: OracleClip, factor: float, levels: int) -> tuple[SceneFlowOutput, list[torch.Tensor]]:
    output = SceneFlowOutput(disparity=output_pyramid(clip.disparity, levels),
                             sceneflow_forward=output_pyramid(factor * clip.sceneflow_forward, levels),
                             sceneflow_backward=output_pyramid(factor * clip.sceneflow_backward, levels))
    return output, output_pyramid(clip.disparity_right, levels)


def model_outputs(model, clip: OracleClip) -> tuple[SceneFlowOutput, list[torch.Tensor]]:
    """The model's outputs on ``clip`` and its right-view disparities (as the training step)."""
    from mmsf.models.postprocess import flipped_forward
    from mmsf.training.fit import as_float32

    with torch.no_grad():
        output = as_float32(model(clip.left, clip.k))
        right = flipped_forward(model, clip.right, clip.k)
    return output, [d.float() for d in right.disparity]


def with_true_sceneflow(output: SceneFlowOutput, clip: OracleClip, levels: int) -> SceneFlowOutput:
    """``output``'s disparities with the true scene flow: what the best scene flow scores on that depth."""
    return SceneFlowOutput(disparity=output.disparity,
                           sceneflow_forward=output_pyramid(clip.sceneflow_forward, levels),
                           sceneflow_backward=output_pyramid(clip.sceneflow_backward, levels))


def clips_at(size: tuple[int, int], *, seed: int, drives: int, clips: int, frames: int, world_frames: int):
    """``clips`` clips of ``frames`` frames spread over drives 1..``drives`` of the world ``seed``."""
    h, w = size
    out = []
    for i in range(clips):
        drive = 1 + i % drives
        scene = make_drive_scene(seed=seed, drive_index=drive, num_frames=world_frames, anchor_frames=(),
                                 height=h, width=w)
        first = (7 + 11 * (i // drives)) % (world_frames - frames)
        out.append(oracle_clip(scene, first, frames))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path,
                        default=REPO / "configs/experiments/synthetic_selfsup_long.yaml",
                        help="experiment YAML whose loss section is scored")
    parser.add_argument("--sizes", nargs="+", type=parse_size, default=[(64, 208), (128, 416), (256, 832)])
    parser.add_argument("--clips", type=int, default=6, help="clips per size")
    parser.add_argument("--seed", type=int, default=0, help="the synthetic world's seed (the pipeline's: 0)")
    parser.add_argument("--drives", type=int, default=6, help="drives the clips are spread over")
    parser.add_argument("--world-frames", type=int, default=40, help="frames per drive (the pipeline's: 40)")
    parser.add_argument("--factors", nargs="+", type=float, default=list(FACTORS))
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="also score this model's outputs (at its size, which must be in --sizes)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=REPO / "results/bench/loss_oracle")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    experiment = load_config(args.config, ExperimentConfig)
    loss_config = experiment.loss
    levels = len(loss_config.scale_weights)
    frames = experiment.train_data.frames
    model, model_size = None, None
    if args.checkpoint is not None:
        from mmsf.models.checkpoint import load_checkpoint, read_record

        model = load_checkpoint(args.checkpoint).eval()
        data = (read_record(args.checkpoint).config or {}).get("train_data", {})
        model_size = (data["height"], data["width"]) if "height" in data else tuple(args.sizes[0])
        if model_size not in [tuple(s) for s in args.sizes]:
            parser.error(f"{args.checkpoint} was trained at {model_size[0]}x{model_size[1]}: "
                         "add that to --sizes")

    factors = sorted(set(args.factors) | {1.0})
    results = {"config": str(args.config), "clips": args.clips, "factors": factors, "sizes": {}}
    for size in args.sizes:
        clips = clips_at(size, seed=args.seed, drives=args.drives, clips=args.clips, frames=frames,
                         world_frames=args.world_frames)
        per_clip = []
        for clip in tqdm(clips, desc=f"{size[0]}x{size[1]}", leave=False):
            row = {f: loss_parts(clip, *truth_scaled(clip, f, levels), loss_config) for f in factors}
            if model is not None and tuple(size) == tuple(model_size):
                output, disparity_right = model_outputs(model, clip)
                row["model"] = loss_parts(clip, output, disparity_right, loss_config)
                row["model disparity, true scene flow"] = loss_parts(
                    clip, with_true_sceneflow(output, clip, levels), disparity_right, loss_config)
            per_clip.append(row)
        keys = list(factors) + [k for k in per_clip[0] if isinstance(k, str)]
        mean = {str(k): {part: float(np.mean([r[k][part] for r in per_clip])) for part in per_clip[0][k]}
                for k in keys}
        # per clip, the factor of the lowest loss
        best = [min(factors, key=lambda f, r=r: r[f]["sf"]) for r in per_clip]
        results["sizes"][f"{size[0]}x{size[1]}"] = {"mean": mean, "best_factor_per_clip": best}
        truth, truth_dp = mean["1.0"]["sf"], mean["1.0"]["dp"]
        print(f"\n{size[0]}x{size[1]}: losses / the truth's ({args.clips} clips; best s per clip: "
              f"{', '.join(f'{b:g}' for b in best)}); rows: scene flow = s x the truth, true disparity")
        print("| s | sf / truth | sf_photo | sf_point | sf_smooth | sf_outer | dp / truth |")
        print("|---|---|---|---|---|---|---|")
        for k in keys:
            m = mean[str(k)]
            parts = ("sf_photo", "sf_point", "sf_smooth", "sf_outer")
            cells = ([f"{m['sf'] / truth:.3f}"] + [f"{m.get(p, float('nan')):.4f}" for p in parts]
                     + [f"{m['dp'] / truth_dp:.3f}"])
            print(f"| {k} | " + " | ".join(cells) + " |")

    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=1))
    tmp.replace(args.out.with_suffix(".json"))
    series = []
    for i, (name, res) in enumerate(results["sizes"].items()):
        truth = res["mean"]["1.0"]["sf"]
        ys = np.array([res["mean"][str(f)]["sf"] / truth for f in factors])
        series.append((np.array(factors), ys, name, COLOURS[i % len(COLOURS)], False))
    image = chart(series, title="scene-flow loss / the truth's, against flow = s x truth",
                  x_range=(min(factors), max(factors)), x_label="s (flow / true flow)")
    write_png(args.out.with_suffix(".png"), image)
    print(f"\nwrote {args.out.with_suffix('.json')} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
