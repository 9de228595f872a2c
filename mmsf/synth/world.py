"""The synthetic KITTI world: render drives into exactly what KITTI ships (``mmsf synth``).

``render_world(cfg, out_dir)`` writes::

    out_dir/
      raw/2000_01_01_drive_NNNN_sync.zip   -> 2000_01_01/2000_01_01_drive_NNNN_sync/image_0{2,3}/
                                               data/%010d.png + timestamps.txt, and oxts/data/%010d.txt
                                               + dataformat.txt + timestamps.txt (GPS/IMU packets)
      raw/2000_01_01_calib.zip             -> 2000_01_01/calib_cam_to_cam.txt, calib_imu_to_velo.txt,
                                               calib_velo_to_cam.txt
      raw_manifest.tsv                     name, url (relative to out_dir), size, sha256
      scenes/train_scenes.txt, val_scenes.txt, excluded_scenes.txt
      kitti2015/data_scene_flow/training/{image_2,image_3 (_10, _11), disp_occ_0, disp_occ_1,
                disp_noc_0, disp_noc_1, flow_occ, flow_noc, obj_map (_10)}/%06d_XX.png
      kitti2015/data_scene_flow_calib/training/calib_cam_to_cam/%06d.txt
      kitti2015/data_scene_flow_multiview/training/image_{2,3}/%06d_%02d.png   (frames 00..20)
      kitti2015/{data_scene_flow, data_scene_flow_multiview, data_scene_flow_calib}.zip  (training/...)
      kitti2015/train_mapping.txt          devkit format: "<date> <drive> <frame:010d>" per scene
      kitti2015_manifest.tsv

The date 2000_01_01 is fake on purpose. Drives are split ~70 % train / >= 1 val, and the KITTI
2015-style scenes are drawn from "excluded" drives only (the real 25/7/29 logic). Multiview frames
are the raw drive's PNG bytes (frame 10 of scene i = raw frame ``train_mapping[i]``). The OXTS packets
and the two rigid calibrations (``mmsf.synth.gps_imu``) carry the camera path in KITTI's own format,
so the camera motion ground truth is read from the files as from real KITTI raw. Bytes are a
function of the config only: zip members sorted with fixed timestamps, fixed PNG level, seeded RNG.
"""

from __future__ import annotations

import datetime
import functools
import math
import os
import shutil
import tempfile
import zipfile
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from mmsf.data.formats.kitti2015 import encode_disp_png, encode_flow_png, encode_obj_map
from mmsf.data.formats.kitti_raw import write_calib_cam_to_cam
from mmsf.synth.gps_imu import calib_files, drive_oxts_files
from mmsf.synth.render import render_image, scene_flow_ground_truth
from mmsf.synth.scene import MIN_KITTI_FRAMES, SYNTH_DATE, DriveScene, SynthConfig, make_drive_scene
from mmsf.utils.io import atomic_path, atomic_write_bytes, atomic_write_text, file_sha256

__all__ = ["SynthConfig", "WorldPlan", "drive_scene", "plan_world", "render_world", "synthetic_drive_name"]

ZIP_TIME = (1980, 1, 1, 0, 0, 0)
KITTI_TREES = ("data_scene_flow", "data_scene_flow_multiview", "data_scene_flow_calib")
MANIFEST_HEADER = "name\turl\tsize\tsha256\n"


def synthetic_drive_name(number: int) -> str:
    return f"{SYNTH_DATE}_drive_{number:04d}_sync"


@dataclass(frozen=True)
class WorldPlan:
    """Which drives exist, their roles and lengths, and where each KITTI 2015 scene comes from."""

    drives: tuple[str, ...]  # by drive number 1..N
    frames: tuple[int, ...]  # frames per drive (excluded drives are long enough for 21-frame scenes)
    train: tuple[str, ...]
    val: tuple[str, ...]
    excluded: tuple[str, ...]
    kitti_scenes: tuple[tuple[str, int], ...]  # scene i -> (drive, raw frame of its frame 10)


