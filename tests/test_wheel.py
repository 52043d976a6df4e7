"""The wheel is what users install: it must hold the package data the code reads at run time
(page templates and assets, topologies, caption prompts, the default model) and nothing that
only serves development (devkit/, tests/, benchmarks/). Built offline from a copy of the source
tree (so the checkout gets no build/ or egg-info), installed with `pip install --target`, and
run from outside the repository with only that folder on PYTHONPATH (the venv provides the
dependencies)."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHIPPED = ("flowcore", "renderer")
SOURCES = ("pyproject.toml", "README.md", "flowcore", "renderer", "devkit", "tests", "benchmarks")

MUST_HOLD = [
    "renderer/templates/base.html", "renderer/templates/comparison.html", "renderer/templates/index.html",
    "renderer/templates/study_index.html", "renderer/templates/study_results.html",
    "renderer/templates/study_survey.html",
    "renderer/templates/assets/report.css", "renderer/templates/assets/report.js",
    "renderer/templates/assets/survey.js", "renderer/templates/assets/viewer.js",
    "flowcore/motion/topologies/flowreel22.yaml", "flowcore/motion/topologies/mixamo.yaml",
    "flowcore/motion/topologies/bandai.yaml", "flowcore/motion/topologies/presets.yaml",
    "flowcore/training/prompts/bandai.yaml", "flowcore/training/prompts/mixamo.yaml",
    "flowcore/assets/default_model/model.safetensors", "flowcore/assets/default_model/model.json",
    "flowcore/assets/default_model/README.md",
    "flowcore/__main__.py", "flowcore/cli/main.py", "renderer/report.py",
]
MUST_NOT_HOLD_PREFIXES = ("devkit/", "tests/", "benchmarks/", "templates/")
MOVED_TO_DEVKIT = ("renderer/browser.py", "renderer/devtools.py", "renderer/synthetic.py")

SNIPPET = r"""
import sys
from pathlib import Path

site = Path(sys.argv[1]).resolve()
import flowcore, renderer
from renderer import report
for mod in (flowcore, renderer, report):
    assert Path(mod.__file__).resolve().is_relative_to(site), (mod.__name__, mod.__file__)
try:
    import devkit
except ImportError:
    pass
else:
    raise AssertionError(f"devkit importable from the installed tree: {devkit.__file__}")

from flowcore.motion.topology import load_topology
from flowcore.model.api import DEFAULT_CHECKPOINT, checkpoint_skeleton
from flowcore.model.checkpoint import read_sidecar

assert DEFAULT_CHECKPOINT.resolve().is_relative_to(site), DEFAULT_CHECKPOINT
topo = load_topology()
sidecar = read_sidecar(DEFAULT_CHECKPOINT)
skel = checkpoint_skeleton()
topo = load_topology(sidecar.topology) if sidecar.topology else topo
assert len(skel.joint_names) == len(topo.joint_names) > 0, (len(skel.joint_names), len(topo.joint_names))
assert report.TEMPLATE_DIR.resolve().is_relative_to(site), report.TEMPLATE_DIR

out = Path(sys.argv[2])
copied = report.copy_assets(out / "assets", names=("report.css", "report.js", "viewer.js", "survey.js"))
assert all(Path(c).is_file() for c in copied) and len(copied) == 4, copied
clip = report.Clip(label="a <walk>", note="no video in this check")
page = report.write_comparison_page(out / "compare.html",
                                    report.ComparisonPage("wheel check", ["A"], [report.Row("row", [clip])]))
