"""Renderer core checked on real pixels: projection, sides, colours, floor, shadows, meshes, layout.

All scenes are small synthetic arrays (devkit.synthetic: forward kinematics of a 22-joint
skeleton), so these tests need no data; they need an off-screen GL context (EGL or OSMesa).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from devkit.synthetic import tpose, walking_character
from renderer import Character, FrameStream, RenderSettings, Scene
from renderer.errors import GLUnavailableError, RenderInputError

pytestmark = pytest.mark.gl


def flat(**kw) -> RenderSettings:
    """Unlit, no AA, no text: every pixel of a primitive has exactly its colour."""
    base = dict(width=256, height=256, shading="flat", aa="none", shadows=False, show_frame_counter=False,
                show_labels=False, trail=False, contact_markers=False, background=(0.0, 0.0, 0.0))
    base.update(kw)
    return RenderSettings(**base)


def id_colors(n: int) -> np.ndarray:
    """n distinct colours with exact 8-bit values (k/255), none black."""
    i = np.arange(n)
    c = np.stack([(37 * i + 40) % 200 + 40, (91 * i + 50) % 200 + 40, (53 * i + 100) % 200 + 40], axis=1)
    assert len({tuple(x) for x in c}) == n
    return c / 255.0


def blob_centroids(img: np.ndarray, colors: np.ndarray) -> dict[int, tuple[np.ndarray, int]]:
    target = np.round(colors * 255).astype(np.int16)
    out = {}
    for j, c in enumerate(target):
        mask = (np.abs(img.astype(np.int16) - c).max(axis=2) == 0)
        ys, xs = np.nonzero(mask)
        if len(xs):
            out[j] = (np.array([xs.mean() + 0.5, ys.mean() + 0.5]), len(xs))
    return out


def spheres_only(pos: np.ndarray, colors: np.ndarray, **kw) -> Character:
    """Joints without bones (all roots), each in its own colour."""
    return Character(positions=pos, parents=[-1] * pos.shape[1], joint_colors=colors, **kw)


@pytest.mark.parametrize("projection,camera", [("perspective", "fixed"), ("orthographic", "follow"),
                                               ("perspective", "orbit")])
def test_projected_joints_land_where_the_camera_model_says(gl, projection, camera):
    d = tpose()
    P = d["positions"]
    cols = id_colors(P.shape[1])
    s = flat(projection=projection, camera=camera, joint_radius=2.8, azimuth_deg=20, elevation_deg=10, floor=False)
    with FrameStream(Scene([spheres_only(P, cols)]), s) as fs:
        img = fs.frame(0)
        px, _ = fs.cameras[0].project(fs.prepared.characters[0].positions[0], fs.width, fs.height)
    blobs = blob_centroids(img, cols)
    assert len(blobs) >= P.shape[1] - 2, "nearly every joint must be visible"
    errs = [np.linalg.norm(c - px[j]) for j, (c, n) in blobs.items() if n > 8]
    assert len(errs) >= P.shape[1] - 4
    assert max(errs) < 1.0, f"blob centroids vs numpy projection: max error {max(errs):.2f} px"


def test_left_is_on_the_image_right_for_a_character_facing_the_camera(gl):
    d = tpose()
    ch = Character(positions=d["positions"], parents=d["parents"], joint_names=d["joint_names"],
                   left_color=(1.0, 0.0, 0.0), right_color=(0.0, 1.0, 0.0), color=(0.0, 0.0, 1.0))
    with FrameStream(Scene([ch]), flat(azimuth_deg=0, elevation_deg=0, floor=False)) as fs:
        img = fs.frame(0).astype(np.int16)
    red = np.nonzero((img[..., 0] == 255) & (img[..., 1] == 0))[1]
    green = np.nonzero((img[..., 1] == 255) & (img[..., 0] == 0))[1]
    assert len(red) > 100 and len(green) > 100
    # the character faces +Z, the camera looks at its front: its left (+X) is on the viewer's right
    assert red.mean() > img.shape[1] / 2 > green.mean()
    # seen from behind, it flips
    with FrameStream(Scene([ch]), flat(azimuth_deg=180, elevation_deg=0, floor=False)) as fs:
        img = fs.frame(0).astype(np.int16)
    red = np.nonzero((img[..., 0] == 255) & (img[..., 1] == 0))[1]
    green = np.nonzero((img[..., 1] == 255) & (img[..., 0] == 0))[1]
    assert red.mean() < img.shape[1] / 2 < green.mean()


def test_lit_colours_follow_the_side_colours(gl):
    d = tpose()
    ch = Character(positions=d["positions"], parents=d["parents"], joint_names=d["joint_names"],
                   left_color=(0.9, 0.15, 0.1), right_color=(0.1, 0.75, 0.2), color=(0.2, 0.3, 0.9))
    s = RenderSettings(width=256, height=256, camera="fixed", azimuth_deg=0, elevation_deg=5, show_labels=False,
                       show_frame_counter=False, floor=False, trail=False)
    with FrameStream(Scene([ch]), s) as fs:
        img = fs.frame(0).astype(np.float64)
        px, _ = fs.cameras[0].project(fs.prepared.characters[0].positions[0], 256, 256)

    def mean_at(j):
        x, y = np.round(px[j]).astype(int)
        return img[y - 1:y + 2, x - 1:x + 2].reshape(-1, 3).mean(axis=0)

    names = d["joint_names"]
    lw, rw, head = (mean_at(names.index(n)) for n in ("LeftForeArm", "RightForeArm", "Spine1"))
    assert lw[0] > lw[1] + 40 and lw[0] > lw[2] + 40, f"left forearm should be red, got {lw}"
    assert rw[1] > rw[0] + 40 and rw[1] > rw[2] + 40, f"right forearm should be green, got {rw}"
    assert head[2] > head[0] + 40, f"spine should be blue, got {head}"


def _shadow_scene(light_azimuth: float, shadows: bool) -> tuple[np.ndarray, FrameStream]:
    d = tpose()
    ch = Character(positions=d["positions"], parents=d["parents"], joint_names=d["joint_names"])
    grey = (0.8, 0.8, 0.8)
    s = RenderSettings(width=256, height=256, camera="fixed", azimuth_deg=0, elevation_deg=35, aa="none",
                       floor_colors=(grey, grey), shadows=shadows, light_azimuth_deg=light_azimuth,
                       light_elevation_deg=45, show_labels=False, show_frame_counter=False, trail=False,
                       distance=520.0)
    fs = FrameStream(Scene([ch]), s)
    return fs.frame(0), fs


def _shadow_probe(fs: FrameStream) -> tuple[np.ndarray, np.ndarray]:
    """Pixel of the head's shadow on the floor, and of the mirror point on the lit side."""
    e = fs.engine
    L = e.light_dir
    pc = fs.prepared.characters[0]
    head = pc.positions[0][pc.source.joint_names.index("Spine2")]
    y = fs.prepared.floor_y
    hit = head - (head[1] - y) / L[1] * L
    mirror = head + (head[1] - y) / L[1] * L * np.array([1, 0, 1]) - np.array([0, head[1] - y, 0])
    px, _ = fs.cameras[0].project(np.stack([hit, mirror]), fs.width, fs.height)
    return np.round(px[0]).astype(int), np.round(px[1]).astype(int)


