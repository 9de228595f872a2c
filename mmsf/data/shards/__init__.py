"""Deterministic WebDataset shard sets: the layout and index (``index``), the tar writer, the lazy reader,
and the two writers of clips (``raw_clips``: KITTI raw and synthetic drives; ``kitti2015``: KITTI 2015
with GT). ``shard_urls`` is re-exported here for ``from mmsf.data.shards import shard_urls``."""

from mmsf.data.shards.index import shard_urls

__all__ = ["shard_urls"]
