"""BVH reader/writer: round trips on the shared Bandai and Mixamo files (FK world positions within
1e-4 cm), channel-order variants, hand-written edge cases, malformed inputs (BVHError with the right
line) and a hypothesis fuzz test (valid parse or BVHError, never another exception, never a hang)."""

from __future__ import annotations

import gzip
import math
import os
import re
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from flowcore.motion.bvh import MAX_JOINTS, BVH, read_bvh, write_bvh
from flowcore.base.errors import BVHError
from flowcore.motion.kinematics import forward_kinematics

torch.set_num_threads(1)

RT_TOL_CM = 1e-4


# ---------------------------------------------------------------------------------- helpers
def fk_positions(b: BVH) -> np.ndarray:
    """World joint positions [T, J, 3] of a parsed file, using every channel (per-frame translations)."""
    _, pos = forward_kinematics(torch.from_numpy(b.local_rotations()), torch.from_numpy(b.root_positions()),
                                torch.from_numpy(b.local_translations()), b.parents.tolist())
    return pos.numpy()


def writer_args(b: BVH) -> tuple[list[str], list[int], np.ndarray, np.ndarray, np.ndarray, dict[int, np.ndarray], list[int]]:
    """Arrays for write_bvh from a parsed file. A static root with one child (Bandai's joint_Root) is
    folded into its child; position channels of other joints must be constant (they become OFFSETs).
    Returns (..., kept joint indices of the original file)."""
    rot, trans, parents = b.local_rotations(), b.local_translations(), b.parents.tolist()
    keep = list(range(len(b.joints)))
    root_pos = b.root_positions()
    children0 = [j for j, p in enumerate(parents) if p == 0]
    if len(children0) == 1 and np.allclose(rot[:, 0], np.eye(3), atol=1e-12) and np.ptp(root_pos, axis=0).max() == 0:
        c = children0[0]
        root_pos = root_pos + trans[:, c]
        rot = rot.copy()
        keep = keep[1:]
    new_index = {old: i for i, old in enumerate(keep)}
    new_parents = [-1] + [new_index[parents[j]] for j in keep[1:]]
    t = trans[:, keep]
    assert np.ptp(t[:, 1:], axis=0).max() < 1e-12, "non-root position channels must be constant"
    offsets = t[0].copy()
    offsets[0] = b.joints[keep[0]].offset
    ends = {new_index[j]: b.joints[j].end_site for j in keep if b.joints[j].end_site is not None}
    return [b.joints[j].name for j in keep], new_parents, offsets, rot[:, keep], root_pos, ends, keep


def round_trip(src: Path, dst: Path, order: str | None = None) -> float:
    """read -> write -> read; returns max FK world-position difference (cm) over all frames/joints."""
    a = read_bvh(src)
    names, parents, offsets, rot, root, ends, keep = writer_args(a)
    order = order or (a.joints[keep[0]].rotation_order or "ZXY")
    write_bvh(dst, names, parents, offsets, rot, root, a.fps, order=order, end_sites=ends)
    b = read_bvh(dst)
    assert b.joint_names == names and b.n_frames == a.n_frames
    assert abs(b.frame_time - a.frame_time) < 1e-7
    assert all(j.rotation_order == order for j in b.joints)
    assert b.joints[0].channels[:3] == ["Xposition", "Yposition", "Zposition"]
    assert all(len(j.channels) == 3 for j in b.joints[1:])
    return float(np.abs(fk_positions(a)[:, keep] - fk_positions(b)).max())


def _bandai_sample(bandai_files: list[Path]) -> list[Path]:
    """First take of every content class (10 files, 68..~1000 frames)."""
    seen: dict[str, Path] = {}
    for f in bandai_files:
        content = f.name.split("_")[1]
        seen.setdefault(content, f)
    return list(seen.values())


# ---------------------------------------------------------------------------------- real data
@pytest.mark.data
def test_round_trip_bandai(bandai_files: list[Path], tmp_path: Path) -> None:
    files = _bandai_sample(bandai_files)
    assert len(files) == 10
    worst = 0.0
    for i, f in enumerate(files):
        a = read_bvh(f)
        assert a.joint_names[:2] == ["joint_Root", "Hips"] and len(a.joints) == 22
        assert all(j.channels[3:] == ["Zrotation", "Xrotation", "Yrotation"] for j in a.joints)
        assert abs(a.fps - 30.0) < 1e-3
        suffix = ".bvh.gz" if i % 2 else ".bvh"
        worst = max(worst, round_trip(f, tmp_path / f"rt{i}{suffix}"))
    assert worst < RT_TOL_CM, f"worst round-trip FK error {worst:.2e} cm"


