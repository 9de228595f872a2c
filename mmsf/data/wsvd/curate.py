"""Curation of WSVD-style stereo web videos into training shards (Multi-Mono-SF supplementary,
"Self-Supervised Learning in the Wild": discard videos with low resolution, poor image quality, texts
or watermarks, vertical disparity, lens distortion, narrow baselines; remove black edges; sample every
4th frame and every 2nd sequence).

Per clip (a clip list, or a whole video as one clip): the clip's frames are subsampled (every
``frame_sampling``-th listed frame, as the released loader: list positions, gaps in the indices are
kept), a few sampled frames are analysed (black-border crop box, then the filters of
``mmsf.data.wsvd.filters``), and a kept clip is cut into ``clip_length``-frame sequences starting every
``sequence_sampling``-th sampled frame. Clips with fewer than ``clip_length`` sampled frames are dropped.

Shards follow the raw-KITTI schema (``mmsf.data.shards.index``): a sample stores a run of sampled frames
``l0..lN`` / ``r0..rN`` and owns the sequences listed in meta.json ``window_starts`` (two per sample for
sampling 2 and length 5: 7 frames, next sample 4 frames later, so every frame is stored at most twice).
calib.json holds the *assumed* camera: f = ``focal_px`` (700) and the principal point at the centre
of the cropped image (letterbox bars are padding, not part of the picture the lens formed), KITTI's
0.54 m baseline; meta.json says so (``assumed_intrinsics``, ``assumed_baseline``). Frames are stored
at their cropped video resolution (no resize: the loader resizes and scales K); frame-folder JPEGs
that need no crop are stored unchanged, everything else is encoded (JPEG q95 by default, or PNG).

Videos are analysed one per task (``jobs`` > 1: a spawn-context process pool; fork is unsafe once cv2's
thread pool or tqdm's monitor thread exists in the parent), so each video file is decoded by one worker.
Every worker writes only its own videos' frame files; the results are put back in input order before
anything is written, and OpenCV runs single-threaded for every ``jobs`` (SIFT gathers keypoints from
per-thread buffers, so their order, and with it RANSAC's pick, could depend on the thread count):
the shards, index.json, report and contact sheet are byte-identical for any ``jobs``.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import NoReturn

import cv2
import numpy as np
from tqdm import tqdm

from mmsf.config import to_dict
from mmsf.data.shards.index import json_bytes, prepare_out_dir, write_shard_set
from mmsf.data.shards.tar_writer import scratch_name
from mmsf.data.wsvd import filters
from mmsf.data.wsvd.filters import COMPARISON, FILTER_ORDER, CurationConfig
from mmsf.data.wsvd.report import build_report, check_report_path, write_report
from mmsf.data.wsvd.sources import VideoClip, find_sources, read_clip_list

log = logging.getLogger(__name__)

KIND = "wsvd"  # index.json "kind": a set of one kind never replaces another

def sample_positions(num_frames: int, *, frame_sampling: int) -> list[int]:
    """Positions (into a clip's frame list) of the frames kept by frame sampling."""
    return list(range(0, num_frames, frame_sampling))


def sequence_starts(num_sampled: int, *, clip_length: int, sequence_sampling: int) -> list[int]:
    """Starts (into the sampled frames) of the sequences kept by sequence sampling."""
    return list(range(0, num_sampled - clip_length + 1, sequence_sampling))


def group_runs(starts: list[int], *, clip_length: int, sequence_sampling: int
               ) -> list[tuple[int, int, list[int]]]:
    """Stored runs ``(first, end, window offsets)`` over sampled frames: each run owns
    ``max(1, (L - 1) // S)`` consecutive sequences, so every frame is stored at most twice."""
    per_run = max(1, (clip_length - 1) // sequence_sampling)
    runs = []
    for i in range(0, len(starts), per_run):
        owned = starts[i:i + per_run]
        runs.append((owned[0], owned[-1] + clip_length, [s - owned[0] for s in owned]))
    return runs


def clip_drive_name(clip: VideoClip) -> str:
    """The shard "drive" of a clip: ``<video_id>_c<clip:04d>`` (no dots, so a valid key part)."""
    return f"{clip.video_id}_c{clip.index:04d}"


def assumed_intrinsics(*, width: int, height: int, focal_px: float) -> np.ndarray:
    """The released WSVD loader's camera: f px, principal point at the image centre (W/2, H/2, as
    released; not (W-1)/2)."""
    return np.array([[focal_px, 0.0, width / 2], [0.0, focal_px, height / 2], [0.0, 0.0, 1.0]])


@dataclass
class ClipResult:
    """One clip's verdict; ``measurements[filter] = (value, threshold)``."""

    clip: VideoClip
    sampled_frames: list[int]
    kept: bool = False
    dropped_by: str | None = None
    measurements: dict[str, tuple[float | None, float]] = field(default_factory=dict)
    crop: tuple[int, int, int, int] | None = None  # x0, y0, width, height in the source view
    source_size: tuple[int, int] | None = None  # W, H of a source view
    swapped: bool = False
    runs: list[tuple[int, int, list[int]]] = field(default_factory=list)
    thumbnail: np.ndarray | None = None  # small BGR picture for the contact sheet
    error: str | None = None  # why the video could not be read (dropped_by "unreadable")


def _passes(name: str, value: float | None, threshold: float) -> bool:
    if value is None:
        return False
    return value >= threshold if COMPARISON[name] == ">=" else value <= threshold


def judge_clip(clip: VideoClip, frames: list, cfg: CurationConfig) -> ClipResult:
    """Measure the analysed ``frames`` (``wsvd_sources.Frame``) of ``clip``; decide keep or drop."""
    result = ClipResult(clip, [])
    lefts, rights = [f.left for f in frames], [f.right for f in frames]
    h, w = lefts[0].shape[:2]
    result.source_size = (w, h)
    x0, y0, cw, ch = filters.black_border_box(lefts + rights, black_level=cfg.black_level,
                                              max_fraction=cfg.max_border_fraction)
    result.crop = (x0, y0, cw, ch)
    lefts = [v[y0:y0 + ch, x0:x0 + cw] for v in lefts]
    rights = [v[y0:y0 + ch, x0:x0 + cw] for v in rights]
    greys = [filters.grey(v) for v in lefts]
    m = result.measurements
    # resolution: the smaller of the two ratios to the minimum, so one number says pass/fail
    m["resolution"] = (min(cw / cfg.min_width, ch / cfg.min_height), 1.0)
    m["static_scene"] = (filters.frame_change(greys), cfg.min_frame_change)
    mask = filters.overlay_mask(greys, persistence=cfg.overlay_persistence, max_std=cfg.overlay_max_std)
    m["overlay"] = (float(mask.mean()), cfg.max_overlay_fraction)
    m["blur"] = (filters.sharpness(greys), cfg.min_sharpness)
    matches = filters.match_stereo(lefts, rights, features=cfg.features, ratio=cfg.ratio_test,
                                   ransac_threshold=cfg.ransac_threshold)
    m["stereo_matches"] = (float(len(matches)), float(cfg.min_matches))
    stereo = (filters.stereo_measurements(matches, width=cw, height=ch) if len(matches) >= cfg.min_matches
              else dict.fromkeys(("vertical", "distortion", "narrow_baseline", "swapped")))
    m["vertical"] = (stereo["vertical"], cfg.max_vertical_disparity)
    m["distortion"] = (stereo["distortion"], cfg.max_border_residual)
    m["narrow_baseline"] = (stereo["narrow_baseline"], cfg.min_disparity_range)
    m["swapped"] = (stereo["swapped"], 0.0)
    for name in FILTER_ORDER:
        value, threshold = m[name]
        if _passes(name, value, threshold):
            continue
        if name == "swapped" and cfg.swapped_action == "swap":
            result.swapped = True
            continue
        result.dropped_by = name
        break
    result.kept = result.dropped_by is None
    thumb = lefts[0]
    scale = min(1.0, 180 / thumb.shape[1])  # the contact sheet's tile width
    size = (max(1, round(thumb.shape[1] * scale)), max(1, round(thumb.shape[0] * scale)))
    result.thumbnail = cv2.resize(thumb, size, interpolation=cv2.INTER_AREA)
    return result


def _encode(image: np.ndarray, cfg: CurationConfig, name: str) -> bytes:
    if cfg.image_format == "jpg":
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
    else:
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError(f"{name}: {cfg.image_format} encoding failed")
    return buf.tobytes()


def curate_source(source, clips: list[VideoClip] | None, cfg: CurationConfig,
                  stage: Path) -> list[ClipResult]:
    """Judge every clip of one video (``clips`` None: the whole video is one clip); write the stored
    frames of kept clips into ``stage`` (file names start with the clip's drive name, so videos never
    share a file)."""
    results: list[ClipResult] = []
    indices = source.frame_indices()
    available = set(indices)
    if clips is None:
        clips = [VideoClip(source.video_id, 0, tuple(indices))]
    for clip in clips:
        missing = [f for f in clip.frames if f not in available]
        if missing:
            raise ValueError(f"{source.path}: clip {clip.index} lists frame {missing[0]}, which the video "
                             f"does not have ({len(available)} frames)")
        positions = sample_positions(len(clip.frames), frame_sampling=cfg.frame_sampling)
        sampled = [clip.frames[p] for p in positions]
        if len(sampled) < cfg.clip_length:
            result = ClipResult(clip, sampled, dropped_by="too_short")
            result.measurements["too_short"] = (float(len(sampled)), float(cfg.clip_length))
            results.append(result)
            continue
        pick = np.unique(np.linspace(0, len(sampled) - 1, min(cfg.analysis_frames, len(sampled))).round())
        analysed = list(source.read([sampled[int(i)] for i in pick]))
        result = judge_clip(clip, analysed, cfg)
        result.sampled_frames = sampled
        if result.kept:
            starts = sequence_starts(len(sampled), clip_length=cfg.clip_length,
                                     sequence_sampling=cfg.sequence_sampling)
            result.runs = group_runs(starts, clip_length=cfg.clip_length,
                                     sequence_sampling=cfg.sequence_sampling)
        results.append(result)
    # one sequential read of every stored frame of the kept clips (videos cannot seek reliably)
    wanted = sorted({f for r in results if r.kept for f in r.sampled_frames})
    by_frame: dict[int, list[ClipResult]] = {}
    for r in results:
        if r.kept:
            for f in r.sampled_frames:
                by_frame.setdefault(f, []).append(r)
    for frame in source.read(wanted):
        for r in by_frame[frame.index]:
            x0, y0, cw, ch = r.crop
            full = r.crop == (0, 0, *r.source_size)
            views = {"l": (frame.left, frame.left_bytes), "r": (frame.right, frame.right_bytes)}
            if r.swapped:
                views = {"l": views["r"], "r": views["l"]}
            for view, (image, data) in views.items():
                name = f"{source.path}: frame {frame.index} ({view})"
                if not (full and data is not None and cfg.image_format == "jpg"):
                    data = _encode(np.ascontiguousarray(image[y0:y0 + ch, x0:x0 + cw]), cfg, name)
                (stage / f"{clip_drive_name(r.clip)}_{frame.index:010d}_{view}").write_bytes(data)
    return results


def resolve_jobs(jobs: int) -> int:
    """Worker processes for ``jobs`` (0 = every core this process may run on)."""
    if jobs < 0:
        raise ValueError(f"jobs must be >= 0 (0 = all cores), got {jobs}")
    if jobs > 0:
        return jobs
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _init_worker() -> None:
    cv2.setNumThreads(1)  # one video per process already fills the cores; see the module docstring


@contextlib.contextmanager
def _single_threaded_cv2():
    """cv2 with one thread inside (as the pool's workers), the caller's setting restored after."""
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def _raise_named(source, exc: Exception) -> NoReturn:
    """Raise ``exc`` if its message names the video, else the same kind of error (RuntimeError for
    kinds the CLI does not report) prefixed with the video's path, chained to ``exc``."""
    where = str(source.path)
    if where in str(exc):
        raise exc
    kind = type(exc) if type(exc) in (ValueError, FileNotFoundError, RuntimeError) else RuntimeError
    raise kind(f"{where}: {type(exc).__name__}: {exc}") from exc


def unreadable_results(source, clips: list[VideoClip] | None, exc: Exception) -> list[ClipResult]:
    """The clips of a video that could not be read, each dropped as ``unreadable`` with the error."""
    where = str(source.path)
    message = str(exc) if where in str(exc) else f"{where}: {type(exc).__name__}: {exc}"
    clips = clips if clips is not None else [VideoClip(source.video_id, 0, ())]
    return [ClipResult(clip, [], dropped_by="unreadable", error=message) for clip in clips]


def _video_failed(source, clips, exc: Exception, *, strict: bool) -> list[ClipResult]:
    """strict: raise the error naming the video; else log it and drop the video's clips."""
    if strict:
        _raise_named(source, exc)
    results = unreadable_results(source, clips, exc)
    log.warning("%s: video dropped, it could not be read (%s); --strict makes this an error", source.path,
                results[0].error)
    return results


def _read_errors() -> tuple[type[Exception], ...]:
    """What an unreadable video raises (bad file, codec, missing frames); other errors are bugs."""
    return (ValueError, OSError, RuntimeError, cv2.error)


def _source_size(source) -> int:
    try:
        return source.path.stat().st_size if source.path.is_file() else 0
    except OSError:
        return 0


def analyse_sources(tasks: list[tuple], cfg: CurationConfig, stage: Path, *, jobs: int = 1,
                    progress: bool = True, strict: bool = False) -> list[ClipResult]:
    """``curate_source`` for every ``(source, clips)`` task, ``jobs`` videos at once; the results in task
    order whatever order the workers finish in. A video that cannot be read (unopenable, undecodable
    frames, frames missing) drops its clips as ``unreadable`` with the error, or with ``strict`` is
    raised naming its file."""
    read_errors = _read_errors()

    per_video: list[list[ClipResult] | None] = [None] * len(tasks)
    workers = min(resolve_jobs(jobs), len(tasks))
    with tqdm(total=len(tasks), desc="curate-wsvd", unit="video", disable=not progress) as bar:
        if workers <= 1:
            with _single_threaded_cv2():
                for i, (source, clips) in enumerate(tasks):
                    try:
                        per_video[i] = curate_source(source, clips, cfg, stage)
                    except read_errors as exc:
                        per_video[i] = _video_failed(source, clips, exc, strict=strict)
                    except Exception as exc:
                        _raise_named(source, exc)
                    bar.update()
        else:
            pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                       initializer=_init_worker)
            try:
                # largest files first, so a long video does not start last (load balance only)
                order = sorted(range(len(tasks)), key=lambda i: -_source_size(tasks[i][0]))
                futures = {pool.submit(curate_source, *tasks[i], cfg, stage): i for i in order}
                for future in as_completed(futures):
                    source, clips = tasks[futures[future]]
                    try:
                        per_video[futures[future]] = future.result()
                    except BrokenProcessPool as exc:
                        raise RuntimeError(f"{source.path}: a curate-wsvd worker process died (crash or out "
                                           f"of memory) while this or another of the {workers} videos in "
                                           f"progress was analysed; rerun with jobs 1 to tell which") from exc
                    except read_errors as exc:
                        per_video[futures[future]] = _video_failed(source, clips, exc, strict=strict)
                    except Exception as exc:
                        _raise_named(source, exc)
                    bar.update()
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
    return [r for results in per_video for r in results]


def plan_samples(results: list[ClipResult], cfg: CurationConfig) -> list[dict]:
    """One plan per stored run of every kept clip (key, frames, window offsets, calib, meta)."""
    plans = []
    for r in results:
        if not r.kept:
            continue
        _, _, cw, ch = r.crop
        k = assumed_intrinsics(width=cw, height=ch, focal_px=cfg.focal_px)
        calib = {"k_left": k.tolist(), "k_right": k.tolist(), "baseline": cfg.baseline_m,
                 "image_size": [cw, ch], "date": "wsvd"}
        for first, end, offsets in r.runs:
            frames = r.sampled_frames[first:end]
            meta = {"drive": clip_drive_name(r.clip), "video_id": r.clip.video_id, "clip": r.clip.index,
                    "label": r.clip.label, "frames": frames, "window_starts": offsets,
                    "clip_length": cfg.clip_length, "frame_sampling": cfg.frame_sampling,
                    "sequence_sampling": cfg.sequence_sampling, "crop": list(r.crop),
                    "views_swapped": r.swapped, "assumed_intrinsics": True, "assumed_baseline": True,
                    "source": "wsvd"}
            plans.append({"key": f"{clip_drive_name(r.clip)}-{frames[0]:010d}", "calib": calib, "meta": meta})
    return plans


def curate_wsvd(*, out_dir: Path, report_path: Path, cfg: CurationConfig, videos: Path | None = None,
                frames: Path | None = None, clip_list: Path | None = None, num_shards: int = 4, seed: int = 0,
                jobs: int = 1, progress: bool = True, strict: bool = False) -> dict:
    """Curate the videos (or frame folders) into a shard set at ``out_dir``, ``jobs`` videos at once (0 =
    all cores); write the report (JSON + contact sheet PNG beside it). Returns the report. Raises
    RuntimeError when no clip survives. An unreadable video is a dropped clip (reason in the report),
    or with ``strict`` an error."""
    check_report_path(report_path, out_dir)  # before any work: a bad path would lose the report
    sources = find_sources(videos=videos, frames=frames)
    listed = read_clip_list(clip_list) if clip_list is not None else None
    if listed is not None:
        unknown = sorted(set(listed) - {s.video_id for s in sources})
        if unknown:
            log.warning("%s: %d listed videos are not in the input (e.g. %s); skipped", clip_list,
                        len(unknown), unknown[:3])
        sources = [s for s in sources if s.video_id in listed]
    resolve_jobs(jobs)  # a bad value fails before any work
    out_dir, report_path = Path(out_dir), Path(report_path)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    prepare_out_dir(out_dir, kind=KIND)  # before the analysis, which takes a while
    with tempfile.TemporaryDirectory(prefix=scratch_name(out_dir, "frames") + "-", dir=out_dir.parent) as tmp:
        stage = Path(tmp)
        tasks = [(s, listed[s.video_id] if listed is not None else None) for s in sources]
        results = analyse_sources(tasks, cfg, stage, jobs=jobs, progress=progress, strict=strict)
        plans = plan_samples(results, cfg)
        report = build_report(results, cfg, num_samples=len(plans),
                              inputs={"videos": None if videos is None else str(videos),
                                      "frames": None if frames is None else str(frames),
                                      "clips": None if clip_list is None else str(clip_list)})
        write_report(report, results, report_path)
        if not plans:
            raise RuntimeError(f"no clip passed the filters; see {report_path} (and its .png sheet)")
        ext = cfg.image_format

        def make_sample(i: int) -> dict:
            plan = plans[i]
            sample = {"__key__": plan["key"], "calib.json": json_bytes(plan["calib"]),
                      "meta.json": json_bytes(plan["meta"])}
            drive = plan["meta"]["drive"]
            for t, frame in enumerate(plan["meta"]["frames"]):
                for view in ("l", "r"):
                    sample[f"{view}{t}.{ext}"] = (stage / f"{drive}_{frame:010d}_{view}").read_bytes()
            return sample


        extra = {"kind": KIND, "clip_length": cfg.clip_length, "image_format": ext, "config": to_dict(cfg),
                 "videos": sorted({p["meta"]["video_id"] for p in plans}),
                 "num_windows": sum(len(p["meta"]["window_starts"]) for p in plans)}
        write_shard_set(out_dir=out_dir, keys=[p["key"] for p in plans], make_sample=make_sample,
                        num_shards=num_shards, seed=seed, extra=extra, progress=progress)
    return report
