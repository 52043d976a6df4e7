"""Checkpoints: safetensors weights + JSON sidecars, written atomically, loaded without unpickling.

A checkpoint directory holds
- `model.safetensors`: the EMA weights (what inference uses), a plain `state_dict` of FlowTransformer;
- `model.json`: the sidecar (`Sidecar`): model config, feature layout, normalisation statistics,
  topology + default skeleton, text encoder id, training-data summary, code version, step;
- for training checkpoints also `train_state.safetensors` (raw weights `model.*`, EMA `ema.*`, AdamW
  moments `optim.<param index>.<name>`, RNG states `rng.<rank>.<name>` as uint8 tensors) and
  `train_state.json` (step, optimizer hyper-parameters, config, world size, data position).

Why a directory swap: the four files must always agree on the step. They are written into a fresh
temporary directory beside the target and swapped in with two renames (`checkpoint` ->
`.checkpoint.old`, tmp -> `checkpoint`); a crash between the renames leaves `.checkpoint.old`,
which `resolve_checkpoint_dir` falls back to. Nothing here calls `torch.load` or `pickle`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from flowcore.base.errors import InputError

if TYPE_CHECKING:  # torch is imported lazily so that `flowreel --help` stays fast
    import torch

MODEL_WEIGHTS = "model.safetensors"
MODEL_SIDECAR = "model.json"
STATE_TENSORS = "train_state.safetensors"
STATE_JSON = "train_state.json"
FORMAT = "flowreel-checkpoint"
FORMAT_VERSION = 1


@dataclasses.dataclass
class Sidecar:
    """Everything besides the weights that inference needs, as stored in `model.json`.

    `normalization` holds per-channel `mean`/`std` ([D] lists, feature units) and `skel_mean`/`skel_std`
    ([12J] lists, cm); features are normalised as (x - mean) / std before entering the model.
    `feature_layout` has `J`, `D_gen`, `D_ret`, `D` and the `gen`/`ret` slices as [start, stop].
    """

    model_config: dict[str, Any]
    feature_layout: dict[str, Any]
    normalization: dict[str, list[float]]
    text_encoder: dict[str, Any]  # {"id": str, "dim": int, "max_tokens": int}
    step: int = 0
    topology: str | None = None
    default_skeleton: dict[str, Any] | None = None  # Skeleton.to_dict()
    fps: float | None = None  # frame rate of the training features, frames/s
    window: int | None = None  # training window, frames (the longest sequence trained on)
    data: dict[str, Any] = dataclasses.field(default_factory=dict)
    train_config: dict[str, Any] = dataclasses.field(default_factory=dict)
    code_version: dict[str, Any] = dataclasses.field(default_factory=dict)
    weights: str = "ema"  # which weights model.safetensors holds: "ema" or "raw"
    format: str = FORMAT
    format_version: int = FORMAT_VERSION

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1, allow_nan=False)

    def skeleton(self):
        """The checkpoint's default skeleton (flowcore.motion.skeleton.Skeleton): the stored one, else
        the default skeleton of its topology."""
        from flowcore.motion.skeleton import Skeleton
        from flowcore.motion.topology import default_skeleton

        if self.default_skeleton:
            return Skeleton.from_dict(self.default_skeleton)
        return default_skeleton(self.topology or "flowreel22")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], path: str | Path | None = None) -> "Sidecar":
        """Validate a parsed `model.json`; unknown or missing keys raise InputError naming the file."""
        if not isinstance(d, Mapping):
            raise InputError("expected a JSON object", path)
        if d.get("format") != FORMAT:
            raise InputError(f"not a flowreel checkpoint sidecar (format={d.get('format')!r}, expected {FORMAT!r})", path)
        if int(d.get("format_version", -1)) > FORMAT_VERSION:
            raise InputError(f"checkpoint format_version {d.get('format_version')} is newer than this flowreel "
                             f"({FORMAT_VERSION}); upgrade flowreel", path)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise InputError(f"unknown sidecar keys {unknown}; expected a subset of {sorted(names)}", path)
        missing = [f.name for f in dataclasses.fields(cls)
                   if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING and f.name not in d]
        if missing:
            raise InputError(f"sidecar lacks required keys {missing}", path)
        return cls(**dict(d))


def code_version() -> dict[str, Any]:
    """Package version and `git describe --always --dirty` of the source tree (None outside git)."""
    from flowcore import __version__

    git = None
    try:
        res = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=10, check=False)
        if res.returncode == 0:
            git = res.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        git = None
    return {"package": __version__, "git": git}


# ----------------------------------------------------------------------------------------------
# atomic directory writes


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_checkpoint_dir(target: str | Path, files: Mapping[str, bytes]) -> Path:
    """Atomically replace directory `target` by one holding `files` (name -> content bytes).

    Files are written and fsynced in a temporary sibling directory, then swapped in. Returns target.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700; a checkpoint is an ordinary directory
    try:
        for name, data in files.items():
            p = tmp / name
            with open(p, "wb") as fh:  # mode from the umask, like any file
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
        _fsync_dir(tmp)
        old = target.parent / f".{target.name}.old"
        if old.exists():
            shutil.rmtree(old)
        if target.exists():
            os.replace(target, old)
        os.replace(tmp, target)
        _fsync_dir(target.parent)
        if old.exists():
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def resolve_checkpoint_dir(path: str | Path) -> Path:
    """Map a user path (checkpoint dir, its model.safetensors / model.json, or a training out dir) to the
    checkpoint directory; falls back to `.checkpoint.old` left by a crash mid-swap."""
    p = Path(path)
    if p.is_file() and p.name in (MODEL_WEIGHTS, MODEL_SIDECAR, STATE_TENSORS, STATE_JSON):
        p = p.parent
    if p.is_dir() and (p / MODEL_SIDECAR).is_file():
        return p
    for cand in (p / "checkpoint", p.parent / f".{p.name}.old", p / ".checkpoint.old"):
        if cand.is_dir() and (cand / MODEL_SIDECAR).is_file():
            return cand
    raise InputError(f"no checkpoint found (expected a directory with {MODEL_WEIGHTS} and {MODEL_SIDECAR}, "
                     f"or a training output directory with checkpoint/)", path)