@pytest.mark.data
def test_round_trip_mixamo_every_character_and_tpose(data_root: Path, mixamo_characters: list[str], tmp_path: Path) -> None:
    assert len(mixamo_characters) >= 6
    worst = 0.0
    for ch in mixamo_characters:
        motions = sorted((data_root / "mixamo" / ch).glob("*.bvh.gz"))
        walk = next(p for p in motions if "Walk" in p.name)
        for f in (walk, data_root / "mixamo" / "tpose" / f"{ch}.bvh.gz"):
            a = read_bvh(f)
            assert 60 <= len(a.joints) <= 88 and abs(a.fps - 60.0) < 1e-2
            assert a.joints[0].name.endswith("Hips")
            worst = max(worst, round_trip(f, tmp_path / (ch + f.name.replace(" ", "_"))))
    assert worst < RT_TOL_CM, f"worst round-trip FK error {worst:.2e} cm"


@pytest.mark.data
@pytest.mark.parametrize("order", ["XYZ", "ZYX", "YXZ"])
def test_channel_order_variants(order: str, data_root: Path, bandai_files: list[Path], tmp_path: Path) -> None:
    """Writing the same motion with another rotation order gives the same world positions."""
    for f in (bandai_files[0], data_root / "mixamo" / "tpose" / "Kaya.bvh.gz"):
        err = round_trip(f, tmp_path / f"o_{order}.bvh", order=order)
        assert err < RT_TOL_CM
        assert f"CHANNELS 3 {' '.join(a + 'rotation' for a in order)}" in (tmp_path / f"o_{order}.bvh").read_text()


@pytest.mark.data
def test_parse_speed_bandai(bandai_files: list[Path]) -> None:
    """The MOTION block is parsed by numpy, not per value in Python: ~300 files/s here; the bound is
    10x looser for busy machines."""
    files = bandai_files[::264][:10]
    t0 = time.perf_counter()
    frames = sum(read_bvh(f).n_frames for f in files)
    dt = time.perf_counter() - t0
    assert frames / dt > 3000, f"{frames / dt:.0f} frames/s"


# ---------------------------------------------------------------------------------- hand-written files
TINY = """HIERARCHY
ROOT root
{
\tOFFSET 1.0 2.0 3.0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT mid:joint {
\t\tOFFSET 0 10 0
\t\tCHANNELS 3 Xrotation Yrotation Zrotation
\t\tJOINT slider
\t\t{
\t\t\tOFFSET 0 5 0
\t\t\tCHANNELS 4 Yrotation Xposition Zrotation Yposition
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 0 1 0
\t\t\t}
\t\t}
\t}
\tJOINT fixed
\t{
\t\tOFFSET 3 0 0
\t\tCHANNELS 0
\t\tJOINT onlyz
\t\t{
\t\t\tOFFSET 0 -2 0
\t\t\tCHANNELS 1 zrotation
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 0 -1 0
\t\t\t}
\t\t}
\t}
}
MOTION
Frames: 2
Frame Time: 0.04
10 20 30 90 0 0   0 0 0   0 7 0 8   0
10 20 30 0 90 0   0 90 0  90 -1 0 -2   45
"""


def _write(tmp_path: Path, text: str, name: str = "t.bvh") -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode("utf-8") if isinstance(text, str) else text)
    return p


def _rz(deg: float) -> np.ndarray:
    return Rotation.from_euler("Z", deg, degrees=True).as_matrix()