def plan_world(cfg: SynthConfig) -> WorldPlan:
    """Seeded split (~70 % train, >= 1 val, ~15 % excluded when KITTI 2015 scenes are asked for)."""
    rng = np.random.default_rng([cfg.seed, 0])
    names = [synthetic_drive_name(i) for i in range(1, cfg.drives + 1)]
    n_val = max(1, round(0.15 * cfg.drives))
    n_excluded = max(1, round(0.15 * cfg.drives)) if cfg.kitti2015 else 0
    order = [names[i] for i in rng.permutation(cfg.drives)]
    excluded = sorted(order[:n_excluded])
    val = sorted(order[n_excluded : n_excluded + n_val])
    train = sorted(order[n_excluded + n_val :])
    per_drive = math.ceil(cfg.kitti2015 / n_excluded) if n_excluded else 0
    # Excluded drives hold one 21-frame window (frames 00..20 around frame 10) per scene, and the
    # windows do not overlap: otherwise a held-out validation scene would share 20 of its 21 frames
    # with a fine-tuning scene and the validation numbers would measure memorisation.
    long_frames = max(cfg.frames, MIN_KITTI_FRAMES * per_drive)
    frames = tuple(long_frames if n in excluded else cfg.frames for n in names)
    scenes = []
    for j, name in enumerate(excluded):
        count = min(per_drive, cfg.kitti2015 - j * per_drive)
        if count <= 0:
            break
        centres = 10 + MIN_KITTI_FRAMES * np.arange(count)
        scenes += [(name, int(c)) for c in centres]
    # KITTI's ids are not ordered by drive: shuffle so every id range mixes drives and frames.
    scenes = [scenes[i] for i in rng.permutation(len(scenes))]
    return WorldPlan(tuple(names), frames, tuple(train), tuple(val), tuple(excluded), tuple(scenes))


def drive_scene(cfg: SynthConfig, plan: WorldPlan, name: str) -> DriveScene:
    """The scene of drive ``name`` exactly as ``render_world`` renders it (its KITTI 2015 centres
    anchor its moving boxes)."""
    number = plan.drives.index(name) + 1
    anchors = tuple(c for n, c in plan.kitti_scenes if n == name)
    return make_drive_scene(seed=cfg.seed, drive_index=number, num_frames=plan.frames[number - 1],
                            anchor_frames=anchors, height=cfg.height, width=cfg.width)


def _zip_add(zf: zipfile.ZipFile, name: str, data: bytes) -> None:
    """Add a member with fixed metadata; PNGs are stored (already compressed), text deflated."""
    info = zipfile.ZipInfo(name, date_time=ZIP_TIME)
    info.create_system = 3
    info.external_attr = 0o644 << 16
    info.compress_type = zipfile.ZIP_STORED if name.endswith(".png") else zipfile.ZIP_DEFLATED
    zf.writestr(info, data, compresslevel=6)


def encode_png(image: np.ndarray, level: int) -> bytes:
    """PNG bytes of an (H, W, 3) RGB uint8 render at zlib ``level``, as ``mmsf synth`` stores frames."""
    ok, buf = cv2.imencode(
        ".png", np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, level]
    )
    if not ok:
        raise RuntimeError("PNG encoding of a rendered image failed")
    return buf.tobytes()


def _timestamps(drive_number: int, num_frames: int) -> str:
    """KITTI-style ``YYYY-MM-DD HH:MM:SS.nnnnnnnnn`` lines at 10 Hz; drives start 5 minutes apart."""
    start = datetime.datetime(2000, 1, 1) + datetime.timedelta(minutes=5 * (drive_number - 1))
    lines = []
    for f in range(num_frames):
        stamp = start + datetime.timedelta(milliseconds=100 * f)
        lines.append(f"{stamp:%Y-%m-%d %H:%M:%S}.{stamp.microsecond * 1000:09d}")
    return "\n".join(lines) + "\n"