text = Path(page).read_text(encoding="utf-8")
assert "wheel check" in text and "a &lt;walk&gt;" in text and 'href="assets/report.css"' in text, text[:600]
index = report.write_index_page(out / "index.html", report.IndexPage(title="wheel index"))
assert "wheel index" in Path(index).read_text(encoding="utf-8")
print("ok", topo.name, sidecar.step, len(topo.joint_names))
"""


def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, **kw)
    assert out.returncode == 0, f"{' '.join(cmd)} failed ({out.returncode}):\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """Build the wheel offline from a copy of the source tree (the checkout stays untouched)."""
    import setuptools

    major_minor = tuple(int(p) for p in setuptools.__version__.split(".")[:2])
    assert major_minor >= (70, 1), (f"setuptools {setuptools.__version__} in the venv: bdist_wheel without the "
                                    "`wheel` package needs >= 70.1 (torch's own requirement pulls in >= 77)")
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build", "dist")
    for name in SOURCES:
        p = REPO / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=ignore)
        elif p.is_file():
            shutil.copy2(p, src / name)
    env = dict(os.environ, PIP_DISABLE_PIP_VERSION_CHECK="1", PIP_NO_INPUT="1")
    _run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation", "--no-index",
          "--no-cache-dir", "-w", str(tmp / "dist")], cwd=tmp, env=env)
    wheels = sorted((tmp / "dist").glob("flowreel-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def test_the_wheel_holds_the_package_data_and_no_development_files(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = [n for n in MUST_HOLD if n not in names]
    assert not missing, f"missing from the wheel: {missing}"
    dev = sorted(n for n in names if n.startswith(MUST_NOT_HOLD_PREFIXES) or n in MOVED_TO_DEVKIT)
    assert not dev, f"development files in the wheel: {dev}"
    top = {n.split("/")[0] for n in names}
    assert top == {"flowcore", "renderer", wheel.name.split("-")[0] + "-" + wheel.name.split("-")[1] + ".dist-info"}, top
    # every sub-package's modules, not just the top level
    for sub in ("base", "batch", "cli", "evaluation", "model", "motion", "training"):
        assert f"flowcore/{sub}/__init__.py" in names, sub


def test_the_installed_wheel_runs_from_outside_the_repository(wheel, tmp_path):
    site = tmp_path / "site"
    _run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "--no-cache-dir",
          "--disable-pip-version-check", "--target", str(site), str(wheel)])
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    env["PYTHONPATH"] = str(site)
    env["PYTHONSAFEPATH"] = "1"        # no cwd / script folder on sys.path either
    helps = _run([sys.executable, "-m", "flowcore", "--help"], cwd=work, env=env)
    assert "usage:" in helps.stdout and "check-render" in helps.stdout, helps.stdout
    out = tmp_path / "pages"
    res = _run([sys.executable, "-c", SNIPPET, str(site), str(out)], cwd=work, env=env)
    assert res.stdout.strip().splitlines()[-1].startswith("ok "), res.stdout


def test_shipped_packages_never_import_devkit():
    """devkit/ is not installed with the wheel: flowcore and renderer must run without it."""
    bad = []
    for pkg in SHIPPED:
        for path in sorted((REPO / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
                mods = []
                if isinstance(node, ast.Import):
                    mods = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    mods = [node.module]
                if any(m == "devkit" or m.startswith("devkit.") for m in mods):
                    bad.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not bad, f"shipped code imports devkit: {bad}"


TINY_JOB = """version: 1
name: wheel-job
title: a job run by the installed wheel
defaults:
  render: {width: 160, height: 160, filmstrip: 0}
tasks:
  - {id: walk, kind: generate, prompt: a person walks forward, seconds: 1}
comparisons:
  - {id: one, title: one walk, rows: [[walk]]}
"""


@pytest.mark.slow
def test_a_fresh_venv_with_the_wheel_runs_a_job_outside_the_repository(wheel, tmp_path):
    """The wheel installed non-editable into a fresh venv (its dependencies reached through a .pth
    to this venv's site-packages, which holds no flowreel except an editable finder that a .pth path
    does not activate) runs a one-task job with the shipped model and writes its video and pages."""
    import site as site_mod
    import sysconfig

    fresh = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(fresh)])
    py = fresh / "bin" / "python"
    fresh_site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())
    deps = [p for p in site_mod.getsitepackages() + [sysconfig.get_paths()["purelib"]] if Path(p).is_dir()]
    (fresh_site / "flowreel_deps.pth").write_text("\n".join(dict.fromkeys(deps)) + "\n", encoding="utf-8")
    _run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index", "--no-cache-dir",
          "--disable-pip-version-check", str(wheel)])
    work = tmp_path / "elsewhere"
    work.mkdir()
    (work / "job.yaml").write_text(TINY_JOB, encoding="utf-8")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    where = _run([str(py), "-c", "import flowcore, renderer; print(flowcore.__file__); print(renderer.__file__)"],
                 cwd=work, env=env).stdout.split()
    assert all(Path(w).resolve().is_relative_to(fresh_site) for w in where), where
    res = _run([str(fresh / "bin" / "flowreel"), "run", "job.yaml", "--out", "out"], cwd=work, env=env)
    root = work / "out" / "wheel-job"
    assert (root / "tasks" / "walk" / "video.mp4").stat().st_size > 1000, res.stdout + res.stderr
    assert (root / "tasks" / "walk" / "motion.npz").is_file() and (root / "compare" / "one.html").is_file()
    assert "a job run by the installed wheel" in (root / "index.html").read_text(encoding="utf-8")
