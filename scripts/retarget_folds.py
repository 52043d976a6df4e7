"""Leave-one-character-out retargeting folds (issue 25, item 4; docs/results/retarget_folds.md).

    OMP_NUM_THREADS=1 nice -n 5 python scripts/retarget_folds.py --data-root ../shared/data \\
        --cache /tmp/folds_cache --out docs/results [--pairs 40] [--ours-pairs 24]

Fold k holds out one Mixamo character (all six by default: Goblin_m, bent-knee rest pose, the one
character the shipped model never saw; BigVegas, heavy and wide; Kaya, slim and short; Aj; Mremireh_m,
tall; Vampire_m). Test pairs of a fold: the held-out character as target (Mixamo's retarget of the
motion = the ground truth), any other character as source, files of equal length. Validation pairs:
the pairs among the other five characters only. On validation each fold chooses (lowest mean MSE;
ties and MSE-neutral choices such as the path anchor by the hips error) the build rule's settings
(flowcore.motion.retarget_rule.RuleSettings, RULE_GRID) and, for ours, the floor step (RETARGET's
default `keep_source_floor`, or the rule with one of the grid's settings). Nothing is chosen on a
test pair.

Methods, each exactly as a user gets it at the defaults (world frame, real floor, whole clip):
- Copy, Copy + floor: `flowreel run --method copy | copy_floor` (flowcore.motion.baselines);
- Rule: `--method rule` with the fold's chosen setting (model-free);
- Ours: api.retarget at RETARGET's defaults (model transport, floor step keep_source_floor,
  postprocess); Ours + rule: the same with the rule as the floor step (RETARGET.floor_rule).
The model's raw transport (floor=False, postprocess=False) is computed once per pair and cached
under --cache (keyed by checkpoint hash, pair and transport settings); the floor steps and the
post-processing are applied to that same output, which is what api.retarget does
(tests/test_retarget_rule.py checks the identity), so sweeps reuse it. Baseline scores are cached too.

Pairs: per target character the first --pairs pairs in hash order for the model-free methods and,
for ours, the first --ours-pairs pairs whose target clip is outside the model's training split (the
model never saw the target clip; Goblin_m: never the character). Metric: the evaluation's
(flowcore.evaluation.retargeting.score_user): MSE x1e3 of world joint positions / target T-pose
height^2, world frame as delivered (first-frame root x/z aligned only); win = share of pairs with a
lower MSE than Copy on the same pairs. Also the hips error of ../shared/docs/mixamo-retarget-notes.md
(cm, mean per-frame 3D distance of the Hips joint, no alignment). Writes retarget_folds.json (every
pair) and retarget_folds.md; prints the table.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

FOLDS = ("Goblin_m", "BigVegas", "Kaya", "Aj", "Mremireh_m", "Vampire_m")
BUILD = {"Goblin_m": "bent-knee rest pose, short legs", "BigVegas": "heavy, wide hips, big feet",
         "Kaya": "slim, short", "Aj": "medium", "Mremireh_m": "tall, long legs", "Vampire_m": "tall, slim"}
RULE_GRID: dict[str, dict[str, Any]] = {  # name -> RuleSettings fields; chosen per fold on validation
    "ankle contact": dict(contact="ankle", stance_cm=0.0, chain_weight=1.0),
    "foot contact": dict(contact="foot", stance_cm=0.0, chain_weight=1.0),
    "foot contact, stance 2 cm": dict(contact="foot", stance_cm=2.0, chain_weight=1.0),
    "foot contact, stance 2 cm, chain 0.8": dict(contact="foot", stance_cm=2.0, chain_weight=0.8),
    "foot contact, stance 2 cm, chain 0.6": dict(contact="foot", stance_cm=2.0, chain_weight=0.6),
    "foot contact, stance 2 cm, chain 0.4": dict(contact="foot", stance_cm=2.0, chain_weight=0.4),
}
# the path anchor is MSE-neutral (the score aligns the first-frame root x/z): chosen on the hips
# error (no alignment) of this setting with anchor "origin" against "start"
ANCHOR_PROBE = ("foot contact, stance 2 cm",)
DEFAULT_RULE = "foot contact, stance 2 cm"  # set in main(): the entry RuleSettings() is


def _hash(s: str) -> str:
    return hashlib.sha256(s.encode("utf-8")).hexdigest()


class Data:
    """Mixamo motions (flowreel22) and character skeletons (the `mixamo/<Character>` path a user gives)."""

    def __init__(self, root: Path) -> None:
        from flowcore.evaluation.retargeting import bvh_header
        from flowcore.training.data import find_mixamo

        self.root = root
        self.specs = find_mixamo(root)
        self.split = {(sp.character, sp.name): sp.split for sp in self.specs}
        self.path = {(sp.character, sp.name): sp.path for sp in self.specs}
        self.frames = {k: bvh_header(p)[0] for k, p in self.path.items()}
        self.chars = sorted({sp.character for sp in self.specs})
        self._m: dict[tuple[str, str], Any] = {}
        self._s: dict[str, Any] = {}

    def motion(self, char: str, name: str) -> Any:
        from flowcore.motion.loading import load_motion

        k = (char, name)
        if k not in self._m:
            self._m[k] = load_motion(self.path[k], topology="flowreel22")
        return self._m[k]

    def skeleton(self, char: str) -> Any:
        from flowcore.model.api import resolve_skeleton

        if char not in self._s:
            self._s[char] = resolve_skeleton(str(self.root / "mixamo" / char), None)
        return self._s[char]

    def pairs_onto(self, target: str, keep: Callable[[str, str], bool] = lambda a, n: True) -> list[tuple[str, str, str]]:
        """(motion, source, target) onto `target`, files of equal length, keep(source, motion); hash order."""
        out = [(n, a, target) for (b, n) in self.path if b == target for a in self.chars
               if a != target and (a, n) in self.path and self.frames[(a, n)] == self.frames[(b, n)] and keep(a, n)]
        return sorted(out, key=lambda p: _hash("fold/" + "/".join(p)))


# ------------------------------------------------------------------------------------------ caching

class Cache:
    """Per-pair files under `root`: the model's raw transport (npz) and scores (json)."""

    def __init__(self, root: Path, tag: str) -> None:
        self.root = Path(root) / tag
        self.root.mkdir(parents=True, exist_ok=True)

    def _p(self, kind: str, key: str, ext: str) -> Path:
        return self.root / kind / f"{_hash(key)[:24]}.{ext}"

    def load_json(self, kind: str, key: str) -> Any | None:
        p = self._p(kind, key, "json")
        return json.loads(p.read_text()) if p.exists() else None

    def save_json(self, kind: str, key: str, value: Any) -> None:
        p = self._p(kind, key, "json")
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(".tmp")
        tmp.write_text(json.dumps(value))
        tmp.replace(p)

    def has_motion(self, key: str) -> bool:
        return self._p("model", key, "npz").exists()

    def load_motion(self, key: str, skeleton: Any) -> Any | None:
        from flowcore.motion.motion import Motion

        p = self._p("model", key, "npz")
        if not p.exists():
            return None
        z = np.load(p, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        return Motion(skeleton, z["local_rot"], z["root_pos"], float(z["fps"]), meta,
                      z["contacts"] if z["contacts"].size else None)

    def save_motion(self, key: str, m: Any) -> None:
        p = self._p("model", key, "npz")
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.stem + ".tmp.npz")
        np.savez(tmp, local_rot=np.asarray(m.local_rot), root_pos=m.root_pos, fps=m.fps,
                 contacts=np.zeros((0, 4), bool) if m.contacts is None else m.contacts,
                 meta=json.dumps(m.meta, default=str))
        tmp.replace(p)