def test_shadow_is_darker_under_the_figure_and_moves_with_the_light(gl):
    lit_a, fs_a = _shadow_scene(40.0, True)
    off_a, _ = _shadow_scene(40.0, False)
    (sx, sy), (mx, my) = _shadow_probe(fs_a)
    patch = lambda im, x, y: im[y - 1:y + 2, x - 1:x + 2].astype(np.float64).mean()  # noqa: E731
    assert patch(lit_a, sx, sy) < 0.75 * patch(off_a, sx, sy), "the shadow of the chest must darken the floor"
    assert abs(patch(lit_a, mx, my) - patch(off_a, mx, my)) < 3, "the lit side must not be darkened"
    # move the light to the other side: the shadow moves there, the old spot is lit
    lit_b, fs_b = _shadow_scene(220.0, True)
    (sx2, sy2), _ = _shadow_probe(fs_b)
    assert np.hypot(sx2 - sx, sy2 - sy) > 20
    assert patch(lit_b, sx2, sy2) < 0.75 * patch(off_a, sx2, sy2)
    assert abs(patch(lit_b, sx, sy) - patch(off_a, sx, sy)) < 3
    fs_a.close()
    fs_b.close()


def test_floor_checker_and_background_where_expected(gl):
    d = tpose()
    ch = Character(positions=d["positions"], parents=d["parents"])
    c0, c1 = (0.9, 0.2, 0.2), (0.2, 0.2, 0.9)
    s = flat(floor=True, floor_colors=(c0, c1), checker_size=50.0, camera="fixed", azimuth_deg=0, elevation_deg=25,
             background=(0.0, 1.0, 0.0), distance=700.0)
    with FrameStream(Scene([ch]), s) as fs:
        img = fs.frame(0).astype(np.int16)
        cam = fs.cameras[0]
        y = fs.prepared.floor_y
        # centres of four neighbouring tiles beside the figure
        pts = np.array([[75.0, y, 25.0], [125.0, y, 25.0], [75.0, y, -25.0], [-75.0 + 0.0, y, 25.0]])
        px, _ = cam.project(pts, 256, 256)
    got = [img[int(py), int(pxx)] for pxx, py in px]
    want0, want1 = np.round(np.array(c0) * 255), np.round(np.array(c1) * 255)
    kinds = []
    for g in got:
        assert min(np.abs(g - want0).max(), np.abs(g - want1).max()) <= 2, f"floor pixel {g} is not a tile colour"
        kinds.append(int(np.abs(g - want1).max() < np.abs(g - want0).max()))
    assert kinds[0] != kinds[1] and kinds[0] != kinds[2] and kinds[0] != kinds[3], "tiles must alternate"
    with FrameStream(Scene([ch]), s.replace(elevation_deg=2.0)) as fs:
        img = fs.frame(0).astype(np.int16)
        hy = fs.cameras[0].project(np.array([[0.0, fs.prepared.floor_y, -1e5]]), 256, 256)[0][0, 1]
    assert (img[: int(hy) - 2, :, :] == np.array([0, 255, 0])).all(axis=2).mean() > 0.97, "sky = background"
    assert (img[int(hy) + 3:, :, 1] != 255).mean() > 0.9, "below the horizon = floor or figure"


