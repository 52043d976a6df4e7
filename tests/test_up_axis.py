"""Up-axis and unit checks on BVH input (flowcore.motion.upaxis, load_motion(up=..., scale=...), --up/--scale).

Z-up files are made from real Mixamo clips: the data is rotated +90 degrees about X (Y-up -> Z-up:
(x, y, z) -> (x, -z, y), as Blender's default BVH export writes it) and written with the project's
BVH writer; reading them back with up auto / z must give the original joint positions (cm).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from flowcore.motion.bvh import BVH, read_bvh, write_bvh
from flowcore.base.errors import InputError, InputWarning
from flowcore.motion.motion import Motion
from flowcore.motion.loading import load_motion
from flowcore.motion.topology import source_rig
from flowcore.motion.upaxis import HEIGHT_RANGE_CM, Z_TO_Y, detect_up, orient_bvh, rotate_bvh

#: Y-up -> Z-up: +90 degrees about X, (x, y, z) -> (x, -z, y).
Y_TO_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
CLIP = ("Aj", "Running")
#: Real clips that must not be flagged, lying and sitting ones included.
CLIPS = [("Aj", "Running"), ("Aj", "Laying Idle"), ("Kaya", "Stroke Nodding"), ("BigVegas", "End Plank"),
         ("Goblin_m", "Male Sitting Pose"), ("Vampire_m", "Zombie Stand Up"), ("Mremireh_m", "Jazz Dancing")]


def _mixamo(data_root: Path, char: str, motion: str) -> Path:
    p = data_root / "mixamo" / char / f"{motion}.bvh.gz"
    if not p.is_file():
        pytest.skip(f"{p} not in the shared data")
    return p


def _write_rotated(src: BVH, out: Path, R: np.ndarray, scale: float = 1.0) -> Path:
    """Write `src` with all its data rotated by R (world p -> R p) and lengths times `scale`, through
    rotation matrices and the project's writer (independent of flowcore.motion.upaxis' channel relabelling)."""
    rig = source_rig(src)
    L = src.local_rotations()
    write_bvh(out, src.joint_names, src.parents, scale * rig.offsets @ R.T, R @ L @ R.T,
              scale * src.root_positions() @ R.T, src.fps)
    return out


def _load_quiet(path: Path, **kw) -> Motion:
    """load_motion that fails the test on any InputWarning."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", InputWarning)
        return load_motion(path, **kw)


def _load_warned(path: Path, **kw) -> tuple[Motion, list[str]]:
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        m = load_motion(path, **kw)
    return m, [str(w.message) for w in rec if issubclass(w.category, InputWarning)]


@pytest.fixture(scope="module")
def clip(data_root: Path) -> Path:
    return _mixamo(data_root, *CLIP)


@pytest.fixture(scope="module")
def zup_file(clip: Path, tmp_path_factory) -> Path:
    return _write_rotated(read_bvh(clip), tmp_path_factory.mktemp("zup") / "running_zup.bvh", Y_TO_Z)


# ------------------------------------------------------------------ real Y-up files are not flagged
def test_every_mixamo_tpose_file_is_y_up(data_root: Path) -> None:
    files = sorted((data_root / "mixamo" / "tpose").glob("*.bvh.gz"))
    assert len(files) >= 6
    for f in files:
        g = detect_up(read_bvh(f))
        assert (g.up, g.rest) == ("y", "y"), (f, g)
        m = _load_quiet(f, topology="flowreel22")
        assert m.meta["up_axis"] == {"up": "auto", "converted": False, "detected": "y"}
        assert HEIGHT_RANGE_CM[0] < m.skeleton.height() < HEIGHT_RANGE_CM[1]


@pytest.mark.parametrize("char,motion", CLIPS)
def test_mixamo_clips_are_not_flagged(data_root: Path, char: str, motion: str) -> None:
    p = _mixamo(data_root, char, motion)
    ref = read_bvh(p)
    m = _load_quiet(p)  # full rig: positions must be untouched
    from flowcore.motion.kinematics import fk_numpy

    tr = ref.local_translations()
    _, pos = fk_numpy(ref.local_rotations(), tr[:, 0], tr, list(ref.parents))
    keep = [ref.joint_names.index(n) for n in m.skeleton.joint_names]
    np.testing.assert_allclose(m.positions(), pos[:, keep], atol=1e-6)


