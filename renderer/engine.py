"""The GL engine: programs, framebuffers and the per-frame draw (shadow pass, floor, trails,
instanced figures, skinned meshes, ghosts, anti-aliasing resolve, read-back).

Created once per (context, size, anti-aliasing) and reused for every frame; per frame it only
writes instance data (a few kB) and uniforms. Shader features (shadows, fog, flat shading) are
compiled in or out (llvmpipe would otherwise pay for both sides of a uniform branch); programs are
cached per feature set. Knows nothing about motions: it draws a `DrawList`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from renderer import shaders
from renderer.backend import GLBackend
from renderer.camera import Camera, look_at, orthographic
from renderer.geometry import INSTANCE_FLOATS, unit_capsule
from renderer.settings import RenderSettings


SHADOW_LOD = 8
_SIZES = {"f": 4, "i": 4, "u": 4}
FLOOR_FADE = (1.6, 3.6)   # the floor fades into the background between these distances from the view
                          # centre, in camera distances
FLOOR_HALF = 3.7          # half size of the floor quad (camera distances): just past the fade


def _content(prog: Any, buf: Any, parts: list[tuple[str, str]], per_instance: bool = False) -> tuple:
    """A moderngl VAO content tuple for `buf` with (format, attribute) parts; attributes the shader
    compiler removed (e.g. normals in the flat variant) become padding."""
    fmts, names = [], []
    for fmt, name in parts:
        if name in prog:
            fmts.append(fmt)
            names.append(name)
        else:
            n = int(fmt[:-1]) * _SIZES[fmt[-1]]
            fmts.append(f"{n}x")
    layout = " ".join(fmts) + ("/i" if per_instance else "")
    return (buf, layout, *names)


def _m(mat: np.ndarray) -> bytes:
    """numpy 4x4 (row-major maths) -> GLSL column-major float32 bytes."""
    return np.ascontiguousarray(mat.T, dtype=np.float32).tobytes()


@dataclass
class TrailGPU:
    """A ribbon on the floor: vertex buffer [2N, 4] (xyz, frame index); revealed up to the frame."""

    vbo: Any
    n_vertices: int
    color: tuple[float, float, float, float]
    span: float
    vaos: dict = field(default_factory=dict)

    def release(self) -> None:
        for v in self.vaos.values():
            v.release()
        self.vbo.release()


@dataclass
class MeshGPU:
    """A skinned mesh: buffers plus a bone-matrix texture (4 RGBA32F texels per joint)."""

    vbo: Any
    jbo: Any
    wbo: Any
    ibo: Any
    n_joints: int
    bones_tex: Any
    vaos: dict = field(default_factory=dict)

    def release(self) -> None:
        for v in self.vaos.values():
            v.release()
        for b in (self.vbo, self.jbo, self.wbo, self.ibo, self.bones_tex):
            b.release()


@dataclass
class MeshDraw:
    mesh: MeshGPU
    bones: np.ndarray          # [J, 4, 4] world transforms (rest pose -> current pose)
    color: tuple[float, float, float, float]


@dataclass
class DrawList:
    """Everything drawn in one frame. Instance arrays are [N, 24] float32 (see geometry.py)."""

    camera: Camera
    groups: list[tuple[str, int, np.ndarray]]   # (kind: opaque|ghost|marker, mesh segments, [N, 24])
    focus: np.ndarray                     # [3] centre of the shadow casters
    shadow_radius: float                  # cm; bounding radius of all casters about `focus`
    floor_y: float
    frame: int = 0
    trails: list[TrailGPU] = field(default_factory=list)
    meshes: list[MeshDraw] = field(default_factory=list)
    ghost_meshes: list[MeshDraw] = field(default_factory=list)
    bounds: tuple[np.ndarray, np.ndarray] | None = None   # world AABB of the figure layer (padded)
    source: int | None = None             # the FrameStream that made it (look-ahead caches key on it)


@dataclass
class _Programs:
    lit: Any
    skin: Any
    trail: Any
    floor: Any
    floor_shadow: Any
    floor_vao: Any = None
    floor_shadow_vao: Any = None
    floor_inner: Any = None
    floor_inner_vao: Any = None


@dataclass
class _Frame:
    """What one `Engine.render` call hands from phase to phase (set by `_upload`, `_base_layer`)."""

    dl: DrawList
    progs: _Programs                      # the programs of the current shader variant
    shadows: bool                         # the variant draws shadows
    edge: bool                            # aa="edge": figures blended for their analytic silhouettes
    vp: np.ndarray                        # [4, 4] camera view-projection (row-major maths)
    light_vp: np.ndarray                  # [4, 4] light view-projection (orthographic)
    light_centre: np.ndarray              # [3] cm, centre of the shadow frustum (snapped to texels)
    draws: dict[str, list[tuple[Any, Any, int]]]   # kind -> [(lit vao, depth vao, instances)]
    casters: list[tuple[Any, Any, int]]   # shadow casters at SHADOW_LOD, same tuples
    base: Any = None                      # base-layer framebuffer (out_fbo, or the 2x target for SSAA)
    dist: float = 0.0                     # cm; camera distance (orthographic: 1.6 x view height)
    focus_xz: tuple[float, float] = (0.0, 0.0)   # cm; view centre on the floor

    @property
    def floors(self) -> tuple:
        """The floor program(s): the fading floor, plus the fade-free one where the variant has it."""
        p = self.progs
        return (p.floor,) if p.floor_inner is None else (p.floor, p.floor_inner)


class Engine:
    """Renders DrawLists to uint8 RGB arrays [H, W, 3] (top row first)."""

    def __init__(self, backend: GLBackend, width: int, height: int, aa: str = "msaa", msaa_samples: int = 4,
                 shadow_map_size: int = 1024):
        import moderngl

        self.backend = backend
        self.ctx = ctx = backend.ctx
        backend.make_current()
        self.width, self.height = width, height
        self._mgl = moderngl
        self.aa = aa
        self.scale = 2 if aa == "ssaa" else 1
        samples = min(msaa_samples, backend.max_samples) if aa == "msaa" else 0
        self.samples = samples if samples >= 2 else 0
        rw, rh = width * self.scale, height * self.scale
        if max(rw, rh) > backend.max_size:
            raise ValueError(f"{rw}x{rh} exceeds the GL limit {backend.max_size}")
        self.rw, self.rh = rw, rh

        quad = np.array([-1, -1, 1, -1, -1, 1, 1, 1], dtype=np.float32)
        self.quad_vbo = ctx.buffer(quad.tobytes())
        self.p_depth = ctx.program(vertex_shader=shaders.DEPTH_VS, fragment_shader=shaders.DEPTH_FS)
        self.p_skin_depth = ctx.program(vertex_shader=shaders.SKINNED_DEPTH_VS, fragment_shader=shaders.DEPTH_FS)
        self._programs: dict[tuple, _Programs] = {}
        self.variant: tuple = ()

        self._lods: dict[int, tuple[Any, Any]] = {}   # capsule segments -> (vbo, ibo)
        self._inst: dict[tuple, list[Any]] = {}   # (kind, lod) -> [buffer, capacity, {variant: vao}, depth vao]
        self.footprint_vbo = ctx.buffer(reserve=4 * 3 * 4, dynamic=True)
        self.p_down = None
        if self.scale > 1:
            self.p_down = ctx.program(vertex_shader=shaders.DOWNSAMPLE_VS, fragment_shader=shaders.DOWNSAMPLE_FS)
            self.p_down["u_src"].value = 2
            self.down_vao = ctx.vertex_array(self.p_down, [(self.quad_vbo, "2f", "in_pos")])

        if self.samples:
            # Resolved by a shader pass (texelFetch of every sample): ~2x cheaper than a blit on llvmpipe.
            # The multisampled figure layer covers only the figures' screen rectangle (grown on
            # demand, see _layer): clearing and resolving then scale with the figures, not the frame.
            self.ms_tex = None
            self._layer_size = (0, 0)
            self.fbo = None
            self.p_resolve = ctx.program(vertex_shader=shaders.DOWNSAMPLE_VS,
                                         fragment_shader=shaders.RESOLVE_FS.replace("NSAMPLES", str(self.samples)))
            self.p_resolve["u_src"].value = 3
            self.rect_vbo = ctx.buffer(reserve=8 * 4, dynamic=True)
            self.rect_resolve_vao = ctx.vertex_array(self.p_resolve, [(self.rect_vbo, "2f", "in_pos")])
        elif self.scale > 1:
            self.big_tex = ctx.texture((rw, rh), 4)
            self.big_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self.big_tex.repeat_x = self.big_tex.repeat_y = False
            self.fbo = ctx.framebuffer(color_attachments=[self.big_tex],
                                       depth_attachment=ctx.depth_renderbuffer((rw, rh)))
        else:
            self.fbo = None
        self.out_fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((width, height), 4)],
                                       depth_attachment=ctx.depth_renderbuffer((width, height)))
        if self.fbo is None and not self.samples:
            self.fbo = self.out_fbo

        self.shadow_size = shadow_map_size
        self.shadow_tex = ctx.depth_texture((shadow_map_size, shadow_map_size))
        self.shadow_tex.compare_func = "<="
        self.shadow_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.shadow_tex.repeat_x = self.shadow_tex.repeat_y = False
        self.shadow_fbo = ctx.framebuffer(depth_attachment=self.shadow_tex)
        self._readbuf = bytearray(width * height * 3)
        self.settings = RenderSettings()
        self.figure_height = 170.0
        self.light_dir = np.array([0.0, 1.0, 0.0])
        self._light_rot = look_at(np.zeros(3), -self.light_dir)[:3, :3]
        self._config: tuple | None = None
        self.profile: dict[str, float] | None = None   # set to {} to accumulate CPU seconds per stage
        self._t = 0.0

    def _layer(self, w: int, h: int) -> Any:
        """The multisampled figure-layer framebuffer, at least w x h (grown in 64 px steps)."""
        lw, lh = self._layer_size
        if w > lw or h > lh:
            lw = min(self.rw, max(lw, -(-w // 64) * 64))
            lh = min(self.rh, max(lh, -(-h // 64) * 64))
            if self.fbo is not None:
                self.fbo.release()
                self.ms_tex.release()
                self._layer_depth.release()
            self.ms_tex = self.ctx.texture((lw, lh), 4, samples=self.samples)
            self._layer_depth = self.ctx.depth_renderbuffer((lw, lh), samples=self.samples)
            self.fbo = self.ctx.framebuffer(color_attachments=[self.ms_tex], depth_attachment=self._layer_depth)
            self._layer_size = (lw, lh)
        return self.fbo

    @staticmethod
    def key(backend: GLBackend, settings: RenderSettings, width: int, height: int) -> tuple:
        """Engines are cached by what their GL resources depend on."""
        return (backend.platform, width, height, settings.aa, settings.msaa_samples, settings.shadow_map_size)

    # -- programs --------------------------------------------------------------------------------
    @staticmethod
    def _variant_of(s: RenderSettings) -> tuple:
        flat = s.shading == "flat"
        return (bool(s.shadows and not flat), flat, bool(s.fog and not flat), bool(s.aa == "edge" and not flat))

    def _progs(self) -> _Programs:
        v = self.variant
        p = self._programs.get(v)
        if p is None:
            shadows, flat, fog, edge = v
            d = dict(shadows=shadows, flat=flat, fog=fog)
            ctx = self.ctx
            p = _Programs(
                lit=ctx.program(vertex_shader=shaders.INSTANCED_VS,
                                fragment_shader=shaders.variant(shaders.LIT_FS, edge_aa=edge, **d)),
                skin=ctx.program(vertex_shader=shaders.SKINNED_VS, fragment_shader=shaders.variant(shaders.LIT_FS, **d)),
                trail=ctx.program(vertex_shader=shaders.TRAIL_VS, fragment_shader=shaders.variant(shaders.TRAIL_FS, fog=fog)),
                floor=ctx.program(vertex_shader=shaders.FLOOR_VS,
                                  fragment_shader=shaders.variant(shaders.FLOOR_FS, flat=flat, fog=fog)),
                floor_shadow=ctx.program(vertex_shader=shaders.FLOOR_SHADOW_VS,
                                         fragment_shader=shaders.variant(shaders.FLOOR_SHADOW_FS, shadows=True,
                                                                         soft_shadows=True, fog=fog)))
            p.floor_vao = ctx.vertex_array(p.floor, [(self.quad_vbo, "2f", "in_pos")])
            if not flat:   # the same floor without the fade computation, for rows inside the fade radius
                p.floor_inner = ctx.program(vertex_shader=shaders.FLOOR_VS,
                                            fragment_shader=shaders.variant(shaders.FLOOR_FS, inner=True, fog=fog))
                p.floor_inner_vao = ctx.vertex_array(p.floor_inner, [(self.quad_vbo, "2f", "in_pos")])
            p.floor_shadow_vao = ctx.vertex_array(p.floor_shadow, [(self.footprint_vbo, "3f", "in_pos")])
            self._programs[v] = p
        return p

    def _set(self, prog: Any, name: str, value: Any) -> None:
        if name in prog:
            u = prog[name]
            if isinstance(value, (bytes, bytearray)):
                u.write(value)
            else:
                u.value = value

    def configure(self, settings: RenderSettings, figure_height: float) -> None:
        """Select the shader variant and set per-render uniforms (colours, light, figure scale)."""
        self.backend.make_current()
        cfg = (settings.replace(), float(figure_height))   # by value: ids of dead objects get reused
        if self._config is not None and cfg == self._config:
            return
        self._config = cfg
        self.settings = s = settings
        self.figure_height = float(figure_height)
        la, le = math.radians(s.light_azimuth_deg), math.radians(s.light_elevation_deg)
        self.light_dir = np.array([math.sin(la) * math.cos(le), math.sin(le), math.cos(la) * math.cos(le)])
        self._light_rot = look_at(np.zeros(3), -self.light_dir)[:3, :3]   # light orientation (per config)
        self.variant = self._variant_of(s)
        p = self._progs()
        floors = (p.floor,) if p.floor_inner is None else (p.floor, p.floor_inner)
        for prog in (p.lit, p.skin, p.trail, p.floor_shadow) + floors:
            self._set(prog, "u_shadow_map", 0)
            self._set(prog, "u_shadow_strength", float(s.shadow_strength))
            self._set(prog, "u_shadow_texel", 1.0 / self.shadow_size)
            self._set(prog, "u_bg", tuple(float(v) for v in s.background))
            self._set(prog, "u_light_dir", tuple(float(v) for v in self.light_dir))
            self._set(prog, "u_normal_bias", 0.004 * self.figure_height)
        self._set(p.skin, "u_bones", 1)
        self._set(self.p_skin_depth, "u_bones", 1)
        for fp in floors:
            self._set(fp, "u_c0", tuple(float(v) for v in s.floor_colors[0]))
            self._set(fp, "u_c1", tuple(float(v) for v in s.floor_colors[1]))
            self._set(fp, "u_tile", float(s.checker_size or max(10.0, 0.3 * self.figure_height)))

    # -- buffers -------------------------------------------------------------------------------------
    def _lod(self, segments: int) -> tuple[Any, Any]:
        m = self._lods.get(segments)
        if m is None:
            verts, faces = unit_capsule(segments, max(4, segments // 2))
            m = (self.ctx.buffer(verts.tobytes()), self.ctx.buffer(faces.astype(np.uint32).tobytes()))
            self._lods[segments] = m
        return m

    def _instance_vaos(self, key: tuple, n: int) -> tuple[Any, Any, Any]:
        """(buffer, lit vao, depth vao) for `key` = (kind, lod) with capacity >= n instances."""
        vbo, ibo = self._lod(key[1])
        cur = self._inst.get(key)
        if cur is None or cur[1] < n:
            if cur is not None:
                for v in cur[2].values():
                    v.release()
                cur[3].release()
                cur[0].release()
            cap = max(64, 1 << int(math.ceil(math.log2(max(n, 1)))))
            buf = self.ctx.buffer(reserve=cap * INSTANCE_FLOATS * 4, dynamic=True)
            depth = self.ctx.vertex_array(self.p_depth, [(vbo, "4f", "in_vert"),
                                                         (buf, "16f 16x 4f/i", "i_model", "i_extra")],
                                          index_buffer=ibo, index_element_size=4)
            cur = [buf, cap, {}, depth]
            self._inst[key] = cur
        vao = cur[2].get(self.variant)
        if vao is None:
            prog = self._progs().lit
            vao = self.ctx.vertex_array(prog, [(vbo, "4f", "in_vert"),
                                               _content(prog, cur[0], [("16f", "i_model"), ("4f", "i_color"),
                                                                       ("4f", "i_extra")], per_instance=True)],
                                        index_buffer=ibo, index_element_size=4)
            cur[2][self.variant] = vao
        return cur[0], vao, cur[3]

    def upload_instances(self, key: tuple, inst: np.ndarray) -> tuple[Any, Any, int]:
        n = int(inst.shape[0])
        buf, lit, depth = self._instance_vaos(key, n)
        if n:
            buf.write(np.ascontiguousarray(inst, dtype=np.float32).tobytes())
        return lit, depth, n

    def make_trail(self, points: np.ndarray, width_cm: float, color: tuple[float, float, float, float],
                   span_frames: float) -> TrailGPU:
        """A flat ribbon along `points` [N, 3] (already on the floor); built once, revealed per frame."""
        p = np.asarray(points, dtype=np.float64)
        n = len(p)
        d = np.gradient(p, axis=0) if n > 1 else np.zeros_like(p)
        side = np.stack([-d[:, 2], np.zeros(n), d[:, 0]], axis=1)
        ln = np.linalg.norm(side, axis=1, keepdims=True)
        side = np.where(ln > 1e-9, side / np.maximum(ln, 1e-12), np.array([1.0, 0.0, 0.0]))
        side *= 0.5 * width_cm
        verts = np.empty((2 * n, 4), dtype=np.float32)
        verts[0::2, :3] = p - side
        verts[1::2, :3] = p + side
        verts[0::2, 3] = verts[1::2, 3] = np.arange(n)
        return TrailGPU(vbo=self.ctx.buffer(verts.tobytes()), n_vertices=2 * n, color=color, span=span_frames)

    def _trail_vao(self, tr: TrailGPU) -> Any:
        vao = tr.vaos.get(self.variant)
        if vao is None:
            vao = self.ctx.vertex_array(self._progs().trail, [(tr.vbo, "3f 1f", "in_pos", "in_t")])
            tr.vaos[self.variant] = vao
        return vao

    def make_mesh(self, vertices: np.ndarray, normals: np.ndarray, faces: np.ndarray, joints: np.ndarray,
                  weights: np.ndarray, n_joints: int) -> MeshGPU:
        """Upload a skinned mesh: vertices/normals [V, 3] (rest pose, cm), joints [V, 4] int, weights [V, 4]."""
        ctx = self.ctx
        vf = np.concatenate([vertices, normals], axis=1).astype(np.float32)
        tex = ctx.texture((4, n_joints), 4, dtype="f4")
        tex.filter = (self._mgl.NEAREST, self._mgl.NEAREST)
        return MeshGPU(vbo=ctx.buffer(vf.tobytes()),
                       jbo=ctx.buffer(np.ascontiguousarray(joints, dtype=np.int32).tobytes()),
                       wbo=ctx.buffer(np.ascontiguousarray(weights, dtype=np.float32).tobytes()),
                       ibo=ctx.buffer(np.ascontiguousarray(faces, dtype=np.uint32).tobytes()),
                       n_joints=n_joints, bones_tex=tex)

    def _mesh_vaos(self, m: MeshGPU) -> tuple[Any, Any]:
        vao = m.vaos.get(self.variant)
        if vao is None:
            prog = self._progs().skin
            vao = self.ctx.vertex_array(prog, [_content(prog, m.vbo, [("3f", "in_pos"), ("3f", "in_normal")]),
                                               (m.jbo, "4i", "in_joints"), (m.wbo, "4f", "in_weights")],
                                        index_buffer=m.ibo, index_element_size=4)
            m.vaos[self.variant] = vao
        dvao = m.vaos.get("depth")
        if dvao is None:
            dvao = self.ctx.vertex_array(self.p_skin_depth, [(m.vbo, "3f 12x", "in_pos"), (m.jbo, "4i", "in_joints"),
                                                             (m.wbo, "4f", "in_weights")],
                                         index_buffer=m.ibo, index_element_size=4)
            m.vaos["depth"] = dvao
        return vao, dvao

    # -- per frame -------------------------------------------------------------------------------
    def light_frame(self, focus: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Orthographic light view-projection around `focus` (snapped to shadow texels, so shadows
        do not shimmer as the figure moves) and the frustum's footprint on the floor [4, 3]."""
        L = self.light_dir
        reach = radius + 3.0 * self.figure_height
        rot = self._light_rot                                  # light orientation
        c = rot @ focus
        texel = 2.0 * radius / self.shadow_size
        c[:2] = np.floor(c[:2] / texel) * texel
        centre = rot.T @ c
        v = look_at(centre + L * reach, centre)
        p = orthographic(2.0 * radius, 1.0, max(1.0, reach - radius - 10.0), reach + radius + 4.0 * self.figure_height)
        return p @ v, centre

    def _inner_rows(self, vp: np.ndarray, floor_y: float, centre: tuple[float, float], radius: float) -> int:
        """How many pixel rows from the bottom of the render target see only floor within `radius`
        of `centre` (xz) at their pixel centres. Along a row the floor points lie on a line, so
        their distance from the centre is largest at one of the row's ends: checking both ends of
        every row is exact. 0 when the bottom row is outside (or the floor is not below)."""
        h, w = self.rh, self.rw
        try:
            inv = np.linalg.inv(vp)
        except np.linalg.LinAlgError:
            return 0
        y = (np.arange(h) + 0.5) / h * 2.0 - 1.0
        ends = []
        for x in (-1.0 + 1.0 / w, 1.0 - 1.0 / w):
            pts = []
            for z in (-1.0, 1.0):
                v = np.stack([np.full(h, x), y, np.full(h, z), np.ones(h)], axis=1) @ inv.T
                pts.append(v[:, :3] / v[:, 3:4])
            a, b = pts
            dy = b[:, 1] - a[:, 1]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (floor_y - a[:, 1]) / dy
            p = a + t[:, None] * (b - a)
            r = np.hypot(p[:, 0] - centre[0], p[:, 2] - centre[1])
            ends.append((t > 0.0) & (t < 1.0) & (r < radius * 0.995))
        inside = ends[0] & ends[1]
        return int(h if inside.all() else np.argmin(inside))

    def _footprint(self, centre: np.ndarray, radius: float, floor_y: float,
                   casters: np.ndarray | None) -> np.ndarray:
        """Floor quad [4, 3] covering where shadows can fall: the light-space bounding rectangle of
        this frame's casters (instance start/end points, padded by their radius and the PCF kernel),
        clipped to the shadow frustum and projected onto the floor along the light."""
        L = self.light_dir
        rot = self._light_rot
        s_ax, u_ax = rot[0], rot[1]
        lo, hi = np.array([-radius, -radius]), np.array([radius, radius])
        if casters is not None and len(casters):
            start = casters[:, 12:15].astype(np.float64)
            axis = casters[:, 8:11].astype(np.float64)
            an = np.linalg.norm(axis, axis=1, keepdims=True)
            end = start + axis / np.maximum(an, 1e-9) * casters[:, 20:21]
            pad = np.linalg.norm(casters[:, 0:3], axis=1).max(initial=0.0)
            pad = max(pad, float(an.max(initial=0.0))) + 6.0 * radius / self.shadow_size + 0.5
            pts = np.concatenate([start, end]) - centre
            xy = np.stack([pts @ s_ax, pts @ u_ax], axis=1)
            lo = np.maximum(lo, xy.min(axis=0) - pad)
            hi = np.minimum(hi, xy.max(axis=0) + pad)
            if (hi <= lo).any():
                lo, hi = np.array([-radius, -radius]), np.array([radius, radius])
        out = []
        for x, y in ((lo[0], lo[1]), (hi[0], lo[1]), (lo[0], hi[1]), (hi[0], hi[1])):
            q = centre + x * s_ax + y * u_ax
            out.append(q + ((floor_y - q[1]) / L[1]) * L)
        return np.asarray(out, dtype=np.float32)

    def _bind_bones(self, md: MeshDraw) -> None:
        cols = np.ascontiguousarray(np.transpose(md.bones, (0, 2, 1)), dtype=np.float32)  # columns per joint
        md.mesh.bones_tex.write(cols.tobytes())
        md.mesh.bones_tex.use(location=1)

    def _mark(self, stage: str) -> None:
        """With `profile` on: finish GL work and book the CPU time since the last mark to `stage`
        (process CPU time, so llvmpipe's threads count and other processes do not)."""
        if self.profile is None:
            return
        import time

        self.ctx.finish()
        now = time.process_time()
        self.profile[stage] = self.profile.get(stage, 0.0) + now - self._t
        self._t = now

    # -- the frame, phase by phase ----------------------------------------------------------------
    # Each phase is one `_mark` stage of `profile` (the floor's stage also holds the base layer's
    # set-up, or the trails' stage when there is no floor). GL state is handed from phase to phase
    # as in one straight-line function: a phase relies on what the one before left enabled.
    def render(self, dl: DrawList) -> np.ndarray:
        """Draw one frame of `dl`; returns uint8 RGB [height, width, 3], top row first."""
        self.backend.make_current()
        self._start_profile()
        fr = self._upload(dl)
        self._mark("upload")
        if fr.shadows:
            self._shadow_map(fr)
            self._mark("shadow_map")
        self._base_layer(fr)
        if self.settings.floor:
            self._floor(fr)
            self._mark("floor")
            if fr.shadows:
                self._floor_shadow(fr)
                self._mark("floor_shadow")
        self._trails(fr)
        self._mark("trails")
        rect, layer = None, fr.base
        if self.samples:
            rect = self._screen_rect(dl, dl.camera)
            if rect is not None:
                layer = self._layer_clear(fr, rect)
                self._mark("layer_clear")
        if rect is not None or not self.samples:   # MSAA with nothing on screen: no figure pass
            self._figures(fr, layer)
            self._mark("figures")
        self._resolve(rect)
        self._mark("resolve")
        out = self._readback()
        self._mark("readback")
        return out

    def _start_profile(self) -> None:
        """With `profile` on: finish queued GL work so the first stage starts from a clean clock."""
        if self.profile is not None:
            import time

            self.ctx.finish()
            self._t = time.process_time()

    def _upload(self, dl: DrawList) -> _Frame:
        """Phase "upload": write this frame's instance arrays ([N, 24] float32 each) into their GPU
        buffers and place the light. Groups are uploaded once per (kind, LOD, group index), so each
        group keeps its own buffer across frames; non-marker groups are uploaded a second time at
        SHADOW_LOD as shadow casters (shadows are soft anyway: the coarsest tessellation will do).
        With aa="edge" instances are sorted far to near first (blended silhouettes need it)."""
        cam = dl.camera
        shadows, _flat, _fog, edge = self.variant
        draws: dict[str, list[tuple[Any, Any, int]]] = {"opaque": [], "ghost": [], "marker": []}
        casters: list[tuple[Any, Any, int]] = []
        groups = self._back_to_front(dl.groups, cam) if edge else dl.groups
        for i, (kind, lod, inst) in enumerate(groups):
            if len(inst):
                draws[kind].append(self.upload_instances((kind, lod, i), inst))
                if kind != "marker":
                    casters.append(self.upload_instances(("caster", SHADOW_LOD, i), inst))
        light_vp, light_centre = self.light_frame(dl.focus, dl.shadow_radius)
        return _Frame(dl=dl, progs=self._progs(), shadows=shadows, edge=edge,
                      vp=cam.view_proj(self.width / self.height), light_vp=light_vp, light_centre=light_centre,
                      draws=draws, casters=casters)

    def _shadow_map(self, fr: _Frame) -> None:
        """Phase "shadow_map": depth of every caster (instanced capsules, skinned meshes and their
        ghosts) from the light into `shadow_tex` (shadow_size^2 texels), bound to texture unit 0.
        Back faces go into the map (front-face culling), so lit surfaces show no shadow acne."""
        ctx, mgl, dl = self.ctx, self._mgl, fr.dl
        self.shadow_fbo.use()
        ctx.viewport = (0, 0, self.shadow_size, self.shadow_size)
        self.shadow_fbo.clear(depth=1.0)
        ctx.enable(mgl.DEPTH_TEST | mgl.CULL_FACE)
        ctx.disable(mgl.BLEND)
        ctx.cull_face = "front"
        self.p_depth["u_view_proj"].write(_m(fr.light_vp))
        for _, dep, n in fr.casters:
            dep.render(mgl.TRIANGLES, instances=n)
        if dl.meshes or dl.ghost_meshes:
            self.p_skin_depth["u_view_proj"].write(_m(fr.light_vp))
            for md in dl.meshes + dl.ghost_meshes:
                self._bind_bones(md)
                self._mesh_vaos(md.mesh)[1].render(mgl.TRIANGLES)
        ctx.cull_face = "back"
        self.shadow_tex.use(location=0)

    def _base_layer(self, fr: _Frame) -> None:
        """Bind and clear the base layer (background, floor, floor shadows, trails) and set the
        per-frame uniforms of every program. The base layer is drawn once per pixel at the output
        size (the floor is analytically anti-aliased), or at 2x (rw x rh) for supersampling.

        Sets `fr.base`, `fr.dist` (camera distance in cm; 1.6 x the view height when orthographic:
        fog, floor fade and floor size scale with it) and `fr.focus_xz` (view centre on the floor,
        cm). Leaves depth test, culling and blending off: the floor, drawn first, is a plane and
        needs no depth test or depth writes, so figures are never hidden by it in either
        anti-aliasing path."""
        ctx, s, mgl, P, cam = self.ctx, self.settings, self._mgl, fr.progs, fr.dl.camera
        fr.base = base = self.fbo if self.scale > 1 else self.out_fbo
        base.use()
        ctx.viewport = (0, 0, self.rw, self.rh)
        bg = s.background
        base.clear(bg[0], bg[1], bg[2], 1.0, depth=1.0)
        eye = tuple(float(v) for v in cam.eye)
        dist = float(np.linalg.norm(np.asarray(cam.eye) - np.asarray(cam.target)))
        if cam.projection == "orthographic":
            dist = cam.ortho_height * 1.6
        fr.dist = dist
        fog_k = s.fog_density / (2.2 * dist)
        vpb, lvb = _m(fr.vp), _m(fr.light_vp)
        fr.focus_xz = (float(cam.target[0]), float(cam.target[2]))   # the floor fades around the view centre
        fade = (FLOOR_FADE[0] * dist, FLOOR_FADE[1] * dist)
        for prog in (P.lit, P.floor_shadow, P.trail, P.skin) + fr.floors:
            self._set(prog, "u_view_proj", vpb)
            self._set(prog, "u_light_vp", lvb)
            self._set(prog, "u_eye", eye)
            self._set(prog, "u_fog_k", float(fog_k))
            self._set(prog, "u_focus", fr.focus_xz)
            self._set(prog, "u_fade", fade)
        ctx.disable(mgl.DEPTH_TEST | mgl.CULL_FACE | mgl.BLEND)

    def _floor(self, fr: _Frame) -> None:
        """Phase "floor": the checker quad (FLOOR_HALF camera distances across, fading into the
        background between FLOOR_FADE camera distances of the view centre). Rows of the frame whose
        floor lies entirely inside the fade radius are drawn with the variant that skips the fade
        computation: same quad, so the pixels are bit-identical, only cheaper."""
        ctx, mgl, P, dist = self.ctx, self._mgl, fr.progs, fr.dist
        for fp in fr.floors:
            self._set(fp, "u_center", fr.focus_xz)
            self._set(fp, "u_half", FLOOR_HALF * dist)   # just past the fade into the background
            self._set(fp, "u_floor_y", float(fr.dl.floor_y))
        split = 0 if P.floor_inner is None else self._inner_rows(fr.vp, fr.dl.floor_y, fr.focus_xz,
                                                                  FLOOR_FADE[0] * dist)
        if split:
            ctx.scissor = (0, 0, self.rw, split)
            P.floor_inner_vao.render(mgl.TRIANGLE_STRIP)
            if split < self.rh:
                ctx.scissor = (0, split, self.rw, self.rh - split)
                P.floor_vao.render(mgl.TRIANGLE_STRIP)
            ctx.scissor = None
        else:
            P.floor_vao.render(mgl.TRIANGLE_STRIP)

    def _floor_shadow(self, fr: _Frame) -> None:
        """Phase "floor_shadow": multiply the floor by the shadow map, over the casters' footprint
        only (a floor quad [4, 3] from `_footprint`), so few pixels pay for the PCF lookups. With
        skinned meshes in the frame the footprint is the whole shadow frustum (their extent is not
        known on the CPU). Leaves blending on."""
        ctx, mgl, dl = self.ctx, self._mgl, fr.dl
        cast = [inst for kind, _, inst in dl.groups if kind != "marker" and len(inst)]
        cast_arr = np.concatenate(cast) if cast and not (dl.meshes or dl.ghost_meshes) else None
        self.footprint_vbo.write(self._footprint(fr.light_centre, dl.shadow_radius, dl.floor_y,
                                                 cast_arr).tobytes())
        ctx.enable(mgl.BLEND)
        ctx.blend_func = mgl.DST_COLOR, mgl.ZERO
        fr.progs.floor_shadow_vao.render(mgl.TRIANGLE_STRIP)

    def _trails(self, fr: _Frame) -> None:
        """Phase "trails": alpha-blended ribbons on the floor, each revealed up to the current frame
        (2 vertices per source frame; fewer than 4 vertices draw nothing). They lie on the floor:
        drawn over it without depth writes, so they never cover figures. Leaves depth test on for
        the figures."""
        ctx, mgl, P, dl, base = self.ctx, self._mgl, fr.progs, fr.dl, fr.base
        ctx.enable(mgl.BLEND)
        ctx.blend_func = mgl.SRC_ALPHA, mgl.ONE_MINUS_SRC_ALPHA
        base.depth_mask = False
        for tr in dl.trails:
            self._set(P.trail, "u_now", float(dl.frame))
            self._set(P.trail, "u_span", float(tr.span))
            self._set(P.trail, "u_color", tr.color)
            n = min(tr.n_vertices, 2 * (dl.frame + 1))
            if n >= 4:
                self._trail_vao(tr).render(mgl.TRIANGLE_STRIP, vertices=n)
        base.depth_mask = True
        ctx.enable(mgl.DEPTH_TEST)

    def _rect_ndc(self, rect: tuple[int, int, int, int]) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1): the render-target rectangle `rect` (x, y, w, h in px, GL bottom-left
        origin) in normalised device coordinates [-1, 1]."""
        x, y, w, h = rect
        return (2.0 * x / self.rw - 1.0, 2.0 * y / self.rh - 1.0,
                2.0 * (x + w) / self.rw - 1.0, 2.0 * (y + h) / self.rh - 1.0)

    def _layer_clear(self, fr: _Frame, rect: tuple[int, int, int, int]) -> Any:
        """Phase "layer_clear" (MSAA only): bind and clear the multisampled figure layer to
        transparent, sized to the figures' screen rectangle `rect` (x, y, w, h px) rather than the
        frame, so MSAA costs in proportion to the figures' area; the layer is composited over the
        base in `_resolve`. Crops the figure programs' projection to the rectangle (its NDC ->
        the layer's [-1, 1]). Returns the layer framebuffer."""
        ctx, P = self.ctx, fr.progs
        _, _, w, h = rect
        layer = self._layer(w, h)
        layer.use()
        layer.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.viewport = (0, 0, w, h)
        x0, y0, x1, y1 = self._rect_ndc(rect)
        crop = np.eye(4)
        crop[0, 0], crop[0, 3] = 2.0 / (x1 - x0), -(x1 + x0) / (x1 - x0)
        crop[1, 1], crop[1, 3] = 2.0 / (y1 - y0), -(y1 + y0) / (y1 - y0)
        cvp = _m(crop @ fr.vp)
        for prog in (P.lit, P.skin):
            self._set(prog, "u_view_proj", cvp)
        return layer

    def _figures(self, fr: _Frame, layer: Any) -> None:
        """Phase "figures", into `layer` (the MSAA figure layer, else the base layer): contact
        markers (blended, no depth writes), opaque capsules (blended only with aa="edge", for the
        analytic silhouettes), skinned meshes, then ghosts. Blending uses premultiplied-alpha "over"
        for the alpha channel, because the MSAA layer is composited later."""
        ctx, mgl, P, dl, draws = self.ctx, self._mgl, fr.progs, fr.dl, fr.draws
        ctx.enable(mgl.BLEND)
        ctx.blend_func = mgl.SRC_ALPHA, mgl.ONE_MINUS_SRC_ALPHA, mgl.ONE, mgl.ONE_MINUS_SRC_ALPHA
        layer.depth_mask = False
        for lit, _, n in draws["marker"]:
            lit.render(mgl.TRIANGLES, instances=n)
        layer.depth_mask = True
        if not fr.edge:
            ctx.disable(mgl.BLEND)
        ctx.enable(mgl.CULL_FACE)
        for lit, _, n in draws["opaque"]:
            lit.render(mgl.TRIANGLES, instances=n)
        ctx.disable(mgl.BLEND)
        for md in dl.meshes:
            self._set(P.skin, "u_color", md.color)
            self._bind_bones(md)
            self._mesh_vaos(md.mesh)[0].render(mgl.TRIANGLES)
        if draws["ghost"] or dl.ghost_meshes:
            self._ghosts(fr, layer)
        ctx.disable(mgl.CULL_FACE)

    def _ghosts(self, fr: _Frame, layer: Any) -> None:
        """Translucent ghosts in two passes: a depth pre-pass (blend ZERO, ONE keeps the colour;
        moderngl's color_mask does not reach GL here), then colour at depth <= the pre-pass, so
        only each ghost's nearest surface is blended (no inner faces show through)."""
        ctx, mgl, P, dl = self.ctx, self._mgl, fr.progs, fr.dl
        ctx.enable(mgl.BLEND)
        ctx.blend_func = mgl.ZERO, mgl.ONE
        self._draw_ghosts(fr.draws["ghost"], dl.ghost_meshes, P)
        ctx.blend_func = mgl.SRC_ALPHA, mgl.ONE_MINUS_SRC_ALPHA, mgl.ONE, mgl.ONE_MINUS_SRC_ALPHA
        ctx.depth_func = "<="
        layer.depth_mask = False
        self._draw_ghosts(fr.draws["ghost"], dl.ghost_meshes, P)
        layer.depth_mask = True
        ctx.depth_func = "<"
        ctx.disable(mgl.BLEND)

    def _resolve(self, rect: tuple[int, int, int, int] | None) -> None:
        """Phase "resolve": bring the frame to `out_fbo` (width x height). MSAA: composite the
        figure layer (premultiplied alpha, texelFetch of every sample in a shader: ~2x cheaper than
        a blit on llvmpipe) by a quad over `rect` only. SSAA: 2x2 box downsample of the big
        target. Otherwise everything is already in `out_fbo`: nothing to do."""
        ctx, mgl = self.ctx, self._mgl
        if rect is not None:
            self.out_fbo.use()
            ctx.viewport = (0, 0, self.width, self.height)
            ctx.disable(mgl.DEPTH_TEST)
            ctx.enable(mgl.BLEND)
            ctx.blend_func = mgl.ONE, mgl.ONE_MINUS_SRC_ALPHA
            self.ms_tex.use(location=3)
            self.p_resolve["u_offset"].value = (int(rect[0]), int(rect[1]))
            x0, y0, x1, y1 = self._rect_ndc(rect)
            self.rect_vbo.write(np.array([x0, y0, x1, y0, x0, y1, x1, y1], dtype=np.float32).tobytes())
            self.rect_resolve_vao.render(mgl.TRIANGLE_STRIP)
            ctx.disable(mgl.BLEND)
        elif self.scale > 1:
            self.out_fbo.use()
            ctx.viewport = (0, 0, self.width, self.height)
            ctx.disable(mgl.DEPTH_TEST)
            self.big_tex.use(location=2)
            self.down_vao.render(mgl.TRIANGLE_STRIP)

    def _readback(self) -> np.ndarray:
        """Phase "readback": `out_fbo` into a reused byte buffer, flipped to top row first; returns
        a fresh uint8 array [height, width, 3] (the buffer is overwritten by the next frame)."""
        self.out_fbo.read_into(self._readbuf, components=3, alignment=1)
        img = np.frombuffer(self._readbuf, dtype=np.uint8).reshape(self.height, self.width, 3)
        return np.ascontiguousarray(img[::-1])

    @staticmethod
    def _back_to_front(groups: list[tuple[str, int, np.ndarray]], cam: Camera) -> list[tuple[str, int, np.ndarray]]:
        """Instances sorted far to near within each group, groups ordered far to near (for the
        blended silhouettes of aa="edge")."""
        back = np.asarray(cam.eye, float) - np.asarray(cam.target, float)
        back /= np.linalg.norm(back)
        out = []
        for kind, lod, inst in groups:
            if len(inst) > 1:
                axis = inst[:, 8:11]
                an = np.linalg.norm(axis, axis=1, keepdims=True)
                centre = inst[:, 12:15] + 0.5 * inst[:, 20:21] * axis / np.maximum(an, 1e-9)
                depth = centre @ back
                inst = inst[np.argsort(depth, kind="stable")]
                out.append((kind, lod, inst, float(depth.mean())))
            else:
                out.append((kind, lod, inst, float((inst[:, 12:15] @ back).mean()) if len(inst) else 0.0))
        order = sorted(range(len(out)), key=lambda i: out[i][3])
        return [out[i][:3] for i in order]

    def _screen_rect(self, dl: DrawList, cam: Camera) -> tuple[int, int, int, int] | None:
        """GL scissor rectangle (x, y, w, h; bottom-left origin) around everything in the figure
        layer, from the world box `dl.bounds` (+2 px); the full frame when the box reaches behind
        the camera; None when nothing is visible."""
        if dl.bounds is None:
            return (0, 0, self.rw, self.rh)
        lo, hi = dl.bounds
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        px, depth = cam.project(corners, self.rw, self.rh)
        if (depth <= cam.near).any():
            return (0, 0, self.rw, self.rh)
        x0, y0 = np.floor(px.min(axis=0)) - 2
        x1, y1 = np.ceil(px.max(axis=0)) + 2
        x0, x1 = int(max(0, x0)), int(min(self.rw, x1))
        gy0, gy1 = int(max(0, self.rh - y1)), int(min(self.rh, self.rh - y0))   # flip: GL y is up
        if x1 <= x0 or gy1 <= gy0:
            return None
        return (x0, gy0, x1 - x0, gy1 - gy0)

    def _draw_ghosts(self, ghosts: list[tuple[Any, Any, int]], meshes: list[MeshDraw], P: _Programs) -> None:
        mgl = self._mgl
        for lit, _, n in ghosts:
            lit.render(mgl.TRIANGLES, instances=n)
        for md in meshes:
            self._set(P.skin, "u_color", md.color)
            self._bind_bones(md)
            self._mesh_vaos(md.mesh)[0].render(mgl.TRIANGLES)

    def release(self) -> None:
        for cur in self._inst.values():
            for v in cur[2].values():
                v.release()
            cur[3].release()
            cur[0].release()
        self._inst.clear()
