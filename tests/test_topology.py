"""Topology maps on the real shared rigs: pruning accuracy (issue acceptance), T-poses, insertion,
rig detection, user map files and their errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from flowcore.motion.bvh import read_bvh, write_bvh
from flowcore.base.errors import InputError
from flowcore.motion.rotations import matrix_to_axis_angle, matrix_to_quat
from flowcore.motion.topology import (
    apply_topology,
    canonical_direction,
    character_skeleton,
    detect_rig,
    load_map,
    load_topology,
    measure_pruning_error,
    prune,
    reference_pose_from_frame,
    source_rig,
)
from flowcore.motion.map_choice import resolve_map

torch.set_num_threads(1)

#: A few motions per character, chosen for large root/limb motion (falls, getting up, dances, runs).
MIXAMO_MOTIONS = ("Running", "Zombie Stand Up", "Jazz Dancing", "Standing React Death Forward", "Troca 1")


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return float(np.degrees(np.arccos(np.clip(a @ b, -1, 1))))


def _rot_angle_deg(m: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((np.trace(m, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


# ---------------------------------------------------------------------------------------- files
def test_builtin_files_load() -> None:
    topo = load_topology("flowreel22")
    assert len(topo.joint_names) == 22 and topo.default_offsets is not None
    bandai, mixamo = load_map("bandai"), load_map("mixamo")
    assert bandai.topology == mixamo.topology == "flowreel22"
    assert [i.name for i in bandai.insert] == ["Spine1"] and bandai.drop_static_root == "joint_Root"
    assert mixamo.canonical_name("newVegas:LeftHand") == "LeftHand"
    assert mixamo.canonical_name("mixamorig:Spine1") == "Spine1"
    assert mixamo.canonical_name("mixamorig_Head") == "Head"
    assert bandai.canonical_name("Chest") == "Spine2"


def test_bad_map_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("topology: flowreel22\nrename: [1, 2\n")
    with pytest.raises(InputError, match=r"bad\.yaml:\d+: invalid YAML"):
        load_map(bad)
    bad.write_text("topology: flowreel22\nrenames: {}\n")
    with pytest.raises(InputError, match="unknown keys.*renames"):
        load_map(bad)
    bad.write_text("topology: flowreel22\nrename: {Chest: Torso}\n")
    with pytest.raises(InputError, match="Torso"):
        load_map(bad)
    bad.write_text("topology: flowreel22\ntpose: {source: guess}\n")
    with pytest.raises(InputError, match="tpose.source"):
        load_map(bad)
    with pytest.raises(InputError, match="unknown topology map 'nosuchrig'"):
        load_map("nosuchrig")
    with pytest.raises(InputError, match="not found"):
        load_map(tmp_path / "missing.yaml")


# ---------------------------------------------------------------------------------------- Mixamo
def test_detect_rigs(data_root: Path, bandai_files: list[Path]) -> None:
    assert detect_rig(read_bvh(bandai_files[0])) == "bandai"
    assert detect_rig(read_bvh(data_root / "mixamo" / "BigVegas" / "Running.bvh.gz")) == "mixamo"  # newVegas:
    assert detect_rig(read_bvh(data_root / "mixamo" / "Goblin_m" / "Running.bvh.gz")) == "mixamo"
    assert detect_rig(["Root", "Pelvis", "Thigh"]) is None


def test_mixamo_pruning_acceptance(data_root: Path, mixamo_characters: list[str]) -> None:
    """Issue acceptance: on every shared Mixamo character (several motions each, all frames), kept
    joints' world positions after pruning match full-rig FK within 0.1% of character height."""
    assert len(mixamo_characters) >= 6
    worst = (0.0, "")
    for char in mixamo_characters:
        for motion in MIXAMO_MOTIONS:
            path = data_root / "mixamo" / char / f"{motion}.bvh.gz"
            r = measure_pruning_error(read_bvh(path), "mixamo")
            rel = r["max_cm"] / r["height_cm"]
            assert rel < 1e-3, (char, motion, r["joint"], r["max_cm"])
            worst = max(worst, (rel, f"{char}/{motion} {r['joint']} {r['max_cm']:.2e} cm"))
    # it is in fact exact to rounding: the pruned helper joints (Pelvis, *_split) never rotate
    assert worst[0] < 1e-6, worst


