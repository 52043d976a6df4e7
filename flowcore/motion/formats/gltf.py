"""glTF 2.0 binary (.glb): a flowreel Motion as a skeleton of nodes with one animation, and back.

Written (glTF conventions: metres, Y up, the character facing +Z, quaternions x, y, z, w):
* one node per joint, named after it, children as the skeleton's tree; a node's rest translation is
  the joint's T-pose offset (the root's: its position at frame 0), rest rotation identity (the
  T-pose is flowreel's identity pose);
* a skin over those nodes (joints + inverse bind matrices of the T-pose), so that importers such as
  Blender's make an armature of it, and a "bones" mesh bound to it: one thin octahedron per bone,
  rigidly weighted to the bone's parent joint, so that any glTF viewer (three.js, Blender) shows the
  skeleton moving (the mesh node sits at the scene root without a transform, as the spec asks of
  skinned meshes);
* one animation "motion": per joint a LINEAR rotation sampler, and the root's translation sampler,
  key times k / fps seconds for k = 0 .. T-1 (one key per frame);
* flowreel facts in `extras` (scene: fps, skeleton name, roles, meta), so a file written here reads
  back to the same Motion (read_gltf).

Read: the first skin's joints (else every node of the first scene), their rest translations as
offsets and rest rotations as the T-pose (re-expressed so that the file's rest pose is identity), the
first animation's rotation channels and the root's translation; key times must be one per frame at a
uniform rate (what this writer and Blender's exporter write), from which the fps follows. Sizes are
bounded before anything is allocated: MAX_BYTES for the file, accessors checked against their views.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from flowcore.base.errors import InputError
from flowcore.motion.formats.registry import Format, Guess, Member, Probe, ReadOptions, register

MAX_BYTES = 512 * 2 ** 20
MAX_NODES = 4096
FLOAT, UINT8, UINT16, UINT32 = 5126, 5121, 5123, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
COMPONENTS = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}


# ====================================================================== rotations
def _to_quat_xyzw(m: np.ndarray) -> np.ndarray:
    """[..., 3, 3] -> [..., 4] (x, y, z, w), sign-continuous along axis 0 (LINEAR interpolation
    between q and -q would pass through a half turn)."""
    import torch

    from flowcore.motion.rotations import matrix_to_quat

    q = matrix_to_quat(torch.as_tensor(np.ascontiguousarray(m), dtype=torch.float64)).numpy()  # w, x, y, z
    q = np.concatenate([q[..., 1:], q[..., :1]], axis=-1)
    for t in range(1, q.shape[0]):
        flip = np.sum(q[t] * q[t - 1], axis=-1) < 0
        q[t][flip] *= -1
    return q


def _quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    import torch

    from flowcore.motion.rotations import quat_to_matrix

    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = q / np.where(n < 1e-12, 1.0, n)
    wxyz = np.concatenate([q[..., 3:], q[..., :3]], axis=-1)
    return quat_to_matrix(torch.as_tensor(wxyz, dtype=torch.float64)).numpy()


# ====================================================================== writer
class _Blob:
    """The GLB binary chunk: float32 arrays appended at 4-byte alignment, one bufferView + accessor each."""

    def __init__(self, gl: Any) -> None:
        self.gl, self.data = gl, bytearray()

    def add(self, arr: np.ndarray, kind: str, minmax: bool = False, component: int = FLOAT,
            target: int | None = None) -> int:
        import pygltflib as g

        dtype = {FLOAT: "<f4", UINT8: "u1", UINT16: "<u2", UINT32: "<u4"}[component]
        a = np.ascontiguousarray(arr, dtype=dtype)
        while len(self.data) % 4:
            self.data.append(0)
        self.gl.bufferViews.append(g.BufferView(buffer=0, byteOffset=len(self.data), byteLength=a.nbytes,
                                                target=target))
        self.data += a.tobytes()
        count = a.shape[0]
        acc = g.Accessor(bufferView=len(self.gl.bufferViews) - 1, componentType=component, count=count, type=kind)
        if minmax:
            flat = a.reshape(count, -1)
            acc.min, acc.max = flat.min(axis=0).tolist(), flat.max(axis=0).tolist()
        self.gl.accessors.append(acc)
        return len(self.gl.accessors) - 1


def _bone_mesh(rest: np.ndarray, parents: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The skeleton's bind-pose stick figure: per bone (parent p -> joint j) an octahedron from p to j,
    its waist 0.08 of the bone length (at most 3 cm) at a fifth of the way. Returns positions [V, 3]
    (metres, bind pose), the joint each vertex follows [V] (p) and triangle indices [F, 3]."""
    pos, follow, tris = [], [], []
    for j, p in enumerate(parents):
        if p < 0:
            continue
        a, b = rest[p], rest[j]
        axis = b - a
        length = float(np.linalg.norm(axis))
        if length < 1e-6:
            continue
        axis = axis / length
        helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
        u = np.cross(axis, helper)
        u /= np.linalg.norm(u)
        v = np.cross(axis, u)
        w, mid = min(0.08 * length, 0.03), a + 0.2 * length * axis
        base = len(pos)
        pos += [a, b, mid + w * u, mid + w * v, mid - w * u, mid - w * v]
        follow += [p] * 6
        for k in range(4):
            r0, r1 = base + 2 + k, base + 2 + (k + 1) % 4
            tris += [(base, r1, r0), (base + 1, r0, r1)]
    if not pos:  # a single-joint skeleton: a small marker at the root
        pos, follow, tris = [rest[0], rest[0] + [0.01, 0, 0], rest[0] + [0, 0.01, 0]], [0, 0, 0], [(0, 1, 2)]
    return np.asarray(pos, dtype=np.float64), np.asarray(follow), np.asarray(tris)


