"""No lower layer imports a higher one: the layers of docs/architecture.md ("## Layers"),
checked against every import statement in v2r/, at module level and inside functions."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "v2r"


def _layers() -> dict[str, int]:
    """module (relative to v2r, e.g. "rigid.seed") -> its layer's number."""
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    section = text.split("## Layers", 1)[1].split("\n## ", 1)[0]
    out: dict[str, int] = {}
    for number, names in re.findall(r"^(\d+)\. \*\*[^*]+\*\*: (.+)$", section, flags=re.M):
        for name in re.findall(r"`([\w.]+)`", names):
            assert name not in out, f"{name} is listed in two layers"
            out[name] = int(number)
    return out


def _modules() -> dict[str, Path]:
    out = {}
    for p in PACKAGE.rglob("*.py"):
        rel = p.relative_to(PACKAGE).with_suffix("")
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        if parts:  # v2r/__init__.py itself is the package, below every layer
            out[".".join(parts)] = p
    return out


def _imports(name: str, path: Path) -> list[tuple[str, int]]:
    """(imported v2r module relative to v2r, line) for every import in the file."""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)] + ([node.module] if node.module else [])
                base = ".".join(base)
            elif (node.module or "").startswith("v2r"):
                base = node.module[4:]
            else:
                continue
            found += [(f"{base}.{a.name}".strip("."), node.lineno) for a in node.names]
            found.append((base, node.lineno))
        elif isinstance(node, ast.Import):
            found += [(a.name[4:], node.lineno) for a in node.names if a.name.startswith("v2r.")]
    return found


def _violations(layers: dict[str, int], modules: dict[str, Path]) -> list[str]:
    wrong = []
    for name, path in sorted(modules.items()):
        for target, line in _imports(name, path):
            if target in layers and target != name and layers[target] > layers[name]:
                wrong.append(f"{path.name}:{line} ({name}, layer {layers[name]}) imports "
                             f"{target} (layer {layers[target]})")
    return wrong


def test_every_module_has_a_layer_and_imports_no_higher_one():
    layers, modules = _layers(), _modules()
    assert sorted(set(modules) - set(layers)) == [], "modules missing from docs/architecture.md's layers"
    assert sorted(set(layers) - set(modules)) == [], "layers name modules that do not exist"
    assert _violations(layers, modules) == []


def test_the_check_sees_a_violation(tmp_path):
    """The rule can fail: a foundation importing the pipeline inside a function is reported,
    and so is the rigid seed once it is put below the geometry it imports."""
    bad = tmp_path / "errors.py"
    bad.write_text("def f():\n    from .pipeline import register\n")
    layers = _layers()
    assert _violations(layers, {"errors": bad}) == ["errors.py:2 (errors, layer 1) imports pipeline (layer 6)"]
    assert any("imports geometry.transform" in v for v in _violations({**layers, "rigid.seed": 1}, _modules()))
