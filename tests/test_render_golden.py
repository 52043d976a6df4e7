"""Golden-image checks (`flowreel check-render` and renderer.golden) against tests/golden/.

Regenerate the project's goldens after an intended visual change with
    FLOWREEL_UPDATE_GOLDENS=1 pytest tests/test_render_golden.py
and commit the PNGs (review them first: they are the reference).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from devkit.synthetic import walking_character
from renderer import Scene
from renderer.golden import GoldenCase, check_scenes, compare_images, diff_image

pytestmark = [pytest.mark.gl, pytest.mark.usefixtures("gl")]

GOLDEN = Path(__file__).parent / "golden"
UPDATE = os.environ.get("FLOWREEL_UPDATE_GOLDENS") == "1"
BANDAI_CLIP = "dataset-2_walk_normal_001.bvh.gz"


def synthetic_cases() -> list[GoldenCase]:
    walk = walking_character(n_frames=60, label="synthetic")
    body = walking_character(n_frames=60, label="mannequin", turn_deg_per_s=20.0)
    body.style = "mannequin"
    return [GoldenCase("synthetic_walk", Scene([walk])), GoldenCase("synthetic_mannequin", Scene([body]))]


def test_synthetic_goldens_pass(tmp_path):
    rep = check_scenes(synthetic_cases(), GOLDEN, tmp_path / "report", update=UPDATE)
    assert rep.ok, rep.text()
    assert len(rep.results) == 6
    if not UPDATE:
        assert all(r.metrics["ssim"] == 1.0 for r in rep.results), "same machine and driver: bit-identical"
    data = json.loads((tmp_path / "report" / "check-render.json").read_text())
    assert data["ok"] and len(data["images"]) == 6


def test_renders_are_stable_across_runs(tmp_path):
    a = check_scenes(synthetic_cases()[:1], tmp_path / "g", tmp_path / "r1", update=True)
    b = check_scenes(synthetic_cases()[:1], tmp_path / "g", tmp_path / "r2")
    assert a.ok and b.ok and all(r.metrics["psnr"] is None for r in b.results), b.text()


def test_a_perturbed_render_fails_with_a_diff_image(tmp_path):
    case = synthetic_cases()[0]
    case.scene.characters[0].positions[:, 9] += np.array([0.0, 12.0, 0.0])   # left hand 12 cm up
    rep = check_scenes([case], GOLDEN, tmp_path / "report")
    assert not rep.ok
    failed = [r for r in rep.results if r.status == "fail"]
    assert failed and all(Path(r.diff).is_file() and Path(r.actual).is_file() for r in failed)
    assert "FAIL" in (tmp_path / "report" / "check-render.txt").read_text()
    # a missing golden is a failure too
    rep = check_scenes([GoldenCase("not_there", case.scene)], tmp_path / "empty", tmp_path / "r2")
    assert not rep.ok and {r.status for r in rep.results} == {"missing"}


def test_compare_images_metrics():
    a = np.full((32, 32, 3), 128, np.uint8)
    m = compare_images(a, a.copy())
    assert m["ssim"] == 1.0 and m["psnr"] is None and m["max_abs"] == 0
    b = a.copy()
    b[10:20, 10:20] = 0
    m = compare_images(b, a)
    assert m["ssim"] < 0.9 and m["psnr"] < 25 and m["max_abs"] == 128
    assert diff_image(b, a).shape == (32, 96, 3)
    assert compare_images(a[:16], a)["ssim"] == 0.0


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flowcore", *args], capture_output=True, text=True, timeout=600,
                          cwd=Path(__file__).parents[1])


@pytest.mark.data
def test_check_render_cli_on_real_data(data_root, tmp_path):
    clip = data_root / "bandai2" / "data" / BANDAI_CLIP
    if not clip.is_file():
        pytest.skip(f"{clip} not found")
    args = ["check-render", str(clip), "--golden", str(GOLDEN), "--report", str(tmp_path / "ok")]
    if UPDATE:
        assert _cli(*args, "--update").returncode == 0
    r = _cli(*args)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "PASS" in r.stdout and (tmp_path / "ok" / "check-render.json").is_file()
    # perturbed render (camera turned by 8 degrees): non-zero exit, diff images written
    r = _cli("check-render", str(clip), "--golden", str(GOLDEN), "--report", str(tmp_path / "bad"), "--azimuth", "38")
    assert r.returncode == 1, r.stdout + r.stderr
    rep = json.loads((tmp_path / "bad" / "check-render.json").read_text())
    assert not rep["ok"] and all(Path(i["diff"]).is_file() for i in rep["images"] if i["status"] == "fail")
    assert any(i["status"] == "fail" for i in rep["images"])