def test_bandai_clips_are_not_flagged(bandai_files: list[Path]) -> None:
    assert bandai_files, "no Bandai clips"
    for f in bandai_files[::330]:
        b = read_bvh(f)
        g = detect_up(b)
        assert g.up == "y" and g.motion == "y", (f, g)
        _load_quiet(f, topology="flowreel22")


# ------------------------------------------------------------------ Z-up files
def test_z_up_file_auto_converts_with_warning(clip: Path, zup_file: Path) -> None:
    ref = load_motion(clip)
    m, msgs = _load_warned(zup_file)
    assert len(msgs) == 1 and str(zup_file) in msgs[0] and "Z-up" in msgs[0], msgs
    assert m.meta["up_axis"]["converted"] is True
    err = np.abs(m.positions() - ref.positions()).max()
    assert err < 1e-3, f"auto-converted positions differ by {err} cm"
    assert abs(m.skeleton.height() - ref.skeleton.height()) < 1e-3


def test_z_up_file_up_z_matches_original(clip: Path, zup_file: Path) -> None:
    for topo in (None, "flowreel22"):
        ref = load_motion(clip, topology=topo)
        m = _load_quiet(zup_file, topology=topo, up="z")
        pos, want = m.positions(), ref.positions()
        np.testing.assert_allclose(pos, want, atol=1e-3)
        # standing upright on the same floor: lowest joint height and head above the hips
        assert abs(pos[..., 1].min() - want[..., 1].min()) < 1e-3
        assert np.median(pos[:, m.skeleton.index("Head"), 1] - pos[:, 0, 1]) > 30.0
        if topo:  # same T-pose-relative rotations, so retargeting sees the same motion
            np.testing.assert_allclose(m.local_rot, ref.local_rot, atol=1e-5)


def test_z_up_file_read_as_y_warns_and_lies_down(clip: Path, zup_file: Path) -> None:
    ref = load_motion(clip)
    m, msgs = _load_warned(zup_file, up="y")
    assert msgs and str(zup_file) in msgs[0] and "--up z" in msgs[0], msgs
    np.testing.assert_allclose(m.positions(), ref.positions() @ Y_TO_Z.T, atol=1e-3)  # as written: lying
    assert m.skeleton.height() < 0.5 * ref.skeleton.height()


def test_z_up_bandai_is_detected_from_the_motion(bandai_files: list[Path]) -> None:
    b = read_bvh(bandai_files[0])
    z = rotate_bvh(b, Y_TO_Z)
    g = detect_up(z)
    assert (g.up, g.rest, g.motion) == ("z", None, "z"), g
    with pytest.warns(InputWarning, match="Z-up data detected"):
        back, info = orient_bvh(z, "auto")
    assert info["converted"]
    np.testing.assert_allclose(back.local_translations(), b.local_translations(), atol=1e-9)
    np.testing.assert_allclose(back.local_rotations(), b.local_rotations(), atol=1e-9)


def test_rotate_bvh_rotates_world_positions(clip: Path) -> None:
    from flowcore.motion.kinematics import fk_numpy

    b = read_bvh(clip)
    b = BVH(joints=b.joints, frame_time=b.frame_time, motion=b.motion[:20], path=b.path)

    def pos(x: BVH) -> np.ndarray:
        tr = x.local_translations()
        return fk_numpy(x.local_rotations(), tr[:, 0], tr, list(x.parents))[1]

    np.testing.assert_allclose(pos(rotate_bvh(b, Z_TO_Y)), pos(b) @ Z_TO_Y.T, atol=1e-9)
    with pytest.raises(ValueError):
        rotate_bvh(b, np.diag([1.0, 1.0, -1.0]))  # a mirror, not a rotation


# ------------------------------------------------------------------ heights and units
def test_metres_file_warns_and_scale_fixes_it(clip: Path, tmp_path: Path) -> None:
    metres = _write_rotated(read_bvh(clip), tmp_path / "metres.bvh", np.eye(3), scale=0.01)
    m, msgs = _load_warned(metres)
    assert any(str(metres) in s and "metres" in s and "--scale 100" in s for s in msgs), msgs
    assert m.skeleton.height() < 5
    fixed = _load_quiet(metres, scale=100)
    np.testing.assert_allclose(fixed.positions(), load_motion(clip).positions(), atol=1e-3)


