"""Rectified-flow training of the conditional FlowTransformer (paper Sec. Rectified Flow Matching).

nanoGPT style: one config object (`TrainConfig`, from YAML), one loop (`train`), nothing hidden.

Per step, for a batch of clean windows x1 [B, W, D] (normalised features), valid-frame masks [B, W],
skeleton conditions S [B, 12J] (normalised) and prompts:
  1. condition dropout: with p_both the text is null (all-padding tokens) AND S = 0; with p_text only
     the text is null (Eq. v_multi_cfg needs the three branches (null,0), (null,S), (P,S));
  2. tau ~ U(0, 1) per sample, x0 ~ N(0, I), x_tau = (1 - tau) x0 + tau x1 (Eq. rf_interpolate);
  3. the model predicts x1_hat = f(x_tau, tau; P, S);
  4. loss = lambda_gen MSE_gen + lambda_ret MSE_ret (Eq. rf_loss), each block's squared error averaged
     over ITS OWN channels and the valid frames only, so the larger block does not dominate;
  5. AdamW step with gradient-norm clipping, LR warm-up then cosine or constant, EMA update.
Text embeddings of all dataset prompts are computed once (CachedTextEncoder) into a table; a batch
just indexes it, the text encoder never runs per step.

Exact resume: the data order is a pure function of (seed, step, rank) (`StepSampler`), every random
draw of the loop comes from generators whose states are saved with the optimizer moments and the EMA,
so `--resume` reproduces the uninterrupted run bit for bit (same machine, same thread count).
Multi-process: `torchrun --standalone --nproc_per_node=N -m flowcore.cli.train --config ...` uses
DistributedDataParallel (gloo on CPU, nccl on GPU); `batch_size` is the GLOBAL batch, split evenly.
Rank 0 alone writes logs and checkpoints. SIGINT/SIGTERM: the step in flight finishes, a checkpoint is
saved, the process exits 0 (a second SIGINT aborts at once).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from torch import nn

from flowcore.base.atomic import atomic_write_text
from flowcore.base.errors import InputError
from flowcore.model import checkpoint as ckpt

# ==============================================================================================
# config


class AugmentConfig(BaseModel):
    """Skeleton augmentation (flowcore.training.augment.SkeletonAugment): probability per window, log-uniform
    ranges of the per-bone-type and global scale factors."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    p: float = Field(0.5, ge=0, le=1)
    limb: tuple[float, float] = (0.8, 1.25)
    global_scale: tuple[float, float] = (0.5, 1.5)

    @model_validator(mode="after")
    def _check(self) -> "AugmentConfig":
        for name, (lo, hi) in (("limb", self.limb), ("global_scale", self.global_scale)):
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be 0 < low <= high, got ({lo}, {hi})")
        return self

    def to_augment(self) -> "SkeletonAugment":
        from flowcore.training.augment import SkeletonAugment

        return SkeletonAugment(p=self.p, limb=self.limb, global_=self.global_scale)


class TrainConfig(BaseModel):
    """All training hyper-parameters. Paths are relative to the working directory."""

    model_config = ConfigDict(extra="forbid", frozen=True, protected_namespaces=())

    # data
    data: str = Field(description="data cache directory written by `flowreel data build`")
    split: str = "train"
    val_split: str | None = Field("val", description="split for the validation loss; null = none")
    sources: list[str] | None = Field(None, description="subset of the cache's sources (bandai, mixamo); null = all")
    window: int = Field(120, ge=2, description="training window length in frames (shorter clips are padded)")
    oversample: dict[str, float] = Field(
        default_factory=dict, description="windows per clip multiplied per corpus (bandai1, bandai2, mixamo): "
                                          "a small corpus (Bandai 1: 152 clips beside 2,640) is seen as often as its "
                                          "weight says; {} = every clip by its length only")
    num_workers: int = Field(0, ge=0)
    # text
    text_encoder: str = Field("minilm", description="'minilm' or 't5:/local/path'")
    text_cache: str | None = Field(None, description="prompt-embedding cache file; default <data>/text_cache/<id>.safetensors")
    # model
    model: str = Field("tiny", description="ModelConfig preset name in flowcore.model.transformer.PRESETS")
    model_overrides: dict[str, Any] = Field(default_factory=dict, description="ModelConfig fields to change")
    # optimisation
    batch_size: int = Field(32, ge=1, description="global batch (split over DDP ranks)")
    steps: int = Field(1000, ge=1, description="total optimizer steps")
    cpu_budget_s: float | None = Field(
        None, gt=0, description="stop (checkpoint + validation loss) once the training loop has used this many "
                                "seconds of process CPU time over all stretches (per process): comparisons at equal "
                                "compute that other jobs on a shared machine do not skew; null = no limit")
    lr: float = Field(5e-4, gt=0)
    min_lr_ratio: float = Field(0.1, ge=0, le=1, description="cosine ends at lr * min_lr_ratio")
    weight_decay: float = Field(5e-3, ge=0, description="AdamW decoupled decay on matrices (ndim >= 2) only")
    betas: tuple[float, float] = (0.9, 0.999)
    warmup: int = Field(100, ge=0, description="linear LR warm-up steps")
    schedule: Literal["cosine", "constant"] = "cosine"
    grad_clip: float = Field(1.0, ge=0, description="max global grad norm; 0 = no clipping")
    ema_decay: float = Field(0.9995, ge=0, lt=1)
    ema_warmup: bool = Field(True, description="use min(ema_decay, (1+step)/(10+step)) so early EMA tracks the weights")
    # flow objective
    p_both: float = Field(0.1, ge=0, le=1, description="P(text null AND skeleton zero)")
    p_text: float = Field(0.1, ge=0, le=1, description="P(text null only)")
    lambda_gen: float = Field(1.0, ge=0)
    lambda_ret: float = Field(1.0, ge=0)
    # skeleton augmentation and fine-tuning
    skeleton_augment: AugmentConfig | None = Field(
        None, description="put windows on random bodies (flowcore.training.augment); null = off")
    init_from: str | None = Field(
        None, description="model directory (model.safetensors + model.json) whose EMA weights start the run "
                          "(fine-tuning); its normalisation statistics replace the cache's so that the "
                          "network sees what it was trained on")
    # bookkeeping
    seed: int = 0
    out: str = "runs/train"
    checkpoint_every: int = Field(500, ge=1)
    log_every: int = Field(10, ge=1)
    eval_every: int = Field(0, ge=0, description="validation loss every N steps (EMA weights, fixed noise); 0 = off")
    eval_batches: int = Field(4, ge=1)
    threads: int | None = Field(None, ge=1, description="torch.set_num_threads per process; null = torch default")
    device: Literal["auto", "cpu", "cuda"] = "auto"

    @model_validator(mode="after")
    def _check(self) -> "TrainConfig":
        if self.p_both + self.p_text > 1:
            raise ValueError(f"p_both + p_text must be <= 1, got {self.p_both} + {self.p_text}")
        if self.lambda_gen == 0 and self.lambda_ret == 0:
            raise ValueError("lambda_gen and lambda_ret cannot both be 0")
        return self


