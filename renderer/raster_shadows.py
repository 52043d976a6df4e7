"""The raster backend's floor shadows: every caster instance projected along the light onto the
floor plane, filled into a small mask around the casters' footprint, blurred once and multiplied
into the floor (fading with the floor, as GL's floor shadow does).

The shadow of an instance (segment ⊕ ellipsoid M·ball) under the parallel projection Π along the
light onto y = floor_y is the segment's shadow ⊕ the ellipse Π·M·ball, drawn with the same
capsule outline as the figures (in floor coordinates, then each outline point projected by the
camera: straight edges stay straight under the floor's homography). The blur stands in for GL's
percentage-closer filtering (a penumbra of ~4 shadow-map texels).
"""

from __future__ import annotations

import cv2
import numpy as np

from renderer.camera import Camera
from renderer.raster_shapes import FrameCams, capsule_outline, drawn, project_rows


def shadow_outlines(inst: np.ndarray, light_dir: np.ndarray, floor_y: float) -> np.ndarray:
    """Floor-plane outlines [N, P, 3] (world cm, y = floor_y) of the shadows of instance records [N, 24]."""
    inst = np.asarray(inst, dtype=np.float64)
    inst = inst[drawn(inst)]
    if not len(inst):
        return np.zeros((0, 0, 3))
    L = np.asarray(light_dir, float)
    Pi = np.array([[1.0, -L[0] / L[1], 0.0], [0.0, -L[2] / L[1], 1.0]])      # (x, y, z) -> floor (x, z)
    M = np.stack([inst[:, 0:3], inst[:, 4:7], inst[:, 8:11]], axis=-1)
    zhat = inst[:, 8:11] / np.maximum(np.linalg.norm(inst[:, 8:11], axis=1), 1e-12)[:, None]
    s = inst[:, 12:15] - np.array([0.0, floor_y, 0.0])
    e = s + inst[:, 20:21] * zhat
    A = Pi[None] @ M
    C = A @ np.transpose(A, (0, 2, 1))
    out2 = capsule_outline(s @ Pi.T, e @ Pi.T, C, half=6)
    out = np.empty(out2.shape[:2] + (3,))
    out[..., 0], out[..., 1], out[..., 2] = out2[..., 0], floor_y, out2[..., 1]
    return out


def shadow_pixels_rows(inst: np.ndarray, frame: np.ndarray, cams: FrameCams, n_frames: int,
                       light_dir: np.ndarray, floor_y: float, W: int, H: int) -> tuple[list[np.ndarray], np.ndarray]:
    """The shadow outlines of casters `inst` [N, 24] of several frames (record i in frame[i]) in
    screen pixels: per frame an array [n, P, 2] (outlines with a point behind the camera left out),
    and per frame the screen scale in px per cm at the shadows' centre [F] (for the blur)."""
    outl = shadow_outlines(inst, light_dir, floor_y)
    frame = frame[drawn(inst)]
    if not len(outl):
        return [np.zeros((0, 1, 2)) for _ in range(n_frames)], np.ones(n_frames)
    px, depth = project_rows(cams, frame, outl, W, H)
    ok = (depth > cams.near[frame][:, None]).all(axis=1)
    counts = np.bincount(frame, minlength=n_frames).astype(float)
    centre = np.stack([np.bincount(frame, outl.mean(axis=1)[:, i], minlength=n_frames) for i in range(3)], axis=1)
    centre /= np.maximum(counts, 1.0)[:, None]
    d = np.linalg.norm(cams.eye - centre, axis=1)
    scale = 0.5 * H * cams.p11 if cams.ortho else 0.5 * H * cams.p11 / np.maximum(d, 1e-6)
    order = np.argsort(frame, kind="stable")
    bounds = np.searchsorted(frame[order], np.arange(n_frames + 1))
    out = []
    for i in range(n_frames):
        rows = order[bounds[i]:bounds[i + 1]]
        out.append(px[rows[ok[rows]]])
    return out, scale


def draw_shadows(out: np.ndarray, f4: np.ndarray, px: np.ndarray, scale: float, strength: float,
                 penumbra_cm: float) -> None:
    """Fill the shadow outlines px [n, P, 2] (frame pixels) into a mask around them, blur it by the
    penumbra (penumbra_cm at `scale` px per cm) and multiply it into `out` (fading with F4 `f4`)."""
    H, W = out.shape[:2]
    if not len(px):
        return
    sigma = float(np.clip(0.5 * penumbra_cm * scale, 0.6, 6.0))
    pad = int(np.ceil(3 * sigma)) + 2
    x0 = max(0, int(np.floor(px[..., 0].min())) - pad)
    y0 = max(0, int(np.floor(px[..., 1].min())) - pad)
    x1 = min(W, int(np.ceil(px[..., 0].max())) + pad)
    y1 = min(H, int(np.ceil(px[..., 1].max())) + pad)
    if x1 <= x0 or y1 <= y0:
        return
    # wide penumbrae (sigma >= 2.5 px, e.g. at 1024x1024) are filled and blurred at half
    # resolution, then scaled up: a quarter of the pixels and half the kernel
    f = 2 if sigma >= 2.5 else 1
    h, w = -(-(y1 - y0) // f), -(-(x1 - x0) // f)
    mask = np.zeros((h, w), dtype=np.uint8)
    pts = np.rint(((px - np.array([x0, y0])) / f - 0.5) * 16.0).astype(np.int32)
    for poly in pts:   # one call per outline: fillPoly's even-odd rule would punch holes into overlaps
        cv2.fillConvexPoly(mask, poly, 255, cv2.LINE_8, 4)
    mask = cv2.GaussianBlur(mask, (0, 0), sigma / f)
    if f > 1:
        mask = cv2.resize(mask, (w * f, h * f), interpolation=cv2.INTER_LINEAR)[:y1 - y0, :x1 - x0]
    # factor = 1 - strength * m * (1 - f4 / 15) as uint8 (255 = 1)
    live = f4[y0:y1, x0:x1]
    if live.any():
        k = mask.astype(np.uint32) * (15 - live.astype(np.uint32)) * int(round(strength * 255)) // (255 * 15)
        keep = (255 - k).astype(np.uint8)
    else:
        lut = np.clip(np.rint(255.0 - strength * np.arange(256)), 0, 255).astype(np.uint8)
        keep = cv2.LUT(np.ascontiguousarray(mask), lut)
    roi = out[y0:y1, x0:x1]
    cv2.multiply(roi, cv2.cvtColor(keep, cv2.COLOR_GRAY2RGB), dst=roi, scale=1.0 / 255.0)


def _px_per_cm(cam: Camera, W: int, H: int, point: np.ndarray) -> float:
    """Screen pixels per cm near `point` (vertical scale of the projection)."""
    P = cam.proj(W / H)
    if cam.projection == "orthographic":
        return 0.5 * H * P[1, 1]
    d = float(np.linalg.norm(np.asarray(cam.eye, float) - point))
    return 0.5 * H * P[1, 1] / max(d, 1e-6)
