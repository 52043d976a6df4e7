"""Golden-image checks for headless CI: render reference frames, compare with stored PNGs by SSIM
and PSNR, write a per-image report (JSON + text) and diff images for failures.

Reference frames use `REFERENCE_SETTINGS` (follow camera, no text that could change with fonts)
unless the caller passes others. On the same machine and driver (Mesa llvmpipe here) renders are
bit-identical run to run; the thresholds leave room for other drivers or CPUs (llvmpipe's
rasterisation does not depend on the thread count, but a GPU rounds differently).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image

from renderer.encode import finalize, save_png, tmp_beside
from renderer.errors import RenderInputError
from renderer.frames import FrameStream
from renderer.scene import Scene
from renderer.settings import RenderSettings

REFERENCE_SETTINGS = RenderSettings(width=256, height=256, camera="follow", azimuth_deg=30.0, elevation_deg=15.0,
                                    show_frame_counter=False, show_labels=False, caption=None, aa="edge",
                                    shadows=True)
SSIM_MIN = 0.985
TILE_SSIM_MIN = 0.90
PSNR_MIN = 32.0
CHANGED_PX_MAX = 8


TILE = 32


def compare_images(actual: np.ndarray, golden: np.ndarray) -> dict:
    """SSIM over the image and its worst 32x32 tile (skimage, colour), PSNR (dB; None when
    identical), max/mean absolute error. The tile minimum catches local changes (a moved hand)
    that a whole-image mean averages away."""
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    if actual.shape != golden.shape:
        return {"ssim": 0.0, "tile_ssim": 0.0, "psnr": 0.0, "changed_px": -1, "max_abs": 255, "mean_abs": 255.0,
                "error": f"size {actual.shape[1]}x{actual.shape[0]} != golden {golden.shape[1]}x{golden.shape[0]}"}
    a = actual.astype(np.float64)
    g = golden.astype(np.float64)
    diff = np.abs(a - g)
    if diff.max() == 0:
        return {"ssim": 1.0, "tile_ssim": 1.0, "psnr": None, "changed_px": 0, "max_abs": 0, "mean_abs": 0.0}
    ssim, smap = structural_similarity(actual, golden, channel_axis=2, data_range=255, full=True)
    smap = smap.mean(axis=2)
    H, W = smap.shape
    th, tw = max(1, H // TILE), max(1, W // TILE)
    tiles = smap[: th * TILE, : tw * TILE].reshape(th, TILE, tw, TILE).mean(axis=(1, 3)) if H >= TILE and W >= TILE \
        else np.array([[smap.mean()]])
    psnr = float(peak_signal_noise_ratio(golden, actual, data_range=255))
    return {"ssim": float(ssim), "tile_ssim": float(tiles.min()), "psnr": psnr if math.isfinite(psnr) else None,
            "changed_px": changed_pixels(diff), "max_abs": int(diff.max()), "mean_abs": float(diff.mean())}


def changed_pixels(diff: np.ndarray, level: float = 40.0) -> int:
    """Pixels that differ by more than `level` (of 255) inside blobs at least 3x3 px: a moved or
    missing limb survives the 3x3 erosion, one-pixel anti-aliasing differences along edges
    (another GPU or driver) do not."""
    from scipy.ndimage import binary_erosion

    strong = diff.max(axis=2) > level
    return int(binary_erosion(strong, structure=np.ones((3, 3), bool)).sum())


def diff_image(actual: np.ndarray, golden: np.ndarray) -> np.ndarray:
    """[golden | actual | |difference| x4 as a heat map] side by side."""
    if actual.shape != golden.shape:
        h = max(actual.shape[0], golden.shape[0])
        pad = lambda im: np.pad(im, ((0, h - im.shape[0]), (0, 0), (0, 0)))  # noqa: E731
        return np.concatenate([pad(golden), pad(actual)], axis=1)
    d = np.abs(actual.astype(np.int16) - golden.astype(np.int16)).max(axis=2).astype(np.float64)
    d = np.clip(d * 4.0, 0, 255) / 255.0
    heat = np.stack([d, d ** 2 * 0.6, (1 - d) * 0.25], axis=2)
    heat = (heat * 255).astype(np.uint8)
    heat[d == 0] = (16, 16, 24)
    return np.concatenate([golden, actual, heat], axis=1)


@dataclass
class GoldenCase:
    """One motion to check: a name (used in file names) and its scene."""

    name: str
    scene: Scene
    frames: Sequence[int] | None = None   # output frame indices; default: 3 spread over the clip


@dataclass
class ImageResult:
    name: str
    frame: int
    golden: str
    status: str                 # pass | fail | missing | updated
    metrics: dict = field(default_factory=dict)
    actual: str | None = None
    diff: str | None = None

    def to_dict(self) -> dict:
        return {"name": self.name, "frame": self.frame, "golden": self.golden, "status": self.status,
                **self.metrics, "actual": self.actual, "diff": self.diff}


@dataclass
class GoldenReport:
    results: list[ImageResult]
    ssim_min: float
    psnr_min: float
    seconds: float
    gl: dict
    tile_ssim_min: float = TILE_SSIM_MIN
    changed_px_max: int = CHANGED_PX_MAX
    json_path: Path | None = None
    text_path: Path | None = None

    @property
    def ok(self) -> bool:
        return all(r.status in ("pass", "updated") for r in self.results)

    def to_dict(self) -> dict:
        return {"ok": self.ok, "ssim_min": self.ssim_min, "tile_ssim_min": self.tile_ssim_min,
                "changed_px_max": self.changed_px_max,
                "psnr_min": self.psnr_min, "seconds": round(self.seconds, 3),
                "gl": self.gl, "images": [r.to_dict() for r in self.results]}

    def text(self) -> str:
        lines = [f"check-render: {'PASS' if self.ok else 'FAIL'} ({sum(r.status == 'pass' for r in self.results)}"
                 f"/{len(self.results)} images pass; thresholds SSIM >= {self.ssim_min}, worst 32px tile SSIM >= "
                 f"{self.tile_ssim_min}, PSNR >= {self.psnr_min} dB, changed px <= {self.changed_px_max};"
                 f" {self.gl.get('platform')} {self.gl.get('renderer')})"]
        for r in self.results:
            m = r.metrics
            psnr = "inf" if m.get("psnr") is None and m.get("ssim") == 1.0 else (
                f"{m['psnr']:.1f}" if m.get("psnr") is not None else "-")
            ssim = f"{m['ssim']:.4f} (tile {m['tile_ssim']:.3f})" if "ssim" in m else "-"
            extra = f"  diff: {r.diff}" if r.diff else ""
            err = f"  ({m['error']})" if m.get("error") else ""
            lines.append(f"  {r.status.upper():8s} {r.name} frame {r.frame}: SSIM {ssim}  PSNR {psnr} dB"
                         f"  changed px {m.get('changed_px', '-')}  max|d| {m.get('max_abs', '-')}{err}{extra}")
        return "\n".join(lines) + "\n"


def default_frames(n_frames: int, count: int = 3) -> list[int]:
    """`count` frames spread over the clip, avoiding the very first/last frame."""
    if n_frames <= count:
        return list(range(n_frames))
    return sorted({int(round(v)) for v in np.linspace(0.15 * (n_frames - 1), 0.85 * (n_frames - 1), count)})


def golden_name(name: str, frame: int) -> str:
    return f"{name}_f{frame:04d}.png"


def check_scenes(cases: Sequence[GoldenCase], golden_dir: str | Path, report_dir: str | Path | None = None,
                 settings: RenderSettings | None = None, update: bool = False, ssim_min: float = SSIM_MIN,
                 psnr_min: float = PSNR_MIN, tile_ssim_min: float = TILE_SSIM_MIN,
                 changed_px_max: int = CHANGED_PX_MAX) -> GoldenReport:
    """Render each case's frames and compare with `golden_dir/{name}_f{frame:04d}.png`.

    update=True (re)writes the goldens instead of comparing. Failures write `{name}_f..._actual.png`
    and `{name}_f..._diff.png` into `report_dir` (default: golden_dir/../check-render-report).
    The report is written as check-render.json and check-render.txt into report_dir.
    """
    golden_dir = Path(golden_dir)
    report = Path(report_dir) if report_dir is not None else golden_dir.parent / "check-render-report"
    s = settings or REFERENCE_SETTINGS
    t0 = time.perf_counter()
    results: list[ImageResult] = []
    gl: dict = {}
    if update:
        golden_dir.mkdir(parents=True, exist_ok=True)
    for case in cases:
        if not case.name or "/" in case.name or case.name.startswith("."):
            raise RenderInputError(f"invalid golden case name {case.name!r}")
        with FrameStream(case.scene, s) as fs:
            gl = fs.backend.describe()
            frames = list(case.frames) if case.frames is not None else default_frames(fs.n_frames)
            for k in frames:
                if not 0 <= k < fs.n_frames:
                    raise RenderInputError(f"{case.name}: frame {k} out of range 0..{fs.n_frames - 1}")
                img = fs.frame(k)
                gpath = golden_dir / golden_name(case.name, k)
                if update:
                    save_png(gpath, img)
                    results.append(ImageResult(case.name, k, str(gpath), "updated"))
                    continue
                if not gpath.is_file():
                    report.mkdir(parents=True, exist_ok=True)
                    apath = save_png(report / gpath.name.replace(".png", "_actual.png"), img)
                    results.append(ImageResult(case.name, k, str(gpath), "missing",
                                               {"error": "no golden image (run with --update to create it)"},
                                               actual=str(apath)))
                    continue
                golden = np.asarray(Image.open(gpath).convert("RGB"))
                m = compare_images(img, golden)
                ok = ("error" not in m and m["ssim"] >= ssim_min and m["tile_ssim"] >= tile_ssim_min
                      and (m["psnr"] is None or m["psnr"] >= psnr_min) and m["changed_px"] <= changed_px_max)
                r = ImageResult(case.name, k, str(gpath), "pass" if ok else "fail", m)
                if not ok:
                    report.mkdir(parents=True, exist_ok=True)
                    r.actual = str(save_png(report / gpath.name.replace(".png", "_actual.png"), img))
                    r.diff = str(save_png(report / gpath.name.replace(".png", "_diff.png"), diff_image(img, golden)))
                results.append(r)
    rep = GoldenReport(results=results, ssim_min=ssim_min, psnr_min=psnr_min, seconds=time.perf_counter() - t0, gl=gl,
                       tile_ssim_min=tile_ssim_min, changed_px_max=changed_px_max)
    report.mkdir(parents=True, exist_ok=True)
    rep.json_path = _write_text(report / "check-render.json", json.dumps(rep.to_dict(), indent=1))
    rep.text_path = _write_text(report / "check-render.txt", rep.text())
    return rep


def _write_text(path: Path, text: str) -> Path:
    tmp = tmp_beside(path, path.suffix)
    tmp.write_text(text)
    return finalize(tmp, path)
