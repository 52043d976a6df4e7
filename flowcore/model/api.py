"""High-level operations on a trained model: generate, edit, retarget (and both at once).

Commands (`flowreel generate/edit/retarget`) and the job runner call these; they take and return
`Motion`s (flowcore.motion.motion) and plain values, and put every parameter into `motion.meta`, so an
output file says how it was made.

`Engine` bundles what one checkpoint needs at inference: the model, its sidecar (normalisation
statistics, feature layout, topology, default skeleton, fps), and the text encoder; it is loaded once
per process and reused for every task of a job.

Decoding follows the paper: the rendered geometry of every output is the predicted x_ret rotations
applied to the output skeleton by FK (`features.decode_ret_fk`, leaf rotations from x_gen); the
direct position decode of x_ret is kept in `meta["direct_positions_rms_cm"]` for comparison
and can be obtained with `Engine.decode_direct`. Foot contacts come from x_gen's contact channels.

What a user gets back from edit / retarget / edit+retarget (`transport`):
- the source's world: the output starts where the source starts (first-frame root x, z) and faces
  where it faces; a retarget travels the source's path scaled by the hip-height ratio about that
  start (decoded on the target's scale), as Copy does;
- the source's frames: T frames in at the source's fps, T frames out at the same fps (the model
  runs at its own fps in between; frames extrapolated at the end close the forward differences,
  and the detail the round trip through the model's fps removes is given back);
- any length: a source longer than the model window is cut into overlapping windows, each
  canonicalised and transported on its own (all windows in one batch), decoded into the world and
  blended over the overlap (root x/z through blended velocities, so an edit that changes speed has
  no jump; rotations and root height by weighted quaternion / linear averages). Cost is linear in
  length.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from flowcore.base.defaults import (EDIT, GENERATE, RETARGET, SEED, EditParams, EditRetargetParams, GenerateParams,
                                    RetargetParams)
from flowcore.base.errors import InputError
from flowcore.motion.motion import Motion
from flowcore.motion.skeleton import Skeleton

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "assets" / "default_model"

Progress = Callable[[int, int], None] | None
WINDOW_OVERLAP_FRACTION = 0.25  # of the model window, shared by consecutive windows of a long clip


def file_digest(paths: Sequence[Path]) -> str:
    """sha256 (hex, 16 chars) over the bytes of `paths`, in order: the checkpoint's identity in caches."""
    h = hashlib.sha256()
    for p in paths:
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()[:16]


def checkpoint_id(checkpoint: str | Path | None = None) -> str:
    """The content id of a checkpoint (default: the shipped model): `file_digest` of its weights and
    sidecar, the checkpoint's part of every cache key and of `Engine.checkpoint_hash`."""
    from flowcore.model.checkpoint import MODEL_SIDECAR, MODEL_WEIGHTS, resolve_checkpoint_dir

    d = resolve_checkpoint_dir(DEFAULT_CHECKPOINT if checkpoint is None else checkpoint)
    return file_digest([d / MODEL_WEIGHTS, d / MODEL_SIDECAR])


def checkpoint_skeleton(checkpoint: str | Path | None = None) -> Skeleton:
    """A checkpoint's default skeleton from its sidecar, without loading the weights (what
    `Engine.load(checkpoint).skeleton` is)."""
    from flowcore.model.checkpoint import read_sidecar

    return read_sidecar(DEFAULT_CHECKPOINT if checkpoint is None else checkpoint).skeleton()


# ----------------------------------------------------------------------------- skeletons
def resolve_skeleton(spec: str | Path | Skeleton | None, base: Skeleton) -> Skeleton:
    """A skeleton from a preset name (`tall`, `child`, ... applied to `base`), `default`/None (= base),
    a T-pose BVH file, a Mixamo character folder, or a flowreel motion file (its skeleton)."""
    from flowcore.motion.presets import list_presets, skeleton_preset

    if isinstance(spec, Skeleton):
        return spec
    if spec is None or str(spec) in ("", "default"):
        return base
    s = str(spec)
    if s in list_presets():
        return skeleton_preset(s, base)
    p = Path(s)
    if p.is_dir():
        from flowcore.motion.topology import character_skeleton

        return character_skeleton(p)
    if p.is_file():
        from flowcore.motion.loading import load_motion

        topo = None if p.suffix == ".npz" else "flowreel22"
        return load_motion(p, topology=topo).skeleton
    raise InputError(f"unknown skeleton {s!r}: expected a preset ({', '.join(['default'] + list_presets())}), "
                     f"a T-pose .bvh/.bvh.gz file, a Mixamo character folder or a .npz motion file")


