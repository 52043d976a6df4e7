"""The architecture's walls, read from the source: flowcore's layers import downwards only, no module
imports itself back through others (a circle), only flowcore.batch and flowcore.cli touch renderer, and
renderer never imports flowcore. Lazy imports inside functions count: they are imports all the same."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# the layers, bottom up (flowcore/<package>/__init__.py says what each owns)
LAYERS = ["base", "motion", "model", "training", "evaluation", "batch", "cli"]
RENDERER_USERS = {"batch", "cli"}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in ("flowcore", "renderer"):
        for p in sorted((REPO / pkg).rglob("*.py")):
            parts = p.relative_to(REPO).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


MODULES = _modules()


def _imports(path: Path) -> set[str]:
    """Modules (of flowcore / renderer) that a file imports; `from pkg import mod` counts as pkg.mod."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                found.add(sub if sub in MODULES else node.module)
    return {m for m in found if m.split(".")[0] in ("flowcore", "renderer")}


GRAPH = {m: _imports(p) - {m} for m, p in MODULES.items()}


def _layer(mod: str) -> int | None:
    parts = mod.split(".")
    if parts[0] != "flowcore" or len(parts) < 2 or parts[1] not in LAYERS:
        return None
    return LAYERS.index(parts[1])


def test_every_flowcore_module_sits_in_a_layer():
    loose = [m for m in MODULES if m.startswith("flowcore.") and _layer(m) is None and m != "flowcore.__main__"]
    assert loose == [], f"modules outside the layer packages {LAYERS}: {loose}"
    for name in LAYERS:
        doc = ast.get_docstring(ast.parse((REPO / "flowcore" / name / "__init__.py").read_text()))
        assert doc and "import" in doc, f"flowcore/{name}/__init__.py must say what it owns and may import"


def layer_map() -> str:
    """The layers bottom up, each with its modules and the layers it imports from (what it uses)."""
    lines = []
    for k, name in enumerate(LAYERS):
        mods = sorted(m.split(".", 2)[2] for m in MODULES if m.startswith(f"flowcore.{name}.") and m.count(".") == 2)
        uses = sorted({LAYERS[_layer(d)] for m in MODULES if _layer(m) == k for d in GRAPH[m]
                       if _layer(d) is not None and _layer(d) < k}
                      | ({"renderer"} if any(d.startswith("renderer") for m in MODULES if _layer(m) == k
                                               for d in GRAPH[m]) else set()))
        lines.append(f"{k} {name:<11} uses {', '.join(uses) or '-':<40} modules: {', '.join(mods)}")
    return "\n".join(lines)


def test_layers_import_downwards_only():
    print("\n" + layer_map())  # `pytest -s tests/test_layers.py` shows the map
    upward = []
    for mod, deps in GRAPH.items():
        lm = _layer(mod)
        if lm is None:
            continue
        for d in deps:
            ld = _layer(d)
            if ld is not None and ld > lm:
                upward.append(f"{mod} -> {d}")
    assert upward == [], "upward imports:\n" + "\n".join(sorted(upward))


def test_only_batch_and_cli_touch_renderer_and_renderer_knows_no_flowcore():
    bad = [f"{m} -> {d}" for m, deps in GRAPH.items() for d in deps
           if (m.startswith("flowcore.") and d.startswith("renderer") and m.split(".")[1] not in RENDERER_USERS)
           or (m.startswith("renderer") and d.startswith("flowcore"))]
    assert bad == [], "\n".join(sorted(bad))


def test_no_import_circles():
    """Tarjan's strongly connected components over module -> module edges (packages excluded: a
    package's __init__ holding only a docstring is not a dependency)."""
    graph = {m: {d for d in deps if d in MODULES and not MODULES[d].name == "__init__.py"}
             for m, deps in GRAPH.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert cycles == [], f"import circles: {cycles}"


def test_the_checker_sees_a_planted_upward_import(tmp_path):
    """The reader itself works: an upward lazy import in a function is found."""
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from flowcore.cli import main\n")
    assert "flowcore.cli.main" in _imports(f)