def code_hash() -> str:
    """Hash of the code the scores depend on (the rule, the baselines, the post-processing, the metric)."""
    import ast

    def code(path: Path) -> str:  # the syntax tree without docstrings: comments and docs do not invalidate
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef) and node.name == "RuleSettings":  # its defaults: keyed where used
                for st in node.body:
                    if isinstance(st, ast.AnnAssign):
                        st.value = None
            body = getattr(node, "body", None)
            if isinstance(body, list) and body and isinstance(body[0], ast.Expr) \
                    and isinstance(getattr(body[0], "value", None), ast.Constant) and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
        return ast.dump(tree)

    root = Path(__file__).resolve().parents[1] / "flowcore"
    files = ("motion/retarget_rule.py", "motion/baselines.py", "motion/grounding.py", "motion/postprocess.py",
             "evaluation/retargeting.py", "evaluation/metrics.py")
    return _hash("".join(code(root / f) for f in files))[:12]


def model_key(engine: Any, pair: tuple[str, str, str]) -> str:
    from flowcore.base.defaults import RETARGET

    return json.dumps([engine.checkpoint_hash, *pair, RETARGET.tau_min, RETARGET.steps, RETARGET.w_skel,
                       RETARGET.seed, RETARGET.variant])


def model_raw(engine: Any, cache: Cache, data: Data, pair: tuple[str, str, str]) -> tuple[Any, float]:
    """api.retarget(floor=False, postprocess=False) at RETARGET's transport defaults, cached: (motion, model s)."""
    from flowcore.model import api

    n, a, b = pair
    key = model_key(engine, pair)
    tp = data.skeleton(b)
    m = cache.load_motion(key, tp)
    if m is not None:
        return m, float(m.meta.get("_model_s", 0.0))
    t0 = time.perf_counter()
    m = api.retarget(engine, data.motion(a, n), tp, floor=False, postprocess=False)
    dt = time.perf_counter() - t0
    m.meta["_model_s"] = round(dt, 3)
    cache.save_motion(key, m)
    return m, dt