# ----------------------------------------------------------------------------- engine
@dataclass
class Engine:
    """A loaded checkpoint: model + sidecar + text encoder + normalisation tensors."""

    model: Any  # flowcore.model.transformer.FlowTransformer
    sidecar: Any  # flowcore.model.checkpoint.Sidecar
    text: Any  # flowcore.model.textenc.TextEncoder (user_text_encoder: per-user prompt cache, loaded lazily)
    skeleton: Skeleton  # the checkpoint's default skeleton
    checkpoint: Path
    checkpoint_hash: str

    @classmethod
    def load(cls, checkpoint: str | Path | None = None, device: str = "cpu") -> "Engine":
        """Load a checkpoint directory (default: the shipped default model)."""
        from flowcore.model.checkpoint import MODEL_WEIGHTS, load_model, resolve_checkpoint_dir
        from flowcore.model.textenc import user_text_encoder

        path = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
        if checkpoint is None and not (path / MODEL_WEIGHTS).is_file():
            raise InputError("the shipped default model is missing; pass --checkpoint DIR", path)
        d = resolve_checkpoint_dir(path)
        model, sidecar = load_model(d, device=device)
        from flowcore.model.features import REPRESENTATION

        rep = (sidecar.feature_layout or {}).get("representation", "cm-v1")
        if rep != REPRESENTATION:
            raise InputError(f"checkpoint features are {rep!r} but this flowreel uses {REPRESENTATION!r} "
                             "(lengths in hip heights, world floor); retrain it on a cache built by this version "
                             "(`flowreel data build`), or convert a cm-v1 model with scripts/convert_model_v2.py", d)
        enc_info = sidecar.text_encoder
        text = user_text_encoder(enc_info["id"], int(enc_info["dim"]), int(enc_info.get("max_tokens", 128)))
        return cls(model, sidecar, text, sidecar.skeleton(), d, checkpoint_id(d))

    # -- what the model knows (issue 25) ---------------------------------------------------------
    def check_prompts(self, prompts: Sequence[str]) -> list:
        """flowcore.model.vocabulary.PromptCheck per prompt ([] when the checkpoint has no vocabulary):
        `known` is False for a prompt far from every training caption."""
        from flowcore.model.vocabulary import PromptChecker

        if not hasattr(self, "_checker"):
            self._checker = PromptChecker.for_model(self.checkpoint, self.text)
        return self._checker.check(list(prompts)) if self._checker is not None else []

    def warn_unknown_prompts(self, prompts: Sequence[str]) -> dict[str, dict]:
        """Warn (InputWarning) once per prompt outside the vocabulary; returns {prompt: check JSON}
        for run.json and pages."""
        import warnings

        from flowcore.base.errors import InputWarning

        out = {}
        for c in self.check_prompts(list(dict.fromkeys(p for p in prompts if p and p.strip()))):
            out[c.prompt] = c.to_json()
            if not c.known:
                warnings.warn(InputWarning(c.message()), stacklevel=2)
        return out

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

        from flowcore.model.features import skeleton_condition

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
        """flowcore.model.flow.Condition for a batch ("" = null text)."""
        import torch

        from flowcore.model.flow import Condition

        skel = torch.stack([self.skel_vector(s) for s in skeletons])
        return Condition.from_prompts(self.text, list(prompts), skel)

    # -- motion <-> features ---------------------------------------------------------------------
    def at_model_rate(self, motion: Motion, what: str = "source") -> Motion:
        """A source on the model's topology, checked, at the model's fps, with frames extrapolated at
        the end so that the feature frames (forward differences: one fewer than the frames) cover the
        whole source."""
        self.check_topology(motion.skeleton, what)
        if motion.n_frames < 2:
            raise InputError(f"{what} is too short ({motion.n_frames} frame(s)); need at least 2")
        if abs(motion.fps - self.fps) <= 1e-6:
            return extend_frames(motion, 1)
        # at another rate, extend far enough that the model-rate clip still has a frame after the
        # source's last one, so that the decode covers the whole source (then cut to its T frames)
        return extend_frames(motion, int(np.ceil(motion.fps / self.fps)) + 1).resampled(self.fps)

    def encode(self, motion: Motion, what: str = "source"):
        """A motion at the model's fps (see `at_model_rate`) of at most max_frames + 1 frames ->
        (normalised features [1, T-1, D], its features.WorldFrame)."""
        from flowcore.model.features import encode_with_frame

        if motion.n_frames - 1 > self.max_frames:
            raise InputError(f"{what} has {motion.n_frames - 1} feature frames, more than the model window of "
                             f"{self.max_frames}: use `transport`, which splits long clips into windows")
        x, frame = encode_with_frame(motion)
        return self.normalise(x)[None], frame

    def decode(self, x, skeleton: Skeleton, meta: dict, heading: str = "ret") -> Motion:
        """Normalised features [T, D] -> Motion on `skeleton` (canonical frame, model fps) by FK of
        the predicted x_ret rotations (paper), leaf rotations and contacts from x_gen; lengths are
        scaled by the skeleton's hip height (flowcore.model.features). `heading`: where the facing
        comes from (features.decode_ret_fk)."""
        from flowcore.model.features import FeatureLayout, contacts_from_gen, decode_ret_fk, decode_ret_positions

        feat = self.denormalise(x)
        lay = FeatureLayout(len(skeleton.joint_names))
        x_gen, x_ret = feat[..., lay.gen], feat[..., lay.ret]
        m = decode_ret_fk(x_ret, skeleton, fps=self.fps, x_gen=x_gen, meta=meta, heading=heading)
        m.contacts = contacts_from_gen(x_gen)
        direct = decode_ret_positions(x_ret, skeleton.hip_height())
        rms = float(np.sqrt(((direct - m.positions()) ** 2).sum(-1).mean()))
        m.meta["direct_positions_rms_cm"] = round(rms, 4)  # FK vs direct decode disagreement
        return m

    def decode_direct(self, x, skeleton: Skeleton) -> np.ndarray:
        """Direct position decode of x_ret [T, J, 3] (cm, canonical frame) on `skeleton`'s scale,
        for comparisons with the FK path."""
        from flowcore.model.features import FeatureLayout, decode_ret_positions

        feat = self.denormalise(x)
        return decode_ret_positions(feat[..., FeatureLayout(len(self.joint_names)).ret], skeleton.hip_height())

    def base_meta(self) -> dict[str, Any]:
        return {"checkpoint": str(self.checkpoint), "checkpoint_hash": self.checkpoint_hash,
                "model_step": int(self.sidecar.step), "fps": self.fps}


