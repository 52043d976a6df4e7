"""FrameStream: turns a Scene + RenderSettings into a stream of RGB frames.

Prepares once (resampling, layout, camera path, GPU resources such as trails and meshes), then per
frame only fills instance arrays (computed vectorised in chunks of frames) and draws. Iterating
yields frames one at a time, so memory is flat in the number of frames; `frame(k)` gives random
access for posters, filmstrips and golden checks.
"""

from __future__ import annotations

import itertools

from typing import Iterator

import numpy as np

from renderer.backend import GLBackend, choose_render_backend, get_backend
from renderer.camera import Camera, camera_path
from renderer.engine import DrawList, Engine, MeshDraw
from renderer.errors import RenderInputError
from renderer.geometry import StickLayout, contact_disc_instances, stick_instances
from renderer.mannequin import MannequinLayout, mannequin_instances
from renderer.scene import PreparedScene, Scene, prepare_scene
from renderer.settings import RenderSettings
from renderer.text import TextOverlay

CHUNK = 64
_STREAM_IDS = itertools.count(1)
LODS = (8, 12, 16, 24, 32)
_engines: dict[tuple, Engine] = {}


def get_engine(backend: GLBackend, settings: RenderSettings, width: int, height: int) -> Engine:
    """Engines (programs + framebuffers) are cached per context, size and anti-aliasing mode."""
    key = Engine.key(backend, settings, width, height)
    eng = _engines.get(key)
    if eng is None:
        if len(_engines) >= 8:  # bound GPU memory when many sizes are used in one process
            _, old = _engines.popitem()
            old.release()
        eng = Engine(backend, width, height, settings.aa, settings.msaa_samples, settings.shadow_map_size)
        _engines[key] = eng
    return eng