# ------------------------------------------------------------------------------------------ methods

def _score(out: Any, gt: Any, tpose: Any) -> dict[str, float]:
    from flowcore.evaluation.retargeting import score_user

    r = score_user(out, gt, tpose, old=False)
    r["hips_cm"] = float(np.linalg.norm(out.positions()[:, 0] - gt.positions()[:, 0], axis=-1).mean())
    return {k: float(r[k]) for k in ("mse", "mse_root", "mse_body", "hips_cm", "root_dy_cm", "feet_dy_cm", "skate")
            if k in r}


def _default_rule() -> str:
    """The RULE_GRID entry that RuleSettings' defaults are (the path anchor aside, which the MSE does not see)."""
    from dataclasses import asdict, replace

    from flowcore.motion.retarget_rule import RuleSettings

    d = asdict(replace(RuleSettings(), anchor="start"))
    hits = [nm for nm in RULE_GRID if asdict(_settings(nm)) == d]
    if not hits:
        raise SystemExit(f"RuleSettings() defaults {d} are not in RULE_GRID: add them")
    return hits[0]


RULE_FIXED = dict(ik=True, path="rule", sit_lo=0.5, sit_hi=0.8, smooth_s=0.25, pivot_cm=1.0)  # the grid's other fields


def _settings(name: str, anchor: str = "start") -> Any:
    """RULE_GRID[name] with every other field spelled out (RULE_FIXED), so that scores do not depend on RuleSettings' defaults."""
    from flowcore.motion.retarget_rule import RuleSettings

    return RuleSettings(**(RULE_FIXED | RULE_GRID[name] | {"anchor": anchor}))


def baseline_scores(cache: Cache, data: Data, pair: tuple[str, str, str]) -> dict[str, Any]:
    """Copy, Copy + floor and each RULE_GRID setting (anchor "start"; ANCHOR_PROBE also "origin") on one pair, cached."""
    from flowcore.motion.baselines import copy_floor_retarget, copy_retarget
    from flowcore.motion.retarget_rule import rule_retarget

    key = json.dumps(["baselines-2", *pair, sorted(RULE_GRID.items()), ANCHOR_PROBE])
    hit = cache.load_json("baselines", key)
    if hit is not None:
        return hit
    n, a, b = pair
    src, gt, tp = data.motion(a, n), data.motion(b, n), data.skeleton(b)
    r: dict[str, Any] = {"copy": _score(copy_retarget(src, tp), gt, tp),
                         "copy_floor": _score(copy_floor_retarget(src, tp), gt, tp), "rule": {}, "rule_origin": {}}
    for name in RULE_GRID:
        r["rule"][name] = _score(rule_retarget(src, tp, _settings(name)), gt, tp)
    for name in ANCHOR_PROBE:
        r["rule_origin"][name] = _score(rule_retarget(src, tp, _settings(name, "origin")), gt, tp)
    cache.save_json("baselines", key, r)
    return r


