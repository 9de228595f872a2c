"""Inputs of the WSVD curation: clip lists (our JSON manifest or the released WSVD pickles, read with a
restricted unpickler) and stereo frames from side-by-side videos or pre-extracted frame folders.

Frame folders follow the released Multi-Mono-SF WSVD loader: ``<root>/data/<video_id>/<frame:06d>_l.jpg``
and ``_r.jpg``. Videos are ``<dir>/<video_id>.<ext>`` side by side, left view = left half (as WSVD); an
odd width loses its last column.
"""

from __future__ import annotations

import io
import json
import math
import pickle
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import jsonschema
import numpy as np

from mmsf.utils.io import read_bounded

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".webm", ".mov")

# Our clip manifest: a list of videos, each with its clips (frame indices of the video, any gaps).
CLIP_MANIFEST_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "mmsf WSVD clip manifest",
    "type": "array",
    "items": {
        "type": "object",
        "additionalProperties": False,
        "required": ["video_id", "clips"],
        "properties": {
            "video_id": {"type": "string", "pattern": "^[A-Za-z0-9_-]+$"},
            "clips": {"type": "array", "items": {
                "type": "object", "additionalProperties": False, "required": ["frames"],
                "properties": {
                    "frames": {"type": "array", "minItems": 1, "items": {"type": "integer", "minimum": 0}},
                    "label": {"type": "integer"},
                }}},
        },
    },
}

# The only globals a WSVD pickle (lists/dicts of str, int and numpy int arrays) needs; anything else
# (os.system, builtins.eval, ...) is refused before it is called. numpy 1.x and 2.x module names.
ALLOWED_GLOBALS = frozenset({
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),  # protocol 5
    # protocol-2 pickles made by Python 3 rebuild the array bytes as _codecs.encode(str, "latin1"):
    # it only turns a string into bytes
    ("_codecs", "encode"),
})


# Bounds on a clip list (ours or a WSVD pickle), far above the released lists (WSVD: ~11k clips,
# ~10^6 frame indices, a few MB) and far below what would exhaust memory.
MAX_CLIP_BYTES = 64 << 20
MAX_CLIP_ITEMS = 10_000_000
MAX_CLIP_DEPTH = 16


@dataclass(frozen=True)
class VideoClip:
    video_id: str
    index: int  # position of the clip in its video's clip list
    frames: tuple[int, ...]  # frame indices of the video
    label: int = 1  # WSVD's label (1 | -1); kept in the report, not used (as the released loader)


def _bounded_reconstruct(reconstruct):
    """numpy's ``_reconstruct(cls, shape, dtype)`` allocates ``shape`` before any data arrives: a pickle
    of a few bytes could ask for terabytes. Refuse shapes beyond the item budget."""
    def checked(cls, shape, dtype):
        dims = shape if isinstance(shape, tuple) else (shape,)
        if not all(isinstance(d, int) and d >= 0 for d in dims) or math.prod(dims) > MAX_CLIP_ITEMS:
            raise pickle.UnpicklingError(f"array of shape {shape!r} refused (more than {MAX_CLIP_ITEMS} "
                                         "items)")
        return reconstruct(cls, shape, dtype)

    return checked


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) not in ALLOWED_GLOBALS:
            raise pickle.UnpicklingError(f"global {module}.{name} is not allowed in a WSVD clip pickle")
        found = super().find_class(module, name)
        return _bounded_reconstruct(found) if name == "_reconstruct" else found


def check_bounded(obj, where: str) -> None:
    """Refuse (ValueError naming ``where``) a loaded clip list nesting deeper than ``MAX_CLIP_DEPTH``
    or holding more than ``MAX_CLIP_ITEMS`` values. A pickle may reference one list many times
    (its memo): a few hundred bytes can describe 9^9 values, which every later step (the frame
    arrays, the schema check) would expand; so shared references are counted at every use, and
    the walk stops at the budget (its own cost is bounded by it too)."""
    budget = MAX_CLIP_ITEMS
    stack = [(obj, 0)]
    while stack:
        item, depth = stack.pop()
        if depth > MAX_CLIP_DEPTH:
            raise ValueError(f"{where}: clip list nests deeper than {MAX_CLIP_DEPTH} levels (a WSVD clip "
                             "list is a list of videos, each with clips of frame indices); refusing it")
        if isinstance(item, dict):
            children = [v for kv in item.items() for v in kv]
        elif isinstance(item, list | tuple):
            children = list(item)
        elif isinstance(item, np.ndarray) and item.dtype.hasobject:  # its elements may be lists again
            children = list(item.ravel()) if item.size <= budget else []  # else: over budget below
        else:
            children = []
        budget -= 1 + (item.size if isinstance(item, np.ndarray) else len(children))
        if budget < 0:
            raise ValueError(f"{where}: clip list holds more than {MAX_CLIP_ITEMS} values (shared "
                             "references counted at every use); refusing it")
        stack.extend((c, depth + 1) for c in children)