# ----------------------------------------------------------------------------- operations
def _frames_for(engine: Engine, frames: int | None, seconds: float | None) -> int:
    if frames is None:
        frames = int(round((seconds if seconds is not None else GENERATE.seconds) * engine.fps))
    if frames < 2:
        raise InputError(f"need at least 2 frames, got {frames}")
    return frames


def window_overlap(engine: Engine) -> int:
    """Frames shared by consecutive windows of a clip longer than the model window."""
    return max(1, int(round(WINDOW_OVERLAP_FRACTION * engine.max_frames)))


def generate(engine: Engine, prompt: str, skeleton: Skeleton | None = None, frames: int | None = None,
             seconds: float | None = None, samples: int = 1, seed: int = GENERATE.seed, solver: str = GENERATE.solver,
             steps: int = GENERATE.steps, w_text: float = GENERATE.w_text, w_skel: float = GENERATE.w_skel,
             postprocess: bool = GENERATE.postprocess, progress: Progress = None,
             heading: str = GENERATE.heading) -> list[Motion]:
    """Text-to-motion on `skeleton` (default: the model's): `samples` motions of `frames` frames
    (one feature frame decodes to one pose). Longer than the model window: the model runs on
    overlapping windows blended at every solver stage (flowcore.model.flow)."""
    from flowcore.model.flow import sample

    skel = skeleton or engine.skeleton
    n = _frames_for(engine, frames, seconds)
    cond = engine.condition([prompt] * samples, [skel] * samples)
    overlap = window_overlap(engine) if n > engine.max_frames else None
    x = sample(engine.model, cond, n, solver=solver, steps=steps, w_text=w_text, w_skel=w_skel, seed=seed,
               progress=progress, window_overlap=overlap)  # [samples, T, D]
    sampler = {"solver": solver, "steps": steps, "w_text": w_text, "w_skel": w_skel, "postprocess": postprocess,
               "heading": heading}
    checks = engine.warn_unknown_prompts([prompt])
    return [_with_check(_generated(engine, x[i], prompt, skel, n, seed, i, sampler), checks) for i in range(samples)]


