"""RenderSettings: everything about *how* a scene is drawn and encoded (not *what* is drawn).

Units: centimetres, degrees for user-facing angles, seconds. Colours are sRGB triples in [0, 1].
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Sequence

from renderer.errors import RenderInputError

RGB = tuple[float, float, float]

MAX_SIDE = 4096          # larger frames are capped (with a note): llvmpipe needs ~1 s per 8k frame
MIN_SIDE = 16
MAX_PIXELS = 4096 * 4096

CAMERAS = ("follow", "fixed", "orbit")
PROJECTIONS = ("perspective", "orthographic")
AA_MODES = ("edge", "msaa", "ssaa", "none")
CODECS = ("h264", "vp9")
SHADINGS = ("lit", "flat")
STYLES = ("stick", "mannequin", "mesh")
# Who draws the frames: "gl" (moderngl on EGL/OSMesa), "raster" (numpy + OpenCV, no GL context; stick
# and mannequin styles), "auto" (raster where GL is a software rasteriser such as llvmpipe, GL on a
# GPU; meshes always GL). renderer.backend.choose_render_backend decides; docs/RENDERING.md.
BACKENDS = ("auto", "gl", "raster")
RASTER_STYLES = ("stick", "mannequin")

# The H.264 encoder settings of every renderer video (the one place to change them; encode.VideoWriter
# and RenderSettings take their defaults from here). ultrafast + tune animation: ~2.4 ms of ffmpeg CPU
# per 512² frame instead of ~5.5 (veryfast), SSIM against the rendered frames 0.992 (veryfast: 0.991),
# files ~2.7x larger (docs/RENDERING.md, Speed).
H264_PRESET = "ultrafast"
H264_TUNE: str | None = "animation"
H264_CRF = 20


@dataclass
class RenderSettings:
    """How to render. Defaults give a 512x512 follow-camera H.264 video with shadows and analytic
    edge anti-aliasing (aa="msaa" is the higher-quality, ~2x slower alternative on llvmpipe)."""

    width: int = 512
    height: int = 512
    fps: float | None = None               # output fps; None = the scene's (first character's) fps
    speed: float = 1.0                     # playback speed (2 = twice as fast; frames are resampled)
    frame_range: tuple[int, int] | None = None  # [start, stop) in source frames of the scene
    # camera
    camera: str = "follow"                 # follow | fixed | orbit
    projection: str = "perspective"        # perspective | orthographic
    fov_deg: float = 35.0                  # vertical field of view (perspective)
    azimuth_deg: float = 30.0              # around +Y, 0 = camera on +Z looking at the character's front
    elevation_deg: float = 15.0            # above the horizon
    distance: float | None = None          # cm from the target; None = auto-framing
    target_y: float | None = None          # look-at height in cm; None = middle of the clip's extent
    margin: float = 1.12                   # auto-framing slack (>1 leaves room around the figure)
    follow_smoothing_s: float = 0.6        # Gaussian sigma of the follow target (seconds)
    orbit_period_s: float = 10.0           # one full turn of the orbit camera
    # lighting and scene
    shadows: bool = True
    shadow_map_size: int | None = None     # texels; None = 512 up to 720 px frames, else 1024
    shadow_strength: float = 0.55          # 0 = no darkening, 1 = black shadows
    light_azimuth_deg: float = 40.0
    light_elevation_deg: float = 60.0
    shading: str = "lit"                   # lit | flat (flat = unlit base colours, for tests/masks)
    background: RGB = (0.93, 0.94, 0.96)
    floor: bool = True
    floor_colors: tuple[RGB, RGB] = ((0.87, 0.88, 0.90), (0.77, 0.79, 0.82))
    checker_size: float | None = None      # cm per tile; None = ~0.3 x figure height
    floor_y: float | None = None           # None = 0 cm, lowered to the lowest joint if the motion goes below;
                                           # 0.0 = always y=0 (pages: a sunk or floating motion shows as such)
    fog: bool = False
    fog_density: float = 1.0               # relative; 1 = background reached at ~4x the camera distance
    trail: bool = True                     # root trajectory on the floor
    contact_markers: bool = True           # discs under contacting feet, feet highlighted
    contact_color: RGB = (1.0, 0.78, 0.10)
    joint_radius: float | None = None      # cm; None = 1.6 % of the figure height
    bone_radius: float | None = None       # cm; None = 0.62 x joint radius
    # text
    caption: str | None = None             # e.g. the prompt; wrapped across the top
    show_frame_counter: bool = True
    show_labels: bool = True               # character labels (method names) at the bottom
    font_size: int | None = None           # px; None = scales with the frame height
    # quality and encoding
    aa: str = "edge"                       # edge (analytic silhouettes, ~free) | msaa (4x) | ssaa (2x2) | none
    msaa_samples: int = 4
    codec: str = "h264"                    # h264 (MP4) | vp9 (WebM)
    crf: int | None = None                 # None = H264_CRF (20) for H.264, 34 for VP9
    preset: str = H264_PRESET              # x264 preset (tune: H264_TUNE)
    encoder_threads: int = 0               # 0 = ffmpeg's choice
    platform: str = "auto"                 # auto | egl | osmesa
    # gl | raster | auto. The library default stays "gl" (its pixel tests and goldens are GL); the CLI
    # and job renders default to "auto" (raster on CPU-only machines).
    backend: str = "gl"

    def replace(self, **changes: object) -> "RenderSettings":
        return dataclasses.replace(self, **changes)

    def checked(self) -> tuple["RenderSettings", list[str]]:
        """Validate; return adjusted settings and human-readable notes about what was adjusted.

        Odd sizes are rounded up to even (H.264 yuv420p needs even sizes); sizes above MAX_SIDE are
        capped keeping the aspect ratio. Impossible values raise RenderInputError.
        """
        notes: list[str] = []
        w, h = self.width, self.height
        for name, v in (("width", w), ("height", h)):
            if not isinstance(v, int) or isinstance(v, bool):
                raise RenderInputError(f"{name} must be an integer number of pixels, got {v!r}")
            if v < MIN_SIDE:
                raise RenderInputError(f"{name}={v} px is too small; expected at least {MIN_SIDE}")
        if max(w, h) > MAX_SIDE:
            scale = MAX_SIDE / max(w, h)
            nw, nh = max(MIN_SIDE, int(w * scale)), max(MIN_SIDE, int(h * scale))
            notes.append(f"size {w}x{h} exceeds the {MAX_SIDE} px cap; rendering {nw}x{nh} instead")
            w, h = nw, nh
        if w % 2 or h % 2:
            nw, nh = w + w % 2, h + h % 2
            notes.append(f"size {w}x{h} rounded up to even {nw}x{nh} (H.264 yuv420p needs even sizes)")
            w, h = nw, nh
        _one_of("camera", self.camera, CAMERAS)
        _one_of("projection", self.projection, PROJECTIONS)
        _one_of("aa", self.aa, AA_MODES)
        _one_of("codec", self.codec, CODECS)
        _one_of("shading", self.shading, SHADINGS)
        _one_of("backend", self.backend, BACKENDS)
        if self.fps is not None and not (0 < self.fps <= 240):
            raise RenderInputError(f"fps={self.fps} out of range; expected 0 < fps <= 240")
        if not (0.05 <= self.speed <= 20):
            raise RenderInputError(f"speed={self.speed} out of range; expected 0.05 .. 20")
        if not (1.0 <= self.fov_deg <= 150.0):
            raise RenderInputError(f"fov_deg={self.fov_deg} out of range; expected 1 .. 150")
        if not (-89.0 <= self.elevation_deg <= 89.0):
            raise RenderInputError(f"elevation_deg={self.elevation_deg} out of range; expected -89 .. 89")
        if not (1.0 <= self.light_elevation_deg <= 90.0):
            raise RenderInputError("light_elevation_deg must be in 1 .. 90 (the light shines from above)")
        if self.frame_range is not None:
            a, b = self.frame_range
            if a < 0 or b <= a:
                raise RenderInputError(f"frame_range={self.frame_range}: expected 0 <= start < stop")
        sm = self.shadow_map_size
        if sm is None:
            sm = 512 if max(w, h) <= 720 else 1024
        if sm not in (256, 512, 1024, 2048, 4096):
            raise RenderInputError("shadow_map_size must be one of 256, 512, 1024, 2048, 4096")
        if self.msaa_samples not in (2, 4, 8, 16):
            raise RenderInputError("msaa_samples must be 2, 4, 8 or 16")
        if self.distance is not None and not (self.distance > 0 and math.isfinite(self.distance)):
            raise RenderInputError(f"distance={self.distance}: expected a positive number of cm")
        if self.target_y is not None and not math.isfinite(self.target_y):
            raise RenderInputError(f"target_y={self.target_y}: expected a finite height in cm")
        for name in ("background", "contact_color"):
            _check_rgb(name, getattr(self, name))
        for c in self.floor_colors:
            _check_rgb("floor_colors", c)
        out = self.replace(width=w, height=h, shadow_map_size=sm)
        return out, notes


def _one_of(name: str, value: str, allowed: Sequence[str]) -> None:
    if value not in allowed:
        raise RenderInputError(f"{name}={value!r}; expected one of {', '.join(allowed)}")


def _check_rgb(name: str, value: object) -> None:
    try:
        ok = len(value) == 3 and all(0.0 <= float(v) <= 1.0 for v in value)  # type: ignore[arg-type]
    except TypeError:
        ok = False
    if not ok:
        raise RenderInputError(f"{name}={value!r}: expected an sRGB triple with components in [0, 1]")


def parse_color(text: str) -> RGB:
    """'#rrggbb', 'r,g,b' (0-1 or 0-255) or a matplotlib colour name -> sRGB triple."""
    s = text.strip()
    try:
        if s.startswith("#") and len(s) == 7:
            return tuple(int(s[i:i + 2], 16) / 255.0 for i in (1, 3, 5))  # type: ignore[return-value]
        if "," in s:
            vals = [float(v) for v in s.split(",")]
            if len(vals) == 3:
                if max(vals) > 1.0:
                    vals = [v / 255.0 for v in vals]
                _check_rgb("colour", vals)
                return (vals[0], vals[1], vals[2])
        from matplotlib.colors import to_rgb

        r, g, b = to_rgb(s)
        return (float(r), float(g), float(b))
    except (ValueError, RenderInputError):
        pass
    raise RenderInputError(f"cannot parse colour {text!r}; expected '#rrggbb', 'r,g,b' or a colour name")