def test_mannequin_and_skinned_mesh_cover_the_same_body(gl):
    from renderer.skinning import MeshBinding, mannequin_mesh

    ch = walking_character(n_frames=20)
    sides = ch.side_labels()
    mesh = mannequin_mesh(ch.rest_positions, ch.parents, ch.joint_names, sides, 160.0)
    masks = {}
    for style in ("stick", "mannequin", "mesh", "mesh_norot"):
        c = walking_character(n_frames=20)
        if style.startswith("mesh"):
            c.mesh = MeshBinding.from_mesh(mesh, c.rest_positions, c.parents, mode="lbs", sides=sides)
            c.style = "mesh"
            if style == "mesh_norot":
                c.rotations = None
        else:
            c.style = style
        c.color = (1.0, 1.0, 1.0)
        c.left_color = c.right_color = (1.0, 1.0, 1.0)
        with FrameStream(Scene([c]), flat(floor=False, camera="fixed", joint_radius=2.6)) as fs:
            masks[style] = fs.frame(12).max(axis=2) > 128
    iou = lambda a, b: (a & b).sum() / (a | b).sum()  # noqa: E731
    assert masks["mannequin"].sum() > 2.0 * masks["stick"].sum(), "a body is much thicker than a stick figure"
    assert iou(masks["mesh"], masks["mannequin"]) > 0.93, "GPU skinning must reproduce the instanced body"
    assert iou(masks["mesh_norot"], masks["mannequin"]) > 0.85, "posing from positions alone is close"


