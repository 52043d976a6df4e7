"""Rendering a job's motions: the render settings of a job's render dict, the render worker
(`render_task`, run in worker processes: loads a task's arrays, calls the renderer), the text drawn
in a task's video, and the pool of render workers.

Rendering runs in a pool of worker processes (`jobs` > 1, spawn context: no forked torch/GL state)
while later model tasks continue, or inline with jobs == 1. This module's import closure is part of
the render-code version in every render key (flowcore.batch.planning.RENDER_CODE): it imports
nothing of the job schema or the pages.
"""

from __future__ import annotations

import concurrent.futures as cf
import time
from typing import Any, Callable, Mapping

from flowcore.batch.character import character_from_arrays, motion_file_arrays

PAGE_CHECKER_CM = 50.0  # floor tile size of page renders (cm)


def hex_rgb(color: str | None) -> tuple[float, float, float] | None:
    """'#rrggbb' / '#rgb' / a colour name (validated by the job schema) -> an sRGB triple."""
    if not color:
        return None
    from renderer.settings import parse_color

    c = color.strip()
    if len(c) == 4 and c.startswith("#"):
        c = "#" + "".join(ch * 2 for ch in c[1:])
    return parse_color(c)


def caption(t: Any, spec: Mapping[str, Any]) -> str | None:
    """The caption drawn across a task's (flowcore.batch.jobs.PlannedTask) video: `caption: prompt`
    (default; nothing for an empty prompt), `label` (the task's label) or `none`."""
    mode = spec.get("caption", "prompt")
    if mode == "label":
        return t.label or None
    if mode == "none":
        return None
    return t.params.get("prompt") or None


def drawn_label(t: Any, spec: Mapping[str, Any]) -> str:
    """The label drawn in a task's video ('' with `labels: false`)."""
    return t.label if spec.get("labels", True) else ""


def render_settings(spec: Mapping[str, Any], distance: float | None = None, target_y: float | None = None) -> Any:
    """renderer.RenderSettings of a job's render dict (RenderSpec keys; absent new keys keep the
    renderer's defaults). The floor is always y = 0 with world-sized tiles (never moved to the lowest
    joint, never scaled with the figure), so a sunk, floating or small character shows as such.
    `distance` / `target_y` (cm) are a comparison row's shared camera; a `distance` in the spec wins."""
    import renderer

    d = spec.get("distance", "auto")
    kw: dict[str, Any] = {}
    if "azimuth" in spec:
        kw["azimuth_deg"] = float(spec["azimuth"])
    if "elevation" in spec:
        kw["elevation_deg"] = float(spec["elevation"])
    return renderer.RenderSettings(width=spec["width"], height=spec["height"], fps=spec.get("fps"),
                                   camera=spec["camera"], shadows=spec["shadows"], floor=spec["floor"],
                                   floor_y=0.0, checker_size=PAGE_CHECKER_CM,
                                   distance=float(d) if d not in (None, "auto") else distance,
                                   target_y=target_y, show_labels=bool(spec.get("labels", True)),
                                   show_frame_counter=bool(spec.get("counter", True)),
                                   backend=str(spec.get("backend", "auto")), **kw)


def render_task(req: dict) -> dict:
    """Render one task's motion with the renderer: video (H.264 MP4), poster (PNG of the frame
    `poster_frame` names, the frame the page's scrubber starts at) and filmstrip (poses over time in
    one PNG). Runs in worker processes.

    req: {"motion": npz path, "video": path or None (poster only), "poster": path or None,
          "filmstrip": path or None, "filmstrip_frames": int, "render": RenderSpec dict (with the
          resolved "color"), "label": str, "caption": str or None, optional "poster_frame" (wins over
          the spec's), "camera_distance" / "camera_target_y" (cm: a comparison row's shared camera)}.
    Returns {"files": [paths written], "seconds": float, "frames": int, "fps": float,
             "poster_frame": int or None, "notes": [...], "backend": "raster" | "egl" | "osmesa"
             (who drew the frames)}.
    """
    import renderer
    from renderer.api import poster_index

    t0 = time.perf_counter()
    a = motion_file_arrays(req["motion"])
    spec = dict(req["render"])
    settings = render_settings(spec, req.get("camera_distance"), req.get("camera_target_y"))
    if spec.get("style") == "mesh":  # skinned to the motion's rotations: needs the skeleton (flowcore)
        from flowcore.batch.character import motion_to_character
        from flowcore.motion.loading import load_motion
        from renderer.skinning import MeshBinding

        m = load_motion(req["motion"])
        binding = MeshBinding.from_mesh(spec["mesh"], m.skeleton.rest_positions(), list(m.skeleton.parents),
                                        mode="lbs", fit="bbox", up="auto")
        char = motion_to_character(m, label=req.get("label") or "", color=hex_rgb(spec.get("color")),
                                   style="mesh", mesh=binding)
    else:
        char = character_from_arrays(a, label=req.get("label") or "", color=hex_rgb(spec.get("color")),
                                     style=spec.get("style", "stick"))
    scene = renderer.Scene([char], caption=req.get("caption") or None)
    files: list[str] = []
    notes: list[str] = []
    if req.get("video"):
        res = renderer.render_video(scene, settings, req["video"])
        files.append(req["video"])
        n, fps, notes, backend = int(res.frames), float(res.fps), list(res.notes), res.backend
    else:
        with renderer.FrameStream(scene, settings) as fs:
            n, fps, backend = int(fs.n_frames), float(fs.fps), fs.backend.platform
    k = None
    if req.get("poster"):
        k = poster_index(req.get("poster_frame", spec.get("poster_frame", "first")), n)
        renderer.render_poster(scene, settings, req["poster"], frame=k)
        files.append(req["poster"])
    if req.get("filmstrip") and req.get("filmstrip_frames", 0) > 0:
        strip = settings.replace(height=min(settings.height, 320), width=min(settings.width, 320))
        renderer.render_filmstrip(char, strip, req["filmstrip"], n_poses=int(req["filmstrip_frames"]))
        files.append(req["filmstrip"])
    return {"files": files, "seconds": time.perf_counter() - t0, "frames": n, "fps": fps, "poster_frame": k,
            "notes": notes, "backend": backend}


class RenderPool:
    """A run's render workers: `jobs` processes (spawn context), started on first use and used by
    the task renders and the comparison-row renders; closed at the end of the run."""

    def __init__(self, jobs: int):
        self.jobs = max(1, int(jobs))
        self._pool: cf.ProcessPoolExecutor | None = None

    def submit(self, fn: Callable[[dict], dict], req: dict) -> cf.Future:
        if self._pool is None:
            import multiprocessing as mp

            self._pool = cf.ProcessPoolExecutor(max_workers=self.jobs, mp_context=mp.get_context("spawn"))
        return self._pool.submit(fn, req)

    def close(self, cancel: bool = False) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=not cancel, cancel_futures=cancel)
            self._pool = None
