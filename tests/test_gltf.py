"""glTF 2.0 binary out (issue 22): `flowreel convert IN out.glb` writes a skinned skeleton with its
animation; read back with real readers (pygltflib, trimesh, and Khronos' glTF-Validator + three.js
where node has them) the joints' world positions equal the source's within 1 mm.

Tolerance: the file stores float32 (glTF has no float64 accessors). A unit quaternion in float32 is off
by <= ~1e-7 rad per joint; over a chain of <= 25 joints with a lever of <= 2.5 m that moves a joint by
<= 25 * 1e-7 * 2.5 m ~ 6e-6 m, and a root position of <= 100 m rounds to <= 100 * 6e-8 = 6e-6 m. So the
world positions must agree within TOL = 2e-5 m (20 um); the issue's 1 mm bound is asserted beside it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from flowcore.cli.main import main
from flowcore.motion.loading import load_motion

torch.set_num_threads(1)
pygltflib = pytest.importorskip("pygltflib")
TOL = 2e-5  # metres, derived in the module docstring
COMP = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}
DTYPE = {5126: "<f4", 5121: "u1", 5123: "<u2", 5125: "<u4"}


# ---------------------------------------------------------------------- an independent glTF evaluator
def _acc(gl, blob: bytes, k: int) -> np.ndarray:
    a = gl.accessors[k]
    v = gl.bufferViews[a.bufferView]
    n = COMP[a.type]
    assert not v.byteStride or v.byteStride == n * np.dtype(DTYPE[a.componentType]).itemsize
    start = (v.byteOffset or 0) + (a.byteOffset or 0)
    return np.frombuffer(blob, DTYPE[a.componentType], a.count * n, start).reshape(a.count, n).astype(np.float64)


def _quat_mat(q: np.ndarray) -> np.ndarray:
    """[..., 4] glTF (x, y, z, w) -> [..., 3, 3] (the textbook formula, no flowreel code)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def evaluate_glb(path: Path) -> dict:
    """Per key time of the first animation, the world positions [T, N, 3] (metres) of every node, by
    the glTF rules: a node's local matrix is T * R * S from its TRS (animated channels replace them),
    world = parent world * local. Also names, skin joints, inverse bind matrices and key times."""
    gl = pygltflib.GLTF2().load_binary(str(path))
    blob = gl.binary_blob()
    N = len(gl.nodes)
    anim = gl.animations[0]
    times = _acc(gl, blob, anim.samplers[anim.channels[0].sampler].input)[:, 0]
    T = len(times)
    trans = np.array([nd.translation or [0, 0, 0] for nd in gl.nodes], dtype=np.float64)[None].repeat(T, 0)
    rot = np.array([nd.rotation or [0, 0, 0, 1] for nd in gl.nodes], dtype=np.float64)[None].repeat(T, 0)
    scale = np.array([nd.scale or [1, 1, 1] for nd in gl.nodes], dtype=np.float64)
    for ch in anim.channels:
        s = anim.samplers[ch.sampler]
        assert s.interpolation == "LINEAR"
        assert np.array_equal(_acc(gl, blob, s.input)[:, 0], times)
        out = _acc(gl, blob, s.output)
        {"translation": trans, "rotation": rot}[ch.target.path][:, ch.target.node] = out
    parent = {c: p for p, nd in enumerate(gl.nodes) for c in (nd.children or [])}
    local = np.zeros((T, N, 4, 4))
    local[:, :, :3, :3] = _quat_mat(rot) * scale[None, :, None, :]
    local[:, :, :3, 3] = trans
    local[:, :, 3, 3] = 1
    world = np.zeros_like(local)
    done: set[int] = set()

    def visit(k: int) -> None:
        if k in done:
            return
        if k in parent:
            visit(parent[k])
            world[:, k] = world[:, parent[k]] @ local[:, k]
        else:
            world[:, k] = local[:, k]
        done.add(k)

    for k in range(N):
        visit(k)
    skin = gl.skins[0]
    ibm = _acc(gl, blob, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
    return {"gl": gl, "blob": blob, "times": times, "world": world[..., :3, 3], "world_m": world,
            "names": [nd.name for nd in gl.nodes], "joints": list(skin.joints), "ibm": ibm}


# ---------------------------------------------------------------------- tests
@pytest.mark.parametrize("clip", [("mixamo", "Kaya/Baseball Pitching.bvh.gz", ()),
                                  ("mixamo", "BigVegas/Running.bvh.gz", ("--topology", "flowreel22")),
                                  ("bandai2", None, ())])
def test_glb_world_positions_equal_the_source(clip, data_root: Path, bandai_files: list[Path],
                                              tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    kind, rel, extra = clip
    src = bandai_files[5] if rel is None else data_root / kind / rel
    out = tmp_path / "out.glb"
    assert main(["convert", str(src), str(out), "--json", *extra]) == 0
    manifest = json.loads(capsys.readouterr().out)
    assert manifest["format"] == "gltf"
    ref = load_motion(src, topology=extra[1] if extra else None)
    pos = ref.positions() / 100.0  # cm -> m (glTF: metres, Y up, like flowreel)
    ev = evaluate_glb(out)
    T = ref.n_frames
    # the user's frames: one key per source frame at the source's rate
    assert len(ev["times"]) == T
    np.testing.assert_allclose(ev["times"], np.arange(T) / ref.fps, atol=1e-6)
    names = list(ref.skeleton.joint_names)
    idx = [ev["names"].index(n) for n in names]
    assert sorted(ev["joints"]) == sorted(idx)  # the skin's joints are the skeleton's nodes
    err = np.linalg.norm(ev["world"][:, idx] - pos, axis=-1)
    assert err.max() < TOL, (src.name, float(err.max()))
    assert err.max() < 1e-3  # the bound
    # Y up: the floor (lowest joint over the clip) is the lowest y, the head is high above it
    assert ev["world"][:, idx, 1].min() == pytest.approx(pos[..., 1].min(), abs=TOL)
    # the inverse bind matrices undo the rest pose (each node's rest world transform)
    gl = ev["gl"]
    rest = np.zeros((len(gl.nodes), 4, 4))
    for k, nd in enumerate(gl.nodes):
        m = np.eye(4)
        m[:3, :3] = _quat_mat(np.array(nd.rotation or [0, 0, 0, 1], dtype=float))
        m[:3, 3] = nd.translation or [0, 0, 0]
        rest[k] = m
    parent = {c: p for p, nd in enumerate(gl.nodes) for c in (nd.children or [])}
    for k in ev["joints"]:  # parents come first in the node list
        if k in parent:
            rest[k] = rest[parent[k]] @ rest[k]
    for i, k in enumerate(ev["joints"]):
        np.testing.assert_allclose(rest[k] @ ev["ibm"][i], np.eye(4), atol=1e-5)
    # the bones mesh: skinned to the skin, at the scene root without a transform
    mesh_nodes = [k for k, nd in enumerate(gl.nodes) if nd.mesh is not None]
    assert len(mesh_nodes) == 1 and gl.nodes[mesh_nodes[0]].skin == 0
    assert mesh_nodes[0] in gl.scenes[gl.scene].nodes and mesh_nodes[0] not in parent
    # flowreel's own reader gives the motion back (same frames, rate, positions)
    from flowcore.motion.formats import read_motion

    back = read_motion(out).motion
    assert back.n_frames == T and back.fps == pytest.approx(ref.fps)
    assert np.abs(back.positions() - ref.positions()).max() / 100.0 < TOL


def test_trimesh_reads_the_skeleton(data_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    trimesh = pytest.importorskip("trimesh")
    src = data_root / "mixamo" / "Aj" / "Pointing.bvh.gz"
    out = tmp_path / "aj.glb"
    assert main(["convert", str(src), str(out), "--topology", "flowreel22"]) == 0
    ref = load_motion(src, topology="flowreel22")
    scene = trimesh.load(out, force="scene")
    # trimesh places nodes at their rest TRS: the root at frame 0's root position, the others at the T-pose
    rest = ref.skeleton.rest_positions() / 100.0 + ref.root_pos[0] / 100.0
    for j, name in enumerate(ref.skeleton.joint_names):
        matrix, _ = scene.graph.get(name)
        np.testing.assert_allclose(matrix[:3, 3], rest[j], atol=TOL)
    # the stick-figure mesh, in metres: about as tall as the character
    geom = list(scene.geometry.values())
    assert len(geom) == 1
    height = geom[0].bounds[1, 1] - geom[0].bounds[0, 1]
    assert height == pytest.approx(np.ptp(rest[:, 1]), rel=0.02)


def test_humanml3d_joints_to_glb_within_fit_error(data_root: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
    """A position-only source (HumanML3D joints) goes through the IK fit; the .glb then holds the fitted
    joints: within the reported fit error (+ TOL) of the file's joints, and within 1 mm."""
    src = data_root / "mixamo" / "Kaya" / "Baseball Pitching.bvh.gz"
    joints = tmp_path / "kaya.npy"
    assert main(["convert", str(src), str(joints), "--topology", "flowreel22"]) == 0
    out = tmp_path / "kaya.glb"
    capsys.readouterr()
    assert main(["convert", str(joints), str(out), "--json"]) == 0
    fit = json.loads(capsys.readouterr().out)["fit_error_mm"]
    src_j = np.load(joints)  # [T, 22, 3] metres, SMPL-22 order
    ev = evaluate_glb(out)
    from flowcore.motion.formats import read_motion

    fitted = read_motion(joints)
    names = list(fitted.motion.skeleton.joint_names)
    idx = [ev["names"].index(n) for n in names]
    assert len(ev["times"]) == src_j.shape[0] and fitted.motion.fps == 20.0
    got = ev["world"][:, idx]
    np.testing.assert_allclose(got, fitted.motion.positions() / 100.0, atol=TOL)
    from flowcore.motion.formats.positions import smpl22_joints_m

    err = np.linalg.norm(smpl22_joints_m(read_motion(out).motion, out) - src_j, axis=-1)
    assert err.max() * 1000 <= fit["max_mm"] + TOL * 1000
    assert err.max() < 1e-3, float(err.max())


def _node_modules() -> Path | None:
    """A node_modules with gltf-validator and three (FLOWREEL_NODE_MODULES, else npm's global root)."""
    cands = [os.environ.get("FLOWREEL_NODE_MODULES")]
    if shutil.which("npm"):
        try:
            cands.append(subprocess.run(["npm", "root", "-g"], capture_output=True, text=True, timeout=30).stdout.strip())
        except (OSError, subprocess.TimeoutExpired):
            pass
    for c in cands:
        if c and (Path(c) / "gltf-validator").is_dir() and (Path(c) / "three").is_dir():
            return Path(c)
    return None


CHECK_MJS = r"""
import fs from 'node:fs';
const mods = process.argv[3];
const validator = (await import(mods + '/gltf-validator/gltf_validator.js')).default;
const THREE = await import(mods + '/three/build/three.module.js');
const { GLTFLoader } = await import(mods + '/three/examples/jsm/loaders/GLTFLoader.js');
const buf = fs.readFileSync(process.argv[2]);
const report = await validator.validateBytes(new Uint8Array(buf));
const ab = buf.buffer.slice(buf.byteOffset, buf.byteOffset + buf.byteLength);
const gltf = await new Promise((res, rej) => new GLTFLoader().parse(ab, '', res, rej));
const mixer = new THREE.AnimationMixer(gltf.scene);
const action = mixer.clipAction(gltf.animations[0]);
action.setLoop(THREE.LoopOnce); action.clampWhenFinished = true; action.play();  // a looping action wraps t = duration to 0
const bones = []; gltf.scene.traverse(o => { if (o.isBone) bones.push(o); });
let skinned = 0; gltf.scene.traverse(o => { if (o.isSkinnedMesh) skinned++; });
const times = gltf.animations[0].tracks[0].times; const out = [];
for (let k = 0; k < times.length; k++) {
  mixer.setTime(times[k]); gltf.scene.updateMatrixWorld(true);
  out.push(bones.map(b => { const v = new THREE.Vector3(); b.getWorldPosition(v); return [v.x, v.y, v.z]; }));
}
console.log(JSON.stringify({issues: report.issues, names: bones.map(b => b.name), skinned, positions: out}));
"""


def test_khronos_validator_and_threejs_read_it(data_root: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture) -> None:
    """Khronos' glTF-Validator finds no error or warning, and three.js' GLTFLoader + AnimationMixer put
    the bones where the source's joints are (float32 in three.js' matrices: TOL holds)."""
    mods = _node_modules()
    if mods is None or shutil.which("node") is None:
        pytest.skip("node with gltf-validator and three not found (npm install -g gltf-validator three, "
                    "or set FLOWREEL_NODE_MODULES)")
    # ESM imports need the real package entry points; gltf-validator's main file name differs by version
    main_js = json.loads((mods / "gltf-validator" / "package.json").read_text()).get("main", "gltf_validator.js")
    script = tmp_path / "check.mjs"
    script.write_text(CHECK_MJS.replace("gltf_validator.js", main_js))
    src = data_root / "mixamo" / "Kaya" / "Baseball Pitching.bvh.gz"
    out = tmp_path / "kaya.glb"
    assert main(["convert", str(src), str(out)]) == 0
    res = subprocess.run(["node", str(script), str(out), str(mods)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    rep = json.loads(res.stdout)
    assert rep["issues"]["numErrors"] == 0 and rep["issues"]["numWarnings"] == 0, rep["issues"]["messages"][:5]
    assert rep["skinned"] == 1
    ref = load_motion(src)
    names = list(ref.skeleton.joint_names)
    assert sorted(rep["names"]) == sorted(names)
    got = np.array(rep["positions"])  # [T, J, 3] in three.js' bone order
    assert got.shape == (ref.n_frames, len(names), 3)
    pos = ref.positions() / 100.0
    order = [names.index(n) for n in rep["names"]]
    err = np.linalg.norm(got - pos[:, order], axis=-1)
    assert err.max() < TOL, float(err.max())


def test_bad_glb_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    good = tmp_path / "x.glb"
    junk = tmp_path / "junk.glb"
    junk.write_bytes(b"glTF\x02\x00\x00\x00\xff\xff\xff\x7f" + b"\x00" * 20)  # length beyond the file
    out = tmp_path / "o.npz"
    assert main(["convert", str(junk), str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "junk.glb" in err[0] and "length" in err[0], err
    assert not out.exists()
    good.write_bytes(b"not a glb at all")
    assert main(["convert", str(good), str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "x.glb" in err[0], err


BLENDER_SCRIPT = r"""
import bpy, json, sys
import numpy
if not hasattr(numpy, "bool"):  # Debian 12's Blender 3.4 glTF add-on uses numpy.bool, gone in numpy 1.24 (back in 2.0)
    numpy.bool = bool
glb, out, fps = sys.argv[sys.argv.index("--") + 1:]
bpy.ops.wm.read_factory_settings(use_empty=True)  # no default cube, camera, light
scene = bpy.context.scene
scene.render.fps, scene.render.fps_base = int(round(float(fps))), 1.0
bpy.ops.import_scene.gltf(filepath=glb)
arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
arm = arms[0]
act = arm.animation_data.action
f0, f1 = (int(round(f)) for f in act.frame_range)
res = {"armatures": len(arms), "meshes": sum(o.type == "MESH" for o in bpy.data.objects),
       "names": [b.name for b in arm.pose.bones], "frames": [f0, f1], "pos": []}
for f in range(f0, f1 + 1):
    scene.frame_set(f)
    res["pos"].append([list(arm.matrix_world @ b.head) for b in arm.pose.bones])
json.dump(res, open(out, "w"))
"""


def test_blender_imports_an_armature_that_moves_like_the_source(bandai_files: list[Path], tmp_path: Path) -> None:
    """Blender's own glTF importer (io_scene_gltf2; run headless): one armature with the skeleton's bones
    and the bones mesh, one key per frame, and every bone head (Blender: Z up, so glTF (x, y, z) is
    (x, -z, y)) where the source's joint is. Blender keeps keys and bone matrices in float32 and composes
    each bone's rest and inverse rest beside its key (3 float32 products per joint instead of 1): 3 x TOL."""
    exe = shutil.which("blender")
    if exe is None:
        pytest.skip("Blender is not installed (Debian package blender)")
    src = bandai_files[5]
    ref = load_motion(src)
    glb = tmp_path / "clip.glb"
    assert main(["convert", str(src), str(glb)]) == 0
    script, out = tmp_path / "imp.py", tmp_path / "blender.json"
    script.write_text(BLENDER_SCRIPT)
    res = subprocess.run([exe, "-b", "--factory-startup", "--python", str(script), "--", str(glb), str(out),
                          str(ref.fps)], capture_output=True, text=True, timeout=600)
    assert out.exists(), (res.stdout[-1500:], res.stderr[-1500:])
    rep = json.loads(out.read_text())
    assert rep["armatures"] == 1 and rep["meshes"] == 1
    names = list(ref.skeleton.joint_names)
    assert sorted(rep["names"]) == sorted(names)
    got = np.array(rep["pos"])  # [T, J, 3] Blender world, Z up
    assert got.shape == (ref.n_frames, len(names), 3), (got.shape, rep["frames"])
    gl_xyz = np.stack([got[..., 0], got[..., 2], -got[..., 1]], axis=-1)  # back to glTF / flowreel axes
    order = [names.index(n) for n in rep["names"]]
    err = np.linalg.norm(gl_xyz - ref.positions()[:, order] / 100.0, axis=-1)
    print(f"blender: {got.shape[0]} frames, {got.shape[1]} bones, max bone-head error {err.max():.2e} m")
    assert err.max() < 3 * TOL, float(err.max())