class FrameStream:
    """Frames of one scene. Use as an iterator (or `with` for prompt GPU clean-up)."""

    def __init__(self, scene: Scene, settings: RenderSettings | None = None, *, text: bool = True):
        settings = settings or RenderSettings()
        self.settings, self.notes = settings.checked()
        s = self.settings
        self.scene = scene
        self.prepared: PreparedScene = prepare_scene(scene, s)
        self.notes += self.prepared.notes
        self.width, self.height = s.width, s.height
        self.fps = self.prepared.fps
        prep = self.prepared
        allpts = np.concatenate([c.positions for c in prep.characters], axis=1)  # [N, P, 3]
        self.cameras: list[Camera] = camera_path(allpts, self.fps, s, prep.floor_y, self.width, self.height)
        lo, hi = allpts.min(axis=1), allpts.max(axis=1)
        self._centres = 0.5 * (lo + hi)
        # Per-frame world box of everything in the figure layer (bodies reach beyond the joints).
        pad = max(0.2 * prep.height if any(c.source.style != "stick" for c in prep.characters) else 0.0,
                  3.0 * max(c.joint_radius for c in prep.characters))
        self._lo = lo - pad
        self._hi = hi + pad
        self._lo[:, 1] = np.minimum(self._lo[:, 1], prep.floor_y - 1.0)
        body_margin = 0.14 * prep.height
        self._shadow_radius = float(np.linalg.norm(allpts - self._centres[:, None, :], axis=-1).max()) + body_margin

        kind, note = choose_render_backend(s.backend, [pc.source.style for pc in prep.characters], s.platform)
        self.notes += [note] if note else []
        if kind == "raster":   # numpy + OpenCV, no GL context (renderer/raster.py)
            from renderer.backend import RasterBackend
            from renderer.raster import get_raster_engine

            self.backend, self.engine = RasterBackend(), get_raster_engine(self.width, self.height)
        else:
            self.backend = get_backend(s.platform)
            if max(self.width, self.height) * (2 if s.aa == "ssaa" else 1) > self.backend.max_size:
                raise RenderInputError(f"{self.width}x{self.height} with aa={s.aa} exceeds this GL's "
                                       f"limit of {self.backend.max_size} px")
            self.engine = get_engine(self.backend, s, self.width, self.height)
        self.engine.configure(s, prep.height)

        self._layouts: list[object] = []
        self._trails = []
        self._meshes: list[object] = []
        for pc in prep.characters:
            ch = pc.source
            if ch.style == "mannequin":
                rest = ch.rest_positions if ch.rest_positions is not None else pc.positions[0]
                names = list(ch.joint_names) if ch.joint_names is not None else None
                self._layouts.append(MannequinLayout.build(pc.parents, names, pc.sides, rest, pc.height))
            else:
                self._layouts.append(StickLayout.from_parents(pc.parents))
            if ch.style == "mesh":
                self._meshes.append(ch.mesh.upload(self.engine))
            else:
                self._meshes.append(None)
            if s.trail and s.floor:
                root = pc.positions[:, int(np.nonzero(pc.parents < 0)[0][0])].copy()
                root[:, 1] = prep.floor_y + 0.08
                col = tuple(float(v) for v in pc.color) + (0.55 * pc.source.opacity,)
                self._trails.append(self.engine.make_trail(root, 0.014 * pc.height, col, 3.0 * self.fps))
        self.overlay: TextOverlay | None = None
        if text:
            labels = [(pc.source.label, pc.color) for pc in prep.characters] if s.show_labels else []
            ov = TextOverlay(self.width, self.height, caption=prep.caption, labels=labels,
                             frame_counter=s.show_frame_counter, n_frames=prep.n_frames, font_size=s.font_size)
            self.overlay = None if ov.empty else ov
        self._chunk: tuple[int, int, list[tuple[str, int, np.ndarray]]] | None = None
        self._token = next(_STREAM_IDS)   # names this stream's DrawLists (DrawList.source)
        cam0 = self.cameras[0]
        if cam0.projection == "orthographic":
            self._px_per_cm = self.height / cam0.ortho_height
        else:
            d = float(np.linalg.norm(np.asarray(cam0.eye) - np.asarray(cam0.target)))
            # 0.8: parts of the figure come closer to the camera than its target
            self._px_per_cm = self.height / (2.0 * 0.8 * d * np.tan(np.radians(cam0.fov_deg) / 2.0))
        self._lods = [self._lod_for(self._max_radius(pc, lay)) for pc, lay in zip(prep.characters, self._layouts)]
        self._marker_lod = min(16, self._lod_for(1.7 * max(pc.joint_radius for pc in prep.characters)))

    # -- sizes -----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.prepared.n_frames

    @property
    def n_frames(self) -> int:
        return self.prepared.n_frames

    # -- instance data -----------------------------------------------------------------------------
    @staticmethod
    def _max_radius(pc: object, lay: object) -> float:
        if isinstance(lay, MannequinLayout):
            return float(lay.radii.max()) if len(lay.radii) else 1.0
        return float(max(pc.joint_radius, pc.bone_radius))  # type: ignore[attr-defined]

    def _lod_for(self, radius_cm: float) -> int:
        """Capsule tessellation for a radius: ~4 px per segment on screen, 8..32 segments."""
        r_px = radius_cm * self._px_per_cm
        want = 2.0 * np.pi * r_px / 4.0
        for seg in LODS:
            if seg >= want:
                return seg
        return LODS[-1]

    def _compute_chunk(self, k0: int, k1: int) -> list[tuple[str, int, np.ndarray]]:
        """Instance groups (kind, tessellation, [F, n, 24]) for frames k0..k1-1 (vectorised)."""
        s, prep = self.settings, self.prepared
        groups: list[tuple[str, int, np.ndarray]] = []
        cc = np.asarray(s.contact_color, dtype=np.float64)
        for pc, lay, lod in zip(prep.characters, self._layouts, self._lods):
            ch = pc.source
            pos = pc.positions[k0:k1]
            contacts = pc.contacts[k0:k1] if (pc.contacts is not None and s.contact_markers) else None
            kind = "ghost" if ch.opacity < 1.0 else "opaque"
            if ch.style == "mesh":
                pass
            elif isinstance(lay, MannequinLayout):
                groups.append((kind, lod, mannequin_instances(pos, lay, pc.joint_colors, ch.opacity)))
            else:
                groups.append((kind, lod, stick_instances(pos, lay, pc.joint_colors, pc.joint_radius,
                                                          pc.bone_radius, ch.opacity, contacts, cc)))
            if contacts is not None and s.floor:
                touching = np.nonzero(pc.contacts.any(axis=0))[0]   # only joints that ever touch
                if len(touching):
                    groups.append(("marker", self._marker_lod,
                                   contact_disc_instances(pos[:, touching], contacts[:, touching], prep.floor_y,
                                                          1.7 * pc.joint_radius, cc)))
        return groups

    def _instances(self, k: int) -> list[tuple[str, int, np.ndarray]]:
        if self._chunk is None or not (self._chunk[0] <= k < self._chunk[1]):
            k1 = min(k + CHUNK, self.n_frames)
            self._chunk = (k, k1, self._compute_chunk(k, k1))
        k0, _, groups = self._chunk
        return [(kind, lod, a[k - k0]) for kind, lod, a in groups]

    def _mesh_draws(self, k: int) -> tuple[list[MeshDraw], list[MeshDraw]]:
        solid, ghost = [], []
        for pc, gpu in zip(self.prepared.characters, self._meshes):
            if gpu is None:
                continue
            ch = pc.source
            rot = pc.rotations[k] if pc.rotations is not None else None
            bones = ch.mesh.bone_matrices(pc.positions[k], rot, pc.sides)
            col = tuple(float(v) for v in (ch.mesh.color or pc.color)) + (float(ch.opacity),)
            (ghost if ch.opacity < 1.0 else solid).append(MeshDraw(mesh=gpu, bones=bones, color=col))
        return solid, ghost

    # -- drawing -----------------------------------------------------------------------------------
    def draw_list(self, k: int) -> DrawList:
        meshes, ghost_meshes = self._mesh_draws(k)
        return DrawList(camera=self.cameras[k], groups=self._instances(k),
                        focus=self._centres[k].copy(),
                        shadow_radius=self._shadow_radius, floor_y=self.prepared.floor_y, frame=k,
                        trails=self._trails, meshes=meshes, ghost_meshes=ghost_meshes,
                        bounds=(self._lo[k], self._hi[k]), source=self._token)

    def frame(self, k: int, text: bool = True) -> np.ndarray:
        """Output frame k as uint8 RGB [H, W, 3], top row first."""
        if not 0 <= k < self.n_frames:
            raise RenderInputError(f"frame {k} out of range 0..{self.n_frames - 1}")
        self.engine.configure(self.settings, self.prepared.height)  # no-op unless another stream ran
        dl = self.draw_list(k)
        ahead = getattr(self.engine, "ahead", 0)
        if ahead and not self.engine.has_prepared(dl):
            # the raster engine builds the next frames' shapes in one pass (renderer/raster_batch.py),
            # up to the end of the instance chunk that draw_list(k) computed
            end = min(k + ahead, self._chunk[1] if self._chunk is not None else k + 1)
            self.engine.prepare([dl] + [self.draw_list(j) for j in range(k + 1, end)])
        img = self.engine.render(dl)
        if text and self.overlay is not None:
            self.overlay.apply(img, k)
        return img

    def __iter__(self) -> Iterator[np.ndarray]:
        for k in range(self.n_frames):
            yield self.frame(k)

    def close(self) -> None:
        forget = getattr(self.engine, "forget", None)
        if forget is not None:
            forget(self._token)
        for tr in self._trails:
            tr.release()
        self._trails = []
        for m in self._meshes:
            if m is not None:
                m.release()
        self._meshes = []

    def __enter__(self) -> "FrameStream":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
