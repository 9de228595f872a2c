"""``mmsf infer``: depth and scene flow for a monocular image sequence or video.

Writes ``OUT/predictions.h5``, one row per frame that gets a result (layout in
``mmsf.inference.predictions_h5``): disparity px, depth m, scene flow m (frame t -> t+1), optical flow
px and a validity mask, at the input images' resolution, with the intrinsics, baseline, network resolution,
checkpoint (path, sha256, preset), mmsf version and the source frame names. Optional extras:
``--pictures`` (``OUT/pictures/NNNNNN.png``: input | disparity / optical flow | scene flow),
``--video`` (``OUT/overlay.mp4``), ``--ply`` (``OUT/pointclouds/NNNNNN.ply``; points at the 80 m depth
cap are left out). ``NNNNNN`` is the frame's index in the input.

Modes (``mmsf.inference.predictors``): ``stream`` runs the network online, one encoder pass and one time
step per frame with the recurrent states carried over the whole sequence; ``window`` runs the 5-frame
clips of the evaluation protocol (what ``evaluate`` sees), 5 encoder passes and 3 time steps per frame.
The default picks ``stream`` for sequences longer than a clip.
"""

from __future__ import annotations

import argparse

# Measured best on fresh synthetic drives (docs/results.md, "Inference: stream or window mode"): a model
# trained on 5-frame clips has seen recurrent states at most 2 time steps old; resetting every 3 steps
# keeps them in that range (D1 on par with window mode), while states carried on for good drift (D1 27
# -> 75 % after 10-20 frames).
DEFAULT_RESET_EVERY = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="mmsf checkpoint (.ckpt)")
    parser.add_argument("--images", required=True,
                        help="image folder, glob pattern (quoted) or video file (any container cv2 reads)")
    parser.add_argument("--out", required=True, help="output folder (predictions.h5 and the extras)")
    parser.add_argument("--mode", choices=("auto", "stream", "window"), default="auto",
                        help="stream: online, one time step per frame; window: 5-frame clips as evaluate "
                             "runs them; auto (default): window for exactly 5 frames (one clip) or a model "
                             "that cannot stream, else stream")
    parser.add_argument("--reset-every", type=int, default=DEFAULT_RESET_EVERY,
                        help="stream mode: drop the recurrent states every N time steps (0 = never; "
                             f"default {DEFAULT_RESET_EVERY}, the ages of state a 5-frame training clip has)")
    parser.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy in px at the images' resolution")
    parser.add_argument("--calib", default=None, help="KITTI calib_cam_to_cam.txt (P_rect_02)")
    parser.add_argument("--height", type=int, default=None,
                        help="network input height (default: the checkpoint's, else the preset's 256)")
    parser.add_argument("--width", type=int, default=None,
                        help="network input width (default: the checkpoint's, else the preset's 832)")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--pictures", action="store_true", help="also write a PNG panel per frame")
    parser.add_argument("--video", action="store_true", help="also write the overlay video OUT/overlay.mp4")
    parser.add_argument("--video-format", choices=("mp4", "avi"), default="mp4",
                        help="mp4 (MPEG-4, mp4v) or avi (Motion JPEG)")
    parser.add_argument("--h5-compression", choices=("gzip", "lzf", "none"), default="gzip",
                        help="predictions.h5 compression: gzip (default, any HDF5 reader), lzf (faster, "
                             "h5py's filter), none (fastest, largest)")
    parser.add_argument("--ply", action="store_true", help="also write coloured point clouds")
    parser.add_argument("--ascii-ply", action="store_true", help="ASCII instead of binary .ply")
    parser.add_argument("--no-flip-pp", action="store_true",
                        help="skip the flip post-processing (halves the time)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import logging
    from pathlib import Path

    import mmsf
    from mmsf.evaluation import loading
    from mmsf.inference import engine, sources
    from mmsf.utils.device import resolve_device
    from mmsf.wild.camera import UP_TO_SCALE_NOTE, is_up_to_scale

    log = logging.getLogger("mmsf.infer")
    if args.reset_every < 0:
        raise ValueError(f"--reset-every must be >= 0, got {args.reset_every}")
    if args.intrinsics:  # a bad value is an error before anything is loaded
        sources.resolve_intrinsics(intrinsics=args.intrinsics, calib=None, image_hw=(1, 1))
    device = resolve_device(args.device)
    # errors about the input (missing, too few frames) come before loading the model
    source = sources.open_source(args.images, min_frames=sources.MIN_FRAMES["stream"])
    model, record = loading.load_model(args.checkpoint, device)
    preset = getattr(model, "spec", {}).get("preset", "")
    if is_up_to_scale(model):
        log.warning("%s", UP_TO_SCALE_NOTE)
    mode = args.mode
    if mode == "auto":
        # exactly one clip: what evaluate runs; fewer frames: only stream mode gives a result
        mode = "window" if source.total == sources.WINDOW or not hasattr(model, "stream_step") else "stream"
        log.info("mode %s (%s frames, %s)", mode, source.total or "unknown number of",
                 type(model).__name__)
    source.require(sources.MIN_FRAMES[mode], why=f" for --mode {mode}")
    hw = sources.network_resolution(record, height=args.height, width=args.width)
    out = Path(args.out)
    options = engine.InferOptions(
        mode=mode, reset_every=args.reset_every, flip_pp=not args.no_flip_pp, pictures=args.pictures,
        video=out / f"overlay.{args.video_format}" if args.video else None, ply=args.ply,
        ascii_ply=args.ascii_ply, progress=not args.quiet,
        compression=None if args.h5_compression == "none" else args.h5_compression,
        attrs={"checkpoint": str(record.path.resolve()), "checkpoint_sha256": record.sha256, "preset": preset,
               "mmsf_version": mmsf.__version__},
    )
    result = engine.run_inference(model, source, out, hw=hw, device=device, intrinsics=args.intrinsics,
                                  calib=args.calib, options=options)
    if not args.quiet:
        print(f"infer ({mode}): {result.frames_out} of {result.frames_in} frame(s) -> {result.path} "
              f"({result.frames_in / max(result.seconds, 1e-9):.1f} frames/s)")
    return 0
