"""``mmsf infer``: depth and scene flow for a monocular image sequence or video.

Writes ``OUT/predictions.h5``, one row per frame that gets a result (layout in
``mmsf.inference.predictions_h5``): disparity px, depth m, scene flow m (frame t -> t+1), optical flow
px and a validity mask, at the input images' resolution, with the intrinsics, baseline, network resolution,
checkpoint (path, sha256, preset), mmsf version and the source frame names. Optional extras:
``--pictures`` (``OUT/pictures/NNNNNN.png``: input | disparity / optical flow | scene flow),
``--video`` (``OUT/overlay.mp4``), ``--ply`` (``OUT/pointclouds/NNNNNN.ply``; points at the 80 m depth
cap are left out). ``NNNNNN`` is the frame's index in the input. Outputs of an earlier run in ``OUT``
are refused unless ``--overwrite``; a checkpoint with NaN/inf weights, intrinsics out of any sane range
and images too large to decode (``--max-pixels``) are refused before anything is written.

Unless ``--no-motion``: the camera / object motion split of every frame (``mmsf.inference.motion``):
the camera's rotation, translation and pose change, the moving mask, the object motion (residual
scene flow), the reliability verdict and the moving regions with pixels, mean position and speed
(``--fps``, default the video's rate or 10 Hz); the pictures and the video outline the moving regions
with their speed.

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
    parser.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"),
                        help="network arithmetic: bf16 autocast or fp32; auto (default): bf16 on CUDA and on "
                             "CPUs with native bf16 (avx512_bf16 / amx_bf16), else fp32")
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
    parser.add_argument("--max-megapixels", type=float, default=64.0,
                        help="refuse frames larger than this, checked on the image header / video stream "
                             "before decoding (default 64 MP; inference holds ~40 bytes per pixel per "
                             "frame in flight)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the outputs of an earlier run in --out (predictions.h5, the overlay "
                             "video, pictures/, pointclouds/); without it they are refused")
    parser.add_argument("--fps", type=float, default=None,
                        help="frame rate in Hz, for object and camera speeds and the overlay video (default: "
                             "the video's own rate, else 10, KITTI's)")
    parser.add_argument("--no-motion", action="store_true",
                        help="skip the camera / object motion split (camera R, t and pose change, moving "
                             "mask, object motion, moving regions with their speed)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def existing_outputs(out, *, video: str | None, pictures: bool, ply: bool) -> list:
    """Outputs of an earlier run in ``out`` that this run would replace (or mix its own files into)."""
    from pathlib import Path

    out = Path(out)
    found = [out / "predictions.h5"] if (out / "predictions.h5").exists() else []
    if video and (out / video).exists():
        found.append(out / video)
    for folder, wanted in (("pictures", pictures), ("pointclouds", ply)):
        if wanted and (out / folder).is_dir() and any((out / folder).iterdir()):
            found.append(out / folder)
    return found


def run(args: argparse.Namespace) -> int:
    import logging
    from pathlib import Path

    import mmsf
    from mmsf.evaluation import loading
    from mmsf.inference import engine, sources
    from mmsf.inference.motion import check_fps
    from mmsf.utils.device import resolve_device
    from mmsf.utils.signals import sigterm_raises
    from mmsf.wild.camera import UP_TO_SCALE_NOTE, is_up_to_scale

    log = logging.getLogger("mmsf.infer")
    if args.reset_every < 0:
        raise ValueError(f"--reset-every must be >= 0, got {args.reset_every}")
    video_name = f"overlay.{args.video_format}" if args.video else None
    replaced = existing_outputs(args.out, video=video_name, pictures=args.pictures, ply=args.ply)
    if replaced and not args.overwrite:
        more = f", and {len(replaced) - 1} more" if len(replaced) > 1 else ""
        raise ValueError(f"{replaced[0]}: already there (from an earlier run{more}); pass --overwrite to "
                         f"replace it or choose another --out")
    if args.fps is not None:
        try:
            check_fps(args.fps)
        except ValueError:
            raise ValueError(f"--fps must be a positive frame rate in Hz, got {args.fps}") from None
    if args.intrinsics:  # a bad value is an error before anything is loaded (the ranges: at the first frame)
        sources.resolve_intrinsics(intrinsics=args.intrinsics, calib=None, image_hw=None)
    device = resolve_device(args.device)
    # errors about the input (missing, too few frames) come before loading the model
    if not args.max_megapixels > 0:
        raise ValueError(f"--max-megapixels must be > 0, got {args.max_megapixels}")
    source = sources.open_source(args.images, min_frames=sources.MIN_FRAMES["stream"],
                                 max_pixels=int(args.max_megapixels * 1e6))
    model, record = loading.load_model(args.checkpoint, device)
    loading.require_finite_weights(model, record.path, command="infer")
    model = loading.set_precision(model, device, args.precision)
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
        video=out / video_name if video_name else None, ply=args.ply,
        ascii_ply=args.ascii_ply, progress=not args.quiet,
        compression=None if args.h5_compression == "none" else args.h5_compression,
        motion=not args.no_motion, fps=args.fps,
        attrs={"checkpoint": str(record.path.resolve()), "checkpoint_sha256": record.sha256, "preset": preset,
               "precision": model.precision, "mmsf_version": mmsf.__version__},
    )
    with sigterm_raises():  # a terminated run removes its temporary files like an interrupted one
        result = engine.run_inference(model, source, out, hw=hw, device=device, intrinsics=args.intrinsics,
                                      calib=args.calib, options=options)
    if not args.quiet:
        short = (f", the input announced {source.total}" if source.total is not None
                 and result.frames_in < source.total else "")
        print(f"infer ({mode}): {result.frames_out} of {result.frames_in} frame(s){short} -> {result.path} "
              f"({result.frames_in / max(result.seconds, 1e-9):.1f} frames/s)")
        if options.motion and result.frames_out:
            print(f"motion split: {1e3 * result.motion_seconds / result.frames_out:.0f} ms per frame "
                  "(in the post thread, beside the network; --no-motion skips it)")
    return 0