# keys that may differ between a checkpoint's config and the resuming config
RESUME_MUTABLE = {"steps", "cpu_budget_s", "out", "checkpoint_every", "log_every", "eval_every", "eval_batches", "num_workers",
                  "threads", "text_cache", "device", "data"}


def _yaml_key_lines(text: str) -> dict[tuple[str, ...], int]:
    """Map key paths of a YAML mapping to 1-based line numbers (for error messages)."""
    lines: dict[tuple[str, ...], int] = {}

    def walk(node: yaml.Node, prefix: tuple[str, ...]) -> None:
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                key = prefix + (str(k.value),)
                lines[key] = k.start_mark.line + 1
                walk(v, key)

    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError:
        return lines
    if root is not None:
        walk(root, ())
    return lines


def parse_overrides(overrides: Sequence[str]) -> dict[str, Any]:
    """`["steps=20", "model_overrides.n_layers=2"]` -> nested dict; values are parsed as YAML scalars."""
    out: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise InputError(f"override {item!r} is not KEY=VALUE")
        key, raw = item.split("=", 1)
        if not key:
            raise InputError(f"override {item!r} has an empty key")
        try:
            value = yaml.safe_load(raw) if raw != "" else ""
        except yaml.YAMLError as exc:
            raise InputError(f"override {item!r}: value is not valid YAML ({exc})") from exc
        parts = key.split(".")
        d = out
        for part in parts[:-1]:
            d = d.setdefault(part, {})
            if not isinstance(d, dict):
                raise InputError(f"override {item!r}: {part!r} is not a mapping")
        d[parts[-1]] = value
    return out


def _merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(dict(out[k]), v)
        else:
            out[k] = v
    return out


def config_from_dict(d: Mapping[str, Any], path: str | Path | None = None,
                     lines: Mapping[tuple[str, ...], int] | None = None) -> TrainConfig:
    """Validate a dict; errors name the file, key and line, and say what was expected."""
    try:
        return TrainConfig.model_validate(dict(d))
    except ValidationError as exc:
        errs = exc.errors()
        first = errs[0]
        loc = tuple(str(x) for x in first["loc"])
        line = (lines or {}).get(loc) or ((lines or {}).get(loc[:1]) if loc else None)
        key = ".".join(loc) if loc else "(config)"
        if first["type"] == "extra_forbidden":
            known = ", ".join(TrainConfig.model_fields)
            msg = f"unknown key {key!r}; known keys: {known}"
        elif first["type"] == "missing":
            msg = f"missing required key {key!r}"
        else:
            msg = f"key {key!r}: {first['msg']} (got {first.get('input')!r})"
        if len(errs) > 1:
            msg += f" (and {len(errs) - 1} more error(s))"
        raise InputError(msg, path, line) from None


def load_config(path: str | Path, overrides: Sequence[str] | Mapping[str, Any] = ()) -> TrainConfig:
    """Read a YAML training config, apply `key=value` overrides, validate (unknown keys rejected)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read config: {exc.strerror}", path) from exc
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise InputError(f"invalid YAML: {getattr(exc, 'problem', exc)}", path,
                         None if mark is None else mark.line + 1) from exc
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise InputError(f"expected a mapping of config keys at the top level, got {type(raw).__name__}", path, 1)
    ov = parse_overrides(overrides) if not isinstance(overrides, Mapping) else dict(overrides)
    return config_from_dict(_merge(raw, ov), path, _yaml_key_lines(text))


# ==============================================================================================
# distributed setup


@dataclasses.dataclass(frozen=True)
class Dist:
    rank: int
    world: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world > 1


def init_distributed(device: str = "auto") -> Dist:
    """Read torchrun's env (RANK, WORLD_SIZE, LOCAL_RANK) and init the process group when WORLD_SIZE > 1.

    Backend: nccl when training on CUDA, gloo on CPU.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device == "auto" else device == "cuda"
    if use_cuda and not torch.cuda.is_available():
        raise InputError("device: cuda requested but no CUDA device is available")
    if use_cuda:
        torch.cuda.set_device(local)
        dev = torch.device("cuda", local)
    else:
        dev = torch.device("cpu")
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if use_cuda else "gloo", rank=rank, world_size=world)
    return Dist(rank=rank, world=world, local_rank=local, device=dev)


def _all_reduce(t: torch.Tensor, dist: Dist, op: str = "sum") -> torch.Tensor:
    if not dist.enabled:
        return t
    dev_t = t.to(dist.device)
    torch.distributed.all_reduce(dev_t, op=getattr(torch.distributed.ReduceOp, op.upper()))
    return dev_t.to(t.device)


def _all_gather(t: torch.Tensor, dist: Dist) -> list[torch.Tensor]:
    if not dist.enabled:
        return [t]
    dev_t = t.to(dist.device)
    out = [torch.empty_like(dev_t) for _ in range(dist.world)]
    torch.distributed.all_gather(out, dev_t)
    return [o.cpu() for o in out]


def _barrier(dist: Dist) -> None:
    if dist.enabled:
        torch.distributed.barrier()


# ==============================================================================================
# deterministic data order


class StepSampler(torch.utils.data.Sampler[tuple[int, int]]):
    """Infinite, resumable stream of (dataset index, draw) pairs for one rank.

    Epoch e is the permutation `numpy.random.default_rng([seed, e]).permutation(n)`, wrapped to a multiple
    of the world size and dealt round-robin (like DistributedSampler); draw = e, so a dataset whose
    `item(i, draw)` is a pure function (MotionWindows: crop and phrasing) gives a fresh crop each epoch
    and the same one on a resumed run. The stream starts at sample `start` of this rank: resuming at
    step s uses start = s * per_rank_batch, and no data is re-read.
    """

    def __init__(self, n: int, seed: int, rank: int = 0, world: int = 1, start: int = 0):
        if n <= 0:
            raise InputError("the training split has no windows")
        self.n, self.seed, self.rank, self.world, self.start = n, seed, rank, world, start
        self.per_epoch = math.ceil(n / world)

    def epoch_indices(self, epoch: int) -> np.ndarray:
        perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        total = self.per_epoch * self.world
        if total > self.n:
            perm = np.concatenate([perm, perm[: total - self.n]])
        return perm[self.rank::self.world]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch, offset = divmod(self.start, self.per_epoch)
        while True:
            for i in self.epoch_indices(epoch)[offset:]:
                yield int(i), epoch
            epoch, offset = epoch + 1, 0

    def __len__(self) -> int:  # infinite in practice
        return 2**62


