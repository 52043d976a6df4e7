"""High-level operations on a trained model: generate, edit, retarget (and both at once).

Commands (`flowreel generate/edit/retarget`) and the job runner call these; they take and return
`Motion`s (flowcore.motion) and plain values, and put every parameter into `motion.meta`, so an
output file says how it was made.

`Engine` bundles what one checkpoint needs at inference: the model, its sidecar (normalisation
statistics, feature layout, topology, default skeleton, fps), and the text encoder; it is loaded once
per process and reused for every task of a job.

Decoding follows the paper: the rendered geometry of every output is the predicted x_ret rotations
applied to the output skeleton by FK (`features.decode_ret_fk`, leaf rotations from x_gen); the
direct position decode of x_ret is kept in `meta["direct_positions_rms_cm"]` for comparison
and can be obtained with `Engine.decode_direct`. Foot contacts come from x_gen's contact channels.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from flowcore.errors import InputError
from flowcore.motion import Motion
from flowcore.skeleton import Skeleton

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "assets" / "default_model"

Progress = Callable[[int, int], None] | None


def file_digest(paths: Sequence[Path]) -> str:
    """sha256 (hex, 16 chars) over the bytes of `paths`, in order: the checkpoint's identity in caches."""
    h = hashlib.sha256()
    for p in paths:
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()[:16]


# ----------------------------------------------------------------------------- skeletons
def resolve_skeleton(spec: str | Path | Skeleton | None, base: Skeleton, data_root: Path | None = None) -> Skeleton:
    """A skeleton from a preset name (`tall`, `child`, ... applied to `base`), `default`/None (= base),
    a T-pose BVH file, a Mixamo character folder, or a flowreel motion file (its skeleton)."""
    from flowcore.presets import list_presets, skeleton_preset

    if isinstance(spec, Skeleton):
        return spec
    if spec is None or str(spec) in ("", "default"):
        return base
    s = str(spec)
    if s in list_presets():
        return skeleton_preset(s, base)
    p = Path(s)
    if p.is_dir():
        from flowcore.topology import character_skeleton

        return character_skeleton(p)
    if p.is_file():
        from flowcore.motion import load_motion

        topo = None if p.suffix == ".npz" else "flowreel22"
        return load_motion(p, topology=topo).skeleton
    raise InputError(f"unknown skeleton {s!r}: expected a preset ({', '.join(['default'] + list_presets())}), "
                     f"a T-pose .bvh/.bvh.gz file, a Mixamo character folder or a .npz motion file")


