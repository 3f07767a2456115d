"""The package layout: the import graph (imports inside functions included) has no cycle, every
import points down the data flow, no module reaches into another package's private names, and
the shipped recipes and scene templates are package data."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "surgical3d"

#: Layers of the data flow, lowest first: a module may import only from its own package or a
#: lower layer (docs/DESIGN.md "Package layout follows the flow").
LAYERS = {
    "errors": 0,
    "_deps": 1,
    "stereo_rig": 1,
    "recipe": 2,
    "assets": 3,
    "dataset": 3,
    "model": 3,
    "synth": 4,
    "pseudolabel": 4,
    "data": 4,
    "train": 5,
    "evaluate": 5,
    "groundtruth": 5,
    "demos": 5,
    "policy": 6,
    "view": 6,
    "cli": 7,
    "__main__": 8,  # python -m surgical3d: the command line
    "__init__": 0,
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def _is_package(name: str, mods: dict[str, Path]) -> bool:
    return mods[name].name == "__init__.py"


def _imports(name: str, mods: dict[str, Path]) -> list[tuple[str, str | None, int]]:
    """(imported surgical3d module, imported name or None, line) of every import in ``name``."""
    tree = ast.parse(mods[name].read_text())
    base = name if _is_package(name, mods) else name.rsplit(".", 1)[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names if a.name.startswith("surgical3d")]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = base.split(".")
                parent = ".".join(parts[: len(parts) - node.level + 1])
                target = f"{parent}.{node.module}" if node.module else parent
            else:
                target = node.module or ""
            if not target.startswith("surgical3d"):
                continue
            for a in node.names:
                sub = f"{target}.{a.name}"
                out.append((sub, None, node.lineno) if sub in mods else (target, a.name, node.lineno))
    return out


def _top(name: str) -> str:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_import_graph_has_no_cycle():
    mods = _modules()
    graph = {m: sorted({t for t, _, _ in _imports(m, mods) if t in mods and t != m}) for m in mods}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for t in graph[m]:
            if state.get(t) == 1:
                cycle = [*stack[stack.index(t) :], t]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m)
    assert len(graph) > 50  # the walk saw the whole package


def test_imports_point_down_the_flow_and_never_at_private_names_of_other_packages():
    mods = _modules()
    wrong, private = [], []
    for m in mods:
        for target, name, line in _imports(m, mods):
            a, b = _top(m), _top(target)
            where = f"{mods[m].relative_to(PKG.parent)}:{line}"
            if a != b and LAYERS[b] >= LAYERS[a] and b != "__init__":
                wrong.append(f"{where}: {m} imports {target} (layer {b} is not below {a})")
            names = [name] if name else []
            names += [p for p in target.split(".")[1:] if p != "__init__"]
            if a != b and any(n.startswith("_") and not n.startswith("__") and n != "_deps" for n in names):
                private.append(f"{where}: {m} imports {target}{'.' + name if name else ''}")
    assert wrong == []
    assert private == []


def test_every_module_and_package_states_its_purpose():
    missing = [
        str(p.relative_to(PKG.parent)) for p in PKG.rglob("*.py") if ast.get_docstring(ast.parse(p.read_text())) is None
    ]
    assert missing == []


def test_shipped_recipes_and_templates_are_package_data():
    import tomllib

    from surgical3d.recipe import SHIPPED_RECIPES_DIR, shipped_recipes
    from surgical3d.synth import SCENES_DIR, known_templates

    assert SHIPPED_RECIPES_DIR.parent == PKG and SCENES_DIR.parent == PKG / "synth"
    assert {"quickstart", "surgical3d", "peg_pickup", "knot_tying", "cholecystectomy"} <= set(shipped_recipes())
    assert known_templates() == ["abdomen", "empty"]
    pyproject = tomllib.loads((PKG.parent / "pyproject.toml").read_text())
    data = pyproject["tool"]["setuptools"]["package-data"]
    assert "recipes/*.toml" in data["surgical3d"] and "scenes/*.usda" in data["surgical3d.synth"]
    # The finetune option files (``--config NAME``) are package data too, apart from the recipes.
    from surgical3d.train.config import SHIPPED_FINETUNE_DIR, shipped_finetune_configs

    assert SHIPPED_FINETUNE_DIR == PKG / "recipes" / "finetune" and "recipes/finetune/*.toml" in data["surgical3d"]
    assert "vggt_heads_cpu" in shipped_finetune_configs() and not set(shipped_finetune_configs()) & set(
        shipped_recipes()
    )


def test_documents_the_docstrings_cite_are_in_the_repository():
    import re

    cited = set()
    for p in PKG.rglob("*"):
        if p.suffix in (".py", ".toml"):
            cited |= set(re.findall(r"\b([A-Z_]+\.md)\b", p.read_text()))
    cited.discard("README.md")  # the dataset card each dataset directory holds
    missing = sorted(d for d in cited if not (PKG.parent / "docs" / d).is_file())
    assert cited and missing == []