def test_tiny_file_channels_offsets_end_sites(tmp_path: Path) -> None:
    b = read_bvh(_write(tmp_path, TINY))
    assert b.joint_names == ["root", "mid:joint", "slider", "fixed", "onlyz"]
    assert b.parents.tolist() == [-1, 0, 1, 0, 3]
    assert b.n_frames == 2 and abs(b.fps - 25.0) < 1e-12 and b.motion.shape == (2, 14)
    assert b.joints[2].channels == ["Yrotation", "Xposition", "Zrotation", "Yposition"]
    assert b.joints[3].channels == [] and b.joints[4].channels == ["Zrotation"]
    np.testing.assert_array_equal(b.joints[2].end_site, [0, 1, 0])
    assert b.joints[0].end_site is None and b.joints[1].end_site is None
    rot = b.local_rotations()
    np.testing.assert_allclose(rot[0, 0], _rz(90), atol=1e-15)
    np.testing.assert_allclose(rot[1, 0], Rotation.from_euler("X", 90, degrees=True).as_matrix(), atol=1e-15)
    np.testing.assert_allclose(rot[:, 3], np.broadcast_to(np.eye(3), (2, 3, 3)))  # no channels: identity
    np.testing.assert_allclose(rot[1, 2], Rotation.from_euler("YZ", [90, 0], degrees=True).as_matrix(), atol=1e-15)
    np.testing.assert_allclose(rot[1, 4], _rz(45), atol=1e-15)
    # position channels replace the OFFSET component they name; others keep OFFSET
    tr = b.local_translations()
    np.testing.assert_array_equal(tr[0, 2], [7, 8, 0])
    np.testing.assert_array_equal(tr[1, 2], [-1, -2, 0])
    np.testing.assert_array_equal(tr[:, 1], [[0, 10, 0]] * 2)
    np.testing.assert_array_equal(b.root_positions(), [[10, 20, 30]] * 2)
    # world positions, frame 0 by hand: root rotated 90 deg about Z maps local +Y to world -X
    p = fk_positions(b)
    np.testing.assert_allclose(p[0, 1], [0, 20, 30], atol=1e-12)
    np.testing.assert_allclose(p[0, 2], [0 - 8, 20 + 7, 30], atol=1e-12)
    np.testing.assert_allclose(p[0, 3], [10, 23, 30], atol=1e-12)
    np.testing.assert_allclose(p[0, 4], [12, 23, 30], atol=1e-12)


def test_format_variants_crlf_gzip_named_end_site_spaces(tmp_path: Path) -> None:
    text = TINY.replace("End Site\n", "End Site tipName\n").replace("Frame Time: 0.04", "Frame Time:\t 0.04  ")
    a = read_bvh(_write(tmp_path, TINY))
    for name, data in [("crlf.bvh", text.replace("\n", "\r\n").encode()),
                       ("z.bvh.gz", gzip.compress(text.encode())),
                       ("gz_without_suffix.bvh", gzip.compress(text.encode())),
                       ("bom.bvh", b"\xef\xbb\xbf" + text.encode())]:
        b = read_bvh(_write(tmp_path, data, name))
        assert b.joint_names == a.joint_names
        np.testing.assert_array_equal(b.motion, a.motion)


def test_zero_frames_and_names_with_spaces(tmp_path: Path) -> None:
    text = "HIERARCHY\nROOT My Root\n{\n OFFSET 0 0 0\n CHANNELS 3 Xrotation Yrotation Zrotation\n" \
           " End Site\n {\n  OFFSET 0 1 0\n }\n}\nMOTION\nFrames: 0\nFrame Time: 0.1"
    b = read_bvh(_write(tmp_path, text))
    assert b.joint_names == ["My Root"] and b.motion.shape == (0, 3)
    assert b.local_rotations().shape == (0, 1, 3, 3) and b.root_positions().shape == (0, 3)


def test_write_layout_end_sites_fps_atomic(tmp_path: Path) -> None:
    names = ["Hips", "Spine", "Head", "LeftLeg", "LeftFoot"]
    parents = [-1, 0, 1, 0, 3]
    offsets = np.array([[0, 90, 0], [0, 10, 0], [0, 50, 0], [10, -5, 0], [0, -80, 0]], dtype=float)
    T = 7
    rot = Rotation.random(T * 5, random_state=2).as_matrix().reshape(T, 5, 3, 3)
    root = np.random.default_rng(0).normal(size=(T, 3)) * 50
    out = tmp_path / "sub" / "w.bvh.gz"
    write_bvh(out, names, parents, offsets, rot, root, fps=24.0, order="YXZ", end_sites={2: np.array([0, 15, 0])})
    assert out.read_bytes()[:2] == b"\x1f\x8b"
    assert [p.name for p in out.parent.iterdir()] == ["w.bvh.gz"]  # no temp files left behind
    text = gzip.decompress(out.read_bytes()).decode()
    assert "ROOT Hips" in text and "CHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation" in text
    assert text.count("CHANNELS 3 Yrotation Xrotation Zrotation") == 4
    assert text.count("End Site") == 2 and "OFFSET 0.000000 15.000000 0.000000" in text
    assert "OFFSET 0.000000 -40.000000 0.000000" in text  # default End Site: half the leaf's offset
    assert "Frame Time: 0.04166667" in text
    b = read_bvh(out)
    np.testing.assert_allclose(b.local_rotations(), rot, atol=1e-7)
    np.testing.assert_allclose(b.root_positions(), root, atol=1e-6)
    assert abs(b.fps - 24.0) < 1e-5
    # a failing write leaves the existing file untouched
    before = out.read_bytes()
    with pytest.raises(ValueError):
        write_bvh(out, names, parents, offsets, rot[:, :, :, :2], root, fps=24.0)
    with pytest.raises(ValueError):
        write_bvh(out, ["Hips", "Spine", "Head", "Left Leg", "LeftFoot"], parents, offsets, rot, root, fps=24.0)
    assert out.read_bytes() == before