def load_restricted_pickle(path: Path):
    """Unpickle ``path`` allowing only numpy array reconstruction (latin1: Python 2 pickles too), within
    the size, nesting and item bounds (``MAX_CLIP_BYTES``, ``check_bounded``)."""
    path = Path(path)
    data = read_bounded(path, max_bytes=MAX_CLIP_BYTES, what="clip list")
    try:
        loaded = _RestrictedUnpickler(io.BytesIO(data), encoding="latin1").load()
    except pickle.UnpicklingError as exc:
        raise ValueError(f"{path}: refused or unreadable pickle ({exc})") from None
    except (EOFError, AttributeError, ImportError, IndexError, TypeError, ValueError, MemoryError,
            RecursionError) as exc:
        raise ValueError(f"{path}: unreadable pickle ({exc!r})") from None
    check_bounded(loaded, str(path))
    return loaded


def video_id_of(name: str) -> str:
    """A YouTube id without the format suffix WSVD names may carry (``abc.f264`` -> ``abc``)."""
    return str(name).split(".", 1)[0]


def _pickled_clip(clip, where: str) -> dict:
    """``{"frames": [...], "label": int}`` of one clip of a WSVD pickle, its shape checked (a 1-D array
    of frame indices; a single row or column is accepted), the error naming ``where``."""
    if not isinstance(clip, dict) or "frames" not in clip:
        raise ValueError(f"{where}: expected a dict with 'frames', got {type(clip).__name__}")
    frames = np.asarray(clip["frames"])
    if frames.ndim == 2 and 1 in frames.shape:
        frames = frames.ravel()
    if frames.ndim != 1 or frames.dtype.kind not in "iu":
        raise ValueError(f"{where}: 'frames' must be a 1-D array of frame indices, got shape "
                         f"{frames.shape} of {frames.dtype}")
    label = clip.get("label", 1)
    if isinstance(label, np.generic):
        label = label.item()
    if isinstance(label, bool) or not isinstance(label, int):
        raise ValueError(f"{where}: 'label' must be an integer, got {label!r}")
    return {"frames": [int(f) for f in frames], "label": label}


