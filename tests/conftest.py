"""Shared fixtures. Real data lives in ../shared/data (or $FLOWREEL_DATA_ROOT); tests that need it
skip with a clear reason when it is absent."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA_ROOT = Path(os.environ.get("FLOWREEL_DATA_ROOT", REPO.parent / "shared" / "data"))

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
# the per-user prompt cache (flowcore.model.textenc.user_cache_dir) of this test session, also for the
# subprocesses tests start: tests neither read nor fill the user's own ~/.cache/flowreel
os.environ["FLOWREEL_CACHE_DIR"] = tempfile.mkdtemp(prefix="flowreel-test-cache-")


@pytest.fixture(scope="session")
def data_root() -> Path:
    if not (DATA_ROOT / "bandai2").is_dir() or not (DATA_ROOT / "mixamo").is_dir():
        pytest.skip(f"real mocap data not found at {DATA_ROOT} (set FLOWREEL_DATA_ROOT or place shared/data beside the repo)")
    return DATA_ROOT


@pytest.fixture(scope="session")
def bandai_files(data_root: Path) -> list[Path]:
    return sorted((data_root / "bandai2" / "data").glob("*.bvh.gz"))


@pytest.fixture(scope="session")
def mixamo_characters(data_root: Path) -> list[str]:
    return sorted(p.name for p in (data_root / "mixamo").iterdir() if p.is_dir() and p.name != "tpose")


@pytest.fixture(scope="session")
def gl():
    """The off-screen GL backend (EGL, else OSMesa); skips with the reason when neither works."""
    from renderer.backend import get_backend
    from renderer.errors import GLUnavailableError

    try:
        return get_backend("auto")
    except GLUnavailableError as exc:
        pytest.skip(f"no off-screen OpenGL: {exc}")
