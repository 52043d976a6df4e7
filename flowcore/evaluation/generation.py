"""Generation (paper Table gen; issue 6): `evaluate_generation` and its Markdown table.

Held-out clips generated from their prompt, embedded by the learned evaluator
(flowcore.evaluation.evaluator) and scored with flowcore.evaluation.metrics against the real clips
and a nearest-neighbour retrieval baseline. Settings: flowcore.evaluation.settings.
Protocol: docs/RESULTS.md, "Generation".
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flowcore.base.errors import InputError
from flowcore.evaluation.common import (
    check_compatible,
    eval_hash,
    load_engine,
    motion_x_gen,
    progress_bar,
    share_text_encoder,
)
from flowcore.evaluation.evaluator import CacheView, Evaluator, PooledTextTable
from flowcore.evaluation.metrics import Estimate, clip_score, diversity, estimate, fid, multimodality, r_precision
from flowcore.evaluation.settings import GenerationSettings


@dataclasses.dataclass
class GenItem:
    clip: int
    length: int  # feature frames
    prompt: str  # the generation prompt (one phrasing)
    key: str


def generation_items(view: CacheView, split: str, sources: Sequence[str] | None, limit: int | None,
                     frames: int, seed: int) -> list[GenItem]:
    """Clips of the split with prompts, in a deterministic hash order (`limit` first)."""
    clips = [int(c) for c in view.clips(split, sources) if view.prompts[c] and view.clip_len[c] >= 3]
    clips.sort(key=lambda c: eval_hash(f"gen/{view.name[c]}/{view.character[c]}/{int(view.mirrored[c])}"))
    if limit is not None:
        clips = clips[:limit]
    rng = np.random.default_rng(seed)
    out = []
    for c in clips:
        ph = view.prompts[c]
        out.append(GenItem(c, min(int(view.clip_len[c]), frames), ph[int(rng.integers(len(ph)))], view.label_key(c)))
    return out


def generate_features(engine: Any, prompts: Sequence[str], skeletons: Sequence[Any], lengths: Sequence[int],
                      s: GenerationSettings, seed: int, bar: Any = None) -> list[np.ndarray]:
    """Text-to-motion in padded batches -> feature-unit arrays [L_i, D]."""
    from flowcore.model.flow import sample

    out: list[np.ndarray] = []
    for b, start in enumerate(range(0, len(prompts), s.batch)):
        P = list(prompts[start:start + s.batch])
        L = list(lengths[start:start + s.batch])
        T = max(L)
        fm = torch.arange(T)[None, :] < torch.tensor(L)[:, None]
        cond = engine.condition(P, list(skeletons[start:start + s.batch]))
        x = sample(engine.model, cond, T, frame_mask=fm, solver=s.solver, steps=s.steps, w_text=s.w_text,
                   w_skel=s.w_skel, seed=seed * 100_003 + b)
        feats = engine.denormalise(x)
        out += [feats[i, : L[i]] for i in range(len(P))]
        if bar is not None:
            bar.update(len(P))
    return out


def nearest_neighbour_features(view: CacheView, text_encoder: Any, prompts: Sequence[str], lengths: Sequence[int],
                               split: str = "train") -> tuple[list[np.ndarray], list[int]]:
    """For each prompt the TRAIN clip whose phrasing is closest (MiniLM mean-pooled cosine); its first
    frames (up to the requested length). Returns (features, clip indices)."""
    clips = [int(c) for c in view.clips(split) if view.prompts[c] and view.clip_len[c] >= 3]
    if not clips:
        raise InputError(f"the {split} split has no clips for the nearest-neighbour baseline", view.root)
    phr, owner = [], []
    for c in clips:
        for p in view.prompts[c]:
            phr.append(p)
            owner.append(c)
    table = PooledTextTable(text_encoder)
    bank = torch.nn.functional.normalize(table(phr), dim=-1)
    q = torch.nn.functional.normalize(table(list(prompts)), dim=-1)
    best = (q @ bank.T).argmax(dim=1).tolist()
    chosen = [owner[i] for i in best]
    return [view.clip_features(c, L) for c, L in zip(chosen, lengths)], chosen


def _real_multimodality(emb: np.ndarray, keys: Sequence[str], rng: np.random.Generator, n_pairs: int) -> float:
    """Mean distance between different real takes of one label (labels with >= 2 clips)."""
    by: dict[str, list[int]] = {}
    for i, k in enumerate(keys):
        by.setdefault(k, []).append(i)
    vals = []
    for idx in by.values():
        if len(idx) < 2:
            continue
        a = rng.integers(0, len(idx), n_pairs)
        b = (a + rng.integers(1, len(idx), n_pairs)) % len(idx)
        ia, ib = np.asarray(idx)[a], np.asarray(idx)[b]
        vals.append(np.linalg.norm(emb[ia] - emb[ib], axis=1).mean())
    return float(np.mean(vals)) if vals else float("nan")


def _half_fid(real: np.ndarray, emb: np.ndarray, rng: np.random.Generator) -> float:
    """FID of a row's motions of a random half B of the clips against the REAL motions of the other
    half A (for the real row: real B vs real A, the sampling noise floor). The same split protocol
    for every row keeps their sample sizes, and so FID's small-sample bias, equal."""
    n = len(real)
    if n < 4:
        return float("nan")
    p = rng.permutation(n)
    a, b = p[: n // 2], p[n // 2:]
    return fid(real[a], emb[b])


def _metric_draws(s: GenerationSettings, motion: list[np.ndarray], text: Callable[[np.random.Generator, int], np.ndarray],
                  real: np.ndarray, mm: list[np.ndarray] | None, real_keys: Sequence[str] | None = None
                  ) -> dict[str, Any]:
    """Metrics over s.repeats draws. motion: per generation run [N, d] (row i = clip i); text(rng, run)
    -> [N, d]; real [N, d]: the real clips' embeddings (FID reference); mm: per run [K, R, d] for
    multimodality, or real_keys for the real row (distance between takes of one label)."""
    vals: dict[str, list[float]] = {k: [] for k in ("R@1", "R@2", "R@3", "FID", "diversity", "multimodality",
                                                   "clip_score")}
    for r, rng in enumerate(np.random.default_rng(s.seed).spawn(s.repeats)):
        g = r % len(motion)
        m = motion[g]
        t = text(rng, g)
        pool = min(s.r_batch, len(m))
        if pool >= 2:
            rp = r_precision(t, m, top_k=3, batch=pool, rng=rng)
            for k in range(3):
                vals[f"R@{k + 1}"].append(float(rp[k]))
        vals["clip_score"].append(clip_score(t, m))
        if len(m) >= 2:
            vals["diversity"].append(diversity(m, n_pairs=min(s.div_pairs, len(m)), rng=rng))
        vals["FID"].append(_half_fid(real, m, rng))
        if real_keys is not None:
            vals["multimodality"].append(_real_multimodality(m, real_keys, rng, s.mm_pairs))
        elif mm is not None and mm[g].shape[1] >= 2:
            vals["multimodality"].append(multimodality(mm[g], n_pairs=s.mm_pairs, rng=rng))
    out = {k: estimate(v).to_dict() for k, v in vals.items()}
    out["r_precision_pool"] = min(s.r_batch, len(motion[0]))
    return out


def evaluate_generation(evaluator: Evaluator | str | Path, data: str | Path,
                        checkpoints: Sequence[tuple[str, str | Path | None]] = (("ours", None),),
                        settings: GenerationSettings | None = None, split: str = "test",
                        sources: Sequence[str] | None = None, limit: int | None = None, nn_baseline: bool = True,
                        progress: bool = True, view: CacheView | None = None) -> dict[str, Any]:
    """Paper Table gen on the `split` clips of cache `data` (protocol: docs/RESULTS.md, "Generation").
    checkpoints: (label, path or None = shipped default). Returns {"rows": [...], "settings": ..., ...}."""
    s = settings or GenerationSettings()
    t_start = time.time()
    ev = evaluator if isinstance(evaluator, Evaluator) else Evaluator.load(evaluator)
    view = view or CacheView(data)
    engines = [(label, load_engine(ck), ck) for label, ck in checkpoints]
    for _, eng, _ in engines:
        share_text_encoder(ev, eng)
        check_compatible(eng, view, ev)
    frames_cap = [ev.cfg.max_frames + 1] + [e.max_frames for _, e, _ in engines]
    frames = int(min(frames_cap + ([s.frames] if s.frames else [])))
    items = generation_items(view, split, sources, limit, frames, s.seed)
    if len(items) < 2:
        raise InputError(f"split {split!r} has {len(items)} usable clips; need at least 2", view.root)
    skels = [view.skeleton(it.clip) for it in items]
    lengths = [it.length for it in items]
    prompts = [it.prompt for it in items]
    keys = [it.key for it in items]

    def embed(feats: Sequence[np.ndarray], sks: Sequence[Any]) -> np.ndarray:
        return ev.embed_motion([motion_x_gen(f, sk, view.fps, s.embed_from, s.heading) for f, sk in zip(feats, sks)])

    rows: list[dict[str, Any]] = []
    # ---- real held-out motions
    t0 = time.time()
    real_feats = [view.clip_features(it.clip, it.length) for it in items]
    real = embed(real_feats, skels)
    phr_emb = {p: e for p, e in zip(sorted({p for it in items for p in view.prompts[it.clip]}),
                                    ev.embed_text(sorted({p for it in items for p in view.prompts[it.clip]})))}

    def real_text(rng: np.random.Generator, g: int) -> np.ndarray:
        return np.stack([phr_emb[view.prompts[it.clip][int(rng.integers(len(view.prompts[it.clip])))]] for it in items])

    row = {"label": "real held-out motions", "kind": "real", "n": len(items)}
    row.update(_metric_draws(s, [real], real_text, real, None, real_keys=keys))
    row["wall_s"] = round(time.time() - t0, 1)
    rows.append(row)
    gen_text = ev.embed_text(prompts)

    # ---- checkpoints
    mm_items = _mm_items(items, s.mm_prompts)
    for label, eng, ck in engines:
        t0 = time.time()
        motion_runs, mm_runs = [], []
        n_total = s.gen_repeats * (len(items) + len(mm_items) * s.mm_samples)
        bar = progress_bar(n_total, f"generate [{label}]", progress)
        for g in range(s.gen_repeats):
            feats = generate_features(eng, prompts, skels, lengths, s, seed=s.seed + 1 + g, bar=bar)
            motion_runs.append(embed(feats, skels))
            if mm_items and s.mm_samples >= 2:
                P = [items[i].prompt for i in mm_items for _ in range(s.mm_samples)]
                SK = [skels[i] for i in mm_items for _ in range(s.mm_samples)]
                LN = [lengths[i] for i in mm_items for _ in range(s.mm_samples)]
                mf = generate_features(eng, P, SK, LN, s, seed=10_000 + s.seed + g, bar=bar)
                mm_runs.append(embed(mf, SK).reshape(len(mm_items), s.mm_samples, -1))
        bar.close()
        gen_s = time.time() - t0
        row = {"label": label, "kind": "checkpoint", "checkpoint": str(eng.checkpoint),
               "checkpoint_hash": eng.checkpoint_hash, "model_step": int(eng.sidecar.step),
               "joint_attention": bool(eng.model.cfg.joint_attention), "n": len(items)}
        row.update(_metric_draws(s, motion_runs, lambda rng, g: gen_text, real, mm_runs or None))
        row["wall_s"] = round(time.time() - t0, 1)
        row["generate_s_per_clip"] = round(gen_s / max(1, n_total), 3)
        rows.append(row)

    # ---- nearest-neighbour retrieval baseline
    if nn_baseline:
        t0 = time.time()
        feats, chosen = nearest_neighbour_features(view, ev.text_encoder, prompts, lengths)
        nn_emb = embed(feats, [view.skeleton(c) for c in chosen])
        row = {"label": "nearest-neighbour retrieval (train)", "kind": "retrieval", "n": len(items),
               "exact_label_match": float(np.mean([view.label_key(c) == k for c, k in zip(chosen, keys)]))}
        row.update(_metric_draws(s, [nn_emb], lambda rng, g: gen_text, real, None))
        row["multimodality"] = Estimate(0.0, 0.0, 1).to_dict()  # deterministic: one motion per prompt
        row["wall_s"] = round(time.time() - t0, 1)
        rows.append(row)

    by_source: dict[str, int] = {}
    for it in items:
        by_source[str(view.source[it.clip])] = by_source.get(str(view.source[it.clip]), 0) + 1
    return {"evaluation": "generation", "data": str(view.root), "split": split, "sources": list(sources or []),
            "clips": len(items), "clips_by_source": by_source, "frames": frames, "fps": view.fps,
            "evaluator": str(ev.path) if ev.path else None, "evaluator_metrics": ev.sidecar.get("metrics"),
            "settings": dataclasses.asdict(s), "limit": limit, "rows": rows,
            "wall_s": round(time.time() - t_start, 1), "threads": torch.get_num_threads()}


def _mm_items(items: Sequence[GenItem], n: int) -> list[int]:
    """Up to n item indices with distinct label keys (for multimodality)."""
    seen, out = set(), []
    for i, it in enumerate(items):
        if it.key not in seen:
            seen.add(it.key)
            out.append(i)
        if len(out) >= n:
            break
    return out


def _fmt(e: dict[str, Any] | None, digits: int = 3) -> str:
    if not e or e.get("n", 0) == 0 or e.get("mean") is None or not np.isfinite(e["mean"]):
        return "-"
    if e.get("n", 1) > 1 and e.get("ci95"):
        return f"{e['mean']:.{digits}f} ± {e['ci95']:.{digits}f}"
    return f"{e['mean']:.{digits}f}"


def generation_markdown(res: dict[str, Any]) -> str:
    s = res["settings"]
    lines = [
        "| Method | R@1 ↑ | R@2 ↑ | R@3 ↑ | FID ↓ | Diversity → | MModality ↑ | CLIP-score ↑ |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        lines.append(f"| {r['label']} | {_fmt(r['R@1'])} | {_fmt(r['R@2'])} | {_fmt(r['R@3'])} | {_fmt(r['FID'], 4)} | "
                     f"{_fmt(r['diversity'])} | {_fmt(r['multimodality'])} | {_fmt(r['clip_score'])} |")
    notes = [
        "",
        f"{res['clips']} clips of the `{res['split']}` split ({', '.join(f'{k}: {v}' for k, v in res['clips_by_source'].items())}), "
        f"first {res['frames']} feature frames at {res['fps']:g} fps, each on its own skeleton. Sampling: {s['solver']} x "
        f"{s['steps']} steps, w_text {s['w_text']}, w_skel {s['w_skel']}; {s['gen_repeats']} generation run(s); "
        f"multimodality from {s['mm_prompts']} prompts x {s['mm_samples']} samples. Mean ± 95% CI over {s['repeats']} draws "
        f"(R-Precision batches of {res['rows'][0].get('r_precision_pool')}); motions embedded "
        f"{'as rendered (FK decode, re-encoded)' if s['embed_from'] == 'fk' else 'from the raw x_gen output'}.",
        "FID: generated motions of a random half of the prompts vs the real motions of the other half (real row: "
        "real vs real, the noise floor). Real row MModality: distance between takes of one label. Retrieval row: "
        "deterministic (MModality 0).",
    ]
    for r in res["rows"]:
        if r["kind"] == "checkpoint":
            notes.append(f"- {r['label']}: `{r['checkpoint']}` (step {r['model_step']}, joint attention "
                         f"{'on' if r['joint_attention'] else 'off'}), {r['generate_s_per_clip']} s per clip, {r['wall_s']} s.")
        if r["kind"] == "retrieval":
            notes.append(f"- retrieval returned a clip of the same label for {100 * r['exact_label_match']:.0f}% of prompts.")
    return "\n".join(lines + notes) + "\n"