@pytest.mark.slow
def test_mixamo_pruning_all_files(data_root: Path, mixamo_characters: list[str]) -> None:
    for char in mixamo_characters:
        for path in sorted((data_root / "mixamo" / char).glob("*.bvh.gz")):
            r = measure_pruning_error(read_bvh(path), "mixamo")
            assert r["max_cm"] / r["height_cm"] < 1e-3, (path, r["joint"], r["max_cm"])


def test_mixamo_pruned_joints_are_the_ones_to_drop(data_root: Path) -> None:
    bvh = read_bvh(data_root / "mixamo" / "Goblin_m" / "Running.bvh.gz")
    tmap = load_map("mixamo")
    rig = source_rig(bvh, tmap)
    pr = prune(bvh, tmap)
    dropped = {rig.names[j] for j in range(len(rig.names)) if j not in pr.source_index}
    assert {"Spine1_split", "LeftShoulder_split", "HeadTop_End", "LeftHandIndex1", "RightToe_End"} <= dropped
    # the helpers between kept joints do not rotate in the data, which is why pruning is exact
    for helper in ("Spine1_split", "LeftShoulder_split", "RightShoulder_split"):
        assert _rot_angle_deg(rig.local_rot[:, rig.names.index(helper)]).max() < 1e-3


def test_mixamo_character_skeletons_are_tposes(data_root: Path, mixamo_characters: list[str]) -> None:
    for char in mixamo_characters:
        sk = character_skeleton(data_root / "mixamo" / char)
        assert sk.name == char and sk.num_joints == 22
        assert sk == character_skeleton(data_root / "mixamo" / "tpose" / f"{char}.bvh.gz")
        # the motion files carry the same skeleton
        sk2, _, _ = apply_topology(read_bvh(data_root / "mixamo" / char / "Running.bvh.gz"), "mixamo", name=char)
        assert np.allclose(sk2.offsets, sk.offsets)
        rp = sk.rest_positions()
        for side, sign in (("Left", 1), ("Right", -1)):
            arm = rp[sk.index(f"{side}Hand")] - rp[sk.index(f"{side}Arm")]
            leg = rp[sk.index(f"{side}Foot")] - rp[sk.index(f"{side}UpLeg")]
            toe = rp[sk.index(f"{side}ToeBase")] - rp[sk.index(f"{side}Foot")]
            assert _angle_deg(arm, np.array([sign, 0, 0])) < 3
            assert _angle_deg(leg, np.array([0, -1, 0])) < 8
            assert toe[2] > 0 and toe[1] < 0  # forward and down
        assert 120 < sk.height() < 200
    # the frames in the rest files are an arms-down idle, not the T-pose (hence tpose.source: zero)
    tb = read_bvh(data_root / "mixamo" / "tpose" / f"{mixamo_characters[0]}.bvh.gz")
    pr = prune(tb, load_map("mixamo"))
    arm = pr.positions[0, pr.names.index("LeftHand")] - pr.positions[0, pr.names.index("LeftArm")]
    assert np.degrees(np.arcsin(-arm[1] / np.linalg.norm(arm))) > 60


# ---------------------------------------------------------------------------------------- Bandai
@pytest.fixture(scope="module")
def bandai_sample(bandai_files: list[Path]) -> list[Path]:
    # one clip of every content, spread over styles
    out, seen = [], set()
    for f in bandai_files:
        content = f.name.split("_")[1]
        if content not in seen:
            seen.add(content)
            out.append(f)
    return out