def write_gltf(motion: Any, path: Path, opt: Mapping[str, Any] | None = None) -> dict:
    """Write `motion` as .glb (module docstring), atomically. Returns {"units": "m", "nodes": J,
    "keys": T, "mesh_vertices": V}."""
    import pygltflib as g

    from flowcore.base.atomic import atomic_write_bytes

    sk = motion.skeleton
    J, T = sk.num_joints, motion.n_frames
    off = np.array(sk.offsets, dtype=np.float64) / 100.0
    root = np.asarray(motion.root_pos, dtype=np.float64) / 100.0
    gl = g.GLTF2(asset=g.Asset(version="2.0", generator="flowreel"))
    gl.scene = 0
    children = [[c for c in range(J) if sk.parents[c] == j] for j in range(J)]
    role_of = {v: k for k, v in dict(sk.roles).items()}
    for j, name in enumerate(sk.joint_names):
        t = root[0] if j == 0 else off[j]
        node = g.Node(name=name, children=children[j] or [], translation=[float(x) for x in t],
                      rotation=[0.0, 0.0, 0.0, 1.0])
        if name in role_of:
            node.extras = {"flowreel_role": role_of[name]}
        gl.nodes.append(node)
    blob = _Blob(gl)
    rest = np.asarray(sk.rest_positions(), dtype=np.float64) / 100.0 + root[0]
    ibm = np.tile(np.eye(4), (J, 1, 1))
    ibm[:, :3, 3] = -rest
    gl.skins.append(g.Skin(name=sk.name or "skeleton", joints=list(range(J)), skeleton=0,
                           inverseBindMatrices=blob.add(np.transpose(ibm, (0, 2, 1)).reshape(J, 16), "MAT4")))
    vpos, follow, tris = _bone_mesh(rest, sk.parents)
    big = J > 255
    joints4 = np.zeros((len(vpos), 4), dtype=np.uint16 if big else np.uint8)
    joints4[:, 0] = follow
    weights4 = np.zeros((len(vpos), 4))
    weights4[:, 0] = 1.0
    prim = g.Primitive(attributes=g.Attributes(
        POSITION=blob.add(vpos, "VEC3", minmax=True, target=ARRAY_BUFFER),
        JOINTS_0=blob.add(joints4, "VEC4", component=UINT16 if big else UINT8, target=ARRAY_BUFFER),
        WEIGHTS_0=blob.add(weights4, "VEC4", target=ARRAY_BUFFER)),
        indices=blob.add(tris.reshape(-1), "SCALAR", component=UINT32 if len(vpos) > 65535 else UINT16,
                         target=ELEMENT_ARRAY_BUFFER))
    gl.meshes.append(g.Mesh(name="bones", primitives=[prim]))
    gl.nodes.append(g.Node(name="bones", mesh=0, skin=0))
    times = blob.add(np.arange(T, dtype=np.float64) / motion.fps, "SCALAR", minmax=True)
    quats = _to_quat_xyzw(np.asarray(motion.local_rot, dtype=np.float64))  # [T, J, 4]
    anim = g.Animation(name="motion", channels=[], samplers=[])
    for j in range(J):
        anim.samplers.append(g.AnimationSampler(input=times, output=blob.add(quats[:, j], "VEC4"),
                                                interpolation="LINEAR"))
        anim.channels.append(g.AnimationChannel(sampler=len(anim.samplers) - 1,
                                                target=g.AnimationChannelTarget(node=j, path="rotation")))
    anim.samplers.append(g.AnimationSampler(input=times, output=blob.add(root, "VEC3"), interpolation="LINEAR"))
    anim.channels.append(g.AnimationChannel(sampler=len(anim.samplers) - 1,
                                            target=g.AnimationChannelTarget(node=0, path="translation")))
    gl.animations.append(anim)
    try:
        meta = json.loads(json.dumps(motion.meta, default=str))
    except (TypeError, ValueError):
        meta = {}
    gl.scenes.append(g.Scene(name=sk.name or "motion", nodes=[0, J],
                             extras={"flowreel": {"fps": motion.fps, "skeleton_name": sk.name,
                                                  "roles": dict(sk.roles), "meta": meta}}))
    gl.buffers.append(g.Buffer(byteLength=len(blob.data)))
    gl.set_binary_blob(bytes(blob.data))
    atomic_write_bytes(path, b"".join(gl.save_to_bytes()))
    return {"units": "m", "nodes": J, "keys": T, "mesh_vertices": len(vpos)}