def test_write_gimbal_lock_rotations_round_trip(tmp_path: Path) -> None:
    """Rotations exactly at the ZXY gimbal lock (X = +-90 deg) still reproduce the matrices."""
    ang = np.array([[30, 90, 20], [-50, -90, 70], [10, 89.99999, -5], [0, 0, 0]], dtype=float)
    rot = Rotation.from_euler("ZXY", ang, degrees=True).as_matrix()[:, None]
    write_bvh(tmp_path / "g.bvh", ["r"], [-1], np.zeros((1, 3)), rot, np.zeros((4, 3)), fps=30)
    np.testing.assert_allclose(read_bvh(tmp_path / "g.bvh").local_rotations(), rot, atol=1e-7)


# ---------------------------------------------------------------------------------- malformed input
def _lines(text: str, needle: str) -> int:
    """1-based line number of the first line containing needle."""
    return next(i for i, line in enumerate(text.split("\n"), 1) if needle in line)


def _sub(old: str, new: str, text: str = TINY) -> str:
    assert old in text
    return text.replace(old, new, 1)


MALFORMED = [
    # (name, text, expected line or a needle whose line is expected, message fragment)
    ("empty", "", 1, "expected 'HIERARCHY'"),
    ("no hierarchy", _sub("HIERARCHY", "HIERARCHIE"), 1, "expected 'HIERARCHY'"),
    ("unknown channel", _sub("Xrotation Yrotation Zrotation", "Xrotation Yrotation Wrotation"), "Wrotation", "unknown channel"),
    ("too few channel names", _sub("CHANNELS 4 Yrotation Xposition Zrotation Yposition", "CHANNELS 5 Yrotation Xposition Zrotation Yposition"),
     "End Site", "declares 5 channels but lists 4"),
    ("too many channel names", _sub("CHANNELS 3 Xrotation", "CHANNELS 2 Xrotation"), "CHANNELS 2", "more channel names"),
    ("channel count 7", _sub("CHANNELS 0", "CHANNELS 7"), "CHANNELS 7", "0..6"),
    ("channel count text", _sub("CHANNELS 0", "CHANNELS zero"), "CHANNELS zero", "0..6"),
    ("channel twice", _sub("CHANNELS 1 zrotation", "CHANNELS 2 zrotation Zrotation"), "CHANNELS 2 zr", "twice"),
    ("duplicate joint", _sub("JOINT fixed", "JOINT slider"), "JOINT slider\n\t{\n\t\tOFFSET 3", "duplicate joint name"),
    ("non-numeric offset", _sub("OFFSET 0 10 0", "OFFSET 0 ten 0"), "OFFSET 0 ten", "expected a number"),
    ("nan offset", _sub("OFFSET 0 10 0", "OFFSET 0 nan 0"), "OFFSET 0 nan", "finite"),
    ("missing close brace", _sub("\t}\n\tJOINT fixed", "\tJOINT fixed"), "MOTION", "unbalanced braces"),
    ("extra close brace", _sub("}\nMOTION", "}\n}\nMOTION"), "}\nMOTION", "after the root joint closed"),
    ("second root", _sub("}\nMOTION", "}\nROOT again\n{\nOFFSET 0 0 0\n}\nMOTION"), "ROOT again", "multiple roots"),
    ("stray token", _sub("OFFSET 3 0 0", "OFFSET 3 0 0\n\t\tBOGUS"), "BOGUS", "unexpected token"),
    ("missing offset", _sub("\t\tOFFSET 0 -2 0\n", ""), "JOINT onlyz", "no OFFSET"),
    ("no motion", TINY.split("MOTION")[0], TINY.split("MOTION")[0].rstrip().count("\n") + 1, "missing MOTION"),
    ("frames text", _sub("Frames: 2", "Frames: two"), "Frames: two", "non-negative integer"),
    ("frames negative", _sub("Frames: 2", "Frames: -2"), "Frames: -2", "non-negative integer"),
    ("frames absurd", _sub("Frames: 2", "Frames: 99999999999999999999999"), "Frames: 9", "exceeds"),
    ("frames missing", _sub("Frames: 2\n", ""), "Frame Time", "expected 'Frames:"),
    ("frame time zero", _sub("Frame Time: 0.04", "Frame Time: 0"), "Frame Time", "positive"),
    ("frame time text", _sub("Frame Time: 0.04", "Frame Time: fast"), "Frame Time", "number of seconds"),
    ("huge declared frames", _sub("Frames: 2", "Frames: 9000000"), "10 20 30 0 90", "truncated"),
    ("truncated data", TINY[: TINY.index("10 20 30 0 90")], "10 20 30 90", "truncated"),
    ("short frame", _sub("0 90 0  90 -1 0 -2   45", "0 90 0  90 -1 0 -2"), "10 20 30 0 90", "has 13 values, expected 14"),
    ("long frame", _sub("0 7 0 8   0", "0 7 0 8   0 1"), "10 20 30 90", "has 15 values"),
    ("non-numeric data", _sub("0 7 0 8", "0 7 x 8"), "0 7 x 8", "non-numeric"),
    ("comma data", _sub("0 7 0 8", "0 7 0,8"), "0 7 0,8", "non-numeric"),
    ("nan data", _sub("0 7 0 8", "0 nan 0 8"), "0 nan 0 8", "non-finite"),
    ("inf data", _sub("0 7 0 8", "0 1e999 0 8"), "1e999", "non-finite"),
    ("frames without channels", "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\n}\nMOTION\nFrames: 10000000\nFrame Time: 1\n",
     "Frames:", "no joint has CHANNELS"),
    ("extra frame", TINY + "1 2 3 0 90 0   0 90 0  90 -1 0 -2   45\n", "1 2 3 0 90", "more MOTION data"),
]


