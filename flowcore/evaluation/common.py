"""What the paper's three evaluations (issue 6) share: generation (flowcore.evaluation.generation),
retargeting (flowcore.evaluation.retargeting) and editing (flowcore.evaluation.editing).

Each reads clips from a data cache (`CacheView`, flowcore.evaluation.evaluator), runs a checkpoint
through flowcore.model.api.Engine + flowcore.model.flow / flowcore.model.flowedit in padded batches and
returns a plain JSON-able dict that flowcore.cli.eval writes as JSON + Markdown, with every setting that
changes a number recorded in its `settings`. This module owns the pieces they share: loading and
checking engines, cache clips as Motions and as embedded x_gen, padded batches and the FlowEdit
transport of a batch, the deterministic hash order, progress bars, summary statistics and their
Markdown cells.

Protocols: docs/RESULTS.md.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flowcore.base.errors import InputError
from flowcore.evaluation.evaluator import CacheView, Evaluator


def eval_hash(s: str) -> float:
    """A stable number in [0, 1) for `s`: the evaluations' deterministic hash order of clips and pairs."""
    from flowcore.training.data import unit_hash

    return unit_hash("eval/" + s)


def progress_bar(total: int, desc: str, progress: bool):
    """A tqdm bar on stderr (disabled unless `progress`)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="clip", disable=not progress, file=sys.stderr, dynamic_ncols=True,
                leave=False)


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


def rendered_x_gen(feat: np.ndarray, skeleton, fps: float, heading: str = "ret") -> np.ndarray:
    """x_gen [L-1, D_gen] of features [L, D] as rendered: FK decode of x_ret (leaves and contacts from
    x_gen; facing per `heading`, features.decode_ret_fk) on `skeleton`, re-encoded."""
    from flowcore.model.features import FeatureLayout, decode_ret_fk, encode_gen

    lay = FeatureLayout(skeleton.num_joints)
    m = decode_ret_fk(feat[:, lay.ret], skeleton, fps=fps, x_gen=feat[:, lay.gen], heading=heading)
    return encode_gen(m).astype(np.float64)


def motion_x_gen(feat: np.ndarray, skeleton, fps: float, embed_from: str, heading: str = "ret") -> np.ndarray:
    if embed_from == "fk":
        return rendered_x_gen(feat, skeleton, fps, heading)
    if embed_from == "gen":
        from flowcore.model.features import FeatureLayout

        return np.asarray(feat[:, FeatureLayout(skeleton.num_joints).gen], np.float64)
    raise InputError(f"embed_from must be 'fk' or 'gen', got {embed_from!r}")


def pad_batch(engine: Any, feats: Sequence[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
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
    """`frames` capped at the model's window (None: the window)."""
    return int(engine.max_frames if frames is None else min(int(frames), engine.max_frames))


def transport_batch(engine: Any, feats: Sequence[np.ndarray], src_skels: Sequence[Any], tgt_skels: Sequence[Any],
                    src_prompts: Sequence[str], tgt_prompts: Sequence[str], tau: float, steps: int,
                    w_src: tuple[float, float], w_tgt: tuple[float, float], seed: int) -> list[torch.Tensor]:
    """FlowEdit (flowcore.model.flowedit) for a padded batch -> normalised outputs [L_i, D]."""
    from flowcore.model.flowedit import flowedit

    x, fm = pad_batch(engine, feats)
    cs = engine.condition(list(src_prompts), list(src_skels))
    ct = engine.condition(list(tgt_prompts), list(tgt_skels))
    y = flowedit(engine.model, x, cs, ct, w_src=w_src, w_tgt=w_tgt, tau_min=tau, steps=max(1, steps), seed=seed,
                 frame_mask=fm)
    return [y[i, : len(f)] for i, f in enumerate(feats)]


def grid_steps(tau: float, steps: int) -> int:
    """Euler steps of a FlowEdit started at tau on a `steps`-interval [0, 1] grid."""
    return max(1, int(round((1.0 - tau) * steps)))


def summarise(vals: Iterable[float]) -> dict[str, float]:
    """mean / median / p90 / max / n of the finite values (None and NaN left out)."""
    v = np.asarray([x for x in vals if x is not None and np.isfinite(x)], np.float64)
    if v.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
            "max": float(v.max()), "n": int(v.size)}


def aggregate(per_pair: Sequence[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per metric key, `summarise` over the per-pair (per-edit) rows."""
    keys = sorted({k for d in per_pair for k in d})
    return {k: summarise(d.get(k, float("nan")) for d in per_pair) for k in keys}


def mm_cell(d: dict[str, Any] | None, key: str, digits: int = 3, scale: float = 1.0) -> str:
    """Markdown cell "mean / median" of an `aggregate` entry ("-" when empty)."""
    if not d or key not in d or not d[key].get("n"):
        return "-"
    v = d[key]
    return f"{scale * v['mean']:.{digits}f} / {scale * v['median']:.{digits}f}"


def mean_cell(d: dict[str, Any] | None, key: str, digits: int = 3, scale: float = 1.0) -> str:
    """Markdown cell "mean" of an `aggregate` entry ("-" when empty)."""
    if not d or key not in d or not d[key].get("n"):
        return "-"
    return f"{scale * d[key]['mean']:.{digits}f}"