def test_bandai_conversion_is_exact(bandai_sample: list[Path]) -> None:
    """Drop joint_Root, rename, insert Spine1, re-express relative to the constructed T-pose: FK of the
    result equals the original world positions within 1e-4 cm on all frames."""
    tmap = load_map("bandai")
    for path in bandai_sample:
        bvh = read_bvh(path)
        r = measure_pruning_error(bvh, tmap)
        assert r["max_cm"] < 1e-4, (path.name, r["joint"], r["max_cm"])
        skel, local, root = apply_topology(bvh, tmap)
        # Spine1: identity local rotation, exactly at the midpoint of Spine -> Spine2
        assert np.allclose(local[:, skel.index("Spine1")], np.eye(3), atol=1e-9)
        from flowcore.motion.motion import Motion

        pos = Motion(skel, local, root, 30.0).positions()
        mid = 0.5 * (pos[:, skel.index("Spine")] + pos[:, skel.index("Spine2")])
        assert np.abs(pos[:, skel.index("Spine1")] - mid).max() < 1e-9


def test_bandai_constructed_tpose(bandai_files: list[Path]) -> None:
    skel, _, _ = apply_topology(read_bvh(bandai_files[0]), "bandai")
    rp = skel.rest_positions()

    def bone(a: str, b: str) -> np.ndarray:
        return rp[skel.index(b)] - rp[skel.index(a)]

    for side, sign in (("Left", 1), ("Right", -1)):
        for a, b in ((f"{side}Shoulder", f"{side}Arm"), (f"{side}Arm", f"{side}ForeArm"),
                     (f"{side}ForeArm", f"{side}Hand")):
            assert _angle_deg(bone(a, b), np.array([sign, 0, 0])) < 1  # arms out sideways, horizontal
        for a, b in ((f"{side}UpLeg", f"{side}Leg"), (f"{side}Leg", f"{side}Foot")):
            assert _angle_deg(bone(a, b), np.array([0, -1, 0])) < 1  # legs vertical
        foot = bone(f"{side}Foot", f"{side}ToeBase")
        assert abs(foot[0]) < 1e-6 and foot[2] > 0  # forward, in the sagittal plane
        pitch = np.degrees(np.arctan2(-foot[1], foot[2]))
        assert 25 < pitch < 60  # the natural standing pitch of the reference pose, like Mixamo's T-pose
        assert sign * rp[skel.index(f"{side}UpLeg"), 0] > 3 and sign * rp[skel.index(f"{side}Shoulder"), 0] > 3
    for a, b in (("Hips", "Spine"), ("Spine", "Spine1"), ("Spine2", "Neck"), ("Neck", "Head")):
        assert _angle_deg(bone(a, b), np.array([0, 1, 0])) < 1
    # every Bandai clip has the same skeleton (only the Hips OFFSET line differs), so the stored default
    # skeleton of flowreel22 is this T-pose
    from flowcore.motion.topology import default_skeleton

    assert np.allclose(default_skeleton().offsets, skel.offsets, atol=1e-3)


def _twist_deg(R: np.ndarray, axis: np.ndarray) -> np.ndarray:
    q = matrix_to_quat(torch.from_numpy(np.ascontiguousarray(R))).numpy()
    return np.degrees(2 * np.arctan2(np.abs(q[..., 1:] @ axis), np.abs(q[..., 0])))


def test_tpose_roll_matches_mixamo_anatomy(data_root: Path, bandai_sample: list[Path]) -> None:
    """Rotations mean the same on both datasets: the knee hinges about the lateral X axis, and limbs of
    natural motion are barely twisted relative to the T-pose (the roll taken from the stored standing
    reference; from the rig's zero pose the right thigh would be rolled ~170 degrees)."""
    def knee_axis(local: np.ndarray, j: int) -> np.ndarray:
        aa = matrix_to_axis_angle(torch.from_numpy(np.ascontiguousarray(local[:, j]))).numpy()
        return np.linalg.svd(aa, full_matrices=False)[2][0]

    cases = [(data_root / "mixamo" / c / "Running.bvh.gz", "mixamo") for c in ("Aj", "Vampire_m")]
    cases += [(p, "bandai") for p in bandai_sample if "walk" in p.name or "run" in p.name][:2]
    topo = load_topology()
    role_of = {v: k for k, v in topo.roles.items()}
    for path, rig in cases:
        skel, local, _ = apply_topology(read_bvh(path), rig)
        for knee in ("LeftLeg", "RightLeg"):
            assert abs(knee_axis(local, skel.index(knee))[0]) > np.cos(np.radians(15)), (path.name, knee)
        for j in ("LeftUpLeg", "RightUpLeg", "LeftLeg", "RightLeg", "LeftForeArm", "RightForeArm",
                  "Spine", "Neck", "LeftShoulder", "RightShoulder"):
            d = canonical_direction(role_of[j])
            assert np.median(_twist_deg(local[:, skel.index(j)], d)) < 25, (path.name, j)
        for foot in ("LeftFoot", "RightFoot"):  # feet: roll about the forward axis stays small
            assert np.median(_twist_deg(local[:, skel.index(foot)], np.array([0, 0, 1.0]))) < 25, (path.name, foot)