# ----------------------------------------------------------------------------- engine
@dataclass
class Engine:
    """A loaded checkpoint: model + sidecar + text encoder + normalisation tensors."""

    model: Any  # flowcore.model.FlowTransformer
    sidecar: Any  # flowcore.checkpoint.Sidecar
    text: Any  # flowcore.textenc.TextEncoder
    skeleton: Skeleton  # the checkpoint's default skeleton
    checkpoint: Path
    checkpoint_hash: str

    @classmethod
    def load(cls, checkpoint: str | Path | None = None, device: str = "cpu") -> "Engine":
        """Load a checkpoint directory (default: the shipped default model)."""
        from flowcore.checkpoint import MODEL_SIDECAR, MODEL_WEIGHTS, load_model, resolve_checkpoint_dir
        from flowcore.textenc import get_text_encoder
        from flowcore.topology import default_skeleton

        path = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
        if checkpoint is None and not (path / MODEL_WEIGHTS).is_file():
            raise InputError("the shipped default model is missing; pass --checkpoint DIR", path)
        d = resolve_checkpoint_dir(path)
        model, sidecar = load_model(d, device=device)
        enc_info = sidecar.text_encoder
        text = get_text_encoder(enc_info["id"], max_tokens=int(enc_info.get("max_tokens", 128)))
        skel = (Skeleton.from_dict(sidecar.default_skeleton) if sidecar.default_skeleton
                else default_skeleton(sidecar.topology or "flowreel22"))
        digest = file_digest([d / MODEL_WEIGHTS, d / MODEL_SIDECAR])
        return cls(model, sidecar, text, skel, d, digest)

    # -- normalisation -------------------------------------------------------------------------
    def _stat(self, key: str):
        import torch

        return torch.tensor(self.sidecar.normalization[key], dtype=torch.float32)

    @property
    def fps(self) -> float:
        return float(self.sidecar.fps or 30.0)

    @property
    def max_frames(self) -> int:
        return int(self.model.cfg.max_frames)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self.skeleton.joint_names)

    def normalise(self, x: np.ndarray):
        """Features [T, D] (feature units) -> normalised torch [T, D]."""
        import torch

        return (torch.as_tensor(x, dtype=torch.float32) - self._stat("mean")) / self._stat("std")

    def denormalise(self, x) -> np.ndarray:
        """Normalised [.., T, D] -> feature units (numpy float64)."""
        return (x.detach().cpu().float() * self._stat("std") + self._stat("mean")).double().numpy()

    def skel_vector(self, skeleton: Skeleton):
        """Normalised skeleton condition S [12J] (torch)."""
        import torch

        from flowcore.features import skeleton_condition

        self.check_topology(skeleton)
        s = torch.as_tensor(skeleton_condition(skeleton), dtype=torch.float32)
        return (s - self._stat("skel_mean")) / self._stat("skel_std")

    def check_topology(self, skeleton: Skeleton, what: str = "skeleton") -> None:
        if tuple(skeleton.joint_names) != self.joint_names:
            raise InputError(f"{what} {skeleton.name!r} has joints {list(skeleton.joint_names)[:6]}... "
                             f"({len(skeleton.joint_names)}), but the model's topology "
                             f"{self.sidecar.topology!r} expects {list(self.joint_names)[:6]}... "
                             f"({len(self.joint_names)}); convert it with --topology")

    def condition(self, prompts: Sequence[str], skeletons: Sequence[Skeleton]):
        """flowcore.flow.Condition for a batch ("" = null text)."""
        import torch

        from flowcore.flow import Condition

        skel = torch.stack([self.skel_vector(s) for s in skeletons])
        return Condition.from_prompts(self.text, list(prompts), skel)

    # -- motion <-> features ---------------------------------------------------------------------
    def encode(self, motion: Motion, what: str = "source"):
        """A source motion on the model's topology -> normalised features [1, T-1, D]."""
        from flowcore.features import encode

        self.check_topology(motion.skeleton, what)
        if abs(motion.fps - self.fps) > 1e-6:
            motion = motion.resampled(self.fps)
        if motion.n_frames - 1 > self.max_frames:
            raise InputError(f"{what} has {motion.n_frames - 1} feature frames at {self.fps:g} fps, more than the "
                             f"model window of {self.max_frames}; trim it (e.g. with a frame range)")
        if motion.n_frames < 3:
            raise InputError(f"{what} is too short ({motion.n_frames} frames)")
        return self.normalise(encode(motion))[None]

    def decode(self, x, skeleton: Skeleton, meta: dict) -> Motion:
        """Normalised features [T, D] -> Motion on `skeleton` by FK of the predicted x_ret rotations
        (paper), leaf rotations and contacts from x_gen."""
        from flowcore.features import FeatureLayout, contacts_from_gen, decode_ret_fk, decode_ret_positions

        feat = self.denormalise(x)
        lay = FeatureLayout(len(skeleton.joint_names))
        x_gen, x_ret = feat[..., lay.gen], feat[..., lay.ret]
        m = decode_ret_fk(x_ret, skeleton, fps=self.fps, x_gen=x_gen, meta=meta)
        m.contacts = contacts_from_gen(x_gen)
        direct = decode_ret_positions(x_ret)
        rms = float(np.sqrt(((direct - m.positions()) ** 2).sum(-1).mean()))
        m.meta["direct_positions_rms_cm"] = round(rms, 4)  # FK vs direct decode disagreement
        return m

    def decode_direct(self, x) -> np.ndarray:
        """Direct position decode of x_ret [T, J, 3] (cm), for comparisons with the FK path."""
        from flowcore.features import FeatureLayout, decode_ret_positions

        feat = self.denormalise(x)
        return decode_ret_positions(feat[..., FeatureLayout(len(self.joint_names)).ret])

    def base_meta(self) -> dict[str, Any]:
        return {"checkpoint": str(self.checkpoint), "checkpoint_hash": self.checkpoint_hash,
                "model_step": int(self.sidecar.step), "fps": self.fps}


# ----------------------------------------------------------------------------- operations
def _frames_for(engine: Engine, frames: int | None, seconds: float | None) -> int:
    if frames is None:
        frames = int(round((seconds if seconds is not None else 4.0) * engine.fps))
    if frames < 2:
        raise InputError(f"need at least 2 frames, got {frames}")
    if frames > engine.max_frames:
        raise InputError(f"{frames} frames ({frames / engine.fps:.1f} s) exceed the model window of "
                         f"{engine.max_frames} frames ({engine.max_frames / engine.fps:.1f} s at "
                         f"{engine.fps:g} fps); ask for fewer frames")
    return frames


