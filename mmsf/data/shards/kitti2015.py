"""KITTI Scene Flow 2015 as WebDataset shards: frames 07..11 of both views plus every GT map.

Input tree (the three archives extracted side by side; see ``mmsf.data.formats.kitti2015``)::

    ROOT/data_scene_flow/training/{disp_occ_0,disp_occ_1,disp_noc_0,disp_noc_1,flow_occ,flow_noc,obj_map}/%06d_10.png
    ROOT/data_scene_flow_multiview/training/image_2|image_3/%06d_%02d.png   (frames 00..20)
    ROOT/data_scene_flow_calib/training/calib_cam_to_cam/%06d.txt

Sample ``kitti2015-%06d``: ``l0..l4.png`` / ``r0..r4.png`` = multiview frames 07..11 (10 -> 11 is the
benchmark pair, so the 5-frame window ends on it), the GT maps as their original 16-bit PNG bytes
(decode with cv2 ``IMREAD_UNCHANGED``; PIL-based decoders destroy them), ``calib.json`` and
``meta.json`` (with ``kitti_id``).

With ``diagnostic_frames=True`` the sample also stores multiview frames 12 and 13 (``l5, l6``,
``r5, r6``): the benchmark window 07..11 stays the only owned one (training and fine-tuning read it
as before), and ``meta.json`` ``long_window: 7`` lets ``mmsf evaluate`` read 07..13 in one window to
score the same GT pair 10 -> 11 from the middle step of clip 08..12 and the first step of clip
09..13 (``mmsf.evaluation.evaluator``'s diagnostics).
"""

from __future__ import annotations

from pathlib import Path

from mmsf.data.formats.kitti2015 import (
    GT_NAMES,
    NUM_TRAINING,
    TRAIN_IDS,
    VALIDATION_IDS,
    multiview_image_path,
    scene_paths,
)
from mmsf.data.formats.kitti_raw import parse_calib_cam_to_cam
from mmsf.data.shards.index import calib_record, json_bytes, png_size, prepare_out_dir, write_shard_set

FRAMES = (7, 8, 9, 10, 11)

KIND = "kitti2015"  # index.json "kind": a set of one kind never replaces another
# The benchmark window plus the two frames after it (see the module docstring).
DIAGNOSTIC_FRAMES = (7, 8, 9, 10, 11, 12, 13)
# KITTI 2015 ships no date; the image width identifies it (as the released datasets/common.py does).
DATE_BY_WIDTH = {1242: "2011_09_26", 1224: "2011_09_28", 1238: "2011_09_29", 1226: "2011_09_30",
                 1241: "2011_10_03"}


def select_ids(ids: str, num_scenes: int = 200) -> list[int]:
    """``all``, ``train`` (the non-validation ids) or ``val`` (the held-out ids) among ``0..num_scenes-1``.

    KITTI 2015 has 200 training scenes (160 train + 40 val); a smaller set (the synthetic world's)
    declares its size explicitly so that a missing scene in a full set is still an error.
    """
    if not 1 <= num_scenes <= NUM_TRAINING:
        raise ValueError(f"num_scenes must be in 1..{NUM_TRAINING}, got {num_scenes}")
    choices = {"all": list(range(NUM_TRAINING)), "train": list(TRAIN_IDS), "val": list(VALIDATION_IDS)}
    if ids not in choices:
        raise ValueError(f"--ids must be one of {sorted(choices)}, got {ids!r}")
    selected = [i for i in choices[ids] if i < num_scenes]
    if not selected:
        raise ValueError(f"--ids {ids} selects no scene among the first {num_scenes}")
    return selected


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None


def make_kitti2015_sample(root: Path, idx: int, *, frames: tuple[int, ...] = FRAMES) -> dict:
    """The shard sample of training scene ``idx`` (multiview ``frames``: ``FRAMES`` or
    ``DIAGNOSTIC_FRAMES``); every file is checked (structure + CRCs, sizes)."""
    paths = scene_paths(root, idx)
    calib = parse_calib_cam_to_cam(paths["calib"])
    sample = {"__key__": f"kitti2015-{idx:06d}"}
    size = None
    for view, camera in (("l", 2), ("r", 3)):
        for t, frame in enumerate(frames):
            path = multiview_image_path(root, idx, camera, frame)
            data = _read(path)
            got = png_size(data, str(path))
            if size is None:
                size = got
            elif got != size:
                raise ValueError(f"{path}: image is {got[0]}x{got[1]}, frame 07 of the left view is "
                                 f"{size[0]}x{size[1]}")
            sample[f"{view}{t}.png"] = data
    for name in GT_NAMES:
        data = _read(paths[name])
        got = png_size(data, str(paths[name]), bit_depth=None)
        if got != size:
            raise ValueError(f"{paths[name]}: GT is {got[0]}x{got[1]}, the images are {size[0]}x{size[1]}")
        sample[f"{name}.png"] = data
    if tuple(calib.image_size) != tuple(size):
        # the image, not S_rect, defines the size the intrinsics are used at
        calib = type(calib)(calib.k_left, calib.k_right, calib.baseline, tuple(size), calib.source)
    date = DATE_BY_WIDTH.get(size[0], "unknown")
    sample["calib.json"] = json_bytes(calib_record(calib, date))
    meta = {"drive": "kitti2015", "date": date, "frames": list(frames), "window_starts": [0],
            "clip_length": len(FRAMES), "source": "kitti2015", "kitti_id": idx}
    if len(frames) > len(FRAMES):
        meta["long_window"] = len(frames)
    sample["meta.json"] = json_bytes(meta)
    return sample


def write_kitti2015_shards(*, root: Path, ids: str, out_dir: Path, num_shards: int = 8, seed: int = 0,
                           progress: bool = True, kitti_ids: list[int] | None = None,
                           num_scenes: int = 200, diagnostic_frames: bool = False) -> dict:
    """Shard the KITTI 2015 training scenes of ``ids`` (or exactly ``kitti_ids``); returns the index.
    ``diagnostic_frames``: store frames 12 and 13 too (see the module docstring)."""
    root, out_dir = Path(root), Path(out_dir)
    selected = select_ids(ids, num_scenes) if kitti_ids is None else sorted(int(i) for i in kitti_ids)
    for sub in ("data_scene_flow", "data_scene_flow_multiview", "data_scene_flow_calib"):
        if not (root / sub / "training").is_dir():
            raise FileNotFoundError(
                f"{root / sub / 'training'}: folder missing (extract {sub}.zip into {root})")
    prepare_out_dir(out_dir, kind=KIND)
    keys = [f"kitti2015-{i:06d}" for i in selected]
    frames = DIAGNOSTIC_FRAMES if diagnostic_frames else FRAMES
    extra = {"kind": KIND, "ids": ids, "kitti_ids": selected, "clip_length": len(FRAMES),
             "image_format": "png", "config": {"shards": num_shards, "seed": seed}}
    if diagnostic_frames:
        extra["frames"] = list(frames)
    return write_shard_set(out_dir=out_dir, keys=keys,
                           make_sample=lambda i: make_kitti2015_sample(root, selected[i], frames=frames),
                           num_shards=num_shards, seed=seed, extra=extra, progress=progress)
