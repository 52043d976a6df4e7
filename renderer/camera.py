"""Camera model (numpy) and camera paths: fixed, follow (smoothed) and orbit, with auto-framing.

The same matrices drive OpenGL and `Camera.project`, so tests can check rendered pixels against a
numpy projection. Conventions: right-handed, Y up, camera looks down its -Z axis; pixel coordinates
have x to the right and y down, pixel centres at +0.5, like image arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from renderer.settings import RenderSettings


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors. np.cross costs ~0.15 ms per call on single vectors (axis
    handling) and cameras are built several times per frame: this was 1.4 ms of a 7.5 ms frame."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 1.0, 0.0])) -> np.ndarray:
    """World -> camera 4x4 view matrix."""
    f = target - eye
    f = f / max(np.linalg.norm(f), 1e-12)
    if abs(float(np.dot(f, up))) > 0.999:  # looking straight up/down: pick another up
        up = np.array([0.0, 0.0, -1.0]) if f[1] < 0 else np.array([0.0, 0.0, 1.0])
    s = cross3(f, up)
    s /= np.linalg.norm(s)
    u = cross3(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def perspective(fov_y_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / math.tan(math.radians(fov_y_deg) / 2.0)
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = f / aspect, f
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2.0 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


def orthographic(height: float, aspect: float, near: float, far: float) -> np.ndarray:
    """`height` = full visible height in world units."""
    m = np.eye(4)
    m[0, 0] = 2.0 / (height * aspect)
    m[1, 1] = 2.0 / height
    m[2, 2] = -2.0 / (far - near)
    m[2, 3] = -(far + near) / (far - near)
    return m


@dataclass
class Camera:
    """A pinhole (or orthographic) camera; `ortho_height` is the full visible height in cm."""

    eye: np.ndarray
    target: np.ndarray
    projection: str = "perspective"
    fov_deg: float = 35.0
    ortho_height: float = 300.0
    near: float = 5.0
    far: float = 1.0e5

    def view(self) -> np.ndarray:
        return look_at(np.asarray(self.eye, float), np.asarray(self.target, float))

    def proj(self, aspect: float) -> np.ndarray:
        if self.projection == "orthographic":
            return orthographic(self.ortho_height, aspect, self.near, self.far)
        return perspective(self.fov_deg, aspect, self.near, self.far)

    def view_proj(self, aspect: float) -> np.ndarray:
        return self.proj(aspect) @ self.view()

    def project(self, points: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """World points [..., 3] -> (pixels [..., 2] (x right, y down), camera-space depth [...] cm)."""
        p = np.asarray(points, dtype=np.float64)
        view = self.view()                      # once: the raster backend projects every frame
        vp = self.proj(width / height) @ view
        clip = p @ vp[:, :3].T + vp[:, 3]
        w = clip[..., 3:4]
        px = np.empty(p.shape[:-1] + (2,))
        px[..., 0] = (clip[..., 0] / w[..., 0] + 1.0) * 0.5 * width
        px[..., 1] = (1.0 - clip[..., 1] / w[..., 0]) * 0.5 * height
        depth = -(p @ view[2, :3] + view[2, 3])
        return px, depth

    def direction(self) -> np.ndarray:
        d = np.asarray(self.target, float) - np.asarray(self.eye, float)
        return d / np.linalg.norm(d)


def view_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector from the target to the eye. Azimuth 0 puts the camera on +Z (facing a +Z-facing
    character), positive azimuth moves it towards +X."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])


def _basis(back: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera right, up and back axes for a camera looking along -back."""
    f = -back
    up = np.array([0.0, 1.0, 0.0])
    if abs(f[1]) > 0.999:
        up = np.array([0.0, 0.0, -1.0]) if f[1] < 0 else np.array([0.0, 0.0, 1.0])
    s = cross3(f, up)
    s /= np.linalg.norm(s)
    return s, cross3(s, f), back


def fit_distance(rel_points: np.ndarray, back: np.ndarray, fov_y_deg: float, aspect: float,
                 margin: float) -> float:
    """Smallest eye distance from the target at which all points (relative to the target) fit the
    perspective view, with `margin` slack: per point, d >= |x| / tan(fov_x/2) + z (z towards eye)."""
    s, u, b = _basis(back)
    x, y, z = rel_points @ s, rel_points @ u, rel_points @ b
    ty = math.tan(math.radians(fov_y_deg) / 2.0) / margin
    tx = ty * aspect
    d = np.maximum(np.abs(x) / tx, np.abs(y) / ty) + z
    return float(max(d.max(), 1e-3))


def fit_ortho_height(rel_points: np.ndarray, back: np.ndarray, aspect: float, margin: float) -> float:
    s, u, _ = _basis(back)
    x, y = np.abs(rel_points @ s).max(), np.abs(rel_points @ u).max()
    return float(2.0 * max(y, x / aspect) * margin)


def _gaussian_smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 0.5 or x.shape[0] < 3:
        return x.copy()
    from scipy.ndimage import gaussian_filter1d

    return gaussian_filter1d(x, sigma=sigma, axis=0, mode="nearest")