def test_ghost_overlay_is_translucent(gl):
    a = walking_character(n_frames=10)
    b = walking_character(n_frames=10, phase=1.5)
    for c, col in ((a, (1.0, 0.0, 0.0)), (b, (0.0, 0.0, 1.0))):
        c.color = c.left_color = c.right_color = col
    b.opacity = 0.4
    for aa in ("none", "msaa"):
        with FrameStream(Scene([a, b]), flat(floor=False, camera="fixed", aa=aa)) as fs:
            img = fs.frame(5).astype(np.int16)
        ghost_only = (img[..., 2] > 0) & (img[..., 0] == 0)
        both = (img[..., 2] > 0) & (img[..., 0] > 0)
        assert ghost_only.sum() > 200 and both.sum() > 20
        # 40 % blue over black = 102; over the opaque red figure = (153, 0, 102). With MSAA, edge
        # pixels of the thin bones are partly covered, so compare the most common value.
        vals, counts = np.unique(img[ghost_only][:, 2], return_counts=True)
        assert vals[np.argmax(counts)] == pytest.approx(102, abs=1)
        cols, counts = np.unique(img[both], axis=0, return_counts=True)
        assert cols[np.argmax(counts)] == pytest.approx([153, 0, 102], abs=2)
        assert (img[..., 2] <= 103).all(), "a ghost never reaches full colour"


def test_follow_camera_keeps_every_joint_in_frame(gl):
    ch = walking_character(n_frames=120, turn_deg_per_s=30.0, speed=150.0)
    with FrameStream(Scene([ch]), RenderSettings(width=160, height=120, camera="follow")) as fs:
        P = fs.prepared.characters[0].positions
        for k in range(0, fs.n_frames, 7):
            px, depth = fs.cameras[k].project(P[k], 160, 120)
            assert (depth > 0).all()
            assert (px[:, 0] > 0).all() and (px[:, 0] < 160).all() and (px[:, 1] > 0).all() and (px[:, 1] < 120).all()


def test_side_by_side_and_time_shift_placement():
    a = walking_character(n_frames=30, in_place=True)
    b = walking_character(n_frames=30, in_place=True)
    from renderer.scene import prepare_scene

    prep = prepare_scene(Scene([a, b], layout="side_by_side"), RenderSettings())
    ra, rb = prep.characters[0].positions[:, 0], prep.characters[1].positions[:, 0]
    assert np.allclose(rb - ra, (rb - ra)[0]) and np.linalg.norm((rb - ra)[0]) > 40
    prep = prepare_scene(Scene([a], time_shift="auto"), RenderSettings())
    root = prep.characters[0].positions[:, 0]
    assert np.ptp(root[:, 0]) > 30, "an in-place motion is shifted sideways over time"
    moving = walking_character(n_frames=30)
    prep = prepare_scene(Scene([moving], time_shift="auto"), RenderSettings())
    assert np.allclose(prep.characters[0].positions, moving.positions), "a travelling motion is left alone"


def test_resampling_speed_fps_and_frame_range():
    from renderer.scene import prepare_scene

    ch = walking_character(n_frames=61, fps=30.0)   # 2 s
    p = prepare_scene(Scene([ch]), RenderSettings(fps=15))
    assert p.n_frames == 31 and np.allclose(p.characters[0].positions[1], ch.positions[2])
    p = prepare_scene(Scene([ch]), RenderSettings(speed=2.0))
    assert p.n_frames == 31 and np.allclose(p.characters[0].positions[3], ch.positions[6])
    p = prepare_scene(Scene([ch]), RenderSettings(fps=60))
    assert p.n_frames == 121
    assert np.allclose(p.characters[0].positions[1], 0.5 * (ch.positions[0] + ch.positions[1]))
    p = prepare_scene(Scene([ch]), RenderSettings(frame_range=(10, 20)))
    assert p.n_frames == 10 and np.allclose(p.characters[0].positions[0], ch.positions[10])


def test_settings_are_validated_and_sizes_capped():
    s, notes = RenderSettings(width=301, height=200).checked()
    assert (s.width, s.height) == (302, 200) and "even" in notes[0]
    s, notes = RenderSettings(width=20000, height=10000).checked()
    assert (s.width, s.height) == (4096, 2048) and "cap" in notes[0]
    for bad in (dict(width=0), dict(camera="drone"), dict(fps=-1), dict(aa="fxaa"), dict(background=(2, 0, 0))):
        with pytest.raises(RenderInputError):
            RenderSettings(**bad).checked()
    with pytest.raises(RenderInputError, match="shape"):
        Character(positions=np.zeros((5, 3)), parents=[-1, 0, 1])
    with pytest.raises(RenderInputError, match="NaN"):
        Character(positions=np.full((2, 3, 3), np.nan), parents=[-1, 0, 1])
    with pytest.raises(RenderInputError, match="parents"):
        Character(positions=np.zeros((2, 3, 3)), parents=[-1, 0, 7])


