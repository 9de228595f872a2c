"""Data, in the pipeline's order: ``formats`` (what KITTI looks like on disk), ``acquire`` (manifests,
download, extract, validate), ``shards`` (writing and reading WebDataset shard sets), ``loading`` (shards
-> augmented batches) and ``wsvd`` (curating stereo web videos into shards). The synthetic world that
stands in for the downloads is ``mmsf.synth``.

``LoaderConfig``, ``make_loader`` and ``shard_urls`` are importable from here (``from mmsf.data import
make_loader``); they are resolved on first use, so that importing one small module of ``mmsf.data``
(e.g. from a CLI stage that only downloads) does not import torch and webdataset.
"""

import importlib

_PUBLIC = {
    "LoaderConfig": "mmsf.data.loading.config",
    "make_loader": "mmsf.data.loading.loader",
    "shard_urls": "mmsf.data.shards.index",
}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    if name not in _PUBLIC:
        raise AttributeError(f"module 'mmsf.data' has no attribute {name!r}")
    return getattr(importlib.import_module(_PUBLIC[name]), name)
