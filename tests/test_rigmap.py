"""Automatic rig maps (flowcore.motion.rigmap): real Bandai and Mixamo BVH files with every joint renamed
to other conventions map onto flowreel22 exactly as their built-in maps do; a non-humanoid tree is
refused with a started map file."""

from __future__ import annotations

import gzip
import re
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from flowcore.base.errors import InputError, InputWarning
from flowcore.motion.bvh import read_bvh, write_bvh
from flowcore.motion.loading import load_motion
from flowcore.motion.rigmap import auto_map, tokens
from flowcore.motion.map_choice import resolve_map
from flowcore.motion.topology import apply_topology, load_map, load_topology

FRAMES = 40  # the clips are cut to their first frames: the map depends on the hierarchy and frame 0 only

SIDE = {"Left": "l", "Right": "r"}
PART = ("Shoulder", "Arm", "ForeArm", "Hand", "UpLeg", "Leg", "Foot", "ToeBase")


def _scheme(table: dict[str, str], side_fmt: Callable[[str, str], str], other: Callable[[int], str]
            ) -> Callable[[str | None, int], str]:
    """A renaming: flowreel22 name (or None for joints outside it) and joint index -> new name."""
    def fn(canon: str | None, k: int) -> str:
        if canon is None:
            return other(k)
        if canon in table:
            return table[canon]
        side, part = ("Left", canon[4:]) if canon.startswith("Left") else ("Right", canon[5:])
        return side_fmt(SIDE[side], part)
    return fn


BITMOJI = _scheme({"Hips": "C_hips_JNT", "Spine": "C_spine0001_bind_JNT", "Spine1": "C_spine0002_bind_JNT",
                   "Spine2": "C_spine0003_bind_JNT", "Neck": "C_neck0001_bind_JNT", "Head": "C_head_JNT"},
                  lambda s, p: f"{s.upper()}_" + {"Shoulder": "clavicle", "Arm": "arm", "ForeArm": "forearm",
                                                  "Hand": "hand", "UpLeg": "leg", "Leg": "lowerLeg", "Foot": "foot",
                                                  "ToeBase": "toe"}[p] + "_JNT",
                  lambda k: f"C_extra{k:03d}_JNT")
UNREAL = _scheme({"Hips": "pelvis", "Spine": "spine_01", "Spine1": "spine_02", "Spine2": "spine_03",
                  "Neck": "neck_01", "Head": "head"},
                 lambda s, p: {"Shoulder": "clavicle", "Arm": "upperarm", "ForeArm": "lowerarm", "Hand": "hand",
                               "UpLeg": "thigh", "Leg": "calf", "Foot": "foot", "ToeBase": "ball"}[p] + f"_{s}",
                 lambda k: f"extra_{k:03d}")
RIGIFY = _scheme({"Hips": "DEF-spine", "Spine": "DEF-spine.001", "Spine1": "DEF-spine.002",
                  "Spine2": "DEF-spine.003", "Neck": "DEF-spine.004", "Head": "DEF-spine.006"},
                 lambda s, p: "DEF-" + {"Shoulder": "shoulder", "Arm": "upper_arm", "ForeArm": "forearm",
                                        "Hand": "hand", "UpLeg": "thigh", "Leg": "shin", "Foot": "foot",
                                        "ToeBase": "toe"}[p] + f".{s.upper()}",
                 lambda k: f"ORG-bone.{k:03d}")
DAZ = _scheme({"Hips": "hip", "Spine": "abdomen", "Spine1": "abdomen2", "Spine2": "chest", "Neck": "neck",
               "Head": "head"},
              lambda s, p: s + {"Shoulder": "Collar", "Arm": "Shldr", "ForeArm": "ForeArm", "Hand": "Hand",
                                "UpLeg": "Thigh", "Leg": "Shin", "Foot": "Foot", "ToeBase": "Toe"}[p],
              lambda k: f"prop{k}")