class DrawDataset(torch.utils.data.Dataset):
    """Adapts a dataset to (index, draw) keys: `item(i, draw)` when it has one (pure, so worker
    processes and resumed runs see the same windows), else `dataset[i]`."""

    def __init__(self, dataset: torch.utils.data.Dataset):
        self.dataset = dataset
        self._item = getattr(dataset, "item", None)

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, key: tuple[int, int]) -> Any:
        i, draw = key
        return self._item(i, draw) if self._item is not None else self.dataset[i]


# ==============================================================================================
# text table


@dataclasses.dataclass
class TextTable:
    """Per-token embeddings of every prompt the data can yield, computed once (the flow model's text
    condition; flowcore.evaluation.evaluator.PooledTextTable holds pooled sentence vectors instead).

    states [N, L, d_text] float32, mask [N, L] bool (True = real token); row 0 is the null text ("":
    all padding, zero states). `index(prompts) -> LongTensor [B]`.
    """

    prompts: list[str]
    states: torch.Tensor
    mask: torch.Tensor
    encoder_id: str
    _lookup: dict[str, int] = dataclasses.field(default_factory=dict, repr=False)
    encoder: Any = dataclasses.field(default=None, repr=False)

    def __post_init__(self) -> None:
        self._lookup = {p: i for i, p in enumerate(self.prompts)}

    def index(self, prompts: Sequence[str]) -> torch.Tensor:
        missing = [p for p in dict.fromkeys(prompts) if p not in self._lookup]
        if missing:
            self._extend(missing)
        return torch.tensor([self._lookup[p] for p in prompts], dtype=torch.long)

    def _extend(self, prompts: list[str]) -> None:
        """A prompt outside the precomputed set (should not happen with a cache's prompts.json)."""
        if self.encoder is None:
            raise KeyError(f"prompts not in the text table and no encoder to embed them: {prompts[:3]}")
        s, m = self.encoder.encode(prompts)
        s, m = torch.as_tensor(s, dtype=torch.float32), torch.as_tensor(m, dtype=torch.bool)
        L = max(self.states.shape[1], s.shape[1])
        self.states = torch.cat([_pad_tokens(self.states, L), _pad_tokens(s, L)])
        self.mask = torch.cat([_pad_tokens(self.mask, L), _pad_tokens(m, L)])
        for p in prompts:
            self._lookup[p] = len(self.prompts)
            self.prompts.append(p)


def _pad_tokens(t: torch.Tensor, L: int) -> torch.Tensor:
    if t.shape[1] == L:
        return t
    pad = torch.zeros((t.shape[0], L - t.shape[1], *t.shape[2:]), dtype=t.dtype)
    return torch.cat([t, pad], dim=1)


def build_text_table(prompts: Sequence[str], encoder: Any, batch: int = 64) -> TextTable:
    """Embed the distinct prompts (plus the null text at row 0) with `encoder.encode`."""
    uniq = [""] + sorted({p for p in prompts if p})
    states, masks = [], []
    for i in range(0, len(uniq), batch):
        s, m = encoder.encode(uniq[i:i + batch])
        states.append(torch.as_tensor(s, dtype=torch.float32))
        masks.append(torch.as_tensor(m, dtype=torch.bool))
    L = max(s.shape[1] for s in states)
    st = torch.cat([_pad_tokens(s, L) for s in states])
    mk = torch.cat([_pad_tokens(m, L) for m in masks])
    st[0] = 0.0
    mk[0] = False
    return TextTable(prompts=uniq, states=st, mask=mk, encoder_id=str(getattr(encoder, "id", "unknown")),
                     encoder=encoder)


# ==============================================================================================
# objective


@dataclasses.dataclass(frozen=True)
class Blocks:
    """Feature layout slices: gen = [0, D_gen), ret = [D_gen, D)."""

    D_gen: int
    D_ret: int

    @property
    def D(self) -> int:
        return self.D_gen + self.D_ret


def condition_dropout(text_idx: torch.Tensor, skel: torch.Tensor, u: torch.Tensor, p_both: float,
                      p_text: float) -> tuple[torch.Tensor, torch.Tensor]:
    """u [B] ~ U(0,1): u < p_both -> text null (row 0) and skel = 0; p_both <= u < p_both+p_text -> text null."""
    drop_text = u < (p_both + p_text)
    drop_both = u < p_both
    text_idx = torch.where(drop_text, torch.zeros_like(text_idx), text_idx)
    skel = torch.where(drop_both[:, None], torch.zeros_like(skel), skel)
    return text_idx, skel


def rf_loss(model: nn.Module, x1: torch.Tensor, frame_mask: torch.Tensor, text: torch.Tensor,
            text_mask: torch.Tensor, skel: torch.Tensor, x0: torch.Tensor, tau: torch.Tensor, blocks: Blocks,
            lambda_gen: float = 1.0, lambda_ret: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. rf_loss -> (loss, mse_gen, mse_ret).

    x1, x0 [B, T, D]; frame_mask [B, T] bool; tau [B] in [0, 1). Each block's MSE is the mean over its own
    channels and the valid frames of the batch.
    """
    t = tau.to(x1.dtype)[:, None, None]
    x_tau = (1.0 - t) * x0 + t * x1
    pred = model(x_tau, tau, text, text_mask, skel, frame_mask)
    m = frame_mask.to(x1.dtype)[..., None]
    sq = (pred - x1).square() * m
    n = m.sum().clamp_min(1.0)
    mse_gen = sq[..., : blocks.D_gen].sum() / (n * blocks.D_gen)
    mse_ret = sq[..., blocks.D_gen:].sum() / (n * blocks.D_ret)
    return lambda_gen * mse_gen + lambda_ret * mse_ret, mse_gen, mse_ret


def lr_at(step: int, cfg: TrainConfig) -> float:
    """LR for optimizer step `step` (0-based): linear warm-up to cfg.lr, then cosine to lr*min_lr_ratio or constant."""
    if cfg.warmup > 0 and step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    if cfg.schedule == "constant":
        return cfg.lr
    span = max(1, cfg.steps - cfg.warmup)
    prog = min(1.0, (step - cfg.warmup) / span)
    lo = cfg.lr * cfg.min_lr_ratio
    return lo + 0.5 * (cfg.lr - lo) * (1.0 + math.cos(math.pi * prog))


def ema_decay_at(step: int, cfg: TrainConfig) -> float:
    return min(cfg.ema_decay, (1.0 + step) / (10.0 + step)) if cfg.ema_warmup else cfg.ema_decay


@torch.no_grad()
def ema_update(ema: nn.Module, model: nn.Module, decay: float) -> None:
    for e, p in zip(ema.parameters(), model.parameters()):
        e.lerp_(p.detach(), 1.0 - decay)
    for e, b in zip(ema.buffers(), model.buffers()):
        e.copy_(b)


def make_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW; weight decay on matrices only (biases, norms, gains and 1-D embeddings are not decayed)."""
    decay = [p for p in model.parameters() if p.requires_grad and p.ndim >= 2]
    no_decay = [p for p in model.parameters() if p.requires_grad and p.ndim < 2]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, foreach=False)


