"""Cache keys follow the code a result depends on (flowcore.base.sources): editing a module in the
import closure of the model tasks or of the renderer changes the key; editing training, evaluation,
pages or the golden-image check (renderer/golden.py) does not."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from flowcore.base.sources import code_hash, import_closure
from flowcore.batch.planning import MODEL_CODE, MODEL_DATA, RENDER_CODE

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def tree(tmp_path) -> Path:
    for pkg in ("flowcore", "renderer"):
        shutil.copytree(REPO / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__", "assets"))
    return tmp_path


def _touch(root: Path, rel: str, text: str = "\n# edited\n") -> None:
    p = root / rel
    p.write_text(p.read_text(encoding="utf-8") + text, encoding="utf-8")


def _keys(root: Path) -> tuple[str, str]:
    return code_hash(MODEL_CODE, MODEL_DATA, root=root), code_hash(RENDER_CODE, root=root)


@pytest.mark.parametrize("rel, model_changes, render_changes", [
    ("flowcore/model/features.py", True, False),
    ("flowcore/motion/skeleton.py", True, True),       # both: the render bridge reads contact roles
    ("flowcore/motion/topologies/presets.yaml", True, False),
    ("renderer/engine.py", False, True),
    ("flowcore/evaluation/generation.py", False, False),
    ("flowcore/training/train.py", False, False),
    ("flowcore/batch/jobs.py", False, False),
    ("flowcore/batch/execution.py", True, False),    # the executor shapes motions (parameters, skeletons, crops)
    ("flowcore/batch/rendering.py", False, True),    # render_task makes the pixels
    ("flowcore/batch/runner.py", False, False),      # orchestration, pages, records: neither
    ("flowcore/batch/pages.py", False, False),
    ("flowcore/batch/manifest.py", False, False),
    ("flowcore/batch/planning.py", False, False),
    ("renderer/report.py", False, False),
    ("renderer/golden.py", False, False),   # check-render only: not in the render closure
])
def test_a_key_changes_exactly_when_its_code_does(tree, rel, model_changes, render_changes):
    before = _keys(tree)
    _touch(tree, rel)
    after = _keys(tree)
    assert (before[0] != after[0], before[1] != after[1]) == (model_changes, render_changes)


def test_a_new_lazy_import_joins_the_closure(tree):
    names = lambda: {p.relative_to(tree).as_posix() for p in import_closure(MODEL_CODE, tree)}  # noqa: E731
    assert "flowcore/evaluation/metrics.py" not in names()
    _touch(tree, "flowcore/model/flow.py", "\ndef _late():\n    from flowcore.evaluation import metrics\n")
    assert "flowcore/evaluation/metrics.py" in names()


def _imports_by_ast(path: Path, root: Path) -> tuple[str, ...]:
    """What sources._parse_imports must find, read with ast (the reference for its line scan)."""
    import ast

    from flowcore.base.sources import PACKAGES, module_path

    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                found.add(sub if module_path(sub, root) is not None else node.module)
    return tuple(sorted(m for m in found if m.split(".")[0] in PACKAGES))


def test_the_import_scan_agrees_with_ast_on_every_module():
    """sources._parse_imports scans lines instead of parsing (0.06 vs 0.76 s over the packages):
    on every module of flowcore and renderer it finds what ast finds, plus at most names that
    only stand in docstrings (which can void a cache entry, never keep a stale one)."""
    from flowcore.base import sources as S

    files = [p for pkg in S.PACKAGES for p in (S.ROOT / pkg).rglob("*.py")]
    assert len(files) > 100
    for f in files:
        scan = set(S._parse_imports(f, S.ROOT, 0, 0))
        ast_found = set(_imports_by_ast(f, S.ROOT))
        assert ast_found <= scan, (f, sorted(ast_found - scan))
        extra = scan - ast_found
        assert len(extra) <= 1, (f, sorted(extra))   # a docstring's example import, e.g. of the package itself



def test_the_import_scan_reads_the_forms_imports_take(tmp_path):
    """Parenthesised multi-line from-imports, aliases, several modules on one line, lazy imports in
    functions, `from pkg import module`; relative and third-party imports are not followed."""
    from flowcore.base import sources as S

    for rel in ("flowcore/__init__.py", "flowcore/a.py", "flowcore/b.py", "flowcore/pkg/__init__.py",
                "flowcore/pkg/mod.py", "renderer/__init__.py", "renderer/r.py"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("")
    src = tmp_path / "flowcore" / "main.py"
    src.write_text("import numpy as np, flowcore.a as fa\n"
                   "from flowcore.pkg import (\n    mod,\n    thing as t,  # a comment\n)\n"
                   "from . import b\n"
                   "def f():\n    from renderer.r import draw\n    import flowcore.b\n")
    assert S._parse_imports(src, tmp_path, 0, 0) == ("flowcore.a", "flowcore.b", "flowcore.pkg", "flowcore.pkg.mod",
                                                     "renderer.r")
    assert S._parse_imports(src, tmp_path, 0, 0) == _imports_by_ast(src, tmp_path)
