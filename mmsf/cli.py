"""The ``mmsf`` command line: one subcommand per pipeline stage.

Each subcommand lives in ``mmsf/commands/<module>.py`` and exposes two functions:

* ``add_arguments(parser: argparse.ArgumentParser) -> None`` — declares its flags;
* ``run(args: argparse.Namespace) -> int`` — does the work and returns the exit code.

Command modules must import cheaply at top level (no torch, no cv2): heavy imports go inside
``run`` so that ``mmsf --help`` and Snakemake dry runs stay fast.
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import importlib
import logging
import sys

from mmsf import __version__
from mmsf.utils.memory import keep_freed_memory
from mmsf.utils.threads import set_passive_wait_policy

# name -> (module under mmsf.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("synth", "render the synthetic KITTI world (raw archives + KITTI 2015 layout)"),
    "download": ("download", "download archives from a manifest (resume, retries, integrity checks)"),
    "extract": ("extract", "extract verified archives safely into a KITTI raw tree"),
    "validate": ("validate", "validate the drives a split needs; write a JSON report"),
    "split": ("split", "build the scene-level train/validation split manifest"),
    "shard": ("shard", "write 5-frame stereo clips into deterministic WebDataset shards"),
    "shard-kitti2015": ("shard_kitti2015", "write KITTI 2015 (frames 07..11 + all GT) shards"),
    "synth-wsvd": ("synth_wsvd", "render synthetic side-by-side stereo videos with injected defects"),
    "curate-wsvd": ("curate_wsvd", "filter WSVD-style stereo videos into shards + a report of every clip"),
    "train": ("train", "self-supervised training"),
    "finetune": ("finetune", "semi-supervised fine-tuning on KITTI 2015 + raw clips"),
    "evaluate": ("evaluate", "evaluate a checkpoint on KITTI 2015-style shards (D1/D2/Fl/SF)"),
    "evaluate-wild": ("evaluate_wild", "evaluate checkpoints on stereo videos of unknown calibration (GT)"),
    "kitti-eval": ("kitti_eval", "KITTI devkit scene flow metric on any method's PNGs"),
    "export-kitti": ("export_kitti", "write a KITTI benchmark submission (disp_0, disp_1, flow)"),
    "infer": ("infer", "run a checkpoint on an image sequence: depth, scene flow, pictures, .ply"),
    "make-baseline": ("make_baseline", "write the untrained-network or constant baseline as a checkpoint"),
    "import-official": ("import_official", "convert a released Multi-Mono-SF checkpoint"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mmsf", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"mmsf {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module_name, help_text) in COMMANDS.items():
        module = importlib.import_module(f"mmsf.commands.{module_name}")
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    # A fatal signal (e.g. SIGBUS when a memory-mapped input frame is truncated while `mmsf shard`
    # runs, see mmsf.data.shards.tar_writer.map_frame) prints the Python stack instead of just "Bus error".
    with contextlib.suppress(AttributeError, OSError):  # stderr without a file descriptor (captured)
        faulthandler.enable()
    # Before any command imports torch: idle OpenMP threads sleep rather than spin (mmsf.utils.threads).
    set_passive_wait_policy()
    # Freed feature maps stay in the heap for the next step instead of page-faulting back in
    # (mmsf.utils.memory; MMSF_KEEP_FREED_MEMORY=0 turns it off).
    keep_freed_memory()
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args._module.run(args) or 0)
    except (FileNotFoundError, ValueError, RuntimeError, OSError) as exc:
        # Boundary errors already name the file and the problem; show them without a traceback.
        if args.verbose:
            raise
        print(f"mmsf {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