# ==============================================================================================
# components: data, text, model


@dataclasses.dataclass
class Components:
    """What the loop trains on. `build_components(cfg)` makes the real ones from a data cache."""

    dataset: torch.utils.data.Dataset          # yields {"x" [W,D], "mask" [W], "skel" [12J], "prompt" str, ...}
    val_dataset: torch.utils.data.Dataset | None
    text: TextTable
    blocks: Blocks
    make_model: Callable[[], nn.Module]         # deterministic given torch.manual_seed
    model_config: dict[str, Any]
    sidecar: dict[str, Any]                    # Sidecar fields other than model_config/step/train_config/code_version


def _open_text_encoder(spec: str) -> Any:
    """'minilm' (alias of textenc.MINILM_ID) or any id textenc.get_text_encoder knows ('t5:/local/dir')."""
    from flowcore.model import textenc

    return textenc.get_text_encoder(textenc.MINILM_ID if spec == "minilm" else spec)


def model_config_for(cfg: TrainConfig, J: int, D: int, d_text: int) -> Any:
    """The preset with data-dependent sizes filled in and `model_overrides` applied (errors name the key)."""
    from flowcore.model.transformer import PRESETS, ModelConfig

    if cfg.model not in PRESETS:
        raise InputError(f"key 'model': unknown preset {cfg.model!r}; known: {sorted(PRESETS)}")
    fields = {f.name for f in dataclasses.fields(ModelConfig)}
    bad = sorted(set(cfg.model_overrides) - fields)
    if bad:
        raise InputError(f"key 'model_overrides': unknown ModelConfig field(s) {bad}; known: {sorted(fields)}")
    base = PRESETS[cfg.model]
    data_sizes = {"n_joints": J, "d_feature": D, "d_text": d_text, "d_skel": 12 * J}
    for k, v in data_sizes.items():
        if k in cfg.model_overrides and cfg.model_overrides[k] != v:
            raise InputError(f"key 'model_overrides.{k}': {cfg.model_overrides[k]} contradicts the data ({v})")
    kw = {**data_sizes, **cfg.model_overrides}
    if "max_frames" not in cfg.model_overrides:  # the model's window is the training window
        kw["max_frames"] = cfg.window
    try:
        mc = dataclasses.replace(base, **kw)
    except (TypeError, ValueError) as exc:
        raise InputError(f"key 'model_overrides': {exc}") from exc
    return mc


