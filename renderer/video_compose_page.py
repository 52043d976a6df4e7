"""The index page's block of supplementary videos: each video with its poster, captions track,
chapter track and a chapter list that seeks the player, and its contact sheet.

Why a block replaced in the written page: `flowreel video` rebuilds videos without rebuilding the
pages, so the index page carries markers (renderer/templates/index.html) and the block between them
is rendered from index_videos.html and put in place (atomic write); the rest of the page is kept.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from renderer.errors import RenderInputError

BEGIN = "<!-- flowreel:videos -->"
END = "<!-- /flowreel:videos -->"
SCRIPT = "video_chapters.js"


@dataclass
class IndexVideo:
    id: str
    title: str
    src: str                      # paths relative to the index page
    poster: str
    vtt: str
    chapters_vtt: str
    contact_sheet: str
    chapters: list[tuple[str, float]] = field(default_factory=list)  # (title, start s)
    note: str = ""


def videos_block(videos: Sequence[IndexVideo]) -> str:
    from renderer.report import make_environment

    return make_environment().get_template("index_videos.html").render(videos=list(videos)).strip()


def show_videos(index: str | Path, videos: Sequence[IndexVideo]) -> Path:
    """Put the block of `videos` between the markers of the written index page `index` (an empty
    block when there are none); copies the chapter script next to the page's other assets."""
    from renderer.report import ASSET_DIR, copy_assets, write_text_atomic

    index = Path(index)
    html = index.read_text(encoding="utf-8")
    a, b = html.find(BEGIN), html.find(END)
    if a < 0 or b < a:
        raise RenderInputError(f"{index}: no '{BEGIN}' marker (an index page from an older flowreel: run the job again)")
    block = videos_block(videos) if videos else ""
    if videos and (ASSET_DIR / SCRIPT).is_file():
        copy_assets(index.parent / "assets", [SCRIPT])
    write_text_atomic(index, html[: a + len(BEGIN)] + block + html[b:])
    return index