def _render_png(frame: int, *, scene: DriveScene, right: bool, level: int) -> bytes:
    return encode_png(render_image(scene, frame, right=right), level)


def _write_drive_zip(
    path: Path, *, scene: DriveScene, name: str, number: int, level: int, pool: ThreadPoolExecutor, bar
) -> None:
    """Render every frame (left then right, so members come out sorted) into the drive archive.

    Frames render in ``pool``'s threads (numpy and cv2 release the GIL); each frame is independent,
    so the bytes do not depend on the thread count.
    """
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w") as zf:
        for camera, right in (("image_02", False), ("image_03", True)):
            prefix = f"{SYNTH_DATE}/{name}/{camera}"
            job = functools.partial(_render_png, scene=scene, right=right, level=level)
            for f, png in enumerate(pool.map(job, range(scene.num_frames))):
                _zip_add(zf, f"{prefix}/data/{f:010d}.png", png)
                bar.update(1)
            _zip_add(zf, f"{prefix}/timestamps.txt", _timestamps(number, scene.num_frames).encode())
        oxts = drive_oxts_files(scene, number, _timestamps(number, scene.num_frames))
        for member in sorted(oxts):  # "oxts/" sorts after "image_03/": members stay sorted
            _zip_add(zf, f"{SYNTH_DATE}/{name}/{member}", oxts[member].encode())


def _write_zip_from_tree(path: Path, root: Path, members: Iterable[str]) -> None:
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w") as zf:
        for member in sorted(set(members)):
            _zip_add(zf, member, (root / member).read_bytes())


def _calib_bytes(scene: DriveScene) -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "calib_cam_to_cam.txt"
        write_calib_cam_to_cam(
            path, k=scene.k, baseline=scene.baseline, image_size=(scene.width, scene.height)
        )
        return path.read_bytes()


def _write_kitti_scene(
    kitti: Path,
    idx: int,
    *,
    scene: DriveScene,
    drive_zip: Path,
    name: str,
    centre: int,
    calib: bytes,
    members: dict[str, list[str]],
) -> None:
    """Scene ``idx``: multiview frames 00..20 (raw bytes), the _10/_11 pair, exact GT, calib."""
    def put(tree: str, member: str, data: bytes) -> None:
        atomic_write_bytes(kitti / tree / member, data)
        members[tree].append(member)

    with zipfile.ZipFile(drive_zip) as zf:
        for view, camera in ((2, "image_02"), (3, "image_03")):
            for k in range(MIN_KITTI_FRAMES):
                data = zf.read(f"{SYNTH_DATE}/{name}/{camera}/data/{centre - 10 + k:010d}.png")
                put("data_scene_flow_multiview", f"training/image_{view}/{idx:06d}_{k:02d}.png", data)
                if k in (10, 11):
                    put("data_scene_flow", f"training/image_{view}/{idx:06d}_{k}.png", data)
    gt = scene_flow_ground_truth(scene, centre)
    encoded = {
        "disp_occ_0": encode_disp_png(gt.disp_0, gt.disp_occ_0),
        "disp_noc_0": encode_disp_png(gt.disp_0, gt.disp_noc_0),
        "disp_occ_1": encode_disp_png(gt.disp_1, gt.disp_occ_1),
        "disp_noc_1": encode_disp_png(gt.disp_1, gt.disp_noc_1),
        "flow_occ": encode_flow_png(gt.flow, gt.flow_occ),
        "flow_noc": encode_flow_png(gt.flow, gt.flow_noc),
        "obj_map": encode_obj_map(gt.obj_map),
    }
    for folder, data in encoded.items():
        put("data_scene_flow", f"training/{folder}/{idx:06d}_10.png", data)
    put("data_scene_flow_calib", f"training/calib_cam_to_cam/{idx:06d}.txt", calib)