def exact_floor_scores(cache: Cache, data: Data, pair: tuple[str, str, str]) -> dict[str, Any]:
    """The rule at its defaults with the exact rest floors (the rest files' root OFFSET y, which a
    flowreel Skeleton does not carry, so `--method rule` and api.retarget cannot use them), cached."""
    from flowcore.motion.retarget_rule import bvh_rest_root_height, rule_retarget

    from dataclasses import asdict

    from flowcore.motion.retarget_rule import RuleSettings

    key = json.dumps(["exact-floor", *pair, asdict(RuleSettings())])
    hit = cache.load_json("exact", key)
    if hit is not None:
        return hit
    n, a, b = pair
    h = [bvh_rest_root_height(data.root / "mixamo" / "tpose" / f"{c}.bvh.gz") for c in (a, b)]
    r = _score(rule_retarget(data.motion(a, n), data.skeleton(b), source_root_height=h[0], target_root_height=h[1]),
               data.motion(b, n), data.skeleton(b))
    cache.save_json("exact", key, r)
    return r


def ours_scores(engine: Any, cache: Cache, scores: Cache, data: Data, pair: tuple[str, str, str],
                rules: list[str]) -> dict[str, Any]:
    """Ours as api.retarget delivers it (RETARGET: the floor step, then postprocess): without a floor
    step, with the source's floor (keep_source_floor), with the rule (RuleSettings defaults: what
    RETARGET.floor_rule gives) and with the rule at each of `rules` (RULE_GRID names); cached per item."""
    from flowcore.base.defaults import RETARGET
    from flowcore.motion.baselines import keep_source_floor
    from flowcore.motion.postprocess import postprocess_motion
    from dataclasses import asdict

    from flowcore.motion.retarget_rule import RuleSettings, place_by_rule

    n, a, b = pair
    src = lambda: data.motion(a, n)  # noqa: E731 (loaded only on a cache miss)
    post = postprocess_motion if RETARGET.postprocess else (lambda m: m)
    steps: dict[str, Callable[[Any], Any]] = {
        "ours_nofloor": lambda m: m, "ours": lambda m: keep_source_floor(m, src()),
        "ours_rule_default": lambda m: place_by_rule(m, src(), RuleSettings())}
    steps |= {f"rule:{nm}": (lambda m, nm=nm: place_by_rule(m, src(), _settings(nm))) for nm in rules}
    r: dict[str, Any] = {"ours_rule": {}}
    raw = None
    for name, step in steps.items():
        key = json.dumps(["ours-3", engine.checkpoint_hash, *pair, name, RULE_GRID.get(name[5:]), RETARGET.postprocess,
                          asdict(RuleSettings()) if name == "ours_rule_default" else None])
        hit = scores.load_json("ours", key)
        if hit is None:
            if raw is None:
                raw, dt = model_raw(engine, cache, data, pair)
            hit = _score(post(step(raw)), data.motion(b, n), data.skeleton(b))
            scores.save_json("ours", key, hit)
        if name.startswith("rule:"):
            r["ours_rule"][name[5:]] = hit
        else:
            r[name] = hit
    # what api.retarget returns at RETARGET's defaults
    r["ours_default"] = r["ours_nofloor"] if not RETARGET.floor else \
        (r["ours_rule_default"] if RETARGET.floor_rule else r["ours"])
    return r


# ------------------------------------------------------------------------------------------ folds

def summary(vals: list[float], ref: list[float] | None = None) -> dict[str, Any]:
    a = np.asarray(vals, np.float64)
    out: dict[str, Any] = {"n": int(a.size), "mean": float(a.mean()), "median": float(np.median(a))}
    if ref is not None:
        out["win_vs_copy"] = float((a < np.asarray(ref, np.float64)).mean())
    return out