def generate_batch(engine: Engine, prompts: Sequence[str], skeletons: Sequence[Skeleton], seeds: Sequence[int],
                   frames: int | None = None, seconds: float | None = None, solver: str = GENERATE.solver,
                   steps: int = GENERATE.steps, w_text: float = GENERATE.w_text, w_skel: float = GENERATE.w_skel,
                   postprocess: bool = GENERATE.postprocess, progress: Progress = None,
                   heading: str = GENERATE.heading) -> list[Motion]:
    """Many one-sample generations of one length and one sampler setting in one solver run (the job
    runner's batches). Row i starts from the noise of seeds[i] that `generate(..., samples=1,
    seed=seeds[i])` starts from, so each motion is the one its own run makes (up to the float
    rounding of a batched matmul, ~1e-6 of a feature)."""
    import torch

    from flowcore.model.flow import noise, sample

    if not len(prompts) == len(skeletons) == len(seeds):
        raise ValueError("generate_batch needs as many prompts, skeletons and seeds")
    n = _frames_for(engine, frames, seconds)
    cond = engine.condition(list(prompts), list(skeletons))
    D = engine.model.cfg.d_feature
    x0 = torch.cat([noise((1, n, D), int(s)) for s in seeds])  # [B, n, D]
    overlap = window_overlap(engine) if n > engine.max_frames else None
    x = sample(engine.model, cond, n, solver=solver, steps=steps, w_text=w_text, w_skel=w_skel, x0=x0,
               progress=progress, window_overlap=overlap)  # [B, n, D]
    sampler = {"solver": solver, "steps": steps, "w_text": w_text, "w_skel": w_skel, "postprocess": postprocess,
               "heading": heading}
    checks = engine.warn_unknown_prompts(list(prompts))
    return [_with_check(_generated(engine, x[i], p, sk, n, int(sd), 0, sampler), checks)
            for i, (p, sk, sd) in enumerate(zip(prompts, skeletons, seeds))]


def _with_check(m: Motion, checks: dict[str, dict]) -> Motion:
    """`m` with meta["prompt_check"] (Engine.warn_unknown_prompts' JSON of its prompt) where checked."""
    c = checks.get(m.meta.get("prompt") or "")
    if c is not None:
        m.meta["prompt_check"] = c
    return m


def _generated(engine: Engine, x, prompt: str, skeleton: Skeleton, frames: int, seed: int, sample: int,
               sampler: dict[str, Any]) -> Motion:
    """One sampled feature sequence [T, D] -> its Motion with the generation's metadata
    (post-processed when sampler["postprocess"])."""
    meta = engine.base_meta() | {"task": "generate", "prompt": prompt, "skeleton": skeleton.name, "frames": frames,
                                 "sample": sample, "seed": seed, **sampler}
    m = engine.decode(x, skeleton, meta, heading=sampler["heading"])
    return _post(m) if sampler["postprocess"] else m


def extend_frames(m: Motion, k: int) -> Motion:
    """`m` with k frames more at the end: root extrapolated linearly, rotations and contacts held."""
    step = m.root_pos[-1] - m.root_pos[-2]  # [3] cm per frame
    root = np.concatenate([m.root_pos, m.root_pos[-1] + step * np.arange(1, k + 1)[:, None]])
    local = np.concatenate([m.local_rot, np.repeat(m.local_rot[-1:], k, axis=0)])
    contacts = None if m.contacts is None else np.concatenate([m.contacts, np.repeat(m.contacts[-1:], k, axis=0)])
    return Motion(m.skeleton, local, root, m.fps, dict(m.meta), contacts)


