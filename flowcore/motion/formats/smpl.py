"""SMPL-family parameter files (.npz): AMASS SMPL+H, SMPL-X, SMPL -> a flowreel Motion on flowreel22.

Layouts (AMASS / smplx conventions, Z up, metres, axis-angle radians):
* SMPL+H (AMASS): `poses` [T, 156] = root 3 + 21 body joints x 3 + 30 hand joints x 3, `trans` [T, 3],
  `betas` [16] (or 10), `gender` ("male"/"female"/"neutral"), `mocap_framerate`;
* SMPL-X: `poses` [T, 165] (root, 21 body, jaw, 2 eyes, 30 hand joints) or split keys
  (`global_orient`/`root_orient`, `body_pose`/`pose_body`, `left_hand_pose`, `right_hand_pose` /
  `pose_hand`, `jaw_pose`, `leye_pose`, `reye_pose`, `transl`/`trans`, `expression`), `mocap_frame_rate`;
* SMPL: `poses` [T, 72] (root + 23 joints).

Why the body model is required: the skeleton (joint rest positions) of an SMPL body is the model's
J_regressor applied to its template shaped by `betas`; without the user's licensed model files there
are no bone lengths to put the rotations on (and none may be shipped). So without `body_model`
(--body-model DIR, job key `body_model`, or $FLOWREEL_BODY_MODELS) the reader refuses, naming the file it
needs and where it goes (AMASS layout DIR/smplh/male/model.npz, or smplx's DIR/smplx/SMPLX_NEUTRAL.npz).

Model files are read without unpickling code: `.npz` with allow_pickle=False (sizes checked from the
zip directory and each array header first); `.pkl` with a restricted unpickler that admits numpy
arrays and scipy sparse matrices only (chumpy-based originals are refused: convert them to .npz).
The arrays are handed to the real `smplx` package (`data_struct=`), which computes the joints in
float64; the Motion's own forward kinematics must reproduce them (`meta["smplx_check_mm"]`).

The Motion: the 22 body joints renamed onto flowreel22 (same tree; flowcore/motion/topologies/smpl22.yaml),
SMPL's zero pose taken as the T-pose (SMPL's rest is a T-pose: arms along +-X, palms down, facing +Z),
offsets in cm, Y up (world (x, y, z) -> (x, z, -y) for the Z-up files; `up: y` keeps the axes).
Hand, jaw and eye rotations are not on flowreel22 and are dropped from the Motion.
The body surface: `extra["body_mesh"]` = rest vertices [V, 3] cm in the skeleton's rest frame, faces
[F, 3], SMPL's skinning weights folded onto the 22 joints [V, 22] (fingers follow the wrist, face the
head): renderer.skinning.MeshBinding.from_weights draws it with the renderer's linear blend
skinning, i.e. SMPL's own LBS without the pose-corrective blend shapes.
"""

from __future__ import annotations

import contextlib
import io
import os
import pickle
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from flowcore.base.errors import InputError, InputWarning
from flowcore.motion.formats.arrays import MAX_BYTES, MAX_FRAMES, check_npz, npy_header_of
from flowcore.motion.formats.hml_math import SMPL22_NAMES, SMPL22_PARENTS
from flowcore.motion.formats.registry import Format, Guess, Member, Probe, ReadOptions, register

ENV = "FLOWREEL_BODY_MODELS"
#: poses width -> model type
POSE_WIDTH = {156: "smplh", 165: "smplx", 72: "smpl", 66: "smplh"}
MODEL_NAMES = {"smpl": "SMPL", "smplh": "SMPLH", "smplx": "SMPLX"}
#: Arrays a model file must hold (the published SMPL layout); hand / face arrays per model type.
MODEL_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f")
EXTRA_KEYS = {"smpl": (), "smplh": ("hands_componentsl", "hands_componentsr", "hands_meanl", "hands_meanr"),
              "smplx": ("hands_componentsl", "hands_componentsr", "hands_meanl", "hands_meanr", "lmk_faces_idx",
                        "lmk_bary_coords")}
