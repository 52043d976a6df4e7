"""Dataset building: prompts, splits, resampling, mirroring, the cache and MotionWindows."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from flowcore.training import data as D
from flowcore.model import features as F

torch.set_num_threads(1)


# ----------------------------------------------------------------------------- prompts


def test_every_bandai_label_has_distinct_phrasings():
    cfg = yaml.safe_load((D.PROMPT_DIR / "bandai.yaml").read_text())
    assert len(cfg["contents"]) == 24 and len(cfg["styles"]) == 19  # datasets 2 (10 x 7) and 1 (16 x 15) share walk, run, normal, feminine, active
    seen = set()
    for content in cfg["contents"]:
        for style in cfg["styles"]:
            ps = D.bandai_prompts(content, style)
            assert len(ps) >= 9 and len(set(ps)) == len(ps)
            assert all(p == p.strip() and "  " not in p and "{" not in p for p in ps)
            seen.update(ps)
            if "left" in content:
                assert all("left" in p and "right" not in p for p in ps)
                assert all("right" in p and "left" not in p for p in D.bandai_prompts(content, style, mirrored=True))
    assert len(seen) > 24 * 19 * 9
    assert "a person walks forward in an exhausted way" in D.bandai_prompts("walk", "exhausted")
    assert "an elderly person waves with the left hand" in D.bandai_prompts("wave-left-hand", "elderly")
    with pytest.raises(D.InputError, match="bandai.yaml"):
        D.bandai_prompts("moonwalk", "normal")


def test_heldout_phrasings_never_reach_training():
    """The `heldout` phrasings (templates and words) of every label are absent from every training
    caption of every label: they measure the words people type, and choose the OOV threshold."""
    cfg = yaml.safe_load((D.PROMPT_DIR / "bandai.yaml").read_text())
    train = {p for c in cfg["contents"] for s in cfg["styles"] for p in D.bandai_prompts(c, s)}
    n = 0
    for c in cfg["contents"]:
        assert cfg["heldout"]["contents"].get(c), f"no held-out phrasing for {c}"
        for s in cfg["styles"]:
            ho = D.bandai_heldout_prompts(c, s)
            assert ho and not set(ho) & train
            n += len(ho)
    assert n > 24 * 19 * 4
    assert "a man walks backward sadly" in D.bandai_heldout_prompts("walk-back", "sad")
    assert "a person backs away sorrowfully" in D.bandai_heldout_prompts("walk-back", "sad")


def test_bandai_file_names_of_both_datasets():
    """Styles with hyphens (dataset 1's not-confident) parse; dataset 1's takes get a "b1-" key so they
    never collide with dataset 2's takes of the same label; the corpus is read back from the name."""
    m = D._BANDAI_RE.match("dataset-1_walk-back_not-confident_003.bvh.gz")
    assert m and (m["ds"], m["content"], m["style"], m["take"]) == ("1", "walk-back", "not-confident", "003")
    m = D._BANDAI_RE.match("dataset-2_raise-up-left-hand_elderly_012.bvh")
    assert m and (m["ds"], m["content"], m["style"]) == ("2", "raise-up-left-hand", "elderly")
    assert D.bandai_take_key("1", "003") == "b1-003" and D.bandai_take_key("2", "003") == "003"
    assert D.clip_corpus("bandai", "walk/happy/b1-003") == "bandai1"
    assert D.clip_corpus("bandai", "walk/happy/003") == "bandai2"
    assert D.clip_corpus("mixamo", "Aj/Idle") == "mixamo"


def test_mixamo_names_become_prompts():
    assert D.mixamo_base_name("Idle (1)") == "Idle"
    assert D.mixamo_base_name("Standing Torch Idle 02") == "Standing Torch Idle"
    assert D.mixamo_base_name("Troca 1") == "Troca"
    assert D.mixamo_base_name("Turn 90 Left") == "Turn 90 Left"  # angles stay
    assert D.clean_motion_name("Standing 1H Cast Spell 01") == "standing one-handed cast spell"
    assert D.clean_motion_name("Catwalk Walk Forward Arc 90L") == "catwalk walk forward arc 90 degrees to the left"
    assert D.clean_motion_name("KickUpSoccerball") == "kick up soccerball"
    ps = D.mixamo_prompts("Standing React Large From Left (1)")
    assert "a person reacts to a heavy hit from the left" in ps and "standing react large from left" in ps
    assert all("right" in p for p in D.mixamo_prompts("Standing React Large From Left", mirrored=True))
    assert D.mirror_text("Left hand, then the right; LEFT") == "Right hand, then the left; RIGHT"
    assert D.mirror_text("a bright light") == "a bright light"


@pytest.mark.data
def test_mixamo_descriptions_name_real_motions(data_root):
    names = {D.mixamo_base_name(p.name.split(".bvh")[0]) for p in (data_root / "mixamo").glob("*/*.bvh.gz")
             if p.parent.name != "tpose"}
    described = set(yaml.safe_load((D.PROMPT_DIR / "mixamo.yaml").read_text())["descriptions"])
    assert described <= names, sorted(described - names)  # no typo'd keys
    assert len(names - described - {"std_bvh", "Stroke Nodding"}) == 0


# ----------------------------------------------------------------------------- splits


def test_splits_are_deterministic_hashes():
    assert D.unit_hash("abc") == D.unit_hash("abc") and 0 <= D.unit_hash("abc") < 1
    takes = [D.bandai_split(c, s, f"{t:03d}") for c in ("walk", "run") for s in ("normal", "elderly") for t in range(300)]
    frac = {k: takes.count(k) / len(takes) for k in D.SPLITS}
    assert abs(frac["test"] - 0.10) < 0.03 and abs(frac["val"] - 0.05) < 0.02
    assert D.mixamo_split("Idle", "Goblin_m", ["Goblin_m"]) == "test"
    assert {D.mixamo_split("Idle", c, []) for c in ("Aj", "Kaya")} == {D.mixamo_split("Idle", "Aj", [])}


# ----------------------------------------------------------------------------- motion ops on real clips


def _load(path: Path):
    from flowcore.motion.loading import load_motion

    return load_motion(path, topology="flowreel22")


def _positions(m) -> np.ndarray:
    from flowcore.motion.kinematics import forward_kinematics

    _, p = forward_kinematics(torch.tensor(np.asarray(m.local_rot), dtype=torch.float64),
                              torch.tensor(np.asarray(m.root_pos), dtype=torch.float64),
                              torch.tensor(np.asarray(m.skeleton.offsets), dtype=torch.float64), list(m.skeleton.parents))
    return p.numpy()


def test_resample_60_to_30_picks_every_other_frame_and_interpolates_otherwise(data_root, mixamo_characters):
    m = _load(data_root / "mixamo" / mixamo_characters[0] / "Running.bvh.gz")
    assert m.fps == pytest.approx(60.0, rel=1e-3)
    r = m.resampled(30.0)
    T = m.local_rot.shape[0]
    assert r.fps == 30.0 and r.local_rot.shape[0] == (T - 1) // 2 + 1
    ratio = m.fps / 30.0
    idx = np.rint(np.arange(r.local_rot.shape[0]) * ratio).astype(int)
    if abs(ratio - 2.0) < 1e-9:
        assert np.allclose(r.local_rot, np.asarray(m.local_rot)[idx]) and np.allclose(r.root_pos, m.root_pos[idx])
    # 60 -> 40 fps: every other output frame lies halfway between two source frames
    h = m.resampled(m.fps * 2 / 3)
    P, Ph = _positions(m), _positions(h)
    assert np.allclose(Ph[::2], P[::3][: len(Ph[::2])], atol=1e-6)
    mid = 0.5 * (P[1:-1:3] + P[2::3][: len(P[1:-1:3])])
    n = min(len(Ph[1::2]), len(mid))
    assert np.abs(Ph[1::2][:n] - mid[:n]).max() < 2.0  # slerped pose close to the positional midpoint


def test_mirror_is_an_exact_reflection(bandai_files):
    m = _load(next(p for p in bandai_files if "wave-left-hand" in p.name))
    mm = D.mirror_motion(m)
    sigma = m.skeleton.mirror_map()
    P, Pm = _positions(m), _positions(mm)
    assert np.abs(Pm - P[:, sigma] * np.array([-1.0, 1.0, 1.0])).max() < 1e-6
    back = D.mirror_motion(mm)
    assert np.abs(_positions(back) - P).max() < 1e-6
    assert np.allclose(back.skeleton.offsets, m.skeleton.offsets)
    # the waving hand becomes the right hand: its height range moves to the right wrist
    lw, rw = m.skeleton.index("left_wrist"), m.skeleton.index("right_wrist")
    assert np.ptp(P[:, lw, 1]) > 2 * np.ptp(P[:, rw, 1])
    assert np.ptp(Pm[:, rw, 1]) > 2 * np.ptp(Pm[:, lw, 1])


# ----------------------------------------------------------------------------- the cache


@pytest.fixture(scope="module")
def small_cache(tmp_path_factory, data_root) -> Path:
    from flowcore.cli.main import main

    out = tmp_path_factory.mktemp("cache") / "small"
    rc = main(["data", "build", "--data-root", str(data_root), "--out", str(out), "--limit", "24",
               "--characters", "Aj,Kaya", "--holdout-characters", "Kaya", "--workers", "2", "--quiet"])
    assert rc == 0
    return out


def _clips(cache: Path) -> dict[str, np.ndarray]:
    with np.load(cache / "clips.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.data
def test_cache_arrays_are_consistent(small_cache):
    z = _clips(small_cache)
    C = len(z["clip_len"])
    lay = F.FeatureLayout(len(z["joint_names"]))
    assert z["features"].shape == (int(z["clip_len"].sum()), lay.D) and z["features"].dtype == np.float32
    assert np.isfinite(z["features"]).all()
    assert np.array_equal(z["clip_start"], np.concatenate([[0], np.cumsum(z["clip_len"])[:-1]]))
    assert z["skel_cond"].shape == (C, lay.D_ret) and z["offsets"].shape == (C, lay.J, 3)
    assert set(z["split"]) <= set(D.SPLITS) and set(z["source"]) == {"bandai", "mixamo"}
    assert float(z["fps"]) == 30.0
    # 24 Bandai clips + 24 motions on 2 characters
    assert (z["source"] == "bandai").sum() == 24 and set(z["character"][z["source"] == "mixamo"]) == {"Aj", "Kaya"}
    prompts = json.loads((small_cache / "prompts.json").read_text())
    assert len(prompts) == C and all(len(p) >= 2 and all(isinstance(s, str) and s for s in p) for p in prompts)
    # each clip's skeleton condition is that of its stored skeleton
    from flowcore.motion.topology import default_skeleton

    base = default_skeleton()
    for c in (0, C - 1):
        assert np.allclose(z["skel_cond"][c], F.skeleton_condition(base.with_offsets(z["offsets"][c])), atol=1e-3)
    summary = json.loads((small_cache / "summary.json").read_text())
    assert summary["clips"] == C and summary["frames"] == int(z["clip_len"].sum())
    assert sum(summary["splits"][s]["clips"] for s in D.SPLITS) == C
    assert summary["splits"]["test"]["characters"] and "Kaya" not in summary["splits"]["train"]["characters"]
    assert summary["feature_layout"]["D"] == lay.D and summary["build_seconds"] > 0


@pytest.mark.data
def test_cache_stats_are_sane(small_cache):
    z = _clips(small_cache)
    st = D.load_stats(small_cache)
    lay = F.FeatureLayout(len(z["joint_names"]))
    kinds = lay.kinds
    assert st["mean"].shape == (lay.D,) and st["std"].shape == (lay.D,)
    assert np.isfinite(st["mean"]).all() and (st["std"] > 0).all()
    for kind, floor in D.STD_FLOORS.items():
        assert (st["std"][kinds == kind] >= floor - 1e-12).all()
    c = kinds == "contact"
    assert np.allclose(st["mean"][c], 0.5) and np.allclose(st["std"][c], 0.5)
    train = np.concatenate([np.arange(s, s + n) for s, n, sp in zip(z["clip_start"], z["clip_len"], z["split"])
                            if sp == "train"])
    xn = (z["features"][train] - st["mean"]) / st["std"]
    cont = ~c & (st["raw_std"] > st["std"] * 0.999)  # channels not floored
    assert np.allclose(xn[:, cont].mean(0), 0, atol=1e-3) and np.allclose(xn[:, cont].std(0), 1, atol=1e-3)
    assert np.abs(xn).max() < 1e3  # floors prevent blow-ups
    # constant-by-construction channels (root ric x/z) normalise to exactly 0
    assert np.allclose(xn[:, lay.gen_ric.start], 0) and np.allclose(xn[:, lay.ret_pos_idx[0, 0]], 0)
    assert st["skel_mean"].shape == (lay.D_ret,) and (st["skel_std"] >= D.SKEL_STD_FLOOR).all()


@pytest.mark.data
def test_cache_splits_are_disjoint_by_take_motion_and_character(small_cache):
    z = _clips(small_cache)
    by_group = defaultdict(set)
    for g, sp, src in zip(z["group"], z["split"], z["source"]):
        by_group[(src, g)].add(sp)
    mixed = {k: v for k, v in by_group.items() if len(v) > 1}
    # a Mixamo motion may only be split by the held-out character (train/val motion -> test on Kaya)
    for (src, g), sps in mixed.items():
        assert src == "mixamo", (g, sps)
        rows = (z["group"] == g) & (z["character"] != "Kaya")
        assert len(set(z["split"][rows])) == 1
    assert set(z["split"][z["character"] == "Kaya"]) == {"test"}
    mx = z["source"] == "mixamo"
    # even a small (--limit) build has every split, for Bandai and for Mixamo motions
    assert set(z["split"][mx & (z["character"] == "Aj")]) == set(D.SPLITS) and set(z["split"][~mx]) == set(D.SPLITS)
    summary = json.loads((small_cache / "summary.json").read_text())
    assert summary["mixamo"]["test_clips_unseen_character_and_motion"] >= 1
    # the Bandai split unit is the take: the group is content/style/take and every take is one clip
    assert len(set(z["group"][~mx])) == (~mx).sum()


@pytest.mark.data
def test_motion_windows_masks_crops_and_determinism(small_cache):
    z = _clips(small_cache)
    st = D.load_stats(small_cache)
    W = 120
    ds = D.MotionWindows(small_cache, "train", W, seed=1)
    assert len(ds) >= (z["split"] == "train").sum()
    short = [i for i in range(len(ds)) if z["clip_len"][ds.clip_of[i]] < W]
    long = [i for i in range(len(ds)) if z["clip_len"][ds.clip_of[i]] > W]
    assert short and long
    for i in (short[0], long[0]):
        it = ds[i]
        c = it["clip"]
        L = int(z["clip_len"][c])
        assert it["x"].shape == (W, ds.D) and it["x"].dtype == torch.float32 and it["mask"].dtype == torch.bool
        n = min(L, W)
        assert it["mask"][:n].all() and not it["mask"][n:].any()
        assert (it["x"][n:] == 0).all()
        s0 = int(z["clip_start"][c]) + it["start"]
        ref = (z["features"][s0:s0 + n] - st["mean"]) / st["std"]
        assert np.allclose(it["x"][:n].numpy(), ref, atol=1e-4)
        assert it["prompt"] in json.loads((small_cache / "prompts.json").read_text())[c]
        assert torch.allclose(it["skel"], torch.from_numpy(((z["skel_cond"][c] - st["skel_mean"]) / st["skel_std"])
                                                           .astype(np.float32)), atol=1e-5)
        assert torch.isfinite(it["x"]).all()
    # same seed and access order -> same data; revisits and other seeds differ
    a = [D.MotionWindows(small_cache, "train", W, seed=1)[i] for i in long[:3]]
    b = [D.MotionWindows(small_cache, "train", W, seed=1)[i] for i in long[:3]]
    for u, v in zip(a, b):
        assert u["start"] == v["start"] and u["prompt"] == v["prompt"] and torch.equal(u["x"], v["x"])
    ds2 = D.MotionWindows(small_cache, "train", W, seed=1)
    first = [ds2[i]["start"] for i in long]
    again = [ds2[i]["start"] for i in long]
    other = [D.MotionWindows(small_cache, "train", W, seed=2)[i]["start"] for i in long]
    assert first != again or len(long) == 1
    assert first != other
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert batch["x"].shape == (4, W, ds.D) and len(batch["prompt"]) == 4
    assert len(D.MotionWindows(small_cache, "test", W, seed=0)) > 0
    with pytest.raises(D.InputError):
        D.MotionWindows(small_cache, "holdout", W)


@pytest.mark.data
def test_oversample_multiplies_the_windows_of_one_corpus(small_cache):
    """`oversample: {mixamo: 3}` draws each Mixamo clip's windows 3x as often; others are unchanged."""
    base = D.MotionWindows(small_cache, "train", 120, seed=0)
    over = D.MotionWindows(small_cache, "train", 120, seed=0, oversample={"mixamo": 3})
    corpus = lambda ds, c: str(ds.source[c])  # noqa: E731
    for ds in (base, over):
        ds.count = {k: int(sum(corpus(ds, c) == k for c in ds.clip_of)) for k in ("bandai", "mixamo")}
    assert base.count["mixamo"] > 0 and base.count["bandai"] > 0
    assert over.count["bandai"] == base.count["bandai"]
    assert over.count["mixamo"] == pytest.approx(3 * base.count["mixamo"], rel=0.2)
    with pytest.raises(D.InputError, match="unknown corpora"):
        D.MotionWindows(small_cache, "train", 120, oversample={"cmu": 2})


@pytest.mark.data
def test_mirror_build_swaps_prompts_and_keeps_splits(tmp_path, data_root):
    out = tmp_path / "mirror"
    summary = D.build_cache(data_root, out, limit=3, mirror=True, workers=1, characters=["Aj"], progress=False)
    assert summary["mirror"] == ["bandai", "mixamo"]
    z = _clips(out)
    prompts = json.loads((out / "prompts.json").read_text())
    assert z["mirrored"].sum() == len(z["mirrored"]) // 2 == summary["clips"] // 2
    for i in np.flatnonzero(~z["mirrored"]):
        j = int(np.flatnonzero(z["mirrored"] & (z["name"] == z["name"][i]) & (z["character"] == z["character"][i]))[0])
        assert z["split"][j] == z["split"][i] and z["clip_len"][j] == z["clip_len"][i]
        assert prompts[j] == [D.mirror_text(p) for p in prompts[i]]
        assert np.allclose(z["offsets"][j][:, 0].sum(), -z["offsets"][i][:, 0].sum(), atol=1e-3)


def test_build_rejects_a_missing_data_root(tmp_path):
    with pytest.raises(D.InputError, match="data root"):
        D.build_cache(tmp_path / "nope", tmp_path / "out", progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(D.InputError, match="no motion files"):
        D.build_cache(tmp_path / "empty", tmp_path / "out", progress=False)
