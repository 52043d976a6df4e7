"""The three evaluations: the Copy baseline and the retargeting error convention on real Mixamo
pairs, DTW and inpainting, and `flowreel eval generation/retarget/edit` end to end on a tiny checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from flowcore.base.errors import InputError
from flowcore.evaluation import common, editing, retargeting
from flowcore.evaluation.evaluator import CacheView
from flowcore.motion.baselines import copy_retarget

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_cache(data_root, tmp_path_factory) -> Path:
    """6 Bandai clips + 6 Mixamo motions on Aj and Kaya (one test and one val motion on both)."""
    from flowcore.training.data import build_cache

    out = tmp_path_factory.mktemp("evalcache") / "tiny"
    build_cache(data_root, out, limit=6, characters=["Aj", "Kaya"], workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def view(tiny_cache) -> CacheView:
    return CacheView(tiny_cache)


# ----------------------------------------------------------------------------- retargeting pieces


def test_copy_is_identity_on_own_skeleton_and_exact_on_same_character(view):
    c = int(view.clips("test", ["mixamo"])[0])
    src = common.clip_motion(view, c, frames=60)
    cp = copy_retarget(src, src.skeleton)
    assert cp.meta["root_scale"] == 1.0
    assert np.array_equal(cp.positions(), src.positions())  # bit-identical, not just close
    gt = common.clip_motion(view, c, frames=60)
    err = retargeting.retarget_errors(cp.positions(), gt.positions(), gt.skeleton, cp.contacts, gt.contacts, view.fps)
    assert err["mse"] == 0.0 and err["contact_acc"] == 1.0 and err["frame_contact_acc"] == 1.0
    assert err["bone_err"] < 1e-9


def test_copy_between_characters_has_error_and_scales_the_root(view):
    pairs = retargeting.mixamo_pairs(view, "test", None)
    assert pairs and all(view.name[a] == view.name[t] and view.character[a] != view.character[t] for a, t in pairs)
    a, t = pairs[0]
    src, gt = common.clip_motion(view, a, frames=60), common.clip_motion(view, t, frames=60)
    cp = copy_retarget(src, gt.skeleton)
    ratio = gt.skeleton.hip_height() / src.skeleton.hip_height()
    assert abs(ratio - 1.0) > 0.02  # Aj and Kaya differ in size
    start = src.root_pos[0] * [1, 0, 1]  # the path is scaled about the start; heights about the floor
    assert np.allclose(cp.root_pos, (src.root_pos - start) * ratio + start)
    assert np.allclose(cp.root_pos[0, [0, 2]], src.root_pos[0, [0, 2]])
    err = retargeting.retarget_errors(cp.positions(), gt.positions(), gt.skeleton, cp.contacts, gt.contacts, view.fps)
    # Mixamo's own retarget is close to Copy (reference notes: median ~0.5 x10^3), but not equal
    print(f"Copy {view.character[a]} -> {view.character[t]} '{view.name[t]}': MSE x10^3 {err['mse']:.3f}, "
          f"skate {err['skate']:.2f} cm/s, contact acc {err['contact_acc']:.3f}")
    assert 1e-4 < err["mse"] < 20.0
    # the error ignores where the clip starts on the floor plane and where each motion's floor is
    shifted = cp.positions() + np.array([13.0, 2.5, -7.0])
    err2 = retargeting.retarget_errors(shifted, gt.positions(), gt.skeleton, None, None, view.fps)
    assert err2["mse"] == pytest.approx(err["mse"], rel=1e-9, abs=1e-12)
    # a real difference (a constant forward offset after the first frame) is counted
    moved = cp.positions().copy()
    moved[1:, :, 2] += 5.0
    assert retargeting.retarget_errors(moved, gt.positions(), gt.skeleton, None, None, view.fps)["mse"] > err["mse"]


def test_val_pairs_do_not_use_test_clips(view):
    val = retargeting.mixamo_pairs(view, "val", None, exclude_source_splits=("test",))
    assert val and all(view.split[t] == "val" and view.split[a] != "test" for a, t in val)


# ----------------------------------------------------------------------------- editing pieces


def test_dtw_identity_and_time_shift():
    t = np.linspace(0, 2 * np.pi, 50)
    a = np.stack([np.sin(t), np.cos(t)], 1) * 30.0
    cost, path = editing.dtw(a, a)
    assert cost == 0.0 and np.array_equal(path[:, 0], path[:, 1])
    b = np.concatenate([np.repeat(a[:1], 6, 0), a[:-6]])  # the same path, 6 frames late
    cost_b, path_b = editing.dtw(a, b)
    frame_aligned = np.linalg.norm(a - b, axis=1).mean()
    assert cost_b < 0.2 * frame_aligned  # DTW forgives the delay ...
    offset = np.abs(path_b[:, 0] - path_b[:, 1]).mean()
    assert 3.0 < offset <= 6.0  # ... and the path shows it (timing = offset / fps)


def test_edit_specs_cover_style_and_hand_families(view):
    specs = editing.edit_specs(view, "train", None)
    fams = {s.family for s in specs}
    assert "style" in fams
    for s in specs:
        assert s.candidates[s.target_index] == s.target_prompt != s.source_prompt == s.candidates[s.source_index]
        assert len(s.candidates) == (7 if s.family == "style" else 3)
    hand = [s for s in specs if s.family == "hand"]
    for s in hand:
        assert ("left" in s.source_prompt) != ("left" in s.target_prompt) or ("both" in s.source_prompt) != \
            ("both" in s.target_prompt)


# ----------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def tiny_checkpoint(tiny_cache, tmp_path_factory) -> Path:
    from flowcore.training import train as T

    out = tmp_path_factory.mktemp("evalck") / "run"
    cfg = T.load_config(REPO / "configs" / "tiny.yaml", [f"data={tiny_cache}", f"out={out}", "steps=6",
                                                         "log_every=3", "checkpoint_every=6", "eval_every=0"])
    T.train(cfg, progress=False)
    return out / "checkpoint"


def test_inpainting_keeps_the_known_channels(tiny_checkpoint, view):
    eng = common.load_engine(tiny_checkpoint)  # kept for the commands below (same process)
    c = int(view.clips("train", ["bandai"])[0])
    f = view.clip_features(c, 40)
    x, fm = common.pad_batch(eng, [f])
    sk = view.skeleton(c)
    known = torch.from_numpy(editing.known_channels(view.layout, sk, "hand"))
    assert known[:4].all() and not known[view.layout.gen_rot6d.start + 6 * sk.index("left_wrist")]
    cond = eng.condition(["a person waves with the right hand"], [sk])
    y = editing.inpaint_sample(eng.model, cond, x, known, fm, steps=4, w_text=2.0, w_skel=1.0, seed=0)
    assert torch.equal(y[..., known], x[..., known])
    assert not torch.allclose(y[..., ~known], x[..., ~known])
    # the kept channels pin the decoded lower body and root path to the source's
    pos_src = common.clip_motion(view, c, f).positions()
    pos_out = eng.decode(y[0], sk, {}).positions()
    pres = editing.preservation(pos_src, pos_out, sk, view.fps, "hand")
    print(f"inpainting (4 steps, tiny model): {pres}")
    assert pres["root_dtw_cm"] < 1e-3 and pres["lower_body_cm"] < 1e-3


def _png_ok(path: Path) -> None:
    from PIL import Image

    im = np.asarray(Image.open(path).convert("L"), dtype=np.float64)
    assert im.shape[0] > 200 and im.shape[1] > 400 and im.std() > 5  # a real drawing, not a blank canvas


def test_eval_commands_end_to_end(tiny_cache, tiny_checkpoint, data_root, tmp_path, capsys):
    """train-evaluator, generation, retarget and edit through the CLI, with --limit, on real clips."""
    from flowcore.cli.main import main

    cache_args = ["--data", str(tiny_cache), "--threads", "1", "--quiet"]
    ev = tmp_path / "ev"
    assert main(["eval", "train-evaluator", *cache_args, "--out", str(ev), "--steps", "10", "--batch-size", "8",
                 "--d-model", "32", "--layers", "1"]) == 0
    out = tmp_path / "eval"
    ck = str(tiny_checkpoint)
    assert main(["eval", "generation", *cache_args, "--out", str(out), "--checkpoint", ck, "--ablation", ck,
                 "--evaluator", str(ev), "--split", "train", "--limit", "6", "--repeats", "3", "--steps", "3",
                 "--mm-prompts", "2", "--mm-samples", "2", "--batch", "4"]) == 0
    g = json.loads((out / "generation.json").read_text())
    assert [r["kind"] for r in g["rows"]] == ["real", "checkpoint", "checkpoint", "retrieval"]
    for r in g["rows"]:
        for k in ("R@1", "R@2", "R@3", "FID", "diversity", "multimodality", "clip_score"):
            assert set(r[k]) == {"mean", "ci95", "n"}, (r["label"], k)
        assert 0.0 <= r["R@1"]["mean"] <= r["R@2"]["mean"] <= r["R@3"]["mean"] <= 1.0
    assert g["clips"] == 6 and g["settings"]["steps"] == 3 and g["machine"]["cpus"]
    assert g["rows"][1]["FID"]["mean"] > 0 and g["rows"][3]["multimodality"]["mean"] == 0.0
    md = (out / "generation.md").read_text()
    assert "| Method | R@1" in md and "nearest-neighbour" in md and "ours without joint attention" in md

    assert main(["eval", "retarget", "--protocol", "cache", *cache_args, "--out", str(out), "--checkpoint", ck,
                 "--limit", "2", "--val-limit", "2", "--steps", "5", "--taus", "0.1,0.3", "--presets", "tall,child",
                 "--preset-sources", "1", "--batch", "4"]) == 0
    r = json.loads((out / "retarget_cache.json").read_text())
    assert r["pairs"] == 2 and r["val_pairs"] >= 1 and r["chosen_tau"] in (0.1, 0.3)
    assert set(r["sweep"]) == {"0.1", "0.3"} and "lowest mean FK MSE" in r["chosen_by"]
    main_rows = r["main"]
    assert list(main_rows)[:5] == ["Copy", "Copy + foot IK", "Ours, direct position decode", "Ours, via FK",
                                   "Ours + post-processing"]
    for name, d in main_rows.items():
        assert {"mean", "median"} <= set(d["mse"]) and d["mse"]["n"] == 2, name
        assert {"skate", "contact_acc", "frame_contact_acc", "contact_acc_pos", "frame_contact_acc_pos"} <= set(d), name
    assert main_rows["Ours, via FK"]["bone_err"]["mean"] < 1e-6  # FK decode: bone lengths by construction
    pr = r["presets"]["per_preset"]
    assert set(pr) == {"tall", "child"} and pr["child"]["fk"]["bone_err"]["mean"] < 1e-6
    assert pr["child"]["direct"]["bone_err"]["mean"] > pr["child"]["fk"]["bone_err"]["mean"]
    md = (out / "retarget_cache.md").read_text()
    assert "MSE ×10³" in md and "mean / median" in md and "| 10" in md and "| 30" in md

    # the user protocol with the model: BVH pairs, tau_min chosen on val, ours as api.retarget returns it
    assert main(["eval", "retarget", "--data-root", str(data_root), "--out", str(out), "--checkpoint", ck,
                 "--threads", "1", "--quiet", "--pairs", "2", "--baseline-pairs", "2", "--val-pairs", "2",
                 "--taus", "0.8,0.9", "--steps", "2", "--max-seconds", "1.9"]) == 0
    u = json.loads((out / "retarget.json").read_text())
    assert u["protocol"] == "user" and u["ours_pairs"] == 2 and u["chosen_tau"] in (0.8, 0.9)
    assert set(u["val_sweep"]) <= {"0.8", "0.9"} and u["settings"]["steps"] == 2
    ours = [row for row in u["rows"] if row["ours_subset"]]
    assert len(ours) == 2 and all(row["seconds"] <= 1.9 for row in ours)
    for row in ours:  # the output covers the whole clip, in the world frame (scored without re-flooring)
        if "error" not in row:
            assert {"fk", "post"} <= set(row) and row["fk"]["frames_out"] >= row["frames"] - 2
    if not u["ours_failed"]:
        assert set(u["ours_subset"]) == {"copy", "copy_ik", "copy_floor", "rule", "fk", "post"}
        assert 0.0 <= u["ours_subset"]["fk"]["win_vs_copy"]["win"] <= 1.0 and u["cost"]["fk"]["s_per_pair"] > 0
    assert "tau_min sweep" in (out / "retarget.md").read_text()

    assert main(["eval", "edit", *cache_args, "--out", str(out), "--checkpoint", ck, "--evaluator", str(ev),
                 "--split", "train", "--limit", "4", "--steps", "4", "--gen-steps", "3", "--taus", "0.1,0.5",
                 "--batch", "4"]) == 0
    e = json.loads((out / "edit.json").read_text())
    assert e["edits"] == 4 and e["families"]
    for d in e["families"].values():
        assert set(d["methods"]) == {"source (unedited)", "FlowEdit tau_min=0.1", "FlowEdit tau_min=0.5",
                                     "regenerate (target prompt)", "MDM-style inpainting"}
        src = d["methods"]["source (unedited)"]
        assert src["root_dtw_cm"]["mean"] == 0.0 and src["timing_s"]["mean"] == 0.0
        assert 0.0 <= d["methods"]["FlowEdit tau_min=0.1"]["edit_acc"]["mean"] <= 1.0
        assert d["methods"]["MDM-style inpainting"]["root_dtw_cm"]["mean"] < 1e-3  # root path kept
    assert (out / "edit.md").read_text().count("| Method | Edit acc") == len(e["families"])
    _png_ok(out / "edit_tradeoff.png")
    capsys.readouterr()


# ----------------------------------------------------------------------------- retargeting, user protocol


@pytest.fixture(scope="module")
def mixamo_specs(data_root):
    from flowcore.training.data import find_mixamo

    return find_mixamo(data_root)


@pytest.fixture(scope="module")
def user_pair(data_root, mixamo_specs):
    """(Copy output, ground truth, target T-pose skeleton) of one real test pair, as a user loads them."""
    from flowcore.model.api import resolve_skeleton
    from flowcore.motion.loading import load_motion

    pairs, _ = retargeting.user_pairs(mixamo_specs, "test")
    p = next(q for q in pairs if q.frames <= 200)
    src = load_motion(p.source_path, topology="flowreel22")
    gt = load_motion(p.target_path, topology="flowreel22")
    tpose = resolve_skeleton(str(data_root / "mixamo" / p.target), src.skeleton)
    return copy_retarget(src, tpose), gt, tpose


def test_user_pairs_come_from_the_bvh_files(mixamo_specs):
    pairs, skipped = retargeting.user_pairs(mixamo_specs, "test")
    print(f"{len(pairs)} test pairs, {len(skipped)} left out (length): {skipped}")
    assert len(pairs) > 600 and len({p.key for p in pairs}) == len(pairs)
    split = {(s.name, s.character): s.split for s in mixamo_specs}
    for p in pairs:
        assert p.source != p.target and split[(p.motion, p.target)] == "test" and p.fps == 60.0
        assert retargeting.bvh_header(p.source_path) == retargeting.bvh_header(p.target_path) == (p.frames, p.fps)
    assert all(s["source_frames"] != s["target_frames"] for s in skipped)
    assert {"unseen motion", "unseen character", "unseen motion + character"} <= {p.stratum for p in pairs}
    sub = retargeting.stratified_subset(pairs, 200)
    assert len(sub) == 200 and sub == retargeting.stratified_subset(pairs, 200)  # deterministic
    assert [p for p in pairs if p in sub] == sub  # keeps the hash order
    assert {"unseen motion", "unseen character"} <= {p.stratum for p in sub}
    assert {p.target for p in sub if p.stratum == "unseen character"} == {"Goblin_m"}
    val, _ = retargeting.user_pairs(mixamo_specs, "val", exclude_source_splits=("test",))
    assert val and all(split[(p.motion, p.source)] != "test" for p in val)


def test_user_copy_onto_its_own_character_scores_exactly_zero(data_root, mixamo_specs):
    from flowcore.model.api import resolve_skeleton
    from flowcore.motion.loading import load_motion

    spec = next(s for s in mixamo_specs if s.split == "test")
    src = load_motion(spec.path, topology="flowreel22")
    tpose = resolve_skeleton(str(data_root / "mixamo" / spec.character), src.skeleton)
    row = retargeting.score_user(copy_retarget(src, tpose), src, tpose)
    assert row["mse"] == 0.0 and row["mse_root"] == 0.0 and row["mse_body"] == 0.0 and row["mse_old"] == 0.0
    assert row["contact_acc"] == 1.0 and row["frame_contact_acc"] == 1.0 and row["bone_err"] < 1e-9
    assert row["frames_out"] == src.n_frames and row["root_dy_cm"] == 0.0


def test_user_protocol_does_not_refloor(user_pair):
    """Lifting the output 5 cm is an error a user sees: with SAN's mean over (T, J, xyz), a y-only
    offset d adds (2 d mean(dy) + d^2) / 3 / height^2 (x10^3); on an exact output that is
    (5 / height)^2 / 3 x10^3. The old protocol (own floor) does not see it at all."""
    cp, gt, tpose = user_pair
    h = tpose.height()
    exact = retargeting.user_retarget_errors(gt.positions() + [0.0, 5.0, 0.0], gt.positions(), tpose, None, None, gt.fps)
    assert exact["mse"] == pytest.approx(1e3 * 25.0 / 3.0 / h ** 2, rel=1e-9)
    assert exact["root_dy_cm"] == pytest.approx(5.0) and exact["feet_dy_cm"] == pytest.approx(5.0)
    pred = cp.positions()
    base = retargeting.user_retarget_errors(pred, gt.positions(), tpose, None, None, gt.fps)
    up = retargeting.user_retarget_errors(pred + [0.0, 5.0, 0.0], gt.positions(), tpose, None, None, gt.fps)
    dy = (retargeting.align_first_root_xz(pred, gt.positions()) - gt.positions())[..., 1].mean()
    assert up["mse"] - base["mse"] == pytest.approx(1e3 * (10.0 * dy + 25.0) / 3.0 / h ** 2, rel=1e-7)
    assert up["mse"] != pytest.approx(base["mse"])
    old = retargeting.retarget_errors(pred, gt.positions(), tpose, None, None, gt.fps)["mse"]
    old_up = retargeting.retarget_errors(pred + [0.0, 5.0, 0.0], gt.positions(), tpose, None, None, gt.fps)["mse"]
    assert old_up == pytest.approx(old, rel=1e-9)  # re-flooring hides it


def test_user_protocol_aligns_only_the_first_frame_root_xz(user_pair):
    cp, gt, tpose = user_pair
    pred, g = cp.positions(), gt.positions()
    base = retargeting.user_retarget_errors(pred, g, tpose, cp.contacts, gt.contacts, gt.fps)
    shifted = retargeting.user_retarget_errors(pred + [13.0, 0.0, -7.0], g, tpose, cp.contacts, gt.contacts, gt.fps)
    for k in ("mse", "mse_root", "mse_body", "skate", "contact_acc_pos"):
        assert shifted[k] == pytest.approx(base[k], rel=1e-9, abs=1e-12), k
    a = retargeting.align_first_root_xz(pred + [13.0, 2.0, -7.0], g)
    assert np.allclose(a[0, 0, [0, 2]], g[0, 0, [0, 2]]) and np.allclose(a[..., 1], pred[..., 1] + 2.0)
    moved = pred.copy()
    moved[1:, :, 2] += 5.0  # a real drift after the first frame is counted
    assert retargeting.user_retarget_errors(moved, g, tpose, None, None, gt.fps)["mse"] > base["mse"]
    with pytest.raises(ValueError):
        retargeting.user_retarget_errors(pred[:-1], g, tpose, None, None, gt.fps)


def test_user_output_must_cover_the_clip(user_pair):
    cp, gt, tpose = user_pair
    short = retargeting._head(cp, gt.n_frames // 2)
    with pytest.raises(InputError, match="does not cover the clip"):
        retargeting.score_user(short, gt, tpose)
    half = cp.resampled(30.0)  # another frame rate is compared on the ground truth's clock
    row = retargeting.score_user(half, gt, tpose, old=False)
    assert row["fps_out"] == 30.0 and row["mse"] < 1.0 + retargeting.score_user(cp, gt, tpose, old=False)["mse"]


def test_win_rate_on_a_hand_made_set():
    w = retargeting.win_rate([1.0, 2.0, 3.0, float("nan"), 0.5], [2.0, 2.0, 1.0, 1.0, 1.0])
    assert w == {"win": 0.5, "tie": 0.25, "n": 4}
    assert retargeting.win_rate([], [])["n"] == 0
    rows = [{"stratum": "unseen motion", "copy": {"mse": c}, "fk": {"mse": f}}
            for c, f in ((1.0, 0.5), (2.0, 3.0), (4.0, 1.0))]
    s = retargeting._summaries(rows, ("copy", "fk"))
    assert s["fk"]["win_vs_copy"]["win"] == pytest.approx(2 / 3) and s["copy"]["win_vs_copy"]["tie"] == 1.0
    m = s["fk"]["metrics"]["mse"]
    assert (m["mean"], m["median"], m["max"], m["n"]) == (1.5, 1.0, 3.0, 3)
    assert m["p90"] == pytest.approx(np.percentile([0.5, 1.0, 3.0], 90))


def test_eval_retarget_user_baselines_cli(data_root, tmp_path, capsys):
    from flowcore.cli.main import main

    out = tmp_path / "ev"
    assert main(["eval", "retarget", "--data-root", str(data_root), "--no-ours", "--baseline-pairs", "6",
                 "--out", str(out), "--threads", "1", "--quiet"]) == 0
    r = json.loads((out / "retarget.json").read_text())
    assert r["protocol"] == "user" and r["pairs"] == 6 and len(r["rows"]) == 6 and r["pairs_total"] > 600
    assert set(r["all_pairs"]) == {"copy", "copy_ik", "copy_floor", "rule"} and r["ours_pairs"] == 0
    for row in r["rows"]:
        assert row["copy"]["frames_out"] == row["frames"] and row["copy"]["mse_old"] is not None
    c = r["all_pairs"]["copy"]["metrics"]["mse"]
    assert c["n"] == 6 and c["median"] <= c["p90"] <= c["max"]
    assert r["clip_stats"]["clips_over_4s"] > 0 and r["cost"]["copy_ik"]["s_per_motion_s"] > 0
    # the floor step lowers the error on these real pairs: the mean over the 6 pairs, and no pair
    # gets more than 10% worse
    f = r["all_pairs"]["copy_floor"]["metrics"]["mse"]
    assert f["mean"] < c["mean"]
    assert all(row["copy_floor"]["mse"] < 1.1 * row["copy"]["mse"] + 1e-3 for row in r["rows"])
    md = (out / "retarget.md").read_text()
    assert "Ours (pending" in md and "old protocol (own floor, canonical)" in md and "| Copy + IK | 6 |" in md
    assert "| Copy + floor | 6 |" in md
    capsys.readouterr()


def test_retarget_text_terms_are_the_papers_c0_c1_c2():
    """C0 = empty, C1 = the motion's own caption, C2 = another motion's caption of a close word count;
    deterministic, and never the motion's own."""
    from flowcore.evaluation.retargeting import UserPair, retarget_text
    from flowcore.training.data import mixamo_prompts

    p = UserPair(motion="Medium Hit To Head", source="Aj", target="Kaya", source_path="a", target_path="b",
                 frames=10, fps=60.0, stratum="seen")
    assert retarget_text(p, "none") == ""
    own = retarget_text(p, "caption")
    assert own == mixamo_prompts("Medium Hit To Head")[0] and own
    cf = retarget_text(p, "counterfactual")
    assert cf and cf != own and cf == retarget_text(p, "counterfactual")
    assert abs(len(cf.split()) - len(own.split())) <= 2
    with pytest.raises(ValueError, match="counterfactual"):
        retarget_text(p, "other")
