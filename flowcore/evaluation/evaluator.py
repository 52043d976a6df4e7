"""A TMR-style text-motion retrieval evaluator, trained here on our data (paper Table gen; issue 6).

The generation metrics of the paper (R-Precision, FID, diversity, multimodality, CLIP-score;
flowcore.evaluation.metrics) need a frozen embedding model that maps motions and texts into one space. No
such model exists for our features and captions, so we train one on the TRAIN split of a data cache
(Petrovich et al., "TMR: Text-to-Motion Retrieval Using Contrastive 3D Human Motion Synthesis", 2023,
without the VAE/motion-synthesis branch, which the retrieval metrics do not use):

- motion encoder: x_gen features (the SnapMoGen slice of flowcore.model.features, normalised with the
  cache's statistics stored IN the evaluator) [B, T, D_gen] -> pairs of frames concatenated and
  projected (Linear; 15 tokens/s at 30 fps, cheap on a CPU) -> + sinusoidal token positions -> a learned [CLS] token in front -> pre-norm Transformer encoder over frames (padding
  masked) -> LayerNorm -> the [CLS] state -> Linear -> L2-normalised embedding [B, d_emb];
- text head: frozen MiniLM (flowcore.model.textenc) token states mean-pooled over the real tokens (the
  sentence-transformers recipe of all-MiniLM-L6-v2) [B, 384] -> 2-layer MLP -> L2-normalised [B, d_emb];
- loss: symmetric InfoNCE (CLIP) with a learned temperature. Clips that share a label (Bandai
  content+style, Mixamo motion) are different takes of the same caption, so off-diagonal pairs with
  the same label are masked out of the negatives (TMR filters near-duplicate texts the same way).

Embeddings are unit vectors, so Euclidean ranking (flowcore.evaluation.metrics.r_precision) equals cosine
ranking, and FID/diversity are in units of the unit sphere (values are small; compare rows, not
papers).

Files (never pickled): `evaluator.safetensors` (weights + the x_gen normalisation `norm.mean`,
`norm.std`) and `evaluator.json` (config, text encoder id, training settings and measured retrieval
on the train/val/test splits, the sha256 of the weights file, checked on load).

`CacheView` (reading a data cache's clips, skeletons and labels without windows) lives here because
both the evaluator and the evaluations (flowcore.evaluation.generation, .retargeting, .editing) need it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from flowcore.base.atomic import atomic_write_bytes
from flowcore.base.errors import InputError

WEIGHTS = "evaluator.safetensors"
SIDECAR = "evaluator.json"
FORMAT = "flowreel-evaluator"
FORMAT_VERSION = 1


# ============================================================================== data cache view


class CacheView:
    """Read-only access to a data cache (flowcore.training.data) by clip: features, skeleton, prompts, label.

    features are in feature units ([N_frames, D] float32, as stored); `clip_features(c, n)` returns the
    first n frames of clip c (a clip starts in the canonical frame, so a crop from the start is one).
    """

    def __init__(self, cache_dir: str | Path):
        from flowcore.training.data import _open_npz, load_stats

        root = Path(cache_dir)
        if not (root / "clips.npz").is_file():
            raise InputError("not a data cache (clips.npz missing); build it with `flowreel data build`", root)
        self.root = root
        z = _open_npz(root / "clips.npz")
        self.features: np.ndarray = z["features"]
        self.clip_start, self.clip_len = z["clip_start"].astype(np.int64), z["clip_len"].astype(np.int64)
        self.split, self.source, self.character = z["split"], z["source"], z["character"]
        self.name, self.group = z["name"], z["group"]
        self.mirrored = z["mirrored"] if "mirrored" in z else np.zeros(len(self.clip_len), bool)
        self.offsets = z["offsets"].astype(np.float64)
        self.joint_names = tuple(str(n) for n in z["joint_names"])
        self.parents = tuple(int(p) for p in z["parents"])
        self.fps = float(z["fps"])
        self.stats = load_stats(root)
        try:
            with open(root / "prompts.json", encoding="utf-8") as fh:
                self.prompts: list[list[str]] = json.load(fh)
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"cannot read prompts: {exc}", root / "prompts.json") from exc
        if len(self.prompts) != len(self.clip_len):
            raise InputError(f"{len(self.prompts)} prompt lists for {len(self.clip_len)} clips", root / "prompts.json")
        try:
            self.summary: dict[str, Any] = json.loads((root / "summary.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            self.summary = {}
        from flowcore.model.features import FeatureLayout

        self.layout = FeatureLayout(len(self.joint_names))
        self._roles: dict[str, str] | None = None

    def __len__(self) -> int:
        return len(self.clip_len)

    def clips(self, split: str | None = None, sources: Sequence[str] | None = None) -> np.ndarray:
        """Clip indices of a split ("train"/"val"/"test", None = all), optionally of some sources."""
        sel = np.ones(len(self), bool) if split in (None, "all") else (self.split == split)
        if sources:
            sel &= np.isin(self.source, list(sources))
        return np.flatnonzero(sel)

    def clip_features(self, c: int, max_frames: int | None = None) -> np.ndarray:
        """[L, D] float64 feature units: the first min(len, max_frames) frames of clip c."""
        n = int(self.clip_len[c]) if max_frames is None else min(int(self.clip_len[c]), int(max_frames))
        s = int(self.clip_start[c])
        return self.features[s:s + n].astype(np.float64)

    def roles(self) -> dict[str, str]:
        if self._roles is None:
            from flowcore.motion.topology import default_skeleton

            sk = default_skeleton(self.summary.get("topology") or "flowreel22")
            self._roles = {r: j for r, j in sk.roles.items() if j in self.joint_names}
        return self._roles

    def skeleton(self, c: int):
        """The clip's T-pose skeleton (offsets stored in the cache; roles from the topology)."""
        from flowcore.motion.skeleton import Skeleton

        return Skeleton(self.joint_names, self.parents, self.offsets[c], self.roles(), name=str(self.character[c]))

    def label_key(self, c: int) -> str:
        """Clips with the same key are takes of the same caption: Bandai content/style, Mixamo motion."""
        return label_key(str(self.source[c]), str(self.name[c]), str(self.group[c]), bool(self.mirrored[c]))

    def bandai_label(self, c: int) -> tuple[str, str] | None:
        """(content, style) of a Bandai clip, else None."""
        if str(self.source[c]) != "bandai":
            return None
        parts = str(self.name[c]).split("/")
        return (parts[0], parts[1]) if len(parts) >= 2 else None

    def gen_slice(self, x: np.ndarray) -> np.ndarray:
        return x[..., self.layout.gen]