def run_fold(held: str, base: dict[tuple, dict], ours: dict[tuple, dict], allbase: dict[tuple, dict]) -> dict[str, Any]:
    """Choose on the pairs without `held` (validation), report on the pairs onto `held` (test).
    base: the model-free pairs; ours: the model's pairs (Copy and Rule from allbase, on the same pairs)."""
    val_b = [p for p in base if held not in p[1:]]
    test_b = [p for p in base if p[2] == held]
    vm = {k: float(np.mean([base[p]["rule"][k]["mse"] for p in val_b])) for k in RULE_GRID}
    rule = min(vm, key=vm.get)
    vh = {f"{k} | {an}": float(np.mean([base[p]["rule" if an == "start" else "rule_origin"][k]["hips_cm"]
                                        for p in val_b])) for k in ANCHOR_PROBE for an in ("start", "origin")}
    from flowcore.motion.retarget_rule import RuleSettings

    anchor = RuleSettings().anchor  # a convention, not chosen: MSE-neutral; the probe's hips errors are reported

    def table(ps: list[tuple]) -> dict[str, list[float]]:
        return {"Copy": [allbase[p]["copy"]["mse"] for p in ps],
                "Copy + floor": [allbase[p]["copy_floor"]["mse"] for p in ps],
                "Rule": [allbase[p]["rule"][rule]["mse"] for p in ps],
                f"Rule at its defaults (`--method rule` = '{DEFAULT_RULE}')": [allbase[p]["rule"][DEFAULT_RULE]["mse"]
                                                                              for p in ps]}

    def rule_hips(r: dict) -> float:
        return r["rule_origin"][rule]["hips_cm"] if anchor == "origin" and rule in r["rule_origin"] \
            else r["rule"][rule]["hips_cm"]

    fold: dict[str, Any] = {
        "held_out": held, "build": BUILD.get(held, ""), "val_pairs": len(val_b), "test_pairs": len(test_b),
        "rule_val_mse": vm, "rule_val_win": {k: float(np.mean([base[p]["rule"][k]["mse"] < base[p]["copy"]["mse"]
                                                               for p in val_b])) for k in RULE_GRID},
        "rule_chosen": rule, "anchor_val_hips_cm": vh, "anchor_chosen": anchor, "test_rows": table(test_b),
        "hips_cm": {"Copy": summary([base[p]["copy"]["hips_cm"] for p in test_b]),
                    "Copy + floor": summary([base[p]["copy_floor"]["hips_cm"] for p in test_b]),
                    "Rule": summary([rule_hips(base[p]) for p in test_b])}}
    if ours:
        val_o = [p for p in ours if held not in p[1:]]
        test_o = [p for p in ours if p[2] == held]
        # ours' floor step: none, the source's floor (RETARGET's default) or the rule at this fold's setting
        cand: dict[str, Callable[[dict], float]] = {"none": lambda r: r["ours_nofloor"]["mse"],
                                                    "source floor": lambda r: r["ours"]["mse"],
                                                    "rule": lambda r: r["ours_rule"][rule]["mse"]}
        ovm = {k: float(np.mean([f(ours[p]) for p in val_o])) for k, f in cand.items()}
        ovmed = {k: float(np.median([f(ours[p]) for p in val_o])) for k, f in cand.items()}
        ovwin = {k: float(np.mean([f(ours[p]) < allbase[p]["copy"]["mse"] for p in val_o])) for k, f in cand.items()}
        chosen = min(ovm, key=ovm.get)
        t = table(test_o)
        t["Ours (api.retarget at RETARGET defaults)"] = [ours[p]["ours_default"]["mse"] for p in test_o]
        t["Ours, no floor step"] = [ours[p]["ours_nofloor"]["mse"] for p in test_o]
        t["Ours + source floor"] = [ours[p]["ours"]["mse"] for p in test_o]
        t["Ours + rule (fold's rule setting)"] = [ours[p]["ours_rule"][rule]["mse"] for p in test_o]
        t["Ours + rule (RuleSettings defaults)"] = [ours[p]["ours_rule_default"]["mse"] for p in test_o]
        t["Ours, floor step chosen on val"] = [cand[chosen](ours[p]) for p in test_o]
        fold["ours_val"] = {"pairs": len(val_o), "mse_mean": ovm, "mse_median": ovmed, "win_vs_copy": ovwin,
                            "floor_step_chosen": chosen}
        fold["ours_test_rows"] = t
        fold["ours_test_pairs"] = [list(p) for p in test_o]
    fold["test_pairs_list"] = [list(p) for p in test_b]
    for k in ("test", "ours_test"):
        if k + "_rows" in fold:
            fold[k] = {m: summary(v, fold[k + "_rows"]["Copy"]) for m, v in fold[k + "_rows"].items()}
    return fold