def _init_stats(init_from: str, cache_stats: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The normalisation statistics of the model a fine-tuning run starts from (same shapes as the cache's)."""
    d = ckpt.resolve_checkpoint_dir(init_from)
    norm = ckpt.read_json(d / ckpt.MODEL_SIDECAR).get("normalization") or {}
    out = dict(cache_stats)
    for k in ("mean", "std", "skel_mean", "skel_std"):
        if k not in norm:
            raise InputError(f"key 'init_from': the model has no normalisation {k!r}", d / ckpt.MODEL_SIDECAR)
        v = np.asarray(norm[k], dtype=np.float64)
        if v.shape != np.shape(cache_stats[k]):
            raise InputError(f"key 'init_from': normalisation {k!r} has shape {v.shape}, the data cache's "
                             f"{np.shape(cache_stats[k])}", d / ckpt.MODEL_SIDECAR)
        out[k] = v
    return out


def _load_init_weights(init_from: str, model: nn.Module, ema: nn.Module) -> None:
    """Start model and EMA from a model directory's EMA weights (fine-tuning); keys and shapes must match."""
    d = ckpt.resolve_checkpoint_dir(init_from)
    state = ckpt.read_tensors(d / ckpt.MODEL_WEIGHTS)
    try:
        model.load_state_dict(state, strict=True)
        ema.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise InputError(f"key 'init_from': weights do not fit the configured model: {exc}",
                         d / ckpt.MODEL_WEIGHTS) from exc


def build_components(cfg: TrainConfig, dist: Dist | None = None) -> Components:
    """Open the data cache (MotionWindows), embed its prompts once, and prepare the model factory.

    With several processes rank 0 embeds (and caches) the prompts first, the others then read the cache.
    """
    from flowcore.training.data import MotionWindows, load_stats
    from flowcore.model.features import FeatureLayout
    from flowcore.model.transformer import FlowTransformer
    from flowcore.model.textenc import CachedTextEncoder

    root = Path(cfg.data)
    if not root.is_dir():
        raise InputError("data cache directory not found (build it with `flowreel data build`)", root)
    stats = load_stats(root)
    if cfg.init_from:
        stats = _init_stats(cfg.init_from, stats)
    D = int(stats["mean"].shape[0])
    J = int(stats["skel_mean"].shape[0]) // 12
    fl = FeatureLayout(J)
    blocks = Blocks(D_gen=fl.D_gen, D_ret=fl.D_ret)
    if blocks.D != D:
        raise InputError(f"feature size {D} does not match the layout 8 + 24J = {blocks.D} for J = {J}",
                         root / "stats.npz")
    summary = ckpt.read_json(root / "summary.json") if (root / "summary.json").is_file() else {}
    sources = list(cfg.sources) if cfg.sources else None
    augment = cfg.skeleton_augment.to_augment() if cfg.skeleton_augment else None
    dataset = MotionWindows(root, cfg.split, cfg.window, cfg.seed, sources=sources, stats=stats, augment=augment,
                            oversample=cfg.oversample)
    if len(dataset) == 0:
        raise InputError(f"split {cfg.split!r} has no clips" + (f" from {sources}" if sources else ""), root)
    val = None
    if cfg.val_split and cfg.eval_every > 0:
        val = MotionWindows(root, cfg.val_split, cfg.window, cfg.seed + 1, sources=sources, stats=stats)
        if len(val) == 0:
            val = None
    all_prompts = sorted({p for phr in dataset.prompts for p in phr})  # every clip's phrasings (val too)

    def embed() -> tuple[Any, TextTable]:
        encoder = _open_text_encoder(cfg.text_encoder)
        cache = Path(cfg.text_cache) if cfg.text_cache else \
            root / "text_cache" / (str(encoder.id).replace("/", "_").replace(":", "_") + ".safetensors")
        cached = CachedTextEncoder(encoder, cache)
        return encoder, build_text_table(all_prompts, cached)

    if dist is not None and dist.enabled and not dist.is_main:
        _barrier(dist)
        encoder, table = embed()
    else:
        encoder, table = embed()
        if dist is not None and dist.enabled:
            _barrier(dist)

    mc = model_config_for(cfg, J, D, int(encoder.dim))
    layout = {**summary.get("feature_layout", {}), **fl.to_dict()}
    sidecar = {
        "feature_layout": layout,
        "normalization": {k: [float(v) for v in np.asarray(stats[k], dtype=np.float64)]
                          for k in ("mean", "std", "skel_mean", "skel_std")},
        "text_encoder": {"id": str(encoder.id), "dim": int(encoder.dim), "max_tokens": int(encoder.max_tokens)},
        "topology": summary.get("topology"),
        "default_skeleton": summary.get("default_skeleton"),
        "fps": summary.get("fps"),
        "window": cfg.window,
        "data": {"cache": str(root), "split": cfg.split, "sources": sources, "train_windows": len(dataset),
                 "prompts": len(table.prompts) - 1, "summary": summary},
    }
    return Components(dataset=dataset, val_dataset=val, text=table, blocks=blocks,
                      make_model=lambda: FlowTransformer(mc), model_config=dataclasses.asdict(mc), sidecar=sidecar)


# ==============================================================================================
# checkpoints of the training state


def _rng_tensors(gen: torch.Generator, dist: Dist) -> dict[str, torch.Tensor]:
    """This rank's RNG states as uint8 tensors, gathered so that rank 0 holds every rank's."""
    mine = {"torch": torch.get_rng_state(), "noise": gen.get_state()}
    if dist.device.type == "cuda":
        mine["cuda"] = torch.cuda.get_rng_state(dist.device)
    out: dict[str, torch.Tensor] = {}
    for name, t in mine.items():
        for r, g in enumerate(_all_gather(t, dist)):
            out[f"rng.{r}.{name}"] = g
    return out


def save_training_checkpoint(out: Path, step: int, model: nn.Module, ema: nn.Module, opt: torch.optim.Optimizer,
                             gen: torch.Generator, cfg: TrainConfig, comp: Components, dist: Dist,
                             extra_state: Mapping[str, Any] | None = None) -> Path | None:
    """Collective (all ranks call it); rank 0 writes OUT/checkpoint atomically. Returns its path on rank 0."""
    rng = _rng_tensors(gen, dist)
    if not dist.is_main:
        _barrier(dist)
        return None
    ema_sd = {k: v for k, v in ema.state_dict().items()}
    raw_sd = {k: v for k, v in model.state_dict().items()}
    opt_t, opt_meta = ckpt.optimizer_to_flat(opt)
    state_t = {**{f"model.{k}": v for k, v in raw_sd.items()}, **{f"ema.{k}": v for k, v in ema_sd.items()},
               **opt_t, **rng}
    sidecar = ckpt.Sidecar(model_config=comp.model_config, step=step, train_config=cfg.model_dump(mode="json"),
                           code_version=ckpt.code_version(), weights="ema", **comp.sidecar)
    state_json = {"step": step, "world_size": dist.world, "optimizer": opt_meta,
                  "config": cfg.model_dump(mode="json"), "text_prompts": len(comp.text.prompts),
                  "time": time.time(), **(extra_state or {})}
    files = {
        ckpt.MODEL_WEIGHTS: ckpt.tensors_to_bytes(ema_sd, {"format": ckpt.FORMAT, "weights": "ema", "step": str(step)}),
        ckpt.MODEL_SIDECAR: sidecar.to_json().encode(),
        ckpt.STATE_TENSORS: ckpt.tensors_to_bytes(state_t, {"format": ckpt.FORMAT, "step": str(step)}),
        ckpt.STATE_JSON: json.dumps(state_json, indent=1, allow_nan=False).encode(),
    }
    path = ckpt.write_checkpoint_dir(out / "checkpoint", files)
    _barrier(dist)
    return path


def load_training_checkpoint(path: Path, model: nn.Module, ema: nn.Module, opt: torch.optim.Optimizer,
                             gen: torch.Generator, cfg: TrainConfig, dist: Dist) -> dict[str, Any]:
    """Restore raw weights, EMA, optimizer and this rank's RNG states; returns train_state.json."""
    d = ckpt.resolve_checkpoint_dir(path)
    if not (d / ckpt.STATE_TENSORS).is_file() or not (d / ckpt.STATE_JSON).is_file():
        raise InputError("checkpoint has no training state (train_state.*): it can be used for inference only", d)
    meta = ckpt.read_json(d / ckpt.STATE_JSON)
    old = meta.get("config", {})
    new = cfg.model_dump(mode="json")
    changed = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k) and k not in RESUME_MUTABLE)
    if changed:
        diffs = ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in changed)
        raise InputError(f"cannot resume: config differs from the checkpoint's in {diffs} "
                         f"(only {sorted(RESUME_MUTABLE)} may change)", d / ckpt.STATE_JSON)
    if old.get("steps") != new["steps"] and cfg.schedule == "cosine" and dist.is_main:
        print(f"warning: steps changed {old.get('steps')} -> {new['steps']}: the cosine schedule is re-stretched "
              "from here on (a constant schedule continues unchanged)", file=sys.stderr)
    t = ckpt.read_tensors(d / ckpt.STATE_TENSORS)

    def sub(prefix: str) -> dict[str, torch.Tensor]:
        return {k[len(prefix):]: v for k, v in t.items() if k.startswith(prefix)}

    try:
        model.load_state_dict(sub("model."), strict=True)
        ema.load_state_dict(sub("ema."), strict=True)
    except RuntimeError as exc:
        raise InputError(f"checkpoint weights do not fit the model: {exc}", d / ckpt.STATE_TENSORS) from exc
    ckpt.optimizer_from_flat(opt, t, meta["optimizer"], d / ckpt.STATE_JSON)
    if int(meta.get("world_size", 1)) == dist.world:
        torch.set_rng_state(t[f"rng.{dist.rank}.torch"])
        gen.set_state(t[f"rng.{dist.rank}.noise"])
        if dist.device.type == "cuda" and f"rng.{dist.rank}.cuda" in t:
            torch.cuda.set_rng_state(t[f"rng.{dist.rank}.cuda"], dist.device)
    else:
        if dist.is_main:
            print(f"warning: checkpoint was written by {meta.get('world_size')} process(es), now {dist.world}: "
                  "RNG streams are re-seeded, the continuation is not bit-identical", file=sys.stderr)
        step = int(meta["step"])
        torch.manual_seed(_mix(cfg.seed, dist.rank, step, 2))
        gen.manual_seed(_mix(cfg.seed, dist.rank, step, 1))
    return meta


