"""The checks every reader of a shard set's ``index.json`` runs first: the type of every field.

Kept free of numpy and webdataset so that the lazy tar reader (``mmsf.data.shards.reader``) imports
it cheaply. Written out by hand rather than with jsonschema: a KITTI raw index lists ~10^5 member
CRCs, which a generic validator checks in seconds, in every loader worker.

A field this module does not know is allowed (a newer writer may add one), one it knows must have
its type; errors name the file and the field (``shards[3].bytes``) and say what came.
"""

from __future__ import annotations

FORMAT = "mmsf-shards-v1"
SHA256_HEX = frozenset("0123456789abcdef")

# field -> type: a type, [type] (list of), {str: type} (mapping of), or a dict of named fields
ENTRY_FIELDS = {"name": str, "samples": [str], "num_samples": int, "bytes": int, "sha256": str,
                "member_crc32": {str: int}}
ENTRY_REQUIRED = ("name", "samples", "bytes", "sha256")
INDEX_FIELDS = {"format": str, "kind": str, "num_samples": int, "num_shards": int, "requested_shards": int,
                "seed": int, "clip_length": int, "run_length": int, "num_windows": int, "image_format": str,
                "subset": str, "ids": str, "kitti_ids": [int], "frames": [int], "videos": [str],
                "drives": {str: int}, "split": {"path": str, "sha256": str}, "config": dict, "shards": list}
INDEX_REQUIRED = ("format", "shards", "num_samples")
_NAMES = {int: "an integer", str: "a string", dict: "an object", list: "a list", type(None): "null",
          float: "a number"}


class ShardIndexError(ValueError):
    """A shard index that does not have the expected fields and types (a ValueError)."""


def _type_name(value) -> str:
    return "a boolean" if isinstance(value, bool) else _NAMES.get(type(value), type(value).__name__)


def _check(value, spec, where: str, path: str) -> None:
    if isinstance(spec, type):
        ok = isinstance(value, spec) and not (spec is int and isinstance(value, bool))
        if not ok:
            raise ShardIndexError(f"{path}: field {where} must be {_NAMES[spec]}, got {_type_name(value)} "
                              f"({str(value)[:40]!r})")
        if spec is int and value < 0:
            raise ShardIndexError(f"{path}: field {where} must be >= 0, got {value}")
        return
    if isinstance(spec, list):
        _check(value, list, where, path)
        for i, item in enumerate(value):
            _check(item, spec[0], f"{where}[{i}]", path)
        return
    _check(value, dict, where, path)
    if str in spec:  # {str: type}: any keys, typed values
        for key, item in value.items():
            _check(item, spec[str], f"{where}[{key!r}]", path)
        return
    for key, item_spec in spec.items():
        if key in value:
            _check(value[key], item_spec, f"{where}.{key}", path)


def check_index(index, path: str) -> dict:
    """Raise ``ShardIndexError`` (a ValueError naming ``path`` and the field) unless ``index`` is a shard
    index: format, required fields, every known field's type, shard names, consistent counts."""
    if not isinstance(index, dict) or index.get("format") != FORMAT:
        raise ShardIndexError(f"{path}: not an mmsf shard index (format {FORMAT!r} expected)")
    for key in INDEX_REQUIRED:
        if key not in index:
            raise ShardIndexError(f"{path}: missing field {key!r}")
    for key, spec in INDEX_FIELDS.items():
        if key in index:
            _check(index[key], spec, key, path)
    names: set[str] = set()
    for i, entry in enumerate(index["shards"]):
        where = f"shards[{i}]"
        _check(entry, ENTRY_FIELDS, where, path)
        missing = [k for k in ENTRY_REQUIRED if k not in entry]
        if missing:
            raise ShardIndexError(f"{path}: field {where} lacks {missing[0]!r}")
        name = entry["name"]
        # a name is joined onto the set's folder: only the writer's own plain names
        if not (name.startswith("shard-") and name.endswith(".tar") and "/" not in name
                and "\\" not in name and name[6:-4].isdigit()):
            raise ShardIndexError(f"{path}: field {where}.name must be shard-NNNNNN.tar, got {name!r}")
        if name in names:
            raise ShardIndexError(f"{path}: field {where}.name {name!r} is listed twice")
        names.add(name)
        if len(entry["sha256"]) != 64 or not set(entry["sha256"]) <= SHA256_HEX:
            raise ShardIndexError(f"{path}: field {where}.sha256 must be 64 hex digits")
        if entry.get("num_samples", len(entry["samples"])) != len(entry["samples"]):
            raise ShardIndexError(f"{path}: field {where}.num_samples is {entry['num_samples']}, its samples "
                              f"list has {len(entry['samples'])}")
    total = sum(len(e["samples"]) for e in index["shards"])
    if index["num_samples"] != total:
        raise ShardIndexError(f"{path}: field num_samples is {index['num_samples']}, the shards list {total}")
    if index.get("num_shards", len(index["shards"])) != len(index["shards"]):
        raise ShardIndexError(f"{path}: field num_shards is {index['num_shards']}, shards lists "
                          f"{len(index['shards'])}")
    return index