def pooled(folds: list[dict[str, Any]], key: str) -> dict[str, Any]:
    """All folds' held-out pairs together, each method at its fold's choices."""
    if not all(key + "_rows" in f for f in folds):
        return {}
    rows: dict[str, list[float]] = {}
    for f in folds:
        for m, v in f[key + "_rows"].items():
            rows.setdefault(m, []).extend(v)
    return {m: summary(v, rows["Copy"]) for m, v in rows.items()}


def default_choice(folds: list[dict[str, Any]]) -> dict[str, Any]:
    """One setting for the shipped defaults from the folds' validation choices: the one chosen on the
    most folds, ties broken by the lower mean of the folds' validation means. Also the anchor and
    ours' floor step (the step chosen on the most folds' validation)."""
    from collections import Counter

    def pick(key: str, means: Callable[[dict], dict[str, float]]) -> tuple[str, dict[str, int]]:
        n = Counter(f[key] if key in f else f["ours_val"]["floor_step_chosen"] for f in folds)
        return min(n, key=lambda k: (-n[k], float(np.mean([means(f)[k] for f in folds])))), dict(n)

    rule, rn = pick("rule_chosen", lambda f: f["rule_val_mse"])
    anchor = folds[0]["anchor_chosen"]
    out: dict[str, Any] = {"rule": rule, "rule_votes": rn, "rule_settings": RULE_GRID[rule], "anchor": anchor}
    if all("ours_val" in f for f in folds):
        step, sn = pick("_ours", lambda f: f["ours_val"]["mse_mean"])
        out |= {"ours_floor_step": step, "ours_floor_step_votes": sn}
    return out


