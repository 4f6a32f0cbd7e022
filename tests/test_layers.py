"""The import graph is the one docs/DESIGN.md draws (issue 22): every import of the package's own modules, at the top
of a file or inside a function, stays within the layer table there, and an import inside a function is marked as
deferred on purpose."""

from __future__ import annotations

import ast
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "anchorvla_jax"


def layer_table() -> dict[str, set[str]]:
    text = (ROOT / "docs" / "DESIGN.md").read_text()
    section = text.split("## Layers", 1)[1].split("\n## ", 1)[0]
    table = {}
    for row in re.findall(r"^\| *([a-z_]+) *\|([^|]*)\|$", section, re.M):
        name, allowed = row
        if name != "layer":
            table[name] = {a.strip() for a in allowed.split(",") if a.strip()}
    return table


def _layer(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE).parts
    return parts[0].removesuffix(".py")


def _imports(path: pathlib.Path):
    """(line, imported anchorvla_jax module, at the top of the file, marked deferred) for every import in `path`."""
    source = path.read_text()
    lines = source.splitlines()
    tree = ast.parse(source)
    top = {id(node) for node in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module] if node.module != "anchorvla_jax" else [f"anchorvla_jax.{a.name}" for a in node.names]
        else:
            continue
        # A function-level import counts as marked when its own lines, or the comment block just above its run of
        # import lines, say "deferred".
        first = node.lineno - 1
        while first > 0 and lines[first - 1].strip().startswith(("from ", "import ")):
            first -= 1
        comment = first
        while comment > 0 and lines[comment - 1].strip().startswith("#"):
            comment -= 1
        marked = any("deferred" in line for line in lines[comment:node.end_lineno])
        for name in names:
            if name.startswith("anchorvla_jax."):
                yield node.lineno, name, id(node) in top, marked


def test_every_layer_of_the_package_is_in_the_table():
    table = layer_table()
    layers = {_layer(p) for p in PACKAGE.rglob("*.py") if p.name != "__init__.py" or p.parent != PACKAGE}
    assert layers <= set(table), f"layers missing from docs/DESIGN.md's table: {sorted(layers - set(table))}"
    for name, allowed in table.items():
        assert allowed <= set(table), f"{name} may import unknown layers {sorted(allowed - set(table))}"


def test_no_import_crosses_the_layers():
    table = layer_table()
    wrong = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.parent == PACKAGE and path.name == "__init__.py":
            continue
        layer = _layer(path)
        for line, name, _, _ in _imports(path):
            target = name.split(".")[1]
            if target != layer and target not in table[layer]:
                wrong.append(f"{path.relative_to(ROOT)}:{line} ({layer}) imports {name} ({target})")
    assert not wrong, "imports outside docs/DESIGN.md's layer table:\n" + "\n".join(wrong)


def test_imports_inside_functions_are_deferred_on_purpose():
    hidden = [f"{path.relative_to(ROOT)}:{line} {name}" for path in sorted(PACKAGE.rglob("*.py"))
              for line, name, at_top, marked in _imports(path) if not at_top and not marked]
    assert not hidden, ("package imports inside functions without a 'deferred: why' comment (move them to the top, "
                        "or say why they wait):\n" + "\n".join(hidden))


def test_the_check_sees_an_upward_import(tmp_path):
    # The walker finds a function-level upward import in a file like the package's (so the tests above can fail).
    bad = tmp_path / "anchorvla_jax" / "models" / "bad.py"
    bad.parent.mkdir(parents=True)
    bad.write_text("def f():\n    from anchorvla_jax.training import config\n    return config\n")
    assert list(_imports(bad)) == [(2, "anchorvla_jax.training", False, False)]
    assert "training" not in layer_table()["models"]
