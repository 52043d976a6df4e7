"""The paper's three evaluations on our data (issue 6): generation, retargeting, editing.

All three read clips from a data cache (flowcore.training.data; `CacheView`), run a checkpoint through
flowcore.model.api.Engine + flowcore.model.flow / flowcore.model.flowedit in padded batches, and return plain dicts
(JSON-able) that `flowcore.cli.eval` writes as JSON + Markdown. Every setting that changes a
number is recorded in the result's `settings`.

Generation (paper Table gen) - `evaluate_generation`
  Test clips of the held-out split (first `frames` frames; the clip's own skeleton; one phrasing per
  clip drawn with the seed) are generated from their prompt. The evaluator (flowcore.evaluation.evaluator) embeds
  texts and motions. Motions are embedded as RENDERED by default (`embed_from="fk"`): the features are
  decoded by FK on the skeleton (what a user sees) and re-encoded, for every row alike (real clips
  too); `"gen"` embeds the model's raw x_gen output instead. Metrics (flowcore.evaluation.metrics): R-Precision
  top 1/2/3 in shuffled batches of 32, FID against the real test embeddings, diversity (300 random
  pairs), multimodality (pairs of generations of one prompt), CLIP-score (mean cosine). FID is
  split-half for every row alike: a draw splits the clips into random halves A and B and compares the
  row's motions of B with the REAL motions of A (the real row: real B vs real A, the noise floor), so
  all rows share one sample size and one small-sample bias. `repeats` draws (default 20) give mean
  +- 1.96 sigma / sqrt(n): a draw reshuffles the R-Precision batches, the FID halves and the
  diversity/multimodality pairs and, for the real row, redraws the phrasing per clip; with
  `gen_repeats` > 1 draw r uses generation run r mod gen_repeats (an independent sampling seed).
  Rows: real held-out motions (the ceiling; multimodality = distance between different takes of one
  label), each checkpoint, and the nearest-neighbour retrieval baseline (the TRAIN clip whose phrasing
  has the highest MiniLM mean-pooled cosine to the prompt, first frames).

Retargeting as a user sees it (paper Table retargeting; the default of `flowreel eval retarget`) -
`evaluate_retarget_user`
  Pairs straight from the Mixamo BVH files (flowcore.training.data.find_mixamo's splits): source = a motion file
  on character A, ground truth = the same file on character B (same frame count; other lengths are
  other takes and are left out), target = a clip of the split. Both loaded as `flowreel retarget`
  loads them (load_motion, flowreel22: whole clip, 60 fps, world frame, real floor y = 0); target
  skeleton = api.resolve_skeleton of the character folder (its T-pose file). Methods: Copy, Copy + IK
  (flowcore.motion.baselines) on all test pairs; ours = api.retarget with the user's defaults
  (flowcore.base.defaults.RETARGET), scored as returned (postprocess=False) and post-processed, on a
  stratified hash subset, tau_min chosen on validation pairs (lowest mean MSE) then fixed. Error
  (`user_retarget_errors`): the output as delivered, only its first-frame root x/z aligned to the
  ground truth (SAN); NO re-flooring and NO canonicalisation (they hide floating / sunk characters and
  wrong facing); at the ground truth's frame rate over the whole clip; MSE = mean over (T, J, xyz) of
  the squared joint-position error / target T-pose height^2 x 10^3; split into root and body-on-GT-root
  parts. Per-pair win rate against Copy, mean / median / p90 / max, worst pairs, strata (unseen
  motion / character / both), cost per pair and per second of motion, and the old protocol's MSE of
  the same outputs as a labelled secondary column (`old_protocol_mse`).

Retargeting, old cache protocol (secondary: `--protocol cache`) - `evaluate_retarget`
  Mixamo pairs: target = a clip of the split (held-out motions and the held-out character), source =
  the same motion file on another character, with the same frame count (Mixamo's retarget keeps it;
  files of different length are other takes); Mixamo's own retarget (the target file) is ground truth.
  Both are read from the cache (exact FK decode of the stored features, first `frames` frames), so
  each sits in its own canonical frame (first-frame root at x = z = 0 facing +Z, floor at y = 0).
  Error convention (SAN): global joint-position MSE averaged over (T, J, xyz), divided by the target's
  T-pose height squared (`Skeleton.height`: head joint to lowest foot joint), x 10^3. Before the
  error, every motion is put on its own floor (lowest-10% foot-joint height = 0, the canonicalisation
  rule, computed on the evaluated frames) and translated in the floor plane so its first-frame root is
  at the origin; no rotation is fitted. Foot skate: mean horizontal foot-joint speed (cm/s) on frames
  the METHOD labels as contact (ours: the model's x_gen contact channels; Copy: the source's labels,
  which it copies). Contact accuracy: agreement of those labels with the ground truth's (the cache's
  contact channels), per label and per frame (all four right); also of labels derived from the
  output positions by flowcore.motion.contacts.foot_contacts (the rule that made the ground truth's), since
  FlowEdit keeps the source's contact channels almost exactly, so its labels equal Copy's.
  Rows: Copy (source local rotations on the target skeleton, root translation scaled by the ratio of
  T-pose hip heights), Copy + foot IK (flowcore.motion.postprocess on the source labels), ours with the direct
  position decode of x_ret, ours via FK (paper), ours + post-processing. The FlowEdit start step
  tau_min = k / 100 is swept (k in 5, 10, 20, 30, 40; a start at tau integrates round((1 - tau) *
  steps) Euler steps) and reported per step; the setting of the main table is the one with the lowest
  mean FK error on the VAL pairs (never chosen per test pair; the per-pair oracle is shown, labelled).
  Unseen presets (tall, child, ...: no ground truth): bone-length conformity error
  (metrics.bone_length_error; ~0 by construction for FK, not for the direct decode) and foot skate.

Editing (paper Sec. Motion Editing; automatic proxies for its user study) - `evaluate_edit`
  Bandai clips of the split get a text edit: style (same action, another style) or hand (wave/raise
  with another hand, same style). Edit accuracy: the evaluator retrieves the target prompt for the
  edited motion among the candidates of its family (7 styles / 3 hand variants; chance 1/7, 1/3).
  Source preservation (both motions FK-decoded on the source skeleton, canonical frame): DTW distance
  of the root path (xz, cm per matched frame), timing offset (mean |i - j| / fps along the DTW path of
  [root position, root-relative lower-body joints], s), and for hand edits the frame-aligned mean
  distance of the root-relative lower-body joints (the unedited part, cm). Methods: FlowEdit at each
  tau_min of the sweep, regeneration from scratch with the target prompt, MDM-style mask inpainting
  (sampling with the target prompt while the known channels of x_tau are replaced by the noised source
  at every step and by the source at the end; known = the root trajectory for style edits, root +
  lower body for hand edits), and the unedited source (reference). `plot_edit_tradeoff` draws edit
  accuracy against preservation over tau_min (PNG).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flowcore.base import defaults as _defaults
from flowcore.motion.baselines import copy_retarget
from flowcore.base.defaults import EDIT
from flowcore.base.errors import InputError
from flowcore.evaluation.evaluator import CacheView, Evaluator, TextTable
from flowcore.evaluation.metrics import (
    Estimate,
    bone_length_error,
    clip_score,
    contact_accuracy,
    diversity,
    fid,
    mse_height_normalised,
    multimodality,
    r_precision,
)

Progress = Callable[[str, int], Any] | None

LOWER_BODY_ROLES = ("left_hip", "left_knee", "left_ankle", "left_toe", "right_hip", "right_knee", "right_ankle",
                    "right_toe")
DEFAULT_PRESETS = ("tall", "short", "short_legs", "long_legs", "long_arms", "short_arms", "child", "wide")
RETARGET_TAUS = (0.05, 0.10, 0.20, 0.30, 0.40)
EDIT_TAUS = (0.05, 0.10, 0.20, 0.35, 0.50)
HAND_FAMILIES = {
    "wave": ("wave-left-hand", "wave-right-hand", "wave-both-hands"),
    "raise": ("raise-up-left-hand", "raise-up-right-hand", "raise-up-both-hands"),
}


# ============================================================================== shared helpers


def _hash(s: str) -> float:
    from flowcore.training.data import unit_hash

    return unit_hash("eval/" + s)


def _bar(total: int, desc: str, progress: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="clip", disable=not progress, file=sys.stderr, dynamic_ncols=True,
                leave=False)


def estimate(values: Sequence[float]) -> Estimate:
    """Mean and 95% CI half-width (1.96 sigma / sqrt(n)) of repeated draws (flowcore.evaluation.metrics.repeated's rule)."""
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return Estimate(float("nan"), float("nan"), 0)
    ci = 1.96 * v.std(ddof=1) / np.sqrt(v.size) if v.size > 1 else 0.0
    return Estimate(float(v.mean()), float(ci), int(v.size))


_ENGINES: dict[tuple[str, str], Any] = {}


def load_engine(checkpoint: Any):
    """An api.Engine for a checkpoint path (None = the shipped default) or an Engine as is. Engines are
    kept per process (the last two, keyed by directory and file digest), so the evaluations of one
    process (tests, a notebook) do not reload the model and its text encoder."""
    from flowcore.model.api import DEFAULT_CHECKPOINT, Engine, file_digest
    from flowcore.model.checkpoint import MODEL_SIDECAR, MODEL_WEIGHTS, resolve_checkpoint_dir

    if isinstance(checkpoint, Engine):
        return checkpoint
    path = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
    try:
        d = resolve_checkpoint_dir(path)
        key = (str(d.resolve()), file_digest([d / MODEL_WEIGHTS, d / MODEL_SIDECAR]))
    except (InputError, OSError):
        return Engine.load(checkpoint)  # let Engine.load raise its own message
    if key not in _ENGINES:
        while len(_ENGINES) >= 2:
            _ENGINES.pop(next(iter(_ENGINES)))
        _ENGINES[key] = Engine.load(checkpoint)
    return _ENGINES[key]


def share_text_encoder(evaluator: Evaluator, engine: Any) -> None:
    """Give the evaluator the engine's text encoder when it is the same model (saves a load)."""
    te = evaluator.sidecar.get("text_encoder", {})
    if evaluator._encoder is None and getattr(engine.text, "id", None) == te.get("id") and \
            int(getattr(engine.text, "max_tokens", -1)) == int(te.get("max_tokens", 128)):
        base = getattr(engine.text, "encoder", engine.text)  # behind the prompt cache: the encoder itself
        evaluator._encoder = getattr(base, "loaded", base)


def clip_motion(view: CacheView, c: int, feat: np.ndarray | None = None, frames: int | None = None):
    """The clip as a Motion (exact FK decode of its features on its own skeleton; canonical frame),
    contacts from its x_gen channels."""
    from flowcore.model.features import decode_ret_fk

    f = view.clip_features(c, frames) if feat is None else feat
    lay = view.layout
    return decode_ret_fk(f[:, lay.ret], view.skeleton(c), fps=view.fps, x_gen=f[:, lay.gen],
                         meta={"source": f"cache clip {c}: {view.character[c]} {view.name[c]}"})


def rendered_x_gen(feat: np.ndarray, skeleton, fps: float) -> np.ndarray:
    """x_gen [L-1, D_gen] of features [L, D] as rendered: FK decode of x_ret (leaves and contacts from
    x_gen) on `skeleton`, re-encoded."""
    from flowcore.model.features import FeatureLayout, decode_ret_fk, encode_gen

    lay = FeatureLayout(skeleton.num_joints)
    m = decode_ret_fk(feat[:, lay.ret], skeleton, fps=fps, x_gen=feat[:, lay.gen])
    return encode_gen(m).astype(np.float64)


def motion_x_gen(feat: np.ndarray, skeleton, fps: float, embed_from: str) -> np.ndarray:
    if embed_from == "fk":
        return rendered_x_gen(feat, skeleton, fps)
    if embed_from == "gen":
        from flowcore.model.features import FeatureLayout

        return np.asarray(feat[:, FeatureLayout(skeleton.num_joints).gen], np.float64)
    raise InputError(f"embed_from must be 'fk' or 'gen', got {embed_from!r}")


def _pad_batch(engine: Any, feats: Sequence[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    """Feature-unit arrays [L_i, D] -> normalised [B, T, D] (zeros at padding) and mask [B, T]."""
    T = max(len(f) for f in feats)
    D = feats[0].shape[1]
    x = torch.zeros(len(feats), T, D)
    m = torch.zeros(len(feats), T, dtype=torch.bool)
    for i, f in enumerate(feats):
        x[i, : len(f)] = engine.normalise(f)
        m[i, : len(f)] = True
    return x, m


def check_compatible(engine: Any, view: CacheView, evaluator: Evaluator | None = None) -> None:
    """The checkpoint (and evaluator) must use the cache's frame rate and feature layout."""
    D = int(engine.model.cfg.d_feature)
    if D != view.layout.D or tuple(engine.joint_names) != tuple(view.joint_names):
        raise InputError(f"checkpoint {engine.checkpoint} has {D} feature channels on joints "
                         f"{list(engine.joint_names)[:4]}..., the cache {view.layout.D} on {list(view.joint_names)[:4]}...; "
                         "evaluate on a cache built for this model's topology", view.root)
    if abs(engine.fps - view.fps) > 1e-6:
        raise InputError(f"checkpoint {engine.checkpoint} runs at {engine.fps:g} fps but the cache at {view.fps:g} fps",
                         view.root)
    if evaluator is not None and evaluator.cfg.d_gen != view.layout.D_gen:
        raise InputError(f"the evaluator reads {evaluator.cfg.d_gen} x_gen channels, the cache has {view.layout.D_gen}",
                         evaluator.path)


def model_frames(engine: Any, frames: int | None) -> int:
    return int(engine.max_frames if frames is None else min(int(frames), engine.max_frames))


# ============================================================================== generation


@dataclasses.dataclass
class GenerationSettings:
    """Sampling and metric settings of `evaluate_generation` (defaults: see flowcore.cli.eval)."""

    solver: str = _defaults.GENERATE.solver  # what `flowreel generate` uses (flowcore.base.defaults.GENERATE)
    steps: int = _defaults.GENERATE.steps
    w_text: float = _defaults.GENERATE.w_text
    w_skel: float = _defaults.GENERATE.w_skel
    batch: int = 16
    repeats: int = 20
    gen_repeats: int = 1
    mm_prompts: int = 16
    mm_samples: int = 4
    r_batch: int = 32
    div_pairs: int = 300
    mm_pairs: int = 10
    seed: int = 0
    embed_from: str = "fk"
    frames: int | None = None  # feature frames per clip (default: min of the models' windows)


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
    clips.sort(key=lambda c: _hash(f"gen/{view.name[c]}/{view.character[c]}/{int(view.mirrored[c])}"))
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
    table = TextTable(text_encoder)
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
    """Paper Table gen on the `split` clips of cache `data` (see module doc). checkpoints: (label,
    path or None = shipped default). Returns {"rows": [...], "settings": ..., ...}."""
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
        return ev.embed_motion([motion_x_gen(f, sk, view.fps, s.embed_from) for f, sk in zip(feats, sks)])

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
        bar = _bar(n_total, f"generate [{label}]", progress)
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


# ============================================================================== retargeting


@dataclasses.dataclass
class RetargetSettings:
    taus: tuple[float, ...] = RETARGET_TAUS
    steps: int = 40  # Euler steps of the full [0, 1] grid; a start at tau integrates round((1 - tau) * steps)
    w_skel: float = 0.8
    batch: int = 8
    limit: int | None = 40  # test pairs
    val_limit: int | None = 20  # validation pairs (choose tau)
    presets: tuple[str, ...] = DEFAULT_PRESETS
    preset_sources: int = 6
    default_tau: float = 0.2  # used when there are no validation pairs
    frames: int | None = None
    seed: int = 0


def floor_aligned(positions: np.ndarray, skeleton) -> np.ndarray:
    """Positions [T, J, 3] on their own floor (lowest-10% foot-joint height = 0) with the first-frame
    root at x = z = 0 (the alignment of the retargeting error)."""
    from flowcore.model.features import floor_height

    p = np.asarray(positions, np.float64)
    return p - np.array([p[0, 0, 0], floor_height(p, skeleton), p[0, 0, 2]])


def foot_joints(skeleton) -> list[int]:
    return skeleton.contact_joints()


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
        out["skate"] = foot_skate(pred, pc, foot_joints(skeleton), fps)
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
    pairs.sort(key=lambda p: _hash(f"pair/{view.name[p[1]]}/{view.character[p[0]]}/{view.character[p[1]]}"))
    return pairs if limit is None else pairs[:limit]


def transport_batch(engine: Any, feats: Sequence[np.ndarray], src_skels: Sequence[Any], tgt_skels: Sequence[Any],
                    src_prompts: Sequence[str], tgt_prompts: Sequence[str], tau: float, steps: int,
                    w_src: tuple[float, float], w_tgt: tuple[float, float], seed: int) -> list[torch.Tensor]:
    """FlowEdit (flowcore.model.flowedit) for a padded batch -> normalised outputs [L_i, D]."""
    from flowcore.model.flowedit import flowedit

    x, fm = _pad_batch(engine, feats)
    cs = engine.condition(list(src_prompts), list(src_skels))
    ct = engine.condition(list(tgt_prompts), list(tgt_skels))
    y = flowedit(engine.model, x, cs, ct, w_src=w_src, w_tgt=w_tgt, tau_min=tau, steps=max(1, steps), seed=seed,
                 frame_mask=fm)
    return [y[i, : len(f)] for i, f in enumerate(feats)]


def grid_steps(tau: float, steps: int) -> int:
    """Euler steps of a FlowEdit started at tau on a `steps`-interval [0, 1] grid."""
    return max(1, int(round((1.0 - tau) * steps)))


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
                         "skate": foot_skate(pos, m.contacts, foot_joints(tgt_skel), fps)}
        else:
            out[name] = retarget_errors(pos, gt_pos, tgt_skel, m.contacts, gt_contacts, fps)
    return out


def _summ(vals: Iterable[float]) -> dict[str, float]:
    v = np.asarray([x for x in vals if x is not None and np.isfinite(x)], np.float64)
    if v.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
            "max": float(v.max()), "n": int(v.size)}


def _aggregate(per_pair: Sequence[dict[str, float]]) -> dict[str, dict[str, float]]:
    keys = sorted({k for d in per_pair for k in d})
    return {k: _summ(d.get(k, float("nan")) for d in per_pair) for k in keys}


def _sweep(engine: Any, view: CacheView, pairs: Sequence[tuple[int, int]], s: RetargetSettings, frames: int,
           progress: bool, desc: str) -> dict[float, list[dict[str, dict[str, float]]]]:
    """Per tau, per pair: {"fk"|"direct"|"post": metrics}."""
    out: dict[float, list[dict[str, dict[str, float]]]] = {}
    bar = _bar(len(pairs) * len(s.taus), desc, progress)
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
    """Paper Table retargeting on Mixamo pairs of the cache + unseen presets (see module doc)."""

    s = settings or RetargetSettings()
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
        val = {tau: _aggregate([r["fk"] for r in rows]) for tau, rows in vs.items()}
        chosen = min(val, key=lambda tau: val[tau]["mse"]["mean"])
        how = f"lowest mean FK MSE on {len(val_pairs)} {val_split} pairs"
    else:
        chosen = float(s.default_tau)
        how = f"no {val_split} pairs in this cache: default tau_min {chosen}"

    # ---- test: Copy baselines and the sweep
    copy = _copy_rows(view, test_pairs, frames)
    ts = _sweep(engine, view, test_pairs, s, frames, progress, "retarget test sweep")
    sweep = {tau: {k: _aggregate([r[k] for r in rows]) for k in ("fk", "direct", "post")} for tau, rows in ts.items()}
    oracle = [min((ts[tau][i]["fk"] for tau in ts), key=lambda d: d["mse"]) for i in range(len(test_pairs))]
    main = {"Copy": _aggregate(copy["copy"]), "Copy + foot IK": _aggregate(copy["copy_ik"]),
            "Ours, direct position decode": sweep[chosen]["direct"], "Ours, via FK": sweep[chosen]["fk"],
            "Ours + post-processing": sweep[chosen]["post"],
            "Ours via FK, per-pair oracle tau (uses ground truth)": _aggregate(oracle)}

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
    clips.sort(key=lambda c: _hash(f"preset/{view.name[c]}/{view.character[c]}"))
    clips = clips[: s.preset_sources]
    jobs = [(c, p) for c in clips for p in s.presets]
    per: dict[str, dict[str, list[dict[str, float]]]] = {p: {"copy": [], "copy_ik": [], "fk": [], "direct": [], "post": []}
                                                         for p in s.presets}
    bar = _bar(len(jobs), "retarget presets", progress)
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
                                  "skate": foot_skate(pos, m.contacts, foot_joints(tk), view.fps)})
        bar.update(len(chunk))
    bar.close()
    return {"tau": tau, "sources": [f"{view.character[c]} {view.name[c]}" for c in clips],
            "per_preset": {p: {k: _aggregate(v) for k, v in d.items()} for p, d in per.items()},
            "all": {k: _aggregate([r for p in per for r in per[p][k]]) for k in ("copy", "copy_ik", "fk", "direct", "post")}}