def markdown(res: dict[str, Any]) -> str:
    def table(title: str, key: str, npairs: str) -> list[str]:
        ls = [title, "", "| held-out target (build) | pairs | method | MSE x1e3 mean | median | win vs Copy |",
              "|---|---|---|---|---|---|"]
        for f in res["folds"]:
            if key not in f:
                continue
            for m, s in f[key].items():
                label = f"Rule ({f['rule_chosen']})" if m == "Rule" else m
                win = "-" if m == "Copy" else f"{100 * s['win_vs_copy']:.0f}%"
                ls.append(f"| {f['held_out']} ({f['build']}) | {s['n']} | {label} | {s['mean']:.3f} | "
                          f"{s['median']:.3f} | {win} |")
        pk = res["pooled"].get(key)
        if pk:
            for m, s in pk.items():
                win = "-" if m == "Copy" else f"{100 * s['win_vs_copy']:.0f}%"
                ls.append(f"| all folds pooled | {s['n']} | {m} | {s['mean']:.3f} | {s['median']:.3f} | {win} |")
        return ls + [""]

    a = res["args"]
    lines = ["# Retargeting across builds: leave-one-character-out folds", "",
             f"Command: `{res['command']}` ({res['wall_s']:.0f} s wall, reusing what --cache held; model "
             f"{res.get('checkpoint') or '-'}, hash {str(res.get('checkpoint_hash'))[:12]}).", "",
             "MSE x1e3 of world joint positions / target T-pose height^2, whole clips, world frame as delivered "
             "(only the first-frame root x/z aligned), against Mixamo's own retarget; win = share of pairs with a "
             "lower MSE than Copy. Each fold chooses its settings on the pairs among the other five characters "
             "and reports on the pairs onto the held-out character. The shipped model trained on every character "
             "but Goblin_m (on other clips than the target clips here), so only the Goblin_m fold is a held-out "
             "character for ours; the model-free methods are held out on every fold.", ""]
    def bar(sm: dict[str, Any]) -> Callable[[str], str]:
        c = sm["Copy"]
        return lambda m: ("pass" if sm[m]["mean"] < c["mean"] and sm[m]["median"] < c["median"]
                          and sm[m]["win_vs_copy"] >= 0.6 else "FAIL") + \
            f" ({sm[m]['mean']:.3f} / {sm[m]['median']:.3f} vs {c['mean']:.3f} / {c['median']:.3f}, {100 * sm[m]['win_vs_copy']:.0f}%)"

    if all("ours_test" in f for f in res["folds"]):
        lines += ["## The issue's bar per fold (mean AND median below Copy's, >= 60% of pairs won; ours' pairs)", "",
                  "| held-out target | Ours at the shipped defaults | Ours, each fold's own validation choices | "
                  "Rule at its defaults (model-free) | Rule, fold's choice |", "|---|---|---|---|---|"]
        for f in res["folds"]:
            b = bar(f["ours_test"])
            rd = next(m for m in f["ours_test"] if m.startswith("Rule at its defaults"))
            lines.append(f"| {f['held_out']} | {b('Ours (api.retarget at RETARGET defaults)')} | "
                         f"{b('Ours, floor step chosen on val')} | {b(rd)} | {b('Rule')} |")
        lines += ["", "The shipped defaults are one setting for all characters, picked by the folds' votes (below): "
                  "each fold's choice excluded its held-out character, but the vote pools all folds, so the "
                  "'shipped defaults' column is not fully held out; the 'own validation choices' column is.", ""]
    lines += table(f"## Model-free methods (first {a['pairs']} pairs per target character, hash order)", "test", "")
    lines += table(f"## With the model (first {a['ours_pairs']} pairs per target character whose target clip is "
                   "outside the model's training split; Copy / Rule on the same pairs)", "ours_test", "")
    lines += ["## Chosen on validation", "", "| fold | rule setting (val mean MSE) | ours' floor step (val mean MSE; val pairs) |",
              "|---|---|---|"]
    for f in res["folds"]:
        ov = f.get("ours_val", {})
        och = ov.get("floor_step_chosen", "-")
        lines.append(f"| {f['held_out']} | {f['rule_chosen']} ({f['rule_val_mse'][f['rule_chosen']]:.3f}) | "
                     f"{och} ({ov.get('mse_mean', {}).get(och, float('nan')):.3f}; {ov.get('pairs', 0)}) |")
    d = res["default_choice"]
    vh = {k: float(np.mean([f["anchor_val_hips_cm"][k] for f in res["folds"]])) for k in res["folds"][0]["anchor_val_hips_cm"]}
    lines += ["", f"Shipped defaults from these choices (the setting chosen on the most folds): rule '{d['rule']}' "
              f"(votes {d['rule_votes']}), path anchor '{d['anchor']}' (flowreel's convention, MSE-neutral; the "
              "validation hips error, mean over folds, is " + ", ".join(f"{k} {v:.2f} cm" for k, v in vh.items()) + ")"
              + (f"; ours' floor step '{d['ours_floor_step']}' (votes {d['ours_floor_step_votes']})"
                 if "ours_floor_step" in d else "") + "."]
    lines += ["", "Hips error (cm, mean per-frame 3D distance of the Hips joint, no alignment), model-free test pairs:", "",
              "| fold | Copy mean / median | Copy + floor | Rule |", "|---|---|---|---|"]
    for f in res["folds"]:
        h = f["hips_cm"]
        lines.append(f"| {f['held_out']} | " + " | ".join(f"{h[m]['mean']:.2f} / {h[m]['median']:.2f}"
                                                          for m in ("Copy", "Copy + floor", "Rule")) + " |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-root", default="../shared/data")
    ap.add_argument("--cache", default="/tmp/folds_cache")
    ap.add_argument("--out", default="docs/results")
    ap.add_argument("--folds", default=",".join(FOLDS), help="held-out characters, comma-separated")
    ap.add_argument("--pairs", type=int, default=40, help="pairs per target character for the model-free methods")
    ap.add_argument("--ours-pairs", type=int, default=24, help="pairs per target character for ours (0: no model)")
    ap.add_argument("--checkpoint", default=None, help="model (default: the shipped one)")
    ap.add_argument("--model-only", action="store_true", help="fill the model cache and stop")
    ap.add_argument("--exact-floor", action="store_true",
                    help="also the rule with the exact rest floors (root OFFSETs), model-free pairs: what carrying them would give")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    t0 = time.time()
    global DEFAULT_RULE
    DEFAULT_RULE = _default_rule()
    data = Data(Path(args.data_root))
    folds = [c.strip() for c in args.folds.split(",") if c.strip()]
    unknown = sorted(set(folds) - set(data.chars))
    if unknown:
        raise SystemExit(f"unknown characters {unknown}; available: {', '.join(data.chars)}")
    engine = None
    if args.ours_pairs:
        from flowcore.model.api import Engine

        engine = Engine.load(args.checkpoint)
    cache = Cache(Path(args.cache), "model")  # the model's raw transport: independent of the floor steps' code
    scores = Cache(Path(args.cache), "scores-" + code_hash())  # scores: invalid once the rule or a baseline changes
    ours_pairs = []
    if engine is not None:
        for c in data.chars:
            ours_pairs += data.pairs_onto(c, lambda a, n, c=c: data.split[(c, n)] != "train")[: args.ours_pairs]
    base_pairs = sorted({p for c in data.chars for p in data.pairs_onto(c)[: args.pairs]} | set(ours_pairs))
    base = {}
    if not args.model_only:
        for i, p in enumerate(base_pairs):
            base[p] = baseline_scores(scores, data, p)
            if (i + 1) % 20 == 0:
                print(f"baselines {i + 1}/{len(base_pairs)}", flush=True)
    if engine is not None:
        for i, p in enumerate(ours_pairs):
            if cache.has_motion(model_key(engine, p)):
                continue
            _, dt = model_raw(engine, cache, data, p)
            print(f"model {i + 1}/{len(ours_pairs)} {p[1]} -> {p[2]} '{p[0]}' ({data.frames[p[1:2] + p[:1]]} frames): "
                  f"{dt:.1f} s", flush=True)
        if args.model_only:
            return 0
    # the model-free table: the first --pairs per target; the ours table: ours' pairs
    sel = {p: base[p] for c in data.chars for p in data.pairs_onto(c)[: args.pairs]}
    rules = sorted({run_fold(held, sel, {}, base)["rule_chosen"] for held in folds})  # what the folds choose
    ours = {}
    for i, p in enumerate(ours_pairs):
        ours[p] = ours_scores(engine, cache, scores, data, p, rules)
        if (i + 1) % 20 == 0:
            print(f"ours scored {i + 1}/{len(ours_pairs)}", flush=True)
    res: dict[str, Any] = {"command": "python scripts/retarget_folds.py " + " ".join(sys.argv[1:]), "args": vars(args),
                           "checkpoint": None if engine is None else str(engine.checkpoint),
                           "checkpoint_hash": None if engine is None else engine.checkpoint_hash,
                           "rule_grid": RULE_GRID, "anchor_probe": ANCHOR_PROBE, "folds": []}
    for held in folds:
        res["folds"].append(run_fold(held, sel, ours, base))
        if args.exact_floor:
            f = res["folds"][-1]
            ps = [p for p in sel if p[2] == held]
            f["test_rows"]["Rule (defaults), exact rest floor (not reachable by users)"] = \
                [exact_floor_scores(scores, data, p)["mse"] for p in ps]
            f["test"] = {m: summary(v, f["test_rows"]["Copy"]) for m, v in f["test_rows"].items()}
    res["pooled"] = {k: pooled(res["folds"], k) for k in ("test", "ours_test")}
    res["default_choice"] = default_choice(res["folds"])
    res["pairs"] = {"base": [list(p) + [base[p]] for p in base_pairs], "ours": [list(p) + [ours[p]] for p in ours_pairs]}
    res["wall_s"] = round(time.time() - t0, 1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = markdown(res)
    for name, text in (("retarget_folds.json", json.dumps(res, indent=1)), ("retarget_folds.md", md)):
        tmp = out / (name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(out / name)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