def read_clip_list(path: Path) -> dict[str, list[VideoClip]]:
    """Clips per video id from a JSON manifest (schema-checked) or a WSVD ``*.pkl`` clip pickle."""
    path = Path(path)
    if path.suffix.lower() in (".pkl", ".pickle"):
        raw = load_restricted_pickle(path)
        if not isinstance(raw, list):
            raise ValueError(f"{path}: a WSVD clip pickle is a list of videos, got {type(raw).__name__}")
        records = []
        for i, video in enumerate(raw):
            if not isinstance(video, dict) or "name" not in video or "clips" not in video:
                raise ValueError(f"{path}: video {i} lacks 'name' / 'clips'")
            if not isinstance(video["name"], str) or not isinstance(video["clips"], list | tuple):
                raise ValueError(f"{path}: video {i}: 'name' must be a string and 'clips' a list, got "
                                 f"{type(video['name']).__name__} / {type(video['clips']).__name__}")
            clips = [_pickled_clip(c, f"{path}: video {i} ({video['name']}) clip {j}")
                     for j, c in enumerate(video["clips"])]
            records.append({"video_id": video_id_of(video["name"]), "clips": clips})
    else:
        data = read_bounded(path, max_bytes=MAX_CLIP_BYTES, what="clip manifest")
        try:
            records = json.loads(data.decode("utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: invalid JSON ({exc})") from None
        except RecursionError:
            raise ValueError(f"{path}: clip manifest nests too deeply to parse; refusing it") from None
        check_bounded(records, str(path))
    try:
        jsonschema.validate(records, CLIP_MANIFEST_SCHEMA)
    except jsonschema.ValidationError as exc:
        where = "/".join(str(p) for p in exc.absolute_path)
        raise ValueError(f"{path}: clip manifest invalid at {where or 'top level'}: {exc.message}") from None
    clips: dict[str, list[VideoClip]] = {}
    for record in records:
        vid = record["video_id"]
        if vid in clips:
            raise ValueError(f"{path}: video {vid} listed twice")
        clips[vid] = [VideoClip(vid, i, tuple(c["frames"]), int(c.get("label", 1)))
                      for i, c in enumerate(record["clips"])]
    return clips


# ---------------------------------------------------------------------------------------- sources
@dataclass(frozen=True)
class Frame:
    index: int
    left: np.ndarray  # (H, W, 3) uint8 BGR
    right: np.ndarray
    left_bytes: bytes | None = None  # the source file bytes (frame folders), to store them unchanged
    right_bytes: bytes | None = None


def _decode(data: bytes, name: str) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if image is None:
        raise ValueError(f"{name}: cannot decode image (truncated or not an image)")
    return image


class VideoSource:
    """A side-by-side stereo video read with cv2.VideoCapture (sequentially: seeking is unreliable)."""

    def __init__(self, video_id: str, path: Path):
        self.video_id, self.path = video_id, Path(path)

    def _open(self):
        capture = cv2.VideoCapture(str(self.path))
        if not capture.isOpened():
            raise ValueError(f"{self.path}: cannot open video (unreadable or unsupported codec)")
        return capture

    def frame_indices(self) -> list[int]:
        capture = self._open()
        count = 0
        while capture.grab():
            count += 1
        capture.release()
        if count == 0:
            raise ValueError(f"{self.path}: video has no decodable frames")
        return list(range(count))

    def read(self, indices: list[int]) -> Iterator[Frame]:
        """Frames at ``indices`` (sorted, unique), in order."""
        wanted = sorted(set(indices))
        capture = self._open()
        current = -1
        try:
            for index in wanted:
                while current < index:
                    if not capture.grab():
                        raise ValueError(f"{self.path}: frame {index} requested, the video ends after "
                                         f"{current + 1} frames")
                    current += 1
                ok, image = capture.retrieve()
                if not ok or image is None:
                    raise ValueError(f"{self.path}: cannot decode frame {index}")
                half = image.shape[1] // 2
                yield Frame(index, image[:, :half].copy(), image[:, half:2 * half].copy())
        finally:
            capture.release()


class FrameFolderSource:
    """``<root>/data/<video_id>/<frame:06d>_l.jpg`` + ``_r.jpg`` (the released loader's layout)."""

    def __init__(self, video_id: str, folder: Path):
        self.video_id, self.path = video_id, Path(folder)

    def frame_indices(self) -> list[int]:
        lefts = {int(p.name[:6]) for p in self.path.glob("[0-9]" * 6 + "_l.jpg")}
        rights = {int(p.name[:6]) for p in self.path.glob("[0-9]" * 6 + "_r.jpg")}
        if lefts != rights:
            missing = sorted(lefts ^ rights)[:5]
            raise ValueError(f"{self.path}: left/right frames differ (e.g. frame {missing}): each frame "
                             f"needs <frame:06d>_l.jpg and _r.jpg")
        if not lefts:
            raise ValueError(f"{self.path}: no <frame:06d>_l.jpg / _r.jpg frames")
        return sorted(lefts)

    def read(self, indices: list[int]) -> Iterator[Frame]:
        for index in sorted(set(indices)):
            data = []
            for view in ("l", "r"):
                path = self.path / f"{index:06d}_{view}.jpg"
                try:
                    data.append(path.read_bytes())
                except FileNotFoundError:
                    raise FileNotFoundError(f"{path}: frame not found") from None
            left = _decode(data[0], str(self.path / f"{index:06d}_l.jpg"))
            right = _decode(data[1], str(self.path / f"{index:06d}_r.jpg"))
            if left.shape != right.shape:
                raise ValueError(f"{self.path}: frame {index}: left {left.shape[1]}x{left.shape[0]} and "
                                 f"right {right.shape[1]}x{right.shape[0]} differ")
            yield Frame(index, left, right, data[0], data[1])


def find_sources(*, videos: Path | None = None, frames: Path | None = None
                 ) -> list[VideoSource | FrameFolderSource]:
    """The videos of a folder (``--videos``) or the frame folders of ``<root>/data`` (``--frames``)."""
    if (videos is None) == (frames is None):
        raise ValueError("give exactly one of a video folder and a frame-folder root")
    if videos is not None:
        videos = Path(videos)
        if not videos.is_dir():
            raise FileNotFoundError(f"{videos}: video folder not found")
        paths = sorted(p for p in videos.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
        found: list = [VideoSource(video_id_of(p.name), p) for p in paths]
        where = videos
    else:
        where = Path(frames) / "data"
        if not where.is_dir():
            raise FileNotFoundError(f"{where}: frame folder root not found (expected ROOT/data/<video_id>/)")
        found = [FrameFolderSource(p.name, p) for p in sorted(where.iterdir()) if p.is_dir()]
    ids = [s.video_id for s in found]
    if len(set(ids)) != len(ids):
        raise ValueError(f"{where}: several files give the same video id")
    if not found:
        raise ValueError(f"{where}: no videos found ({', '.join(VIDEO_SUFFIXES)})" if videos is not None
                         else f"{where}: no frame folders found")
    return found