def _mm(d: dict[str, Any] | None, key: str, digits: int = 3, scale: float = 1.0) -> str:
    if not d or key not in d or not d[key].get("n"):
        return "-"
    v = d[key]
    return f"{scale * v['mean']:.{digits}f} / {scale * v['median']:.{digits}f}"


def _m(d: dict[str, Any] | None, key: str, digits: int = 3, scale: float = 1.0) -> str:
    if not d or key not in d or not d[key].get("n"):
        return "-"
    return f"{scale * d[key]['mean']:.{digits}f}"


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
        lines.append(f"| {name} | {_mm(d, 'mse')} | {_mm(d, 'skate')} | {_m(d, 'contact_acc')} | "
                     f"{_m(d, 'frame_contact_acc')} | {_m(d, 'contact_acc_pos')} | {_m(d, 'frame_contact_acc_pos')} | "
                     f"{_m(d, 'bone_err', 4)} |")
    lines += ["", "Start-step sweep on the test pairs (tau_min = k/100; MSE ×10³ mean / median; "
              "the chosen step is fixed on validation, marked *):", "",
              "| k | MSE FK | MSE direct | MSE FK + post | skate FK | skate FK + post | val MSE FK (mean) |",
              "|---|---|---|---|---|---|---|"]
    for tau, d in res["sweep"].items():
        v = res["val_sweep"].get(tau)
        mark = "*" if abs(float(tau) - res["chosen_tau"]) < 1e-9 else ""
        lines.append(f"| {round(100 * float(tau))}{mark} | {_mm(d['fk'], 'mse')} | {_mm(d['direct'], 'mse')} | "
                     f"{_mm(d['post'], 'mse')} | {_m(d['fk'], 'skate')} | {_m(d['post'], 'skate')} | "
                     f"{_m(v, 'mse') if v else '-'} |")
    pr = res.get("presets")
    if pr:
        lines += ["", f"Unseen skeleton presets (no ground truth; {len(pr['sources'])} {res['split']} source clips x "
                  f"{len(pr['per_preset'])} presets, tau_min {pr['tau']:g}). Bone-length error = mean |l - l*| / l* "
                  "(FK decode is ~0 by construction); foot skate cm/s.", "",
                  "| Preset | bone err direct | bone err FK | skate Copy | skate Copy + IK | skate FK | skate FK + post |",
                  "|---|---|---|---|---|---|---|"]
        for p, d in list(pr["per_preset"].items()) + [("all", pr["all"])]:
            lines.append(f"| {p} | {_m(d['direct'], 'bone_err', 4)} | {_m(d['fk'], 'bone_err', 4)} | {_m(d['copy'], 'skate')} | "
                         f"{_m(d['copy_ik'], 'skate')} | {_m(d['fk'], 'skate')} | {_m(d['post'], 'skate')} |")
    lines += ["", f"{res['checkpoint']} (step {res['model_step']}); {res['wall_s']} s on {res['threads']} thread(s)."]
    return "\n".join(lines) + "\n"


