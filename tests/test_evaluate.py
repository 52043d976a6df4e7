"""The three evaluations: the Copy baseline and the retargeting error convention on real Mixamo
pairs, DTW and inpainting, and `flowreel eval generation/retarget/edit` end to end on a tiny checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from flowcore import evaluate as E
from flowcore.evaluator import CacheView

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_cache(data_root, tmp_path_factory) -> Path:
    """6 Bandai clips + 6 Mixamo motions on Aj and Kaya (one test and one val motion on both)."""
    from flowcore.data import build_cache

    out = tmp_path_factory.mktemp("evalcache") / "tiny"
    build_cache(data_root, out, limit=6, characters=["Aj", "Kaya"], workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def view(tiny_cache) -> CacheView:
    return CacheView(tiny_cache)


# ----------------------------------------------------------------------------- retargeting pieces


def test_copy_is_identity_on_own_skeleton_and_exact_on_same_character(view):
    c = int(view.clips("test", ["mixamo"])[0])
    src = E.clip_motion(view, c, frames=60)
    cp = E.copy_retarget(src, src.skeleton)
    assert cp.meta["root_scale"] == 1.0
    assert np.array_equal(cp.positions(), src.positions())  # bit-identical, not just close
    gt = E.clip_motion(view, c, frames=60)
    err = E.retarget_errors(cp.positions(), gt.positions(), gt.skeleton, cp.contacts, gt.contacts, view.fps)
    assert err["mse"] == 0.0 and err["contact_acc"] == 1.0 and err["frame_contact_acc"] == 1.0
    assert err["bone_err"] < 1e-9


def test_copy_between_characters_has_error_and_scales_the_root(view):
    pairs = E.mixamo_pairs(view, "test", None)
    assert pairs and all(view.name[a] == view.name[t] and view.character[a] != view.character[t] for a, t in pairs)
    a, t = pairs[0]
    src, gt = E.clip_motion(view, a, frames=60), E.clip_motion(view, t, frames=60)
    cp = E.copy_retarget(src, gt.skeleton)
    ratio = E.hip_height(gt.skeleton) / E.hip_height(src.skeleton)
    assert abs(ratio - 1.0) > 0.02  # Aj and Kaya differ in size
    assert np.allclose(cp.root_pos, src.root_pos * ratio)
    err = E.retarget_errors(cp.positions(), gt.positions(), gt.skeleton, cp.contacts, gt.contacts, view.fps)
    # Mixamo's own retarget is close to Copy (reference notes: median ~0.5 x10^3), but not equal
    print(f"Copy {view.character[a]} -> {view.character[t]} '{view.name[t]}': MSE x10^3 {err['mse']:.3f}, "
          f"skate {err['skate']:.2f} cm/s, contact acc {err['contact_acc']:.3f}")
    assert 1e-4 < err["mse"] < 20.0
    # the error ignores where the clip starts on the floor plane and where each motion's floor is
    shifted = cp.positions() + np.array([13.0, 2.5, -7.0])
    err2 = E.retarget_errors(shifted, gt.positions(), gt.skeleton, None, None, view.fps)
    assert err2["mse"] == pytest.approx(err["mse"], rel=1e-9, abs=1e-12)
    # a real difference (a constant forward offset after the first frame) is counted
    moved = cp.positions().copy()
    moved[1:, :, 2] += 5.0
    assert E.retarget_errors(moved, gt.positions(), gt.skeleton, None, None, view.fps)["mse"] > err["mse"]


def test_val_pairs_do_not_use_test_clips(view):
    val = E.mixamo_pairs(view, "val", None, exclude_source_splits=("test",))
    assert val and all(view.split[t] == "val" and view.split[a] != "test" for a, t in val)


# ----------------------------------------------------------------------------- editing pieces


def test_dtw_identity_and_time_shift():
    t = np.linspace(0, 2 * np.pi, 50)
    a = np.stack([np.sin(t), np.cos(t)], 1) * 30.0
    cost, path = E.dtw(a, a)
    assert cost == 0.0 and np.array_equal(path[:, 0], path[:, 1])
    b = np.concatenate([np.repeat(a[:1], 6, 0), a[:-6]])  # the same path, 6 frames late
    cost_b, path_b = E.dtw(a, b)
    frame_aligned = np.linalg.norm(a - b, axis=1).mean()
    assert cost_b < 0.2 * frame_aligned  # DTW forgives the delay ...
    offset = np.abs(path_b[:, 0] - path_b[:, 1]).mean()
    assert 3.0 < offset <= 6.0  # ... and the path shows it (timing = offset / fps)


def test_edit_specs_cover_style_and_hand_families(view):
    specs = E.edit_specs(view, "train", None)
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
    from flowcore import train as T

    out = tmp_path_factory.mktemp("evalck") / "run"
    cfg = T.load_config(REPO / "configs" / "tiny.yaml", [f"data={tiny_cache}", f"out={out}", "steps=6",
                                                         "log_every=3", "checkpoint_every=6", "eval_every=0"])
    T.train(cfg, progress=False)
    return out / "checkpoint"


def test_inpainting_keeps_the_known_channels(tiny_checkpoint, view):
    eng = E.load_engine(tiny_checkpoint)  # kept for the commands below (same process)
    c = int(view.clips("train", ["bandai"])[0])
    f = view.clip_features(c, 40)
    x, fm = E._pad_batch(eng, [f])
    sk = view.skeleton(c)
    known = torch.from_numpy(E.known_channels(view.layout, sk, "hand"))
    assert known[:4].all() and not known[view.layout.gen_rot6d.start + 6 * sk.index("left_wrist")]
    cond = eng.condition(["a person waves with the right hand"], [sk])
    y = E.inpaint_sample(eng.model, cond, x, known, fm, steps=4, w_text=2.0, w_skel=1.0, seed=0)
    assert torch.equal(y[..., known], x[..., known])
    assert not torch.allclose(y[..., ~known], x[..., ~known])
    # the kept channels pin the decoded lower body and root path to the source's
    pos_src = E.clip_motion(view, c, f).positions()
    pos_out = eng.decode(y[0], sk, {}).positions()
    pres = E.preservation(pos_src, pos_out, sk, view.fps, "hand")
    print(f"inpainting (4 steps, tiny model): {pres}")
    assert pres["root_dtw_cm"] < 1e-3 and pres["lower_body_cm"] < 1e-3


def _png_ok(path: Path) -> None:
    from PIL import Image

    im = np.asarray(Image.open(path).convert("L"), dtype=np.float64)
    assert im.shape[0] > 200 and im.shape[1] > 400 and im.std() > 5  # a real drawing, not a blank canvas


def test_eval_commands_end_to_end(tiny_cache, tiny_checkpoint, tmp_path, capsys):
    """train-evaluator, generation, retarget and edit through the CLI, with --limit, on real clips."""
    from flowcore.cli import main

    common = ["--data", str(tiny_cache), "--threads", "1", "--quiet"]
    ev = tmp_path / "ev"
    assert main(["eval", "train-evaluator", *common, "--out", str(ev), "--steps", "10", "--batch-size", "8",
                 "--d-model", "32", "--layers", "1"]) == 0
    out = tmp_path / "eval"
    ck = str(tiny_checkpoint)
    assert main(["eval", "generation", *common, "--out", str(out), "--checkpoint", ck, "--ablation", ck,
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

    assert main(["eval", "retarget", *common, "--out", str(out), "--checkpoint", ck, "--limit", "2",
                 "--val-limit", "2", "--steps", "5", "--taus", "0.1,0.3", "--presets", "tall,child",
                 "--preset-sources", "1", "--batch", "4"]) == 0
    r = json.loads((out / "retarget.json").read_text())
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
    md = (out / "retarget.md").read_text()
    assert "MSE ×10³" in md and "mean / median" in md and "| 10" in md and "| 30" in md

    assert main(["eval", "edit", *common, "--out", str(out), "--checkpoint", ck, "--evaluator", str(ev),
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