OPAQUE = _scheme({}, lambda s, p: "", lambda k: "")  # replaced below: every joint j000, j001, ...
SCHEMES = {"bitmoji": BITMOJI, "unreal": UNREAL, "rigify": RIGIFY, "daz": DAZ, "opaque": OPAQUE}


def _renamed(src: Path, known: dict[str, str], scheme: str, out: Path) -> tuple[Path, dict[str, str]]:
    """`src` with every joint renamed by `scheme` (known: source name -> flowreel22 name) and cut to
    FRAMES frames; returns (file, {new name: flowreel22 name})."""
    text = gzip.open(src, "rt").read()
    head, motion = text.split("MOTION", 1)
    lines = motion.strip().splitlines()
    body = "\n".join(lines[2:2 + FRAMES])
    names = re.findall(r"^\s*(?:ROOT|JOINT)\s+(\S+)", head, flags=re.M)
    fn = SCHEMES[scheme]
    new = {n: (f"j{k:03d}" if scheme == "opaque" else fn(known.get(n), k)) for k, n in enumerate(names)}
    assert len(set(new.values())) == len(new)
    head = re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(\S+)", lambda m: m.group(1) + new[m.group(2)], head, flags=re.M)
    out.write_text(f"{head}MOTION\nFrames: {FRAMES}\n{lines[1]}\n{body}\n")
    return out, {new[s]: c for s, c in known.items() if s in new}


def _mixamo_known(src: Path) -> dict[str, str]:
    tmap = load_map("mixamo")
    canon = set(load_topology("flowreel22").joint_names)
    return {j.name: tmap.canonical_name(j.name) for j in read_bvh(src).joints if tmap.canonical_name(j.name) in canon}


def _bandai_known() -> dict[str, str]:
    return dict(load_map("bandai").rename)


@pytest.fixture(scope="module")
def sources(data_root: Path) -> dict[str, tuple[Path, dict[str, str]]]:
    mix = data_root / "mixamo" / "Aj" / "Running.bvh.gz"
    ban = data_root / "bandai2" / "data" / "dataset-2_raise-up-both-hands_normal_001.bvh.gz"
    if not ban.is_file():
        pytest.skip(f"{ban} not found")
    return {"mixamo": (mix, _mixamo_known(mix)), "bandai": (ban, _bandai_known())}


def test_tokens() -> None:
    assert tokens("C_spine0001_bind_JNT") == ["c", "spine", "0001", "bind", "jnt"]
    assert tokens("mixamorig:LeftForeArm") == ["left", "fore", "arm"]
    assert tokens("lShldr") == ["l", "shldr"]
    assert tokens("DEF-upper_arm.L") == ["def", "upper", "arm", "l"]


@pytest.mark.parametrize("rig", ["mixamo", "bandai"])
@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_renamed_rig_maps_like_its_builtin_map(sources, rig: str, scheme: str, tmp_path: Path) -> None:
    src, known = sources[rig]
    path, expect = _renamed(src, known, scheme, tmp_path / f"{scheme}.bvh")
    am = auto_map(read_bvh(path))
    chosen = {s: c for s, c in am.tmap.rename.items() if not c.startswith("~")}
    assert chosen == expect, am.summary()
    builtin = load_map(rig)
    assert [i.name for i in am.tmap.insert] == [i.name for i in builtin.insert]
    assert am.tmap.tpose["source"] == builtin.tpose["source"]
    if scheme == "opaque":
        assert am.level == "low" and any("left/right from the pose" in n for n in am.notes)
    if scheme in ("unreal", "daz"):
        assert am.level == "high", am.how


