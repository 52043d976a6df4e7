"""Frames of a supplementary video's sections: title and text cards, and grids of clips (a
comparison, a sweep strip, a gallery, one clip) laid out for the video's size inside safe margins,
with a heading, cell labels with colour swatches, row labels and a burned-in caption.

Knows nothing of flowcore: a cell's pictures come from any object with `n_frames`, `fps` and
`frame(k) -> [h, w, 3] uint8` (renderer.FrameStream at the cell size, or a still). Static text is
rasterised once per section (Pillow, renderer.text's fonts) and alpha-blended per frame; cells are
pasted at their place. Sizes are in pixels of the output video; times in frames of the video's fps.

Why safe margins: players, projectors and conference streams crop or overlay the edges; 5 % of each
side (the "action-safe" area of broadcast practice) keeps every label and caption visible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterator, Protocol, Sequence

import numpy as np
from PIL import Image, ImageDraw

from renderer.errors import RenderInputError
from renderer.text import get_font, wrap

RGB = tuple[float, float, float]

SAFE = 0.05                      # fraction of each side kept free of content (action-safe area)
BACKGROUND = (0.965, 0.969, 0.976)  # the pages' light grey: renders (light backgrounds) sit on it
INK = (0.10, 0.11, 0.13)         # text colour
MUTED = (0.33, 0.35, 0.40)       # subtitles, row labels
FADE_SECONDS = 0.3               # `transition: fade`: out and in through the background, 0.15 s each side
MAX_CELL_SIDE = 2048             # a cell's render size is capped (pixels)


class CellSource(Protocol):
    n_frames: int
    fps: float

    def frame(self, k: int) -> np.ndarray: ...


@dataclass
class Still:
    """A cell source that shows one picture for any frame (a missing clip's note, a poster)."""

    image: np.ndarray
    n_frames: int = 1
    fps: float = 30.0

    def frame(self, k: int) -> np.ndarray:
        return self.image


@dataclass
class Cell:
    label: str = ""
    color: RGB | None = None
    note: str | None = None       # drawn instead of a clip (a task that failed or is missing)


@dataclass
class Box:
    x: int
    y: int
    w: int
    h: int


@dataclass
class GridLayout:
    """Where a grid section puts things (pixels of the video frame)."""

    width: int
    height: int
    cell_w: int
    cell_h: int
    cells: list[Box]              # row-major, rows * cols
    labels: list[Box]             # under each cell
    row_labels: list[Box]         # left of each row (empty when there is one row or no labels)
    heading: Box | None
    caption: Box | None
    font_px: int


def _rgb8(c: RGB) -> tuple[int, int, int]:
    return tuple(int(round(255 * max(0.0, min(1.0, v)))) for v in c)  # type: ignore[return-value]


def safe_area(width: int, height: int) -> Box:
    mx, my = int(round(SAFE * width)), int(round(SAFE * height))
    return Box(mx, my, width - 2 * mx, height - 2 * my)


def font_px(height: int, scale: float) -> int:
    """Text size in pixels as a fraction of the frame height (readable at 320x180 and at 4K)."""
    return max(9, int(round(height * scale)))


def grid_layout(width: int, height: int, rows: int, cols: int, aspect: float, heading: bool, caption: bool,
                row_labels: bool, caption_lines: int = 2) -> GridLayout:
    """Cells of `aspect` (width / height) as large as fit rows x cols in the safe area under an
    optional heading and above an optional caption; even cell sizes (they are H.264 renders)."""
    if rows < 1 or cols < 1:
        raise RenderInputError(f"grid of {rows} x {cols} cells")
    safe = safe_area(width, height)
    fp = font_px(height, 0.042)
    line = int(fp * 1.3)
    top = safe.y
    head = None
    if heading:
        head = Box(safe.x, top, safe.w, line + fp // 3)
        top += head.h
    bottom = safe.y + safe.h
    cap = None
    if caption:
        ch = line * caption_lines + fp // 2
        cap = Box(safe.x, bottom - ch, safe.w, ch)
        bottom -= ch + fp // 3
    label_h = line
    gap = max(4, fp // 3)
    rl_w = int(safe.w * 0.14) if row_labels and rows > 1 else 0
    gw = safe.w - rl_w - gap * (cols - 1)
    gh = bottom - top - rows * label_h - gap * (rows - 1)
    if gw < 16 or gh < 16:
        raise RenderInputError(f"no room for {rows} x {cols} cells in a {width}x{height} frame")
    cw = min(gw / cols, gh / rows * aspect, MAX_CELL_SIDE)
    chh = min(cw / aspect, MAX_CELL_SIDE)
    cw, chh = max(16, int(cw) // 2 * 2), max(16, int(chh) // 2 * 2)
    total_w = rl_w + cols * cw + gap * (cols - 1)
    total_h = rows * (chh + label_h) + gap * (rows - 1)
    x0 = safe.x + (safe.w - total_w) // 2 + rl_w
    y0 = top + max(0, (bottom - top - total_h) // 2)
    cells, labels, rls = [], [], []
    for r in range(rows):
        y = y0 + r * (chh + label_h + gap)
        if rl_w:
            rls.append(Box(x0 - rl_w, y, rl_w - gap, chh))
        for c in range(cols):
            x = x0 + c * (cw + gap)
            cells.append(Box(x, y, cw, chh))
            labels.append(Box(x, y + chh, cw, label_h))
    return GridLayout(width, height, cw, chh, cells, labels, rls, head, cap, fp)


def best_wrap(n: int, width: int, height: int, aspect: float, heading: bool, caption: bool) -> tuple[int, int]:
    """(rows, cols) for n cells of `aspect` that gives the largest cells in the frame: a sweep or a
    gallery of nine characters in one row of a 16:9 frame would leave each a ninth of the width."""
    best, best_w = (1, max(1, n)), -1
    for rows in range(1, max(1, n) + 1):
        cols = -(-n // rows)
        if (rows - 1) * cols >= n:          # a whole empty row
            continue
        try:
            g = grid_layout(width, height, rows, cols, aspect, heading, caption, False)
        except RenderInputError:
            continue
        if g.cell_w > best_w:
            best, best_w = (rows, cols), g.cell_w
    return best


# --------------------------------------------------------------------------------------------------
# Static text layers
# --------------------------------------------------------------------------------------------------

class Layer:
    """An RGBA text layer the size of the frame, blended per frame only where it is not empty."""

    def __init__(self, width: int, height: int):
        self.img = Image.new("RGBA", (width, height), (0, 0, 0, 0))
        self.draw = ImageDraw.Draw(self.img)
        self.texts: list[str] = []   # every string drawn (anonymity checks and captions read them)

    def text_centered(self, box: Box, text: str, px: int, color: RGB = INK, bold: bool = False,
                      max_lines: int = 3, valign: str = "middle") -> int:
        """Wrapped, centred text in `box`; returns the height used. A word wider than the box (a
        task id as a row label) sets the text smaller first, down to 60 % of `px`."""
        if not text:
            return 0
        widest = max(text.split(), key=len, default="")
        for p in range(px, max(8, int(px * 0.6)) - 1, -1):
            px = p
            if get_font(p, bold).getlength(widest) <= box.w:
                break
        font = get_font(px, bold)
        lines = wrap(text, font, box.w, max_lines)
        lh = int(px * 1.25)
        h = lh * len(lines)
        y = box.y + {"top": 0, "middle": (box.h - h) // 2, "bottom": box.h - h}[valign]
        for ln in lines:
            w = font.getlength(ln)
            self.draw.text((box.x + (box.w - w) / 2, y), ln, font=font, fill=_rgb8(color) + (255,))
            y += lh
        self.texts.append(text)
        return h

    def label(self, box: Box, text: str, px: int, color: RGB | None) -> None:
        """One line under a cell: a colour swatch (the method's colour) and the label, centred. A label
        wider than its cell is set smaller first (down to 70 % of `px`), cut with an ellipsis only then."""
        if not text:
            return
        for p in range(px, max(8, int(px * 0.7)) - 1, -1):
            px = p
            if get_font(p).getlength(text) <= box.w - (p + p // 3 if color is not None else 0):
                break
        font = get_font(px)
        sw = px if color is not None else 0
        gap = px // 3 if sw else 0
        line = wrap(text, font, max(8, box.w - sw - gap), 1)[0]
        w = sw + gap + font.getlength(line)
        x = box.x + (box.w - w) / 2
        y = box.y + (box.h - px * 1.2) / 2
        if sw:
            m = max(1, px // 6)
            self.draw.rounded_rectangle((x, y + m, x + sw - 2 * m, y + px - m), radius=max(1, m),
                                        fill=_rgb8(color) + (255,))  # type: ignore[arg-type]
        self.draw.text((x + sw + gap, y), line, font=font, fill=_rgb8(INK) + (255,))
        self.texts.append(text)

    def caption(self, box: Box, text: str, px: int, max_lines: int = 2) -> None:
        """The burned-in caption: a translucent white box with dark text, centred at the bottom."""
        if not text:
            return
        font = get_font(px)
        pad = max(3, px // 3)
        lines = wrap(text, font, box.w - 2 * pad, max_lines)
        lh = int(px * 1.25)
        w = int(max(font.getlength(ln) for ln in lines)) + 2 * pad
        h = lh * len(lines) + 2 * pad
        x0 = box.x + (box.w - w) // 2
        y0 = box.y + box.h - h
        self.draw.rounded_rectangle((x0, y0, x0 + w, y0 + h), radius=pad, fill=(255, 255, 255, 230))
        y = y0 + pad
        for ln in lines:
            self.draw.text((box.x + (box.w - font.getlength(ln)) / 2, y), ln, font=font, fill=_rgb8(INK) + (255,))
            y += lh
        self.texts.append(text)

    def blender(self) -> "Blender":
        return Blender(np.asarray(self.img))


class Blender:
    """Blend of a fixed RGBA layer into frames, restricted to the patches where it is not empty
    (runs of rows, split into runs of columns): a 1080p grid's labels and caption cover a few per
    cent of the frame. Integer arithmetic (uint16): out = (frame * (255 - a) + rgb * a + 127) // 255."""

    GAP = 16  # columns of empty alpha that split a band into two patches

    def __init__(self, rgba: np.ndarray):
        a = rgba[..., 3]
        self.patches: list[tuple[int, int, int, int, np.ndarray, np.ndarray]] = []
        for y0, y1 in _runs(a.max(axis=1) > 0, 1):
            for x0, x1 in _runs(a[y0:y1].max(axis=0) > 0, self.GAP):
                p = rgba[y0:y1, x0:x1].astype(np.uint16)
                alpha = p[..., 3:4]
                self.patches.append((y0, y1, x0, x1, 255 - alpha, p[..., :3] * alpha + 127))

    def apply(self, frame: np.ndarray) -> np.ndarray:
        for y0, y1, x0, x1, inv, pre in self.patches:
            region = frame[y0:y1, x0:x1]
            region[:] = ((region.astype(np.uint16) * inv + pre) // 255).astype(np.uint8)
        return frame


def _runs(mask: np.ndarray, gap: int) -> list[tuple[int, int]]:
    """[start, end) runs of True in `mask`, runs closer than `gap` merged."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) > gap)
    starts = np.r_[idx[0], idx[breaks + 1]]
    ends = np.r_[idx[breaks], idx[-1]] + 1
    return [(int(a), int(b)) for a, b in zip(starts, ends)]


def blank(width: int, height: int, color: RGB = BACKGROUND) -> np.ndarray:
    out = np.empty((height, width, 3), dtype=np.uint8)
    out[:] = _rgb8(color)
    return out


def fade_factor(k: int, n: int, fps: float, transition: str) -> float:
    """1 inside a section; towards 0 over its first and last FADE_SECONDS / 2 with `fade`."""
    if transition != "fade" or n <= 2:
        return 1.0
    m = max(1, int(round(FADE_SECONDS / 2 * fps)))
    return float(min(1.0, (k + 0.5) / m, (n - k - 0.5) / m))


def _faded(frame: np.ndarray, f: float, bg: np.ndarray) -> np.ndarray:
    if f >= 1.0:
        return frame
    return (bg.astype(np.float32) + (frame.astype(np.float32) - bg) * f + 0.5).astype(np.uint8)


# --------------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------------

@dataclass
class Section:
    """What one section shows. kind: title | text | grid. `n_frames` at the video's fps.
    Grid sections: `sources[i]` shows in `cells[i]` (row-major, rows x cols; None = empty cell);
    a source's frame for output frame k is its frame floor(k * speed) of the current repeat."""

    kind: str
    width: int
    height: int
    fps: float
    n_frames: int
    text: str = ""
    subtitle: str = ""
    heading: str = ""
    caption: str = ""
    rows: int = 1
    cols: int = 1
    aspect: float = 1.0
    cells: list[Cell | None] = field(default_factory=list)
    row_labels: list[str] = field(default_factory=list)
    speed: float = 1.0
    transition: str = "cut"


def layout_of(s: Section) -> GridLayout:
    return grid_layout(s.width, s.height, s.rows, s.cols, s.aspect, bool(s.heading), bool(s.caption),
                       any(s.row_labels))


def text_layer(s: Section) -> Layer:
    """Everything static a section draws (its title card, or heading, labels and caption)."""
    W, H = s.width, s.height
    layer = Layer(W, H)
    safe = safe_area(W, H)
    if s.kind == "title":
        tp, sp = font_px(H, 0.085), font_px(H, 0.05)
        gap = sp
        probe = Layer(W, H)
        h1 = probe.text_centered(Box(safe.x, 0, safe.w, H), s.text, tp, bold=True)
        h2 = probe.text_centered(Box(safe.x, 0, safe.w, H), s.subtitle, sp) if s.subtitle else 0
        total = h1 + (gap + h2 if h2 else 0)
        y = safe.y + (safe.h - total) // 2
        layer.text_centered(Box(safe.x, y, safe.w, h1), s.text, tp, bold=True, valign="top")
        if s.subtitle:
            layer.text_centered(Box(safe.x, y + h1 + gap, safe.w, h2), s.subtitle, sp, MUTED, valign="top")
    if s.kind == "text":
        layer.text_centered(safe, s.text, font_px(H, 0.065), max_lines=6)
    if s.kind in ("title", "text"):
        if s.caption:
            lay = grid_layout(W, H, 1, 1, 1.0, False, True, False)
            assert lay.caption is not None
            layer.caption(lay.caption, s.caption, lay.font_px)
    if s.kind == "grid":
        lay = layout_of(s)
        if lay.heading is not None:
            layer.text_centered(lay.heading, s.heading, int(lay.font_px * 1.15), bold=True, max_lines=1)
        for cell, box in zip(s.cells, lay.labels):
            if cell is not None:
                layer.label(box, cell.label, int(lay.font_px * 0.85), cell.color)
        for text, box in zip(s.row_labels, lay.row_labels):
            layer.text_centered(box, text, int(lay.font_px * 0.8), MUTED, max_lines=4)
        if lay.caption is not None:
            layer.caption(lay.caption, s.caption, lay.font_px)
    return layer


def note_image(w: int, h: int, text: str) -> np.ndarray:
    """A grey cell with a short note (a clip that is missing)."""
    img = Image.fromarray(blank(w, h, (0.85, 0.86, 0.88)))
    lay = Layer(w, h)
    lay.text_centered(Box(4, 0, w - 8, h), text, max(9, h // 12), MUTED, max_lines=4)
    img.paste(lay.img, (0, 0), lay.img)
    return np.asarray(img)


def section_frames(s: Section, sources: Sequence[CellSource | None] = ()) -> Iterator[np.ndarray]:
    """The section's `n_frames` frames, [H, W, 3] uint8 each."""
    W, H = s.width, s.height
    bg = blank(W, H)
    blend = text_layer(s).blender()
    if s.kind in ("title", "text"):
        card = blend.apply(bg.copy())
        for k in range(s.n_frames):
            yield _faded(card, fade_factor(k, s.n_frames, s.fps, s.transition), bg)
        return
    lay = layout_of(s)
    if len(sources) != len(s.cells):
        raise RenderInputError(f"{len(sources)} sources for {len(s.cells)} cells")
    notes = {i: note_image(lay.cell_w, lay.cell_h, c.note) for i, c in enumerate(s.cells)
             if c is not None and c.note}
    period = max([int(math.ceil(src.n_frames / max(s.speed, 1e-6))) for src in sources if src is not None] or [1])
    for k in range(s.n_frames):
        out = bg.copy()
        local = k % max(period, 1)
        for i, (src, box) in enumerate(zip(sources, lay.cells)):
            if i in notes:
                img = notes[i]
            elif src is None:
                continue
            else:
                img = src.frame(min(int(math.floor(local * s.speed + 1e-9)), src.n_frames - 1))
            if img.shape[:2] != (box.h, box.w):
                img = np.asarray(Image.fromarray(img).resize((box.w, box.h), Image.BILINEAR))
            out[box.y:box.y + box.h, box.x:box.x + box.w] = img
        yield _faded(blend.apply(out), fade_factor(k, s.n_frames, s.fps, s.transition), bg)


def section_texts(s: Section) -> list[str]:
    """Every string a section draws (for the anonymity check and the captions file)."""
    return list(text_layer(s).texts) + [c.note for c in s.cells if c is not None and c.note]


def contact_sheet(stills: Sequence[tuple[np.ndarray, str]], columns: int | None = None,
                  thumb_w: int = 320) -> np.ndarray:
    """One still per section with its caption line ('3  00:05.0  Retargeting'), in a grid."""
    if not stills:
        raise RenderInputError("a contact sheet needs at least one still")
    n = len(stills)
    cols = columns or min(4, n)
    rows = int(math.ceil(n / cols))
    h0, w0 = stills[0][0].shape[:2]
    tw = min(thumb_w, w0)
    th = max(2, int(round(tw * h0 / w0)))
    px = max(10, tw // 22)
    lh = int(px * 1.6)
    gap = max(6, px // 2)
    W = cols * tw + (cols + 1) * gap
    H = rows * (th + lh) + (rows + 1) * gap
    sheet = Image.fromarray(blank(W, H, (1.0, 1.0, 1.0)))
    d = ImageDraw.Draw(sheet)
    font = get_font(px)
    for i, (img, text) in enumerate(stills):
        r, c = divmod(i, cols)
        x, y = gap + c * (tw + gap), gap + r * (th + lh + gap)
        sheet.paste(Image.fromarray(img).resize((tw, th), Image.LANCZOS), (x, y))
        line = wrap(text, font, tw, 1)[0]
        d.text((x, y + th + (lh - px) // 2), line, font=font, fill=_rgb8(INK))
    return np.asarray(sheet)
