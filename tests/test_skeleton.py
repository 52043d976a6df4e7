"""Skeleton, the flowreel22 default skeleton and presets (no mocap data needed)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flowcore.base.errors import InputError
from flowcore.motion.presets import list_presets, preset_factors, scale_groups
from flowcore.motion.presets import skeleton_preset
from flowcore.motion.skeleton import Skeleton
from flowcore.motion.topology import default_skeleton, load_topology

EXPECTED_ORDER = (
    "Hips", "Spine", "Spine1", "Spine2", "Neck", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand",
    "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
)


@pytest.fixture(scope="module")
def base() -> Skeleton:
    return default_skeleton()


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def test_flowreel22_order_roles_and_parents(base: Skeleton) -> None:
    assert base.joint_names == EXPECTED_ORDER
    assert base.parents[0] == -1 and all(0 <= p < j for j, p in enumerate(base.parents) if j)
    assert base.joint_names[base.parents[base.index("LeftHand")]] == "LeftForeArm"
    assert base.index("left_ankle") == base.index("LeftFoot")
    assert base.index("pelvis") == 0
    assert [base.joint_names[j] for j in base.spine_chain()] == ["Spine", "Spine1", "Spine2"]
    assert sorted(base.joint_names[c] for c in base.children(base.index("Spine2"))) == \
        ["LeftShoulder", "Neck", "RightShoulder"]
    assert base.role_of(base.index("RightToeBase")) == "right_toe"
    with pytest.raises(KeyError, match="no joint or role"):
        base.index("left_tail")


def test_geometry_rest_positions_lengths_height(base: Skeleton) -> None:
    rp = base.rest_positions()
    assert np.allclose(rp[0], 0)
    for j, p in enumerate(base.parents):
        if p >= 0:
            assert np.allclose(rp[j] - rp[p], base.offsets[j])
    bl = base.bone_lengths()
    assert bl[0] == 0 and np.allclose(bl[1:], np.linalg.norm(base.offsets[1:], axis=1))
    # height: head joint to lowest foot joint (the toes), a plausible adult (Bandai actor) value
    h = base.height()
    assert h == pytest.approx(rp[:, 1].max() - rp[:, 1].min())
    assert rp[base.index("Head"), 1] == rp[:, 1].max()
    assert 120 < h < 180


def test_default_skeleton_is_a_tpose(base: Skeleton) -> None:
    rp = base.rest_positions()

    def bone(a: str, b: str) -> np.ndarray:
        return _unit(rp[base.index(b)] - rp[base.index(a)])

    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        for a, b in ((f"{side}Arm", f"{side}ForeArm"), (f"{side}ForeArm", f"{side}Hand")):
            assert bone(a, b) @ np.array([sign, 0, 0]) > np.cos(np.radians(2))  # arms straight out
        for a, b in ((f"{side}UpLeg", f"{side}Leg"), (f"{side}Leg", f"{side}Foot")):
            assert bone(a, b) @ np.array([0, -1.0, 0]) > np.cos(np.radians(2))  # legs straight down
        foot = bone(f"{side}Foot", f"{side}ToeBase")
        assert foot[2] > 0.5 and abs(foot[0]) < 0.05  # feet forward (+Z), in the sagittal plane
        assert sign * rp[base.index(f"{side}UpLeg"), 0] > 3  # left side is +X
    for a, b in (("Hips", "Spine"), ("Spine", "Spine1"), ("Spine2", "Neck"), ("Neck", "Head")):
        assert bone(a, b) @ np.array([0, 1.0, 0]) > np.cos(np.radians(2))  # spine up
    # mirror symmetric: the mirror map pairs joints whose positions mirror across x = 0
    m = base.mirror_map()
    assert np.allclose(rp[m] * [-1, 1, 1], rp, atol=0.01)


def test_mirror_map_roles_and_names() -> None:
    base = default_skeleton()
    m = base.mirror_map()
    assert np.array_equal(m[m], np.arange(base.num_joints))  # an involution
    assert m[base.index("left_wrist")] == base.index("right_wrist")
    assert m[base.index("Spine1")] == base.index("Spine1")
    # joints without roles pair by name (Left/Right, _L/_R, L/R prefix)
    names = ("Root", "LeftHandIndex1", "RightHandIndex1", "Sleeve_L", "Sleeve_R", "LFootTongue", "RFootTongue", "Hat")
    sk = Skeleton(names, (-1, 0, 0, 0, 0, 0, 0, 0), np.ones((8, 3)), {}, "names")
    mm = sk.mirror_map()
    assert list(mm) == [0, 2, 1, 4, 3, 6, 5, 7]


def test_dict_json_round_trip_and_immutability(base: Skeleton) -> None:
    d = base.to_dict()
    text = json.dumps(d)
    back = Skeleton.from_dict(json.loads(text))
    assert back == base and back is not base
    assert Skeleton.from_json(base.to_json()) == base
    with pytest.raises(ValueError):
        base.offsets[1, 1] = 3.0  # read-only array
    with pytest.raises(AttributeError):
        base.name = "x"  # type: ignore[misc]
    with pytest.raises(TypeError):
        base.roles["pelvis"] = "Spine"  # type: ignore[index]
    with pytest.raises(ValueError, match="lacks key"):
        Skeleton.from_dict({"joint_names": ["a"]})


@pytest.mark.parametrize("kwargs, match", [
    (dict(joint_names=("a", "b"), parents=(-1, 1), offsets=np.zeros((2, 3))), "parents must satisfy"),
    (dict(joint_names=("a", "a"), parents=(-1, 0), offsets=np.zeros((2, 3))), "duplicate"),
    (dict(joint_names=("a", "b"), parents=(-1, 0), offsets=np.zeros((3, 3))), "offsets"),
    (dict(joint_names=("a", "b"), parents=(-1, 0), offsets=np.zeros((2, 3)), roles={"tail": "b"}), "unknown role"),
    (dict(joint_names=("a", "b"), parents=(-1, 0), offsets=np.zeros((2, 3)), roles={"head": "c"}), "not in the"),
    (dict(joint_names=("a", "b"), parents=(-1, 0), offsets=np.full((2, 3), np.nan)), "NaN"),
])
def test_invalid_skeletons_are_rejected(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Skeleton(**kwargs)


def test_presets_exist_and_keep_directions(base: Skeleton) -> None:
    names = list_presets()
    for want in ("tall", "short", "short_legs", "long_legs", "long_arms", "short_arms", "child", "wide"):
        assert want in names
    for name in names:
        sk = skeleton_preset(name, base)
        assert sk.joint_names == base.joint_names and sk.parents == base.parents and sk.name == name
        for j in range(1, base.num_joints):  # every bone keeps its T-pose direction
            if np.linalg.norm(base.offsets[j]) > 1e-6:
                assert _unit(sk.offsets[j]) @ _unit(base.offsets[j]) > 1 - 1e-12
        assert not np.allclose(sk.offsets, base.offsets), name


def test_preset_lengths(base: Skeleton) -> None:
    bl = base.bone_lengths()
    tall = skeleton_preset("tall", base)
    assert tall.height() == pytest.approx(1.15 * base.height())
    sl = skeleton_preset("short_legs", base)
    for r in ("left_knee", "right_ankle"):
        assert sl.bone_lengths()[base.index(r)] == pytest.approx(0.75 * bl[base.index(r)])
    for r in ("left_elbow", "spine0", "neck"):
        assert sl.bone_lengths()[base.index(r)] == pytest.approx(bl[base.index(r)])
    la = skeleton_preset("long_arms", base)
    assert la.bone_lengths()[base.index("right_wrist")] == pytest.approx(1.3 * bl[base.index("right_wrist")])
    child = skeleton_preset("child", base)
    assert 0.5 * base.height() < child.height() < 0.7 * base.height()
    # relative to its height, a child has shorter legs than the adult base
    leg = lambda s: s.bone_lengths()[[s.index("left_knee"), s.index("left_ankle")]].sum() / s.height()  # noqa: E731
    assert leg(child) < leg(base)
    wide = skeleton_preset("wide", base)
    hip_w = lambda s: np.ptp(s.rest_positions()[[s.index("left_hip"), s.index("right_hip")], 0])  # noqa: E731
    assert hip_w(wide) == pytest.approx(1.45 * hip_w(base))
    assert skeleton_preset("tall").joint_names == base.joint_names  # default base


def test_unknown_preset_and_group() -> None:
    with pytest.raises(InputError, match="unknown skeleton preset"):
        skeleton_preset("giraffe")
    with pytest.raises(KeyError):
        scale_groups(default_skeleton(), {"tail": 2.0})
    assert preset_factors("tall") == {"all": 1.15}


def test_topology_file_matches_default(base: Skeleton) -> None:
    topo = load_topology("flowreel22")
    assert topo.joint_names == base.joint_names and dict(topo.roles) == dict(base.roles)
