"""Imports of the package point down: commands -> training / evaluation / inference / wild -> models /
losses -> ops -> geometry / utils; viz is drawn on by evaluation and inference and imports neither.

Read from the source (every ``import`` and ``from ... import``, also those inside functions), so that a
lazy import cannot hide an upward edge.
"""

import ast
from pathlib import Path

import mmsf

PACKAGE = Path(mmsf.__file__).parent
# subpackage -> subpackages its modules must not import
FORBIDDEN = {
    "ops": {"models", "losses", "wild", "training", "evaluation", "inference", "commands", "viz"},
    "losses": {"models", "wild", "training", "evaluation", "inference", "commands", "viz"},
    "models": {"losses", "wild", "training", "evaluation", "inference", "commands", "viz"},
    "viz": {"evaluation", "inference", "training", "commands"},
    "wild": {"training", "evaluation", "inference", "commands"},
}
# The one edge from the losses up to the wild package: the disparity term's scale search returns the
# fit record of ``mmsf.wild.scale_fit``, a module of pure tensor functions (checked below).
ALLOWED = {("losses", "mmsf.wild.scale_fit")}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Absolute names of the mmsf modules (or names in them) that ``path`` imports."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = _module_name(path).rsplit(".", 1)[0] if path.name != "__init__.py" else _module_name(path)
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            names.add(module)
            names.update(f"{module}.{alias.name}" for alias in node.names)
    return {n for n in names if n == "mmsf" or n.startswith("mmsf.")}


def _edges() -> dict[str, set[str]]:
    return {_module_name(p): _imports(p) for p in sorted(PACKAGE.rglob("*.py"))}


def _layer(name: str) -> str | None:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else None


def test_the_parser_sees_known_imports():
    edges = _edges()
    assert "mmsf.ops.splatting.softsplat" in edges["mmsf.losses.occlusion"]
    assert "mmsf.models.warping" in edges["mmsf.wild.pseudo_disparity"]
    # a function-level import (commands import lazily)
    assert "mmsf.evaluation.run" in edges["mmsf.commands.evaluate"]


def test_imports_point_down():
    bad = []
    for module, imported in _edges().items():
        forbidden = FORBIDDEN.get(_layer(module), set())
        for name in sorted(imported):
            if _layer(name) in forbidden and not any(
                (_layer(module), allowed) == (layer, allowed) and (name + ".").startswith(allowed + ".")
                for layer, allowed in ALLOWED
            ):
                bad.append(f"{module} imports {name}")
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_the_allowed_edges_lead_nowhere_further():
    edges = _edges()
    for _, allowed in ALLOWED:
        assert edges[allowed] == set(), f"{allowed} imports {sorted(edges[allowed])}"
