"""Read a YAML config without letting the file decide how much memory or time it takes.

``read_yaml_file(path)`` refuses, naming the file:

* anything but a regular file (``/dev/zero``, a FIFO: they never end) and a file over ``max_bytes``
  (1 MiB: every config of this project is a few KB), before reading it;
* a document whose node graph, with every alias expanded, has more than ``max_nodes`` nodes. YAML
  aliases share nodes, so 1.4 KB of nested ``&a [*b, *b, ...]`` means 9^9 values to anything that
  walks the result (a type check, an error message quoting the value, a dump); PyYAML builds the
  shared graph cheaply, so the count runs on the composed graph, before any object is built, in
  time linear in the distinct nodes;
* recursive aliases, nesting deeper than the parser's stack, invalid UTF-8 or YAML, a key given twice
  in one mapping (PyYAML would keep the last silently).

Errors are ``YamlFileError`` (a ValueError).
"""

from __future__ import annotations

import os
from pathlib import Path

import yaml

from mmsf.utils.io import read_bounded

MAX_BYTES = 1 << 20
MAX_NODES = 100_000


class YamlFileError(ValueError):
    """A YAML file that cannot or may not be read; the message names the file."""


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice in one mapping."""

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                first = seen.setdefault(key, key_node.start_mark.line + 1)
            except TypeError:  # an unhashable key: construct_mapping reports it
                continue
            if first != key_node.start_mark.line + 1:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r} (first on line {first})", key_node.start_mark)
        return super().construct_mapping(node, deep=deep)


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def expanded_size(root: yaml.Node, *, limit: int, where: str) -> int:
    """Number of nodes under ``root`` with aliases expanded (a shared node counted at every use);
    YamlFileError as soon as it passes ``limit`` or an alias refers to a node that contains it."""
    sizes: dict[int, int] = {}
    on_path: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:  # iterative post-order: a deep document must not exhaust the Python stack here
        node, done = stack.pop()
        key = id(node)
        if done:
            on_path.discard(key)
            total = 1 + sum(sizes[id(c)] for c in _children(node))
            if total > limit:
                raise YamlFileError(f"{where}: more than {limit} values once its aliases are expanded "
                                    f"(an alias bomb?); refusing it")
            sizes[key] = total
            continue
        if key in sizes:
            continue
        if key in on_path:
            raise YamlFileError(f"{where}: recursive alias (a node that contains itself, line "
                                f"{node.start_mark.line + 1}); refusing it")
        on_path.add(key)
        stack.append((node, True))
        stack.extend((c, False) for c in _children(node) if id(c) not in sizes)
    return sizes[id(root)]


def read_yaml_file(path: str | os.PathLike, *, max_bytes: int = MAX_BYTES, max_nodes: int = MAX_NODES):
    """The data of the YAML file ``path`` (None for an empty document), within the bounds above."""
    path = Path(path)
    data = read_bounded(path, max_bytes=max_bytes, what="YAML file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise YamlFileError(f"{path}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset "
                            f"{exc.start}); save the file as UTF-8") from None
    loader = _StrictLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        expanded_size(node, limit=max_nodes, where=str(path))
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        raise YamlFileError(f"{path}: invalid YAML ({exc})") from None
    except RecursionError:
        raise YamlFileError(f"{path}: YAML nested too deeply to parse; refusing it") from None
    finally:
        loader.dispose()
