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
from renderer.raster_shapes import capsule_outline


def shadow_outlines(inst: np.ndarray, light_dir: np.ndarray, floor_y: float) -> np.ndarray:
    """Floor-plane outlines [N, P, 3] (world cm, y = floor_y) of the shadows of instance records [N, 24]."""
    inst = np.asarray(inst, dtype=np.float64)
    inst = inst[np.linalg.norm(inst[:, 0:3], axis=1) > 1e-9]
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


def apply_shadows(out: np.ndarray, f4: np.ndarray, inst: np.ndarray, cam: Camera, light_dir: np.ndarray,
                  floor_y: float, strength: float, penumbra_cm: float) -> None:
    """Darken the floor in `out` [H, W, 3] uint8 (in place) under the casters `inst` [N, 24]:
    pixel *= 1 - strength * shadow * (1 - fade), shadow in [0, 1] after the blur."""
    H, W = out.shape[:2]
    outl = shadow_outlines(inst, light_dir, floor_y)
    if not len(outl):
        return
    px, depth = cam.project(outl, W, H)
    if (depth <= cam.near).any():
        keep = (depth > cam.near).all(axis=1)
        px = px[keep]
        if not len(px):
            return
    # blur radius: the penumbra at the casters' distance, in pixels
    scale = _px_per_cm(cam, W, H, outl.reshape(-1, 3).mean(axis=0))
    sigma = float(np.clip(0.5 * penumbra_cm * scale, 0.6, 6.0))
    pad = int(np.ceil(3 * sigma)) + 2
    x0 = max(0, int(np.floor(px[..., 0].min())) - pad)
    y0 = max(0, int(np.floor(px[..., 1].min())) - pad)
    x1 = min(W, int(np.ceil(px[..., 0].max())) + pad)
    y1 = min(H, int(np.ceil(px[..., 1].max())) + pad)
    if x1 <= x0 or y1 <= y0:
        return
    mask = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
    pts = np.rint((px - 0.5 - np.array([x0, y0])) * 16.0).astype(np.int32)
    for poly in pts:   # one call per outline: fillPoly's even-odd rule would punch holes into overlaps
        cv2.fillConvexPoly(mask, poly, 255, cv2.LINE_8, 4)
    mask = cv2.GaussianBlur(mask, (0, 0), sigma)
    # factor = 1 - strength * m * (1 - f4 / 15) as uint8 (255 = 1)
    live = f4[y0:y1, x0:x1]
    if live.any():
        k = mask.astype(np.uint32) * (15 - live.astype(np.uint32)) * int(round(strength * 255)) // (255 * 15)
        keep = (255 - k).astype(np.uint8)
    else:
        lut = np.clip(np.rint(255.0 - strength * np.arange(256)), 0, 255).astype(np.uint8)
        keep = cv2.LUT(mask, lut)
    roi = out[y0:y1, x0:x1]
    cv2.multiply(roi, cv2.cvtColor(keep, cv2.COLOR_GRAY2RGB), dst=roi, scale=1.0 / 255.0)


def _px_per_cm(cam: Camera, W: int, H: int, point: np.ndarray) -> float:
    """Screen pixels per cm near `point` (vertical scale of the projection)."""
    P = cam.proj(W / H)
    if cam.projection == "orthographic":
        return 0.5 * H * P[1, 1]
    d = float(np.linalg.norm(np.asarray(cam.eye, float) - point))
    return 0.5 * H * P[1, 1] / max(d, 1e-6)