# ====================================================================== reader
def _load(path: Path) -> Any:
    import pygltflib as g

    size = path.stat().st_size
    if size > MAX_BYTES:
        raise InputError(f"is {size >> 20} MiB; glTF motion files are read up to {MAX_BYTES >> 20} MiB", path)
    head = path.read_bytes()[:12]
    if head[:4] != b"glTF" or len(head) < 12:
        raise InputError(f"is not a binary glTF (.glb) file (starts {head[:4]!r}); expected the magic b'glTF'", path)
    version, length = struct.unpack("<II", head[4:12])
    if version != 2 or length > size:
        raise InputError(f"glTF header says version {version}, length {length} (file {size} bytes); "
                         "expected version 2 and a length within the file", path)
    try:
        gl = g.GLTF2().load_binary(str(path))
    except Exception as exc:  # pygltflib raises assorted errors for broken files
        raise InputError(f"not a readable glTF binary ({type(exc).__name__}: {exc})", path) from None
    if len(gl.nodes) > MAX_NODES:
        raise InputError(f"has {len(gl.nodes)} nodes; at most {MAX_NODES} are read", path)
    return gl


def _accessor(gl: Any, blob: bytes, k: int, kind: str, path: Path) -> np.ndarray:
    """Accessor k as float64 [count, n], bounds checked against its bufferView and the blob."""
    if not 0 <= k < len(gl.accessors):
        raise InputError(f"accessor {k} does not exist ({len(gl.accessors)} accessors)", path)
    a = gl.accessors[k]
    if a.type != kind or a.componentType != FLOAT or a.bufferView is None or a.sparse is not None:
        raise InputError(f"accessor {k} is {a.type} of component type {a.componentType}; expected a dense float "
                         f"{kind}", path)
    v = gl.bufferViews[a.bufferView]
    n = COMPONENTS[kind]
    start = (v.byteOffset or 0) + (a.byteOffset or 0)
    stride = v.byteStride or 4 * n
    need = (a.count - 1) * stride + 4 * n if a.count else 0
    if a.count < 0 or stride < 4 * n or need > (v.byteLength - (a.byteOffset or 0)) or \
            (v.byteOffset or 0) + v.byteLength > len(blob):
        raise InputError(f"accessor {k} ({a.count} x {kind}) does not fit its buffer view", path)
    raw = np.frombuffer(blob, dtype=np.uint8, count=need, offset=start)
    if stride == 4 * n:
        out = raw.view("<f4").reshape(a.count, n)
    else:
        out = np.stack([raw[i * stride:i * stride + 4 * n].view("<f4") for i in range(a.count)])
    out = out.astype(np.float64)
    if not np.all(np.isfinite(out)):
        raise InputError(f"accessor {k} holds NaN or infinity", path)
    return out