def _write_manifest(path: Path, out_dir: Path, archives: list[Path]) -> None:
    rows = [
        f"{a.name}\t{a.relative_to(out_dir).as_posix()}\t{a.stat().st_size}\t{file_sha256(a)}\n"
        for a in sorted(archives, key=lambda p: p.name)
    ]
    atomic_write_text(path, MANIFEST_HEADER + "".join(rows))


def _write_list(path: Path, names: Iterable[str]) -> None:
    atomic_write_text(path, "".join(f"{n}\n" for n in names))


def render_world(
    cfg: SynthConfig, out_dir: str | os.PathLike, *, progress: bool = True, threads: int = 2
) -> WorldPlan:
    """Render the whole synthetic world described by ``cfg`` into ``out_dir`` (layout: module docstring).

    ``threads`` frames render at once; the output bytes are the same for any thread count.
    """
    if threads < 1:
        raise ValueError(f"render_world: threads must be >= 1, got {threads}")

    out_dir = Path(out_dir)
    plan = plan_world(cfg)
    raw, kitti = out_dir / "raw", out_dir / "kitti2015"
    raw.mkdir(parents=True, exist_ok=True)
    scenes_by_drive: dict[str, list[tuple[int, int]]] = {}
    for idx, (name, centre) in enumerate(plan.kitti_scenes):
        scenes_by_drive.setdefault(name, []).append((idx, centre))
    members: dict[str, list[str]] = {tree: [] for tree in KITTI_TREES}
    for tree in KITTI_TREES:  # stale scenes of an earlier, larger run must not linger in the trees
        shutil.rmtree(kitti / tree, ignore_errors=True)
    archives = []
    calib = b""
    total = 2 * sum(plan.frames) + len(plan.kitti_scenes)
    with (
        tqdm(total=total, unit="img", desc="mmsf synth", disable=not progress) as bar,
        ThreadPoolExecutor(max_workers=threads) as pool,
    ):
        for number, name in enumerate(plan.drives, start=1):
            scene = drive_scene(cfg, plan, name)
            calib = calib or _calib_bytes(scene)  # one date, one rig: every drive has the same calib
            bar.set_postfix_str(name)
            archives.append(raw / f"{name}.zip")
            _write_drive_zip(
                archives[-1],
                scene=scene,
                name=name,
                number=number,
                level=cfg.png_compression,
                pool=pool,
                bar=bar,
            )
            for idx, centre in scenes_by_drive.get(name, []):
                _write_kitti_scene(
                    kitti,
                    idx,
                    scene=scene,
                    drive_zip=archives[-1],
                    name=name,
                    centre=centre,
                    calib=calib,
                    members=members,
                )
                bar.update(1)
    archives.append(raw / f"{SYNTH_DATE}_calib.zip")
    with atomic_path(archives[-1]) as tmp, zipfile.ZipFile(tmp, "w") as zf:
        _zip_add(zf, f"{SYNTH_DATE}/calib_cam_to_cam.txt", calib)
        rigid_calibs = calib_files()
        for member in sorted(rigid_calibs):
            _zip_add(zf, f"{SYNTH_DATE}/{member}", rigid_calibs[member].encode())
    _write_manifest(out_dir / "raw_manifest.tsv", out_dir, archives)
    for split, names in (("train", plan.train), ("val", plan.val), ("excluded", plan.excluded)):
        _write_list(out_dir / "scenes" / f"{split}_scenes.txt", names)
    if plan.kitti_scenes:
        zips = []
        for tree in KITTI_TREES:
            zips.append(kitti / f"{tree}.zip")
            _write_zip_from_tree(zips[-1], kitti / tree, members[tree])
        mapping = [f"{SYNTH_DATE} {name} {centre:010d}" for name, centre in plan.kitti_scenes]
        _write_list(kitti / "train_mapping.txt", mapping)
        _write_manifest(out_dir / "kitti2015_manifest.tsv", out_dir, zips)
    return plan