def test_stored_reference_pose_is_reproducible(data_root: Path) -> None:
    """bandai.yaml's reference pose is frame 0 of the clip it names (provenance of the numbers)."""
    from flowcore.motion.topology import _euler

    tmap = load_map("bandai")
    clip = data_root / "bandai2" / "data" / "dataset-2_raise-up-both-hands_normal_001.bvh.gz"
    regen = reference_pose_from_frame(read_bvh(clip), tmap, 0)
    stored = tmap.tpose["reference"]
    assert set(regen) == set(stored)
    for n in stored:
        a, b = _euler(np.array(stored[n], float), "ZXY"), _euler(np.array(regen[n], float), "ZXY")
        assert _rot_angle_deg(a.T @ b) < 0.01, n


# ---------------------------------------------------------------------------------------- T-pose from a file
def test_tpose_from_file_makes_that_frame_identity(data_root: Path, tmp_path: Path) -> None:
    path = data_root / "mixamo" / "Kaya" / "Jazz Dancing.bvh.gz"
    bvh = read_bvh(path)
    user_map = tmp_path / "mixamo_file_tpose.yaml"
    text = (Path(load_map("mixamo").path).read_text()).replace("tpose:\n  source: zero",
                                                               "tpose:\n  source: file\n  frame: 40")
    user_map.write_text(text)
    skel, local, root = apply_topology(bvh, user_map, tpose=path)
    # frame 40 of the file is now the identity pose (all global rotations identity)
    from flowcore.motion.motion import Motion

    g, pos = Motion(skel, local, root, 60.0).forward()
    assert np.allclose(g[40], np.eye(3), atol=1e-9)
    ref = measure_pruning_error(bvh, user_map, tpose=path)
    assert ref["max_cm"] < 1e-6
    with pytest.raises(InputError, match="pass it explicitly"):
        apply_topology(bvh, user_map)


# ---------------------------------------------------------------------------------------- user maps, errors
def test_user_map_file_and_missing_joints(data_root: Path, tmp_path: Path) -> None:
    src = data_root / "mixamo" / "Aj" / "Running.bvh.gz"
    bvh = read_bvh(src)
    # a user copy of the Mixamo map works like the built-in one
    mine = tmp_path / "mine.yaml"
    shutil.copy(load_map("mixamo").path, mine)
    assert resolve_map(bvh, map_file=mine).path == str(mine)
    a = apply_topology(bvh, mine)[0]
    assert a.offsets.shape == (22, 3)
    # a rig without toes cannot map onto flowreel22: the error names the file and the joints
    tmap = load_map("mixamo")
    pr = prune(bvh, tmap)
    keep = [k for k, n in enumerate(pr.names) if "ToeBase" not in n]
    names = [pr.names[k] for k in keep]
    parents = [-1] + [keep.index(pr.parents[k]) for k in keep[1:]]
    local = np.broadcast_to(np.eye(3), (3, len(keep), 3, 3))
    cut = tmp_path / "no_toes.bvh"
    write_bvh(cut, names, parents, pr.offsets[keep], local, np.zeros((3, 3)), 30.0)
    with pytest.raises(InputError, match=r"no_toes\.bvh.*lacks joints \['LeftToeBase', 'RightToeBase'\]"):
        apply_topology(read_bvh(cut), tmap)
    with pytest.raises(InputError, match="rig not recognised"):
        resolve_map(read_bvh(cut), "flowreel22")