def label_key(source: str, name: str, group: str, mirrored: bool = False) -> str:
    """The caption identity of a clip (see CacheView.label_key)."""
    if source == "bandai":
        key = "bandai:" + "/".join(name.split("/")[:2])
    else:
        key = f"{source}:{group}"
    return key + (":mirror" if mirrored else "")


# ============================================================================== text


def pooled_text(encoder: Any, prompts: Sequence[str], batch: int = 64) -> torch.Tensor:
    """Mean of the real-token states of each prompt [N, dim] (float32). `encoder` follows the
    flowcore.model.textenc protocol (encode -> states [B, L, dim], mask [B, L])."""
    out = []
    prompts = list(prompts)
    for s in range(0, len(prompts), batch):
        states, mask = encoder.encode(prompts[s:s + batch])
        states = torch.as_tensor(states, dtype=torch.float32)
        m = torch.as_tensor(mask, dtype=torch.float32)[..., None]
        out.append((states * m).sum(1) / m.sum(1).clamp(min=1.0))
    dim = int(getattr(encoder, "dim", 384))
    return torch.cat(out) if out else torch.zeros(0, dim)


class PooledTextTable:
    """Pooled (one vector per prompt, `pooled_text`) text embeddings by prompt, computed once per
    distinct prompt. Not flowcore.training.train.TextTable, which holds the per-token states the
    flow model is conditioned on."""

    def __init__(self, encoder: Any):
        self.encoder = encoder
        self._rows: dict[str, torch.Tensor] = {}

    def __call__(self, prompts: Sequence[str]) -> torch.Tensor:
        todo = sorted({p for p in prompts if p not in self._rows})
        if todo:
            for p, r in zip(todo, pooled_text(self.encoder, todo)):
                self._rows[p] = r
        return torch.stack([self._rows[p] for p in prompts]) if len(prompts) else torch.zeros(0, self.encoder.dim)


