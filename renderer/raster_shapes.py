"""The raster backend's figures: the GL engine's instances (capsules, spheres, ellipsoids, contact
discs: `renderer/geometry.py` records of 24 floats) as screen polygons with shaded layers.

Each instance is the Minkowski sum of a segment (start -> start + length * axis) and an ellipsoid
M·ball (M = the record's scaled axes), exactly the GL capsule. On screen it becomes the Minkowski
sum of the projected segment and the ellipse J·R·M·ball (J: the projection's Jacobian at the
instance's centre, i.e. locally affine; joint centres project exactly): a convex polygon of two
half-ellipses joined at their tangent points.

Shading: the GL fragment lighting (hemisphere ambient, warm key, fill, rim, specular; gamma 2) is
evaluated at a few normals per instance and drawn as nested, shrinking copies of the outline moved
towards the brightest point (normalize(L + V)), so the figure gets a gradient from the light
direction (`LAYERS` steps, fewer for small instances). Not modelled: shadows cast onto the
figures themselves.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from renderer.camera import Camera

LAYERS = (1.0, 0.74, 0.5, 0.28)      # outline scale of each shading layer (outermost first)
HALF = 8                             # outline points per half-ellipse (+1)
SKY, GROUND = np.array([0.42, 0.45, 0.52]), np.array([0.20, 0.19, 0.18])
KEY = np.array([1.0, 0.97, 0.92]) * 0.95


@dataclass
class Shapes:
    """Instances ready to draw, sorted far to near. Polygons are in frame pixels (x right, y down,
    pixel centres at +0.5): `polys` [N, K, P, 2] for K layers, `colors` [N, K, 3] sRGB 0..255,
    `n_layers` [N], `depth` [N] (cm towards the camera), `alpha` [N], `radius_px` [N]."""

    polys: np.ndarray
    colors: np.ndarray
    n_layers: np.ndarray
    depth: np.ndarray
    alpha: np.ndarray
    radius_px: np.ndarray
    kind: np.ndarray | None = None     # [N] the record's float 22 (the compositor's group code)
    frame: np.ndarray | None = None    # [N] row of FrameCams each shape was built with

    def select(self, sel: np.ndarray | slice) -> "Shapes":
        return Shapes(self.polys[sel], self.colors[sel], self.n_layers[sel], self.depth[sel], self.alpha[sel],
                      self.radius_px[sel], None if self.kind is None else self.kind[sel],
                      None if self.frame is None else self.frame[sel])

    def __len__(self) -> int:
        return int(self.depth.shape[0])

    def bounds(self) -> tuple[float, float, float, float] | None:
        """(x0, y0, x1, y1) pixel box of the outermost outlines, None when empty."""
        if not len(self):
            return None
        p = self.polys[:, 0].reshape(-1, 2)
        return float(p[:, 0].min()), float(p[:, 1].min()), float(p[:, 0].max()), float(p[:, 1].max())


def drawn(inst: np.ndarray) -> np.ndarray:
    """[N] bool: the instance records [N, 24] with a radius (zero-radius ones, e.g. contact discs
    that are off, draw nothing and cast no shadow)."""
    return np.einsum("ij,ij->i", inst[:, 0:3], inst[:, 0:3]) > 1e-18


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.sqrt(np.einsum("...i,...i->...", v, v))[..., None], 1e-12)


def shade(base: np.ndarray, emissive: np.ndarray, n: np.ndarray, V: np.ndarray, L: np.ndarray) -> np.ndarray:
    """GL LIT_FS without shadows: sRGB colours [..., 3] in 0..255 for base sRGB [..., 3], emissive [...],
    unit normals n [..., 3], unit directions to the eye V [..., 3] and to the light L [3]."""
    dt = n.dtype                                           # float32 from _layer_colors, else float64
    ground, sky, key = GROUND.astype(dt), SKY.astype(dt), KEY.astype(dt)
    L = np.asarray(L, dtype=dt)
    lin = base * base
    hemi = ground + (sky - ground) * (0.5 + 0.5 * n[..., 1:2])
    fill_dir = _unit(np.array([-L[0], 0.3, -L[2]], dtype=dt))
    fill = 0.18 * np.maximum(n @ fill_dir, 0.0)[..., None]
    ndl = np.maximum(n @ L, 0.0)[..., None]
    Hh = _unit(L + V)
    x = np.maximum(np.einsum("...i,...i->...", n, np.broadcast_to(Hh, n.shape)), 0.0)
    x2 = x * x
    x16 = x2 * x2
    x16 *= x16
    x16 *= x16
    spec = 0.16 * (x16 * x16 * x16)                        # x ** 48, by squaring
    r = 1.0 - np.maximum(np.einsum("...i,...i->...", n, np.broadcast_to(V, n.shape)), 0.0)
    rim = 0.10 * r * r * r
    col = lin * (hemi + fill + key * ndl) + (spec + rim)[..., None] + lin * emissive[..., None]
    return np.sqrt(np.clip(col, 0.0, None)) * 255.0


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of [N, 3] arrays (np.cross's axis handling costs more than the maths
    at the ~50 rows of a frame)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _any_perp(v: np.ndarray) -> np.ndarray:
    """Unit vectors perpendicular to unit vectors v [N, 3]."""
    a = np.where(np.abs(v[:, :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    return _unit(_cross(v, a))


_G = 7
_DISC = np.array([(x, y) for x in np.linspace(-1, 1, _G) for y in np.linspace(-1, 1, _G) if x * x + y * y < 1.0])
_LINE = np.stack([np.linspace(-0.97, 0.97, len(_DISC)), np.zeros(len(_DISC))], axis=1)


def _layer_colors(M: np.ndarray, w: np.ndarray, uview: np.ndarray, capsule: np.ndarray, cen: np.ndarray,
                  n_layers: np.ndarray, base: np.ndarray, em: np.ndarray, V: np.ndarray,
                  L: np.ndarray) -> np.ndarray:
    """Mean GL shading [N, K, 3] (0..255) of the visible part of each layer (see build_shapes_rows).
    In float32: [N, G] samples of 16 frames are ~25k per array, where float64 bandwidth showed, and
    the means differ from float64 by far less than the 0.5 of a colour level."""
    N, K = cen.shape
    f32 = np.float32
    M, w, uview, base, em, V, L = (np.asarray(a, dtype=f32) for a in (M, w, uview, base, em, V, L))
    q = np.where(capsule[:, None, None], _LINE.astype(f32)[None], _DISC.astype(f32)[None])  # [N, G, 2]
    wperp = _unit(_cross(uview, w))
    qz = np.sqrt(np.clip(1.0 - np.sum(q * q, axis=-1), 0.0, 1.0))
    u = q[..., :1] * w[:, None] + q[..., 1:] * wperp[:, None] + qz[..., None] * uview[:, None]
    inv_r2 = 1.0 / np.maximum(np.sum(M * M, axis=1), 1e-20)                   # [N, 3] 1 / radius^2
    n = _unit(np.einsum("nij,ngj->ngi", M, u * inv_r2[:, None]))              # ellipsoid normals [N, G, 3]
    col = shade(base[:, None], em[:, None], n, V[:, None], L)                  # [N, G, 3]
    scales = np.asarray(LAYERS, dtype=f32)
    dx = q[None, :, :, 0] - cen.T.astype(f32)[:, :, None]                      # [K, N, G]
    dist2 = np.where(capsule[None, :, None], dx * dx, dx * dx + q[None, :, :, 1] ** 2)
    inside = dist2 <= (scales * scales)[:, None, None]
    drawn = np.arange(K)[:, None] < n_layers[None, :]                          # [K, N]
    covered = np.concatenate([inside[1:] & drawn[1:, :, None], np.zeros_like(inside[:1])])
    vis = (inside & ~covered).astype(f32)                                      # [K, N, G]
    wsum = vis.sum(axis=2)
    mean = np.einsum("kng,ngc->nkc", vis, col) / np.maximum(wsum.T, 1.0)[..., None]
    fallback = col.mean(axis=1)[:, None, :]
    return np.where((wsum.T > 0)[..., None], mean, fallback).astype(np.float64)


@dataclass
class FrameCams:
    """The cameras of F frames as arrays, so that the shapes of many frames are built in one
    vectorised pass (numpy's per-call cost, not arithmetic, dominated a frame's ~50 instances):
    view, vp (proj @ view) [F, 4, 4], eye and back (unit, target -> eye) [F, 3], the projection's
    scales p00, p11 and the near planes [F] (cm); all of one projection kind."""

    view: np.ndarray
    vp: np.ndarray
    eye: np.ndarray
    back: np.ndarray
    p00: np.ndarray
    p11: np.ndarray
    near: np.ndarray
    ortho: bool

    @classmethod
    def of(cls, cams: Sequence[Camera], W: int, H: int) -> "FrameCams":
        kinds = {c.projection for c in cams}
        if len(kinds) != 1:
            raise ValueError(f"FrameCams: one projection kind expected, got {sorted(kinds)}")
        view = np.stack([c.view() for c in cams])
        proj = np.stack([c.proj(W / H) for c in cams])
        eye = np.stack([np.asarray(c.eye, float) for c in cams])
        back = eye - np.stack([np.asarray(c.target, float) for c in cams])
        back /= np.linalg.norm(back, axis=1, keepdims=True)
        near = np.array([float(c.near) for c in cams])
        return cls(view, proj @ view, eye, back, proj[:, 0, 0], proj[:, 1, 1], near, kinds == {"orthographic"})


def project_rows(cams: FrameCams, f: np.ndarray, pts: np.ndarray, W: int, H: int) -> tuple[np.ndarray, np.ndarray]:
    """World points pts [N, ..., 3] seen by camera row f [N] -> (pixels [N, ..., 2], depth [N, ...] cm),
    as Camera.project."""
    vp, view = cams.vp[f], cams.view[f]
    lead = (len(f),) + (1,) * (pts.ndim - 2)                                    # broadcast over the middle axes
    clip = np.einsum("nij,n...j->n...i", vp[:, :, :3], pts) + vp[:, :, 3].reshape(lead + (4,))
    px = np.empty(pts.shape[:-1] + (2,))
    px[..., 0] = (clip[..., 0] / clip[..., 3] + 1.0) * 0.5 * W
    px[..., 1] = (1.0 - clip[..., 1] / clip[..., 3]) * 0.5 * H
    v2 = view[:, 2]
    depth = -(np.einsum("nj,n...j->n...", v2[:, :3], pts) + v2[:, 3].reshape(lead))
    return px, depth


def _jacobian(cams: FrameCams, f: np.ndarray, c_cam: np.ndarray, W: int, H: int) -> np.ndarray:
    """d(pixel)/d(camera-space point) [N, 2, 3] at camera-space points c_cam [N, 3] of camera rows f."""
    N = c_cam.shape[0]
    J = np.zeros((N, 2, 3))
    a, b = 0.5 * W * cams.p00[f], -0.5 * H * cams.p11[f]
    if cams.ortho:
        J[:, 0, 0], J[:, 1, 1] = a, b
        return J
    d = np.maximum(-c_cam[:, 2], 1e-6)
    J[:, 0, 0] = a / d
    J[:, 0, 2] = a * c_cam[:, 0] / d ** 2
    J[:, 1, 1] = b / d
    J[:, 1, 2] = b * c_cam[:, 1] / d ** 2
    return J


def capsule_outline(p0: np.ndarray, p1: np.ndarray, C: np.ndarray, half: int = HALF) -> np.ndarray:
    """Convex outline [N, 2 * (half + 1), 2] of the Minkowski sum of segments p0 -> p1 [N, 2] and
    ellipses with covariance C [N, 2, 2] (boundary = chol(C) · unit circle)."""
    l11 = np.sqrt(np.maximum(C[:, 0, 0], 1e-12))
    l21 = C[:, 1, 0] / l11
    l22 = np.sqrt(np.maximum(C[:, 1, 1] - l21 ** 2, 1e-12))
    d = p1 - p0
    g0 = d[:, 0] / l11
    g1 = (d[:, 1] - l21 * g0) / l22
    th0 = np.arctan2(g1, g0)                        # direction of the segment in the circle's frame
    k = np.arange(half + 1) / half * np.pi
    th = np.concatenate([th0[:, None] - 0.5 * np.pi + k, th0[:, None] + 0.5 * np.pi + k], axis=1)
    cx, cy = np.cos(th), np.sin(th)
    qx = l11[:, None] * cx
    qy = l21[:, None] * cx + l22[:, None] * cy
    out = np.empty(th.shape + (2,))
    out[:, :half + 1, 0] = p1[:, None, 0] + qx[:, :half + 1]
    out[:, :half + 1, 1] = p1[:, None, 1] + qy[:, :half + 1]
    out[:, half + 1:, 0] = p0[:, None, 0] + qx[:, half + 1:]
    out[:, half + 1:, 1] = p0[:, None, 1] + qy[:, half + 1:]
    return out


def build_shapes_rows(inst: np.ndarray, frame: np.ndarray, cams: FrameCams, W: int, H: int,
                      light_dir: np.ndarray, flat: bool = False) -> Shapes:
    """Shapes for instance records [N, 24] of several frames, record i seen by camera row frame[i];
    sorted by frame, then far to near (Shapes.frame says which)."""
    inst = np.asarray(inst, dtype=np.float64)
    frame = np.asarray(frame, dtype=np.intp)
    if len(inst):
        keep = drawn(inst)
        inst, frame = inst[keep], frame[keep]
    N = len(inst)
    K = len(LAYERS)
    if N == 0:
        z = np.zeros((0,))
        return Shapes(np.zeros((0, K, 2 * (HALF + 1), 2)), np.zeros((0, K, 3)), z.astype(int), z, z, z, z,
                      z.astype(np.intp))
    M = np.stack([inst[:, 0:3], inst[:, 4:7], inst[:, 8:11]], axis=-1)        # [N, 3, 3] columns
    rz = np.linalg.norm(inst[:, 8:11], axis=1)
    zhat = inst[:, 8:11] / np.maximum(rz, 1e-12)[:, None]
    s = inst[:, 12:15]
    length = inst[:, 20]
    e = s + length[:, None] * zhat
    c = 0.5 * (s + e)
    view = cams.view[frame]
    Rv = view[:, :3, :3]
    c_cam = np.einsum("nij,nj->ni", Rv, c) + view[:, :3, 3]
    A = _jacobian(cams, frame, c_cam, W, H) @ Rv @ M                          # [N, 2, 3] local ball -> px
    C = A @ np.transpose(A, (0, 2, 1))
    px, _ = project_rows(cams, frame, np.stack([s, e], axis=1), W, H)        # [N, 2, 2]
    p0, p1 = px[:, 0], px[:, 1]

    eye, back = cams.eye[frame], cams.back[frame]
    depth = np.einsum("ij,ij->i", c, back)
    V = back if cams.ortho else _unit(eye - c)
    L = np.asarray(light_dir, float)
    # brightest visible point: normal along L + V (across the axis for capsules longer than their caps)
    nstar = _unit(L[None, :] + V)
    along = np.sum(nstar * zhat, axis=1, keepdims=True)
    nperp = nstar - along * zhat
    long_ = (length > rz)[:, None] & (np.linalg.norm(nperp, axis=1, keepdims=True) > 1e-6)
    nstar = np.where(long_, _unit(nperp), nstar)
    ustar = _unit(np.einsum("nji,nj->ni", M, nstar))                           # local ball direction
    uview = np.einsum("nji,nj->ni", M, V)
    # capsules: the visible width runs over normals across the axis (no component along it)
    uview = _unit(np.where(long_, uview * np.array([1.0, 1.0, 0.0]), uview))
    # screen offset of the brightest point, as a fraction m of the radius along w (local coords)
    wv = ustar - np.sum(ustar * uview, axis=1, keepdims=True) * uview
    m = np.linalg.norm(wv, axis=1)
    w = np.where(m[:, None] > 1e-6, wv / np.maximum(m, 1e-12)[:, None], _any_perp(uview))
    off = np.einsum("nij,nj->ni", A, ustar) - np.einsum("nij,nj->ni", A, uview) * np.sum(ustar * uview, axis=1)[:, None]

    scales = np.asarray(LAYERS)
    # layer i's outline (scale s_i) is centred at cen_i along w, the innermost on the brightest
    # point; each layer is coloured with the mean shading of the part of it that stays visible
    # (inside it, outside the next drawn layer), sampled at points of the unit disc (spheres) or
    # across the width (capsules, whose normals have no component along the axis)
    cen = np.minimum(m[:, None] * ((1.0 - scales) / (1.0 - scales[-1]))[None, :], (1.0 - scales)[None, :])
    r_px = np.sqrt(np.sqrt(np.maximum(np.linalg.det(C), 1e-12)))
    n_layers = np.where(r_px < 1.5, 1, np.where(r_px < 4.0, 2, np.where(r_px < 8.0, 3, K)))
    base = np.clip(inst[:, 16:19], 0.0, 1.0)
    em = inst[:, 21]
    o = off[:, None, :] * (cen / np.maximum(m, 1e-9)[:, None])[..., None]     # [N, K, 2] layer offsets
    Ck = C[:, None] * (scales * scales)[None, :, None, None]
    polys = capsule_outline((p0[:, None] + o).reshape(-1, 2), (p1[:, None] + o).reshape(-1, 2),
                            Ck.reshape(-1, 2, 2)).reshape(N, K, 2 * (HALF + 1), 2)
    if flat:
        colors = np.repeat(base[:, None, :] * 255.0, K, axis=1)
    else:
        colors = _layer_colors(M, w, uview, long_[:, 0], cen, n_layers, base, em, V, L)
    if flat:
        n_layers = np.ones(N, dtype=int)
    order = np.lexsort((depth, frame))                                         # per frame, far to near
    return Shapes(polys=polys[order], colors=np.clip(colors[order], 0, 255), n_layers=n_layers[order],
                  depth=depth[order], alpha=inst[order, 19], radius_px=r_px[order], kind=inst[order, 22],
                  frame=frame[order])