def _blend_windows(parts: Sequence[Motion], starts: Sequence[int], n: int, overlap: int) -> Motion:
    """World-frame window motions (frames starts[i] .. starts[i] + len - 1 of an n-frame clip) ->
    one n-frame motion. Weights ramp over the overlap (flow.window_weights). Rotations: weighted
    quaternion average; root height: weighted mean; root x/z: integrated weighted-mean velocity
    from window 0's start, so windows that disagree on position (an edit changed the speed) join
    without a jump."""
    from flowcore.model.flow import window_weights
    from flowcore.motion.motion import _to_matrix, _to_quat

    first = parts[0]
    J = first.skeleton.num_joints
    q = np.zeros((n, J, 4))
    y = np.zeros(n)
    vel = np.zeros((n, 2))
    wsum = np.zeros(n)
    vsum = np.zeros(n)
    cont = np.zeros((n, 4))
    for m, s in zip(parts, starts):
        L = m.n_frames
        w = window_weights(L, overlap).double().numpy()  # [L]
        qi = _to_quat(np.asarray(m.local_rot, np.float64))  # [L, J, 4]
        # the hemisphere of what earlier windows put there (nothing yet: either sign, q is normalised)
        sign = np.sign(np.sum(qi * q[s:s + L], axis=-1, keepdims=True))  # [L, J, 1]
        q[s:s + L] += w[:, None, None] * qi * np.where(sign == 0, 1, sign)
        y[s:s + L] += w * m.root_pos[:, 1]
        vel[s:s + L - 1] += w[:-1, None] * np.diff(m.root_pos[:, [0, 2]], axis=0)
        vsum[s:s + L - 1] += w[:-1]
        wsum[s:s + L] += w
        if m.contacts is not None:
            cont[s:s + L] += w[:, None] * m.contacts
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    root = np.zeros((n, 3))
    root[:, 1] = y / wsum
    v = vel[:-1] / vsum[:-1, None]
    root[0, [0, 2]] = first.root_pos[0, [0, 2]]
    root[1:, [0, 2]] = root[0, [0, 2]] + np.cumsum(v, axis=0)
    contacts = (cont / wsum[:, None]) >= 0.5 if first.contacts is not None else None
    return Motion(first.skeleton, _to_matrix(q), root, first.fps, dict(first.meta), contacts)


def _at_source_frames(m: Motion, fps: float, T: int) -> Motion:
    """`m` resampled to the source's `fps` and cut to its T frames (`at_model_rate` makes `m` cover
    the whole source; the last frame is held should rounding still fall short)."""
    out = m.resampled(fps) if abs(m.fps - fps) > 1e-6 else m
    return out.take(np.minimum(np.arange(T), out.n_frames - 1))