def _joints(gl: Any, path: Path) -> list[int]:
    """Node indices of the skeleton in an order where parents come first."""
    parent = {c: p for p, nd in enumerate(gl.nodes) for c in (nd.children or [])}
    if gl.skins:
        cand = set(gl.skins[0].joints)
    else:
        scene = gl.scenes[gl.scene or 0] if gl.scenes else None
        cand = set()
        stack = list(scene.nodes if scene else [])
        while stack:
            k = stack.pop()
            if k in cand:
                raise InputError(f"node {k} is reached twice (a cycle)", path)
            cand.add(k)
            stack.extend(gl.nodes[k].children or [])
    roots = [k for k in cand if parent.get(k) not in cand]
    if len(roots) != 1:
        raise InputError(f"the skeleton has {len(roots)} root nodes {sorted(roots)[:6]}; expected one", path)
    ranked = sorted(cand)
    if ranked[0] == roots[0] and all(parent[k] < k for k in ranked[1:]):
        return ranked  # node order is already parents-first (files written here): keep it
    order, stack = [], [roots[0]]
    while stack:
        k = stack.pop(0)
        order.append(k)
        stack[:0] = [c for c in (gl.nodes[k].children or []) if c in cand]
        if len(order) > MAX_NODES:
            raise InputError("node hierarchy is cyclic or too large", path)
    return order