def open_text_encoder(encoder_id: str = "minilm-l6-v2", max_tokens: int = 128, cache_file: str | Path | None = None):
    """The frozen text encoder (loaded once per process; optionally behind a CachedTextEncoder file,
    e.g. the data cache's)."""
    from flowcore.model.textenc import CachedTextEncoder, load_text_encoder

    enc = load_text_encoder(encoder_id, int(max_tokens))
    if cache_file is not None:
        return CachedTextEncoder(enc, cache_file)
    return enc


# ============================================================================== model


@dataclasses.dataclass
class EvaluatorConfig:
    """Sizes of the retrieval model. d_gen = x_gen width (8 + 12J)."""

    d_gen: int
    d_text: int = 384
    d_model: int = 128
    n_layers: int = 3
    n_heads: int = 4
    d_ff: int = 256
    d_emb: int = 128
    dropout: float = 0.1
    patch: int = 2  # frames per token (2 at 30 fps = 15 tokens/s; halves the sequence, quarters attention)
    max_frames: int = 512  # longest sequence the positional table covers
    temperature_init: float = 0.07


def _sinusoid(n: int, d: int) -> torch.Tensor:
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    i = torch.arange(0, d, 2, dtype=torch.float32)
    ang = pos / (10000.0 ** (i / d))
    pe = torch.zeros(n, d)
    pe[:, 0::2] = torch.sin(ang)
    pe[:, 1::2] = torch.cos(ang[:, : d // 2])
    return pe


class MotionEncoder(nn.Module):
    """x_gen (normalised) [B, T, d_gen] + mask [B, T] (True = frame) -> unit embedding [B, d_emb].
    Frames are grouped into tokens of `patch` consecutive frames (concatenated, then projected)."""

    def __init__(self, cfg: EvaluatorConfig):
        super().__init__()
        self.cfg = cfg
        self.inp = nn.Linear(cfg.patch * cfg.d_gen, cfg.d_model)
        self.cls = nn.Parameter(torch.zeros(1, 1, cfg.d_model))
        n_tok = -(-cfg.max_frames // cfg.patch)
        self.register_buffer("pe", _sinusoid(n_tok + 1, cfg.d_model), persistent=False)
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, cfg.d_ff, cfg.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.d_model)
        self.out = nn.Linear(cfg.d_model, cfg.d_emb)
        nn.init.normal_(self.cls, std=0.02)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        B, T, _ = x.shape
        if T > self.cfg.max_frames:
            raise ValueError(f"{T} frames exceed the evaluator's max_frames={self.cfg.max_frames}")
        p = self.cfg.patch
        n = -(-T // p)
        if n * p != T:  # pad to whole patches (padding frames are masked)
            x = torch.cat([x, x.new_zeros(B, n * p - T, x.shape[2])], dim=1)
            mask = torch.cat([mask.bool(), mask.new_zeros(B, n * p - T, dtype=torch.bool)], dim=1)
        x = x * mask[..., None].to(x.dtype)  # padding frames are zero whatever the caller put there
        tok_mask = mask.bool().reshape(B, n, p).any(-1)  # [B, n]
        h = self.inp(x.reshape(B, n, p * x.shape[2])) + self.pe[1:n + 1]
        h = torch.cat([self.cls.expand(B, -1, -1) + self.pe[:1], h], dim=1)  # [B, 1+n, d]
        pad = torch.cat([torch.zeros(B, 1, dtype=torch.bool, device=x.device), ~tok_mask], dim=1)
        h = self.encoder(h, src_key_padding_mask=pad)
        return nn.functional.normalize(self.out(self.norm(h[:, 0])), dim=-1)


class TextHead(nn.Module):
    """Pooled frozen text embedding [B, d_text] -> unit embedding [B, d_emb]."""

    def __init__(self, cfg: EvaluatorConfig):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(cfg.d_text), nn.Linear(cfg.d_text, 2 * cfg.d_model), nn.GELU(),
                                 nn.Dropout(cfg.dropout), nn.Linear(2 * cfg.d_model, cfg.d_emb))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return nn.functional.normalize(self.net(t), dim=-1)


class RetrievalModel(nn.Module):
    """Motion encoder + text head + learned temperature, plus the x_gen normalisation buffers."""

    def __init__(self, cfg: EvaluatorConfig):
        super().__init__()
        self.cfg = cfg
        self.motion = MotionEncoder(cfg)
        self.text = TextHead(cfg)
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1.0 / cfg.temperature_init)))
        self.register_buffer("norm_mean", torch.zeros(cfg.d_gen))
        self.register_buffer("norm_std", torch.ones(cfg.d_gen))

    def logits(self, m: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """[B_motion, B_text] scaled cosine similarities."""
        return self.logit_scale.clamp(max=math.log(100.0)).exp() * (m @ t.T)


def info_nce(logits: torch.Tensor, keys: Sequence[str] | None = None) -> torch.Tensor:
    """Symmetric InfoNCE over a [B, B] logit matrix whose diagonal holds the positives; off-diagonal
    entries whose rows share a label key are removed from the negatives."""
    B = logits.shape[0]
    if keys is not None:
        k = np.asarray(list(keys))
        same = torch.from_numpy(k[:, None] == k[None, :]) & ~torch.eye(B, dtype=torch.bool)
        logits = logits.masked_fill(same.to(logits.device), float("-inf"))
    target = torch.arange(B, device=logits.device)
    return 0.5 * (nn.functional.cross_entropy(logits, target) + nn.functional.cross_entropy(logits.T, target))


# ============================================================================== the evaluator


class Evaluator:
    """A trained retrieval model with its text encoder: embeds texts and x_gen motions."""

    def __init__(self, model: RetrievalModel, sidecar: dict[str, Any], path: Path | None = None,
                 text_encoder: Any = None):
        self.model = model.eval()
        self.sidecar = sidecar
        self.path = path
        self._encoder = text_encoder
        self._table: PooledTextTable | None = None

    @property
    def cfg(self) -> EvaluatorConfig:
        return self.model.cfg

    @property
    def text_encoder(self) -> Any:
        if self._encoder is None:
            te = self.sidecar.get("text_encoder", {})
            self._encoder = open_text_encoder(te.get("id", "minilm-l6-v2"), int(te.get("max_tokens", 128)))
        return self._encoder

    def _pooled(self, prompts: Sequence[str]) -> torch.Tensor:
        if self._table is None or self._table.encoder is not self.text_encoder:
            self._table = PooledTextTable(self.text_encoder)
        return self._table(list(prompts))

    @torch.no_grad()
    def embed_text(self, prompts: Sequence[str]) -> np.ndarray:
        """Unit text embeddings [N, d_emb] (float64)."""
        if not len(prompts):
            return np.zeros((0, self.cfg.d_emb))
        return self.model.text(self._pooled(prompts)).double().numpy()

    @torch.no_grad()
    def embed_motion(self, x_gen: Sequence[np.ndarray], batch: int = 64) -> np.ndarray:
        """Unit motion embeddings [N, d_emb] of x_gen arrays [T_i, D_gen] in FEATURE units (not
        normalised: the evaluator applies its own statistics). Longer than max_frames: first frames."""
        out = []
        W = self.cfg.max_frames
        mean, std = self.model.norm_mean, self.model.norm_std
        for s in range(0, len(x_gen), batch):
            chunk = [np.asarray(a, dtype=np.float32)[:W] for a in x_gen[s:s + batch]]
            for a in chunk:
                if a.ndim != 2 or a.shape[1] != self.cfg.d_gen:
                    raise ValueError(f"x_gen must be [T, {self.cfg.d_gen}], got {a.shape}")
            T = max(len(a) for a in chunk)
            x = torch.zeros(len(chunk), T, self.cfg.d_gen)
            m = torch.zeros(len(chunk), T, dtype=torch.bool)
            for i, a in enumerate(chunk):
                x[i, : len(a)] = (torch.from_numpy(a) - mean) / std
                m[i, : len(a)] = True
            out.append(self.model.motion(x, m).double().numpy())
        return np.concatenate(out) if out else np.zeros((0, self.cfg.d_emb))

    # -- files ---------------------------------------------------------------------------------
    def save(self, out: str | Path) -> Path:
        """Write evaluator.safetensors and evaluator.json into `out` (each atomically; the JSON
        carries the weights' sha256, so a mismatched pair is detected on load)."""
        from flowcore.model.checkpoint import tensors_to_bytes

        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        blob = tensors_to_bytes(self.model.state_dict(), {"format": FORMAT})
        side = dict(self.sidecar)
        side.update({"format": FORMAT, "format_version": FORMAT_VERSION, "config": dataclasses.asdict(self.cfg),
                     "weights_sha256": hashlib.sha256(blob).hexdigest()})
        atomic_write_bytes(d / WEIGHTS, blob)
        atomic_write_bytes(d / SIDECAR, json.dumps(side, indent=1, allow_nan=False).encode("utf-8"))
        self.sidecar = side
        self.path = d
        return d

    @classmethod
    def load(cls, path: str | Path, text_encoder: Any = None) -> Evaluator:
        """Load `path` (the directory, or its evaluator.json / evaluator.safetensors)."""
        from flowcore.model.checkpoint import read_json, read_tensors

        p = Path(path)
        if p.is_file() and p.name in (WEIGHTS, SIDECAR):
            p = p.parent
        if not (p / SIDECAR).is_file() or not (p / WEIGHTS).is_file():
            raise InputError(f"not an evaluator directory (expected {WEIGHTS} and {SIDECAR}); train one with "
                             "`flowreel eval train-evaluator --data DIR --out DIR`", p)
        side = read_json(p / SIDECAR)
        if not isinstance(side, dict) or side.get("format") != FORMAT:
            raise InputError(f"not a flowreel evaluator sidecar (format={side.get('format') if isinstance(side, dict) else None!r}, "
                             f"expected {FORMAT!r})", p / SIDECAR)
        if int(side.get("format_version", -1)) > FORMAT_VERSION:
            raise InputError(f"evaluator format_version {side.get('format_version')} is newer than this flowreel", p / SIDECAR)
        blob = (p / WEIGHTS).read_bytes()
        if side.get("weights_sha256") and hashlib.sha256(blob).hexdigest() != side["weights_sha256"]:
            raise InputError("weights do not match the sidecar's sha256 (files from different runs?)", p / WEIGHTS)
        try:
            cfg = EvaluatorConfig(**side["config"])
        except (KeyError, TypeError) as exc:
            raise InputError(f"bad evaluator config: {exc}", p / SIDECAR) from exc
        model = RetrievalModel(cfg)
        state = read_tensors(p / WEIGHTS)
        try:
            model.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            raise InputError(f"weights do not match the config: {str(exc)[:300]}", p / WEIGHTS) from exc
        return cls(model, side, p, text_encoder)


# ============================================================================== retrieval scores


def retrieval_scores(text_emb: np.ndarray, motion_emb: np.ndarray, batch: int = 32, top_k: int = 3,
                     repeats: int = 5, seed: int = 0) -> dict[str, Any]:
    """R@1..top_k of the matching text for each motion (rows are pairs) in shuffled batches of
    `batch` (the HumanML3D protocol, flowcore.evaluation.metrics.r_precision), averaged over `repeats` shuffles;
    with fewer than `batch` pairs, among all of them. `chance` = 1 / pool size."""
    from flowcore.evaluation.metrics import r_precision

    n = len(text_emb)
    pool = min(batch, n)
    if pool < 2:
        return {"n": n, "pool": pool, "chance": 1.0, **{f"R@{k + 1}": float("nan") for k in range(top_k)}}
    rngs = np.random.default_rng(seed).spawn(repeats)
    vals = np.mean([r_precision(text_emb, motion_emb, top_k=top_k, batch=pool, rng=g) for g in rngs], axis=0)
    return {"n": n, "pool": pool, "chance": 1.0 / pool, **{f"R@{k + 1}": float(vals[k]) for k in range(top_k)}}


def split_retrieval(ev: Evaluator, view: CacheView, split: str, max_frames: int | None = None,
                    sources: Sequence[str] | None = None, seed: int = 0) -> dict[str, Any]:
    """Retrieval of real clips of a split against one phrasing each (first `max_frames` frames)."""
    clips = view.clips(split, sources)
    clips = np.array([c for c in clips if view.prompts[c]])
    if len(clips) == 0:
        return {"n": 0}
    rng = np.random.default_rng(seed)
    prompts = [view.prompts[c][int(rng.integers(len(view.prompts[c])))] for c in clips]
    W = max_frames or ev.cfg.max_frames
    m = ev.embed_motion([view.gen_slice(view.clip_features(c, W)) for c in clips])
    t = ev.embed_text(prompts)
    out = retrieval_scores(t, m, seed=seed)
    out["clip_score"] = float((t * m).sum(1).mean())
    return out


# ============================================================================== training


@dataclasses.dataclass
class EvaluatorTraining:
    """Training settings (defaults: ~10 minutes on 2 CPU cores for the full cache)."""

    steps: int = 1500
    batch_size: int = 64
    lr: float = 5e-4
    min_lr_ratio: float = 0.1
    weight_decay: float = 1e-2
    warmup: int = 100
    grad_clip: float = 1.0
    window: int | None = None  # frames per training crop (default: the cache's build window)
    sources: list[str] | None = None
    seed: int = 0
    log_every: int = 50
    mask_same_label: bool = True


def _lr(step: int, t: EvaluatorTraining) -> float:
    if step < t.warmup:
        return t.lr * (step + 1) / max(1, t.warmup)
    p = (step - t.warmup) / max(1, t.steps - t.warmup)
    return t.lr * (t.min_lr_ratio + (1 - t.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


def train_evaluator(data: str | Path, out: str | Path | None = None, training: EvaluatorTraining | None = None,
                    config: dict[str, Any] | None = None, text_encoder: Any = None, progress: bool = True,
                    log: Callable[[dict[str, Any]], None] | None = None) -> Evaluator:
    """Train the retrieval evaluator on the TRAIN split of cache `data`; measure retrieval on the
    train/val/test splits; save to `out` when given. `config` overrides EvaluatorConfig fields."""
    from tqdm import tqdm

    from flowcore.training.data import MotionWindows

    t = training or EvaluatorTraining()
    t0 = time.time()
    view = CacheView(data)
    D_gen = view.layout.D_gen
    window = int(t.window or view.summary.get("window") or 120)
    cfg = EvaluatorConfig(d_gen=D_gen, **{"max_frames": max(512, window), **(config or {})})
    torch.manual_seed(t.seed)
    model = RetrievalModel(cfg)
    model.norm_mean.copy_(torch.as_tensor(view.stats["mean"][view.layout.gen], dtype=torch.float32))
    model.norm_std.copy_(torch.as_tensor(view.stats["std"][view.layout.gen], dtype=torch.float32))

    ds = MotionWindows(data, "train", window, seed=t.seed, sources=t.sources)
    if len(ds) < 2:
        raise InputError(f"the train split has {len(ds)} windows; the evaluator needs at least 2", data)
    keys = np.array([view.label_key(c) for c in range(len(view))])
    if text_encoder is None:
        cache_file = Path(data) / "text_cache" / "minilm-l6-v2.safetensors"
        text_encoder = open_text_encoder("minilm-l6-v2", cache_file=cache_file if cache_file.parent.is_dir() else None)
    train_prompts = sorted({p for c in ds.clips for p in view.prompts[c]})
    table = PooledTextTable(text_encoder)
    table(train_prompts)  # embed every training phrasing once

    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "cls" not in n]
    no_decay = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and "cls" not in n)]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": t.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=t.lr)
    bs = min(t.batch_size, len(ds))
    gen = np.random.default_rng(t.seed)
    history: list[dict[str, Any]] = []
    model.train()
    bar = tqdm(total=t.steps, desc="evaluator", unit="step", disable=not progress, file=sys.stderr, dynamic_ncols=True)
    order = gen.permutation(len(ds))
    pos = 0
    run_loss = 0.0
    for step in range(t.steps):
        if pos + bs > len(order):
            order, pos = gen.permutation(len(ds)), 0
        items = [ds[int(i)] for i in order[pos:pos + bs]]
        pos += bs
        x = torch.stack([it["x"][:, :D_gen] for it in items])
        mask = torch.stack([it["mask"] for it in items])
        tx = table([it["prompt"] for it in items])
        for g in opt.param_groups:
            g["lr"] = _lr(step, t)
        logits = model.logits(model.motion(x, mask), model.text(tx))
        loss = info_nce(logits, [keys[it["clip"]] for it in items] if t.mask_same_label else None)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if t.grad_clip > 0:
            nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip)
        opt.step()
        run_loss += float(loss.detach())
        if (step + 1) % t.log_every == 0 or step + 1 == t.steps:
            k = (step % t.log_every) + 1
            rec = {"step": step + 1, "loss": round(run_loss / k, 5), "lr": _lr(step, t),
                   "temperature": round(float(1.0 / model.logit_scale.detach().clamp(max=math.log(100.0)).exp()), 5),
                   "wall_s": round(time.time() - t0, 1)}
            run_loss = 0.0
            history.append(rec)
            if log is not None:
                log(rec)
            bar.set_postfix(loss=rec["loss"], temp=rec["temperature"])
        bar.update(1)
    bar.close()
    model.eval()
    train_s = time.time() - t0
    from flowcore.model.checkpoint import code_version

    side: dict[str, Any] = {
        "text_encoder": {"id": str(getattr(text_encoder, "id", "minilm-l6-v2")),
                         "max_tokens": int(getattr(text_encoder, "max_tokens", 128)), "pooling": "mean"},
        "features": {"slice": "x_gen", "D_gen": D_gen, "J": view.layout.J, "fps": view.fps,
                     "normalisation": "cache stats.npz mean/std of the x_gen channels (stored as norm_mean/norm_std)"},
        "data": {"cache": str(Path(data)), "split": "train", "sources": t.sources, "train_windows": len(ds),
                 "train_clips": int(len(ds.clips)), "train_prompts": len(train_prompts),
                 "cache_created": view.summary.get("created"), "cache_code_version": view.summary.get("code_version")},
        "training": {**dataclasses.asdict(t), "window": window, "seconds": round(train_s, 1),
                     "threads": torch.get_num_threads(), "history": history},
        "code_version": code_version(),
    }
    ev = Evaluator(model, side, None, text_encoder)
    metrics = {}
    for split in ("train", "val", "test"):
        metrics[split] = split_retrieval(ev, view, split, window, t.sources, seed=t.seed)
    side["metrics"] = metrics
    side["metrics_protocol"] = (f"real clips of each split, first {window} frames, one random phrasing each; "
                                "R@k of the matching text in shuffled batches of 32 (among all when fewer), "
                                "mean of 5 shuffles; clip_score = mean text-motion cosine")
    if out is not None:
        ev.save(out)
    return ev


