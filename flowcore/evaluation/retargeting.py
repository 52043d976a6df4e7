"""Retargeting (paper Table retargeting; issue 6): the user protocol (`evaluate_retarget_user`, the
default of `flowreel eval retarget`: Mixamo BVH pairs scored as delivered) and the old cache protocol
(`evaluate_retarget`, `--protocol cache`: cache pairs, each motion on its own floor, plus unseen
skeleton presets), with their errors, pair selection and Markdown tables. Settings:
flowcore.evaluation.settings. Protocols: docs/RESULTS.md, "Retargeting".
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flowcore.base.errors import InputError
from flowcore.evaluation.common import (
    aggregate,
    check_compatible,
    clip_motion,
    eval_hash,
    grid_steps,
    load_engine,
    mean_cell,
    mm_cell,
    model_frames,
    progress_bar,
    summarise,
    transport_batch,
)
from flowcore.evaluation.evaluator import CacheView
from flowcore.evaluation.metrics import bone_length_error, contact_accuracy, mse_height_normalised
from flowcore.evaluation.settings import RETARGET_TEXTS, RetargetSettings, UserRetargetSettings
from flowcore.motion.baselines import copy_retarget


# ============================================================================== retargeting, cache protocol


def floor_aligned(positions: np.ndarray, skeleton) -> np.ndarray:
    """Positions [T, J, 3] on their own floor (lowest-10% foot-joint height = 0) with the first-frame
    root at x = z = 0 (the alignment of the retargeting error)."""
    from flowcore.model.features import floor_height

    p = np.asarray(positions, np.float64)
    return p - np.array([p[0, 0, 0], floor_height(p, skeleton), p[0, 0, 2]])


def retarget_errors(pred: np.ndarray, gt: np.ndarray, skeleton, pred_contacts: np.ndarray | None,
                    gt_contacts: np.ndarray | None, fps: float) -> dict[str, float]:
    """SAN MSE x10^3 (after floor_aligned), foot skate (cm/s on pred_contacts), contact accuracies of
    the method's labels (`contact_acc`, `frame_contact_acc`) and of labels derived from the predicted
    positions by flowcore.motion.contacts.foot_contacts, the rule behind the ground truth's labels
    (`contact_acc_pos`, `frame_contact_acc_pos`)."""
    from flowcore.motion.contacts import foot_contacts
    from flowcore.motion.postprocess import foot_skate

    T = min(len(pred), len(gt))
    pred, gt = np.asarray(pred)[:T], np.asarray(gt)[:T]
    out = {"mse": 1e3 * mse_height_normalised(floor_aligned(pred, skeleton), floor_aligned(gt, skeleton),
                                              skeleton.height()),
           "bone_err": bone_length_error(pred, skeleton.parents, skeleton.bone_lengths())}
    if pred_contacts is not None:
        pc = np.asarray(pred_contacts, bool)[:T]
        out["skate"] = foot_skate(pred, pc, skeleton.contact_joints(), fps)
        if gt_contacts is not None:
            out["contact_acc"], out["frame_contact_acc"] = contact_accuracy(pc, np.asarray(gt_contacts, bool)[:T])
    if gt_contacts is not None:
        derived = foot_contacts(pred, skeleton, fps)
        out["contact_acc_pos"], out["frame_contact_acc_pos"] = contact_accuracy(derived, np.asarray(gt_contacts, bool)[:T])
    return out


def mixamo_pairs(view: CacheView, split: str, limit: int | None, exclude_source_splits: Sequence[str] = (),
                 same_length: bool = True) -> list[tuple[int, int]]:
    """(source clip, target clip): target = a Mixamo clip of `split`; source = the same motion file
    on another character. Mixamo's retarget keeps the frame count, so with `same_length` pairs whose
    files differ in length (a different take under the same name; one motion in our set, e.g.
    Kaya's in-place 'Catwalk Walk Forward Arc 90L') are not ground-truth pairs and are left out.
    Deterministic hash order; `limit` first."""
    mix = [int(c) for c in view.clips(None, ["mixamo"]) if not view.mirrored[c]]
    by_name: dict[str, list[int]] = {}
    for c in mix:
        by_name.setdefault(str(view.name[c]), []).append(c)
    pairs = []
    for t in mix:
        if view.split[t] != split:
            continue
        for s_ in by_name[str(view.name[t])]:
            if s_ != t and view.character[s_] != view.character[t] and view.split[s_] not in exclude_source_splits \
                    and (not same_length or view.clip_len[s_] == view.clip_len[t]):
                pairs.append((s_, t))
    pairs.sort(key=lambda p: eval_hash(f"pair/{view.name[p[1]]}/{view.character[p[0]]}/{view.character[p[1]]}"))
    return pairs if limit is None else pairs[:limit]


def _ours_rows(engine: Any, tgt_skel: Any, y: torch.Tensor, gt_pos: np.ndarray | None, gt_contacts: np.ndarray | None,
               fps: float) -> dict[str, dict[str, float]]:
    """Metrics of one retargeted output: FK decode, direct decode, FK + post-processing."""
    from flowcore.motion.postprocess import postprocess_motion

    m = engine.decode(y, tgt_skel, {})
    direct = engine.decode_direct(y, tgt_skel)  # on the target's scale (api: lengths in hip heights)
    post = postprocess_motion(m)
    out = {}
    for name, pos in (("fk", m.positions()), ("direct", direct), ("post", post.positions())):
        if gt_pos is None:
            from flowcore.motion.postprocess import foot_skate

            out[name] = {"bone_err": bone_length_error(pos, tgt_skel.parents, tgt_skel.bone_lengths()),
                         "skate": foot_skate(pos, m.contacts, tgt_skel.contact_joints(), fps)}
        else:
            out[name] = retarget_errors(pos, gt_pos, tgt_skel, m.contacts, gt_contacts, fps)
    return out


def _sweep(engine: Any, view: CacheView, pairs: Sequence[tuple[int, int]], s: RetargetSettings, frames: int,
           progress: bool, desc: str) -> dict[float, list[dict[str, dict[str, float]]]]:
    """Per tau, per pair: {"fk"|"direct"|"post": metrics}."""
    out: dict[float, list[dict[str, dict[str, float]]]] = {}
    bar = progress_bar(len(pairs) * len(s.taus), desc, progress)
    for tau in s.taus:
        res = []
        for b in range(0, len(pairs), s.batch):
            chunk = pairs[b:b + s.batch]
            L = [min(int(view.clip_len[a]), int(view.clip_len[t]), frames) for a, t in chunk]
            feats = [view.clip_features(a, n) for (a, _), n in zip(chunk, L)]
            ssk = [view.skeleton(a) for a, _ in chunk]
            tsk = [view.skeleton(t) for _, t in chunk]
            ys = transport_batch(engine, feats, ssk, tsk, [""] * len(chunk), [""] * len(chunk), tau,
                                 grid_steps(tau, s.steps), (s.w_skel, 0.0), (s.w_skel, 0.0), s.seed + b)
            for (a, t), n, y, sk in zip(chunk, L, ys, tsk):
                gt = clip_motion(view, t, frames=n)
                res.append(_ours_rows(engine, sk, y, gt.positions(), gt.contacts, view.fps))
            bar.update(len(chunk))
        out[float(tau)] = res
    bar.close()
    return out


def _copy_rows(view: CacheView, pairs: Sequence[tuple[int, int]], frames: int) -> dict[str, list[dict[str, float]]]:
    from flowcore.motion.postprocess import postprocess_motion

    rows: dict[str, list[dict[str, float]]] = {"copy": [], "copy_ik": []}
    for a, t in pairs:
        n = min(int(view.clip_len[a]), int(view.clip_len[t]), frames)
        src = clip_motion(view, a, frames=n)
        gt = clip_motion(view, t, frames=n)
        cp = copy_retarget(src, view.skeleton(t))
        ik = postprocess_motion(cp)
        gpos = gt.positions()
        rows["copy"].append(retarget_errors(cp.positions(), gpos, cp.skeleton, cp.contacts, gt.contacts, view.fps))
        rows["copy_ik"].append(retarget_errors(ik.positions(), gpos, cp.skeleton, ik.contacts, gt.contacts, view.fps))
    return rows


def evaluate_retarget(data: str | Path, checkpoint: str | Path | None = None, settings: RetargetSettings | None = None,
                      split: str = "test", val_split: str = "val", progress: bool = True,
                      view: CacheView | None = None) -> dict[str, Any]:
    """Paper Table retargeting on Mixamo pairs of the cache + unseen presets (docs/RESULTS.md, "Old protocol")."""

    s = settings or RetargetSettings()
    if s.presets is None:
        from flowcore.motion.presets import list_presets

        s = dataclasses.replace(s, presets=tuple(list_presets()))
    t_start = time.time()
    view = view or CacheView(data)
    engine = load_engine(checkpoint)
    check_compatible(engine, view)
    frames = model_frames(engine, s.frames)
    test_pairs = mixamo_pairs(view, split, s.limit)
    val_pairs = mixamo_pairs(view, val_split, s.val_limit, exclude_source_splits=(split,))
    if not test_pairs:
        raise InputError(f"no Mixamo {split} pairs (the same motion on two characters) in this cache", view.root)

    # ---- choose tau on validation pairs (mean FK error)
    val = {}
    if val_pairs:
        vs = _sweep(engine, view, val_pairs, s, frames, progress, "retarget val sweep")
        val = {tau: aggregate([r["fk"] for r in rows]) for tau, rows in vs.items()}
        chosen = min(val, key=lambda tau: val[tau]["mse"]["mean"])
        how = f"lowest mean FK MSE on {len(val_pairs)} {val_split} pairs"
    else:
        chosen = float(s.default_tau)
        how = f"no {val_split} pairs in this cache: default tau_min {chosen}"

    # ---- test: Copy baselines and the sweep
    copy = _copy_rows(view, test_pairs, frames)
    ts = _sweep(engine, view, test_pairs, s, frames, progress, "retarget test sweep")
    sweep = {tau: {k: aggregate([r[k] for r in rows]) for k in ("fk", "direct", "post")} for tau, rows in ts.items()}
    oracle = [min((ts[tau][i]["fk"] for tau in ts), key=lambda d: d["mse"]) for i in range(len(test_pairs))]
    main = {"Copy": aggregate(copy["copy"]), "Copy + foot IK": aggregate(copy["copy_ik"]),
            "Ours, direct position decode": sweep[chosen]["direct"], "Ours, via FK": sweep[chosen]["fk"],
            "Ours + post-processing": sweep[chosen]["post"],
            "Ours via FK, per-pair oracle tau (uses ground truth)": aggregate(oracle)}

    # ---- unseen presets
    presets = _preset_eval(engine, view, split, s, chosen, frames, progress) if s.presets else {}
    pair_list = [{"source": f"{view.character[a]}", "target": f"{view.character[t]}", "motion": str(view.name[t]),
                  "frames": min(int(view.clip_len[a]), int(view.clip_len[t]), frames),
                  "copy_mse": copy["copy"][i]["mse"], "fk_mse_chosen": ts[chosen][i]["fk"]["mse"]}
                 for i, (a, t) in enumerate(test_pairs)]
    return {"evaluation": "retarget", "data": str(view.root), "split": split, "val_split": val_split,
            "checkpoint": str(engine.checkpoint), "checkpoint_hash": engine.checkpoint_hash,
            "model_step": int(engine.sidecar.step), "frames": frames, "fps": view.fps,
            "settings": dataclasses.asdict(s), "pairs": len(test_pairs), "val_pairs": len(val_pairs),
            "chosen_tau": chosen, "chosen_by": how, "val_sweep": {str(k): v for k, v in val.items()},
            "main": main, "sweep": {str(k): v for k, v in sweep.items()}, "presets": presets,
            "pair_list": pair_list, "wall_s": round(time.time() - t_start, 1), "threads": torch.get_num_threads(),
            "convention": "SAN: mean over (T, J, xyz) of squared global-position error / target T-pose height^2, "
                          "x10^3; each motion on its own floor, first-frame root at the origin of the floor plane"}


def _preset_eval(engine: Any, view: CacheView, split: str, s: RetargetSettings, tau: float, frames: int,
                 progress: bool) -> dict[str, Any]:
    from flowcore.motion.postprocess import foot_skate, postprocess_motion
    from flowcore.motion.presets import skeleton_preset

    clips = [int(c) for c in view.clips(split) if not view.mirrored[c] and view.clip_len[c] >= 3]
    clips.sort(key=lambda c: eval_hash(f"preset/{view.name[c]}/{view.character[c]}"))
    clips = clips[: s.preset_sources]
    jobs = [(c, p) for c in clips for p in s.presets]
    per: dict[str, dict[str, list[dict[str, float]]]] = {p: {"copy": [], "copy_ik": [], "fk": [], "direct": [], "post": []}
                                                         for p in s.presets}
    bar = progress_bar(len(jobs), "retarget presets", progress)
    for b in range(0, len(jobs), s.batch):
        chunk = jobs[b:b + s.batch]
        L = [min(int(view.clip_len[c]), frames) for c, _ in chunk]
        feats = [view.clip_features(c, n) for (c, _), n in zip(chunk, L)]
        ssk = [view.skeleton(c) for c, _ in chunk]
        tsk = [skeleton_preset(p, base=sk) for (_, p), sk in zip(chunk, ssk)]
        ys = transport_batch(engine, feats, ssk, tsk, [""] * len(chunk), [""] * len(chunk), tau,
                             grid_steps(tau, s.steps), (s.w_skel, 0.0), (s.w_skel, 0.0), s.seed + 7 + b)
        for (c, p), n, y, tk in zip(chunk, L, ys, tsk):
            rows = _ours_rows(engine, tk, y, None, None, view.fps)
            for k in ("fk", "direct", "post"):
                per[p][k].append(rows[k])
            src = clip_motion(view, c, frames=n)
            cp = copy_retarget(src, tk)
            ik = postprocess_motion(cp)
            for k, m in (("copy", cp), ("copy_ik", ik)):
                pos = m.positions()
                per[p][k].append({"bone_err": bone_length_error(pos, tk.parents, tk.bone_lengths()),
                                  "skate": foot_skate(pos, m.contacts, tk.contact_joints(), view.fps)})
        bar.update(len(chunk))
    bar.close()
    return {"tau": tau, "sources": [f"{view.character[c]} {view.name[c]}" for c in clips],
            "per_preset": {p: {k: aggregate(v) for k, v in d.items()} for p, d in per.items()},
            "all": {k: aggregate([r for p in per for r in per[p][k]]) for k in ("copy", "copy_ik", "fk", "direct", "post")}}


def retarget_markdown(res: dict[str, Any]) -> str:
    s = res["settings"]
    lines = [f"Mixamo {res['split']} pairs: {res['pairs']} (source -> target character, same motion; Mixamo's "
             f"retarget = ground truth); first {res['frames']} feature frames at {res['fps']:g} fps. "
             f"Ours: FlowEdit, Euler, w_skel {s['w_skel']}, tau_min = {res['chosen_tau']:g} ({res['chosen_by']}).",
             f"Convention: {res['convention']}. Foot skate on the method's own contact labels (ours: predicted "
             "channels; Copy: the source's). Contact accuracy against the ground truth's labels, of the method's labels "
             "and of labels derived from the output positions (the ground truth's rule). Cells: mean / median.", "",
             "| Method | MSE ×10³ ↓ (mean / median) | Foot skate cm/s ↓ | Contact acc ↑ | Frame contact acc ↑ | "
             "Contact acc, from positions ↑ | Frame contact acc, from positions ↑ | Bone-length err |",
             "|---|---|---|---|---|---|---|---|"]
    for name, d in res["main"].items():
        lines.append(f"| {name} | {mm_cell(d, 'mse')} | {mm_cell(d, 'skate')} | {mean_cell(d, 'contact_acc')} | "
                     f"{mean_cell(d, 'frame_contact_acc')} | {mean_cell(d, 'contact_acc_pos')} | "
                     f"{mean_cell(d, 'frame_contact_acc_pos')} | {mean_cell(d, 'bone_err', 4)} |")
    lines += ["", "Start-step sweep on the test pairs (tau_min = k/100; MSE ×10³ mean / median; "
              "the chosen step is fixed on validation, marked *):", "",
              "| k | MSE FK | MSE direct | MSE FK + post | skate FK | skate FK + post | val MSE FK (mean) |",
              "|---|---|---|---|---|---|---|"]
    for tau, d in res["sweep"].items():
        v = res["val_sweep"].get(tau)
        mark = "*" if abs(float(tau) - res["chosen_tau"]) < 1e-9 else ""
        lines.append(f"| {round(100 * float(tau))}{mark} | {mm_cell(d['fk'], 'mse')} | "
                     f"{mm_cell(d['direct'], 'mse')} | {mm_cell(d['post'], 'mse')} | {mean_cell(d['fk'], 'skate')} | "
                     f"{mean_cell(d['post'], 'skate')} | {mean_cell(v, 'mse') if v else '-'} |")
    pr = res.get("presets")
    if pr:
        lines += ["", f"Unseen skeleton presets (no ground truth; {len(pr['sources'])} {res['split']} source clips x "
                  f"{len(pr['per_preset'])} presets, tau_min {pr['tau']:g}). Bone-length error = mean |l - l*| / l* "
                  "(FK decode is ~0 by construction); foot skate cm/s.", "",
                  "| Preset | bone err direct | bone err FK | skate Copy | skate Copy + IK | skate FK | skate FK + post |",
                  "|---|---|---|---|---|---|---|"]
        for p, d in list(pr["per_preset"].items()) + [("all", pr["all"])]:
            lines.append(f"| {p} | {mean_cell(d['direct'], 'bone_err', 4)} | {mean_cell(d['fk'], 'bone_err', 4)} | "
                         f"{mean_cell(d['copy'], 'skate')} | {mean_cell(d['copy_ik'], 'skate')} | "
                         f"{mean_cell(d['fk'], 'skate')} | {mean_cell(d['post'], 'skate')} |")
    lines += ["", f"{res['checkpoint']} (step {res['model_step']}); {res['wall_s']} s on {res['threads']} thread(s)."]
    return "\n".join(lines) + "\n"


# ============================================================================== retargeting, user protocol
#
# What a user sees (reference notes sec. 11; docs/RESULTS.md, "Retargeting"). The cache protocol above
# is kept for the labelled secondary column "old protocol (own floor, canonical)".

OLD_PROTOCOL_FPS, OLD_PROTOCOL_FRAMES = 30.0, 120  # the cache protocol's clock and window
BASELINES = ("copy", "copy_ik", "copy_floor", "rule")  # flowcore.motion.baselines, scored on every selected pair
METHOD_LABELS = {"copy": "Copy", "copy_ik": "Copy + IK", "copy_floor": "Copy + floor",
                 "rule": "Rule (build: flowcore.motion.retarget_rule)",
                 "fk": "Ours, via FK (postprocess=False)",
                 "post": "Ours + post-processing (postprocess=True)"}
STRATA = ("unseen motion", "unseen character", "unseen motion + character", "seen")


@dataclasses.dataclass(frozen=True)
class UserPair:
    """One ground-truth retarget pair: `motion` on character `source` -> the same file on `target`."""

    motion: str
    source: str
    target: str
    source_path: str
    target_path: str
    frames: int  # frame count of both files
    fps: float
    stratum: str  # one of STRATA (what the target side is unseen in)

    @property
    def key(self) -> str:
        return f"{self.motion} | {self.source} -> {self.target}"

    @property
    def seconds(self) -> float:
        return self.frames / self.fps


def bvh_header(path: str | Path) -> tuple[int, float]:
    """(frame count, fps) of a .bvh / .bvh.gz file from its MOTION header, without parsing the frames."""
    import gzip

    opener = gzip.open if str(path).endswith(".gz") else open
    frames = None
    with opener(path, "rt") as f:
        for line in f:
            s = line.strip()
            if s.startswith("Frames:"):
                frames = int(s.split(":", 1)[1])
            elif s.startswith("Frame Time:"):
                fps = 1.0 / float(s.split(":", 1)[1])
                fps = float(round(fps)) if abs(fps - round(fps)) < 1e-4 * fps else fps
                if frames is None:
                    break
                return frames, fps
    raise InputError("not a BVH file (no 'Frames:' / 'Frame Time:' header)", path)


def _stratum(motion_unseen: bool, character_unseen: bool) -> str:
    if motion_unseen and character_unseen:
        return "unseen motion + character"
    return "unseen motion" if motion_unseen else ("unseen character" if character_unseen else "seen")


def user_pairs(specs: Sequence[Any], split: str, exclude_source_splits: Sequence[str] = ()
               ) -> tuple[list[UserPair], list[dict[str, Any]]]:
    """Ground-truth pairs from Mixamo ClipSpecs (flowcore.training.data.find_mixamo): target = a clip of
    `split`, source = the same motion file on another character (whose split is not excluded).
    Files of different length are other takes, not ground truth: returned as the second list.
    A motion (character) is unseen when all its clips are in `split`. Deterministic hash order."""
    by_motion: dict[str, list[Any]] = {}
    by_char: dict[str, list[Any]] = {}
    for sp in specs:
        by_motion.setdefault(sp.name, []).append(sp)
        by_char.setdefault(sp.character, []).append(sp)
    unseen_m = {m: all(sp.split == split for sp in v) for m, v in by_motion.items()}
    unseen_c = {c: all(sp.split == split for sp in v) for c, v in by_char.items()}
    head: dict[str, tuple[int, float]] = {}
    pairs, skipped = [], []
    for t in specs:
        if t.split != split:
            continue
        for a in by_motion[t.name]:
            if a.character == t.character or a.split in exclude_source_splits:
                continue
            fa = head.setdefault(a.path, bvh_header(a.path))
            ft = head.setdefault(t.path, bvh_header(t.path))
            if fa != ft:
                skipped.append({"motion": t.name, "source": a.character, "target": t.character,
                                "source_frames": fa[0], "target_frames": ft[0]})
                continue
            pairs.append(UserPair(t.name, a.character, t.character, str(a.path), str(t.path), ft[0], ft[1],
                                  _stratum(unseen_m[t.name], unseen_c[t.character])))
    pairs.sort(key=lambda p: eval_hash(f"userpair/{p.motion}/{p.source}/{p.target}"))
    return pairs, skipped


def stratified_subset(pairs: Sequence[UserPair], n: int | None) -> list[UserPair]:
    """The first pairs (in the given hash order) of each stratum, `n` in all, allotted in proportion
    to the strata's sizes (largest remainder) with at least one per stratum when n allows; the
    result keeps the input order. None or n >= len(pairs): all pairs."""
    if n is None or n >= len(pairs):
        return list(pairs)
    groups: dict[str, list[UserPair]] = {}
    for p in pairs:
        groups.setdefault(p.stratum, []).append(p)
    quota = {g: n * len(v) / len(pairs) for g, v in groups.items()}
    take = {g: min(len(groups[g]), max(int(q), 1 if n >= len(groups) else 0)) for g, q in quota.items()}
    while sum(take.values()) > n:
        take[max(take, key=lambda g: take[g])] -= 1
    while sum(take.values()) < n:
        g = max((g for g in groups if take[g] < len(groups[g])), key=lambda g: quota[g] - take[g])
        take[g] += 1
    chosen = {p.key for g, v in groups.items() for p in v[: take[g]]}
    return [p for p in pairs if p.key in chosen]


def align_first_root_xz(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """pred [T, J, 3] translated in x and z only so that its first-frame root matches gt's (SAN);
    the height (y) is left as delivered."""
    pred = np.asarray(pred, np.float64)
    d = np.zeros(3)
    d[[0, 2]] = np.asarray(gt, np.float64)[0, 0, [0, 2]] - pred[0, 0, [0, 2]]
    return pred + d


def user_retarget_errors(pred: np.ndarray, gt: np.ndarray, tpose: Any, pred_contacts: np.ndarray | None,
                         gt_contacts: np.ndarray | None, fps: float) -> dict[str, float]:
    """Error of a retarget as a user sees it. pred, gt [T, J, 3] world cm at the same `fps`.

    mse = 1e3 * mean over (T, J, xyz) of (pred - gt)^2 / tpose.height()^2 after `align_first_root_xz`
    (no re-flooring, no canonicalisation); mse_root / mse_body split it into the root joint's error
    and the error of the body put on the ground truth's root path; root_dy_cm / feet_dy_cm: mean
    signed height offset of the root / of the lowest foot joint (> 0 floats, < 0 sinks). Also foot
    skate (cm/s, on pred_contacts), contact accuracies (labels vs gt_contacts; `_pos`: labels
    derived from pred by flowcore.motion.contacts.foot_contacts) and the bone-length error."""
    from flowcore.motion.contacts import foot_contacts
    from flowcore.motion.postprocess import foot_skate

    gt = np.asarray(gt, np.float64)
    if np.shape(pred) != gt.shape:
        raise ValueError(f"shape mismatch: pred {np.shape(pred)} vs gt {gt.shape}")
    p = align_first_root_xz(pred, gt)
    h2 = float(tpose.height()) ** 2
    err = p - gt
    body = err - err[:, :1]  # the body's error on the ground truth's root path
    feet = tpose.contact_joints()
    out = {"mse": 1e3 * mse_height_normalised(p, gt, tpose.height()),
           "mse_root": 1e3 * float((err[:, 0] ** 2).mean()) / h2,
           "mse_body": 1e3 * float((body ** 2).mean()) / h2,
           "root_dy_cm": float((p[:, 0, 1] - gt[:, 0, 1]).mean()),
           "feet_dy_cm": float((p[:, feet, 1].min(1) - gt[:, feet, 1].min(1)).mean()),
           "bone_err": bone_length_error(p, tpose.parents, tpose.bone_lengths())}
    if pred_contacts is not None:
        pc = np.asarray(pred_contacts, bool)
        out["skate"] = foot_skate(p, pc, feet, fps)
        if gt_contacts is not None:
            out["contact_acc"], out["frame_contact_acc"] = contact_accuracy(pc, np.asarray(gt_contacts, bool))
    if gt_contacts is not None:
        derived = foot_contacts(p, tpose, fps)
        out["contact_acc_pos"], out["frame_contact_acc_pos"] = contact_accuracy(derived, np.asarray(gt_contacts, bool))
    return out


def win_rate(mse: Sequence[float], ref: Sequence[float]) -> dict[str, float]:
    """Per-pair comparison of a method's MSE with a reference's (Copy) on the same pairs:
    win = fraction of pairs with strictly lower MSE, tie = equal; pairs with a NaN are left out."""
    a, b = np.asarray(mse, np.float64), np.asarray(ref, np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    n = int(ok.sum())
    if n == 0:
        return {"win": float("nan"), "tie": float("nan"), "n": 0}
    return {"win": float((a[ok] < b[ok]).mean()), "tie": float((a[ok] == b[ok]).mean()), "n": n}


def _head(m: Any, n: int) -> Any:
    from flowcore.motion.motion import Motion

    return Motion(m.skeleton, m.local_rot[:n], m.root_pos[:n], m.fps, {})


def old_protocol_mse(pred: Any, gt: Any, tpose: Any) -> float:
    """The cache protocol's MSE x10^3 of two Motions (the labelled secondary column): both at 30 fps,
    the first 120 frames, each canonicalised (floor, first-frame root and facing) and put on its own
    floor (`floor_aligned`), SAN convention over the target T-pose height."""
    from flowcore.model.features import canonicalize

    a, b = (_head(m, m.n_frames) for m in (pred, gt))  # contacts dropped: resampling would relabel them
    a, b = (m if abs(m.fps - OLD_PROTOCOL_FPS) < 1e-6 else m.resampled(OLD_PROTOCOL_FPS) for m in (a, b))
    n = min(OLD_PROTOCOL_FRAMES, a.n_frames, b.n_frames)
    pa, pb = (floor_aligned(canonicalize(_head(m, n)).positions, tpose) for m in (a, b))
    return 1e3 * mse_height_normalised(pa, pb, tpose.height())


def _on_gt_clock(out: Any, gt: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """Positions [T, J, 3] and contacts of `out` at the ground truth's fps and frame count. Raises
    InputError when the output does not cover the clip (more than 2 frames short or long)."""
    m = out if abs(out.fps - gt.fps) < 1e-6 else out.resampled(gt.fps)
    if abs(m.n_frames - gt.n_frames) > 2:
        raise InputError(f"output has {out.n_frames} frames at {out.fps:g} fps ({m.n_frames} at {gt.fps:g}); "
                         f"the ground truth has {gt.n_frames}: the output does not cover the clip")
    n = min(m.n_frames, gt.n_frames)
    pos = np.asarray(m.positions())[:n]
    return (pos, None if m.contacts is None else np.asarray(m.contacts, bool)[:n])


def score_user(out: Any, gt: Any, tpose: Any, old: bool = True) -> dict[str, Any]:
    """`user_retarget_errors` of an output Motion against the ground-truth Motion (+ `mse_old`)."""
    pos, pc = _on_gt_clock(out, gt)
    n = len(pos)
    row: dict[str, Any] = user_retarget_errors(pos, gt.positions()[:n], tpose, pc, gt.contacts[:n], gt.fps)
    row["frames_out"], row["fps_out"] = int(out.n_frames), float(out.fps)
    if old:
        row["mse_old"] = old_protocol_mse(out, gt, tpose)
    return row


class _Store:
    """Motions (load_motion, flowreel22) and target skeletons (api.resolve_skeleton of the character
    folder, the `--target-skeleton mixamo/<Character>` path), loaded once."""

    def __init__(self, data_root: Path) -> None:
        self.root = Path(data_root)
        self._m: dict[str, Any] = {}
        self._s: dict[str, Any] = {}

    def motion(self, path: str) -> Any:
        from flowcore.motion.loading import load_motion

        if path not in self._m:
            self._m[path] = load_motion(path, topology="flowreel22")
        return self._m[path]

    def skeleton(self, character: str, base: Any) -> Any:
        from flowcore.model.api import resolve_skeleton

        if character not in self._s:
            self._s[character] = resolve_skeleton(str(self.root / "mixamo" / character), base)
        return self._s[character]


def _timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def _baseline_row(store: _Store, p: UserPair, s: UserRetargetSettings, cost: dict[str, float]) -> dict[str, Any]:
    from flowcore.motion.retarget_methods import baseline_retarget

    src, gt = store.motion(p.source_path), store.motion(p.target_path)
    tpose = store.skeleton(p.target, src.skeleton)
    out = {}
    for name in BASELINES:
        m, dt = _timed(lambda: baseline_retarget(name, src, tpose))
        cost[name] = cost.get(name, 0.0) + dt
        out[name] = score_user(m, gt, tpose, s.old_protocol)
    return out


def _ours(engine: Any, store: _Store, p: UserPair, tau: float, s: UserRetargetSettings, post: bool,
          old: bool, cost: dict[str, float] | None = None) -> dict[str, Any]:
    """api.retarget as a user calls it (+ post-processing), scored; an InputError becomes {"error": ...}."""
    from flowcore.model import api
    from flowcore.motion.postprocess import postprocess_motion

    src, gt = store.motion(p.source_path), store.motion(p.target_path)
    tpose = store.skeleton(p.target, src.skeleton)
    try:
        m, dt = _timed(lambda: api.retarget(engine, src, tpose, tau_min=tau, steps=s.steps, w_skel=s.w_skel,
                                            seed=s.seed, postprocess=False, floor=s.floor, n_avg=s.n_avg,
                                            prompt=retarget_text(p, s.text), w_text=s.w_text))
        rows = {"fk": score_user(m, gt, tpose, old)}
        if cost is not None:
            cost["fk"] = cost.get("fk", 0.0) + dt
        if post:
            pm, dp = _timed(lambda: postprocess_motion(m))  # what api.retarget(postprocess=True) applies
            rows["post"] = score_user(pm, gt, tpose, old)
            if cost is not None:
                cost["post"] = cost.get("post", 0.0) + dt + dp
        return rows
    except InputError as exc:
        return {"error": str(exc)}


def retarget_text(p: UserPair, text: str) -> str:
    """The prompt of both FlowEdit branches for pair `p` (paper C0 / C1 / C2): "" (none), the
    motion's first caption (caption; flowcore.training.data.mixamo_prompts), or a length-matched
    counterfactual: the first caption of the other hand-described Mixamo motion (prompts/mixamo.yaml)
    whose word count is closest to this caption's, ties broken by a hash of both names."""
    from flowcore.training.data import mixamo_base_name, mixamo_prompts, mixamo_described

    if text == "none":
        return ""
    own = mixamo_prompts(p.motion)[0]
    if text == "caption":
        return own
    if text == "counterfactual":
        base = mixamo_base_name(p.motion)
        others = [m for m in mixamo_described() if m != base]

        def rank(m: str) -> tuple[int, str]:
            n = len(mixamo_prompts(m)[0].split())
            return abs(n - len(own.split())), hashlib.sha256(f"{base}|{m}".encode("utf-8")).hexdigest()

        return mixamo_prompts(min(others, key=rank))[0]
    raise ValueError(f"unknown retarget text {text!r}; expected one of {RETARGET_TEXTS}")


def _choose_tau(engine: Any, store: _Store, val: Sequence[UserPair], s: UserRetargetSettings, progress: bool
                ) -> tuple[float, str, dict[str, Any]]:
    """Lowest mean FK MSE over the validation pairs every tau could retarget."""
    per: dict[float, list[float]] = {}
    bar = progress_bar(len(val) * len(s.taus), "retarget val sweep", progress)
    for tau in s.taus:
        per[float(tau)] = []
        for p in val:
            r = _ours(engine, store, p, tau, s, post=False, old=False)
            per[float(tau)].append(r["fk"]["mse"] if "fk" in r else float("nan"))
            bar.update(1)
    bar.close()
    ok = np.all([np.isfinite(v) for v in per.values()], axis=0) if val else np.zeros(0, bool)
    if not ok.any():
        import inspect

        from flowcore.model import api

        tau = float(inspect.signature(api.retarget).parameters["tau_min"].default)
        return tau, f"no validation pair could be retargeted: tau_min {tau:g} (api.retarget's default)", {}
    sweep = {str(t): summarise(np.asarray(v)[ok]) for t, v in per.items()}
    chosen = min(per, key=lambda t: float(np.mean(np.asarray(per[t])[ok])))
    return chosen, f"lowest mean FK MSE on {int(ok.sum())} val pairs (of {len(val)})", sweep


def _summaries(rows: Sequence[dict[str, Any]], methods: Sequence[str]) -> dict[str, Any]:
    """Per method: aggregate metrics, win rate against Copy and per-stratum MSE, over `rows`."""
    out = {}
    for m in methods:
        have = [r for r in rows if m in r and "copy" in r]
        if not have:
            continue
        out[m] = {"label": METHOD_LABELS[m], "pairs": len(have), "metrics": aggregate([r[m] for r in have]),
                  "win_vs_copy": win_rate([r[m]["mse"] for r in have], [r["copy"]["mse"] for r in have]),
                  "strata": {st: summarise(r[m]["mse"] for r in have if r["stratum"] == st)
                             for st in STRATA if any(r["stratum"] == st for r in have)}}
    return out


def _clip_stats(specs: Sequence[Any], split: str, pairs: Sequence[UserPair]) -> dict[str, Any]:
    """How long the clips of `split` are (the 4 s model window matters for ours)."""
    clips = [(sp, bvh_header(sp.path)) for sp in specs if sp.split == split]
    secs = np.asarray([f / fps for _, (f, fps) in clips])
    i = int(secs.argmax())
    return {"clips": len(clips), "clips_over_4s": int((secs > 4.0).sum()), "seconds_median": float(np.median(secs)),
            "longest": {"motion": clips[i][0].name, "character": clips[i][0].character,
                        "frames": clips[i][1][0], "seconds": float(secs[i])},
            "pairs_over_4s": int(sum(p.seconds > 4.0 for p in pairs)), "pairs": len(pairs)}


def _row(p: UserPair, in_ours: bool) -> dict[str, Any]:
    return {"motion": p.motion, "source": p.source, "target": p.target, "frames": p.frames, "fps": p.fps,
            "seconds": round(p.seconds, 3), "stratum": p.stratum, "ours_subset": in_ours}


def _worst(rows: Sequence[dict[str, Any]], methods: Sequence[str], k: int) -> dict[str, list[dict[str, Any]]]:
    keep = ("mse", "mse_root", "mse_body", "root_dy_cm", "feet_dy_cm")
    out = {}
    for m in methods:
        have = sorted((r for r in rows if m in r), key=lambda r: -r[m]["mse"])[:k]
        out[m] = [{"motion": r["motion"], "source": r["source"], "target": r["target"], "frames": r["frames"],
                   "copy_mse": r["copy"]["mse"], **{x: r[m][x] for x in keep}} for r in have]
    return out


def evaluate_retarget_user(data_root: str | Path, checkpoint: str | Path | None = None,
                           settings: UserRetargetSettings | None = None, split: str = "test",
                           val_split: str = "val", progress: bool = True) -> dict[str, Any]:
    """Retargeting as a user sees it (docs/RESULTS.md, "Retargeting"): the BASELINES on the test
    pairs (all by default), ours (api.retarget with tau_min chosen on `val_split` pairs) on a
    stratified subset; per-pair rows, summaries, win rates against Copy, worst pairs, costs."""
    from flowcore.training.data import find_mixamo

    s = settings or UserRetargetSettings()
    t0 = time.time()
    root = Path(data_root)
    specs = find_mixamo(root)
    test, skipped = user_pairs(specs, split)
    if not test:
        raise InputError(f"no Mixamo {split} pairs (the same motion file on two characters) under this data root",
                         root / "mixamo")
    eligible = [p for p in test if s.max_seconds is None or p.seconds <= s.max_seconds]
    ours_pairs = stratified_subset(eligible, s.pairs) if s.ours else []
    base = {p.key for p in stratified_subset(test, s.baseline_pairs)} | {p.key for p in ours_pairs}
    ours_keys = {p.key for p in ours_pairs}
    pairs = [p for p in test if p.key in base]
    store, cost = _Store(root), {}
    rows = []
    bar = progress_bar(len(pairs), "retarget baselines", progress)
    for p in pairs:
        rows.append(_row(p, p.key in ours_keys) | _baseline_row(store, p, s, cost))
        bar.update(1)
    bar.close()

    res: dict[str, Any] = {"chosen_tau": None, "chosen_by": "ours not run", "val_sweep": {}, "val_pairs": 0}
    engine = None
    if ours_pairs:
        engine = load_engine(checkpoint)
        val, _ = user_pairs(specs, val_split, exclude_source_splits=(split,))
        val = [p for p in val if s.max_seconds is None or p.seconds <= s.max_seconds]
        val = val if s.val_pairs is None else val[: s.val_pairs]
        tau, how, sweep = _choose_tau(engine, store, val, s, progress)
        res.update(chosen_tau=tau, chosen_by=how, val_sweep=sweep, val_pairs=len(val))
        by_key = {r["motion"] + " | " + r["source"] + " -> " + r["target"]: r for r in rows}
        bar = progress_bar(len(ours_pairs), f"retarget ours (tau_min {tau:g})", progress)
        for p in ours_pairs:
            by_key[p.key].update(_ours(engine, store, p, tau, s, s.post, s.old_protocol, cost))
            bar.update(1)
        bar.close()

    methods = BASELINES + ("fk", "post")
    sub = [r for r in rows if r["ours_subset"]]
    secs = {m: sum(r["seconds"] for r in rows if m in r) for m in methods}
    n_m = {m: sum(1 for r in rows if m in r) for m in methods}
    res.update({
        "evaluation": "retarget", "protocol": "user", "data_root": str(root), "split": split, "val_split": val_split,
        "settings": dataclasses.asdict(s), "pairs_total": len(test), "pairs": len(pairs), "ours_pairs": len(ours_pairs),
        "ours_failed": [{"pair": f"{r['motion']} | {r['source']} -> {r['target']}", "error": r["error"]}
                        for r in rows if "error" in r],
        "skipped_length_mismatch": skipped, "clip_stats": _clip_stats(specs, split, test),
        "all_pairs": _summaries(rows, BASELINES), "ours_subset": _summaries(sub, methods),
        "worst": _worst(rows, methods, s.worst),
        "cost": {m: {"pairs": n_m[m], "s_per_pair": cost[m] / n_m[m], "s_per_motion_s": cost[m] / secs[m]}
                 for m in methods if n_m[m] and m in cost},
        "rows": rows, "wall_s": round(time.time() - t0, 1), "threads": torch.get_num_threads(),
        "convention": "world frame as delivered; only the first-frame root x/z of the output aligned to the ground "
                      "truth (SAN); no re-flooring, no canonicalisation; whole clip at the ground truth's 60 fps; "
                      "MSE = mean over (T, J, xyz) of squared joint-position error / target T-pose height^2, x10^3"})
    if engine is not None:
        res.update(checkpoint=str(engine.checkpoint), checkpoint_hash=engine.checkpoint_hash,
                   model_step=int(engine.sidecar.step))
    return res


def _stat(d: dict[str, Any] | None, key: str, stat: str, digits: int = 3) -> str:
    if not d or key not in d or not d[key].get("n"):
        return "-"
    return f"{d[key][stat]:.{digits}f}"


def _user_table(summ: dict[str, Any], pending: str | None = None) -> list[str]:
    lines = ["| Method | pairs | MSE ×10³ ↓ mean | median | p90 | max | win vs Copy | MSE root / body | "
             "Foot skate cm/s ↓ | Contact acc ↑ | Frame contact acc ↑ | Bone-length err | "
             "old protocol (own floor, canonical) mean / median |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for m, d in summ.items():
        g, w = d["metrics"], d["win_vs_copy"]
        win = "-" if m == "copy" else f"{w['win']:.2f}"
        lines.append(f"| {d['label']} | {d['pairs']} | {_stat(g, 'mse', 'mean')} | {_stat(g, 'mse', 'median')} | "
                     f"{_stat(g, 'mse', 'p90')} | {_stat(g, 'mse', 'max', 1)} | {win} | "
                     f"{_stat(g, 'mse_root', 'mean')} / {_stat(g, 'mse_body', 'mean')} | {_stat(g, 'skate', 'mean')} | "
                     f"{_stat(g, 'contact_acc', 'mean')} | {_stat(g, 'frame_contact_acc', 'mean')} | "
                     f"{_stat(g, 'bone_err', 'mean', 4)} | {mm_cell(g, 'mse_old')} |")
    if pending:
        lines.append(f"| {pending} | | | | | | | | | | | | |")
    return lines


def retarget_user_markdown(res: dict[str, Any]) -> str:
    """The user-protocol tables: all test pairs (baselines), ours' subset, strata, val sweep, worst pairs, cost."""
    s, cs = res["settings"], res["clip_stats"]
    lines = [f"Protocol (user): {res['convention']}. Pairs from the BVH files of {res['data_root']}/mixamo "
             f"(split {res['split']}: {res['pairs_total']} pairs; {len(res['skipped_length_mismatch'])} left out whose "
             f"files differ in length). {cs['clips']} {res['split']} clips, {cs['clips_over_4s']} longer than 4 s, "
             f"longest {cs['longest']['seconds']:.1f} s ({cs['longest']['character']} '{cs['longest']['motion']}'); "
             f"{cs['pairs_over_4s']} of {cs['pairs']} pairs longer than 4 s.", "",
             f"All {res['pairs']} evaluated {res['split']} pairs:", ""]
    lines += _user_table(res["all_pairs"], None if res["ours_pairs"] else
                         "Ours (pending: `flowreel eval retarget --protocol user ...`)")
    if res["ours_pairs"]:
        cap = "" if s["max_seconds"] is None else f", clips up to {s['max_seconds']:g} s"
        lines += ["", f"Ours' {res['ours_pairs']} pairs (stratified hash subset{cap}); api.retarget, "
                  f"steps {s['steps']}, w_skel {s['w_skel']}, tau_min {res['chosen_tau']:g} "
                  f"({res['chosen_by']}); {len(res['ours_failed'])} pairs failed:", ""]
        lines += _user_table(res["ours_subset"])
    summ = res["ours_subset"] if res["ours_pairs"] else res["all_pairs"]
    strata = [st for st in STRATA if any(st in d["strata"] for d in summ.values())]
    lines += ["", "MSE ×10³ by stratum (mean / median, n):", "", "| Method | " + " | ".join(strata) + " |",
              "|---|" + "---|" * len(strata)]
    for d in summ.values():
        cells = [f"{d['strata'][st]['mean']:.3f} / {d['strata'][st]['median']:.3f} ({d['strata'][st]['n']})"
                 if st in d["strata"] else "-" for st in strata]
        lines.append(f"| {d['label']} | " + " | ".join(cells) + " |")
    if res["val_sweep"]:
        lines += ["", f"tau_min sweep on {res['val_pairs']} {res['val_split']} pairs (ours via FK, MSE ×10³):", "",
                  "| tau_min | mean | median | p90 | max |", "|---|---|---|---|---|"]
        for t, d in res["val_sweep"].items():
            mark = "*" if abs(float(t) - res["chosen_tau"]) < 1e-9 else ""
            lines.append(f"| {float(t):g}{mark} | {d['mean']:.3f} | {d['median']:.3f} | {d['p90']:.3f} | {d['max']:.3f} |")
    lines += ["", "Worst pairs (MSE ×10³; root / body split; mean height offset of root and lowest foot, cm):", "",
              "| Method | pair | frames | MSE | Copy MSE | root / body | root dy / feet dy |",
              "|---|---|---|---|---|---|---|"]
    for m, ws in res["worst"].items():
        for w in ws[:5]:
            lines.append(f"| {METHOD_LABELS[m]} | {w['source']} -> {w['target']} '{w['motion']}' | {w['frames']} | "
                         f"{w['mse']:.2f} | {w['copy_mse']:.2f} | {w['mse_root']:.2f} / {w['mse_body']:.2f} | "
                         f"{w['root_dy_cm']:+.1f} / {w['feet_dy_cm']:+.1f} |")
    lines += ["", "Cost: " + "; ".join(f"{METHOD_LABELS[m]} {c['s_per_pair']:.3g} s per pair, {c['s_per_motion_s']:.3g} s "
                                       f"per second of motion ({c['pairs']} pairs)" for m, c in res["cost"].items())
              + f". Wall {res['wall_s']} s on {res['threads']} thread(s)."]
    if res.get("checkpoint"):
        lines.append(f"Model: {res['checkpoint']} (step {res['model_step']}).")
    return "\n".join(lines) + "\n"