def transport(engine: Engine, source: Motion, source_prompt: str, prompt: str, target_skeleton: Skeleton | None,
              tau_min: float, steps: int, w_src: tuple[float, float], w_tgt: tuple[float, float], n_avg: int = 1,
              tail_steps: int = 0, seed: int = SEED, variant: str = RETARGET.variant, postprocess: bool = False,
              task: str = "edit", progress: Progress = None, batch_windows: int = 32, floor: bool = False,
              floor_rule: bool = False) -> Motion:
    """FlowEdit from (source_prompt, source skeleton) to (prompt, target skeleton): the one rule behind
    text edit (skeleton kept), retarget (prompts empty, skeleton changed) and both at once.

    Returns a motion of the source's frame count and fps in the source's world frame (module doc);
    sources of any length (windows of the model's length, `batch_windows` per forward batch).
    `floor`: the output's feet keep the source's height over the floor (baselines.keep_source_floor;
    for retargets, where the motion's content, and so its floor contacts, stays the source's);
    with `floor_rule` the floor step is the build rule instead (flowcore.motion.retarget_rule.place_by_rule:
    the horizontal path x (hip width + leg length) ratio at the UpLeg midpoint, the height from the
    ankles' ground contact, the legs re-solved)."""
    import torch

    from flowcore.model.flow import window_starts
    from flowcore.model.flowedit import flowedit

    src_skel = source.skeleton
    tgt_skel = target_skeleton or src_skel
    engine.check_topology(tgt_skel, "target skeleton")
    scale = tgt_skel.hip_height() / src_skel.hip_height()
    base = engine.at_model_rate(source)  # n + 1 frames -> n feature frames -> n poses
    n, W = base.n_frames - 1, engine.max_frames
    overlap = window_overlap(engine)
    starts = window_starts(n, W, overlap) if n > W else [0]
    L = min(n, W)
    encoded = [engine.encode(base.take(slice(s, s + L + 1))) for s in starts]  # [(x [1, L, D], frame)]
    x_all = torch.cat([x for x, _ in encoded])  # [n_windows, L, D]
    parts: list[Motion] = []
    done = [0]
    total = -(-len(starts) // batch_windows) * steps  # solver steps over all window batches

    def prog(i: int, k: int) -> None:
        if progress is not None:
            progress(done[0] + i, total)

    for b in range(0, len(starts), batch_windows):
        xb = x_all[b:b + batch_windows]
        B = xb.shape[0]
        cs = engine.condition([source_prompt] * B, [src_skel] * B)
        ct = engine.condition([prompt] * B, [tgt_skel] * B)
        y = flowedit(engine.model, xb, cs, ct, w_src=w_src, w_tgt=w_tgt, tau_min=tau_min, steps=steps, n_avg=n_avg,
                     tail_steps=tail_steps, seed=seed + b, variant=variant, progress=prog)  # [B, L, D]
        done[0] += steps
        for i in range(B):
            parts.append(encoded[b + i][1].place(engine.decode(y[i], tgt_skel, {})))
    m = parts[0] if len(parts) == 1 else _blend_windows(parts, starts, n, overlap)
    meta = engine.base_meta() | {
        "task": task, "source": source.meta.get("source") or source.meta.get("task_id") or "motion",
        "source_prompt": source_prompt, "prompt": prompt, "source_skeleton": src_skel.name,
        "skeleton": tgt_skel.name, "tau_min": tau_min, "steps": steps, "w_src": list(w_src), "w_tgt": list(w_tgt),
        "n_avg": n_avg, "tail_steps": tail_steps, "seed": seed, "variant": variant, "postprocess": postprocess,
        "floor": ("rule" if floor_rule else "source") if floor else "model", "frame": "world", "root_scale": scale, "windows": len(starts),
        "frames": source.n_frames,
        "direct_positions_rms_cm": parts[0].meta.get("direct_positions_rms_cm")}
    if prompt and prompt.strip() and prompt != source_prompt:  # an edit's target prompt (retargets have none)
        c = engine.warn_unknown_prompts([prompt]).get(prompt)
        if c is not None:
            meta["prompt_check"] = c
    m.meta = meta
    m = _restore_detail(_at_source_frames(m, source.fps, source.n_frames), source, base, scale)
    if floor and floor_rule:
        from flowcore.motion.retarget_rule import place_by_rule

        m = place_by_rule(m, source)
    elif floor:
        from flowcore.motion.baselines import keep_source_floor

        m = keep_source_floor(m, source)
    return _post(m) if postprocess else m


def _restore_detail(out: Motion, source: Motion, base: Motion, scale: float) -> Motion:
    """Give back what the round trip through the model's fps took from the source: per frame and
    joint the rotation R_src R_rt^T (rt = the source resampled to the model's fps and back) is
    applied to the output's local rotations, and the root offset src - rt (times the hip-height
    ratio) to its root. A no-op when the source is at the model's fps; with it, zero transport is
    exactly Copy at any fps (a 60-fps Mixamo clip loses up to ~2 cm of hand detail otherwise)."""
    if abs(source.fps - base.fps) <= 1e-6:
        return out
    rt = _at_source_frames(base, source.fps, source.n_frames)  # the source through the same round trip
    D = np.einsum("tjab,tjcb->tjac", np.asarray(source.local_rot, np.float64),
                  np.asarray(rt.local_rot, np.float64))  # [T, J, 3, 3] R_src R_rt^T
    local = np.einsum("tjab,tjbc->tjac", D, np.asarray(out.local_rot, np.float64))
    root = out.root_pos + scale * (source.root_pos - rt.root_pos)
    return Motion(out.skeleton, local, root, out.fps, out.meta, out.contacts)


def edit(engine: Engine, source: Motion, source_prompt: str, prompt: str, tau_min: float = EDIT.tau_min,
         steps: int = EDIT.steps, w_src: tuple[float, float] = (EDIT.w_skel, EDIT.w_src),
         w_tgt: tuple[float, float] = (EDIT.w_skel, EDIT.w_tgt), variant: str = EDIT.variant,
         postprocess: bool = EDIT.postprocess, target_skeleton: Skeleton | None = None, **kw: Any) -> Motion:
    """Text edit: c_s = (P, S) -> c_t = (P', S) (or (P', S') with `target_skeleton`: edit and
    retarget at once). Weights are (w_skel, w_text), the paper's by default (flowcore.base.defaults.EDIT)."""
    task = "edit" if target_skeleton is None else "edit_retarget"
    return transport(engine, source, source_prompt, prompt, target_skeleton, tau_min, steps, w_src, w_tgt,
                     variant=variant, postprocess=postprocess, task=task, **kw)


def retarget(engine: Engine | None, source: Motion, target_skeleton: Skeleton, tau_min: float = RETARGET.tau_min,
             steps: int = RETARGET.steps, w_skel: float = RETARGET.w_skel, variant: str = RETARGET.variant,
             postprocess: bool = RETARGET.postprocess, method: str = RETARGET.method, floor: bool = RETARGET.floor,
             prompt: str = "", w_text: float = RETARGET.w_text, floor_rule: bool = RETARGET.floor_rule,
             **kw: Any) -> Motion:
    """Retarget: c_s = (prompt, S) -> c_t = (prompt, S'), w_skel and w_text on both sides
    (defaults.RETARGET: the paper's empty text, no text guidance); `floor`: then the feet keep the
    source's height over the floor (with `floor_rule`: root and legs placed by the build rule,
    flowcore.motion.retarget_rule). `method` "copy" / "copy_ik" / "copy_floor" / "rule" returns the model-free
    baselines (flowcore.motion.baselines; `engine` may then be None)."""
    if method != "flow":
        from flowcore.motion.retarget_methods import baseline_retarget

        return baseline_retarget(method, source, target_skeleton)
    if engine is None:
        raise InputError("retarget method 'flow' needs a loaded model (Engine)")
    return transport(engine, source, prompt, prompt, target_skeleton, tau_min, steps, (w_skel, w_text),
                     (w_skel, w_text), variant=variant, postprocess=postprocess, task="retarget", floor=floor,
                     floor_rule=floor_rule, **kw)


# ----------------------------------------------------------------------------- typed task parameters
# The job runner's entry points: one typed parameter object per task (flowcore.base.defaults, the
# classes a job task's `params` are resolved with), so that no parameter name is spelled again here.

def run_task(engine: Engine, params: GenerateParams | EditParams | RetargetParams, source: Motion | None = None,
             skeleton: Skeleton | None = None, progress: Progress = None) -> Motion:
    """One task: generate (one sample on `skeleton`, default the model's), edit (`source`, its own
    skeleton), retarget or edit_retarget (`source` onto `skeleton`)."""
    if isinstance(params, GenerateParams):
        return generate(engine, params.prompt, skeleton, frames=params.frames, seconds=params.seconds, samples=1,
                        seed=params.seed, solver=params.solver, steps=params.steps, w_text=params.w_text,
                        w_skel=params.w_skel, postprocess=params.postprocess, progress=progress,
                        heading=params.heading)[0]
    if source is None:
        raise InputError(f"a {type(params).__name__} task needs a source motion")
    p = params
    if isinstance(p, RetargetParams):
        if skeleton is None:
            raise InputError("a retarget task needs a target skeleton")
        return retarget(engine, source, skeleton, tau_min=p.tau_min, steps=p.steps, w_skel=p.w_skel, prompt=p.prompt,
                        w_text=p.w_text, seed=p.seed, postprocess=p.postprocess, floor=p.floor, progress=progress)
    both = isinstance(p, EditRetargetParams)
    return transport(engine, source, p.source_prompt, p.prompt, skeleton if both else None, p.tau_min, p.steps,
                     (p.w_skel, p.w_src), (p.w_skel, p.w_tgt), n_avg=p.n_avg, seed=p.seed, postprocess=p.postprocess,
                     task="edit_retarget" if both else "edit", progress=progress)


def run_generate_batch(engine: Engine, params: Sequence[GenerateParams], skeletons: Sequence[Skeleton],
                       progress: Progress = None) -> list[Motion]:
    """Generate tasks that differ only in prompt, skeleton and seed in one solver run (`generate_batch`)."""
    p = params[0]
    return generate_batch(engine, [q.prompt for q in params], skeletons, [q.seed for q in params], frames=p.frames,
                          seconds=p.seconds, solver=p.solver, steps=p.steps, w_text=p.w_text, w_skel=p.w_skel,
                          postprocess=p.postprocess, progress=progress, heading=p.heading)


def _post(m: Motion) -> Motion:
    """Foot locking + leg IK + smoothing (paper Sec. Motion Post-Processing) on a decoded motion."""
    from flowcore.motion.postprocess import postprocess_motion

    return postprocess_motion(m)
