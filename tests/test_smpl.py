"""SMPL-family parameter files (flowcore.motion.formats.smpl) through the real `smplx` package, with a
body-model file generated here in the published SMPL+H layout (random but correctly shaped, seeded,
test-only: the licensed model files are never needed). Joints are checked against an independent
forward-kinematics computation from the same arrays, the body mesh against smplx's own vertices."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from flowcore.base.errors import InputError
from flowcore.motion.formats import ReadOptions, read_motion
from flowcore.motion.formats.hml_math import SMPL22_NAMES, SMPL22_PARENTS
from flowcore.motion.topology import load_map

V = 6890  # SMPL / SMPL+H vertex count (smplx selects extra joints from vertex ids up to 6787)
EPS32 = float(np.finfo(np.float32).eps)
Z_TO_Y = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])

# a T-pose (metres, Y up, facing +Z, left = +X) for SMPL's 22 body joints
BODY = np.array([[0, 0, 0], [.06, -.09, 0], [-.06, -.09, 0], [0, .11, -.02], [.10, -.47, 0], [-.10, -.47, 0],
                 [0, .24, 0], [.09, -.87, -.04], [-.09, -.87, -.04], [0, .29, .02], [.12, -.93, .10],
                 [-.12, -.93, .10], [0, .51, -.01], [.08, .42, 0], [-.08, .42, 0], [0, .60, .04], [.18, .45, -.01],
                 [-.18, .45, -.01], [.43, .43, -.03], [-.43, .43, -.03], [.69, .43, -.02], [-.69, .43, -.02]])


def _smplh_tree() -> tuple[np.ndarray, np.ndarray]:
    """(parents [52], rest joints [52, 3]) of SMPL+H: 22 body joints, then 15 joints per hand (five
    fingers of three joints each, left hand from joint 20, right from 21)."""
    parents = list(SMPL22_PARENTS)
    pos = [p for p in BODY]
    for wrist, sign in ((20, 1.0), (21, -1.0)):
        for f in range(5):
            prev = wrist
            for k in range(3):
                parents.append(prev)
                pos.append(BODY[wrist] + np.array([sign * (0.03 + 0.025 * k), 0.0, 0.02 * (f - 2)]))
                prev = len(parents) - 1
    return np.array(parents), np.array(pos)


def make_smplh_model(path: Path, seed: int = 0, pose_blend: bool = True) -> dict[str, np.ndarray]:
    """An SMPL+H model file in the published .npz layout (v_template, shapedirs, posedirs, J_regressor,
    weights, kintree_table, f, hand PCA arrays): each vertex belongs to one joint (near it), the
    regressor averages a joint's own vertices, weights split between a vertex's joint and its parent."""
    rng = np.random.default_rng(seed)
    parents, joints = _smplh_tree()
    J = len(parents)
    owner = np.arange(V) % J
    v_template = joints[owner] + 0.02 * rng.standard_normal((V, 3))
    J_regressor = np.zeros((J, V))
    for j in range(J):
        J_regressor[j, owner == j] = 1.0 / np.count_nonzero(owner == j)
    weights = np.zeros((V, J))
    weights[np.arange(V), owner] = 0.7
    par = np.maximum(parents[owner], 0)
    np.add.at(weights, (np.arange(V), par), 0.3)
    kintree = np.stack([np.where(parents < 0, 2 ** 32 - 1, parents), np.arange(J)]).astype(np.uint32)
    f = np.stack([np.arange(V), (np.arange(V) + J) % V, (np.arange(V) + 2 * J) % V], axis=1).astype(np.uint32)
    arrays = {
        "v_template": v_template, "shapedirs": 0.01 * rng.standard_normal((V, 3, 16)),
        "posedirs": (0.002 if pose_blend else 0.0) * rng.standard_normal((V, 3, 9 * (J - 1))),
        "J_regressor": J_regressor, "weights": weights, "kintree_table": kintree, "f": f,
        "hands_componentsl": np.eye(45), "hands_componentsr": np.eye(45),
        "hands_meanl": 0.1 * rng.standard_normal(45), "hands_meanr": 0.1 * rng.standard_normal(45)}
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    return arrays


def make_amass(path: Path, T: int = 12, seed: int = 1, hands: bool = True) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = 0.3 * rng.standard_normal((T, 156))
    poses[:, :3] = [np.pi / 2, 0.0, 0.0]  # AMASS: the Y-up model stood up in a Z-up world
    poses[:, :3] += 0.2 * rng.standard_normal((T, 3))
    if not hands:
        poses[:, 66:] = 0.0
    d = {"poses": poses, "trans": np.cumsum(0.01 * rng.standard_normal((T, 3)), axis=0) + [0, 0, 0.9],
         "betas": 0.5 * rng.standard_normal(16), "gender": np.array("male"), "mocap_framerate": np.array(120.0)}
    np.savez(path, **d)
    return d


def independent_fk(model: dict[str, np.ndarray], params: dict[str, np.ndarray]) -> np.ndarray:
    """[T, 22, 3] metres, Z up: SMPL's forward kinematics written out from the arrays (no smplx). The
    model arrays are rounded to float32 first, as smplx stores them (smplx.utils.to_np), so that the
    float64 computations can be compared at float64 rounding."""
    from scipy.spatial.transform import Rotation

    f32 = lambda k: model[k].astype(np.float32).astype(np.float64)  # noqa: E731
    v_shaped = f32("v_template") + f32("shapedirs") @ params["betas"]
    Jr = f32("J_regressor") @ v_shaped
    T = len(params["poses"])
    R = Rotation.from_rotvec(params["poses"][:, :66].reshape(-1, 3)).as_matrix().reshape(T, 22, 3, 3)
    G = np.zeros((T, 22, 3, 3))
    p = np.zeros((T, 22, 3))
    G[:, 0], p[:, 0] = R[:, 0], Jr[0] + params["trans"]
    for j in range(1, 22):
        q = SMPL22_PARENTS[j]
        G[:, j] = G[:, q] @ R[:, j]
        p[:, j] = p[:, q] + np.einsum("tab,b->ta", G[:, q], Jr[j] - Jr[q])
    return p


def _smpl_order(motion) -> np.ndarray:
    rename = load_map("smpl22").rename
    return np.array([motion.skeleton.index(rename[n]) for n in SMPL22_NAMES])


@pytest.fixture(scope="module")
def body_dir(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("body_models")
    arrays = make_smplh_model(root / "smplh" / "male" / "model.npz")
    return root, arrays


def test_smplh_joints_equal_independent_fk(body_dir, tmp_path: Path) -> None:
    root, model = body_dir
    clip = tmp_path / "walk_poses.npz"
    params = make_amass(clip)
    got = read_motion(clip, options=ReadOptions(body_model=str(root)))
    assert got.format == "smpl"
    m = got.motion
    assert m.fps == 120.0 and m.n_frames == 12 and m.skeleton.num_joints == 22
    ref_m = independent_fk(model, params)  # metres, Z up
    ref = ref_m @ Z_TO_Y.T * 100.0
    pos = m.positions()[:, _smpl_order(m)]
    # smplx and flowreel both run in float64 here: rounding only
    tol64 = 64 * np.finfo(np.float64).eps * np.abs(ref).max() * 22
    np.testing.assert_allclose(pos, ref, rtol=0, atol=tol64)
    # smplx's own posed joints: its batch_rodrigues adds 1e-8 to each rotation vector (<= 1.8e-8 rad per
    # joint), over a chain of <= 8 joints and levers <= 2 m: < 8 * 1.8e-8 * 2000 mm = 3e-4 mm
    assert m.meta["smplx_check_mm"] < 3e-4
    assert m.meta["body_model"]["type"] == "smplh" and m.meta["body_model"]["gender"] == "male"
    # the real smplx package in its default float32 agrees within float32 rounding of a 7-joint chain
    import smplx  # noqa: F401
    import torch

    from flowcore.motion.formats.smpl import load_model_arrays, smplx_model

    arrays = load_model_arrays(root / "smplh" / "male" / "model.npz", "smplh")
    bm = smplx_model(arrays, "smplh", root, 16, dtype=torch.float32)
    t32 = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    out = bm(betas=t32(params["betas"][None]).expand(12, -1), global_orient=t32(params["poses"][:, :3]),
             body_pose=t32(params["poses"][:, 3:66]), left_hand_pose=t32(params["poses"][:, 66:111]),
             right_hand_pose=t32(params["poses"][:, 111:]), transl=t32(params["trans"]))
    j32 = out.joints[:, :22].detach().numpy().astype(np.float64)
    tol32 = 8 * 8 * EPS32 * np.abs(ref_m).max()  # 8 products along the longest chain, a few eps each
    np.testing.assert_allclose(j32, ref_m, rtol=0, atol=tol32)


def test_body_mesh_matches_smplx_vertices(tmp_path: Path) -> None:
    """The renderer's skinning of the SMPL mesh (MeshBinding.from_weights + pose_vertices, the CPU
    reference of the GPU path) reproduces smplx's vertices; pose-corrective blend shapes are zero in this
    model (the renderer does not apply them) and the hands rest (fingers follow the wrist)."""
    import torch

    from flowcore.motion.formats.smpl import load_model_arrays, smplx_model
    from renderer.skinning import MeshBinding

    root = tmp_path / "models"
    make_smplh_model(root / "smplh" / "male" / "model.npz", seed=3, pose_blend=False)
    clip = tmp_path / "clip.npz"
    params = make_amass(clip, T=4, hands=False)
    got = read_motion(clip, options=ReadOptions(body_model=str(root)))
    mesh = got.extra["body_mesh"]
    m = got.motion
    binding = MeshBinding.from_weights(mesh["vertices"], mesh["faces"], mesh["weights"], m.skeleton.rest_positions(),
                                       m.skeleton.parents)
    G, P = m.forward()
    arrays = load_model_arrays(root / "smplh" / "male" / "model.npz", "smplh")
    bm = smplx_model(arrays, "smplh", root, 16)
    t = lambda a: torch.tensor(a, dtype=torch.float64)  # noqa: E731
    with torch.no_grad():
        out = bm(betas=t(params["betas"][None]).expand(4, -1), global_orient=t(params["poses"][:, :3]),
                 body_pose=t(params["poses"][:, 3:66]), left_hand_pose=t(np.zeros((4, 45))),
                 right_hand_pose=t(np.zeros((4, 45))), transl=t(params["trans"]))
    ref = out.vertices.numpy() @ Z_TO_Y.T * 100.0
    for k in range(4):
        posed = binding.pose_vertices(P[k], G[k])
        # bone matrices are float32 (the GPU's): rounding of |x| ~ 200 cm, a few operations
        np.testing.assert_allclose(posed, ref[k], atol=16 * EPS32 * np.abs(ref[k]).max())


def test_without_body_model_the_error_names_the_option_and_file(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv("FLOWREEL_BODY_MODELS", raising=False)
    clip = tmp_path / "clip.npz"
    make_amass(clip, T=3)
    with pytest.raises(InputError, match=r"clip\.npz: is an SMPLH parameter file.*--body-model DIR.*"
                                         r"FLOWREEL_BODY_MODELS.*DIR/smplh/male/model\.npz"):
        read_motion(clip)
    empty = tmp_path / "empty_models"
    empty.mkdir()
    with pytest.raises(InputError, match=r"empty_models: holds no SMPLH male body model.*smplh/male/model\.npz"):
        read_motion(clip, options=ReadOptions(body_model=str(empty)))


def test_hostile_parameter_and_model_files(body_dir, tmp_path: Path) -> None:
    root, _ = body_dir
    opt = ReadOptions(body_model=str(root))
    bad = tmp_path / "bad.npz"
    np.savez(bad, poses=np.zeros((5, 100)), trans=np.zeros((5, 3)), mocap_framerate=30.0)
    with pytest.raises(InputError, match=r"bad\.npz: key 'poses' has shape \[5, 100\]; expected \[T, 156\]"):
        read_motion(bad, options=opt)
    nan = tmp_path / "nan.npz"
    p = np.zeros((5, 156))
    p[2, 7] = np.nan
    np.savez(nan, poses=p, trans=np.zeros((5, 3)), mocap_framerate=30.0)
    with pytest.raises(InputError, match=r"nan\.npz: key 'poses' holds NaN"):
        read_motion(nan, options=opt)
    obj = tmp_path / "obj.npz"
    np.savez(obj, poses=np.array([{"a": 1}], dtype=object), trans=np.zeros((1, 3)), mocap_framerate=30.0)
    with pytest.raises(InputError, match=r"obj\.npz: key 'poses' holds Python objects"):
        read_motion(obj, options=opt)
    short = tmp_path / "short.npz"
    np.savez(short, poses=np.zeros((5, 156)), trans=np.zeros((4, 3)), mocap_framerate=30.0)
    with pytest.raises(InputError, match=r"key 'trans' has shape \[4, 3\]; expected \[5, 3\]"):
        read_motion(short, options=opt)
    # a model pickle that would run code is refused before anything runs
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (Path.touch, (marker,))

    evil = tmp_path / "evil_models" / "SMPLH_MALE.pkl"
    evil.parent.mkdir()
    evil.write_bytes(pickle.dumps({"v_template": Payload()}))
    clip = tmp_path / "clip.npz"
    make_amass(clip, T=3)
    with pytest.raises(InputError, match=r"SMPLH_MALE\.pkl: not a readable body model pickle \(refused to load"):
        read_motion(clip, options=ReadOptions(body_model=str(evil.parent)))
    assert not marker.exists()