MAX_MODEL_BYTES = 1 << 30  # a real SMPL-X model file is ~ 170 MB (.npz) / 250 MB (.pkl)
#: Frames per smplx forward call (bounds memory: 512 frames x 10475 vertices x 3 float64 = 129 MB).
CHUNK = 512
#: Z-up (AMASS) world -> flowreel's Y up: (x, y, z) -> (x, z, -y).
Z_TO_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


# ====================================================================== bounded .npz reading
def read_npz_arrays(path: Path, keys: tuple[str, ...], optional: tuple[str, ...] = (), max_bytes: int = MAX_BYTES,
                    text_keys: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """The arrays `keys` (+ those of `optional` present) of an .npz, never unpickling, each size
    checked from the zip directory (check_npz) and its .npy header before it is inflated.
    `text_keys` may be strings (gender); all others must be numeric."""
    path = Path(path)
    names = check_npz(path, max_bytes)
    members = {n[:-4] if n.endswith(".npy") else n: n for n in names}
    missing = [k for k in keys if k not in members]
    if missing:
        raise InputError(f"lacks keys {missing}; it has {sorted(members)[:20]}", path)
    out: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(path) as z:
        for k in keys + tuple(o for o in optional if o in members):
            info = z.getinfo(members[k])
            with z.open(info) as f:
                shape, dtype, fortran = npy_header_of(f, path)
                if dtype.hasobject:
                    if k in text_keys:
                        continue  # e.g. a pickled gender string: treated as absent, never unpickled
                    raise InputError(f"key {k!r} holds Python objects (shape {list(shape)}); expected a numeric "
                                     "array (files are read without unpickling)", path)
                if dtype.kind not in ("fiub" + ("US" if k in text_keys else "")):
                    raise InputError(f"key {k!r} has dtype {dtype}; expected a numeric array", path)
                need = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
                if need > info.file_size or need > max_bytes:
                    raise InputError(f"key {k!r} announces {list(shape)} {dtype} ({need} bytes) but its member "
                                     f"holds {info.file_size} bytes (limit {max_bytes})", path)
                data = f.read(need)
            if len(data) != need:
                raise InputError(f"key {k!r} is truncated ({len(data)} of {need} bytes)", path)
            out[k] = np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C").copy()
    return out


def _finite(arr: np.ndarray, key: str, path: Path) -> np.ndarray:
    a = np.asarray(arr, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise InputError(f"key {key!r} holds NaN or infinity; expected finite values", path)
    if a.size and np.abs(a).max() > 1e4:
        raise InputError(f"key {key!r} holds values up to {np.abs(a).max():.3g}; expected radians / metres", path)
    return a


# ====================================================================== the parameter file
def _sniff(pr: Probe) -> Guess | None:
    if pr.zip_names is None:
        return None
    names = {n[:-4] if n.endswith(".npy") else n for n in pr.zip_names}
    split = ({"global_orient", "body_pose"} <= names) or ({"root_orient", "pose_body"} <= names)
    if "poses" in names or split:
        if names & {"mocap_framerate", "mocap_frame_rate", "betas", "trans", "transl"}:
            return Guess(1.0, "an SMPL-family parameter file (poses / body_pose with betas, trans)")
        return Guess(0.6, "an .npz with SMPL-style pose keys")
    return None


def _text(arr: np.ndarray | None) -> str | None:
    if arr is None:
        return None
    v = arr.reshape(-1)[0] if arr.size else ""
    return (v.decode("latin-1") if isinstance(v, bytes) else str(v)).strip().lower() or None


def parse_params(path: Path, opt: ReadOptions) -> dict[str, Any]:
    """{"model": smpl|smplh|smplx, "pose" {part: [T, k] radians}, "trans" [T, 3] m, "betas" [B],
    "gender", "fps", "assumed"} from an SMPL-family .npz."""
    opt_keys = ("poses", "trans", "transl", "betas", "gender", "mocap_framerate", "mocap_frame_rate", "global_orient",
                "root_orient", "body_pose", "pose_body", "left_hand_pose", "right_hand_pose", "pose_hand", "jaw_pose",
                "pose_jaw", "leye_pose", "reye_pose", "pose_eye", "expression", "surface_model_type", "fps")
    a = read_npz_arrays(path, (), opt_keys, text_keys=("gender", "surface_model_type"))
    assumed: dict[str, Any] = {}
    pick = lambda *ks: next((a[k] for k in ks if k in a), None)  # noqa: E731
    if "poses" in a:
        poses = _finite(a["poses"], "poses", path)
        if poses.ndim != 2 or poses.shape[1] not in POSE_WIDTH:
            raise InputError(f"key 'poses' has shape {list(poses.shape)}; expected [T, 156] (SMPL+H), [T, 165] "
                             "(SMPL-X), [T, 72] (SMPL) or [T, 66] (body only)", path)
        width = poses.shape[1]
        model = POSE_WIDTH[width]
        pose = {"global_orient": poses[:, :3], "body_pose": poses[:, 3:66]}
        if width == 156:
            pose.update(left_hand_pose=poses[:, 66:111], right_hand_pose=poses[:, 111:156])
        elif width == 165:
            pose.update(jaw_pose=poses[:, 66:69], leye_pose=poses[:, 69:72], reye_pose=poses[:, 72:75],
                        left_hand_pose=poses[:, 75:120], right_hand_pose=poses[:, 120:165])
        elif width == 72:
            pose["body_pose"] = poses[:, 3:72]
    else:
        go, bp = pick("global_orient", "root_orient"), pick("body_pose", "pose_body")
        if go is None or bp is None:
            raise InputError(f"has none of poses / global_orient+body_pose / root_orient+pose_body; keys: "
                             f"{sorted(a)}", path)
        model = "smplx"
        pose = {"global_orient": _finite(go, "global_orient", path).reshape(len(go), -1),
                "body_pose": _finite(bp, "body_pose", path).reshape(len(bp), -1)}
        for key, alts in (("jaw_pose", ("jaw_pose", "pose_jaw")), ("left_hand_pose", ("left_hand_pose",)),
                          ("right_hand_pose", ("right_hand_pose",))):
            v = pick(*alts)
            if v is not None:
                pose[key] = _finite(v, key, path).reshape(len(v), -1)
        if "pose_hand" in a:
            ph = _finite(a["pose_hand"], "pose_hand", path).reshape(len(a["pose_hand"]), -1)
            pose.update(left_hand_pose=ph[:, :45], right_hand_pose=ph[:, 45:90])
        if "pose_eye" in a:
            pe = _finite(a["pose_eye"], "pose_eye", path).reshape(len(a["pose_eye"]), -1)
            pose.update(leye_pose=pe[:, :3], reye_pose=pe[:, 3:6])
        for key in ("leye_pose", "reye_pose"):
            if key in a:
                pose[key] = _finite(a[key], key, path).reshape(len(a[key]), -1)
    smt = _text(a.get("surface_model_type"))
    if smt in MODEL_NAMES and "poses" not in a:
        model = smt
    T = len(pose["global_orient"])
    if not 1 <= T <= MAX_FRAMES:
        raise InputError(f"holds {T} frames; expected 1 to {MAX_FRAMES}", path)
    expect = {"global_orient": 3, "body_pose": 69 if model == "smpl" else 63, "jaw_pose": 3, "leye_pose": 3,
              "reye_pose": 3, "left_hand_pose": 45, "right_hand_pose": 45}
    for k, v in pose.items():
        if v.shape != (T, expect[k]):
            raise InputError(f"key {k!r} has shape {list(v.shape)}; expected [{T}, {expect[k]}] (axis-angle, "
                             "not PCA hand components)", path)
    tr = pick("trans", "transl")
    if tr is None:
        trans = np.zeros((T, 3))
        assumed["trans"] = "none in the file: the root stays at the origin"
    else:
        trans = _finite(tr, "trans", path).reshape(-1, 3) if tr.size else np.zeros((0, 3))
        if trans.shape != (T, 3):
            raise InputError(f"key 'trans' has shape {list(tr.shape)}; expected [{T}, 3] metres", path)
    betas = _finite(a["betas"], "betas", path).reshape(-1) if "betas" in a else np.zeros(10)
    if betas.size > 400:
        raise InputError(f"key 'betas' has {betas.size} values; expected at most 400", path)
    if "betas" not in a:
        assumed["betas"] = "none in the file: the model's mean shape"
    gender = _text(a.get("gender")) or "neutral"
    if gender not in ("male", "female", "neutral"):
        raise InputError(f"key 'gender' is {gender!r}; expected male, female or neutral", path)
    rate = pick("mocap_framerate", "mocap_frame_rate", "fps")
    if opt.fps is not None:
        fps = float(opt.fps)
    elif rate is not None:
        fps = float(np.asarray(rate, dtype=np.float64).reshape(-1)[0])
    else:
        fps = 30.0
        assumed["fps"] = "no mocap_framerate in the file: 30 fps assumed (pass --fps)"
    if not (np.isfinite(fps) and 1.0 <= fps <= 1000.0):
        raise InputError(f"frame rate {fps:g}; expected 1 to 1000 fps", path)
    return {"model": model, "pose": pose, "trans": trans, "betas": betas, "gender": gender, "fps": fps,
            "assumed": assumed, "expression": a.get("expression")}


# ====================================================================== body model files
class _SafeUnpickler(pickle.Unpickler):
    """Admits numpy arrays / dtypes / scalars and scipy sparse matrices: nothing that runs code."""

    ALLOWED = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
               ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "scalar"),
               ("numpy._core.multiarray", "scalar"), ("scipy.sparse.csc", "csc_matrix"),
               ("scipy.sparse._csc", "csc_matrix"), ("scipy.sparse.csr", "csr_matrix"),
               ("scipy.sparse._csr", "csr_matrix")}

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in self.ALLOWED:
            return super().find_class(module, name)
        hint = " (a chumpy-based original: convert it to .npz, e.g. with smplx's tools/clean_ch.py)" \
            if module.startswith("chumpy") else ""
        raise pickle.UnpicklingError(f"refused to load {module}.{name}{hint}")