@pytest.mark.parametrize("rig", ["mixamo", "bandai"])
def test_auto_map_motion_equals_builtin_map_motion(sources, rig: str, tmp_path: Path) -> None:
    """Through load_motion (the resolve_map hook): the same skeleton, rotations and root as the built-in
    map gives on the original file; the map file written beside the BVH reloads to the same result."""
    src, known = sources[rig]
    path, _ = _renamed(src, known, "bitmoji", tmp_path / "clip.bvh")
    orig, _ = _renamed(src, known, "opaque", tmp_path / "orig.bvh")  # same frames; names restored below
    orig.write_text(gzip.open(src, "rt").read().split("MOTION")[0] + "MOTION" + path.read_text().split("MOTION")[1])
    with pytest.warns(InputWarning, match=r"automatic rig map \(medium confidence.*wrote the map to .*clip\.map\.yaml"):
        auto = load_motion(path, topology="flowreel22")
    ref = load_motion(orig, topology="flowreel22")
    assert auto.skeleton.joint_names == ref.skeleton.joint_names
    # the T-pose reference of Bandai's map is frame 0 of this clip rounded to 1e-3 degrees, like the auto map's
    tol = 1e-9 if rig == "mixamo" else 1e-4
    np.testing.assert_allclose(auto.skeleton.offsets, ref.skeleton.offsets, atol=tol * 100)
    np.testing.assert_allclose(auto.local_rot, ref.local_rot, atol=tol)
    np.testing.assert_allclose(auto.positions(), ref.positions(), atol=tol * 100)
    yaml_path = tmp_path / "clip.map.yaml"
    assert auto.meta["topology_map"] == str(yaml_path)
    user = load_map(yaml_path)
    s2, local2, root2 = apply_topology(read_bvh(path), user)
    np.testing.assert_allclose(local2, auto.local_rot, atol=1e-6)
    np.testing.assert_allclose(root2, auto.root_pos, atol=1e-9)
    # an existing (maybe edited) map file is not overwritten
    yaml_path.write_text(yaml_path.read_text() + "# edited\n")
    with pytest.warns(InputWarning, match="already exists"):
        resolve_map(read_bvh(path), "flowreel22")
    assert yaml_path.read_text().endswith("# edited\n")


def _quadruped(path: Path) -> None:
    """A dog-like tree: hips with two hind legs and a tail, a horizontal spine to a chest with two front
    legs and a neck, in a standing rest pose (cm)."""
    names = ["root", "spineA", "spineB", "chest", "neck", "head"]
    parents = [-1, 0, 1, 2, 3, 4]
    offs = [[0, 50, 0], [0, 0, 15], [0, 0, 15], [0, 0, 15], [0, 10, 8], [0, 8, 6]]
    for side, x in (("l", 8), ("r", -8)):
        for base, pre in ((0, "hind"), (3, "front")):
            k = len(names)
            names += [f"{pre}_{side}_a", f"{pre}_{side}_b", f"{pre}_{side}_c", f"{pre}_{side}_d"]
            parents += [base, k, k + 1, k + 2]
            offs += [[x, -5, 0], [0, -20, 2], [0, -20, -2], [0, -5, 5]]
    names += ["tail"]
    parents += [0]
    offs += [[0, 5, -10]]
    J = len(names)
    write_bvh(path, names, parents, np.array(offs, float), np.broadcast_to(np.eye(3), (3, J, 3, 3)),
              np.array([[0, 50, 0]] * 3, float), 30.0)


def test_non_humanoid_refused_with_started_map(tmp_path: Path) -> None:
    path = tmp_path / "dog.bvh"
    _quadruped(path)
    with pytest.warns(InputWarning, match="looks Z-up"), pytest.raises(InputError, match=r"dog\.bvh: rig not recognised.*not humanoid.*(spine does not point up|no chest)"
                                         r".*wrote the map to .*dog\.map\.yaml"):
        load_motion(path, topology="flowreel22", up="y")
    started = (tmp_path / "dog.map.yaml").read_text()
    assert "NOT mapped" in started and "hind_l_a" in started
    # a plain chain is refused too
    chain = tmp_path / "snake.bvh"
    write_bvh(chain, [f"s{k}" for k in range(6)], [-1, 0, 1, 2, 3, 4], np.array([[0, 0, 10.0]] * 6),
              np.broadcast_to(np.eye(3), (2, 6, 3, 3)), np.zeros((2, 3)), 30.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InputError, match="rig not recognised.*not humanoid"):
            resolve_map(read_bvh(chain), "flowreel22")