# ============================================================================== retargeting, user protocol
#
# What a user sees (reference notes sec. 11): pairs straight from the BVH files (whole clips, 60 fps,
# world frame, real floor y = 0), the target skeleton resolved from the character folder exactly as
# `flowreel retarget --target-skeleton mixamo/<Character>` does, outputs scored as delivered: only the
# first-frame root x/z is aligned (SAN), nothing is re-floored or canonicalised, and the error is
# normalised by the target's T-pose height. The cache protocol above is kept for the labelled
# secondary column "old protocol (own floor, canonical)".

USER_RETARGET_TAUS = (0.5, 0.7, 0.8, 0.9)
RETARGET_DEFAULTS = _defaults.RETARGET  # the user's defaults (steps, w_skel, postprocess)
OLD_PROTOCOL_FPS, OLD_PROTOCOL_FRAMES = 30.0, 120  # the cache protocol's clock and window
METHOD_LABELS = {"copy": "Copy", "copy_ik": "Copy + IK", "fk": "Ours, via FK (postprocess=False)",
                 "post": "Ours + post-processing (postprocess=True)"}
STRATA = ("unseen motion", "unseen character", "unseen motion + character", "seen")


@dataclasses.dataclass
class UserRetargetSettings:
    """Sizes and model settings of `evaluate_retarget_user` (every field is recorded in the result)."""

    pairs: int | None = 200  # test pairs for ours (stratified hash subset); None = all
    baseline_pairs: int | None = None  # test pairs for Copy / Copy + IK (stratified subset); None = all
    val_pairs: int | None = 30  # validation pairs of the tau_min sweep (hash order); None = all
    taus: tuple[float, ...] = USER_RETARGET_TAUS  # tau_min candidates, chosen on val (lowest mean FK MSE)
    steps: int = RETARGET_DEFAULTS.steps  # what `flowreel retarget` uses (flowcore.base.defaults.RETARGET)
    w_skel: float = RETARGET_DEFAULTS.w_skel
    seed: int = 0
    ours: bool = True  # False: baselines only (no model needed)
    post: bool = True  # also score ours + post-processing (flowcore.motion.postprocess, = api's postprocess=True)
    max_seconds: float | None = None  # ours only on pairs up to this length (development); None = all
    old_protocol: bool = True  # secondary column: cache protocol MSE of the same outputs
    worst: int = 10  # worst pairs listed per method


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
    pairs.sort(key=lambda p: _hash(f"userpair/{p.motion}/{p.source}/{p.target}"))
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
    feet = foot_joints(tpose)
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
        from flowcore.motion.motion import load_motion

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
    from flowcore.motion.baselines import copy_ik_retarget

    src, gt = store.motion(p.source_path), store.motion(p.target_path)
    tpose = store.skeleton(p.target, src.skeleton)
    out = {}
    for name, fn in (("copy", copy_retarget), ("copy_ik", copy_ik_retarget)):
        m, dt = _timed(lambda: fn(src, tpose))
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
                                            seed=s.seed, postprocess=False))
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