def evaluator_markdown(ev: Evaluator) -> str:
    """A short Markdown report of a trained evaluator: settings and retrieval per split."""
    s = ev.sidecar
    tr = s.get("training", {})
    lines = ["# Text-motion retrieval evaluator", "",
             f"TMR-style contrastive model trained on the train split of `{s.get('data', {}).get('cache')}` "
             f"({s.get('data', {}).get('train_clips')} clips, {s.get('data', {}).get('train_prompts')} phrasings); "
             f"{tr.get('steps')} steps of batch {tr.get('batch_size')}, window {tr.get('window')} frames, "
             f"{tr.get('seconds')} s on {tr.get('threads')} thread(s). "
             f"Embedding {ev.cfg.d_emb}-d, motion encoder {ev.cfg.n_layers} x {ev.cfg.d_model}.", "",
             f"Protocol: {s.get('metrics_protocol', '')}.", "",
             "| split | clips | pool | chance | R@1 | R@2 | R@3 | CLIP-score |", "|---|---|---|---|---|---|---|---|"]
    for split, m in s.get("metrics", {}).items():
        if not m.get("n"):
            lines.append(f"| {split} | 0 | | | | | | |")
            continue
        lines.append(f"| {split} | {m['n']} | {m['pool']} | {m['chance']:.3f} | {m['R@1']:.3f} | {m['R@2']:.3f} | "
                     f"{m['R@3']:.3f} | {m['clip_score']:.3f} |")
    return "\n".join(lines) + "\n"