def _mix(*xs: int) -> int:
    """A 63-bit seed from integers (stable across runs and machines)."""
    h = hashlib.sha256(",".join(str(int(x)) for x in xs).encode()).digest()
    return int.from_bytes(h[:8], "little") & ((1 << 63) - 1)


def weights_digest(model: nn.Module) -> str:
    """SHA-256 over the raw bytes of the state dict (sorted keys): equal digests = bitwise equal weights."""
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


# ==============================================================================================
# the loop


class _StopFlag:
    """SIGINT/SIGTERM -> finish the step, checkpoint, exit. A second SIGINT raises KeyboardInterrupt."""

    def __init__(self) -> None:
        self.signum = 0
        self._old: dict[int, Any] = {}

    def __enter__(self) -> "_StopFlag":
        try:
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handle)
        except ValueError:  # not the main thread: no graceful stop
            pass
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.signum = signum
        signal.signal(signal.SIGINT, signal.default_int_handler)

    def __exit__(self, *exc: Any) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def _collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    return {"x": torch.stack([torch.as_tensor(it["x"], dtype=torch.float32) for it in items]),
            "mask": torch.stack([torch.as_tensor(it["mask"], dtype=torch.bool) for it in items]),
            "skel": torch.stack([torch.as_tensor(it["skel"], dtype=torch.float32) for it in items]),
            "prompt": [str(it["prompt"]) for it in items]}


def _prepare_batch(batch: Mapping[str, Any], comp: Components, gen: torch.Generator, cfg: TrainConfig,
                   dev: torch.device, dropout: bool = True) -> dict[str, torch.Tensor]:
    """Draw the step's randomness (from `gen`, on CPU so every device sees the same numbers)."""
    x1 = batch["x"]
    B = x1.shape[0]
    u = torch.rand(B, generator=gen)
    tau = torch.rand(B, generator=gen)
    x0 = torch.randn(x1.shape, generator=gen)
    tidx = comp.text.index(batch["prompt"])
    skel = batch["skel"]
    if dropout:
        tidx, skel = condition_dropout(tidx, skel, u, cfg.p_both, cfg.p_text)
    return {"x1": x1.to(dev, non_blocking=True), "frame_mask": batch["mask"].to(dev), "skel": skel.to(dev),
            "text": comp.text.states[tidx].to(dev), "text_mask": comp.text.mask[tidx].to(dev),
            "x0": x0.to(dev), "tau": tau.to(dev)}