def test_millimetres_file_warns(clip: Path, tmp_path: Path) -> None:
    mm = _write_rotated(read_bvh(clip), tmp_path / "mm.bvh", np.eye(3), scale=10.0)
    _, msgs = _load_warned(mm)
    assert any(str(mm) in s and "millimetres" in s and "--scale 0.1" in s for s in msgs), msgs


def test_bad_options_are_input_errors(clip: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="up axis 'x'"):
        load_motion(clip, up="x")
    npz = tmp_path / "m.npz"
    load_motion(clip).save(npz)
    with pytest.raises(InputError, match="always Y-up"):
        load_motion(npz, up="z")
    assert load_motion(npz, up="auto").n_frames > 0


# ------------------------------------------------------------------ CLI and job files
def test_convert_cli_up_options(clip: Path, zup_file: Path, tmp_path: Path, capsys) -> None:
    from flowcore.cli.main import main

    ref = load_motion(clip)
    out = tmp_path / "auto.npz"
    assert main(["convert", str(zup_file), str(out)]) == 0
    err = capsys.readouterr().err
    assert f"flowreel convert: warning: {zup_file}: Z-up data detected" in err, err
    np.testing.assert_allclose(Motion.load(out).positions(), ref.positions(), atol=1e-3)
    assert main(["convert", str(zup_file), str(tmp_path / "z.npz"), "--up", "z"]) == 0
    assert "warning" not in capsys.readouterr().err
    np.testing.assert_allclose(Motion.load(tmp_path / "z.npz").positions(), ref.positions(), atol=1e-3)
    assert main(["convert", str(zup_file), str(tmp_path / "y.npz"), "--up", "y"]) == 0
    assert "pass --up z" in capsys.readouterr().err


def test_source_commands_register_up() -> None:
    from flowcore.cli.main import build_parser

    parser = build_parser()
    for argv in (["retarget", "--source", "a.bvh", "--target-skeleton", "x", "--out", "o"],
                 ["edit", "--source", "a.bvh", "--prompt", "p", "--out", "o"],
                 ["render", "a.bvh", "--out", "o.mp4"], ["convert", "a.bvh", "b.npz"]):
        args = parser.parse_args(argv + ["--up", "z", "--scale", "100"])
        assert (args.up, args.scale) == ("z", 100.0), argv
    with pytest.raises(SystemExit):
        parser.parse_args(["convert", "a.bvh", "b.npz", "--up", "x"])


def test_job_import_task_up_key() -> None:
    from pydantic import ValidationError

    from flowcore.batch.jobs import ImportTask

    assert ImportTask.model_validate({"id": "a", "kind": "import", "source": "a.bvh"}).up == "auto"
    assert ImportTask.model_validate({"id": "a", "kind": "import", "source": "a.bvh", "up": "z"}).up == "z"
    with pytest.raises(ValidationError):
        ImportTask.model_validate({"id": "a", "kind": "import", "source": "a.bvh", "up": "x"})


# ------------------------------------------------------------------ meshes
def test_mesh_up_axis() -> None:
    trimesh = pytest.importorskip("trimesh")
    from renderer.skinning import MeshBinding, mesh_up_to_y

    box = trimesh.creation.box(extents=(40.0, 20.0, 170.0))  # a Z-up "figure", standing on z = -85
    v = np.asarray(box.vertices)
    np.testing.assert_allclose(mesh_up_to_y(v, "y"), v)
    up = mesh_up_to_y(v, "z")
    np.testing.assert_allclose(up.max(axis=0) - up.min(axis=0), [40.0, 170.0, 20.0])
    with pytest.warns(UserWarning, match="Z-up"):
        np.testing.assert_allclose(mesh_up_to_y(v, "auto"), up)
    y_up = mesh_up_to_y(v, "z")
    np.testing.assert_allclose(mesh_up_to_y(y_up, "auto"), y_up)  # already upright: unchanged
    rest = np.array([[0.0, 90.0, 0.0], [0.0, 170.0, 0.0]])
    b = MeshBinding.from_mesh(box, rest, [-1, 0], up="z")
    np.testing.assert_allclose(b.vertices.max(axis=0) - b.vertices.min(axis=0), [40.0, 170.0, 20.0])