def load_model_arrays(path: Path, model: str) -> dict[str, np.ndarray]:
    """The published model arrays of an SMPL / SMPL+H / SMPL-X model file (.npz or .pkl), safely."""
    keys = MODEL_KEYS + EXTRA_KEYS[model]
    if path.suffix.lower() == ".npz":
        arrs = read_npz_arrays(path, MODEL_KEYS, EXTRA_KEYS[model], max_bytes=MAX_MODEL_BYTES)
    elif path.suffix.lower() == ".pkl":
        if path.stat().st_size > MAX_MODEL_BYTES:
            raise InputError(f"body model file is {path.stat().st_size >> 20} MiB; expected under "
                             f"{MAX_MODEL_BYTES >> 20} MiB", path)
        try:
            with open(path, "rb") as f:
                data = _SafeUnpickler(f, encoding="latin1").load()
        except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError) as exc:
            raise InputError(f"not a readable body model pickle ({exc})", path) from None
        if not isinstance(data, dict):
            raise InputError("body model pickle does not hold a dict of arrays", path)
        arrs = {}
        for k in keys:
            if k in data:
                v = data[k]
                arrs[k] = np.asarray(v.toarray() if hasattr(v, "toarray") else v)
    else:
        raise InputError("body model file must be .npz or .pkl", path)
    missing = [k for k in keys if k not in arrs]
    if missing:
        raise InputError(f"is not a {MODEL_NAMES[model]} model file: lacks {missing}", path)
    if hasattr(arrs["J_regressor"], "toarray"):
        arrs["J_regressor"] = arrs["J_regressor"].toarray()
    V = arrs["v_template"].shape[0]
    if arrs["v_template"].shape != (V, 3) or arrs["weights"].shape[0] != V or arrs["J_regressor"].shape[1] != V:
        raise InputError(f"inconsistent model arrays: v_template {arrs['v_template'].shape}, weights "
                         f"{arrs['weights'].shape}, J_regressor {arrs['J_regressor'].shape}", path)
    parents = arrs["kintree_table"][0][:22].astype(np.int64).copy()
    parents[0] = -1
    if tuple(parents) != SMPL22_PARENTS:
        raise InputError(f"kintree_table's first 22 parents {parents.tolist()} are not SMPL's body tree", path)
    return arrs


