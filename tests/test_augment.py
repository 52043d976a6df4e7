"""Skeleton augmentation (flowcore.training.augment) on real clips, and fine-tuning a model with it.

The augmented window must be what Copy delivers on the new body: same rotations, root scaled by the
hip-height ratio, positions by FK, and a skeleton condition that is the new body's."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from flowcore.model import checkpoint as ckpt
from flowcore.training import train as T
from flowcore.training.augment import SkeletonAugment, augment_features, bone_type, random_offsets
from flowcore.training.data import MotionWindows, build_cache, load_stats
from flowcore.model.features import FeatureLayout, decode_ret_fk, skeleton_condition
from flowcore.motion.topology import load_topology

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]
LAY = FeatureLayout(22)


@pytest.fixture(scope="module")
def cache(data_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cache") / "aug"
    build_cache(data_root, out, limit=2, characters=["Aj", "Kaya"], workers=1, progress=False)
    return out


def _clip(cache: Path, c: int, n: int = 140):
    z = np.load(cache / "clips.npz")
    body = load_topology().skeleton(z["offsets"][c].astype(np.float64), name=str(z["character"][c]))
    s0 = int(z["clip_start"][c])
    return z["features"][s0:s0 + min(n, int(z["clip_len"][c]))].astype(np.float64), body, z["skel_cond"][c]


def test_bone_types_pair_left_and_right():
    assert bone_type("LeftForeArm") == bone_type("RightForeArm") == "ForeArm"
    assert bone_type("Spine1") == "Spine1"


def test_random_offsets_are_symmetric_and_in_range(cache):
    _, body, _ = _clip(cache, 0)
    aug = SkeletonAugment(limb=(0.8, 1.25), global_=(1.0, 1.0))
    off = random_offsets(body, np.random.default_rng(3), aug)
    base = np.asarray(body.offsets)
    f = np.linalg.norm(off, axis=1)[1:] / np.linalg.norm(base, axis=1)[1:]
    assert np.all(f > 0.8 - 1e-9) and np.all(f < 1.25 + 1e-9) and np.ptp(f) > 0.05
    names = body.joint_names
    for j, n in enumerate(names):
        if n.startswith("Left"):
            k = names.index("Right" + n[4:])
            assert f[j - 1] == pytest.approx(f[k - 1])


def test_same_body_round_trips_and_global_scale_is_invisible(cache):
    """Re-encoding on the same offsets reproduces the cached frames (away from the crop's ends), and a
    global scaling changes nothing in hip-height units."""
    x, body, S = _clip(cache, 0)
    same, S_same = augment_features(x, body, np.asarray(body.offsets))
    mid = slice(16, len(same) - 16)
    assert np.abs(same[mid, :LAY.D_gen - 4] - x[:-1][mid, :LAY.D_gen - 4]).max() < 2e-3
    assert np.abs(S_same - S).max() < 1e-5
    big, S_big = augment_features(x, body, np.asarray(body.offsets) * 2.5)
    assert np.abs(big - same).max() < 1e-4 and np.abs(S_big - S_same).max() < 1e-5


def test_new_body_keeps_rotations_and_changes_positions(cache):
    x, body, S = _clip(cache, 1)
    off = random_offsets(body, np.random.default_rng(0), SkeletonAugment(limb=(0.7, 1.4), global_=(1, 1)))
    new, S_new = augment_features(x, body, off)
    new_body = body.with_offsets(off)
    np.testing.assert_allclose(S_new, skeleton_condition(new_body), atol=1e-6)
    assert np.abs(S_new - S).max() > 0.02
    a = decode_ret_fk(x[:-1, LAY.D_gen:], body, x_gen=x[:-1, :LAY.D_gen])
    b = decode_ret_fk(new[:, LAY.D_gen:], new_body, x_gen=new[:, :LAY.D_gen])
    mid = slice(16, len(new) - 16)
    np.testing.assert_allclose(b.local_rot[mid], a.local_rot[mid], atol=1e-2)  # rotations copied (< 0.6 deg)
    ratio = new_body.hip_height() / body.hip_height()
    np.testing.assert_allclose(b.root_pos[mid, 1], a.root_pos[mid, 1] * ratio, atol=0.05)  # cm, Copy's root
    pos = lambda m: np.asarray(m.positions())  # noqa: E731
    assert np.abs(pos(b)[mid] - pos(a)[mid] * ratio).max() > 1.0  # proportions changed (cm)


def test_dataset_augments_a_share_of_windows_deterministically(cache):
    plain = MotionWindows(cache, "train", 60, seed=1)
    aug = MotionWindows(cache, "train", 60, seed=1, augment=SkeletonAugment(p=0.5))
    changed = 0
    for i in range(len(plain)):
        a, b, b2 = plain.item(i, 0), aug.item(i, 0), aug.item(i, 0)
        assert a["start"] == b["start"] and a["prompt"] == b["prompt"]  # same crop and phrasing
        assert torch.equal(b["x"], b2["x"]) and torch.equal(b["skel"], b2["skel"])  # pure function of (i, draw)
        if not torch.equal(a["skel"], b["skel"]):
            changed += 1
            assert b["x"].shape == a["x"].shape and torch.isfinite(b["x"]).all()
            assert int(b["mask"].sum()) >= int(a["mask"].sum()) - 1
        else:
            assert torch.equal(a["x"], b["x"])
    assert 0 < changed < len(plain)


def test_fine_tune_from_a_model_with_augmentation(cache, tmp_path):
    """init_from starts from the model's weights and normalisation; augmented training runs and learns."""
    base = tmp_path / "base"
    T.train(T.load_config(REPO / "configs" / "tiny.yaml", [f"data={cache}", f"out={base}", "steps=4"]), progress=False)
    # a model whose statistics differ from this cache's (as the shipped model's differ from a new cache's)
    other = tmp_path / "other"
    other.mkdir()
    side = ckpt.read_json(base / "checkpoint" / ckpt.MODEL_SIDECAR)
    side["normalization"]["mean"] = [v + 0.01 for v in side["normalization"]["mean"]]
    (other / ckpt.MODEL_SIDECAR).write_text(json.dumps(side))
    shutil.copy(base / "checkpoint" / ckpt.MODEL_WEIGHTS, other / ckpt.MODEL_WEIGHTS)
    stats = side["normalization"]
    ft = tmp_path / "ft"
    cfg = T.load_config(REPO / "configs" / "tiny.yaml", [
        f"data={cache}", f"out={ft}", "steps=3", "lr=1e-9", "warmup=0", f"init_from={other}",
        "skeleton_augment.p=1.0"])
    comp = T.build_components(cfg)
    np.testing.assert_allclose(comp.dataset.mean, np.asarray(stats["mean"], np.float32))
    assert not np.allclose(comp.dataset.mean, load_stats(cache)["mean"].astype(np.float32))
    T.train(cfg, progress=False)
    w0 = ckpt.read_tensors(other / ckpt.MODEL_WEIGHTS)
    w1 = ckpt.read_tensors(ft / "checkpoint" / ckpt.MODEL_WEIGHTS)
    # a near-zero learning rate: the fine-tuned weights are the initial ones to within the tiny steps
    assert max(float((w0[k] - w1[k]).abs().max()) for k in w0) < 1e-4
    side = ckpt.read_json(ft / "checkpoint" / ckpt.MODEL_SIDECAR)
    assert side["normalization"]["mean"] == stats["mean"]
    assert side["train_config"]["skeleton_augment"]["p"] == 1.0
    with pytest.raises(Exception, match="init_from"):
        T.train(T.load_config(REPO / "configs" / "tiny.yaml", [
            f"data={cache}", f"out={tmp_path / 'bad'}", "steps=1", f"init_from={REPO / 'flowcore/assets/default_model'}"]),
            progress=False)