@pytest.mark.parametrize("name,text,line,fragment", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_raises_bvherror_with_line(name: str, text: str, line: int | str, fragment: str, tmp_path: Path) -> None:
    path = _write(tmp_path, text)
    expected = line if isinstance(line, int) else text[: text.index(line)].count("\n") + 1
    with pytest.raises(BVHError) as ei:
        read_bvh(path)
    err = ei.value
    assert fragment in str(err), str(err)
    assert err.path == str(path) and err.line == expected, f"line {err.line} != {expected}: {err}"
    assert str(err).startswith(f"{path}:{expected}: ")


def test_too_many_joints(tmp_path: Path) -> None:
    body = "".join(f"JOINT j{i}\n{{\nOFFSET 0 1 0\n" for i in range(MAX_JOINTS))
    text = "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\n" + body + "}\n" * (MAX_JOINTS + 1) + "MOTION\nFrames: 0\nFrame Time: 1\n"
    with pytest.raises(BVHError, match="more than 1024 joints") as ei:
        read_bvh(_write(tmp_path, text))
    assert ei.value.line == _lines(text, f"JOINT j{MAX_JOINTS - 1}")
    # exactly 1024 joints (deep chain, no recursion limit) is fine
    ok = "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\n" + body.replace(f"JOINT j{MAX_JOINTS - 1}\n{{\nOFFSET 0 1 0\n", "") \
        + "}\n" * MAX_JOINTS + "MOTION\nFrames: 0\nFrame Time: 1\n"
    assert len(read_bvh(_write(tmp_path, ok, "ok.bvh")).joints) == MAX_JOINTS


def test_binary_and_broken_gzip(tmp_path: Path) -> None:
    good = gzip.compress(TINY.encode())
    with pytest.raises(BVHError, match="cannot read") as ei:
        read_bvh(_write(tmp_path, good[: len(good) // 2], "cut.bvh.gz"))
    assert ei.value.path.endswith("cut.bvh.gz")
    with pytest.raises(BVHError):
        read_bvh(_write(tmp_path, bytes(range(256)) * 4, "bin.bvh"))
    with pytest.raises(BVHError, match="cannot read"):
        read_bvh(tmp_path / "missing.bvh")


def test_huge_frame_count_is_rejected_without_allocating(tmp_path: Path) -> None:
    """A 300-byte file declaring 10 million frames x 14 channels fails at once (no 1 GB array)."""
    t0 = time.perf_counter()
    with pytest.raises(BVHError, match="truncated"):
        read_bvh(_write(tmp_path, _sub("Frames: 2", "Frames: 10000000")))
    assert time.perf_counter() - t0 < 1.0


# ---------------------------------------------------------------------------------- fuzzing
def _valid_small() -> str:
    names = ["Hips", "Spine", "Head", "LeftUpLeg", "LeftFoot"]
    rot = Rotation.random(3 * 5, random_state=4).as_matrix().reshape(3, 5, 3, 3)
    offsets = np.array([[0, 90, 0], [0, 10, 0], [0, 50, 0], [10, -5, 0], [0, -80, 0]], dtype=float)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "v.bvh"
        write_bvh(p, names, [-1, 0, 1, 0, 3], offsets, rot, np.ones((3, 3)), fps=30.0)
        return p.read_text()


SEEDS = [TINY, _valid_small()]
TOKENS = ["{", "}", "JOINT", "ROOT", "End", "Site", "OFFSET", "CHANNELS", "MOTION", "Frames:", "Frame", "Time:",
          "6", "3", "7", "-1", "0", "99999999999", "1e308", "nan", "inf", "-", ".", "1.5", "Xrotation", "Zposition",
          "\n", "", "\t", "\x00", "é", "9" * 5000]


@st.composite
def mutated(draw) -> str:
    text = draw(st.sampled_from(SEEDS))
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["truncate", "byte", "token", "frames", "frametime", "dupline", "delline"]))
        if kind == "truncate":
            text = text[: draw(st.integers(0, len(text)))]
        elif kind == "byte" and text:
            i = draw(st.integers(0, len(text) - 1))
            text = text[:i] + draw(st.characters(codec="utf-8")) + text[i + 1:]
        elif kind == "token":
            toks = text.split(" ")
            i = draw(st.integers(0, len(toks) - 1))
            toks[i] = draw(st.sampled_from(TOKENS) | st.text(max_size=8))
            text = " ".join(toks)
        elif kind == "frames":
            n = draw(st.sampled_from([0, 1, 3, 4, 10**7, 10**7 + 1, 10**12, 2**64]))
            text = text.replace("Frames: 2", f"Frames: {n}").replace("Frames: 3", f"Frames: {n}")
        elif kind == "frametime":  # issue 14: absurd frame rates are refused (1..1000 fps)
            ft = draw(st.sampled_from(["3600", "1e300", "1e-300", "0.00028", "0.001", "1", "0", "-0.04"]))
            text = re.sub(r"Frame Time:[^\n]*", f"Frame Time: {ft}", text)
        else:
            lines = text.split("\n")
            i = draw(st.integers(0, len(lines) - 1))
            lines[i: i + 1] = [lines[i]] * 2 if kind == "dupline" else []
            text = "\n".join(lines)
    return text


@settings(max_examples=int(os.environ.get("FLOWREEL_FUZZ_EXAMPLES", "400")), deadline=1000, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(text=mutated(), gz=st.booleans())
def test_fuzz_valid_parse_or_bvherror(text: str, gz: bool, tmp_path: Path) -> None:
    data = text.encode("utf-8")
    p = tmp_path / ("f.bvh.gz" if gz else "f.bvh")
    p.write_bytes(gzip.compress(data) if gz else data)
    try:
        b = read_bvh(p)
    except BVHError as e:
        event("BVHError")
        assert e.path == str(p)
        assert e.line is None or 1 <= e.line <= text.count("\n") + 2
        return
    event("valid parse")
    n_ch = sum(len(j.channels) for j in b.joints)
    assert b.motion.shape == (b.n_frames, n_ch) and np.isfinite(b.motion).all()
    assert 1 <= len(b.joints) <= MAX_JOINTS and b.frame_time > 0 and math.isfinite(b.frame_time)
    assert 1e-3 <= b.frame_time <= 1.0 and (b.motion.size == 0 or np.abs(b.motion).max() <= 1e7)
    assert all(0 <= p_ < j for j, p_ in enumerate(b.parents.tolist()) if j)
    assert b.local_rotations().shape == (b.n_frames, len(b.joints), 3, 3)
    assert np.isfinite(b.local_translations()).all()
