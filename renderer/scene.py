"""What is drawn: characters (joint positions over time) and how several are placed in one scene.

A `Character` is arrays only: positions [T, J, 3] in cm (Y up), parents [J] (-1 for roots), fps, and
optional per-joint rotations, contacts, sides and colours. `prepare_scene` resamples every character
to the output frame times (frame-synced by time, not by index), applies the layout (overlay,
side-by-side, the paper's time-shifted placement) and resolves colours and radii.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass, field
from typing import Any, Literal, Sequence

import numpy as np

from renderer.errors import RenderInputError
from renderer.settings import RGB, STYLES, RenderSettings

PALETTE: tuple[RGB, ...] = (
    (0.22, 0.47, 0.85), (0.92, 0.48, 0.16), (0.22, 0.64, 0.36), (0.62, 0.33, 0.72),
    (0.84, 0.26, 0.30), (0.27, 0.64, 0.72), (0.55, 0.52, 0.20), (0.45, 0.45, 0.50),
)
MAX_JOINTS = 1024


@dataclass
class Character:
    """One skeleton's motion, as arrays.

    positions: [T, J, 3] world cm, Y up. parents: [J], parents[j] < J, -1 for a root.
    rotations: optional [T, J, 3, 3] global joint rotations relative to `rest_positions`' pose
      (needed for user meshes to twist correctly; without them frames are derived from positions).
    contacts: optional [T, J] (per joint) or [T, K] with `contact_joints` [K] (e.g. flowreel's
      [T, 4] L heel, L toe, R heel, R toe) boolean foot contacts.
    left / right: joint indices per side; else `sides` ("L"/"R"/"C" per joint); else inferred from
      `joint_names`. colour: base colour; left/right colours are derived from it unless given.
    opacity < 1 draws a ghost (transparent overlay). style: stick | mannequin | mesh (needs `mesh`).
    """

    positions: np.ndarray
    parents: Sequence[int]
    fps: float = 30.0
    joint_names: Sequence[str] | None = None
    label: str = ""
    color: RGB | None = None
    left_color: RGB | None = None
    right_color: RGB | None = None
    joint_colors: np.ndarray | None = None
    left: Sequence[int] | None = None
    right: Sequence[int] | None = None
    sides: Sequence[str] | None = None
    contacts: np.ndarray | None = None
    contact_joints: Sequence[int] | None = None
    rotations: np.ndarray | None = None
    rest_positions: np.ndarray | None = None
    opacity: float = 1.0
    style: str = "stick"
    mesh: Any = None                       # renderer.skinning.MeshBinding
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions, dtype=np.float64)
        if pos.ndim != 3 or pos.shape[2] != 3 or pos.shape[0] < 1 or pos.shape[1] < 1:
            raise RenderInputError(f"positions must have shape [T, J, 3], got {pos.shape}")
        if pos.shape[1] > MAX_JOINTS:
            raise RenderInputError(f"{pos.shape[1]} joints exceeds the limit of {MAX_JOINTS}")
        if not np.isfinite(pos).all():
            bad = np.argwhere(~np.isfinite(pos))[0]
            raise RenderInputError(f"positions contain NaN/inf (first at frame {bad[0]}, joint {bad[1]})")
        self.positions = pos
        T, J, _ = pos.shape
        par = np.asarray(self.parents, dtype=np.int64).reshape(-1)
        if par.shape != (J,):
            raise RenderInputError(f"parents has {par.shape[0]} entries but positions have {J} joints")
        if (par >= J).any() or (par < -1).any() or (par == np.arange(J)).any():
            raise RenderInputError("parents must be -1 (root) or the index of another joint < J")
        self.parents = par
        if not (self.fps > 0 and math.isfinite(self.fps)):
            raise RenderInputError(f"fps={self.fps}: expected a positive number")
        if self.joint_names is not None and len(self.joint_names) != J:
            raise RenderInputError(f"joint_names has {len(self.joint_names)} entries, expected {J}")
        if self.rotations is not None:
            rot = np.asarray(self.rotations, dtype=np.float64)
            if rot.shape != (T, J, 3, 3):
                raise RenderInputError(f"rotations must have shape [T, J, 3, 3] = {(T, J, 3, 3)}, got {rot.shape}")
            self.rotations = rot
        if self.rest_positions is not None:
            rest = np.asarray(self.rest_positions, dtype=np.float64)
            if rest.shape != (J, 3):
                raise RenderInputError(f"rest_positions must have shape [J, 3] = {(J, 3)}, got {rest.shape}")
            self.rest_positions = rest
        if self.contacts is not None:
            c = np.asarray(self.contacts).astype(bool)
            if c.ndim != 2 or c.shape[0] != T:
                raise RenderInputError(f"contacts must have shape [T, K] with T={T}, got {c.shape}")
            if self.contact_joints is None:
                if c.shape[1] != J:
                    raise RenderInputError(f"contacts has {c.shape[1]} columns: pass contact_joints "
                                           f"(joint index per column) or per-joint contacts [T, {J}]")
            else:
                cj = np.asarray(self.contact_joints, dtype=np.int64)
                if cj.shape != (c.shape[1],) or (cj < 0).any() or (cj >= J).any():
                    raise RenderInputError("contact_joints must give one valid joint index per contacts column")
                self.contact_joints = cj
            self.contacts = c
        if self.style not in STYLES:
            raise RenderInputError(f"style={self.style!r}; expected one of {', '.join(STYLES)}")
        if self.style == "mesh" and self.mesh is None:
            raise RenderInputError("style='mesh' needs a mesh (renderer.skinning.MeshBinding)")
        if not (0.0 < self.opacity <= 1.0):
            raise RenderInputError(f"opacity={self.opacity}: expected 0 < opacity <= 1")

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.positions.shape[1])

    def side_labels(self) -> np.ndarray:
        """Per joint "L", "R" or "C" (from left/right, else sides, else joint names)."""
        J = self.n_joints
        out = np.full(J, "C", dtype="<U1")
        if self.left is not None or self.right is not None:
            for idx, tag in ((self.left, "L"), (self.right, "R")):
                for j in idx or ():
                    if not 0 <= int(j) < J:
                        raise RenderInputError(f"side joint index {j} out of range 0..{J - 1}")
                    out[int(j)] = tag
            return out
        if self.sides is not None:
            if len(self.sides) != J:
                raise RenderInputError(f"sides has {len(self.sides)} entries, expected {J}")
            for j, s in enumerate(self.sides):
                s = str(s).upper()[:1]
                if s not in ("L", "R", "C"):
                    raise RenderInputError(f"sides[{j}]={s!r}: expected L, R or C")
                out[j] = s
            return out
        if self.joint_names is not None:
            for j, name in enumerate(self.joint_names):
                out[j] = side_from_name(name)
        return out


def side_from_name(name: str) -> str:
    """'L'/'R'/'C' from common joint naming (LeftArm, left_knee, l_hip, Hip.L, mixamorig:RightFoot)."""
    n = name.split(":")[-1].lower()
    if "left" in n:
        return "L"
    if "right" in n:
        return "R"
    for tag in ("l", "r"):
        if n.startswith(tag + "_") or n.startswith(tag + ".") or n.endswith("_" + tag) or n.endswith("." + tag):
            return tag.upper()
    return "C"


@dataclass
class Scene:
    """Characters drawn together. layout: overlay (shared coordinates, e.g. ghost vs. reference) or
    side_by_side (offset perpendicular to the main travel direction). time_shift: False, True
    (shift every character), "auto" (shift characters whose root barely moves, as the paper does for
    visualisation) or a float (cm per second); the shift runs along the side-by-side axis."""

    characters: list[Character]
    layout: Literal["overlay", "side_by_side"] = "overlay"
    spacing: float | None = None
    time_shift: bool | str | float = False
    caption: str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.characters, Character):
            self.characters = [self.characters]
        self.characters = list(self.characters)
        if not self.characters:
            raise RenderInputError("a scene needs at least one character")
        if self.layout not in ("overlay", "side_by_side"):
            raise RenderInputError(f"layout={self.layout!r}; expected overlay or side_by_side")


@dataclass
class PreparedCharacter:
    """A character resampled to the output frames and placed; arrays are [N, ...] for N output frames."""

    source: Character
    positions: np.ndarray            # [N, J, 3] float64 cm, placed
    rotations: np.ndarray | None     # [N, J, 3, 3]
    contacts: np.ndarray | None      # [N, J] bool per joint
    parents: np.ndarray              # [J]
    sides: np.ndarray                # [J] "L"/"R"/"C"
    joint_colors: np.ndarray         # [J, 3] sRGB
    color: RGB
    joint_radius: float
    bone_radius: float
    height: float
    placement: np.ndarray            # [N, 3] offset added to the source positions (layout + time shift)


@dataclass
class PreparedScene:
    characters: list[PreparedCharacter]
    times: np.ndarray                # [N] seconds in source time
    fps: float                       # output fps
    floor_y: float
    height: float                    # largest figure height, cm (sets default scales)
    side_axis: np.ndarray            # [3] unit vector of side-by-side / time-shift placement
    caption: str | None
    notes: list[str] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return int(self.times.shape[0])


def figure_height(positions: np.ndarray) -> float:
    """Robust figure height in cm: 95th percentile over frames of the vertical joint extent."""
    ext = positions[..., 1].max(axis=1) - positions[..., 1].min(axis=1)
    h = float(np.percentile(ext, 95))
    if h < 1e-6:  # a flat figure (e.g. lying down): use the largest extent instead
        h = float(np.percentile(np.ptp(positions, axis=1).max(axis=-1), 95))
    return max(h, 1e-3)


def derive_side_colors(base: RGB) -> tuple[RGB, RGB]:
    """Left = lighter and slightly cooler, right = darker and slightly warmer version of `base`."""
    h, l, s = colorsys.rgb_to_hls(*base)
    left = colorsys.hls_to_rgb((h - 0.03) % 1.0, min(0.82, l + 0.20), min(1.0, s * 1.05))
    right = colorsys.hls_to_rgb((h + 0.03) % 1.0, max(0.16, l - 0.16), s)
    return (tuple(float(np.clip(v, 0, 1)) for v in left),  # type: ignore[return-value]
            tuple(float(np.clip(v, 0, 1)) for v in right))


def _resample(arr: np.ndarray, src_fps: float, times: np.ndarray) -> np.ndarray:
    """Linear interpolation along axis 0 at `times` (s); clamps to the first/last frame."""
    T = arr.shape[0]
    f = np.clip(times * src_fps, 0.0, T - 1)
    i0 = np.floor(f).astype(np.int64)
    i1 = np.minimum(i0 + 1, T - 1)
    w = (f - i0).reshape((-1,) + (1,) * (arr.ndim - 1))
    if np.allclose(w, 0.0):
        return arr[i0].copy()
    return arr[i0] * (1.0 - w) + arr[i1] * w


def _resample_nearest(arr: np.ndarray, src_fps: float, times: np.ndarray) -> np.ndarray:
    idx = np.clip(np.rint(times * src_fps).astype(np.int64), 0, arr.shape[0] - 1)
    return arr[idx]


def _resample_rotations(rot: np.ndarray, src_fps: float, times: np.ndarray) -> np.ndarray:
    """Quaternion nlerp between neighbouring frames (exact at source frames)."""
    from scipy.spatial.transform import Rotation

    T, J = rot.shape[:2]
    f = np.clip(times * src_fps, 0.0, T - 1)
    i0 = np.floor(f).astype(np.int64)
    i1 = np.minimum(i0 + 1, T - 1)
    w = (f - i0)
    if np.allclose(w, 0.0):
        return rot[i0].copy()
    q0 = Rotation.from_matrix(rot[i0].reshape(-1, 3, 3)).as_quat().reshape(-1, J, 4)
    q1 = Rotation.from_matrix(rot[i1].reshape(-1, 3, 3)).as_quat().reshape(-1, J, 4)
    sign = np.sign(np.sum(q0 * q1, axis=-1, keepdims=True))
    sign[sign == 0] = 1.0
    q = q0 * (1 - w)[:, None, None] + q1 * sign * w[:, None, None]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(-1, J, 3, 3)


def output_times(duration_frames: int, src_fps: float, settings: RenderSettings) -> tuple[np.ndarray, float]:
    """Source times (s) of the output frames and the output fps (frame range, speed, fps)."""
    fps_out = float(settings.fps or src_fps)
    start, stop = 0, duration_frames
    if settings.frame_range is not None:
        start = min(settings.frame_range[0], duration_frames - 1)
        stop = min(settings.frame_range[1], duration_frames)
    t0, t1 = start / src_fps, (stop - 1) / src_fps
    step = settings.speed / fps_out
    n = int(math.floor((t1 - t0) / step + 1e-6)) + 1
    return t0 + step * np.arange(n), fps_out


def _travel_axis(chars: Sequence[Character]) -> np.ndarray:
    """Unit xz direction of the largest root travel over all characters (principal axis), or +X."""
    roots = np.concatenate([c.positions[:, 0, :] for c in chars], axis=0)[:, [0, 2]]
    roots = roots - roots.mean(axis=0)
    if roots.shape[0] < 2 or np.abs(roots).max() < 1e-6:
        return np.array([1.0, 0.0, 0.0])
    _, s, vt = np.linalg.svd(roots, full_matrices=False)
    d = vt[0]
    return np.array([d[0], 0.0, d[1]])


def prepare_scene(scene: Scene, settings: RenderSettings) -> PreparedScene:
    """Resample, place and colour the scene's characters for the output frames."""
    chars = scene.characters
    notes: list[str] = []
    src_fps = chars[0].fps
    duration_s = max((c.n_frames - 1) / c.fps for c in chars)
    n_src = int(round(duration_s * src_fps)) + 1
    times, fps_out = output_times(n_src, src_fps, settings)
    heights = [figure_height(c.positions) for c in chars]
    height = max(heights)

    # Placement axis: perpendicular (in xz) to the main travel direction, so side-by-side characters
    # walking along it do not collide; +X when nothing travels.
    travel = _travel_axis(chars)
    moving = np.ptp(np.concatenate([c.positions[:, 0, [0, 2]] for c in chars]), axis=0).max() > 0.5 * height
    side_axis = np.array([-travel[2], 0.0, travel[0]]) if moving else np.array([1.0, 0.0, 0.0])
    if side_axis[0] < 0 or (abs(side_axis[0]) < 1e-9 and side_axis[2] < 0):
        side_axis = -side_axis

    offsets = [np.zeros(3) for _ in chars]
    if scene.layout == "side_by_side" and len(chars) > 1:
        widths = []
        for c in chars:
            rel = c.positions - c.positions[:, :1, :]
            widths.append(float(np.abs(rel @ side_axis).max()) * 2.0)
        spacing = scene.spacing if scene.spacing is not None else max(widths) + 0.35 * height
        n = len(chars)
        offsets = [side_axis * (i - (n - 1) / 2.0) * spacing for i in range(n)]

    prepared: list[PreparedCharacter] = []
    for ci, (c, h) in enumerate(zip(chars, heights)):
        pos = _resample(c.positions, c.fps, times)
        rot = _resample_rotations(c.rotations, c.fps, times) if c.rotations is not None else None
        contacts = None
        if c.contacts is not None:
            cc = _resample_nearest(c.contacts, c.fps, times)
            if c.contact_joints is None:
                contacts = cc
            else:
                contacts = np.zeros((len(times), c.n_joints), dtype=bool)
                for k, j in enumerate(np.asarray(c.contact_joints)):
                    contacts[:, j] |= cc[:, k]
        shift = np.zeros((len(times), 3))
        ts = scene.time_shift
        if ts is not False and ts is not None:
            root_travel = float(np.ptp(c.positions[:, 0, [0, 2]], axis=0).max())
            rate = None
            if isinstance(ts, (int, float)) and not isinstance(ts, bool):
                rate = float(ts)
            elif ts is True or (ts == "auto" and root_travel < 0.5 * h):
                rate = 0.35 * h  # cm per second: about one body width per second
            elif ts not in ("auto", True):
                raise RenderInputError(f"time_shift={ts!r}; expected False, True, 'auto' or cm/s")
            if rate:
                shift = (times - times[0])[:, None] * rate * side_axis[None, :]
        placement = shift + offsets[ci][None, :] + np.asarray(c.offset, dtype=np.float64)[None, :]
        pos = pos + placement[:, None, :]

        base = c.color or PALETTE[ci % len(PALETTE)]
        lc, rc = derive_side_colors(base)
        lc = c.left_color or lc
        rc = c.right_color or rc
        sides = c.side_labels()
        if c.joint_colors is not None:
            jc = np.asarray(c.joint_colors, dtype=np.float64)
            if jc.shape != (c.n_joints, 3):
                raise RenderInputError(f"joint_colors must have shape [J, 3] = {(c.n_joints, 3)}")
        else:
            jc = np.empty((c.n_joints, 3))
            jc[:] = base
            jc[sides == "L"] = lc
            jc[sides == "R"] = rc
        jr = settings.joint_radius or 0.016 * height
        br = settings.bone_radius or 0.62 * jr
        prepared.append(PreparedCharacter(source=c, positions=pos, rotations=rot, contacts=contacts,
                                          parents=np.asarray(c.parents), sides=sides, joint_colors=jc,
                                          color=base, joint_radius=jr, bone_radius=br, height=h,
                                          placement=placement))

    if settings.floor_y is not None:
        floor_y = float(settings.floor_y)
    else:
        low = min(float(p.positions[..., 1].min()) for p in prepared)
        floor_y = 0.0 if -2.0 < low < 0.25 * height else low
        if floor_y != 0.0:
            notes.append(f"lowest joint at y={low:.1f} cm: floor placed there instead of y=0")
    caption = scene.caption if scene.caption is not None else settings.caption
    return PreparedScene(characters=prepared, times=times, fps=fps_out, floor_y=floor_y, height=height,
                         side_axis=side_axis, caption=caption, notes=notes)
