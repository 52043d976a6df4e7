"""renderer: headless EGL/OSMesa rendering of joint positions and meshes into videos, stills and pages.

Knows nothing of flowcore: it draws arrays (positions [T, J, 3] in centimetres, Y up; parents [J]).

    from renderer import Character, Scene, RenderSettings, render_video
    ch = Character(positions, parents, fps=30, joint_names=names, label="ours")
    render_video(Scene([ch], caption="a person walks"), RenderSettings(width=512, height=512), "out.mp4")

See docs/RENDERING.md for the design and measurements.
"""

from renderer.api import (RenderResult, render_frames, render_grid, render_poster, render_thumbnail,
                          render_video)
from renderer.errors import EncoderError, GLUnavailableError, RenderError, RenderInputError
from renderer.filmstrip import FilmstripResult, render_filmstrip
from renderer.frames import FrameStream
from renderer.scene import Character, Scene
from renderer.settings import RenderSettings

__all__ = [
    "Character", "Scene", "RenderSettings", "FrameStream", "RenderResult", "FilmstripResult",
    "render_video", "render_frames", "render_grid", "render_filmstrip", "render_poster", "render_thumbnail",
    "RenderError", "RenderInputError", "GLUnavailableError", "EncoderError",
]