def test_caption_and_labels_are_drawn(gl):
    ch = walking_character(n_frames=10, label="ours")
    base = dict(width=256, height=256, camera="fixed", show_frame_counter=False)
    with FrameStream(Scene([ch]), RenderSettings(**base, show_labels=False)) as fs:
        plain = fs.frame(3)
    with FrameStream(Scene([ch], caption="a person walks forward"), RenderSettings(**base)) as fs:
        text = fs.frame(3)
    top = np.abs(text[:30, :150].astype(int) - plain[:30, :150]).max(axis=2)
    bottom = np.abs(text[-30:, :120].astype(int) - plain[-30:, :120]).max(axis=2)
    assert (top > 100).sum() > 50, "caption glyphs must be visible top left"
    assert (bottom > 100).sum() > 30, "label glyphs must be visible bottom left"
    assert (text[:30, :150].min(axis=2) < 60).sum() > 30, "glyphs are dark on a light box"


def test_egl_and_osmesa_render_the_same_pixels(gl):
    from renderer.backend import get_backend

    try:
        get_backend("egl")
        get_backend("osmesa")
    except GLUnavailableError as exc:
        pytest.skip(f"needs both EGL and OSMesa: {exc}")
    ch = walking_character(n_frames=10)
    imgs = []
    for plat in ("egl", "osmesa", "egl"):
        with FrameStream(Scene([ch]), RenderSettings(width=128, height=128, platform=plat)) as fs:
            assert fs.backend.platform == plat
            imgs.append(fs.frame(4))
    assert np.array_equal(imgs[0], imgs[2]), "renders must be deterministic"
    assert np.abs(imgs[0].astype(int) - imgs[1]).mean() < 1.0


def test_missing_gl_names_the_debian_packages(tmp_path):
    import subprocess
    import sys

    code = ("from renderer.backend import get_backend\n"
            "try:\n    get_backend('auto')\nexcept Exception as e:\n    print(type(e).__name__, e)\n")
    env = {"FLOWREEL_EGL_LIBRARY": str(tmp_path / "libEGL.so.1"), "FLOWREEL_OSMESA_LIBRARY":
           str(tmp_path / "libOSMesa.so.8"), "PATH": "/usr/bin:/bin"}
    import os

    env = {**os.environ, **env}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60).stdout
    assert out.startswith("GLUnavailableError")
    assert "libegl1" in out and "libgl1-mesa-dri" in out and "libosmesa6" in out


def test_instanced_capsules_have_the_requested_length_and_radius(gl):
    """One bone of known geometry: its silhouette spans the two joints plus the cap radius."""
    P = np.array([[[0.0, 100.0, 0.0], [0.0, 160.0, 0.0]]])
    ch = Character(positions=P, parents=[-1, 0], joint_colors=np.array([[1.0, 1.0, 1.0]] * 2))
    s = flat(projection="orthographic", camera="fixed", azimuth_deg=0, elevation_deg=0, floor=False,
             joint_radius=5.0, bone_radius=3.0, margin=1.0)
    with FrameStream(Scene([ch]), s) as fs:
        img = fs.frame(0)
        cam = fs.cameras[0]
    px_per_cm = 256 / cam.ortho_height
    mask = img.max(axis=2) > 128
    ys, xs = np.nonzero(mask)
    height_cm = (ys.max() - ys.min() + 1) / px_per_cm
    width_cm = (xs.max() - xs.min() + 1) / px_per_cm
    assert math.isclose(height_cm, 60 + 2 * 5.0, rel_tol=0.04)
    assert math.isclose(width_cm, 2 * 5.0, rel_tol=0.08)
    mid_row = mask[int(round((ys.min() + ys.max()) / 2))]
    assert math.isclose(mid_row.sum() / px_per_cm, 2 * 3.0, rel_tol=0.12), "bone diameter"