# ----------------------------------------------------------------------------------------------
# tensors <-> bytes (safetensors only)


def tensors_to_bytes(tensors: Mapping[str, "torch.Tensor"], metadata: Mapping[str, str] | None = None) -> bytes:
    """Serialise tensors with safetensors; copies to contiguous CPU memory so shared storage is fine."""
    from safetensors.torch import save

    flat = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    return save(flat, metadata=dict(metadata) if metadata else None)


def read_tensors(path: str | Path) -> dict[str, "torch.Tensor"]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise InputError(f"cannot read safetensors file: {exc}", path) from exc


def read_json(path: str | Path) -> Any:
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except json.JSONDecodeError as exc:
        raise InputError(f"invalid JSON: {exc.msg}", path, exc.lineno) from exc
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", path) from exc


# ----------------------------------------------------------------------------------------------
# optimizer state <-> flat tensors + JSON


def optimizer_to_flat(opt: "torch.optim.Optimizer") -> tuple[dict[str, "torch.Tensor"], dict[str, Any]]:
    """Split `opt.state_dict()` into tensors `optim.<param idx>.<key>` and JSON-able param groups."""
    import torch

    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    for idx, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optim.{idx}.{k}"] = v
            else:
                scalars[f"{idx}.{k}"] = v
    groups = []
    for g in sd["param_groups"]:
        groups.append({k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()})
    return tensors, {"param_groups": groups, "scalars": scalars}


def optimizer_from_flat(opt: "torch.optim.Optimizer", tensors: Mapping[str, "torch.Tensor"], meta: Mapping[str, Any],
                        path: str | Path | None = None) -> None:
    """Inverse of `optimizer_to_flat`: restores moments, step counters and param groups exactly."""
    state: dict[int, dict[str, Any]] = {}
    for name, t in tensors.items():
        if not name.startswith("optim."):
            continue
        _, idx, key = name.split(".", 2)
        state.setdefault(int(idx), {})[key] = t
    for name, v in meta.get("scalars", {}).items():
        idx, key = name.split(".", 1)
        state.setdefault(int(idx), {})[key] = v
    groups = []
    for g in meta["param_groups"]:
        g = dict(g)
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    cur = opt.state_dict()["param_groups"]
    if len(cur) != len(groups) or any(len(a["params"]) != len(b["params"]) for a, b in zip(cur, groups)):
        raise InputError("optimizer state does not match the model's parameters (different model config?)", path)
    opt.load_state_dict({"state": state, "param_groups": groups})


# ----------------------------------------------------------------------------------------------
# model loading


def read_sidecar(path: str | Path) -> Sidecar:
    """The sidecar (`model.json`) of a checkpoint (`path` as for `load_model`), without the weights:
    the one place a sidecar is read (load_model reads it here too)."""
    d = resolve_checkpoint_dir(path)
    return Sidecar.from_dict(read_json(d / MODEL_SIDECAR), d / MODEL_SIDECAR)


def build_model(sidecar: Sidecar, path: str | Path | None = None):
    """Instantiate FlowTransformer from the sidecar's model config (weights not loaded)."""
    from flowcore.model.transformer import FlowTransformer, ModelConfig

    names = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(sidecar.model_config) - names)
    if unknown:
        raise InputError(f"model_config has keys this flowreel does not know: {unknown}", path)
    try:
        cfg = ModelConfig(**sidecar.model_config)
    except TypeError as exc:
        raise InputError(f"invalid model_config: {exc}", path) from exc
    return FlowTransformer(cfg)


def load_model(path: str | Path, device: str | "torch.device" = "cpu", weights: str = "ema"):
    """Load a checkpoint for inference -> (FlowTransformer in eval mode, Sidecar).

    `path`: checkpoint dir, its model.safetensors/model.json, or a training out dir. `weights="raw"` takes
    the non-EMA weights from train_state.safetensors when present (for comparisons). Keys must match exactly.
    """
    d = resolve_checkpoint_dir(path)
    sidecar = read_sidecar(d)
    model = build_model(sidecar, d / MODEL_SIDECAR)
    if weights == "ema":
        src = d / MODEL_WEIGHTS
        state = read_tensors(src)
    elif weights == "raw":
        src = d / STATE_TENSORS
        if not src.is_file():
            raise InputError("raw weights requested but this checkpoint has no train_state.safetensors", d)
        state = {k[len("model."):]: v for k, v in read_tensors(src).items() if k.startswith("model.")}
    else:
        raise InputError(f"weights must be 'ema' or 'raw', got {weights!r}")
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise InputError(f"weights do not match the model config: missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
                         f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}", src)
    for k, v in state.items():
        if tuple(v.shape) != tuple(expected[k].shape):
            raise InputError(f"tensor {k!r} has shape {tuple(v.shape)}, model expects {tuple(expected[k].shape)}", src)
    model.load_state_dict(state, strict=True)
    model.to(device)
    model.eval()
    return model, sidecar
