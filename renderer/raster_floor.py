"""The raster backend's floor: the GL floor (box-filtered checker, fade into the background, fog)
drawn with a handful of uint8 table look-ups per pixel instead of a shader.

Why look-ups: under the follow and fixed cameras the camera's orientation, distance and height stay
the same from frame to frame and only its target moves, so the floor point seen by each pixel
*relative to the view centre* is the same in every frame. Once per camera configuration (`_View`)
we therefore store per pixel: the floor coordinates relative to the centre as 8-bit phases of the
checker's period (2 tiles = 256 steps; A8, B8), the fade (with fog) in 16 levels (F4), and per
band of rows the width of the pixel's footprint (which box filter). Per frame the checker is then
`|LUT_u[A8 + du] - LUT_w[B8 + dw]|` (the centre's phase added with uint8 wrap-around; the product
form of GL's checker differs from this only in the corners of the tiles), quantised to 16 levels,
combined with F4 into one index and mapped to RGB by a 256-entry colour table: ~8 vectorised uint8
passes over the rows that show floor. A moving orbit camera recomputes the `_View` every frame
(slower: ~10 ms at 512²).

Units: cm (world), pixels (image, x right, y down, pixel centres at +0.5 as in Camera.project).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from renderer.camera import Camera
from renderer.settings import RenderSettings

FLOOR_FADE = (1.6, 3.6)   # as the GL engine (renderer/engine.py): fade between these camera distances
PHASE = 128               # phase steps per tile (the period of 2 tiles is 256 = one uint8 turn)
LEVELS = 8                # box-filter widths 1, 2, 4, ... 128 phase steps


def _u8(rgb: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """sRGB floats in [0, 1] -> float 0..255 (as GL's unorm8 conversion rounds them)."""
    return np.asarray(rgb, dtype=np.float64) * 255.0


def box_square_wave(p: np.ndarray, w: float) -> np.ndarray:
    """GL's box-filtered square wave (FLOOR_FS): +1 on [0, 1), -1 on [1, 2) tiles (period 2), box
    filtered over `w` tiles; p in tiles."""
    def tri(x: np.ndarray) -> np.ndarray:
        return np.abs(np.mod(x * 0.5, 1.0) - 0.5)
    return 2.0 * (tri(p - 0.5 * w) - tri(p + 0.5 * w)) / w


def wave_luts() -> np.ndarray:
    """[LEVELS, 256] uint8: (1 + box_square_wave) / 2 * 255 at each phase step, per filter width."""
    p = np.arange(256) / PHASE
    out = np.empty((LEVELS, 256), dtype=np.uint8)
    for k in range(LEVELS):
        w = (2.0 ** k) / PHASE
        out[k] = np.clip(np.rint((1.0 + box_square_wave(p, w)) * 127.5), 0, 255).astype(np.uint8)
    return out


@dataclass
class _View:
    """Per-pixel floor data of one camera configuration (see the module docstring)."""

    a8: np.ndarray            # [H, W] uint8 phase of x - centre.x
    b8: np.ndarray            # [H, W] uint8 phase of z - centre.z
    f4: np.ndarray            # [H, W] uint8 fade + fog, 0 (floor) .. 15 (background)
    first: int                # first row that shows any floor
    bands: list[tuple[int, int, int, int, bool]]   # (row0, row1, level u, level w, rows have fade)


class FloorRaster:
    """Draws background + floor into uint8 RGB frames [H, W, 3]; `draw` returns the F4 fade map
    (the floor shadows fade with it)."""

    def __init__(self, width: int, height: int):
        self.width, self.height = width, height
        self._luts = wave_luts()
        self._views: dict[tuple, _View] = {}
        self._tmp = [np.empty((height, width), dtype=np.uint8) for _ in range(3)]
        self._lut3 = np.zeros((256, 1, 3), dtype=np.uint8)
        self._cfg: tuple | None = None
        self._fixed: tuple[tuple, np.ndarray] | None = None
        self.bg = np.zeros(3, dtype=np.uint8)
        self._bg_frame = np.zeros((height, width, 3), dtype=np.uint8)

    def configure(self, s: RenderSettings, figure_height: float) -> None:
        """Colours, tile size and fog of `s` (tile: `checker_size` or 0.3 x the figure height, as GL)."""
        tile = float(s.checker_size or max(10.0, 0.3 * figure_height))
        cfg = (tuple(s.floor_colors[0]), tuple(s.floor_colors[1]), tuple(s.background), tile,
               bool(s.fog and s.shading != "flat"), float(s.fog_density), s.shading == "flat")
        if cfg == self._cfg:
            return
        self._cfg = cfg
        self.tile = tile
        self.fog = cfg[4]
        self.fog_density = cfg[5]
        self.flat = cfg[6]
        c0, c1, bg = _u8(s.floor_colors[0]), _u8(s.floor_colors[1]), _u8(s.background)
        i = np.arange(256)
        chk = ((i >> 4) / 15.0)[:, None]
        fade = ((i & 15) / 15.0)[:, None]
        col = (c0 * (1 - chk) + c1 * chk) * (1 - fade) + bg * fade
        self._lut3[:, 0, :] = np.clip(np.rint(col), 0, 255).astype(np.uint8)
        self.bg = np.clip(np.rint(bg), 0, 255).astype(np.uint8)
        # a whole frame of background: rows above the floor are copied from it (a memcpy; numpy's
        # broadcast of a 3-vector into [rows, W, 3] took 0.5 ms of a 5 ms frame at 512x512)
        self._bg_frame = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._bg_frame[:] = self.bg
        self._views.clear()
        self._fixed = None

    # -- per camera configuration ----------------------------------------------------------------
    @staticmethod
    def _key(cam: Camera, floor_y: float) -> tuple:
        rel = np.asarray(cam.eye, float) - np.asarray(cam.target, float)
        return (cam.projection, round(cam.fov_deg, 6), round(cam.ortho_height, 4),
                *np.round(rel, 4).tolist(), round(float(cam.target[1]) - floor_y, 4))

    def floor_points(self, cam: Camera, floor_y: float) -> tuple[np.ndarray, np.ndarray]:
        """World floor points [H, W, 3] seen at each pixel centre and whether the pixel's ray meets
        the floor in front of the camera [H, W] bool."""
        H, W = self.height, self.width
        inv = np.linalg.inv(cam.view_proj(W / H))
        x = (np.arange(W) + 0.5) / W * 2.0 - 1.0
        y = 1.0 - (np.arange(H) + 0.5) / H * 2.0
        X, Y = np.meshgrid(x, y)
        ends = []
        for z in (-1.0, 1.0):
            v = np.stack([X, Y, np.full_like(X, z), np.ones_like(X)], axis=-1) @ inv.T
            ends.append(v[..., :3] / v[..., 3:4])
        a, b = ends
        dy = b[..., 1] - a[..., 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (floor_y - a[..., 1]) / dy
        ok = np.isfinite(t) & (t > 0.0) & (t < 1.0)
        t = np.where(ok, t, 0.0)
        return a + t[..., None] * (b - a), ok

    def _view(self, cam: Camera, floor_y: float) -> _View:
        key = self._key(cam, floor_y)
        v = self._views.get(key)
        if v is not None:
            return v
        P, ok = self.floor_points(cam, floor_y)
        tgt = np.asarray(cam.target, float)
        dist = float(np.linalg.norm(np.asarray(cam.eye, float) - tgt))
        if cam.projection == "orthographic":
            dist = cam.ortho_height * 1.6
        ru, rw = P[..., 0] - tgt[0], P[..., 2] - tgt[2]
        r = np.hypot(ru, rw)
        e0, e1 = FLOOR_FADE[0] * dist, FLOOR_FADE[1] * dist
        x = np.clip((r - e0) / (e1 - e0), 0.0, 1.0)
        fade = x * x * (3.0 - 2.0 * x)                       # smoothstep
        if self.fog and not self.flat:
            k = self.fog_density / (2.2 * dist)
            d = np.linalg.norm(P - np.asarray(cam.eye, float), axis=-1) * k
            fade = 1.0 - (1.0 - fade) * np.exp(-d * d)
        if self.flat:
            fade = np.zeros_like(fade)
        fade = np.where(ok, fade, 1.0)
        f4 = np.rint(fade * 15.0).astype(np.uint8)
        pu, pw = ru / self.tile * PHASE, rw / self.tile * PHASE
        a8 = np.mod(np.rint(np.where(ok, pu, 0.0)), 256).astype(np.uint8)
        b8 = np.mod(np.rint(np.where(ok, pw, 0.0)), 256).astype(np.uint8)
        # footprint (GL's fwidth) in phase steps, per axis; one box filter per band of rows
        fu = np.abs(np.gradient(pu, axis=1)) + np.abs(np.gradient(pu, axis=0))
        fw = np.abs(np.gradient(pw, axis=1)) + np.abs(np.gradient(pw, axis=0))
        shown = f4 < 15
        rows = np.nonzero(shown.any(axis=1))[0]
        bands: list[tuple[int, int, int, int, bool]] = []
        first = int(rows[0]) if len(rows) else self.height
        prev = None
        for y in range(first, self.height):
            m = shown[y]
            if m.any():
                lu = self._level(float(np.median(fu[y][m])))
                lw = self._level(float(np.median(fw[y][m])))
            else:
                lu = lw = LEVELS - 1
            cur = (lu, lw, bool((f4[y] > 0).any()))
            if prev is not None and cur == prev[2:]:
                bands[-1] = (bands[-1][0], y + 1) + cur
            else:
                bands.append((y, y + 1) + cur)
            prev = (y, y + 1) + cur
        v = _View(a8=a8, b8=b8, f4=f4, first=first, bands=bands)
        if len(self._views) >= 4:          # orbit cameras: one per frame; keep memory bounded
            self._views.pop(next(iter(self._views)))
        self._views[key] = v
        return v

    @staticmethod
    def _level(width_steps: float) -> int:
        if not np.isfinite(width_steps) or width_steps <= 2.0:
            return 0
        # even levels only (filter widths 1, 4, 16, 64 steps): fewer bands of rows, fewer calls
        return int(min(LEVELS - 2, 2 * round(np.log2(width_steps) / 2)))

    # -- per frame -------------------------------------------------------------------------------
    def draw(self, out: np.ndarray, cam: Camera, floor_y: float, fixed: bool = False) -> np.ndarray:
        """Background and floor into `out` [H, W, 3] uint8; returns F4 [H, W] (0 floor .. 15 background).
        `fixed`: the camera does not move during the clip, so the finished floor is reused."""
        v = self._view(cam, floor_y)
        tgt = np.asarray(cam.target, float)
        du = int(np.rint(tgt[0] / self.tile * PHASE)) & 255
        dw = int(np.rint(tgt[2] / self.tile * PHASE)) & 255
        key = (self._key(cam, floor_y), du, dw)
        if fixed and self._fixed is not None and self._fixed[0] == key:
            np.copyto(out, self._fixed[1])
            return v.f4
        y0 = v.first
        np.copyto(out[:y0], self._bg_frame[:y0])
        if y0 < self.height:
            ta, tb, idx = (t[y0:] for t in self._tmp)
            np.add(v.a8[y0:], np.uint8(du), out=ta)
            np.add(v.b8[y0:], np.uint8(dw), out=tb)
            for r0, r1, lu, lw, has_fade in v.bands:
                a, b = r0 - y0, r1 - y0
                cv2.LUT(ta[a:b], self._luts[lu], dst=ta[a:b])
                cv2.LUT(tb[a:b], self._luts[lw], dst=tb[a:b])
                cv2.absdiff(ta[a:b], tb[a:b], dst=idx[a:b])
                np.bitwise_and(idx[a:b], 0xF0, out=idx[a:b])
                if has_fade:
                    np.bitwise_or(idx[a:b], v.f4[r0:r1], out=idx[a:b])
            cv2.applyColorMap(idx, self._lut3, dst=out[y0:])
        if fixed:
            self._fixed = (key, out.copy())
        return v.f4