def _choose_tau(engine: Any, store: _Store, val: Sequence[UserPair], s: UserRetargetSettings, progress: bool
                ) -> tuple[float, str, dict[str, Any]]:
    """Lowest mean FK MSE over the validation pairs every tau could retarget."""
    per: dict[float, list[float]] = {}
    bar = _bar(len(val) * len(s.taus), "retarget val sweep", progress)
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
    sweep = {str(t): _summ(np.asarray(v)[ok]) for t, v in per.items()}
    chosen = min(per, key=lambda t: float(np.mean(np.asarray(per[t])[ok])))
    return chosen, f"lowest mean FK MSE on {int(ok.sum())} val pairs (of {len(val)})", sweep


def _summaries(rows: Sequence[dict[str, Any]], methods: Sequence[str]) -> dict[str, Any]:
    """Per method: aggregate metrics, win rate against Copy and per-stratum MSE, over `rows`."""
    out = {}
    for m in methods:
        have = [r for r in rows if m in r and "copy" in r]
        if not have:
            continue
        out[m] = {"label": METHOD_LABELS[m], "pairs": len(have), "metrics": _aggregate([r[m] for r in have]),
                  "win_vs_copy": win_rate([r[m]["mse"] for r in have], [r["copy"]["mse"] for r in have]),
                  "strata": {st: _summ(r[m]["mse"] for r in have if r["stratum"] == st)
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
    """Retargeting as a user sees it (module doc of this section): Copy and Copy + IK on the test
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
    bar = _bar(len(pairs), "retarget Copy, Copy + IK", progress)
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
        bar = _bar(len(ours_pairs), f"retarget ours (tau_min {tau:g})", progress)
        for p in ours_pairs:
            by_key[p.key].update(_ours(engine, store, p, tau, s, s.post, s.old_protocol, cost))
            bar.update(1)
        bar.close()

    methods = ("copy", "copy_ik", "fk", "post")
    sub = [r for r in rows if r["ours_subset"]]
    secs = {m: sum(r["seconds"] for r in rows if m in r) for m in methods}
    n_m = {m: sum(1 for r in rows if m in r) for m in methods}
    res.update({
        "evaluation": "retarget", "protocol": "user", "data_root": str(root), "split": split, "val_split": val_split,
        "settings": dataclasses.asdict(s), "pairs_total": len(test), "pairs": len(pairs), "ours_pairs": len(ours_pairs),
        "ours_failed": [{"pair": f"{r['motion']} | {r['source']} -> {r['target']}", "error": r["error"]}
                        for r in rows if "error" in r],
        "skipped_length_mismatch": skipped, "clip_stats": _clip_stats(specs, split, test),
        "all_pairs": _summaries(rows, ("copy", "copy_ik")), "ours_subset": _summaries(sub, methods),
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
                     f"{_stat(g, 'bone_err', 'mean', 4)} | {_mm(g, 'mse_old')} |")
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


# ============================================================================== editing


@dataclasses.dataclass
class EditSettings:
    taus: tuple[float, ...] = EDIT_TAUS
    steps: int = 40  # FlowEdit grid over [0, 1]; a start at tau integrates round((1 - tau) * steps) steps
    w_src: tuple[float, float] = (EDIT.w_skel, EDIT.w_src)  # (w_skel, w_text), paper (flowcore.base.defaults)
    w_tgt: tuple[float, float] = (EDIT.w_skel, EDIT.w_tgt)
    gen_solver: str = "euler"  # regeneration / inpainting baselines
    gen_steps: int = 20
    w_text: float = 2.0
    w_skel: float = 1.0
    batch: int = 8
    limit: int | None = 32
    families: tuple[str, ...] = ("style", "hand")
    embed_from: str = "fk"
    frames: int | None = None
    seed: int = 0


@dataclasses.dataclass
class EditSpec:
    clip: int
    family: str  # style | hand
    source_prompt: str
    target_prompt: str
    candidates: list[str]
    target_index: int
    source_index: int


def _bandai_styles() -> list[str]:
    from flowcore.training.data import _prompt_file

    return list(_prompt_file("bandai")["styles"].keys())


def label_prompt(content: str, style: str) -> str:
    """The canonical phrasing of a Bandai label (first template, first action, first manner)."""
    from flowcore.training.data import bandai_prompts

    return bandai_prompts(content, style)[0]


def edit_specs(view: CacheView, split: str, limit: int | None, families: Sequence[str] = ("style", "hand")
               ) -> list[EditSpec]:
    """One edit per (clip, family) for non-mirrored Bandai clips of the split; hash order, families
    interleaved; `limit` first."""
    styles = _bandai_styles()
    per: dict[str, list[EditSpec]] = {f: [] for f in families}
    for c in view.clips(split, ["bandai"]):
        lab = view.bandai_label(int(c))
        if lab is None or view.mirrored[c] or view.clip_len[c] < 3:
            continue
        content, style = lab
        h = _hash(f"edit/{view.name[c]}")
        if "style" in per and style in styles:
            cands = [label_prompt(content, st) for st in styles]
            si = styles.index(style)
            ti = (si + 1 + int(h * 1e6) % (len(styles) - 1)) % len(styles)
            per["style"].append(EditSpec(int(c), "style", cands[si], cands[ti], cands, ti, si))
        fam = next((v for v in HAND_FAMILIES.values() if content in v), None)
        if "hand" in per and fam is not None:
            cands = [label_prompt(ct, style) for ct in fam]
            si = fam.index(content)
            ti = (si + 1 + int(h * 1e6) % (len(fam) - 1)) % len(fam)
            per["hand"].append(EditSpec(int(c), "hand", cands[si], cands[ti], cands, ti, si))
    for f in per:
        per[f].sort(key=lambda e: _hash(f"edit/{e.family}/{view.name[e.clip]}"))
    out: list[EditSpec] = []
    i = 0
    while any(i < len(v) for v in per.values()):
        for f in families:
            if i < len(per[f]):
                out.append(per[f][i])
        i += 1
    return out if limit is None else out[:limit]


def known_channels(layout: Any, skeleton: Any, family: str) -> np.ndarray:
    """[D] bool: the channels MDM-style inpainting keeps from the source. style: the root trajectory
    (x_gen root velocities/height, the root's ric/velocity rows, x_ret's root row); hand: that plus
    the pelvis rotation (x_gen's root rotation and every copy of it in x_ret, which the root's children
    hold), every lower-body joint's x_gen rows and x_ret row, and the foot contacts."""
    J = layout.J
    k = np.zeros(layout.D, bool)
    k[0:4] = True
    ric0, vel0 = layout.gen_ric.start, layout.gen_vel.start
    joints = [0]
    if family == "hand":
        joints += [skeleton.index(r) for r in LOWER_BODY_ROLES]
        k[layout.gen_contacts] = True
    if family == "hand":  # the pelvis rotation is also held by the root's upper-body children (Spine)
        for c in skeleton.children(0):
            k[layout.D_gen + 12 * c + 3: layout.D_gen + 12 * c + 9] = True
    for j in joints:
        k[ric0 + 3 * j: ric0 + 3 * j + 3] = True
        k[vel0 + 3 * j: vel0 + 3 * j + 3] = True
        k[layout.D_gen + 12 * j: layout.D_gen + 12 * j + 12] = True
        if family == "hand":
            r0 = layout.gen_rot6d.start + 6 * j
            k[r0: r0 + 6] = True
    assert J == skeleton.num_joints
    return k


def inpaint_sample(model: torch.nn.Module, cond: Any, x_src: torch.Tensor, known: torch.Tensor,
                   frame_mask: torch.Tensor | None, steps: int, w_text: float, w_skel: float, seed: int) -> torch.Tensor:
    """MDM-style inpainting with the flow (Euler): before each step the known channels of x_tau are
    replaced by (1 - tau) eps + tau x_src (fresh eps), and at the end by x_src. x_src [B, T, D]
    normalised; known [D] or [B, T, D] bool."""
    from flowcore.model.flow import cfg_velocity, cfg_x1, check_finite, eval_mode, noise

    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    B, T, D = x_src.shape
    known = known.to(torch.bool).expand(B, T, D)
    x = noise((B, T, D), 0, gen)
    h = 1.0 / steps
    with eval_mode(model):
        for i in range(steps):
            t = i * h
            x = torch.where(known, (1 - t) * noise((B, T, D), 0, gen) + t * x_src, x)
            tau = torch.full((B,), t)
            if i == steps - 1:
                x = cfg_x1(model, x, tau, cond, w_text, w_skel, frame_mask)
            else:
                x = x + h * cfg_velocity(model, x, tau, cond, w_text, w_skel, frame_mask)
            check_finite(x, i + 1, steps, t + h, what="inpainting")
    x = torch.where(known, x_src, x)
    if frame_mask is not None:
        x = x * frame_mask[..., None]
    return x


def dtw(a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray]:
    """Dynamic time warping of sequences a [T, d], b [U, d] (Euclidean frame cost). Returns (mean
    cost per step of the optimal path, path [K, 2] of (i, j))."""
    from scipy.spatial.distance import cdist

    a = np.asarray(a, np.float64).reshape(len(a), -1)
    b = np.asarray(b, np.float64).reshape(len(b), -1)
    C = cdist(a, b)
    T, U = C.shape
    D = np.full((T + 1, U + 1), np.inf)
    D[0, 0] = 0.0
    for i in range(1, T + 1):
        prev, cur, ci = D[i - 1], D[i], C[i - 1]
        diag_up = np.minimum(prev[:-1], prev[1:]) + ci  # from (i-1, j-1) or (i-1, j)
        run = np.inf
        for j in range(1, U + 1):  # the (i, j-1) dependency is sequential
            run = min(diag_up[j - 1], run + ci[j - 1])
            cur[j] = run
    i, j = T, U
    path = [(i - 1, j - 1)]
    while i > 1 or j > 1:
        cands = [(D[i - 1, j - 1], i - 1, j - 1), (D[i - 1, j], i - 1, j), (D[i, j - 1], i, j - 1)]
        _, i, j = min(cands, key=lambda x: x[0])
        path.append((i - 1, j - 1))
    p = np.array(path[::-1])
    return float(C[p[:, 0], p[:, 1]].mean()), p


def preservation(src_pos: np.ndarray, out_pos: np.ndarray, skeleton: Any, fps: float, family: str) -> dict[str, float]:
    """Source-preservation proxies (cm, s): root-path DTW, DTW timing offset, lower-body distance."""
    T = min(len(src_pos), len(out_pos))
    a, b = np.asarray(src_pos)[:T], np.asarray(out_pos)[:T]
    root_cost, _ = dtw(a[:, 0, [0, 2]], b[:, 0, [0, 2]])
    lb = [skeleton.index(r) for r in LOWER_BODY_ROLES]
    ra = a[:, lb] - a[:, :1]
    rb = b[:, lb] - b[:, :1]
    _, path = dtw(np.concatenate([a[:, 0], ra.reshape(T, -1)], 1), np.concatenate([b[:, 0], rb.reshape(T, -1)], 1))
    out = {"root_dtw_cm": root_cost, "timing_s": float(np.abs(path[:, 0] - path[:, 1]).mean() / fps)}
    out["lower_body_cm"] = float(np.linalg.norm(ra - rb, axis=-1).mean()) if family == "hand" else float("nan")
    return out


def evaluate_edit(evaluator: Evaluator | str | Path, data: str | Path, checkpoint: str | Path | None = None,
                  settings: EditSettings | None = None, split: str = "test", progress: bool = True,
                  view: CacheView | None = None) -> dict[str, Any]:
    """Automatic editing proxies (see module doc)."""
    s = settings or EditSettings()
    t_start = time.time()
    ev = evaluator if isinstance(evaluator, Evaluator) else Evaluator.load(evaluator)
    view = view or CacheView(data)
    engine = load_engine(checkpoint)
    share_text_encoder(ev, engine)
    check_compatible(engine, view, ev)
    frames = model_frames(engine, s.frames)
    specs = edit_specs(view, split, s.limit, s.families)
    if not specs:
        raise InputError(f"no Bandai clips of the {split!r} split to edit (style/hand families)", view.root)
    lay = view.layout
    L = [min(int(view.clip_len[e.clip]), frames) for e in specs]
    src_feats = [view.clip_features(e.clip, n) for e, n in zip(specs, L)]
    skels = [view.skeleton(e.clip) for e in specs]
    src_pos = [clip_motion(view, e.clip, f).positions() for e, f in zip(specs, src_feats)]
    cand_emb = {p: e for p, e in zip(sorted({c for e in specs for c in e.candidates}),
                                     ev.embed_text(sorted({c for e in specs for c in e.candidates})))}

    def score(feats: Sequence[np.ndarray], positions: Sequence[np.ndarray]) -> list[dict[str, float]]:
        emb = ev.embed_motion([motion_x_gen(f, sk, view.fps, s.embed_from) for f, sk in zip(feats, skels)])
        rows = []
        for e, m, sp, op, sk in zip(specs, emb, src_pos, positions, skels):
            sims = np.array([cand_emb[c] @ m for c in e.candidates])
            best = int(np.argmax(sims))
            r = {"edit_acc": float(best == e.target_index), "kept_source_label": float(best == e.source_index)}
            r.update(preservation(sp, op, sk, view.fps, e.family))
            rows.append(r)
        return rows

    def decode_all(ys: Sequence[torch.Tensor]) -> tuple[list[np.ndarray], list[np.ndarray]]:
        feats = [engine.denormalise(y) for y in ys]
        pos = [engine.decode(y, sk, {}).positions() for y, sk in zip(ys, skels)]
        return feats, pos

    methods: dict[str, list[dict[str, float]]] = {}
    methods["source (unedited)"] = score(src_feats, src_pos)
    n_jobs = len(specs) * (len(s.taus) + 2)
    bar = _bar(n_jobs, "edit", progress)
    for tau in s.taus:
        ys: list[torch.Tensor] = []
        for b in range(0, len(specs), s.batch):
            ch = slice(b, b + s.batch)
            ys += transport_batch(engine, src_feats[ch], skels[ch], skels[ch], [e.source_prompt for e in specs[ch]],
                                  [e.target_prompt for e in specs[ch]], tau, grid_steps(tau, s.steps), s.w_src, s.w_tgt,
                                  s.seed + b)
            bar.update(len(specs[ch]))
        methods[f"FlowEdit tau_min={tau:g}"] = score(*decode_all(ys))
    # regeneration and inpainting baselines
    from flowcore.model.flow import sample

    regen: list[torch.Tensor] = []
    inpaint: list[torch.Tensor] = []
    for b in range(0, len(specs), s.batch):
        ch = slice(b, b + s.batch)
        x, fm = _pad_batch(engine, src_feats[ch])
        cond = engine.condition([e.target_prompt for e in specs[ch]], skels[ch])
        xr = sample(engine.model, cond, x.shape[1], frame_mask=fm, solver=s.gen_solver, steps=s.gen_steps,
                    w_text=s.w_text, w_skel=s.w_skel, seed=s.seed + 1 + b)
        regen += [xr[i, : len(f)] for i, f in enumerate(src_feats[ch])]
        bar.update(len(specs[ch]))
        known = torch.stack([torch.from_numpy(known_channels(lay, sk, e.family)) for e, sk in zip(specs[ch], skels[ch])])
        xi = inpaint_sample(engine.model, cond, x, known[:, None, :], fm, s.gen_steps, s.w_text, s.w_skel,
                            seed=s.seed + 2 + b)
        inpaint += [xi[i, : len(f)] for i, f in enumerate(src_feats[ch])]
        bar.update(len(specs[ch]))
    bar.close()
    methods["regenerate (target prompt)"] = score(*decode_all(regen))
    methods["MDM-style inpainting"] = score(*decode_all(inpaint))

    families: dict[str, Any] = {}
    for fam in s.families:
        idx = [i for i, e in enumerate(specs) if e.family == fam]
        if not idx:
            continue
        n_cand = len(specs[idx[0]].candidates)
        families[fam] = {"n": len(idx), "chance": 1.0 / n_cand,
                         "methods": {m: _aggregate([rows[i] for i in idx]) for m, rows in methods.items()}}
    return {"evaluation": "edit", "data": str(view.root), "split": split, "checkpoint": str(engine.checkpoint),
            "checkpoint_hash": engine.checkpoint_hash, "model_step": int(engine.sidecar.step),
            "evaluator": str(ev.path) if ev.path else None, "frames": frames, "fps": view.fps,
            "settings": dataclasses.asdict(s), "edits": len(specs), "families": families,
            "edit_list": [{"clip": str(view.name[e.clip]), "family": e.family, "source": e.source_prompt,
                           "target": e.target_prompt} for e in specs],
            "wall_s": round(time.time() - t_start, 1), "threads": torch.get_num_threads()}


def edit_markdown(res: dict[str, Any], plot: str | None = None) -> str:
    s = res["settings"]
    lines = [f"{res['edits']} edits of `{res['split']}` Bandai clips (first {res['frames']} frames). FlowEdit: Euler, "
             f"grid of {s['steps']} steps over [0, 1], w_text {s['w_src'][1]} -> {s['w_tgt'][1]}, w_skel "
             f"{s['w_src'][0]}; baselines: {s['gen_solver']} x {s['gen_steps']}, w_text {s['w_text']}. Edit accuracy = "
             "the evaluator retrieves the target prompt among the family's candidates; preservation against the "
             "source: root-path DTW (cm), timing offset along the DTW path (s), lower-body distance (cm, hand edits: "
             "the unedited part). Cells: mean (median for distances).", ""]
    for fam, d in res["families"].items():
        lines += [f"**{fam} edits** ({d['n']}, chance {d['chance']:.3f})", "",
                  "| Method | Edit acc ↑ | Kept source label | Root DTW cm ↓ | Timing s ↓ | Lower body cm ↓ |",
                  "|---|---|---|---|---|---|"]
        for m, a in d["methods"].items():
            lines.append(f"| {m} | {_m(a, 'edit_acc')} | {_m(a, 'kept_source_label')} | {_mm(a, 'root_dtw_cm', 2)} | "
                         f"{_mm(a, 'timing_s', 3)} | {_mm(a, 'lower_body_cm', 2)} |")
        lines.append("")
    if plot:
        lines.append(f"![edit trade-off]({plot})")
    lines.append(f"{res['checkpoint']} (step {res['model_step']}); {res['wall_s']} s on {res['threads']} thread(s).")
    return "\n".join(lines) + "\n"


def plot_edit_tradeoff(res: dict[str, Any], path: str | Path) -> Path:
    """Edit accuracy vs source preservation: FlowEdit over tau_min (line), the baselines (points).
    x = root-path DTW (style) / lower-body distance (hand), cm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fams = list(res["families"].items())
    fig, axes = plt.subplots(1, max(1, len(fams)), figsize=(5.2 * max(1, len(fams)), 4.2), squeeze=False)
    for ax, (fam, d) in zip(axes[0], fams):
        xkey = "lower_body_cm" if fam == "hand" else "root_dtw_cm"
        meth = d["methods"]
        fe = [(float(m.split("=")[1]), a) for m, a in meth.items() if m.startswith("FlowEdit")]
        xs = [a[xkey]["mean"] for _, a in fe]
        ys = [a["edit_acc"]["mean"] for _, a in fe]
        ax.plot(xs, ys, "o-", color="C0", label="FlowEdit (ours)")
        for i, ((tau, _), x, y) in enumerate(zip(fe, xs, ys)):
            ax.annotate(f"τ={tau:g}", (x, y), textcoords="offset points", xytext=(4, 4 if i % 2 else -11), fontsize=8)
        for name, mk, col in (("regenerate (target prompt)", "s", "C3"), ("MDM-style inpainting", "^", "C2"),
                              ("source (unedited)", "x", "k")):
            if name in meth:
                ax.plot([meth[name][xkey]["mean"]], [meth[name]["edit_acc"]["mean"]], mk, color=col, label=name,
                        markersize=8)
        ax.axhline(d["chance"], color="grey", ls=":", lw=1, label="chance")
        ax.set_xlabel(("lower-body distance" if fam == "hand" else "root-path DTW") + " to source (cm) ← more preserved")
        ax.set_ylabel("edit accuracy (evaluator retrieval) ↑")
        ax.set_title(f"{fam} edits (n={d['n']})")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    from flowcore.base.atomic import atomic_write

    path = Path(path)
    try:
        atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=120))
    finally:
        plt.close(fig)
    return path