def read_gltf(path: Path, opt: ReadOptions | None = None) -> list[Member]:
    """A .glb skeleton animation -> one Member with a Motion (module docstring)."""
    from flowcore.motion.motion import Motion
    from flowcore.motion.skeleton import Skeleton, is_role
    from flowcore.motion.topology import reexpress
    from flowcore.motion.kinematics import fk_numpy, global_to_local_numpy

    gl = _load(path)
    blob = gl.binary_blob() or b""
    order = _joints(gl, path)
    idx = {k: i for i, k in enumerate(order)}
    J = len(order)
    names, parents, offsets, rest_rot = [], [], np.zeros((J, 3)), np.zeros((J, 3, 3))
    parent = {c: p for p, nd in enumerate(gl.nodes) for c in (nd.children or [])}
    for i, k in enumerate(order):
        nd = gl.nodes[k]
        if nd.matrix is not None and list(nd.matrix) != [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]:
            raise InputError(f"node {nd.name or k} has a matrix transform; expected translation/rotation", path)
        names.append(nd.name or f"node{k}")
        parents.append(-1 if i == 0 else idx[parent[k]])
        offsets[i] = np.asarray(nd.translation or [0, 0, 0], dtype=np.float64) * 100.0
        rest_rot[i] = _quat_xyzw_to_matrix(np.asarray(nd.rotation or [0, 0, 0, 1], dtype=np.float64))
    if not gl.animations:
        raise InputError("holds no animation; expected a skeleton animation", path)
    anim = gl.animations[0]
    rot: dict[int, np.ndarray] = {}
    trans = None
    times = None
    for ch in anim.channels:
        node = ch.target.node
        if node not in idx or ch.target.path not in ("rotation", "translation"):
            continue
        if not 0 <= ch.sampler < len(anim.samplers):
            raise InputError(f"animation channel names sampler {ch.sampler}, which does not exist", path)
        s = anim.samplers[ch.sampler]
        if s.interpolation not in ("LINEAR", "STEP", None):
            raise InputError(f"sampler interpolation {s.interpolation}; expected LINEAR (one key per frame)", path)
        t = _accessor(gl, blob, s.input, "SCALAR", path)[:, 0]
        if times is None:
            times = t
        elif t.shape != times.shape or np.abs(t - times).max() > 1e-4:
            raise InputError("animation channels have different key times; expected one key per frame for all", path)
        if ch.target.path == "rotation":
            rot[idx[node]] = _accessor(gl, blob, s.output, "VEC4", path)
        elif idx[node] == 0:
            trans = _accessor(gl, blob, s.output, "VEC3", path) * 100.0
    if times is None or len(times) < 1:
        raise InputError("the animation animates no joint of the skeleton", path)
    T = len(times)
    extras = (gl.scenes[gl.scene or 0].extras or {}).get("flowreel", {}) if gl.scenes else {}
    if T > 1:
        dt = np.diff(times)
        fps = 1.0 / float(dt.mean())
        if dt.min() <= 0 or (dt.max() - dt.min()) > 1e-3 * dt.mean():
            raise InputError(f"key times are not uniform (steps {dt.min():.4g} to {dt.max():.4g} s); expected one key "
                             "per frame", path)
    else:
        fps = float(extras.get("fps", 30.0))
    if isinstance(extras.get("fps"), (int, float)) and abs(float(extras["fps"]) - fps) < 1e-3 * fps:
        fps = float(extras["fps"])
    if opt is not None and opt.fps is not None:
        fps = float(opt.fps)
    local = np.broadcast_to(rest_rot, (T, J, 3, 3)).copy()
    for i, q in rot.items():
        if q.shape[0] != T:
            raise InputError(f"rotation keys of {names[i]}: {q.shape[0]} values for {T} key times", path)
        local[:, i] = _quat_xyzw_to_matrix(q)
    root = trans if trans is not None else np.broadcast_to(offsets[0], (T, 3)).copy()
    if root.shape != (T, 3):
        raise InputError(f"root translation keys: {root.shape[0]} values for {T} key times", path)
    # the file's rest pose becomes the identity (a no-op for files written here: rest rotations identity)
    G_rest, _ = fk_numpy(rest_rot[None], np.zeros((1, 3)), offsets, parents)
    G, _ = fk_numpy(local, root, offsets, parents)
    G2, off2 = reexpress(G, offsets, parents, G_rest[0])
    off2[0] = 0.0
    roles = {r: n for r, n in dict(extras.get("roles") or {}).items() if is_role(str(r)) and n in names}
    skel = Skeleton(tuple(names), tuple(parents), off2, roles, str(extras.get("skeleton_name") or path.stem))
    meta = dict(extras.get("meta") or {}) if isinstance(extras.get("meta"), dict) else {}
    meta.update({"source": str(path), "units": "m (converted to cm)", "up_axis": "y"})
    motion = Motion(skel, global_to_local_numpy(G2, parents), root, fps, meta)
    return [Member(motion=motion.with_contacts())]


def _sniff(pr: Probe) -> Guess | None:
    if pr.head[:4] == b"glTF":
        return Guess(1.0, "a binary glTF (magic glTF)")
    return None


register(Format("gltf", (".glb",), "glTF 2.0 binary: skeleton nodes + one animation, metres, Y up, any fps",
                read=read_gltf, write=write_gltf, sniff=_sniff))