def model_candidates(root: Path, model: str, gender: str) -> list[Path]:
    """Where a model file may lie under a body-model folder (AMASS's and smplx's layouts)."""
    up, g, G = MODEL_NAMES[model], gender, gender.upper()
    rel = [f"{model}/{g}/model.npz", f"{model}/{up}_{G}.npz", f"{up}_{G}.npz", f"{g}/model.npz",
           f"{model}/{up}_{G}.pkl", f"{up}_{G}.pkl"]
    if model == "smpl":
        rel += [f"smpl/basicModel_{g}_lbs_10_207_0_v1.0.0.pkl", f"basicModel_{g}_lbs_10_207_0_v1.0.0.pkl"]
    return [root / r for r in rel]


def find_model(body_model: str | None, model: str, gender: str, path: Path) -> tuple[Path, str]:
    """(model file, gender used). Falls back to the neutral model (InputWarning) when the file's
    gender has none; InputError naming the option and the expected file otherwise."""
    given = body_model or os.environ.get(ENV)
    want = f"{model}/{gender}/model.npz (AMASS layout) or {model}/{MODEL_NAMES[model]}_{gender.upper()}.npz"
    if not given:
        raise InputError(f"is an {MODEL_NAMES[model]} parameter file: its joints and body surface need the user's "
                         f"licensed {MODEL_NAMES[model]} body model ({gender}), which flowreel never ships; pass "
                         f"--body-model DIR (job key body_model, or set {ENV}) with DIR/{want}", path)
    root = Path(given)
    if root.is_file():
        return root, gender
    if not root.is_dir():
        raise InputError(f"body model folder not found (needed for {path.name}: DIR/{want})", root)
    for g in (gender, "neutral") if gender != "neutral" else ("neutral",):
        for c in model_candidates(root, model, g):
            if c.is_file():
                if g != gender:
                    warnings.warn(InputWarning(f"{path}: no {gender} {MODEL_NAMES[model]} model under {root}; "
                                               f"used the neutral one ({c}): bone lengths differ"), stacklevel=4)
                return c, g
    raise InputError(f"holds no {MODEL_NAMES[model]} {gender} body model (needed for {path.name}); expected "
                     f"{root}/{want}", root)


