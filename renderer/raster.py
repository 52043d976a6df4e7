"""The raster backend: draws the GL engine's `DrawList` (same camera, instances, colours, trails,
contacts, ghosts) with numpy and OpenCV, without a GL context. For CPU-only machines, where Mesa's
llvmpipe spends most of a frame shading the floor (docs/RENDERING.md, Speed).

The frame, back to front (one concern per module):
  1. background + floor: `raster_floor` (table look-ups per pixel, cached per camera configuration);
  2. floor shadows: `raster_shadows` (casters projected along the light into a mask, blurred once);
  3. trails: ribbons on the floor, alpha-blended through one mask per trail;
  4. figures: `raster_shapes` polygons, contact discs first, then every opaque instance of every
     character sorted far to near (painter's algorithm: an arm behind the body is drawn first and
     covered), then ghosts through a layer blended at their opacity. Drawn 2x supersampled inside
     the figures' bounding box only (aa="none": at 1x), box-downsampled.
Text overlays are added by FrameStream, as for GL.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from renderer.camera import Camera
from renderer.engine import DrawList
from renderer.raster_batch import AHEAD, Prepared, prepare_frames
from renderer.raster_floor import FloorRaster
from renderer.raster_shadows import _px_per_cm, draw_shadows
from renderer.raster_shapes import Shapes
from renderer.settings import RenderSettings

SUPERSAMPLE = 2
_engines: dict[tuple[int, int], "RasterEngine"] = {}


@dataclass
class RasterTrail:
    """A root trail: points [N, 3] on the floor (cm), revealed up to the frame, fading with age."""

    points: np.ndarray
    width_cm: float
    color: tuple[float, float, float, float]
    span: float

    def release(self) -> None:
        return None


def get_raster_engine(width: int, height: int) -> "RasterEngine":
    """One engine per frame size (the floor caches are per size)."""
    eng = _engines.get((width, height))
    if eng is None:
        if len(_engines) >= 8:
            _engines.pop(next(iter(_engines)))
        eng = _engines[(width, height)] = RasterEngine(width, height)
    return eng


class RasterEngine:
    """Renders DrawLists to uint8 RGB arrays [H, W, 3] (top row first), like renderer.engine.Engine."""

    kind = "raster"
    ahead = AHEAD          # FrameStream hands this many upcoming DrawLists to `prepare`

    def __init__(self, width: int, height: int):
        # OpenCV on one thread: its images here are small, and parallel_for cost more CPU than it
        # saved (6.3 vs 3.7 ms per 512x512 frame, docs/RENDERING.md) while ffmpeg needs the other
        # core; render workers parallelise across clips instead. Process-wide, like every
        # cv2.setNumThreads.
        cv2.setNumThreads(1)
        self.width, self.height = width, height
        self.floor = FloorRaster(width, height)
        self.settings = RenderSettings()
        self.figure_height = 170.0
        self.light_dir = np.array([0.0, 1.0, 0.0])
        self.profile: dict[str, float] | None = None
        self._ahead: dict[tuple, Prepared] = {}

    def configure(self, settings: RenderSettings, figure_height: float) -> None:
        s = self.settings = settings
        self.figure_height = float(figure_height)
        la, le = math.radians(s.light_azimuth_deg), math.radians(s.light_elevation_deg)
        self.light_dir = np.array([math.sin(la) * math.cos(le), math.sin(le), math.cos(la) * math.cos(le)])
        self.floor.configure(s, figure_height)

    def make_trail(self, points: np.ndarray, width_cm: float, color: tuple[float, float, float, float],
                   span_frames: float) -> RasterTrail:
        return RasterTrail(np.asarray(points, dtype=np.float64), float(width_cm), color, float(span_frames))

    # -- look-ahead (renderer/raster_batch.py) ------------------------------------------------------
    def prepare(self, dls: list[DrawList]) -> None:
        """Build the draws of these frames together; `render` then takes them (keyed by the DrawList's
        source stream and frame). Streams of one size share the engine (render_grid interleaves
        four); past 16 streams' worth of entries all are dropped (memory stays bounded, ~70 kB each)."""
        if len(self._ahead) > 16 * AHEAD:
            self._ahead.clear()
        t0 = _clock() if self.profile is not None else 0.0
        for dl, p in zip(dls, prepare_frames(dls, self.width, self.height, self.light_dir, self.settings)):
            self._ahead[(dl.source, dl.frame)] = p
        if self.profile is not None:
            self.profile["shapes"] = self.profile.get("shapes", 0.0) + _clock() - t0

    def forget(self, source: int) -> None:
        """Drop what was prepared for stream `source` and not drawn (the stream closed)."""
        for key in [k for k in self._ahead if k[0] == source]:
            del self._ahead[key]

    def has_prepared(self, dl: DrawList) -> bool:
        return dl.source is not None and (dl.source, dl.frame) in self._ahead

    def _prepared(self, dl: DrawList) -> Prepared:
        p = self._ahead.pop((dl.source, dl.frame), None) if dl.source is not None else None
        return p if p is not None else prepare_frames([dl], self.width, self.height, self.light_dir, self.settings)[0]

    # -- the frame ---------------------------------------------------------------------------------
    def render(self, dl: DrawList) -> np.ndarray:
        s, cam, W, H = self.settings, dl.camera, self.width, self.height
        flat = s.shading == "flat"
        out = np.empty((H, W, 3), dtype=np.uint8)
        self._t = _clock() if self.profile is not None else 0.0
        prep = self._prepared(dl)
        self._mark("shapes")
        if s.floor:
            f4 = self.floor.draw(out, cam, dl.floor_y, fixed=s.camera == "fixed")
            self._mark("floor")
            if s.shadows and not flat:
                if prep.shadow_px is not None:
                    pen = 4.0 * 2.0 * dl.shadow_radius / float(s.shadow_map_size or 512)
                    draw_shadows(out, f4, prep.shadow_px, prep.shadow_scale, float(s.shadow_strength), pen)
                self._mark("floor_shadow")
            for tr in dl.trails:
                if isinstance(tr, RasterTrail):
                    self._trail(out, tr, cam, dl.frame)
            self._mark("trails")
        else:
            out[:] = np.clip(np.rint(np.asarray(s.background) * 255.0), 0, 255).astype(np.uint8)
        self._figures(out, prep.shapes)
        self._mark("figures")
        return out

    def _mark(self, stage: str) -> None:
        if self.profile is None:
            return
        now = _clock()
        self.profile[stage] = self.profile.get(stage, 0.0) + now - self._t
        self._t = now

    def _trail(self, out: np.ndarray, tr: RasterTrail, cam: Camera, frame: int) -> None:
        """The trail up to `frame`: alpha a * clamp(1 - age / span, 0.15, 1) as GL's TRAIL_FS, in 8
        alpha steps (one polyline each) drawn into a mask, then blended in one pass."""
        n = min(len(tr.points), frame + 1)
        if n < 2:
            return
        H, W = out.shape[:2]
        px, depth = cam.project(tr.points[:n], W, H)
        if (depth <= cam.near).any():
            return
        age = frame - (np.arange(n - 1) + 0.5)
        a = tr.color[3] * np.clip(1.0 - age / max(tr.span, 1.0), 0.15, 1.0)
        level = np.rint(a * 255.0 / 8.0).astype(int) * 8
        thick = max(1, int(round(tr.width_cm * _px_per_cm(cam, W, H, tr.points[n - 1]))))
        # drawn straight into the frame in the colour the ribbon has over the floor's mean colour
        # (GL blends it per pixel; over the checker the two differ by a few levels)
        pts = np.rint((px - 0.5) * 16.0).astype(np.int32)
        col = np.asarray(tr.color[:3]) * 255.0
        floor = np.asarray(self.settings.floor_colors).mean(axis=0) * 255.0
        cuts = np.nonzero(np.diff(level))[0] + 1
        for i0, i1 in zip(np.r_[0, cuts], np.r_[cuts, n - 1]):
            a_i = min(255, int(level[i0])) / 255.0
            c = (a_i * col + (1.0 - a_i) * floor).tolist()
            cv2.polylines(out, [np.ascontiguousarray(pts[i0:i1 + 1])], False, c, thick, cv2.LINE_AA, 4)

    def _figures(self, out: np.ndarray, shapes: dict[str, Shapes | None]) -> None:
        """Contact discs, opaque instances (far to near), ghosts: 2x supersampled in their box."""
        W, H = self.width, self.height
        boxes = [sh.bounds() for sh in shapes.values() if sh is not None and len(sh)]
        if not boxes:
            return
        b = np.array(boxes)
        ss = 1 if self.settings.aa == "none" else SUPERSAMPLE
        x0 = max(0, int(math.floor(b[:, 0].min())) - 2)
        y0 = max(0, int(math.floor(b[:, 1].min())) - 2)
        x1 = min(W, int(math.ceil(b[:, 2].max())) + 2)
        y1 = min(H, int(math.ceil(b[:, 3].max())) + 2)
        if x1 <= x0 or y1 <= y0:
            return
        roi = out[y0:y1, x0:x1]
        w, h = x1 - x0, y1 - y0
        big = roi if ss == 1 else cv2.resize(roi, (w * ss, h * ss), interpolation=cv2.INTER_NEAREST_EXACT)
        origin = np.array([x0, y0], dtype=np.float64)
        for key in ("marker", "opaque"):
            if shapes[key] is not None:
                _fill(big, shapes[key], origin, ss)
        ghosts = shapes["ghost"]
        if ghosts is not None and len(ghosts):
            layer = big.copy()
            mask = np.zeros(big.shape[:2], dtype=np.uint8)
            _fill(layer, ghosts, origin, ss, mask)
            a = float(ghosts.alpha.mean())      # one opacity per ghost character (usually one ghost)
            blend = cv2.addWeighted(big, 1.0 - a, layer, a, 0.0)
            np.copyto(big, blend, where=(mask > 0)[..., None])
        if ss > 1:
            cv2.resize(big, (w, h), dst=roi, interpolation=cv2.INTER_AREA)


def _fill(img: np.ndarray, sh: Shapes, origin: np.ndarray, ss: int, mask: np.ndarray | None = None) -> None:
    """Fill every shape's layers into `img` (pixels of the box at `origin`, scaled by `ss`), far to
    near; `mask` gets the outermost outline (coverage) when given."""
    # pixel centres: frame pixel j is centred at j + 0.5; cv2 puts integer coordinates at centres
    pts = np.rint((ss * (sh.polys - origin) - 0.5) * 16.0).astype(np.int32)
    cols = sh.colors.tolist()
    nl = sh.n_layers.tolist()
    line = cv2.LINE_8
    for i in range(len(sh)):
        pi, ci = pts[i], cols[i]
        for k in range(nl[i]):
            cv2.fillConvexPoly(img, pi[k], ci[k], line, 4)
        if mask is not None:
            cv2.fillConvexPoly(mask, pi[0], 255, line, 4)


def _clock() -> float:
    import time

    return time.process_time()
