"""The pipeline config and the experiment YAMLs as the workflow reads them (plain Python, no Snakemake).

A pipeline config may say ``base: configs/pipeline.yaml`` (a repository path, as every path in the
pipeline config) and list only what it changes; an experiment YAML may say ``base: other.yaml``
(relative to its own folder), as ``mmsf.config`` reads it. Mappings merge key by key, anything else
(lists included) is replaced whole. This module repeats that small merge rather than importing
``mmsf``: the Snakemake process need not have the package's dependencies (the rules may run in their
own conda environment).
"""

from __future__ import annotations

import copy
from pathlib import Path

import yaml

BASE_KEY = "base"


class _UniqueKeyLoader(yaml.SafeLoader):
    """Snakemake's YAML reading keeps the last of two equal keys; a config must not have any."""

    def construct_mapping(self, node, deep=False):
        seen = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            line = key_node.start_mark.line + 1
            if isinstance(key, str) and seen.setdefault(key, line) != line:
                raise ValueError(f"{self.name}:{line}: duplicate key {key!r} (first on line {seen[key]})")
        return super().construct_mapping(node, deep=deep)


def read_yaml(path) -> dict:
    """One YAML file (a mapping; empty = {}), refusing duplicate keys; errors name the file."""
    with open(path, encoding="utf-8") as handle:
        loader = _UniqueKeyLoader(handle)
        loader.name = str(path)
        try:
            data = loader.get_single_data()
        finally:
            loader.dispose()
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def merge(base: dict, changes: dict) -> dict:
    """``base`` with ``changes`` on top (a new dict): mappings merge key by key, other values replace."""
    out = copy.deepcopy(base)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def base_path(data: dict, source: Path, anchor: Path) -> Path | None:
    """The file ``data``'s ``base:`` names (relative to ``anchor``), None without one; checked."""
    if BASE_KEY not in data:
        return None
    base = data[BASE_KEY]
    if not isinstance(base, str) or not base:
        raise ValueError(f"{source}: {BASE_KEY}: expected a YAML file name, got {base!r}")
    path = anchor / base
    if not path.is_file():
        raise ValueError(f"{source}: {BASE_KEY}: {path} not found")
    return path


def resolve(data: dict, source: Path, anchor, *, relative_to_file: bool, chain=()) -> tuple[dict, list[Path]]:
    """``data`` (read from ``source``) with its ``base:`` chain merged underneath, and the chain's files
    (nearest first). Bases resolve against ``anchor``, or each file's own folder (relative_to_file)."""
    here = Path(source).resolve()
    if here in chain:
        loop = " -> ".join(str(p) for p in (*chain[chain.index(here):], here))
        raise ValueError(f"{chain[-1]}: {BASE_KEY}: the base chain loops ({loop})")
    path = base_path(data, source, Path(source).parent if relative_to_file else Path(anchor))
    own = {key: value for key, value in data.items() if key != BASE_KEY}
    if path is None:
        return own, []
    below, files = resolve(read_yaml(path), path, anchor, relative_to_file=relative_to_file,
                           chain=(*chain, here))
    return merge(below, own), [path, *files]


def read_experiment(path) -> tuple[dict, list[Path]]:
    """An experiment YAML as ``mmsf train`` resolves it, and the base files it depends on."""
    return resolve(read_yaml(path), Path(path), None, relative_to_file=True)


def pipeline_config(config: dict, configfiles, repo, *,
                    command_line: bool) -> tuple[dict, list[Path], str | None]:
    """The pipeline config from Snakemake's ``config`` and the files it was read from (the --configfile
    ones when ``command_line``, else the Snakefile's default): ``base:`` resolved (a repository path);
    the base files; a note when --configfile files are the whole config. Each file is read again to
    refuse duplicate keys (Snakemake keeps the last)."""
    files = [Path(f) for f in configfiles]
    given = {}
    for path in files:
        given = merge(given, read_yaml(path))
    note = None
    if command_line:
        plus = " + --config" if given != config else ""
        note = (f"mmsf: config from {', '.join(map(str, files))} alone{plus} "
                "(configs/pipeline.yaml not merged in)")
    source = files[-1] if files else Path("--config")
    for path in files:  # the base is the last file's that states one, as Snakemake's merge keeps it
        if BASE_KEY in read_yaml(path):
            source = path
    resolved, bases = resolve(config, source, repo, relative_to_file=False)
    return resolved, bases, note