# ====================================================================== smplx
def smplx_model(arrays: dict[str, np.ndarray], model: str, model_path: Path, n_betas: int, dtype: Any = None) -> Any:
    """The real smplx body model built from safely read arrays (no file access by smplx)."""
    import smplx
    import torch
    from smplx.utils import Struct

    dtype = dtype or torch.float64
    kw: dict[str, Any] = dict(model_path=str(model_path), data_struct=Struct(**arrays), num_betas=n_betas,
                              dtype=dtype, batch_size=1)
    cls = {"smpl": smplx.SMPL, "smplh": smplx.SMPLH, "smplx": smplx.SMPLX}[model]
    if model in ("smplh", "smplx"):
        kw.update(use_pca=False, flat_hand_mean=True)
    if model == "smplx":
        kw.update(use_face_contour=False, num_expression_coeffs=10)
    with contextlib.redirect_stdout(io.StringIO()):  # smplx prints a note for 10-component models
        bm = cls(**kw)
    if model != "smplx" and bm.num_betas < n_betas:
        # smplx keeps 10 components of a model with fewer than 300 (AMASS's SMPL+H models have 16, and
        # AMASS's own BodyModel uses all 16): give it the file's components so betas 11-16 count too
        from smplx.utils import to_np, to_tensor

        bm.register_buffer("shapedirs", to_tensor(to_np(arrays["shapedirs"][:, :, :n_betas]), dtype=dtype))
        bm._num_betas = n_betas
    return bm