def camera_path(points: np.ndarray, fps: float, settings: RenderSettings, floor_y: float,
                width: int, height: int) -> list[Camera]:
    """One camera per output frame for `points` [N, P, 3] (all joints of all characters per frame).

    fixed: looks at the centre of the clip's bounding box from (azimuth, elevation), distance fitted
    to the whole clip. follow: the target is the per-frame centre smoothed with a Gaussian
    (`follow_smoothing_s`), the height and distance are constant (fitted to the largest per-frame
    extent about the smoothed target), so the figure neither drifts out nor pulses. orbit: follow's
    target with the azimuth turning once per `orbit_period_s`; distance fits every azimuth.
    """
    aspect = width / height
    N = points.shape[0]
    lo = points.min(axis=1)
    hi = points.max(axis=1)
    centre = 0.5 * (lo + hi)                          # [N, 3]
    y_lo = min(float(lo[:, 1].min()), floor_y)
    y_mid = 0.5 * (y_lo + float(hi[:, 1].max())) if settings.target_y is None else float(settings.target_y)
    proj = settings.projection
    times = np.arange(N) / fps

    if settings.camera == "fixed":
        g_lo, g_hi = lo.min(axis=0), hi.max(axis=0)
        target = 0.5 * (g_lo + g_hi)
        target[1] = y_mid
        targets = np.repeat(target[None, :], N, axis=0)
    else:
        sm = _gaussian_smooth(centre, settings.follow_smoothing_s * fps)
        targets = sm.copy()
        targets[:, 1] = y_mid

    if settings.camera == "orbit":
        azimuths = settings.azimuth_deg + 360.0 * times / settings.orbit_period_s
    else:
        azimuths = np.full(N, settings.azimuth_deg)

    # Points relative to each frame's target, pooled over the clip (bounded sample for long clips),
    # plus the floor contact under the figure so the feet never touch the frame edge.
    rel = points - targets[:, None, :]
    stride = max(1, N // 600)
    pool = rel[::stride].reshape(-1, 3)
    # Joints are centres: pad for the body around them (head top, feet on the floor, limb radius).
    pad = 0.16 * max(float(np.ptp(points[..., 1], axis=1).max()), 1.0)
    feet = pool.copy()
    feet[:, 1] = y_lo - targets[0, 1]
    top = pool.copy()
    top[:, 1] += pad
    side = np.concatenate([pool + np.array([pad, 0, 0]), pool - np.array([pad, 0, 0]),
                           pool + np.array([0, 0, pad]), pool - np.array([0, 0, pad])])
    pool = np.concatenate([pool, feet, top, side], axis=0)
    if settings.camera == "fixed":
        pool = np.concatenate([pool, (lo - targets), (hi - targets)], axis=0)

    cams: list[Camera] = []
    if settings.camera == "orbit":
        # Rotation-invariant fit: use the pooled points' horizontal radius at every azimuth.
        r_xz = float(np.linalg.norm(pool[:, [0, 2]], axis=1).max())
        ring = np.stack([np.array([r_xz * math.cos(a), 0.0, r_xz * math.sin(a)])
                         for a in np.linspace(0, 2 * math.pi, 16, endpoint=False)])
        ys = np.array([pool[:, 1].min(), pool[:, 1].max()])
        probe = np.concatenate([ring + np.array([0, yy, 0]) for yy in ys])
        back0 = view_direction(settings.azimuth_deg, settings.elevation_deg)
        dist = settings.distance or fit_distance(probe, back0, settings.fov_deg, aspect, settings.margin)
        oh = fit_ortho_height(probe, back0, aspect, settings.margin)
    else:
        back0 = view_direction(settings.azimuth_deg, settings.elevation_deg)
        dist = settings.distance or fit_distance(pool, back0, settings.fov_deg, aspect, settings.margin)
        oh = fit_ortho_height(pool, back0, aspect, settings.margin)
    if proj == "orthographic":
        dist = max(dist, 4.0 * oh)  # far enough that near-plane clipping never matters
    for k in range(N):
        back = view_direction(float(azimuths[k]), settings.elevation_deg)
        eye = targets[k] + back * dist
        cams.append(Camera(eye=eye, target=targets[k].copy(), projection=proj, fov_deg=settings.fov_deg,
                           ortho_height=oh, near=max(1.0, dist * 0.02), far=dist * 60.0 + 1e4))
    return cams


def shared_framing(clips: list[np.ndarray], fps: float, settings: RenderSettings, floor_y: float,
                   width: int, height: int) -> tuple[float, float]:
    """One camera distance and look-at height for several clips (positions [T, J, 3] each) shown
    side by side, so they share one scale: the height is the middle between the floor (or the
    lowest joint) and the highest joint of all clips, the distance the largest any clip needs at
    that height. Pass them as `settings.distance` / `settings.target_y` to each clip's render."""
    pts = [np.asarray(c, dtype=np.float64) for c in clips]
    y_lo = min([float(floor_y)] + [float(p[..., 1].min()) for p in pts])
    y_hi = max(float(p[..., 1].max()) for p in pts)
    target_y = 0.5 * (y_lo + y_hi)
    s = settings.replace(target_y=target_y, distance=settings.distance)
    dist = 0.0
    for p in pts:
        stride = max(1, p.shape[0] // 300)
        cams = camera_path(p[::stride], fps / stride, s, y_lo, width, height)
        dist = max(dist, max(float(np.linalg.norm(np.asarray(c.eye) - np.asarray(c.target))) for c in cams))
    return dist, target_y