@torch.no_grad()
def validation_loss(model: nn.Module, comp: Components, cfg: TrainConfig, dist: Dist) -> dict[str, float]:
    """Mean rf_loss on the validation split with fixed windows, noise and tau (no condition dropout)."""
    assert comp.val_dataset is not None
    n = len(comp.val_dataset)
    per = max(1, cfg.batch_size // dist.world)
    gen = torch.Generator().manual_seed(_mix(cfg.seed, 7))
    order = np.random.default_rng([cfg.seed, 7]).permutation(n)
    tot = torch.zeros(3, dtype=torch.float64)
    was = model.training
    model.eval()
    for b in range(cfg.eval_batches):
        idx = [int(order[(b * per * dist.world + dist.rank * per + i) % n]) for i in range(per)]
        val = DrawDataset(comp.val_dataset)
        batch = _collate([val[(i, 0)] for i in idx])
        t = _prepare_batch(batch, comp, gen, cfg, dist.device, dropout=False)
        loss, g, r = rf_loss(model, t["x1"], t["frame_mask"], t["text"], t["text_mask"], t["skel"], t["x0"], t["tau"],
                             comp.blocks, cfg.lambda_gen, cfg.lambda_ret)
        tot += torch.tensor([loss.item(), g.item(), r.item()], dtype=torch.float64)
    model.train(was)
    tot = _all_reduce(tot, dist) / (cfg.eval_batches * dist.world)
    return {"val_loss": float(tot[0]), "val_loss_gen": float(tot[1]), "val_loss_ret": float(tot[2])}


@dataclasses.dataclass
class TrainResult:
    step: int
    out: Path
    checkpoint: Path | None
    stopped_by_signal: int
    last_log: dict[str, Any]


def _truncate_log(path: Path, step: int) -> None:
    """On resume, drop log records written after the checkpoint (they will be re-logged identically)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            if int(json.loads(line).get("step", 0)) <= step:
                keep.append(line)
        except (ValueError, AttributeError):
            continue
    atomic_write_text(path, "".join(s + "\n" for s in keep))


# the phases of `train`, in the order it runs them

LOG_FILE = "log.jsonl"  # OUT/log.jsonl: one JSON record per log interval


def _resume_target(out: Path, resume: bool | str | Path, dist: Dist) -> Path | None:
    """The checkpoint to continue, or None to start fresh (see `train`'s `resume`)."""
    if resume is True:  # OUT's own checkpoint; none yet (first session of a resumable job) -> start fresh
        try:
            return ckpt.resolve_checkpoint_dir(out)
        except InputError:
            if dist.is_main:
                print(f"flowreel train: no checkpoint in {out} yet, starting at step 0", file=sys.stderr)
            return None
    if resume:
        return ckpt.resolve_checkpoint_dir(Path(resume))
    try:
        existing = ckpt.resolve_checkpoint_dir(out)
    except InputError:
        existing = None
    if existing is not None:
        raise InputError(f"{existing} already holds a checkpoint; pass --resume to continue it or choose "
                         "another --out")
    return None


@dataclasses.dataclass
class _Run:
    """The state the loop advances: raw weights, their EMA, the optimiser, the noise generator (the
    model's dropout draws from the global torch RNG) and the step."""

    model: nn.Module
    ema: nn.Module
    opt: torch.optim.AdamW
    gen: torch.Generator
    step: int = 0
    wall_before: float = 0.0  # training wall time of earlier sessions (resume), s
    cpu_before: float = 0.0  # process CPU time of the training loop in earlier sessions, s
    cpu0: float = 0.0  # time.process_time() when this session's loop started

    def cpu_s(self) -> float:
        """CPU seconds of the training loop over all sessions (this process)."""
        return self.cpu_before + time.process_time() - self.cpu0


def _build_run(cfg: TrainConfig, comp: Components, dist: Dist, resume_path: Path | None) -> _Run:
    """Model, EMA, optimiser and RNG streams, seeded; then the init_from weights (fresh runs) or the
    checkpoint's weights, moments and RNG states (resume)."""
    torch.manual_seed(cfg.seed)  # identical initial weights on every rank
    model = comp.make_model().to(dist.device)
    ema = copy.deepcopy(model).eval().requires_grad_(False)
    opt = make_optimizer(model, cfg)
    gen = torch.Generator().manual_seed(_mix(cfg.seed, dist.rank, 1))
    torch.manual_seed(_mix(cfg.seed, dist.rank, 2))  # model dropout stream, per rank
    run = _Run(model, ema, opt, gen)
    if resume_path is None and cfg.init_from:
        _load_init_weights(cfg.init_from, model, ema)
    if resume_path is not None:
        meta = load_training_checkpoint(resume_path, model, ema, opt, gen, cfg, dist)
        run.step = int(meta["step"])
        run.wall_before = float(meta.get("wall_s", 0.0))
        run.cpu_before = float(meta.get("cpu_s", 0.0))
    return run


def _parallel(model: nn.Module, dist: Dist) -> nn.Module:
    """The module the loss runs through: DistributedDataParallel over `model` when multi-process."""
    if not dist.enabled:
        return model
    return torch.nn.parallel.DistributedDataParallel(
        model, device_ids=[dist.local_rank] if dist.device.type == "cuda" else None)


def _make_loader(comp: Components, cfg: TrainConfig, dist: Dist, step: int) -> torch.utils.data.DataLoader:
    """This rank's batches from `step` on (the order is a function of seed, step and rank: StepSampler)."""
    per_rank = cfg.batch_size // dist.world
    sampler = StepSampler(len(comp.dataset), cfg.seed, dist.rank, dist.world, start=step * per_rank)
    return torch.utils.data.DataLoader(DrawDataset(comp.dataset), batch_size=per_rank, sampler=sampler,
                                       collate_fn=_collate, num_workers=cfg.num_workers, drop_last=True,
                                       persistent_workers=cfg.num_workers > 0,
                                       pin_memory=dist.device.type == "cuda",
                                       # its own generator: worker seeding must not consume the global RNG
                                       generator=torch.Generator().manual_seed(_mix(cfg.seed, dist.rank, 3)))


def _open_outputs(cfg: TrainConfig, out: Path, comp: Components, run: _Run, dist: Dist,
                  resumed: bool) -> Any:
    """Rank 0: OUT/config.yaml, the log (cut back to the resumed step) opened for appending, the start
    line on stderr. Returns the log's file object (None on other ranks)."""
    if not dist.is_main:
        return None
    n_params = sum(p.numel() for p in run.model.parameters())
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.yaml", yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    log_path = out / LOG_FILE
    if resumed:
        _truncate_log(log_path, run.step)
    log_fh = open(log_path, "a", encoding="utf-8", buffering=1)
    print(f"flowreel train: {n_params / 1e6:.2f}M parameters, {len(comp.dataset)} windows, "
          f"{dist.world} process(es) on {dist.device}, batch {cfg.batch_size}, steps {run.step}->{cfg.steps}, "
          f"out {out}", file=sys.stderr)
    return log_fh


def _progress_bar(cfg: TrainConfig, step: int, dist: Dist, progress: bool) -> Any:
    if not (dist.is_main and progress):
        return None
    from tqdm import tqdm

    return tqdm(total=cfg.steps, initial=step, desc="train", unit="step", dynamic_ncols=True,
                mininterval=1.0 if sys.stderr.isatty() else 30.0, file=sys.stderr)


def _optimisation_step(net: nn.Module, run: _Run, batch: Mapping[str, Any], comp: Components, cfg: TrainConfig,
                       dist: Dist, out: Path) -> tuple[torch.Tensor, float]:
    """One step: the batch's randomness, the loss, backward, clipping, AdamW, EMA; run.step += 1.
    Returns ([loss, loss_gen, loss_ret, grad norm] float64 on CPU, the step's learning rate)."""
    model, opt = run.model, run.opt
    t = _prepare_batch(batch, comp, run.gen, cfg, dist.device)
    lr = lr_at(run.step, cfg)
    for g in opt.param_groups:
        g["lr"] = lr
    loss, l_gen, l_ret = rf_loss(net, t["x1"], t["frame_mask"], t["text"], t["text_mask"], t["skel"],
                                 t["x0"], t["tau"], comp.blocks, cfg.lambda_gen, cfg.lambda_ret)
    if not torch.isfinite(loss):
        raise FloatingPointError(f"training loss is {loss.item()} at step {run.step} (lr {lr:.3g}); "
                                 f"the last good checkpoint is in {out / 'checkpoint'}")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if cfg.grad_clip > 0:
        gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    else:
        gnorm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in model.parameters()
                                                      if p.grad is not None]))
    opt.step()
    ema_update(run.ema, model, ema_decay_at(run.step, cfg))
    run.step += 1
    return torch.stack([loss.detach(), l_gen.detach(), l_ret.detach(), gnorm.detach()]).double().cpu(), lr


#: `_stop_requested`'s code for a stop at `stop_after` and at the CPU budget (`cpu_budget_s`)
STOP_AFTER, STOP_BUDGET = 1, 100  # not signal numbers (SIGINT is 2)


def _stop_requested(flag: _StopFlag, stop_after: int | None, step: int, dist: Dist, over_budget: bool = False) -> int:
    """The signal number (or STOP_AFTER / STOP_BUDGET) when any rank must stop after this step, else 0."""
    stop = flag.signum or (STOP_AFTER if stop_after is not None and step >= stop_after else 0) \
        or (STOP_BUDGET if over_budget else 0)
    if dist.enabled:
        stop = int(_all_reduce(torch.tensor([stop], dtype=torch.int64), dist, "max").item())
    return stop


