"""The raster backend's look-ahead: the figures' shapes, the contact discs' colours and the shadow
outlines of several frames (`AHEAD`, within FrameStream's instance chunk) built in one vectorised
pass, then drawn frame by frame.

Why: a frame has ~50 instances, so building its shapes is ~150 numpy calls on tiny arrays, and
numpy's per-call cost, not the arithmetic, was 1.4 ms of a 5.8 ms frame at 512x512 (most of the
raster backend's geometry). Sixteen frames in one pass pay that cost once. Every camera-dependent
step takes the camera per record (`raster_shapes.FrameCams`), so the result is the same as frame
by frame (tests/test_raster.py compares both).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from renderer.engine import DrawList
from renderer.raster_shadows import shadow_pixels_rows
from renderer.raster_shapes import FrameCams, Shapes, build_shapes_rows, shade
from renderer.settings import RenderSettings

AHEAD = 16                                            # frames prepared together
CODE = {"marker": 0.0, "opaque": 1.0, "ghost": 2.0}   # the group kind, carried in the record's float 22


@dataclass
class Prepared:
    """What one frame draws: {"marker" | "opaque" | "ghost": Shapes or None} (far to near) and the
    floor shadows' outlines in pixels [n, P, 2] with the screen scale there (px per cm)."""

    shapes: dict[str, Shapes | None]
    shadow_px: np.ndarray | None
    shadow_scale: float


def prepare_frames(dls: Sequence[DrawList], W: int, H: int, light_dir: np.ndarray,
                   s: RenderSettings) -> list[Prepared]:
    """Prepared draws for each DrawList (one vectorised pass over all of them)."""
    flat = s.shading == "flat"
    cams = FrameCams.of([dl.camera for dl in dls], W, H)
    parts, frames, cast, cast_frames = [], [], [], []
    for i, dl in enumerate(dls):
        for kind, _, g in dl.groups:
            if not len(g):
                continue
            g = np.array(g, dtype=np.float64)
            g[:, 22] = CODE[kind]
            parts.append(g)
            frames.append(np.full(len(g), i, dtype=np.intp))
            if kind != "marker":
                cast.append(g)
                cast_frames.append(frames[-1])
    n = len(dls)
    if not parts:
        return [Prepared({k: None for k in CODE}, None, 1.0) for _ in dls]
    sh = build_shapes_rows(np.concatenate(parts), np.concatenate(frames), cams, W, H, light_dir, flat)
    marker = sh.kind == CODE["marker"]
    if marker.any():
        _marker_colors(sh, marker, cams.back[sh.frame[marker]], light_dir, s, flat)
    shadow_px: list = [None] * n
    scale = np.ones(n)
    if s.floor and s.shadows and not flat and cast:
        floor_y = float(dls[0].floor_y)
        shadow_px, scale = shadow_pixels_rows(np.concatenate(cast), np.concatenate(cast_frames), cams, n,
                                              light_dir, floor_y, W, H)
    cuts = np.searchsorted(sh.frame, np.arange(n + 1))
    out = []
    for i in range(n):
        part = sh.select(slice(cuts[i], cuts[i + 1]))
        shapes = {k: part.select(part.kind == v) for k, v in CODE.items()}
        out.append(Prepared(shapes, shadow_px[i], float(scale[i])))
    return out


def _marker_colors(sh: Shapes, rows: np.ndarray, V: np.ndarray, light_dir: np.ndarray, s: RenderSettings,
                   flat: bool) -> None:
    """Contact discs (rows of `sh`, in place): lit as the floor-facing discs they are, seen along V
    [n, 3], 0.9 opaque over the floor (blended with the floor's mean colour: the discs are small);
    one layer each."""
    base = sh.colors[rows, 0] / 255.0
    if not flat:
        normal = np.broadcast_to(np.array([0.0, 1.0, 0.0]), base.shape)
        col = shade(base, np.full(len(base), 0.6), normal, V, light_dir)
    else:
        col = base * 255.0
    floor = np.asarray(s.floor_colors).mean(axis=0) * 255.0
    a = sh.alpha[rows, None]
    sh.colors[rows, 0] = np.clip(a * col + (1 - a) * floor, 0, 255)
    sh.n_layers[rows] = 1
