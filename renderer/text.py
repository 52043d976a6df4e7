"""Crisp on-screen text: Pillow rasterises captions, labels and the frame counter at the final
resolution (after anti-aliasing), and they are alpha-blended into the frame. Static text is
rasterised once per video; only the frame counter is redrawn, into a small patch.

Font: DejaVu Sans from Debian's fonts-dejavu-core (/usr/share/fonts/truetype/dejavu), else the copy
that ships inside matplotlib, else Pillow's built-in bitmap font.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

RGB = tuple[float, float, float]

_FONT_DIRS = ("/usr/share/fonts/truetype/dejavu",)


@lru_cache(maxsize=4)
def font_path(bold: bool = False) -> str | None:
    name = "DejaVuSans-Bold.ttf" if bold else "DejaVuSans.ttf"
    for d in _FONT_DIRS:
        p = Path(d) / name
        if p.is_file():
            return str(p)
    try:
        import matplotlib

        p = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / name
        if p.is_file():
            return str(p)
    except ImportError:
        pass
    return None


@lru_cache(maxsize=32)
def get_font(size: int, bold: bool = False) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    path = font_path(bold)
    if path is None:
        return ImageFont.load_default()
    return ImageFont.truetype(path, size)


def wrap(text: str, font: ImageFont.ImageFont | ImageFont.FreeTypeFont, max_width: float, max_lines: int = 3) -> list[str]:
    """Greedy word wrap by rendered pixel width; an ellipsis ends text that does not fit."""
    lines: list[str] = []
    for para in text.splitlines() or [""]:
        words = para.split()
        cur = ""
        for w in words:
            trial = f"{cur} {w}".strip()
            if font.getlength(trial) <= max_width or not cur:
                cur = trial
            else:
                lines.append(cur)
                cur = w
        lines.append(cur)
    if len(lines) > max_lines:
        lines = lines[:max_lines]
        last = lines[-1]
        while last and font.getlength(last + " ...") > max_width:
            last = last[:-1]
        lines[-1] = last.rstrip() + " ..."
    return lines


@dataclass
class _Patch:
    y: int
    x: int
    rgb: np.ndarray    # [h, w, 3] float32 0..255
    alpha: np.ndarray  # [h, w, 1] float32 0..1


def _patch_from_rgba(img: Image.Image, x: int, y: int) -> _Patch:
    a = np.asarray(img, dtype=np.float32)
    return _Patch(y=y, x=x, rgb=a[..., :3], alpha=a[..., 3:4] / 255.0)


def _blend(frame: np.ndarray, p: _Patch) -> None:
    H, W = frame.shape[:2]
    h, w = p.rgb.shape[:2]
    y0, x0 = max(p.y, 0), max(p.x, 0)
    y1, x1 = min(p.y + h, H), min(p.x + w, W)
    if y1 <= y0 or x1 <= x0:
        return
    sy, sx = y0 - p.y, x0 - p.x
    rgb = p.rgb[sy:sy + y1 - y0, sx:sx + x1 - x0]
    a = p.alpha[sy:sy + y1 - y0, sx:sx + x1 - x0]
    region = frame[y0:y1, x0:x1].astype(np.float32)
    frame[y0:y1, x0:x1] = (region + (rgb - region) * a + 0.5).astype(np.uint8)


def _box(lines: Sequence[tuple[str, RGB | None]], font: ImageFont.ImageFont | ImageFont.FreeTypeFont,
         pad: int, text_rgb: RGB = (0.08, 0.09, 0.11), box_alpha: float = 0.72) -> Image.Image:
    """A rounded translucent box with lines of text; a line with a colour gets a colour swatch."""
    asc, desc = font.getmetrics() if hasattr(font, "getmetrics") else (11, 3)
    lh = asc + desc
    sw = lh if any(c is not None for _, c in lines) else 0
    gap = pad // 2 if sw else 0
    w = int(max(font.getlength(t) for t, _ in lines)) + 2 * pad + sw + gap
    h = lh * len(lines) + 2 * pad + (len(lines) - 1) * (pad // 3)
    img = Image.new("RGBA", (max(w, 1), max(h, 1)), (0, 0, 0, 0))
    d = ImageDraw.Draw(img)
    d.rounded_rectangle((0, 0, w - 1, h - 1), radius=max(2, pad), fill=(255, 255, 255, int(255 * box_alpha)))
    y = pad
    tc = tuple(int(255 * v) for v in text_rgb) + (255,)
    for text, col in lines:
        x = pad
        if sw:
            if col is not None:
                c = tuple(int(255 * v) for v in col) + (255,)
                m = max(2, lh // 5)
                d.rounded_rectangle((x + m, y + m, x + sw - m, y + lh - m), radius=max(1, m), fill=c)
            x += sw + gap
        d.text((x, y), text, font=font, fill=tc)
        y += lh + pad // 3
    return img


class TextOverlay:
    """Caption (top left, wrapped), labels with colour swatches (bottom left), frame counter
    (top right). All sizes scale with the frame height unless `font_size` is given."""

    def __init__(self, width: int, height: int, caption: str | None = None,
                 labels: Sequence[tuple[str, RGB | None]] = (), frame_counter: bool = False,
                 n_frames: int = 0, font_size: int | None = None):
        self.width, self.height = width, height
        size = font_size or max(10, int(round(height * 0.032)))
        self.font = get_font(size)
        self.pad = max(3, size // 3)
        self.margin = max(4, size // 2)
        self.patches: list[_Patch] = []
        self.n_frames = n_frames
        self.counter = frame_counter and n_frames > 0
        counter_w = 0
        if self.counter:
            probe = _box([(self._counter_text(n_frames - 1), None)], self.font, self.pad)
            counter_w = probe.width + self.margin
        if caption:
            maxw = width - 2 * self.margin - 2 * self.pad - counter_w
            lines = wrap(caption, self.font, max(maxw, width * 0.3))
            img = _box([(ln, None) for ln in lines], self.font, self.pad)
            self.patches.append(_patch_from_rgba(img, self.margin, self.margin))
        labels = [(t, c) for t, c in labels if t]
        if labels:
            img = _box(list(labels), self.font, self.pad)
            self.patches.append(_patch_from_rgba(img, self.margin, height - self.margin - img.height))
        self._counter_cache: dict[int, _Patch] = {}

    def _counter_text(self, k: int) -> str:
        digits = len(str(self.n_frames))
        return f"{k + 1:>{digits}d} / {self.n_frames}"

    @property
    def empty(self) -> bool:
        return not self.patches and not self.counter

    def apply(self, frame: np.ndarray, k: int) -> np.ndarray:
        """Blend the text into `frame` [H, W, 3] uint8 in place (and return it) for output frame k."""
        for p in self.patches:
            _blend(frame, p)
        if self.counter:
            img = _box([(self._counter_text(k), None)], self.font, self.pad)
            _blend(frame, _patch_from_rgba(img, self.width - self.margin - img.width, self.margin))
        return frame


def label_image(img: np.ndarray, text: str, color: RGB | None = None, font_size: int | None = None,
                where: str = "top") -> np.ndarray:
    """A copy of `img` with one label box (used by grids and filmstrips)."""
    out = np.array(img, copy=True)
    H, W = out.shape[:2]
    size = font_size or max(10, int(round(H * 0.04)))
    font = get_font(size)
    pad = max(3, size // 3)
    box = _box([(t, color) for t in wrap(text, font, W - 4 * pad, 2)], font, pad)
    m = max(4, size // 2)
    y = m if where == "top" else H - m - box.height
    _blend(out, _patch_from_rgba(box, (W - box.width) // 2, y))
    return out
