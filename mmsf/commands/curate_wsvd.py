"""``mmsf curate-wsvd``: filter WSVD-style stereo web videos (or their extracted frame folders) and write
the kept clips as WebDataset shards in the raw-KITTI sample schema, with a report of every clip.

Filters (thresholds in a YAML of ``mmsf.data.wsvd.filters.CurationConfig`` keys, --config): resolution,
static scene, burnt-in text/watermarks, blur, stereo matches, vertical disparity, lens distortion,
narrow baseline, swapped views; black borders are cropped. Every 4th frame, every 2nd sequence.
--jobs N analyses N videos at once (one worker process per video), with byte-identical output.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--videos", type=Path, help="folder of side-by-side stereo videos <video_id>.mp4 "
                                                    "(left view = left half)")
    source.add_argument("--frames", type=Path,
                        help="frame-folder root: ROOT/data/<video_id>/<frame:06d>_l.jpg and _r.jpg "
                             "(the released WSVD loader's layout)")
    parser.add_argument("--clips", type=Path, default=None,
                        help="clip list: our JSON manifest or a released WSVD *_clip_frame_ids.pkl "
                             "(default: each whole video is one clip)")
    parser.add_argument("--out", required=True, type=Path,
                        help="shard set directory (replaced atomically; an existing folder only if it "
                             "holds nothing but an mmsf shard set)")
    parser.add_argument("--report", required=True, type=Path,
                        help="JSON report of every clip (a .json path outside --out); the contact sheet "
                             "goes beside it as .png")
    parser.add_argument("--config", type=Path, default=None,
                        help="YAML of filter thresholds / sampling / assumed camera (default: built-in)")
    parser.add_argument("--shards", type=int, default=4, help="number of tars (default 4)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sample-to-shard permutation")
    parser.add_argument("--jobs", type=int, default=1,
                        help="videos analysed at once in worker processes (default 1; 0 = all cores); the "
                             "output is byte-identical for any value")
    parser.add_argument("--save-config", type=Path, default=None, help="write the resolved config here")
    parser.add_argument("--strict", action="store_true",
                        help="an unreadable video is an error (default: its clips are dropped as "
                             "'unreadable', with the reason in the report)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from mmsf.config import from_dict, save_config
    from mmsf.data.wsvd.curate import curate_wsvd
    from mmsf.data.wsvd.filters import CurationConfig
    from mmsf.data.wsvd.report import check_report_path, sheet_path, summary_text
    from mmsf.utils.safe_yaml import read_yaml_file

    check_report_path(args.report, args.out)
    if args.shards < 1:
        raise ValueError(f"--shards must be >= 1, got {args.shards}")
    if args.jobs < 0:
        raise ValueError(f"--jobs must be >= 0 (0 = all cores), got {args.jobs}")
    cfg = CurationConfig()
    if args.config is not None:  # bounded read: a config is never allowed to exhaust memory
        data = read_yaml_file(args.config)
        cfg = from_dict(CurationConfig, data if data is not None else {}, str(args.config))
    if args.save_config is not None:
        save_config(cfg, args.save_config)
    try:
        report = curate_wsvd(out_dir=args.out, report_path=args.report, cfg=cfg, videos=args.videos,
                             frames=args.frames, clip_list=args.clips, num_shards=args.shards, seed=args.seed,
                             jobs=args.jobs, progress=not args.no_progress, strict=args.strict)
    except RuntimeError:
        from mmsf.utils.io import read_json

        if args.report.is_file():
            print(summary_text(read_json(args.report)))
        raise
    print(summary_text(report))
    print(f"report: {args.report} (contact sheet {sheet_path(args.report)}); shards -> {args.out}")
    return 0