def max_betas(arrays: dict[str, np.ndarray], model: str) -> int:
    """Shape components used: all of the model's (SMPL/SMPL+H, up to 300); SMPL-X: 10 of a 20-column
    model (10 shape + 10 expression), else 300, as smplx splits them."""
    n = arrays["shapedirs"].shape[-1]
    if model == "smplx":
        return 300 if n >= 400 else 10
    return min(n, 300)


def run_smplx(bm: Any, params: dict[str, Any], n_betas: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(joints [T, 22, 3] m, rest joints [22, 3] m, rest vertices [V, 3] m), model frame, float64."""
    import torch

    T = len(params["pose"]["global_orient"])
    betas = torch.tensor(params["betas"][:n_betas], dtype=torch.float64)[None]
    if betas.shape[1] < n_betas:
        betas = torch.cat([betas, torch.zeros(1, n_betas - betas.shape[1], dtype=torch.float64)], 1)
    parts = ["global_orient", "body_pose"] + {"smpl": [], "smplh": ["left_hand_pose", "right_hand_pose"],
                                              "smplx": ["left_hand_pose", "right_hand_pose", "jaw_pose", "leye_pose",
                                                        "reye_pose"]}[params["model"]]
    width = {"global_orient": 3, "body_pose": 69 if params["model"] == "smpl" else 63}

    def call(s: slice) -> Any:
        n = len(range(*s.indices(T)))
        kw = {}
        for p in parts:
            v = params["pose"].get(p)
            k = width.get(p, 45 if "hand" in p else 3)
            kw[p] = torch.tensor(np.zeros((n, k)) if v is None else v[s], dtype=torch.float64)
        if params["model"] == "smplx":
            kw["expression"] = torch.zeros(n, 10, dtype=torch.float64)
        with torch.no_grad():
            return bm(betas=betas.expand(n, -1), transl=torch.tensor(params["trans"][s], dtype=torch.float64), **kw)

    from smplx.lbs import blend_shapes, vertices2joints

    # the rest shape as smplx's lbs() computes it (its zero-pose forward would turn it by batch_rodrigues'
    # 1e-8 rad epsilon): v_shaped = template + shape blend shapes, joints regressed from it
    with torch.no_grad():
        v_shaped = bm.v_template[None] + blend_shapes(betas, bm.shapedirs[:, :, :n_betas])
        rest_j = vertices2joints(bm.J_regressor, v_shaped)[0, :22].numpy()
    joints = np.concatenate([call(slice(a, min(T, a + CHUNK))).joints[:, :22].numpy()
                             for a in range(0, T, CHUNK)])
    return joints, rest_j, v_shaped[0].numpy()


def _fold_weights(weights: np.ndarray, kintree: np.ndarray) -> np.ndarray:
    """[V, J] model weights -> [V, 22]: each joint beyond the body (fingers, jaw, eyes) adds its weight to
    its nearest body ancestor."""
    parents = kintree[0].astype(np.int64)
    out = weights[:, :22].astype(np.float64).copy()
    for j in range(22, weights.shape[1]):
        a = j
        while a >= 22:
            a = int(parents[a])
        out[:, a] += weights[:, j]
    return out


# ====================================================================== reader
def _rodrigues(aa: np.ndarray) -> np.ndarray:
    """[..., 3] axis-angle -> [..., 3, 3] (float64)."""
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    k = aa / np.maximum(theta, 1e-300)
    K = np.zeros(aa.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    s, c = np.sin(theta)[..., None], np.cos(theta)[..., None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def read_smpl(path: Path, opt: ReadOptions) -> list[Member]:
    from flowcore.motion.motion import Motion
    from flowcore.motion.topology import load_map, load_topology

    params = parse_params(path, opt)
    model = params["model"]
    mfile, gender = find_model(opt.body_model, model, params["gender"], path)
    arrays = load_model_arrays(mfile, model)
    nb = min(max(1, params["betas"].size), max_betas(arrays, model))
    bm = smplx_model(arrays, model, mfile, nb)
    joints, rest_j, rest_v = run_smplx(bm, params, nb)
    T = joints.shape[0]
    up = (opt.up or "auto").lower()
    if up not in ("auto", "y", "z"):
        raise InputError(f"up must be auto, y or z, got {opt.up!r}", path)
    W = np.eye(3) if up == "y" else Z_TO_Y
    scale = 100.0 * (1.0 if opt.scale is None else float(opt.scale))
    # local rotations of the 22 body joints (SMPL order), the world turn on the root
    aa = np.concatenate([params["pose"]["global_orient"], params["pose"]["body_pose"][:, :63]], axis=1)
    local = _rodrigues(aa.reshape(T, 22, 3))
    local[:, 0] = W @ local[:, 0]
    root = (rest_j[0] + params["trans"]) @ W.T * scale
    offsets = np.zeros((22, 3))
    for j, p in enumerate(SMPL22_PARENTS):
        if p >= 0:
            offsets[j] = (rest_j[j] - rest_j[p]) * scale
    # onto flowreel22 (same tree, other names and order)
    topo = load_topology("flowreel22")
    rename = load_map("smpl22").rename
    order = [SMPL22_NAMES.index(next(s for s, c in rename.items() if c == n)) for n in topo.joint_names]
    skel = topo.skeleton(offsets[order], f"{model}_{gender}")
    motion = Motion(skel, local[:, order], root, params["fps"], {})
    # smplx's posed joints vs flowreel's FK: batch_rodrigues' 1e-8 rad epsilon makes ~1e-4 mm
    check = float(np.abs(motion.positions() - (joints @ W.T * scale)[:, order]).max()) * 10.0  # mm
    if check > 1.0:
        raise InputError(f"smplx's joints and flowreel's forward kinematics differ by {check:.2f} mm; the model file "
                         f"{mfile} does not follow the SMPL layout", path)
    weights = _fold_weights(arrays["weights"], arrays["kintree_table"])[:, order]
    mesh = {"vertices": (rest_v - rest_j[0]) * scale, "faces": np.asarray(arrays["f"], dtype=np.int64),
            "weights": weights.astype(np.float32)}
    meta = {"body_model": {"type": model, "gender": gender, "file": str(mfile), "betas": int(nb)},
            "smplx_check_mm": check, "tpose": "SMPL zero pose (the model's rest T-pose)",
            "up_axis": {"file": "z" if up != "y" else "y", "converted": up != "y"},
            "assumed": {"fps": params["fps"], **params["assumed"]},
            "dropped": "hand, jaw and eye rotations (not on flowreel22)" if model != "smpl" else "hand joints"}
    return [Member(motion=motion.with_contacts(), meta=meta, extra={"body_mesh": mesh})]


register(Format("smpl", (".npz",), "SMPL / SMPL+H / SMPL-X parameters (AMASS): poses [T, 72|156|165], trans m, "
                "betas, Z up; needs --body-model DIR", read=read_smpl, sniff=_sniff))