class _LogWindow:
    """Sums of [loss, loss_gen, loss_ret, grad norm] over the steps since the last log record, and when
    that window started."""

    def __init__(self) -> None:
        self.acc = torch.zeros(4, dtype=torch.float64)
        self.n = 0
        self.t = time.perf_counter()

    def add(self, values: torch.Tensor) -> None:
        self.acc += values
        self.n += 1

    def reset(self) -> None:
        self.acc.zero_()
        self.n = 0
        self.t = time.perf_counter()


def _log_and_validate(window: _LogWindow, run: _Run, lr: float, t0: float, cfg: TrainConfig, comp: Components,
                      dist: Dist, log_fh: Any, bar: Any, final: bool = False) -> dict[str, Any]:
    """The log record of the window (means over ranks; + the EMA's validation loss when due), written
    to the log and the progress bar; the window restarts. Returns the record."""
    step = run.step
    tot = _all_reduce(window.acc.clone(), dist) / (window.n * dist.world)
    now = time.perf_counter()
    sps = window.n / max(now - window.t, 1e-9)
    last = {"step": step, "loss": float(tot[0]), "loss_gen": float(tot[1]), "loss_ret": float(tot[2]),
            "grad_norm": float(tot[3]), "lr": lr, "ema_decay": ema_decay_at(step - 1, cfg),
            "steps_per_s": sps, "samples_per_s": sps * cfg.batch_size, "wall_s": run.wall_before + now - t0,
            "cpu_s": run.cpu_s()}
    if cfg.eval_every and comp.val_dataset is not None and (step % cfg.eval_every == 0 or step == cfg.steps or final):
        last.update(validation_loss(run.ema, comp, cfg, dist))
    if log_fh is not None:
        log_fh.write(json.dumps(last) + "\n")
    if bar is not None:
        bar.set_postfix(gen=f"{last['loss_gen']:.4f}", ret=f"{last['loss_ret']:.4f}", lr=f"{lr:.2e}",
                        samples_s=f"{last['samples_per_s']:.1f}", refresh=False)
    window.reset()
    return last


def _checkpoint(out: Path, run: _Run, t0: float, cfg: TrainConfig, comp: Components, dist: Dist) -> Path | None:
    """Collective: the training checkpoint at run.step (its path on rank 0, None elsewhere)."""
    return save_training_checkpoint(out, run.step, run.model, run.ema, run.opt, run.gen, cfg, comp, dist,
                                    {"wall_s": run.wall_before + time.perf_counter() - t0, "cpu_s": run.cpu_s()})


def _write_debug_dump(folder: Path, run: _Run, dist: Dist) -> None:
    """This rank's raw weights and the digests of weights and EMA (tests compare ranks and resumes)."""
    folder.mkdir(parents=True, exist_ok=True)
    from safetensors.torch import save_file

    save_file({k: v.detach().cpu().contiguous().clone() for k, v in run.model.state_dict().items()},
              str(folder / f"rank{dist.rank}.safetensors"))
    (folder / f"rank{dist.rank}.json").write_text(json.dumps({"rank": dist.rank, "world": dist.world,
                                                              "step": run.step,
                                                              "sha256": weights_digest(run.model),
                                                              "ema_sha256": weights_digest(run.ema)}))


def train(cfg: TrainConfig, resume: bool | str | Path = False, *, components: Components | None = None,
          debug_dump: str | Path | None = None, progress: bool = True,
          stop_after: int | None = None) -> TrainResult:
    """Run (or continue) training; returns the final step and checkpoint path.

    resume: False (fresh; refuses an OUT that holds a checkpoint), True (continue OUT/checkpoint, or start
    fresh if there is none yet, so a resumable job is one command), or a checkpoint path (must exist).
    components: the data/text/model to train (default: `build_components(cfg)`).
    stop_after: stop (with a checkpoint, as on SIGTERM) once this many steps are done - for tests/benchmarks.
    """
    dist = init_distributed(cfg.device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.batch_size % dist.world:
        raise InputError(f"key 'batch_size': {cfg.batch_size} is not divisible by the {dist.world} processes")
    out = Path(cfg.out)
    resume_path = _resume_target(out, resume, dist)
    comp = components if components is not None else build_components(cfg, dist)
    run = _build_run(cfg, comp, dist, resume_path)
    net = _parallel(run.model, dist)
    loader = _make_loader(comp, cfg, dist, run.step)
    log_fh = _open_outputs(cfg, out, comp, run, dist, resumed=resume_path is not None)
    bar = _progress_bar(cfg, run.step, dist, progress)

    window = _LogWindow()
    t0 = window.t
    run.cpu0 = time.process_time()
    last: dict[str, Any] = {}
    saved: Path | None = resume_path
    stop = 0
    net.train()
    it = iter(loader)
    with _StopFlag() as flag:
        while run.step < cfg.steps:
            losses, lr = _optimisation_step(net, run, next(it), comp, cfg, dist, out)
            window.add(losses)
            if bar is not None:
                bar.update(1)
            over = cfg.cpu_budget_s is not None and run.cpu_s() >= cfg.cpu_budget_s
            stop = _stop_requested(flag, stop_after, run.step, dist, over)
            if run.step % cfg.log_every == 0 or run.step == cfg.steps or stop:
                last = _log_and_validate(window, run, lr, t0, cfg, comp, dist, log_fh, bar, final=stop == STOP_BUDGET)
            if run.step % cfg.checkpoint_every == 0 or run.step == cfg.steps or stop:
                saved = _checkpoint(out, run, t0, cfg, comp, dist) or saved
            if stop:
                break
    if bar is not None:
        bar.close()
    if log_fh is not None:
        log_fh.close()
    if debug_dump is not None:
        _write_debug_dump(Path(debug_dump), run, dist)
    if dist.is_main:
        why = {0: "", signal.SIGINT: " (stopped by SIGINT)", signal.SIGTERM: " (stopped by SIGTERM)",
               STOP_BUDGET: f" (CPU budget {cfg.cpu_budget_s} s reached)"}.get(stop, " (stopped)")
        print(f"flowreel train: step {run.step}/{cfg.steps}{why}; checkpoint {saved}; log {out / LOG_FILE}",
              file=sys.stderr)
    if dist.enabled:
        _barrier(dist)
        torch.distributed.destroy_process_group()
    return TrainResult(step=run.step, out=out, checkpoint=saved, stopped_by_signal=int(flag.signum), last_log=last)