def generate(engine: Engine, prompt: str, skeleton: Skeleton | None = None, frames: int | None = None,
             seconds: float | None = None, samples: int = 1, seed: int = 0, solver: str = "rk4", steps: int = 50,
             w_text: float = 2.0, w_skel: float = 1.0, postprocess: bool = False,
             progress: Progress = None) -> list[Motion]:
    """Text-to-motion on `skeleton` (default: the model's): `samples` motions of `frames` frames
    (one feature frame decodes to one pose)."""
    from flowcore.flow import sample

    skel = skeleton or engine.skeleton
    n = _frames_for(engine, frames, seconds)
    cond = engine.condition([prompt] * samples, [skel] * samples)
    x = sample(engine.model, cond, n, solver=solver, steps=steps, w_text=w_text, w_skel=w_skel, seed=seed,
               progress=progress)  # [samples, T, D]
    out = []
    for i in range(samples):
        meta = engine.base_meta() | {
            "task": "generate", "prompt": prompt, "skeleton": skel.name, "frames": n, "sample": i, "seed": seed,
            "solver": solver, "steps": steps, "w_text": w_text, "w_skel": w_skel, "postprocess": postprocess}
        m = engine.decode(x[i], skel, meta)
        out.append(_post(m) if postprocess else m)
    return out


def transport(engine: Engine, source: Motion, source_prompt: str, prompt: str, target_skeleton: Skeleton | None,
              tau_min: float, steps: int, w_src: tuple[float, float], w_tgt: tuple[float, float], n_avg: int = 1,
              tail_steps: int = 0, seed: int = 0, variant: str = "velocity", postprocess: bool = False,
              task: str = "edit", progress: Progress = None) -> Motion:
    """FlowEdit from (source_prompt, source skeleton) to (prompt, target skeleton): the one rule behind
    text edit (skeleton kept), retarget (prompts empty, skeleton changed) and both at once."""
    from flowcore.flowedit import flowedit

    src_skel = source.skeleton
    tgt_skel = target_skeleton or src_skel
    x_src = engine.encode(source)
    cs = engine.condition([source_prompt], [src_skel])
    ct = engine.condition([prompt], [tgt_skel])
    y = flowedit(engine.model, x_src, cs, ct, w_src=w_src, w_tgt=w_tgt, tau_min=tau_min, steps=steps, n_avg=n_avg,
                 tail_steps=tail_steps, seed=seed, variant=variant, progress=progress)
    meta = engine.base_meta() | {
        "task": task, "source": source.meta.get("source") or source.meta.get("task_id") or "motion",
        "source_prompt": source_prompt, "prompt": prompt, "source_skeleton": src_skel.name,
        "skeleton": tgt_skel.name, "tau_min": tau_min, "steps": steps, "w_src": list(w_src), "w_tgt": list(w_tgt),
        "n_avg": n_avg, "tail_steps": tail_steps, "seed": seed, "variant": variant, "postprocess": postprocess}
    m = engine.decode(y[0], tgt_skel, meta)
    return _post(m) if postprocess else m


def edit(engine: Engine, source: Motion, source_prompt: str, prompt: str, tau_min: float = 0.1, steps: int = 50,
         w_src: tuple[float, float] = (1.0, 1.5), w_tgt: tuple[float, float] = (1.0, 3.5), **kw: Any) -> Motion:
    """Text edit: c_s = (P, S) -> c_t = (P', S). Weights are (w_skel, w_text); paper: 1.5 / 3.5 text."""
    return transport(engine, source, source_prompt, prompt, None, tau_min, steps, w_src, w_tgt, task="edit", **kw)


def retarget(engine: Engine, source: Motion, target_skeleton: Skeleton, tau_min: float = 0.2, steps: int = 50,
             w_skel: float = 0.8, **kw: Any) -> Motion:
    """Retarget: c_s = (null, S) -> c_t = (null, S'), w_skel on both sides (paper 0.8), no text guidance."""
    return transport(engine, source, "", "", target_skeleton, tau_min, steps, (w_skel, 0.0), (w_skel, 0.0),
                     task="retarget", **kw)


def _post(m: Motion) -> Motion:
    """Foot locking + leg IK + smoothing (paper Sec. Motion Post-Processing) on a decoded motion."""
    from flowcore.postprocess import postprocess_motion

    return postprocess_motion(m)
