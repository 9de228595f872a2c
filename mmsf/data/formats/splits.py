"""Scene-level train / validation split of KITTI raw (or of the synthetic drives).

Inputs are plain scene lists, one drive folder name per line (``data_manifests/kitti_*_scenes.txt``
for KITTI: 25 train, 7 validation and the 29 drives that overlap KITTI Scene Flow 2015; ``mmsf synth``
writes the same format into ``DIR/scenes/{train,val,excluded}_scenes.txt``). The split manifest is::

    {"train": [drive, ...], "val": [...], "excluded": [...],
     "frames": {drive: number of frames}, "root": ROOT}

``frames`` covers the train and validation drives, which must exist under ``ROOT`` (the tree
``ROOT/<date>/<drive>/image_02|image_03/data/*.png``); excluded drives only have to be absent from
the other two lists, they need not be downloaded.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mmsf.data.formats.kitti_raw import DRIVE_RE, read_drive
from mmsf.utils.io import atomic_write_json, read_json, read_lines

SUBSETS = ("train", "val", "excluded")


@dataclass(frozen=True)
class Split:
    """A scene-level split manifest (see the module docstring)."""

    train: tuple[str, ...]
    val: tuple[str, ...]
    excluded: tuple[str, ...]
    frames: dict[str, int]
    root: str

    def drives(self, subset: str) -> tuple[str, ...]:
        """Drives of ``train``, ``val`` or ``all`` (validation then train: the released
        kitti_train_scenes_all.txt order, used for the raw clips of fine-tuning)."""
        if subset == "all":
            return self.val + self.train
        if subset not in ("train", "val"):
            raise ValueError(f"subset must be 'train', 'val' or 'all', got {subset!r}")
        return getattr(self, subset)

    def to_json(self) -> dict:
        return {
            "train": list(self.train),
            "val": list(self.val),
            "excluded": list(self.excluded),
            "frames": dict(self.frames),
            "root": self.root,
        }


def read_scene_list(path: str | Path) -> list[str]:
    """Drive names of a scene list, in file order; blank lines are ignored.

    A malformed name or a duplicate is an error naming the file and the line.
    """
    path = Path(path)
    lines = read_lines(path, what="scene list")
    scenes: list[str] = []
    seen: dict[str, int] = {}
    for number, line in enumerate(lines, 1):
        name = line.strip()
        if not name:
            continue
        if not DRIVE_RE.match(name):
            raise ValueError(f"{path}:{number}: {name!r} is not a drive name (<date>_drive_<NNNN>_sync)")
        if name in seen:
            raise ValueError(f"{path}:{number}: drive {name} listed twice (first on line {seen[name]})")
        seen[name] = number
        scenes.append(name)
    return scenes


def make_split(
    *, train: list[str], val: list[str], excluded: list[str], root: str | Path
) -> Split:
    """Check the lists against each other and against ``root``; count the frames of each drive.

    Raises ``ValueError`` if a drive is in two lists or a list is empty, and ``FileNotFoundError``
    naming the drive and the expected folder if a train or validation drive is missing under ``root``.
    """
    lists = {"train": train, "val": val, "excluded": excluded}
    owner: dict[str, str] = {}
    for subset, drives in lists.items():
        for drive in drives:
            if drive in owner:
                raise ValueError(f"drive {drive} is in both the {owner[drive]} and the {subset} list")
            owner[drive] = subset
    if not train:
        raise ValueError("the train scene list is empty")
    if not val:
        raise ValueError("the validation scene list is empty")
    frames: dict[str, int] = {}
    for drive in [*train, *val]:
        date = DRIVE_RE.match(drive).group(1)
        folder = Path(root) / date / drive
        if not folder.is_dir():
            raise FileNotFoundError(
                f"{owner[drive]} drive {drive} is missing under {root}: no folder {folder}")
        frames[drive] = len(read_drive(root, drive).frames)
    return Split(tuple(train), tuple(val), tuple(excluded), frames, str(root))


def write_split(split: Split, path: str | Path) -> None:
    atomic_write_json(path, split.to_json())


def read_split(path: str | Path) -> Split:
    """Load a split manifest written by ``write_split``; a missing or malformed key names the file."""
    data = read_json(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a split manifest must be a JSON object")
    for key in (*SUBSETS, "frames", "root"):
        if key not in data:
            raise ValueError(f"{path}: split manifest lacks the key {key!r}")
    for key in SUBSETS:
        if not isinstance(data[key], list) or not all(isinstance(d, str) for d in data[key]):
            raise ValueError(f"{path}: {key!r} must be a list of drive names")
    frames = data["frames"]
    if not isinstance(frames, dict) or not all(isinstance(v, int) for v in frames.values()):
        raise ValueError(f"{path}: 'frames' must map drive names to frame counts")
    for key in SUBSETS:
        twice = sorted({d for d in data[key] if data[key].count(d) > 1})
        if twice:
            raise ValueError(f"{path}: {key!r} lists drive(s) {twice} more than once")
    for a, b in (("train", "val"), ("train", "excluded"), ("val", "excluded")):
        shared = sorted(set(data[a]) & set(data[b]))
        if shared:
            raise ValueError(f"{path}: the {a} and {b} scenes overlap in {len(shared)} drive(s): {shared} "
                             f"(a drive belongs to one list; re-run `mmsf split`)")
    missing = [d for d in [*data["train"], *data["val"]] if d not in frames]
    if missing:
        raise ValueError(f"{path}: no frame count for drive(s) {missing}")
    return Split(tuple(data["train"]), tuple(data["val"]), tuple(data["excluded"]), frames, str(data["root"]))
